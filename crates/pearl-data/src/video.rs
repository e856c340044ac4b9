//! MP4 decoding and encoding through the system `ffmpeg` (a subprocess; `apt-get install -y
//! ffmpeg`, whose build includes dav1d/libaom for lerobot's AV1 files and libsvtav1 to write them).

use anyhow::{bail, Context, Result};
use std::io::{Read, Write};
use std::path::Path;
use std::process::{Command, Stdio};

/// The ffmpeg binary (override with `PEARL_FFMPEG`).
pub fn ffmpeg_bin() -> String {
    std::env::var("PEARL_FFMPEG").unwrap_or_else(|_| "ffmpeg".into())
}

/// Decode `n_frames` RGB frames of `width x height` starting at `from_timestamp` (seconds).
/// Returns `n_frames * height * width * 3` bytes (HWC, frame-major). The seek point is moved
/// back half a frame so that rounding in the stored timestamps never skips the first frame.
pub fn decode_frames(
    path: &Path,
    from_timestamp: f64,
    fps: u32,
    n_frames: usize,
    width: usize,
    height: usize,
) -> Result<Vec<u8>> {
    if !path.is_file() {
        bail!("video file {} does not exist", path.display());
    }
    let seek = (from_timestamp - 0.5 / fps.max(1) as f64).max(0.0);
    let out = Command::new(ffmpeg_bin())
        .args(["-nostdin", "-v", "error", "-ss"])
        .arg(format!("{seek:.6}"))
        .arg("-i")
        .arg(path)
        .args(["-frames:v", &n_frames.to_string()])
        .args(["-vf", &format!("scale={width}:{height}")])
        .args(["-f", "rawvideo", "-pix_fmt", "rgb24", "-"])
        .stdin(Stdio::null())
        .output()
        .with_context(|| {
            format!(
                "cannot run `{}` to decode {} (install it: apt-get install -y ffmpeg)",
                ffmpeg_bin(),
                path.display()
            )
        })?;
    if !out.status.success() {
        bail!(
            "ffmpeg failed to decode {}: {}",
            path.display(),
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    let frame = width * height * 3;
    let got = out.stdout.len() / frame.max(1);
    if got < n_frames {
        bail!(
            "video {} holds {got} frames from t={from_timestamp:.4}s, the episode needs {n_frames}",
            path.display()
        );
    }
    let mut v = out.stdout;
    v.truncate(n_frames * frame);
    Ok(v)
}

/// Encoder settings for [`encode_frames`]. The default mirrors lerobot's (AV1 via libsvtav1,
/// yuv420p, GOP 2, CRF 30); frames under 64 px go through libaom-av1 instead (same codec, AV1),
/// since Debian's SVT-AV1 rejects them.
#[derive(Clone, Debug)]
pub struct VideoEncoder {
    pub codec: String,
    pub pix_fmt: String,
    pub gop: u32,
    pub crf: u32,
    pub preset: Option<String>,
}

impl Default for VideoEncoder {
    fn default() -> Self {
        Self {
            codec: "libsvtav1".into(),
            pix_fmt: "yuv420p".into(),
            gop: 2,
            crf: 30,
            preset: Some("12".into()),
        }
    }
}

impl VideoEncoder {
    /// The `info` block lerobot stores with a video feature.
    pub fn info_json(&self, width: usize, height: usize, fps: u32) -> serde_json::Value {
        let codec = match self.codec.as_str() {
            "libsvtav1" | "libaom-av1" | "librav1e" => "av1",
            "libx264" => "h264",
            "libx265" => "hevc",
            c => c,
        };
        serde_json::json!({
            "video.height": height, "video.width": width, "video.codec": codec,
            "video.pix_fmt": self.pix_fmt, "video.fps": fps, "video.channels": 3,
            "has_audio": false, "video.g": self.gop, "video.crf": self.crf,
            "is_depth_map": false,
        })
    }
}

/// Encode HWC RGB frames (`frames.len() == n * height * width * 3`) into `path`.
pub fn encode_frames(
    path: &Path,
    frames: &[u8],
    width: usize,
    height: usize,
    fps: u32,
    enc: &VideoEncoder,
) -> Result<()> {
    let frame = width * height * 3;
    if frame == 0 || !frames.len().is_multiple_of(frame) {
        bail!(
            "encode {}: {} bytes is not a whole number of {width}x{height} RGB frames",
            path.display(),
            frames.len()
        );
    }
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    // Debian's ffmpeg links an SVT-AV1 that refuses frames under 64 px: use libaom there.
    let codec = if enc.codec == "libsvtav1" && width.min(height) < 64 {
        "libaom-av1"
    } else {
        enc.codec.as_str()
    };
    let mut cmd = Command::new(ffmpeg_bin());
    cmd.args([
        "-nostdin", "-v", "error", "-y", "-f", "rawvideo", "-pix_fmt", "rgb24",
    ])
    .args(["-s", &format!("{width}x{height}"), "-r", &fps.to_string()])
    .args(["-i", "-", "-c:v", codec, "-pix_fmt", &enc.pix_fmt])
    .args(["-g", &enc.gop.to_string(), "-crf", &enc.crf.to_string()]);
    match codec {
        "libsvtav1" => {
            if let Some(p) = &enc.preset {
                cmd.args(["-preset", p]);
            }
        }
        "libaom-av1" => {
            cmd.args(["-b:v", "0", "-cpu-used", "8", "-row-mt", "1"]);
        }
        _ => {
            if let Some(p) = &enc.preset {
                cmd.args(["-preset", p]);
            }
        }
    }
    let mut child = cmd
        .arg(path)
        .stdin(Stdio::piped())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .with_context(|| {
            format!(
                "cannot run `{}` to encode {} (install it: apt-get install -y ffmpeg)",
                ffmpeg_bin(),
                path.display()
            )
        })?;
    let write_res = child
        .stdin
        .take()
        .context("ffmpeg stdin")?
        .write_all(frames);
    let mut err = String::new();
    if let Some(mut e) = child.stderr.take() {
        let _ = e.read_to_string(&mut err);
    }
    let status = child.wait()?;
    if !status.success() || write_res.is_err() {
        bail!("ffmpeg failed to encode {}: {}", path.display(), err.trim());
    }
    Ok(())
}
