//! Per-frame training samples.
//!
//! For a frame at offset `t` of an episode of length `L` (indices are episode-local):
//! * current images: frame `t` of every camera in [`SampleSpec::cameras`];
//! * proprio history: frames `t-P+1 ..= t`, each clamped to `>= 0` (the first state repeats
//!   before the episode starts);
//! * action chunk: frames `t .. t+H`, each clamped to `<= L-1` (the last action repeats);
//! * teacher window (paper App. A, "2 past frames x 2 views"): frames `t-1, t` clamped to
//!   `>= 0`, i.e. the world model conditions on the current frame and the one before it, of the
//!   first two cameras; laid out view-major `[v0 t-1, v0 t, v1 t-1, v1 t]`;
//! * future frames (world-model targets, UWM predicts the 2 frames after a chunk): frames
//!   `t+H, t+H+1` clamped to `<= L-1`, laid out `[view][frame]`.

use crate::augment::{
    augment_train, center_crop, AugmentConfig, ImageF32, Stretch, EVAL_CROP_AREA,
    TEACHER_MAX_STRETCH,
};
use crate::dataset::LeRobotDataset;
use crate::stats::BoundsQ99;
use crate::tokenize::PromptTokenizer;
use anyhow::{bail, Context, Result};
use pearl_nn::rng::Rng;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::sync::Arc;

/// What a sample contains (filled by the CLI from the model config).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SampleSpec {
    pub image_size: usize,
    /// Camera feature keys; the first two are the world model's views.
    pub cameras: Vec<String>,
    pub state_key: String,
    pub action_key: String,
    /// Proprio history length P.
    pub history: usize,
    /// Action chunk length H.
    pub horizon: usize,
    pub teacher_frames: usize,
    pub future_frames: usize,
}

impl Default for SampleSpec {
    fn default() -> Self {
        Self {
            image_size: 64,
            cameras: vec![
                "observation.images.image".into(),
                "observation.images.wrist_image".into(),
            ],
            state_key: "observation.state".into(),
            action_key: "action".into(),
            history: 1,
            horizon: 8,
            teacher_frames: 2,
            future_frames: 2,
        }
    }
}

impl SampleSpec {
    /// World-model views (the first two cameras, or all if fewer).
    pub fn views(&self) -> usize {
        self.cameras.len().min(2)
    }
}

/// Episode-local frame offsets a sample reads.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SampleIndices {
    pub history: Vec<usize>,
    pub chunk: Vec<usize>,
    pub teacher: Vec<usize>,
    pub future: Vec<usize>,
}

/// The offsets for frame `t` of an episode of length `len` (see the module docs).
pub fn sample_indices(t: usize, len: usize, spec: &SampleSpec) -> SampleIndices {
    let last = len.saturating_sub(1);
    let back = |n: usize| -> Vec<usize> { (0..n).map(|k| (t + k + 1).saturating_sub(n)).collect() };
    SampleIndices {
        history: back(spec.history),
        chunk: (0..spec.horizon).map(|k| (t + k).min(last)).collect(),
        teacher: back(spec.teacher_frames),
        future: (0..spec.future_frames)
            .map(|k| (t + spec.horizon + k).min(last))
            .collect(),
    }
}

/// How images are processed.
#[derive(Clone, Debug, PartialEq)]
pub enum ImageMode {
    /// OFT augmentation on the current images; teacher stretch on teacher and future frames.
    Train(AugmentConfig),
    /// OFT's evaluation centre crop on the current images; teacher/future frames unchanged.
    Eval,
    /// Resize only.
    Plain,
}

/// The flat `f32` buffers of one sample ([`Sample::buffers`]), or of a batch's samples one
/// after another ([`crate::Batch::buffers`]). Shapes are per sample.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SampleBuffers {
    /// `[n_cams, 3, S, S]`
    pub images: Vec<f32>,
    /// `[P, state_dim]`, normalised
    pub proprio: Vec<f32>,
    /// `[H, action_dim]`, normalised
    pub actions: Vec<f32>,
    /// `[views * teacher_frames, 3, S, S]`
    pub teacher: Vec<f32>,
    /// `[views, future_frames, 3, S, S]`
    pub future: Vec<f32>,
}

impl SampleBuffers {
    /// The buffers of `parts`, one after another (collation).
    pub fn concat<'a>(parts: impl IntoIterator<Item = &'a SampleBuffers>) -> Self {
        let mut out = Self::default();
        for p in parts {
            out.images.extend_from_slice(&p.images);
            out.proprio.extend_from_slice(&p.proprio);
            out.actions.extend_from_slice(&p.actions);
            out.teacher.extend_from_slice(&p.teacher);
            out.future.extend_from_slice(&p.future);
        }
        out
    }
}

/// One sample: its buffers, prompt tokens and where it comes from.
#[derive(Clone, Debug, PartialEq)]
pub struct Sample {
    pub buffers: SampleBuffers,
    pub tokens: Vec<u32>,
    /// Episode index (from the episodes table), global frame index, task index.
    pub episode: usize,
    pub frame: usize,
    pub task: usize,
}

/// Builds [`Sample`]s from a dataset.
#[derive(Clone)]
pub struct SampleBuilder {
    ds: Arc<LeRobotDataset>,
    /// Further datasets read after `ds` (world-model / VAE training on several video sources):
    /// global row `r >= ds.num_frames()` is row `r - offset` of the part whose range holds it.
    extra: Vec<(usize, Arc<LeRobotDataset>)>,
    spec: SampleSpec,
    proprio_norm: BoundsQ99,
    action_norm: BoundsQ99,
    tokenizer: Option<Arc<PromptTokenizer>>,
    mode: ImageMode,
    state_dim: usize,
    action_dim: usize,
}

impl SampleBuilder {
    pub fn new(
        ds: Arc<LeRobotDataset>,
        spec: SampleSpec,
        proprio_norm: BoundsQ99,
        action_norm: BoundsQ99,
        tokenizer: Option<Arc<PromptTokenizer>>,
        mode: ImageMode,
    ) -> Result<Self> {
        let (state_dim, _) = ds.numeric(&spec.state_key)?;
        let (action_dim, _) = ds.numeric(&spec.action_key)?;
        if proprio_norm.dim() != state_dim || action_norm.dim() != action_dim {
            bail!(
                "normalisers have dims {}/{} but `{}`/`{}` have {state_dim}/{action_dim}",
                proprio_norm.dim(),
                action_norm.dim(),
                spec.state_key,
                spec.action_key
            );
        }
        for c in &spec.cameras {
            let f = ds.feature(c)?;
            if !f.is_visual() {
                bail!("camera `{c}` has dtype {}, not image/video", f.dtype);
            }
        }
        if spec.image_size == 0 || spec.horizon == 0 || spec.history == 0 {
            bail!("sample spec needs image_size, horizon and history > 0: {spec:?}");
        }
        Ok(Self {
            ds,
            extra: Vec::new(),
            spec,
            proprio_norm,
            action_norm,
            tokenizer,
            mode,
            state_dim,
            action_dim,
        })
    }

    pub fn dataset(&self) -> &Arc<LeRobotDataset> {
        &self.ds
    }

    /// Append datasets whose rows follow the first one's (global row = offset + local row).
    /// Each must have the spec's cameras and the same state / action widths; their actions and
    /// states are normalised with this builder's normalisers.
    pub fn with_extra_datasets(mut self, datasets: &[Arc<LeRobotDataset>]) -> Result<Self> {
        for ds in datasets {
            let (sd, _) = ds.numeric(&self.spec.state_key)?;
            let (ad, _) = ds.numeric(&self.spec.action_key)?;
            if sd != self.state_dim || ad != self.action_dim {
                bail!(
                    "dataset {} has state/action dims {sd}/{ad}, the first dataset {}/{}",
                    ds.root().display(),
                    self.state_dim,
                    self.action_dim
                );
            }
            for c in &self.spec.cameras {
                if !ds.feature(c)?.is_visual() {
                    bail!("camera `{c}` of {} is not image/video", ds.root().display());
                }
            }
            let offset = self.num_rows();
            self.extra.push((offset, ds.clone()));
        }
        Ok(self)
    }

    /// Rows over all parts.
    pub fn num_rows(&self) -> usize {
        self.extra
            .last()
            .map_or(self.ds.num_frames(), |(o, d)| o + d.num_frames())
    }

    /// The part holding global `row` and the row inside it.
    fn part(&self, row: usize) -> (&Arc<LeRobotDataset>, usize) {
        match self.extra.iter().rev().find(|(o, _)| row >= *o) {
            Some((o, d)) => (d, row - o),
            None => (&self.ds, row),
        }
    }

    pub fn spec(&self) -> &SampleSpec {
        &self.spec
    }

    pub fn state_dim(&self) -> usize {
        self.state_dim
    }

    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    pub fn pad_id(&self) -> u32 {
        self.tokenizer.as_ref().map_or(0, |t| t.pad_id())
    }

    pub fn set_mode(&mut self, mode: ImageMode) {
        self.mode = mode;
    }

    /// Build the sample of global frame `row`; `rng` drives the augmentation only.
    pub fn build(&self, global_row: usize, rng: &mut Rng) -> Result<Sample> {
        let (ds, row) = self.part(global_row);
        let (ep_pos, t) = ds.locate(row)?;
        let ep = &ds.episodes()[ep_pos];
        let idx = sample_indices(t, ep.length, &self.spec);
        let s = self.spec.image_size;

        let mut proprio = Vec::with_capacity(idx.history.len() * self.state_dim);
        for &k in &idx.history {
            proprio.extend_from_slice(ds.row(&self.spec.state_key, ep.from + k)?);
        }
        self.proprio_norm.normalize(&mut proprio)?;
        let mut actions = Vec::with_capacity(idx.chunk.len() * self.action_dim);
        for &k in &idx.chunk {
            actions.extend_from_slice(ds.row(&self.spec.action_key, ep.from + k)?);
        }
        self.action_norm.normalize(&mut actions)?;

        let mut cache: HashMap<(usize, usize), ImageF32> = HashMap::new();
        let mut load = |cam: usize, k: usize| -> Result<ImageF32> {
            if let Some(img) = cache.get(&(cam, k)) {
                return Ok(img.clone());
            }
            let key = &self.spec.cameras[cam];
            let rgb = ds
                .image(key, ep.from + k)
                .with_context(|| format!("camera `{key}`, episode {}", ep.episode_index))?;
            let img = ImageF32::from_rgb(&rgb, s);
            cache.insert((cam, k), img.clone());
            Ok(img)
        };

        let mut images = Vec::with_capacity(self.spec.cameras.len() * 3 * s * s);
        for cam in 0..self.spec.cameras.len() {
            let img = load(cam, t)?;
            let img = match &self.mode {
                ImageMode::Train(cfg) => augment_train(&img, cfg, rng),
                ImageMode::Eval => center_crop(&img, EVAL_CROP_AREA),
                ImageMode::Plain => img,
            };
            images.extend_from_slice(&img.data);
        }
        let stretch = match &self.mode {
            ImageMode::Train(_) => Stretch::sample(rng, TEACHER_MAX_STRETCH),
            _ => Stretch::NONE,
        };
        let views = self.spec.views();
        let mut teacher = Vec::with_capacity(views * idx.teacher.len() * 3 * s * s);
        for v in 0..views {
            for &k in &idx.teacher {
                teacher.extend_from_slice(&stretch.apply(&load(v, k)?).data);
            }
        }
        let mut future = Vec::with_capacity(views * idx.future.len() * 3 * s * s);
        for v in 0..views {
            for &k in &idx.future {
                future.extend_from_slice(&stretch.apply(&load(v, k)?).data);
            }
        }
        let tokens = match &self.tokenizer {
            Some(tok) => tok.encode(ds.task(row))?,
            None => Vec::new(),
        };
        Ok(Sample {
            buffers: SampleBuffers {
                images,
                proprio,
                actions,
                teacher,
                future,
            },
            tokens,
            episode: ep.episode_index,
            frame: global_row,
            task: ds.task_index(row),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(p: usize, h: usize) -> SampleSpec {
        SampleSpec {
            history: p,
            horizon: h,
            ..SampleSpec::default()
        }
    }

    #[test]
    fn history_pads_at_start_and_chunk_at_end() {
        let sp = spec(3, 4);
        let i = sample_indices(0, 6, &sp);
        assert_eq!(i.history, vec![0, 0, 0]);
        assert_eq!(i.chunk, vec![0, 1, 2, 3]);
        let i = sample_indices(1, 6, &sp);
        assert_eq!(i.history, vec![0, 0, 1]);
        let i = sample_indices(4, 6, &sp);
        assert_eq!(i.history, vec![2, 3, 4]);
        assert_eq!(i.chunk, vec![4, 5, 5, 5]);
        assert_eq!(sample_indices(5, 6, &sp).chunk, vec![5, 5, 5, 5]);
    }

    #[test]
    fn teacher_window_and_future_indices() {
        let sp = spec(1, 4);
        let i = sample_indices(0, 10, &sp);
        assert_eq!(i.teacher, vec![0, 0], "t-1 clamps to the first frame");
        assert_eq!(i.future, vec![4, 5], "frames t+H, t+H+1");
        let i = sample_indices(3, 10, &sp);
        assert_eq!(i.teacher, vec![2, 3]);
        assert_eq!(i.future, vec![7, 8]);
        let i = sample_indices(5, 10, &sp);
        assert_eq!(i.future, vec![9, 9], "clamped at the episode end");
        assert_eq!(sample_indices(9, 10, &sp).future, vec![9, 9]);
    }
}
