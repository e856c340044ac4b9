//! The contract between the server and a policy implementation.
//!
//! The server never depends on the model crate: the policy runtime implements [`PolicyRunner`]
//! for the real model and hands it to [`crate::serve`].

use serde::Serialize;

/// One camera frame, `height x width x 3` RGB, row-major HWC, one byte per channel.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ImageU8 {
    pub height: usize,
    pub width: usize,
    /// `height * width * 3` bytes.
    pub data: Vec<u8>,
}

impl ImageU8 {
    /// Checked constructor: `data.len()` must be `height * width * 3`.
    pub fn new(height: usize, width: usize, data: Vec<u8>) -> anyhow::Result<Self> {
        let want = height
            .checked_mul(width)
            .and_then(|v| v.checked_mul(3))
            .ok_or_else(|| anyhow::anyhow!("image {height}x{width} is too large"))?;
        anyhow::ensure!(
            data.len() == want,
            "image {height}x{width}x3 needs {want} bytes, got {}",
            data.len()
        );
        Ok(Self {
            height,
            width,
            data,
        })
    }

    /// Pixel `(y, x)` channel `c`; caller keeps indices in range.
    #[inline]
    pub fn at(&self, y: usize, x: usize, c: usize) -> u8 {
        self.data[(y * self.width + x) * 3 + c]
    }
}

/// One parsed client observation, before the server fills in the proprio history.
#[derive(Clone, Debug, PartialEq)]
pub struct Observation {
    /// One image per camera, in `ServerMetadata::cameras` order, already resized to
    /// `image_size x image_size`.
    pub images: Vec<ImageU8>,
    /// The current proprio state (`state_dim` values).
    pub state: Vec<f32>,
    /// An explicit history (`history` rows of `state_dim`, oldest first, the last row is the
    /// current state) when the client sent one; otherwise the server keeps it per session.
    pub history: Option<Vec<Vec<f32>>>,
    /// The language instruction.
    pub prompt: String,
}

/// What one item of a batched forward receives.
#[derive(Clone, Debug, PartialEq)]
pub struct PolicyInput {
    /// One image per camera, in `ServerMetadata::cameras` order, `image_size x image_size`.
    pub images: Vec<ImageU8>,
    /// The current proprio state (`state_dim` values); equal to the last row of `history`.
    pub state: Vec<f32>,
    /// `ServerMetadata::history` rows of `state_dim`, oldest first; the last row is `state`.
    /// Before an episode has that many steps the first state is repeated (as in training).
    pub history: Vec<Vec<f32>>,
    /// The language instruction, as sent.
    pub prompt: String,
}

/// What the server tells clients (the websocket metadata frame) and uses to validate requests.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ServerMetadata {
    /// Actions per chunk (H).
    pub action_horizon: usize,
    /// Values per action.
    pub action_dim: usize,
    /// Latent refinement rounds (K) the policy runs.
    pub k: usize,
    /// Values per proprio state.
    pub state_dim: usize,
    /// Proprio history length (P) the policy reads.
    pub history: usize,
    /// Side of the square images the policy reads; the server resizes to it (with the
    /// training pipeline's resize, [`crate::obs::resize`]).
    pub image_size: usize,
    /// Camera names in the order of `PolicyInput::images`, e.g. `["image", "wrist_image"]`.
    pub cameras: Vec<String>,
    /// Free-form model name, reported to clients.
    pub model: String,
}

impl ServerMetadata {
    /// OpenVLA-OFT's LIBERO shapes (chunks of 8 actions of 7 values, 8-D state with an 8-step
    /// history, 224 px `image` and `wrist_image` cameras) with `K = 4`: for mock policies and
    /// protocol examples.
    pub fn libero(model: impl Into<String>) -> Self {
        Self {
            action_horizon: 8,
            action_dim: 7,
            k: 4,
            state_dim: 8,
            history: 8,
            image_size: 224,
            cameras: vec!["image".into(), "wrist_image".into()],
            model: model.into(),
        }
    }

    /// Checks the numbers are usable (all positive, at least one camera).
    pub fn validate(&self) -> anyhow::Result<()> {
        anyhow::ensure!(
            self.action_horizon > 0,
            "metadata: action_horizon must be > 0"
        );
        anyhow::ensure!(self.action_dim > 0, "metadata: action_dim must be > 0");
        anyhow::ensure!(self.state_dim > 0, "metadata: state_dim must be > 0");
        anyhow::ensure!(self.history > 0, "metadata: history must be > 0");
        anyhow::ensure!(self.image_size > 0, "metadata: image_size must be > 0");
        anyhow::ensure!(!self.cameras.is_empty(), "metadata: at least one camera");
        Ok(())
    }

    /// The openpi-style observation keys a client should send, cameras first.
    pub fn observation_keys(&self) -> Vec<String> {
        let mut keys: Vec<String> = self
            .cameras
            .iter()
            .map(|c| format!("observation/{c}"))
            .collect();
        keys.push("observation/state".to_string());
        keys.push("prompt".to_string());
        keys
    }
}

/// A policy the server can run. Implemented by the policy runtime for the real model.
pub trait PolicyRunner: Send + Sync + 'static {
    /// Shapes the server validates against and reports to clients. Called once at start-up.
    fn metadata(&self) -> ServerMetadata;

    /// One batched forward. Each item carries its own proprio history
    /// (`history.len() == metadata.history`, oldest first). Returns one
    /// `action_horizon x action_dim` chunk per item, in item order, un-normalised.
    ///
    /// Runs on a blocking thread; a panic here is caught and reported to the clients of
    /// that batch as an error.
    fn infer_batch(&self, batch: &[PolicyInput]) -> anyhow::Result<Vec<Vec<Vec<f32>>>>;

    /// The number of tokens the policy reads for `prompt` (the prompt template included): what
    /// a request costs in the forward, and how long it pads the other prompts of its batch.
    /// The server refuses prompts over `ServerConfig::max_prompt_tokens` with it and batches
    /// requests of similar counts together. Called on the request path, so it should be cheap
    /// (prompts are at most [`crate::obs::MAX_PROMPT_BYTES`] long).
    ///
    /// The default, for runners without a tokenizer, is an estimate: one token per 4 bytes
    /// (rounded up), about what BPE tokenizers average on English. `pearl_runtime::Policy`
    /// counts with its tokenizer.
    fn prompt_tokens(&self, prompt: &str) -> anyhow::Result<usize> {
        Ok(prompt.len().div_ceil(4))
    }
}
