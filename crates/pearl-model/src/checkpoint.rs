//! A Pearl checkpoint directory:
//! - `config.json`: the `PearlConfig`;
//! - `model.safetensors`: the trainable weights (LoRA adapters, PearlVLA modules);
//! - `pearl.json`: the manifest: where the frozen parts come from (a pretrained backbone
//!   safetensors file or the seed that initialised it; the world-model weights), the step;
//! - `world_model/`: the frozen world-model weights (`world_model.safetensors`, VAE included)
//!   and the `config.json` of the run that trained them, hard-linked (copied where a link is
//!   impossible) from their source when the checkpoint is saved, so that the directory is
//!   self-contained: it can be moved or copied, and the world-model run deleted;
//! - room for `dataset_statistics.json` and `tokenizer.json`, written by the trainer.
//!
//! Frozen paths in the manifest are relative to the checkpoint directory (format
//! `pearl-checkpoint-v2`); checkpoints written before (`pearl-checkpoint-v1`) hold absolute
//! paths to the world-model run, which still load while that file exists. Loading refuses a
//! config that does not match, names a missing frozen file and any missing tensor.
//!
//! Integrity: the manifest records the SHA-256 of every file it covers (`hashes`, paths
//! relative to the checkpoint directory: `model.safetensors`, the embedded world model, and
//! `optimizer.safetensors` where a trainer wrote one); loading verifies each recorded file that
//! is present and refuses a mismatch by name (manifests without `hashes` load unchecked). Every
//! loaded tensor must be finite. A relative world-model path may not leave the checkpoint
//! directory (`..`); an absolute one is accepted only in a `pearl-checkpoint-v1` manifest.

use std::path::{Component, Path, PathBuf};

use std::collections::{BTreeMap, HashMap};

use candle_core::{DType, Device, Tensor};
use pearl_nn::io::{
    check_finite, load_tensors, require_regular_file, save_tensors_atomic, sha256_file,
    verify_hash, write_bytes_atomic,
};
use pearl_nn::store::ParamStore;
use serde::{Deserialize, Serialize};

use crate::config::PearlConfig;
use crate::policy::PearlPolicy;

pub const CONFIG_FILE: &str = "config.json";
pub const WEIGHTS_FILE: &str = "model.safetensors";
pub const MANIFEST_FILE: &str = "pearl.json";
pub const STATS_FILE: &str = "dataset_statistics.json";
pub const TOKENIZER_FILE: &str = "tokenizer.json";
/// Directory (inside a checkpoint) holding the frozen world model's weights and config.
pub const FROZEN_WORLD_MODEL_DIR: &str = "world_model";
/// The frozen world-model weights inside [`FROZEN_WORLD_MODEL_DIR`].
pub const FROZEN_WORLD_MODEL_FILE: &str = "world_model.safetensors";
/// The manifest format this crate writes.
pub const MANIFEST_FORMAT: &str = "pearl-checkpoint-v2";
/// The older manifest format, whose world-model path may be absolute.
pub const MANIFEST_FORMAT_V1: &str = "pearl-checkpoint-v1";

/// Where the frozen weights come from.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct FrozenSources {
    /// Pretrained backbone safetensors (OpenVLA names). `None`: initialised from `init_seed`.
    pub backbone: Vec<PathBuf>,
    /// World-model weights (`world_model.` names, VAE included). `None`: from `init_seed`.
    /// In a saved manifest: relative to the checkpoint directory (an absolute path in
    /// checkpoints written before the weights were embedded); in [`Loaded::manifest`]:
    /// resolved.
    pub world_model: Option<PathBuf>,
    /// Seed of every parameter not loaded from a file.
    pub init_seed: u64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub step: usize,
    pub frozen: FrozenSources,
    /// SHA-256 (hex) of the files of the checkpoint, by path relative to its directory.
    /// Empty in manifests written before hashes were recorded (then nothing is verified).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub hashes: BTreeMap<String, String>,
}

impl Manifest {
    pub fn new(step: usize, frozen: FrozenSources) -> Self {
        Self {
            format: MANIFEST_FORMAT.into(),
            step,
            frozen,
            hashes: BTreeMap::new(),
        }
    }
}

/// Save the policy weights of `store` ([`policy_weights`]: the trainable ones, plus every
/// frozen one the config's rule names, e.g. a fully trained small backbone), config and manifest
/// into `dir`.
pub fn save(
    dir: &Path,
    cfg: &PearlConfig,
    store: &ParamStore,
    manifest: &Manifest,
) -> anyhow::Result<()> {
    save_weights(dir, cfg, &policy_weights(store, cfg), manifest)
}

/// The policy's own weights in `store` (every name [`crate::params::sft_rule`] selects, whether the store
/// holds it as a trainable `Var` or a frozen tensor): what `model.safetensors` must contain.
/// CRG-PRL trains only RefineNet and FutureEncoder but writes all of them, so its checkpoint
/// loads like a supervised one.
pub fn policy_weights(store: &ParamStore, cfg: &PearlConfig) -> HashMap<String, Tensor> {
    let rule = crate::params::sft_rule(cfg);
    let mut all = store.trainable_tensors();
    all.extend(store.frozen().into_iter().filter(|(n, _)| rule(n)));
    all
}

/// A checkpoint directory given either itself or a run directory holding `checkpoint/`.
pub fn resolve_dir(path: &Path) -> PathBuf {
    if path.join(CONFIG_FILE).exists() {
        path.to_path_buf()
    } else {
        path.join("checkpoint")
    }
}

/// Save `weights` (the `model.safetensors` content), config and manifest into `dir`. The
/// frozen world-model file the manifest names (a path as [`Loaded::manifest`] or a training
/// stage gives it) is embedded into `dir` ([`embed_frozen`]) and the manifest written with the
/// path relative to `dir`.
pub fn save_weights(
    dir: &Path,
    cfg: &PearlConfig,
    weights: &HashMap<String, Tensor>,
    manifest: &Manifest,
) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir)?;
    let mut manifest = manifest.clone();
    manifest.format = MANIFEST_FORMAT.into();
    manifest.frozen = embed_frozen(dir, &manifest.frozen)?;
    save_tensors_atomic(&dir.join(WEIGHTS_FILE), weights)?;
    write_bytes_atomic(&dir.join(CONFIG_FILE), cfg.to_json()?.as_bytes())?;
    manifest.hashes = BTreeMap::new();
    manifest
        .hashes
        .insert(WEIGHTS_FILE.into(), sha256_file(&dir.join(WEIGHTS_FILE))?);
    if let Some(wm) = &manifest.frozen.world_model {
        if wm.is_relative() {
            manifest
                .hashes
                .insert(rel_key(wm), sha256_file(&dir.join(wm))?);
        }
    }
    write_manifest(dir, &manifest)
}

fn rel_key(p: &Path) -> String {
    p.components()
        .map(|c| c.as_os_str().to_string_lossy().into_owned())
        .collect::<Vec<_>>()
        .join("/")
}

fn write_manifest(dir: &Path, manifest: &Manifest) -> anyhow::Result<()> {
    write_bytes_atomic(
        &dir.join(MANIFEST_FILE),
        serde_json::to_string_pretty(manifest)?.as_bytes(),
    )
}

/// Record (or refresh) the SHA-256 of `rel` (a file inside checkpoint `dir`) in its manifest,
/// e.g. the trainer's `optimizer.safetensors`, or a file rewritten on purpose.
pub fn record_hash(dir: &Path, rel: &str) -> anyhow::Result<()> {
    let mut m = read_manifest(dir)?;
    m.hashes
        .insert(rel.into(), sha256_file(&dir.join(Path::new(rel)))?);
    write_manifest(dir, &m)
}

/// Verify every file whose hash the manifest of `dir` records and that is present (a missing
/// one is reported where it is needed); the error names the file.
pub fn verify_hashes(dir: &Path, manifest: &Manifest) -> anyhow::Result<()> {
    verify_hashes_where(dir, manifest, |_| true)
}

/// [`verify_hashes`] for the recorded files whose relative path satisfies `keep` (loading a
/// policy verifies what it reads, not the trainer's optimizer state).
pub fn verify_hashes_where(
    dir: &Path,
    manifest: &Manifest,
    keep: impl Fn(&str) -> bool,
) -> anyhow::Result<()> {
    for (rel, h) in manifest.hashes.iter().filter(|(rel, _)| keep(rel)) {
        let rp = Path::new(rel);
        if rp.is_absolute() || rp.components().any(|c| c == Component::ParentDir) {
            anyhow::bail!(
                "checkpoint {}: {MANIFEST_FILE} records a hash for `{rel}`, outside the checkpoint directory",
                dir.display()
            );
        }
        let p = dir.join(rp);
        if p.exists() {
            verify_hash(&p, h)?;
        }
    }
    Ok(())
}

/// Hard-link `src` to `dst` (replacing `dst`), or copy it where a link is impossible (another
/// file system, a file system without links).
pub fn link_or_copy(src: &Path, dst: &Path) -> anyhow::Result<()> {
    if dst.exists() {
        std::fs::remove_file(dst)
            .map_err(|e| anyhow::anyhow!("cannot replace {}: {e}", dst.display()))?;
    }
    if std::fs::hard_link(src, dst).is_err() {
        std::fs::copy(src, dst).map_err(|e| {
            anyhow::anyhow!("cannot copy {} to {}: {e}", src.display(), dst.display())
        })?;
    }
    Ok(())
}

/// Put the frozen world model of `frozen` into `dir/`[`FROZEN_WORLD_MODEL_DIR`]: its weights
/// and, when there is one beside them, the `config.json` of the run that trained them (both
/// hard-linked, copied where a link is impossible). Returns the sources with the world-model
/// path relative to `dir`. Backbone files stay referenced by path (a pretrained 7B backbone is
/// not copied into every checkpoint).
pub fn embed_frozen(dir: &Path, frozen: &FrozenSources) -> anyhow::Result<FrozenSources> {
    let mut out = frozen.clone();
    let Some(src) = &frozen.world_model else {
        return Ok(out);
    };
    let rel = Path::new(FROZEN_WORLD_MODEL_DIR).join(FROZEN_WORLD_MODEL_FILE);
    let dst = dir.join(&rel);
    if !src.is_file() {
        anyhow::bail!(
            "cannot embed the frozen world model into {}: {} is missing",
            dir.display(),
            src.display()
        );
    }
    let same = matches!(
        (std::fs::canonicalize(src), std::fs::canonicalize(&dst)),
        (Ok(a), Ok(b)) if a == b
    );
    if !same {
        std::fs::create_dir_all(dst.parent().unwrap_or(dir))?;
        link_or_copy(src, &dst)?;
        let cfg = src.with_file_name(CONFIG_FILE);
        if cfg.is_file() {
            link_or_copy(&cfg, &dst.with_file_name(CONFIG_FILE))?;
        }
    }
    out.world_model = Some(rel);
    Ok(out)
}

/// A frozen file the manifest of checkpoint `dir` names, resolved (relative paths against
/// `dir`); the error names the missing file.
fn resolve_frozen(dir: &Path, path: &Path, what: &str) -> anyhow::Result<PathBuf> {
    let p = if path.is_absolute() {
        path.to_path_buf()
    } else {
        dir.join(path)
    };
    if !p.exists() {
        anyhow::bail!(
            "checkpoint {}: the frozen {what} weights {} named in {MANIFEST_FILE} are missing{}",
            dir.display(),
            p.display(),
            if path.is_absolute() {
                " (a checkpoint written before the frozen weights were embedded points at the run that trained them: restore that file there)"
            } else {
                ""
            }
        );
    }
    require_regular_file(&p)?;
    Ok(p)
}

/// Refuse a world-model path that leaves checkpoint `dir`: a relative path with `..`, or an
/// absolute one outside a `pearl-checkpoint-v1` manifest.
fn confine_world_model(dir: &Path, format: &str, path: &Path) -> anyhow::Result<()> {
    if path.is_absolute() {
        if format != MANIFEST_FORMAT_V1 {
            anyhow::bail!(
                "checkpoint {}: {MANIFEST_FILE} ({format}) names the world model by the absolute path {}; only {MANIFEST_FORMAT_V1} manifests may",
                dir.display(),
                path.display()
            );
        }
    } else if path.components().any(|c| c == Component::ParentDir) {
        anyhow::bail!(
            "checkpoint {}: the world-model path {} in {MANIFEST_FILE} leaves the checkpoint directory",
            dir.display(),
            path.display()
        );
    }
    Ok(())
}

/// Load a safetensors file of a checkpoint into `store`, refusing NaN or infinite values.
fn load_checked(store: &ParamStore, path: &Path, dev: &Device) -> anyhow::Result<()> {
    require_regular_file(path)?;
    let t = load_tensors(path, dev)?;
    check_finite(path, &t)?;
    store.load_tensors(t);
    Ok(())
}

pub fn read_config(dir: &Path) -> anyhow::Result<PearlConfig> {
    let p = dir.join(CONFIG_FILE);
    let s = std::fs::read_to_string(&p)
        .map_err(|e| anyhow::anyhow!("cannot read {}: {e}", p.display()))?;
    PearlConfig::from_json(&s).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))
}

pub fn read_manifest(dir: &Path) -> anyhow::Result<Manifest> {
    let p = dir.join(MANIFEST_FILE);
    let s = std::fs::read_to_string(&p)
        .map_err(|e| anyhow::anyhow!("cannot read {}: {e}", p.display()))?;
    serde_json::from_str(&s).map_err(|e| anyhow::anyhow!("{}: invalid manifest: {e}", p.display()))
}

/// The first path (`a.b.c`) where two JSON values differ.
pub fn first_difference(
    a: &serde_json::Value,
    b: &serde_json::Value,
    path: &str,
) -> Option<String> {
    use serde_json::Value::Object;
    match (a, b) {
        (Object(x), Object(y)) => {
            let mut keys: Vec<&String> = x.keys().chain(y.keys()).collect();
            keys.sort();
            keys.dedup();
            keys.into_iter().find_map(|k| {
                let p = if path.is_empty() {
                    k.clone()
                } else {
                    format!("{path}.{k}")
                };
                match (x.get(k), y.get(k)) {
                    (Some(u), Some(v)) => first_difference(u, v, &p),
                    _ => Some(p),
                }
            })
        }
        _ if a != b => Some(if path.is_empty() {
            "<root>".into()
        } else {
            path.into()
        }),
        _ => None,
    }
}

/// Refuse a checkpoint whose config differs from `expected`, naming the first field.
pub fn check_config(
    found: &PearlConfig,
    expected: &PearlConfig,
    source: &Path,
) -> anyhow::Result<()> {
    let (a, b) = (
        serde_json::to_value(found)?,
        serde_json::to_value(expected)?,
    );
    if let Some(field) = first_difference(&a, &b, "") {
        anyhow::bail!(
            "checkpoint {} does not match the requested config: `{field}` differs ({} vs {})",
            source.display(),
            pointer(&a, &field),
            pointer(&b, &field)
        );
    }
    Ok(())
}

fn pointer(v: &serde_json::Value, dotted: &str) -> String {
    let p = format!("/{}", dotted.replace('.', "/"));
    v.pointer(&p)
        .map(|x| x.to_string())
        .unwrap_or_else(|| "absent".into())
}

/// A loaded policy and the store holding its parameters.
pub struct Loaded {
    pub cfg: PearlConfig,
    pub manifest: Manifest,
    pub store: ParamStore,
    pub policy: PearlPolicy,
}

/// Load a checkpoint directory. `trainable` selects the `Var`s (e.g. `trainable_rl`);
/// `expected` (if given) must equal the stored config.
pub fn load(
    dir: &Path,
    expected: Option<&PearlConfig>,
    trainable: impl Fn(&str) -> bool + Send + Sync + 'static,
    dtype: DType,
    dev: &Device,
) -> anyhow::Result<Loaded> {
    let cfg = read_config(dir)?;
    if let Some(e) = expected {
        check_config(&cfg, e, dir)?;
    }
    let mut manifest = read_manifest(dir)?;
    if let Some(wm) = &manifest.frozen.world_model {
        confine_world_model(dir, &manifest.format, wm)?;
    }
    let world_model = manifest.frozen.world_model.clone();
    verify_hashes_where(dir, &manifest, |rel| {
        rel == WEIGHTS_FILE || world_model.as_deref().is_some_and(|w| Path::new(rel) == w)
    })?;
    manifest.frozen.backbone = manifest
        .frozen
        .backbone
        .iter()
        .map(|f| resolve_frozen(dir, f, "backbone"))
        .collect::<anyhow::Result<_>>()?;
    manifest.frozen.world_model = manifest
        .frozen
        .world_model
        .as_deref()
        .map(|f| resolve_frozen(dir, f, "world-model"))
        .transpose()?;
    let store = ParamStore::new(manifest.frozen.init_seed, trainable);
    for f in &manifest.frozen.backbone {
        load_checked(&store, f, dev)?;
    }
    if let Some(f) = &manifest.frozen.world_model {
        load_checked(&store, f, dev)?;
    }
    let weights = dir.join(WEIGHTS_FILE);
    load_checked(&store, &weights, dev)?;
    let policy = PearlPolicy::new(&cfg, store.vb(dtype, dev))?;
    let src = weights.display().to_string();
    store.require_loaded(crate::params::sft_rule(&cfg), &src)?;
    if let Some(f) = &manifest.frozen.world_model {
        store.require_loaded(|n| n.starts_with("world_model."), &f.display().to_string())?;
    }
    Ok(Loaded {
        cfg,
        manifest,
        store,
        policy,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn differences_are_named() {
        let a = serde_json::json!({"x": {"y": 1, "z": [1, 2]}});
        let b = serde_json::json!({"x": {"y": 1, "z": [1, 3]}});
        assert_eq!(first_difference(&a, &b, "").as_deref(), Some("x.z"));
        assert_eq!(first_difference(&a, &a, ""), None);
    }
}
