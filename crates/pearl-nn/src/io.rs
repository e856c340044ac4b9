//! Atomic file writes for checkpoints: write a temporary file in the destination's directory,
//! `fsync` it, then `rename` it over the destination. A crash leaves either the old file or the
//! new one, never a torn file.

use std::collections::HashMap;
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use anyhow::{Context, Result};
use candle_core::{Device, Tensor};
use serde::de::DeserializeOwned;
use serde::Serialize;

static COUNTER: AtomicU64 = AtomicU64::new(0);

/// A temporary path next to `path` (same directory, so `rename` stays on one file system).
fn temp_path(path: &Path) -> Result<PathBuf> {
    let name = path
        .file_name()
        .with_context(|| format!("`{}` has no file name", path.display()))?
        .to_string_lossy()
        .into_owned();
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    Ok(path.with_file_name(format!(".{name}.tmp-{}-{n}", std::process::id())))
}

fn parent_dir(path: &Path) -> Option<&Path> {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => Some(p),
        _ => None,
    }
}

/// Run `write` on a temporary file, then move it to `path` atomically. Creates missing parent
/// directories. The temporary file is removed when anything fails.
fn commit_atomic(path: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    if let Some(dir) = parent_dir(path) {
        fs::create_dir_all(dir)
            .with_context(|| format!("cannot create directory `{}`", dir.display()))?;
    }
    let tmp = temp_path(path)?;
    let res = (|| -> Result<()> {
        write(&tmp)?;
        fs::File::open(&tmp)
            .and_then(|f| f.sync_all())
            .with_context(|| format!("cannot sync `{}`", tmp.display()))?;
        fs::rename(&tmp, path)
            .with_context(|| format!("cannot move `{}` to `{}`", tmp.display(), path.display()))?;
        Ok(())
    })();
    if res.is_err() {
        let _ = fs::remove_file(&tmp);
        return res;
    }
    // Make the rename itself durable (best effort: not every platform can open a directory).
    if let Some(dir) = parent_dir(path) {
        if let Ok(d) = fs::File::open(dir) {
            let _ = d.sync_all();
        }
    }
    Ok(())
}

/// Write raw bytes to `path` atomically.
pub fn write_bytes_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    commit_atomic(path, |tmp| {
        let mut f =
            fs::File::create(tmp).with_context(|| format!("cannot create `{}`", tmp.display()))?;
        f.write_all(bytes)
            .with_context(|| format!("cannot write `{}`", tmp.display()))?;
        Ok(())
    })
}

/// Save named tensors as a safetensors file at `path`, atomically.
pub fn save_tensors_atomic(path: &Path, tensors: &HashMap<String, Tensor>) -> Result<()> {
    commit_atomic(path, |tmp| {
        candle_core::safetensors::save(tensors, tmp)
            .with_context(|| format!("cannot write safetensors file `{}`", path.display()))
    })
}

/// Serialise `value` as pretty JSON at `path`, atomically.
pub fn write_json_atomic(path: &Path, value: &impl Serialize) -> Result<()> {
    let mut bytes = serde_json::to_vec_pretty(value)
        .with_context(|| format!("cannot serialise JSON for `{}`", path.display()))?;
    bytes.push(b'\n');
    write_bytes_atomic(path, &bytes)
}

/// Load a safetensors file; the error names the file.
pub fn load_tensors(path: &Path, dev: &Device) -> Result<HashMap<String, Tensor>> {
    candle_core::safetensors::load(path, dev)
        .with_context(|| format!("cannot read safetensors file `{}`", path.display()))
}

/// Read a JSON file into `T`; the error names the file.
pub fn read_json<T: DeserializeOwned>(path: &Path) -> Result<T> {
    let bytes = fs::read(path).with_context(|| format!("cannot read `{}`", path.display()))?;
    serde_json::from_slice(&bytes).with_context(|| format!("invalid JSON in `{}`", path.display()))
}

/// SHA-256 of the file at `path`, lower-case hex; refuses anything but a regular file.
pub fn sha256_file(path: &Path) -> Result<String> {
    use sha2::{Digest, Sha256};
    use std::io::Read;
    require_regular_file(path)?;
    let mut f =
        fs::File::open(path).with_context(|| format!("cannot read `{}`", path.display()))?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f
            .read(&mut buf)
            .with_context(|| format!("cannot read `{}`", path.display()))?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(h.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

/// Refuse `path` unless it is a regular file (following links): no device, FIFO or directory.
pub fn require_regular_file(path: &Path) -> Result<()> {
    let m = fs::metadata(path).with_context(|| format!("cannot read `{}`", path.display()))?;
    if !m.is_file() {
        anyhow::bail!("`{}` is not a regular file", path.display());
    }
    Ok(())
}

/// Check that the file at `path` has the SHA-256 `expected` (as [`sha256_file`] writes it).
pub fn verify_hash(path: &Path, expected: &str) -> Result<()> {
    let found = sha256_file(path)?;
    if !found.eq_ignore_ascii_case(expected) {
        anyhow::bail!(
            "checkpoint file `{}` does not match its recorded hash: corrupted or modified \
             (sha256 {found}, recorded {expected})",
            path.display()
        );
    }
    Ok(())
}

/// Refuse any NaN or infinity in the floating-point tensors of `tensors` (read from `path`);
/// the error names the tensor and the file.
pub fn check_finite(path: &Path, tensors: &HashMap<String, Tensor>) -> Result<()> {
    let mut names: Vec<&String> = tensors.keys().collect();
    names.sort();
    for name in names {
        let t = &tensors[name];
        if !t.dtype().is_float() || t.elem_count() == 0 {
            continue;
        }
        // `t - t` is 0 where `t` is finite and NaN where it is NaN or infinite.
        let s = t
            .to_dtype(candle_core::DType::F32)
            .and_then(|f| f.sub(&f))
            .and_then(|d| d.sum_all())
            .and_then(|d| d.to_scalar::<f32>())
            .with_context(|| format!("cannot check tensor `{name}` of `{}`", path.display()))?;
        if !s.is_finite() {
            anyhow::bail!(
                "tensor `{name}` in `{}` holds NaN or infinite values",
                path.display()
            );
        }
    }
    Ok(())
}

/// Make the entries of directory `dir` durable (best effort where a directory cannot be opened).
pub fn sync_dir(dir: &Path) -> Result<()> {
    #[cfg(unix)]
    fs::File::open(dir)
        .and_then(|d| d.sync_all())
        .with_context(|| format!("cannot sync directory `{}`", dir.display()))?;
    #[cfg(not(unix))]
    let _ = dir;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::DType;

    #[test]
    fn tensors_and_json_round_trip_without_leftovers() -> Result<()> {
        let dir = tempfile::tempdir()?;
        let p = dir.path().join("sub/ckpt.safetensors");
        let mut m = HashMap::new();
        m.insert(
            "a.weight".to_string(),
            Tensor::arange(0f32, 6.0, &Device::Cpu)?.reshape((2, 3))?,
        );
        m.insert(
            "meta.step".to_string(),
            Tensor::from_slice(&[7.0f64], 1, &Device::Cpu)?,
        );
        save_tensors_atomic(&p, &m)?;
        // Overwrite in place.
        save_tensors_atomic(&p, &m)?;
        let back = load_tensors(&p, &Device::Cpu)?;
        assert_eq!(
            back["a.weight"].to_vec2::<f32>()?,
            vec![vec![0., 1., 2.], vec![3., 4., 5.]]
        );
        assert_eq!(back["meta.step"].dtype(), DType::F64);
        let j = dir.path().join("sub/state.json");
        write_json_atomic(&j, &serde_json::json!({"step": 3, "lr": 1e-4}))?;
        let v: serde_json::Value = read_json(&j)?;
        assert_eq!(v["step"], 3);
        let names: Vec<String> = fs::read_dir(dir.path().join("sub"))?
            .map(|e| e.map(|e| e.file_name().to_string_lossy().into_owned()))
            .collect::<std::io::Result<_>>()?;
        assert_eq!(names.len(), 2, "temporary files left behind: {names:?}");
        Ok(())
    }

    #[test]
    fn sha256_matches_the_test_vector_and_refuses_devices() -> Result<()> {
        let dir = tempfile::tempdir()?;
        let p = dir.path().join("abc");
        fs::write(&p, b"abc")?;
        let h = sha256_file(&p)?;
        assert_eq!(
            h,
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
        verify_hash(&p, &h)?;
        fs::write(&p, b"abd")?;
        let e = verify_hash(&p, &h).unwrap_err().to_string();
        assert!(e.contains("does not match its recorded hash"), "{e}");
        #[cfg(unix)]
        {
            let e = sha256_file(Path::new("/dev/zero")).unwrap_err().to_string();
            assert!(e.contains("not a regular file"), "{e}");
        }
        Ok(())
    }

    #[test]
    fn non_finite_tensors_are_named() -> Result<()> {
        let mut m = HashMap::new();
        m.insert(
            "ok".to_string(),
            Tensor::from_slice(&[1f32, 2.0], 2, &Device::Cpu)?,
        );
        check_finite(Path::new("f.safetensors"), &m)?;
        m.insert(
            "bad".to_string(),
            Tensor::from_slice(&[1f32, f32::INFINITY], 2, &Device::Cpu)?,
        );
        let e = check_finite(Path::new("f.safetensors"), &m)
            .unwrap_err()
            .to_string();
        assert!(e.contains("`bad`") && e.contains("f.safetensors"), "{e}");
        Ok(())
    }

    #[test]
    fn errors_name_the_file() {
        let e = load_tensors(Path::new("/nonexistent/x.safetensors"), &Device::Cpu).unwrap_err();
        assert!(format!("{e:#}").contains("/nonexistent/x.safetensors"));
        let e = read_json::<serde_json::Value>(Path::new("/nonexistent/y.json")).unwrap_err();
        assert!(format!("{e:#}").contains("/nonexistent/y.json"));
    }
}
