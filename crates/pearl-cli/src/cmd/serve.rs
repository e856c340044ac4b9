//! `pearl serve`: the policy behind openpi's websocket protocol and OFT's `POST /act`.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;
use candle_core::{DType, Device, Tensor};
use clap::Args;
use pearl_data::augment::{center_crop, ImageF32};
use pearl_data::tokenize::{build_word_level, openvla_prompt, PromptTokenizer};
use pearl_data::BoundsQ99;
use pearl_model::checkpoint::{self, STATS_FILE, TOKENIZER_FILE};
use pearl_model::params::trainable_sft;
use pearl_model::{ForwardOptions, PearlConfig, PearlPolicy, PolicyInput};
use pearl_nn::rng::Rng;
use pearl_nn::store::ParamStore;
use pearl_serve::{PolicyRunner, ServerConfig, ServerMetadata};

#[derive(Args, Clone)]
pub struct ServeArgs {
    /// A Pearl checkpoint directory (a run's `checkpoint/`, or the run directory itself).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Preset for `--random-init`.
    #[arg(long, default_value = "small")]
    pub preset: String,
    /// Serve freshly initialised weights (tests, protocol checks).
    #[arg(long)]
    pub random_init: bool,
    /// Action dimension for `--random-init` (LIBERO 7, Meta-World 4).
    #[arg(long)]
    pub action_dim: Option<usize>,
    /// State dimension for `--random-init` (LIBERO 8, Meta-World 4).
    #[arg(long)]
    pub state_dim: Option<usize>,
    #[arg(long, default_value = "127.0.0.1")]
    pub host: String,
    #[arg(long, default_value_t = 8000)]
    pub port: u16,
    /// Refinement rounds K (default: the checkpoint's).
    #[arg(long)]
    pub k: Option<usize>,
    /// Seed of the plan noise and rollout template (the same observation gives the same chunk).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Longest wait for more requests to batch, in milliseconds.
    #[arg(long, default_value_t = 2)]
    pub batch_wait_ms: u64,
    #[arg(long, default_value_t = 8)]
    pub max_batch: usize,
    /// Largest request in bytes.
    #[arg(long, default_value_t = 8 << 20)]
    pub max_request_bytes: usize,
    /// Idle connection timeout in seconds.
    #[arg(long, default_value_t = 120)]
    pub idle_timeout_s: u64,
}

/// PearlVLA as a `PolicyRunner`: preprocessing, normalisation, the forward, un-normalisation.
pub struct PearlRunner {
    pub policy: PearlPolicy,
    pub cfg: PearlConfig,
    pub tokenizer: PromptTokenizer,
    pub proprio_norm: BoundsQ99,
    pub action_norm: BoundsQ99,
    pub k: usize,
    pub seed: u64,
    pub bos_id: u32,
    pub device: Device,
}

fn camera_name(key: &str) -> String {
    key.rsplit(['.', '/']).next().unwrap_or(key).to_string()
}

impl PearlRunner {
    pub fn load(a: &ServeArgs) -> anyhow::Result<Self> {
        let device = Device::Cpu;
        let (policy, cfg, tokenizer, norms) = if let Some(dir) = &a.checkpoint {
            let dir = checkpoint::resolve_dir(dir);
            let loaded = checkpoint::load(&dir, None, |_| false, DType::F32, &device)?;
            let tok = PromptTokenizer::word_level(dir.join(TOKENIZER_FILE))
                .or_else(|_| PromptTokenizer::openvla(dir.join(TOKENIZER_FILE)))
                .with_context(|| format!("no usable tokenizer.json in {}", dir.display()))?;
            let norms = pearl_data::stats::normalizers_from_oft_file(&dir.join(STATS_FILE))?;
            (loaded.policy, loaded.cfg, tok, norms)
        } else if a.random_init {
            let mut cfg = PearlConfig::preset(&a.preset)?;
            cfg = cfg.clone().with_dims(
                a.action_dim.unwrap_or(cfg.action_head.action_dim),
                a.state_dim.unwrap_or(cfg.proprio.state_dim),
            );
            let dir = tempfile_dir()?;
            let tok_path = dir.join(TOKENIZER_FILE);
            let words = [
                "pick up the object and place it in the basket".to_string(),
                "push the puck to the goal".to_string(),
            ];
            build_word_level(&words, &openvla_prompt("{instruction}"), &tok_path)?;
            let tok = PromptTokenizer::word_level(&tok_path)?;
            cfg = cfg.with_vocab(tok.vocab_size());
            cfg.backbone.llm.bos_token_id = tok.inner().token_to_id("[BOS]").unwrap_or(2);
            let store = ParamStore::new(a.seed, trainable_sft);
            let policy = PearlPolicy::new(&cfg, store.vb(DType::F32, &device))?;
            let (pd, ad) = (cfg.proprio.state_dim, cfg.action_head.action_dim);
            let id = |d: usize| BoundsQ99::new(vec![-1.0; d], vec![1.0; d], vec![true; d]);
            (policy, cfg, tok, (id(pd)?, id(ad)?))
        } else {
            anyhow::bail!("give --checkpoint DIR or --random-init");
        };
        let k = a.k.unwrap_or(cfg.refine.k);
        if k > cfg.refine.timesteps.len() {
            anyhow::bail!(
                "--k {k} exceeds the {} residual timesteps of this checkpoint",
                cfg.refine.timesteps.len()
            );
        }
        let bos_id = cfg.backbone.llm.bos_token_id;
        Ok(Self {
            policy,
            cfg,
            tokenizer,
            proprio_norm: norms.0,
            action_norm: norms.1,
            k,
            seed: a.seed,
            bos_id,
            device,
        })
    }

    fn images_tensor(&self, batch: &[pearl_serve::PolicyInput]) -> anyhow::Result<Tensor> {
        let s = self.cfg.image_size;
        let cams = self.cfg.cameras.len();
        let mut data = Vec::with_capacity(batch.len() * cams * 3 * s * s);
        for item in batch {
            if item.images.len() != cams {
                anyhow::bail!("expected {cams} camera images, got {}", item.images.len());
            }
            for im in &item.images {
                let rgb =
                    image::RgbImage::from_raw(im.width as u32, im.height as u32, im.data.clone())
                        .ok_or_else(|| {
                        anyhow::anyhow!("image buffer does not match {}x{}", im.width, im.height)
                    })?;
                // OFT's evaluation preprocessing: the 90%-area centre crop resized back.
                let f = center_crop(&ImageF32::from_rgb(&rgb, s), 0.9);
                data.extend_from_slice(&f.data);
            }
        }
        Ok(Tensor::from_vec(
            data,
            (batch.len(), cams, 3, s, s),
            &self.device,
        )?)
    }
}

fn tempfile_dir() -> anyhow::Result<PathBuf> {
    let d = std::env::temp_dir().join(format!("pearl-serve-{}", std::process::id()));
    std::fs::create_dir_all(&d)?;
    Ok(d)
}

impl PolicyRunner for PearlRunner {
    fn metadata(&self) -> ServerMetadata {
        ServerMetadata {
            action_horizon: self.cfg.action_head.horizon,
            action_dim: self.cfg.action_head.action_dim,
            k: self.k,
            state_dim: self.cfg.proprio.state_dim,
            history: self.cfg.proprio.history,
            image_size: self.cfg.image_size,
            cameras: self.cfg.cameras.iter().map(|c| camera_name(c)).collect(),
            model: format!("pearlvla-{}", self.cfg.preset),
        }
    }

    fn infer_batch(
        &self,
        batch: &[pearl_serve::PolicyInput],
    ) -> anyhow::Result<Vec<Vec<Vec<f32>>>> {
        let (p, d) = (self.cfg.proprio.history, self.cfg.proprio.state_dim);
        let mut hist = Vec::with_capacity(batch.len() * p * d);
        let mut rows = Vec::with_capacity(batch.len());
        for item in batch {
            for h in &item.history {
                let mut x = h.clone();
                self.proprio_norm.normalize(&mut x)?;
                hist.extend(x);
            }
            rows.push(self.tokenizer.encode(&item.prompt)?);
        }
        let proprio = Tensor::from_vec(hist, (batch.len(), p, d), &self.device)?;
        let input = PolicyInput::from_prompt_rows(
            self.images_tensor(batch)?,
            proprio,
            &rows,
            self.bos_id,
            self.tokenizer.pad_id(),
        )?;
        let mut rng = Rng::new(self.seed);
        let out = self.policy.forward(
            &input,
            ForwardOptions {
                k: self.k,
                train: false,
                plan_noise: true,
            },
            &mut rng,
        )?;
        let acts = out.actions.to_vec3::<f32>()?;
        acts.into_iter()
            .map(|chunk| {
                chunk
                    .into_iter()
                    .map(|mut a| {
                        self.action_norm.unnormalize(&mut a)?;
                        Ok(a)
                    })
                    .collect()
            })
            .collect()
    }
}

pub fn run(a: ServeArgs) -> anyhow::Result<()> {
    let runner = Arc::new(PearlRunner::load(&a)?);
    let cfg = ServerConfig {
        batch_wait: std::time::Duration::from_millis(a.batch_wait_ms),
        max_batch: a.max_batch.max(1),
        max_request_bytes: a.max_request_bytes,
        idle_timeout: std::time::Duration::from_secs(a.idle_timeout_s.max(1)),
        ..ServerConfig::default()
    };
    let rt = tokio::runtime::Runtime::new()?;
    rt.block_on(async move {
        let listener = tokio::net::TcpListener::bind((a.host.as_str(), a.port))
            .await
            .with_context(|| format!("cannot listen on {}:{}", a.host, a.port))?;
        eprintln!(
            "pearl serve: listening on {} (K = {})",
            listener.local_addr()?,
            runner.k
        );
        pearl_serve::serve(runner, cfg, listener).await
    })
}
