//! The pre/post-processor pair around the model's forward (LeRobot's shape): what turns a raw
//! observation into the model's input, and the model's output into robot actions.

use candle_core::{Device, Tensor};
use image::RgbImage;
use pearl_data::augment::{center_crop, ImageF32, EVAL_CROP_AREA};
use pearl_data::{BoundsQ99, PromptTokenizer};
use pearl_model::PearlConfig;
use pearl_serve::{ImageU8, PolicyInput};

use crate::checkpoint::PromptIds;

/// Observations -> the model's input, as the training data pipeline's evaluation samples
/// (`pearl_data::ImageMode::Eval`) are made.
#[derive(Clone, Debug)]
pub struct Preprocessor {
    image_size: usize,
    cameras: usize,
    history: usize,
    state_dim: usize,
    tokenizer: PromptTokenizer,
    proprio_norm: BoundsQ99,
    prompt_ids: PromptIds,
    device: Device,
}

impl Preprocessor {
    /// Shapes from `cfg`; `proprio_norm` is the checkpoint's state statistics.
    pub fn new(
        cfg: &PearlConfig,
        tokenizer: PromptTokenizer,
        proprio_norm: BoundsQ99,
        prompt_ids: PromptIds,
        device: &Device,
    ) -> Self {
        Self {
            image_size: cfg.image_size,
            cameras: cfg.cameras.len(),
            history: cfg.proprio.history,
            state_dim: cfg.proprio.state_dim,
            tokenizer,
            proprio_norm,
            prompt_ids,
            device: device.clone(),
        }
    }

    pub fn tokenizer(&self) -> &PromptTokenizer {
        &self.tokenizer
    }

    pub fn prompt_ids(&self) -> PromptIds {
        self.prompt_ids
    }

    /// One camera frame (any size) as the policy reads it: resized to `image_size` with the
    /// training pipeline's resize ([`pearl_data::augment::resize_rgb`]), then OpenVLA-OFT's
    /// evaluation crop (90 % of the area, resized back). CHW f32 in [0, 1].
    pub fn image(&self, im: &ImageU8) -> anyhow::Result<ImageF32> {
        let bytes = im
            .height
            .checked_mul(im.width)
            .and_then(|v| v.checked_mul(3));
        let rgb = u32::try_from(im.width)
            .ok()
            .zip(u32::try_from(im.height).ok())
            .filter(|_| bytes == Some(im.data.len()))
            .and_then(|(w, h)| RgbImage::from_raw(w, h, im.data.clone()))
            .ok_or_else(|| {
                anyhow::anyhow!(
                    "image buffer of {} bytes does not match {}x{}x3",
                    im.data.len(),
                    im.height,
                    im.width
                )
            })?;
        Ok(center_crop(
            &ImageF32::from_rgb(&rgb, self.image_size),
            EVAL_CROP_AREA,
        ))
    }

    /// `(B, cameras, 3, S, S)` images of a batch.
    pub fn images(&self, batch: &[PolicyInput]) -> anyhow::Result<Tensor> {
        let s = self.image_size;
        let cams = self.cameras;
        let mut data = Vec::with_capacity(batch.len() * cams * 3 * s * s);
        for item in batch {
            anyhow::ensure!(
                item.images.len() == cams,
                "expected {cams} camera images, got {}",
                item.images.len()
            );
            for im in &item.images {
                data.extend_from_slice(&self.image(im)?.data);
            }
        }
        Ok(Tensor::from_vec(
            data,
            (batch.len(), cams, 3, s, s),
            &self.device,
        )?)
    }

    /// `(B, history, state_dim)` normalised proprio histories of a batch.
    pub fn proprio(&self, batch: &[PolicyInput]) -> anyhow::Result<Tensor> {
        let (p, d) = (self.history, self.state_dim);
        let mut hist = Vec::with_capacity(batch.len() * p * d);
        for item in batch {
            anyhow::ensure!(
                item.history.len() == p,
                "expected a history of {p} states, got {}",
                item.history.len()
            );
            for h in &item.history {
                anyhow::ensure!(
                    h.len() == d,
                    "expected {d} values per state, got {}",
                    h.len()
                );
                let mut x = h.clone();
                self.proprio_norm.normalize(&mut x)?;
                hist.extend(x);
            }
        }
        Ok(Tensor::from_vec(hist, (batch.len(), p, d), &self.device)?)
    }

    /// The model input of a batch: images, normalised proprio, tokenised prompts.
    pub fn process(&self, batch: &[PolicyInput]) -> anyhow::Result<pearl_model::PolicyInput> {
        anyhow::ensure!(!batch.is_empty(), "empty batch");
        let rows = batch
            .iter()
            .map(|item| self.tokenizer.encode(&item.prompt))
            .collect::<anyhow::Result<Vec<_>>>()?;
        Ok(pearl_model::PolicyInput::from_prompt_rows(
            self.images(batch)?,
            self.proprio(batch)?,
            &rows,
            self.prompt_ids.bos,
            self.prompt_ids.pad,
        )?)
    }
}

/// The model's normalised actions -> robot units (the inverse of training's BOUNDS_Q99 map).
#[derive(Clone, Debug)]
pub struct Postprocessor {
    action_norm: BoundsQ99,
}

impl Postprocessor {
    pub fn new(action_norm: BoundsQ99) -> Self {
        Self { action_norm }
    }

    /// `(B, H, action_dim)` normalised actions -> one `H x action_dim` chunk per item.
    pub fn process(&self, actions: &Tensor) -> anyhow::Result<Vec<Vec<Vec<f32>>>> {
        actions
            .to_vec3::<f32>()?
            .into_iter()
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
