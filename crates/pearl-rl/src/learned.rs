//! `LearnedScorer`: a small in-project progress/success model, the CPU default behind
//! [`RewardScorer`] where Robometer-4B (the reward model the paper's CRG-PRL uses, a 4B VLM
//! that needs a GPU) is not available.
//!
//! Architecture (weights named via `vb.pp`):
//! - `frame_encoder.conv{i}`: 2x2 stride-2 convs + SiLU over each frame (resized to
//!   `image_size`; weights in PyTorch `Conv2d` layout `(out, in, 2, 2)`, computed as
//!   patchify + matmul so the backward pass is cheap on CPU), flattened (keeps *where* things
//!   are) -> `frame_encoder.proj` -> `dim`;
//! - `text.film`: a hashed bag of words of the instruction (`text_buckets`, L2-normalised)
//!   -> FiLM `(1 + gamma) * x + beta` on every frame token, and `text.token`: the same bag
//!   projected to a prefix token every frame attends to;
//! - sinusoidal frame-index embedding, `temporal.{i}` causal pre-LN transformer blocks over the
//!   ordered frames (frame `t` sees frames `<= t`, like Robometer's per-frame progress token),
//!   `temporal.norm`;
//! - `progress_head` (sigmoid, in [0, 1]) and `success_head` (logit; sigmoid at scoring).
//!
//! Training data recipe ([`recipe`]): positives are ordered demo frames with progress `t / (T-1)`
//! and success 1 where `t / (T-1) >= 1 - success_tail`; negatives are (a) frames of another
//! task's episode with this task's instruction (progress 0, success 0), (b) reversed order
//! (progress "rewound" to each shown frame's own `t / (T-1)`, or 0; success 0), (c) shuffled
//! order (progress 0, success 0). The dataset loop is the caller's; [`LearnedScorer::loss`]
//! and [`LearnedScorer::train_step`] are the pieces it calls.

use candle_core::{DType, Device, Module, Tensor, D};
use candle_nn::{Init, Optimizer, VarBuilder};
use pearl_nn::linear::Linear;
use pearl_nn::norm::LayerNorm;
use pearl_nn::transformer::EncoderBlock;
use serde::{Deserialize, Serialize};

use crate::reward::{FrameRgb, FrameScores, RewardScorer};

/// Weights of a trained scorer inside its run directory (`pearl train-reward`).
pub const SCORER_FILE: &str = "scorer.safetensors";
/// Its [`LearnedScorerConfig`] as JSON.
pub const SCORER_CONFIG_FILE: &str = "scorer_config.json";

/// Shape of the learned scorer.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct LearnedScorerConfig {
    /// Frames are resized (nearest neighbour) to `image_size x image_size`.
    pub image_size: usize,
    /// Output channels of each 2x2 stride-2 conv (`image_size` must be divisible by
    /// `2^channels.len()`).
    pub channels: Vec<usize>,
    pub dim: usize,
    pub heads: usize,
    pub layers: usize,
    /// Hash buckets of the instruction's bag of words.
    pub text_buckets: usize,
    /// Weight of the success BCE against the progress MSE.
    pub success_weight: f64,
}

impl Default for LearnedScorerConfig {
    fn default() -> Self {
        Self::small()
    }
}

impl LearnedScorerConfig {
    /// Tests and quick CPU runs: 16 px frames, two convs, 32-d tokens, one causal block.
    pub fn small() -> Self {
        Self {
            image_size: 16,
            channels: vec![8, 16],
            dim: 32,
            heads: 2,
            layers: 1,
            text_buckets: 256,
            success_weight: 1.0,
        }
    }

    /// A larger CPU default for LIBERO-sized frames (64 px).
    pub fn base() -> Self {
        Self {
            image_size: 64,
            channels: vec![16, 32, 64, 64],
            dim: 128,
            heads: 4,
            layers: 2,
            text_buckets: 4096,
            success_weight: 1.0,
        }
    }

    fn spatial_out(&self) -> usize {
        self.image_size >> self.channels.len()
    }

    pub fn validate(&self) -> anyhow::Result<()> {
        if self.image_size == 0
            || self.channels.is_empty()
            || self.dim == 0
            || self.text_buckets == 0
        {
            anyhow::bail!(
                "LearnedScorerConfig: image_size, channels, dim and text_buckets must be non-empty"
            );
        }
        if self.channels.len() >= usize::BITS as usize
            || !self.image_size.is_multiple_of(1 << self.channels.len())
        {
            anyhow::bail!(
                "LearnedScorerConfig: image_size {} must be divisible by 2^{} (one halving per conv)",
                self.image_size,
                self.channels.len()
            );
        }
        if self.heads == 0 || !self.dim.is_multiple_of(self.heads) || !self.dim.is_multiple_of(2) {
            anyhow::bail!(
                "LearnedScorerConfig: dim {} must be even and divisible by heads {}",
                self.dim,
                self.heads
            );
        }
        Ok(())
    }
}

/// Hashed bag of words (lower-cased alphanumeric words, FNV-1a into `buckets`), L2-normalised.
pub fn bag_of_words(text: &str, buckets: usize) -> Vec<f32> {
    let mut v = vec![0f32; buckets.max(1)];
    for w in text
        .split(|c: char| !c.is_alphanumeric())
        .filter(|w| !w.is_empty())
    {
        let h = pearl_nn::rng::fnv1a(w.to_lowercase().as_bytes());
        let nb = v.len() as u64;
        v[(h % nb) as usize] += 1.0;
    }
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    if n > 0.0 {
        v.iter_mut().for_each(|x| *x /= n);
    }
    v
}

/// One frame as `(3, s, s)` values in `[-0.5, 0.5]` (nearest-neighbour resize), CHW order.
pub fn frame_pixels(f: &FrameRgb, s: usize) -> anyhow::Result<Vec<f32>> {
    f.check()?;
    let mut out = vec![0f32; 3 * s * s];
    for y in 0..s {
        let sy = (((y as f64 + 0.5) * f.height as f64 / s as f64) as usize).min(f.height - 1);
        for x in 0..s {
            let sx = (((x as f64 + 0.5) * f.width as f64 / s as f64) as usize).min(f.width - 1);
            for c in 0..3 {
                out[c * s * s + y * s + x] = f.at(sy, sx, c) as f32 / 255.0 - 0.5;
            }
        }
    }
    Ok(out)
}

/// A `k x k`, stride-`k` convolution on channels-last `(N, H, W, C)` maps: patchify (reshape +
/// permute) and one matmul. Weight `(out, in, k, k)` (PyTorch `Conv2d` layout), bias `(out,)`.
#[derive(Clone, Debug)]
struct PatchConv {
    weight: Tensor,
    bias: Tensor,
    k: usize,
}

impl PatchConv {
    fn new(c_in: usize, c_out: usize, k: usize, vb: VarBuilder) -> candle_core::Result<Self> {
        let weight = vb.get_with_hints(
            (c_out, c_in, k, k),
            "weight",
            candle_nn::init::DEFAULT_KAIMING_NORMAL,
        )?;
        let bound = 1.0 / ((c_in * k * k) as f64).sqrt();
        let bias = vb.get_with_hints(
            c_out,
            "bias",
            Init::Uniform {
                lo: -bound,
                up: bound,
            },
        )?;
        Ok(Self { weight, bias, k })
    }

    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let (n, h, w, c) = x.dims4()?;
        let k = self.k;
        let (ho, wo) = (h / k, w / k);
        let patches = x
            .reshape((n, ho, k, wo, k, c))?
            .permute((0, 1, 3, 2, 4, 5))?
            .contiguous()?
            .reshape((n * ho * wo, k * k * c))?;
        let c_out = self.weight.dim(0)?;
        // (out, in, kh, kw) -> (out, kh, kw, in) to match the patch layout.
        let w2 = self
            .weight
            .permute((0, 2, 3, 1))?
            .contiguous()?
            .reshape((c_out, k * k * c))?;
        pearl_nn::linear::matmul_t(&patches, &w2)?
            .broadcast_add(&self.bias)?
            .reshape((n, ho, wo, c_out))
    }
}

/// Training targets per frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LabelledSequence {
    pub frames: Vec<FrameRgb>,
    pub instruction: String,
    pub progress: Vec<f32>,
    pub success: Vec<f32>,
}

/// Progress MSE of the best constant predictor (the labels' mean) on `seqs`: the level a scorer
/// that reads nothing from the frames reaches, against which a held-out progress MSE is judged.
pub fn constant_progress_mse(seqs: &[LabelledSequence]) -> f64 {
    let labels: Vec<f64> = seqs
        .iter()
        .flat_map(|s| s.progress.iter().map(|&p| p as f64))
        .collect();
    if labels.is_empty() {
        return 0.0;
    }
    let n = labels.len() as f64;
    let mean = labels.iter().sum::<f64>() / n;
    labels.iter().map(|p| (p - mean).powi(2)).sum::<f64>() / n
}

/// Model inputs (and optional targets) as tensors.
#[derive(Clone, Debug)]
pub struct ScorerBatch {
    /// `(B, T, 3, S, S)`.
    pub frames: Tensor,
    /// `(B, text_buckets)`.
    pub text: Tensor,
    /// `(B, T)` targets, when labelled.
    pub progress: Option<Tensor>,
    pub success: Option<Tensor>,
}

/// Loss of one batch: `total = MSE(progress) + success_weight * BCE(success)`.
#[derive(Clone, Debug)]
pub struct ScorerLoss {
    pub total: Tensor,
    pub progress_mse: f32,
    pub success_bce: f32,
}

/// The small learned progress/success scorer.
#[derive(Clone, Debug)]
pub struct LearnedScorer {
    cfg: LearnedScorerConfig,
    convs: Vec<PatchConv>,
    frame_proj: Linear,
    text_film: Linear,
    text_token: Linear,
    blocks: Vec<EncoderBlock>,
    norm: LayerNorm,
    progress_head: Linear,
    success_head: Linear,
    dtype: DType,
    device: Device,
}

/// Additive causal mask `(T, T)`: 0 on and below the diagonal, -1e9 above.
fn causal_mask(t: usize, dt: DType, dev: &Device) -> candle_core::Result<Tensor> {
    let v: Vec<f32> = (0..t * t)
        .map(|i| if i % t > i / t { -1e9 } else { 0.0 })
        .collect();
    Tensor::from_vec(v, (t, t), dev)?.to_dtype(dt)
}

/// `softplus(z) - y z`, the numerically stable BCE with logits (mean over entries).
fn bce_with_logits(z: &Tensor, y: &Tensor) -> candle_core::Result<Tensor> {
    let sp = (z.relu()? + (z.abs()?.neg()?.exp()? + 1.0)?.log()?)?;
    (sp - (y * z)?)?.mean_all()
}

impl LearnedScorer {
    pub fn new(cfg: LearnedScorerConfig, vb: VarBuilder) -> anyhow::Result<Self> {
        cfg.validate()?;
        let mut convs = vec![];
        let mut c_in = 3;
        for (i, &c) in cfg.channels.iter().enumerate() {
            convs.push(PatchConv::new(
                c_in,
                c,
                2,
                vb.pp(format!("frame_encoder.conv{i}")),
            )?);
            c_in = c;
        }
        let s = cfg.spatial_out();
        let flat = c_in * s * s;
        let blocks = (0..cfg.layers)
            .map(|i| EncoderBlock::new(cfg.dim, cfg.heads, 2, vb.pp(format!("temporal.{i}"))))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Self {
            frame_proj: Linear::new(flat, cfg.dim, true, vb.pp("frame_encoder.proj"))?,
            text_film: Linear::new(cfg.text_buckets, 2 * cfg.dim, true, vb.pp("text.film"))?,
            text_token: Linear::new(cfg.text_buckets, cfg.dim, true, vb.pp("text.token"))?,
            norm: LayerNorm::new(cfg.dim, 1e-5, vb.pp("temporal.norm"))?,
            progress_head: Linear::new(cfg.dim, 1, true, vb.pp("progress_head"))?,
            success_head: Linear::new(cfg.dim, 1, true, vb.pp("success_head"))?,
            convs,
            blocks,
            dtype: vb.dtype(),
            device: vb.device().clone(),
            cfg,
        })
    }

    pub fn config(&self) -> &LearnedScorerConfig {
        &self.cfg
    }

    /// Load a frozen scorer from a `pearl train-reward` run directory.
    pub fn load(run_dir: &std::path::Path, dev: &Device) -> anyhow::Result<Self> {
        let cfg_path = run_dir.join(SCORER_CONFIG_FILE);
        let text = std::fs::read_to_string(&cfg_path).map_err(|e| {
            anyhow::anyhow!(
                "cannot read {} (is {} a `pearl train-reward` run?): {e}",
                cfg_path.display(),
                run_dir.display()
            )
        })?;
        let cfg: LearnedScorerConfig = serde_json::from_str(&text)
            .map_err(|e| anyhow::anyhow!("{}: {e}", cfg_path.display()))?;
        let store = pearl_nn::store::ParamStore::all_frozen(0);
        store.load_safetensors(&run_dir.join(SCORER_FILE), "", dev)?;
        let scorer = Self::new(cfg, store.vb(DType::F32, dev).pp("scorer"))?;
        store.require_loaded(
            |n| n.starts_with("scorer."),
            &run_dir.join(SCORER_FILE).display().to_string(),
        )?;
        Ok(scorer)
    }

    /// `frames` `(B, T, 3, S, S)`, `text` `(B, V)` -> (progress in [0, 1] `(B, T)`,
    /// success logits `(B, T)`). `train == true`: only ops that record a backward pass.
    pub fn forward_t(
        &self,
        frames: &Tensor,
        text: &Tensor,
        train: bool,
    ) -> anyhow::Result<(Tensor, Tensor)> {
        let (b, t, c, h, w) = frames.dims5()?;
        let s = self.cfg.image_size;
        if (c, h, w) != (3, s, s) {
            anyhow::bail!(
                "LearnedScorer: frames must be (B, T, 3, {s}, {s}), got {:?}",
                frames.dims()
            );
        }
        if text.dims() != [b, self.cfg.text_buckets] {
            anyhow::bail!(
                "LearnedScorer: text must be ({b}, {}), got {:?}",
                self.cfg.text_buckets,
                text.dims()
            );
        }
        let dim = self.cfg.dim;
        let mut x = frames
            .reshape((b * t, c, h, w))?
            .permute((0, 2, 3, 1))?
            .contiguous()?;
        for conv in &self.convs {
            x = conv.forward(&x)?.silu()?;
        }
        let x = self
            .frame_proj
            .forward(&x.flatten_from(1)?)?
            .reshape((b, t, dim))?;
        let film = self.text_film.forward(text)?;
        let gamma = (film.narrow(1, 0, dim)? + 1.0)?.unsqueeze(1)?;
        let beta = film.narrow(1, dim, dim)?.unsqueeze(1)?;
        let x = x.broadcast_mul(&gamma)?.broadcast_add(&beta)?;
        let idx: Vec<f32> = (0..t).map(|i| i as f32).collect();
        let pos = pearl_nn::embed::sinusoidal(&idx, dim, 100.0, &self.device)?
            .to_dtype(x.dtype())?
            .unsqueeze(0)?;
        let x = x.broadcast_add(&pos)?;
        // Instruction prefix token (position 0): every frame attends to it.
        let tok = self.text_token.forward(text)?.unsqueeze(1)?;
        let mut x = Tensor::cat(&[&tok, &x], 1)?;
        let mask = causal_mask(t + 1, x.dtype(), &self.device)?;
        for blk in &self.blocks {
            x = blk.forward_t(&x, Some(&mask), train)?;
        }
        let x = self.norm.forward_t(&x.narrow(1, 1, t)?, train)?;
        let progress =
            candle_nn::ops::sigmoid(&self.progress_head.forward(&x)?.squeeze(D::Minus1)?)?;
        let success_logit = self.success_head.forward(&x)?.squeeze(D::Minus1)?;
        Ok((progress, success_logit))
    }

    /// Inputs as tensors (every sample must have the same number of frames).
    pub fn inputs(
        &self,
        frames: &[Vec<FrameRgb>],
        instructions: &[String],
    ) -> anyhow::Result<(Tensor, Tensor)> {
        if frames.len() != instructions.len() || frames.is_empty() {
            anyhow::bail!(
                "LearnedScorer: {} frame sequences and {} instructions (need the same, > 0)",
                frames.len(),
                instructions.len()
            );
        }
        let t = frames[0].len();
        if t == 0 {
            anyhow::bail!("LearnedScorer: sample 0 has no frames");
        }
        let s = self.cfg.image_size;
        let mut px = Vec::with_capacity(frames.len() * t * 3 * s * s);
        for (i, seq) in frames.iter().enumerate() {
            if seq.len() != t {
                anyhow::bail!(
                    "LearnedScorer: sample {i} has {} frames, sample 0 has {t}",
                    seq.len()
                );
            }
            for (j, f) in seq.iter().enumerate() {
                px.extend(
                    frame_pixels(f, s).map_err(|e| anyhow::anyhow!("sample {i} frame {j}: {e}"))?,
                );
            }
        }
        let frames_t =
            Tensor::from_vec(px, (frames.len(), t, 3, s, s), &self.device)?.to_dtype(self.dtype)?;
        let text: Vec<f32> = instructions
            .iter()
            .flat_map(|x| bag_of_words(x, self.cfg.text_buckets))
            .collect();
        let text_t = Tensor::from_vec(
            text,
            (instructions.len(), self.cfg.text_buckets),
            &self.device,
        )?
        .to_dtype(self.dtype)?;
        Ok((frames_t, text_t))
    }

    /// A labelled training batch (same sequence length throughout).
    pub fn batch(&self, seqs: &[LabelledSequence]) -> anyhow::Result<ScorerBatch> {
        let frames: Vec<Vec<FrameRgb>> = seqs.iter().map(|s| s.frames.clone()).collect();
        let instr: Vec<String> = seqs.iter().map(|s| s.instruction.clone()).collect();
        let (f, text) = self.inputs(&frames, &instr)?;
        let t = frames[0].len();
        let mut p = Vec::with_capacity(seqs.len() * t);
        let mut q = Vec::with_capacity(seqs.len() * t);
        for (i, s) in seqs.iter().enumerate() {
            if s.progress.len() != t || s.success.len() != t {
                anyhow::bail!("LearnedScorer: sequence {i} needs {t} progress and success targets");
            }
            p.extend_from_slice(&s.progress);
            q.extend_from_slice(&s.success);
        }
        let p = Tensor::from_vec(p, (seqs.len(), t), &self.device)?.to_dtype(self.dtype)?;
        let q = Tensor::from_vec(q, (seqs.len(), t), &self.device)?.to_dtype(self.dtype)?;
        Ok(ScorerBatch {
            frames: f,
            text,
            progress: Some(p),
            success: Some(q),
        })
    }

    /// `MSE(progress, progress_target) + success_weight * BCE(success_logit, success_target)`
    /// (differentiable; all tensors `(B, T)` targets).
    pub fn loss(
        &self,
        frames: &Tensor,
        text: &Tensor,
        progress_target: &Tensor,
        success_target: &Tensor,
    ) -> anyhow::Result<ScorerLoss> {
        let (p, z) = self.forward_t(frames, text, true)?;
        if progress_target.dims() != p.dims() || success_target.dims() != p.dims() {
            anyhow::bail!(
                "LearnedScorer::loss: targets {:?} / {:?} must be {:?}",
                progress_target.dims(),
                success_target.dims(),
                p.dims()
            );
        }
        let mse = (p - progress_target)?.sqr()?.mean_all()?;
        let bce = bce_with_logits(&z, success_target)?;
        let total = (&mse + (&bce * self.cfg.success_weight)?)?;
        Ok(ScorerLoss {
            progress_mse: mse.to_dtype(DType::F32)?.to_scalar::<f32>()?,
            success_bce: bce.to_dtype(DType::F32)?.to_scalar::<f32>()?,
            total,
        })
    }

    /// [`Self::loss`] of a labelled batch.
    pub fn batch_loss(&self, batch: &ScorerBatch) -> anyhow::Result<ScorerLoss> {
        match (&batch.progress, &batch.success) {
            (Some(p), Some(s)) => self.loss(&batch.frames, &batch.text, p, s),
            _ => anyhow::bail!("LearnedScorer: batch has no targets"),
        }
    }

    /// One optimizer step on a labelled batch; returns the loss before the step.
    pub fn train_step<O: Optimizer>(
        &self,
        opt: &mut O,
        batch: &ScorerBatch,
    ) -> anyhow::Result<ScorerLoss> {
        let l = self.batch_loss(batch)?;
        opt.backward_step(&l.total)?;
        Ok(l)
    }

    /// Per-frame progress and success probabilities of [`Self::inputs`] (inference path).
    pub fn predict(&self, frames: &Tensor, text: &Tensor) -> anyhow::Result<Vec<FrameScores>> {
        let (p, z) = self.forward_t(frames, text, false)?;
        let q = candle_nn::ops::sigmoid(&z)?;
        let p = p.to_dtype(DType::F32)?.to_vec2::<f32>()?;
        let q = q.to_dtype(DType::F32)?.to_vec2::<f32>()?;
        Ok(p.into_iter()
            .zip(q)
            .map(|(progress, success)| FrameScores { progress, success })
            .collect())
    }
}

impl RewardScorer for LearnedScorer {
    /// Samples of equal length are scored in one batch; results keep the input order.
    fn score_samples(
        &self,
        frames: &[Vec<FrameRgb>],
        instructions: &[String],
    ) -> anyhow::Result<Vec<FrameScores>> {
        let mut out: Vec<Option<FrameScores>> = vec![None; frames.len()];
        let mut lens: Vec<usize> = frames.iter().map(Vec::len).collect();
        lens.sort_unstable();
        lens.dedup();
        for t in lens {
            let idx: Vec<usize> = (0..frames.len())
                .filter(|&i| frames[i].len() == t)
                .collect();
            let f: Vec<Vec<FrameRgb>> = idx.iter().map(|&i| frames[i].clone()).collect();
            let s: Vec<String> = idx.iter().map(|&i| instructions[i].clone()).collect();
            let (f, text) = self.inputs(&f, &s)?;
            for (i, sc) in idx.into_iter().zip(self.predict(&f, &text)?) {
                out[i] = Some(sc);
            }
        }
        out.into_iter()
            .enumerate()
            .map(|(i, s)| {
                s.ok_or_else(|| anyhow::anyhow!("LearnedScorer: sample {i} was not scored"))
            })
            .collect()
    }
}

pub mod recipe {
    //! The learned scorer's training-data recipe over in-memory episodes (see the module docs
    //! of [`super`]).

    use pearl_nn::rng::Rng;
    use serde::{Deserialize, Serialize};

    use super::LabelledSequence;
    use crate::reward::FrameRgb;

    /// One demonstration episode of a task.
    #[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
    pub struct Episode {
        pub task: String,
        pub frames: Vec<FrameRgb>,
    }

    /// Progress targets of reversed sequences.
    #[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
    #[serde(rename_all = "snake_case")]
    pub enum ReversedLabel {
        /// Each shown frame keeps its own `t / (T - 1)` (a "rewound" video: decreasing progress).
        Rewind,
        /// Progress 0 throughout.
        Zero,
    }

    /// Kind of a sampled sequence.
    #[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
    #[serde(rename_all = "snake_case")]
    pub enum SampleKind {
        Positive,
        OtherTask,
        Reversed,
        Shuffled,
    }

    #[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
    #[serde(default)]
    pub struct RecipeConfig {
        /// Frames per sequence (the scorer sees `H_judge = 3` in CRG-PRL).
        pub seq_len: usize,
        pub p_positive: f64,
        pub p_other_task: f64,
        pub p_reversed: f64,
        pub p_shuffled: f64,
        /// Frames whose progress `t / (T - 1)` is `>= 1 - success_tail` are labelled success 1.
        pub success_tail: f64,
        pub reversed_label: ReversedLabel,
    }

    impl Default for RecipeConfig {
        fn default() -> Self {
            Self {
                seq_len: 3,
                p_positive: 0.5,
                p_other_task: 0.2,
                p_reversed: 0.2,
                p_shuffled: 0.1,
                success_tail: 0.1,
                reversed_label: ReversedLabel::Rewind,
            }
        }
    }

    /// `seq_len` distinct sorted frame indices of an episode of `len` frames.
    fn window(len: usize, seq_len: usize, rng: &mut Rng) -> Vec<usize> {
        let mut all: Vec<usize> = (0..len).collect();
        rng.shuffle(&mut all);
        let mut w: Vec<usize> = all.into_iter().take(seq_len).collect();
        w.sort_unstable();
        w
    }

    fn progress_of(i: usize, len: usize) -> f32 {
        if len <= 1 {
            1.0
        } else {
            i as f32 / (len - 1) as f32
        }
    }

    /// One labelled sequence of `kind` anchored on `episodes[e]` (its instruction is used).
    pub fn sample_sequence(
        episodes: &[Episode],
        e: usize,
        kind: SampleKind,
        cfg: &RecipeConfig,
        rng: &mut Rng,
    ) -> anyhow::Result<LabelledSequence> {
        let ep = episodes
            .get(e)
            .ok_or_else(|| anyhow::anyhow!("recipe: episode {e} out of range"))?;
        let n = cfg.seq_len;
        if n == 0 {
            anyhow::bail!("recipe: seq_len must be >= 1");
        }
        let check = |ep: &Episode| -> anyhow::Result<()> {
            if ep.frames.len() < n {
                anyhow::bail!(
                    "recipe: episode of `{}` has {} frames, need >= {n}",
                    ep.task,
                    ep.frames.len()
                );
            }
            Ok(())
        };
        check(ep)?;
        let len = ep.frames.len();
        // Success 1 where the frame's progress t / (T - 1) >= 1 - success_tail.
        let success_from = (1.0 - cfg.success_tail) as f32 - 1e-6;
        let zeros = vec![0f32; n];
        let seq = match kind {
            SampleKind::Positive => {
                let w = window(len, n, rng);
                LabelledSequence {
                    frames: w.iter().map(|&i| ep.frames[i].clone()).collect(),
                    instruction: ep.task.clone(),
                    progress: w.iter().map(|&i| progress_of(i, len)).collect(),
                    success: w
                        .iter()
                        .map(|&i| {
                            if progress_of(i, len) >= success_from {
                                1.0
                            } else {
                                0.0
                            }
                        })
                        .collect(),
                }
            }
            SampleKind::OtherTask => {
                let others: Vec<usize> = (0..episodes.len())
                    .filter(|&j| episodes[j].task != ep.task)
                    .collect();
                if others.is_empty() {
                    anyhow::bail!("recipe: no episode of another task than `{}`", ep.task);
                }
                let o = &episodes[others[rng.below(others.len())]];
                check(o)?;
                let w = window(o.frames.len(), n, rng);
                LabelledSequence {
                    frames: w.iter().map(|&i| o.frames[i].clone()).collect(),
                    instruction: ep.task.clone(),
                    progress: zeros.clone(),
                    success: zeros,
                }
            }
            SampleKind::Reversed => {
                let mut w = window(len, n, rng);
                w.reverse();
                let progress = match cfg.reversed_label {
                    ReversedLabel::Rewind => w.iter().map(|&i| progress_of(i, len)).collect(),
                    ReversedLabel::Zero => zeros.clone(),
                };
                LabelledSequence {
                    frames: w.iter().map(|&i| ep.frames[i].clone()).collect(),
                    instruction: ep.task.clone(),
                    progress,
                    success: zeros,
                }
            }
            SampleKind::Shuffled => {
                let sorted = window(len, n, rng);
                let mut w = sorted.clone();
                let rev: Vec<usize> = sorted.iter().rev().copied().collect();
                // A permutation that is neither the forward nor the reversed order (n >= 3).
                for _ in 0..16 {
                    rng.shuffle(&mut w);
                    if n < 3 || (w != sorted && w != rev) {
                        break;
                    }
                }
                LabelledSequence {
                    frames: w.iter().map(|&i| ep.frames[i].clone()).collect(),
                    instruction: ep.task.clone(),
                    progress: zeros.clone(),
                    success: zeros,
                }
            }
        };
        Ok(seq)
    }

    /// `n` sequences: random anchor episode, kind drawn with the recipe's probabilities
    /// (other-task negatives fall back to positives when only one task exists).
    pub fn sample_batch(
        episodes: &[Episode],
        n: usize,
        cfg: &RecipeConfig,
        rng: &mut Rng,
    ) -> anyhow::Result<Vec<LabelledSequence>> {
        if episodes.is_empty() {
            anyhow::bail!("recipe: no episodes");
        }
        let probs = [
            cfg.p_positive,
            cfg.p_other_task,
            cfg.p_reversed,
            cfg.p_shuffled,
        ];
        let total: f64 = probs.iter().sum();
        if total.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater)
            || probs.iter().any(|p| !(p.is_finite() && *p >= 0.0))
        {
            anyhow::bail!("recipe: kind probabilities must be >= 0 with a positive sum");
        }
        let multi_task = episodes.iter().any(|e| e.task != episodes[0].task);
        (0..n)
            .map(|_| {
                let e = rng.below(episodes.len());
                let u = rng.uniform_f32() as f64 * total;
                let kind = if u < probs[0] {
                    SampleKind::Positive
                } else if u < probs[0] + probs[1] {
                    if multi_task {
                        SampleKind::OtherTask
                    } else {
                        SampleKind::Positive
                    }
                } else if u < probs[0] + probs[1] + probs[2] {
                    SampleKind::Reversed
                } else {
                    SampleKind::Shuffled
                };
                sample_sequence(episodes, e, kind, cfg, rng)
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::recipe::{sample_sequence, Episode, RecipeConfig, ReversedLabel, SampleKind};
    use super::*;
    use pearl_nn::gradcheck::{check_var, dead_gradients};
    use pearl_nn::rng::Rng;
    use pearl_nn::store::ParamStore;

    fn frame(v: u8, w: usize, h: usize) -> FrameRgb {
        FrameRgb::new(
            w,
            h,
            (0..w * h * 3).map(|i| v.wrapping_add(i as u8)).collect(),
        )
        .expect("frame")
    }

    fn episode(task: &str, len: usize) -> Episode {
        Episode {
            task: task.into(),
            frames: (0..len).map(|i| frame(i as u8 * 10, 5, 4)).collect(),
        }
    }

    #[test]
    fn constant_baseline_is_the_label_variance() {
        let seq = |p: Vec<f32>| LabelledSequence {
            frames: vec![],
            instruction: String::new(),
            success: vec![0.0; p.len()],
            progress: p,
        };
        // Labels 0, 0.5, 1, 0.5: mean 0.5, variance 0.125.
        let v = constant_progress_mse(&[seq(vec![0.0, 0.5]), seq(vec![1.0, 0.5])]);
        assert!((v - 0.125).abs() < 1e-12);
        assert_eq!(constant_progress_mse(&[]), 0.0);
    }

    #[test]
    fn every_parameter_gets_a_correct_gradient() -> anyhow::Result<()> {
        let dev = Device::Cpu;
        let store = ParamStore::all_trainable(3);
        let cfg = LearnedScorerConfig {
            image_size: 8,
            channels: vec![4, 4],
            dim: 8,
            heads: 2,
            text_buckets: 16,
            ..LearnedScorerConfig::small()
        };
        let m = LearnedScorer::new(cfg, store.vb(DType::F64, &dev))?;
        let mut rng = Rng::new(4);
        let frames = rng.randn((2, 3, 3, 8, 8), DType::F64, &dev)?;
        let text = rng.rand((2, 16), 0.0, 1.0, DType::F64, &dev)?;
        let p = rng.rand((2, 3), 0.0, 1.0, DType::F64, &dev)?;
        let s = Tensor::new(&[[0.0f64, 0.0, 1.0], [0.0, 1.0, 1.0]], &dev)?;
        let loss = || -> candle_core::Result<Tensor> {
            m.loss(&frames, &text, &p, &s)
                .map(|l| l.total)
                .map_err(|e| candle_core::Error::Msg(e.to_string()))
        };
        let vars = store.vars();
        assert!(
            vars.iter().any(|(n, _)| n == "frame_encoder.conv0.weight"),
            "{:?}",
            vars.iter().map(|v| &v.0).collect::<Vec<_>>()
        );
        assert!(vars
            .iter()
            .any(|(n, _)| n == "temporal.0.attn.q_proj.weight"));
        assert_eq!(dead_gradients(&loss()?, &vars)?, Vec::<String>::new());
        for (name, var) in &vars {
            let c = check_var(name, var, 2, 1e-6, &loss)?;
            assert!(c.max_rel_err < 1e-4, "{name}: {c:?}");
        }
        Ok(())
    }

    #[test]
    fn causal_scores_per_frame_and_grouping() -> anyhow::Result<()> {
        let dev = Device::Cpu;
        let m = LearnedScorer::new(
            LearnedScorerConfig::small(),
            ParamStore::all_frozen(1).vb(DType::F32, &dev),
        )?;
        let a = vec![frame(0, 20, 10), frame(90, 20, 10), frame(180, 20, 10)];
        let mut b = a.clone();
        b[2] = frame(7, 20, 10);
        let s = m.score(
            &[a.clone(), b, a[..2].to_vec()],
            &[
                "open the drawer".into(),
                "open the drawer".into(),
                "x".into(),
            ],
        )?;
        assert_eq!(s.len(), 3);
        assert_eq!((s[0].progress.len(), s[2].progress.len()), (3, 2));
        // Causal: changing the last frame leaves earlier frames' scores unchanged.
        for t in 0..2 {
            assert!((s[0].progress[t] - s[1].progress[t]).abs() < 1e-6);
        }
        assert!(s
            .iter()
            .flat_map(|x| x.progress.iter().chain(&x.success))
            .all(|v| (0.0..=1.0).contains(v)));
        // Scoring a sample alone gives the same numbers as in a batch.
        let alone = m.score(&[a], &["open the drawer".into()])?;
        assert!((alone[0].progress[2] - s[0].progress[2]).abs() < 1e-5);
        assert!(m.score(&[vec![]], &["x".into()]).is_err());
        assert!(m.score(&[vec![frame(0, 2, 2)]], &[]).is_err());
        Ok(())
    }

    #[test]
    fn bag_of_words_is_case_and_punctuation_blind() {
        let a = bag_of_words("Put the bowl on the plate.", 64);
        let b = bag_of_words("put the BOWL on, the plate", 64);
        assert_eq!(a, b);
        assert!((a.iter().map(|x| x * x).sum::<f32>() - 1.0).abs() < 1e-5);
        assert_ne!(a, bag_of_words("open the drawer", 64));
        assert!(bag_of_words("", 8).iter().all(|&x| x == 0.0));
    }

    #[test]
    fn recipe_labels_follow_the_documented_rules() -> anyhow::Result<()> {
        let eps = vec![
            episode("stack the cups", 11),
            episode("open the drawer", 11),
        ];
        let cfg = RecipeConfig {
            seq_len: 3,
            success_tail: 0.1,
            ..RecipeConfig::default()
        };
        let mut rng = Rng::new(2);
        for _ in 0..20 {
            let p = sample_sequence(&eps, 0, SampleKind::Positive, &cfg, &mut rng)?;
            assert!(p.progress.windows(2).all(|w| w[0] < w[1]), "forward order");
            for (f, (&pr, &su)) in p.frames.iter().zip(p.progress.iter().zip(&p.success)) {
                let i = eps[0]
                    .frames
                    .iter()
                    .position(|g| g == f)
                    .expect("frame from episode");
                assert!((pr - i as f32 / 10.0).abs() < 1e-6);
                assert_eq!(
                    su,
                    if i >= 9 { 1.0 } else { 0.0 },
                    "success where progress >= 0.9"
                );
            }
            let o = sample_sequence(&eps, 0, SampleKind::OtherTask, &cfg, &mut rng)?;
            assert_eq!(o.instruction, "stack the cups");
            assert!(o.frames.iter().all(|f| eps[1].frames.contains(f)));
            assert!(o.progress.iter().chain(&o.success).all(|&v| v == 0.0));
            let r = sample_sequence(&eps, 1, SampleKind::Reversed, &cfg, &mut rng)?;
            assert!(
                r.progress.windows(2).all(|w| w[0] > w[1]),
                "rewound progress decreases"
            );
            assert!(r.success.iter().all(|&v| v == 0.0));
            let s = sample_sequence(&eps, 1, SampleKind::Shuffled, &cfg, &mut rng)?;
            let idx: Vec<usize> = s
                .frames
                .iter()
                .map(|f| eps[1].frames.iter().position(|g| g == f).unwrap_or(99))
                .collect();
            assert!(
                !idx.windows(2).all(|w| w[0] < w[1]) && !idx.windows(2).all(|w| w[0] > w[1]),
                "{idx:?}"
            );
        }
        let z = RecipeConfig {
            reversed_label: ReversedLabel::Zero,
            ..cfg.clone()
        };
        assert!(
            sample_sequence(&eps, 0, SampleKind::Reversed, &z, &mut rng)?
                .progress
                .iter()
                .all(|&v| v == 0.0)
        );
        assert!(sample_sequence(&eps[..1], 0, SampleKind::OtherTask, &cfg, &mut rng).is_err());
        let batch = recipe::sample_batch(&eps[..1], 16, &cfg, &mut rng)?;
        assert_eq!(batch.len(), 16);
        assert!(
            sample_sequence(&[episode("a", 2)], 0, SampleKind::Positive, &cfg, &mut rng).is_err()
        );
        Ok(())
    }
}
