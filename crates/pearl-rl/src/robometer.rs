//! Client of Robometer's own eval server (`robometer/evals/eval_server.py`): the paper's frozen
//! Robometer-4B reward model behind [`RewardScorer`].
//!
//! Wire format (as in Robometer's `scripts/example_inference.py`):
//! `POST {url}/evaluate_batch_npy`, `multipart/form-data` with, for each sample `i`,
//! - a file part `sample_{i}_trajectory_frames` (filename `sample_{i}_trajectory_frames.npy`):
//!   the frames as a `uint8` `(T, H, W, 3)` `.npy` array;
//! - a text part `sample_{i}`: the sample JSON
//!   `{"sample_type": "progress", "trajectory": {"frames": {"__numpy_file__": "sample_{i}_trajectory_frames"},
//!   "frames_shape": [T, H, W, 3], "task": <instruction>, "id": "<i>",
//!   "metadata": {"subsequence_length": T}, "video_embeddings": null}}`;
//! - a text part `use_frame_steps` = `"true"` / `"false"`.
//!
//! Reply JSON: `outputs_progress.progress_pred` (per sample, per frame) and top-level
//! `outputs_success.success_probs` (per sample, per frame; sigmoid of the success head).
//! `GET {url}/health` answers `{"status": "healthy", ...}`.

use std::time::Duration;

use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

use crate::npy;
use crate::reward::{FrameRgb, FrameScores, RewardScorer};

/// Where and how to reach the server.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RobometerConfig {
    /// Base URL, e.g. `http://127.0.0.1:8000` (Robometer's default port).
    pub url: String,
    /// Whole-request timeout (Robometer's own client uses 120 s).
    pub timeout_s: f64,
    /// TCP connect timeout.
    pub connect_timeout_s: f64,
    /// Robometer's `use_frame_steps` (prefix sub-samples 0:1, 0:2, ...); off in CRG-PRL.
    pub use_frame_steps: bool,
}

impl Default for RobometerConfig {
    fn default() -> Self {
        Self {
            url: "http://127.0.0.1:8000".into(),
            timeout_s: 120.0,
            connect_timeout_s: 5.0,
            use_frame_steps: false,
        }
    }
}

/// `/health` reply.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Health {
    pub status: String,
    #[serde(default)]
    pub available_gpus: Option<i64>,
    #[serde(default)]
    pub total_gpus: Option<i64>,
}

/// Blocking HTTP client of a Robometer eval server.
pub struct RobometerClient {
    cfg: RobometerConfig,
    agent: ureq::Agent,
}

impl std::fmt::Debug for RobometerClient {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RobometerClient")
            .field("cfg", &self.cfg)
            .finish()
    }
}

fn secs(what: &str, s: f64) -> anyhow::Result<Duration> {
    if !(s.is_finite() && s > 0.0) {
        anyhow::bail!("RobometerConfig.{what} must be a positive number of seconds, got {s}");
    }
    Ok(Duration::from_secs_f64(s))
}

impl RobometerClient {
    pub fn new(cfg: RobometerConfig) -> anyhow::Result<Self> {
        if !cfg.url.starts_with("http://") {
            anyhow::bail!("Robometer URL must start with http:// (got `{}`)", cfg.url);
        }
        let agent = ureq::AgentBuilder::new()
            .timeout_connect(secs("connect_timeout_s", cfg.connect_timeout_s)?)
            .timeout(secs("timeout_s", cfg.timeout_s)?)
            .build();
        Ok(Self { cfg, agent })
    }

    pub fn config(&self) -> &RobometerConfig {
        &self.cfg
    }

    fn url(&self, path: &str) -> String {
        format!("{}{path}", self.cfg.url.trim_end_matches('/'))
    }

    /// Turn a ureq result into the body text, with errors that say what went wrong.
    fn body(&self, url: &str, r: Result<ureq::Response, ureq::Error>) -> anyhow::Result<String> {
        match r {
            Ok(resp) => resp
                .into_string()
                .map_err(|e| anyhow::anyhow!("Robometer server {url}: cannot read the reply: {e}")),
            Err(ureq::Error::Status(code, resp)) => {
                let text = resp.into_string().unwrap_or_default();
                let snippet: String = text.chars().take(300).collect();
                anyhow::bail!("Robometer server {url} answered HTTP {code}: {snippet}")
            }
            Err(ureq::Error::Transport(t)) => {
                let msg = t.to_string();
                let timed_out = msg.contains("timed out")
                    || std::error::Error::source(&t)
                        .and_then(|s| s.downcast_ref::<std::io::Error>())
                        .is_some_and(|e| {
                            matches!(
                                e.kind(),
                                std::io::ErrorKind::TimedOut | std::io::ErrorKind::WouldBlock
                            )
                        });
                if timed_out {
                    anyhow::bail!(
                        "Robometer server {url} timed out (timeout {} s, connect {} s): {msg}",
                        self.cfg.timeout_s,
                        self.cfg.connect_timeout_s
                    )
                }
                if t.kind() == ureq::ErrorKind::ConnectionFailed {
                    anyhow::bail!(
                        "cannot connect to the Robometer server at {} (is `robometer/evals/eval_server.py` running?): {msg}",
                        self.cfg.url
                    )
                }
                anyhow::bail!("Robometer server {url}: transport error: {msg}")
            }
        }
    }

    /// `GET /health`; errors unless the server says `"healthy"`.
    pub fn health(&self) -> anyhow::Result<Health> {
        let url = self.url("/health");
        let text = self.body(&url, self.agent.get(&url).call())?;
        let h: Health = serde_json::from_str(&text).map_err(|e| {
            anyhow::anyhow!("Robometer server {url}: malformed /health JSON ({e}): {text}")
        })?;
        if h.status != "healthy" {
            anyhow::bail!("Robometer server {url} reports status `{}`", h.status);
        }
        Ok(h)
    }
}

impl RewardScorer for RobometerClient {
    /// `POST /evaluate_batch_npy` for progress samples; per-frame progress and success.
    fn score_samples(
        &self,
        frames: &[Vec<FrameRgb>],
        instructions: &[String],
    ) -> anyhow::Result<Vec<FrameScores>> {
        if frames.is_empty() {
            return Ok(vec![]);
        }
        let boundary = format!(
            "pearl-robometer-{:016x}",
            pearl_nn::rng::fnv1a(instructions.join("|").as_bytes())
        );
        let body = build_multipart(frames, instructions, self.cfg.use_frame_steps, &boundary)?;
        let url = self.url("/evaluate_batch_npy");
        let r = self
            .agent
            .post(&url)
            .set(
                "Content-Type",
                &format!("multipart/form-data; boundary={boundary}"),
            )
            .send_bytes(&body);
        let text = self.body(&url, r)?;
        let lens: Vec<usize> = frames.iter().map(Vec::len).collect();
        parse_reply(&text, &lens).map_err(|e| anyhow::anyhow!("Robometer server {url}: {e}"))
    }
}

/// One sample's frames as a `uint8` `(T, H, W, 3)` `.npy` blob.
fn frames_npy(s: usize, frames: &[FrameRgb]) -> anyhow::Result<(Vec<usize>, Vec<u8>)> {
    let first = frames
        .first()
        .ok_or_else(|| anyhow::anyhow!("Robometer: sample {s} has no frames"))?;
    let (w, h) = (first.width, first.height);
    let mut data = Vec::with_capacity(frames.len() * w * h * 3);
    for (t, f) in frames.iter().enumerate() {
        f.check()
            .map_err(|e| anyhow::anyhow!("Robometer: sample {s} frame {t}: {e}"))?;
        if (f.width, f.height) != (w, h) {
            anyhow::bail!(
                "Robometer: sample {s} frame {t} is {}x{}, frame 0 is {w}x{h}",
                f.width,
                f.height
            );
        }
        data.extend_from_slice(&f.data);
    }
    let shape = vec![frames.len(), h, w, 3];
    let bytes = npy::encode_u8(&shape, &data)?;
    Ok((shape, bytes))
}

/// The multipart body Robometer's `build_multipart_payload` produces.
pub fn build_multipart(
    frames: &[Vec<FrameRgb>],
    instructions: &[String],
    use_frame_steps: bool,
    boundary: &str,
) -> anyhow::Result<Vec<u8>> {
    let mut body = Vec::new();
    let text_part = |body: &mut Vec<u8>, name: &str, value: &str| {
        body.extend_from_slice(
            format!("--{boundary}\r\nContent-Disposition: form-data; name=\"{name}\"\r\n\r\n")
                .as_bytes(),
        );
        body.extend_from_slice(value.as_bytes());
        body.extend_from_slice(b"\r\n");
    };
    for (i, (seq, task)) in frames.iter().zip(instructions).enumerate() {
        let (shape, blob) = frames_npy(i, seq)?;
        let key = format!("sample_{i}_trajectory_frames");
        body.extend_from_slice(
            format!(
                "--{boundary}\r\nContent-Disposition: form-data; name=\"{key}\"; filename=\"{key}.npy\"\r\nContent-Type: application/octet-stream\r\n\r\n"
            )
            .as_bytes(),
        );
        body.extend_from_slice(&blob);
        body.extend_from_slice(b"\r\n");
        let sample = json!({
            "sample_type": "progress",
            "trajectory": {
                "frames": {"__numpy_file__": key},
                "frames_shape": shape,
                "task": task,
                "id": i.to_string(),
                "metadata": {"subsequence_length": seq.len()},
                "video_embeddings": Value::Null,
            }
        });
        text_part(&mut body, &format!("sample_{i}"), &sample.to_string());
    }
    text_part(
        &mut body,
        "use_frame_steps",
        if use_frame_steps { "true" } else { "false" },
    );
    body.extend_from_slice(format!("--{boundary}--\r\n").as_bytes());
    Ok(body)
}

/// A per-frame score: a number, or a one-element list (a trailing singleton head dim).
fn score_value(v: &Value) -> Option<f32> {
    match v {
        Value::Number(n) => n.as_f64().map(|x| x as f32),
        Value::Array(a) if a.len() == 1 => score_value(&a[0]),
        _ => None,
    }
}

fn per_sample(v: &Value, field: &str, lens: &[usize]) -> anyhow::Result<Vec<Vec<f32>>> {
    let rows = v
        .as_array()
        .ok_or_else(|| anyhow::anyhow!("`{field}` is not a list"))?;
    if rows.len() != lens.len() {
        anyhow::bail!("`{field}` has {} samples, sent {}", rows.len(), lens.len());
    }
    rows.iter()
        .zip(lens)
        .enumerate()
        .map(|(s, (row, &t))| {
            let row = row
                .as_array()
                .ok_or_else(|| anyhow::anyhow!("`{field}[{s}]` is not a list"))?;
            if row.len() != t {
                anyhow::bail!("`{field}[{s}]` has {} frames, sent {t}", row.len());
            }
            row.iter()
                .enumerate()
                .map(|(h, x)| match score_value(x) {
                    Some(x) if x.is_finite() => Ok(x),
                    _ => anyhow::bail!("`{field}[{s}][{h}]` is not a finite number: {x}"),
                })
                .collect()
        })
        .collect()
}

/// Parse a `/evaluate_batch_npy` reply for samples of `lens` frames each.
pub fn parse_reply(text: &str, lens: &[usize]) -> anyhow::Result<Vec<FrameScores>> {
    let v: Value = serde_json::from_str(text).map_err(|e| {
        let snippet: String = text.chars().take(200).collect();
        anyhow::anyhow!("malformed JSON reply ({e}): {snippet}")
    })?;
    let prog = v
        .get("outputs_progress")
        .and_then(|p| p.get("progress_pred"))
        .ok_or_else(|| anyhow::anyhow!("reply has no `outputs_progress.progress_pred`"))?;
    let succ = v
        .get("outputs_success")
        .filter(|s| !s.is_null())
        .and_then(|s| s.get("success_probs"))
        .ok_or_else(|| {
            anyhow::anyhow!("reply has no `outputs_success.success_probs` (does the served model have a success head?)")
        })?;
    let p = per_sample(prog, "outputs_progress.progress_pred", lens)?;
    let s = per_sample(succ, "outputs_success.success_probs", lens)?;
    Ok(p.into_iter()
        .zip(s)
        .map(|(progress, success)| FrameScores { progress, success })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reply_parsing_checks_fields_and_lengths() -> anyhow::Result<()> {
        let ok = r#"{"outputs_preference": null,
            "outputs_progress": {"progress_pred": [[0.1, 0.2], [0.3, 0.4]]},
            "outputs_success": {"success_probs": [[0.0, 1.0], [[0.5], [0.25]]]}}"#;
        let s = parse_reply(ok, &[2, 2])?;
        assert_eq!(s[1].progress, vec![0.3, 0.4]);
        assert_eq!(s[1].success, vec![0.5, 0.25]);
        assert!(parse_reply(ok, &[2, 3])
            .unwrap_err()
            .to_string()
            .contains("has 2 frames, sent 3"));
        assert!(parse_reply(ok, &[2])
            .unwrap_err()
            .to_string()
            .contains("2 samples"));
        assert!(parse_reply("{not json", &[1])
            .unwrap_err()
            .to_string()
            .contains("malformed JSON"));
        let no_succ =
            r#"{"outputs_progress": {"progress_pred": [[0.1]]}, "outputs_success": null}"#;
        assert!(parse_reply(no_succ, &[1])
            .unwrap_err()
            .to_string()
            .contains("success head"));
        let bad = r#"{"outputs_progress": {"progress_pred": [["x"]]}, "outputs_success": {"success_probs": [[0.1]]}}"#;
        assert!(parse_reply(bad, &[1]).is_err());
        Ok(())
    }

    #[test]
    fn multipart_body_names_parts_like_robometer() -> anyhow::Result<()> {
        let f = FrameRgb::new(2, 1, vec![1, 2, 3, 4, 5, 6])?;
        let body = build_multipart(&[vec![f.clone(), f]], &["pick it".into()], false, "BND")?;
        let text = String::from_utf8_lossy(&body);
        assert!(text.contains(
            "name=\"sample_0_trajectory_frames\"; filename=\"sample_0_trajectory_frames.npy\""
        ));
        assert!(text.contains(r#""frames":{"__numpy_file__":"sample_0_trajectory_frames"}"#));
        assert!(text.contains(r#""frames_shape":[2,1,2,3]"#));
        assert!(text.contains("name=\"use_frame_steps\"\r\n\r\nfalse\r\n"));
        assert!(text.ends_with("--BND--\r\n"));
        let g = FrameRgb::new(1, 1, vec![0, 0, 0])?;
        let f = FrameRgb::new(2, 1, vec![0; 6])?;
        assert!(
            build_multipart(&[vec![f, g]], &["x".into()], false, "B").is_err(),
            "mixed sizes"
        );
        assert!(
            build_multipart(&[vec![]], &["x".into()], false, "B").is_err(),
            "no frames"
        );
        assert!(RobometerClient::new(RobometerConfig {
            url: "ftp://x".into(),
            ..Default::default()
        })
        .is_err());
        Ok(())
    }
}
