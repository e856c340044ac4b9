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

/// The ffprobe binary (override with `PEARL_FFPROBE`; else the `ffprobe` beside
/// `PEARL_FFMPEG` when that is a path, else `ffprobe`).
pub fn ffprobe_bin() -> String {
    if let Ok(p) = std::env::var("PEARL_FFPROBE") {
        return p;
    }
    let ff = ffmpeg_bin();
    let path = Path::new(&ff);
    match (path.parent(), path.file_name().and_then(|n| n.to_str())) {
        (Some(dir), Some(name)) if !dir.as_os_str().is_empty() && name.contains("ffmpeg") => dir
            .join(name.replace("ffmpeg", "ffprobe"))
            .to_string_lossy()
            .into_owned(),
        _ => "ffprobe".into(),
    }
}

/// `(width, height)` of the first video stream of `path`, or `None` when ffprobe cannot be
/// run (the decoded length is checked instead).
pub fn probe_frame_size(path: &Path) -> Result<Option<(usize, usize)>> {
    let out = match Command::new(ffprobe_bin())
        .args(["-v", "error", "-select_streams", "v:0"])
        .args(["-show_entries", "stream=width,height", "-of", "csv=p=0:s=x"])
        .arg(path)
        .stdin(Stdio::null())
        .output()
    {
        Ok(o) => o,
        Err(_) => return Ok(None),
    };
    let text = String::from_utf8_lossy(&out.stdout);
    let parsed = text.trim().lines().next().and_then(|l| {
        let (w, h) = l.trim().trim_end_matches('x').split_once('x')?;
        Some((w.parse().ok()?, h.parse().ok()?))
    });
    match parsed {
        Some(wh) if out.status.success() => Ok(Some(wh)),
        _ => bail!(
            "cannot read the frame size of video {}: {}",
            path.display(),
            String::from_utf8_lossy(&out.stderr).trim()
        ),
    }
}

/// Decode `n_frames` RGB frames of `width x height` starting at `from_timestamp` (seconds).
/// Returns `n_frames * height * width * 3` bytes (HWC, frame-major). The seek point is moved
/// back half a frame so that rounding in the stored timestamps never skips the first frame.
///
/// `width x height` is what the dataset declares (`meta/info.json`); a video whose frames
/// have another size is an error naming both (frames are never rescaled to fit).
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
    let size_error = |vw: usize, vh: usize| {
        anyhow::anyhow!(
            "video {} has {vw}x{vh} (width x height) frames but the dataset (meta/info.json) \
             declares {width}x{height}",
            path.display()
        )
    };
    if let Some((vw, vh)) = probe_frame_size(path)? {
        if (vw, vh) != (width, height) {
            return Err(size_error(vw, vh));
        }
    }
    let seek = (from_timestamp - 0.5 / fps.max(1) as f64).max(0.0);
    let out = Command::new(ffmpeg_bin())
        .args(["-nostdin", "-v", "error", "-ss"])
        .arg(format!("{seek:.6}"))
        .arg("-i")
        .arg(path)
        .args(["-frames:v", &n_frames.to_string()])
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
    if frame == 0 || !out.stdout.len().is_multiple_of(frame) {
        // Only reached without ffprobe: the frames are not `width x height`.
        bail!(
            "video {} decoded to {} bytes, not a whole number of {width}x{height} RGB frames: \
             its frame size differs from what the dataset (meta/info.json) declares",
            path.display(),
            out.stdout.len()
        );
    }
    let got = out.stdout.len() / frame;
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

#[cfg(test)]
mod tests {
    use super::*;

    fn have_ffmpeg() -> bool {
        Command::new(ffmpeg_bin())
            .arg("-version")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success())
    }

    #[test]
    fn a_frame_size_other_than_declared_is_an_error() {
        if !have_ffmpeg() {
            eprintln!("skipped: no ffmpeg");
            return;
        }
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("v.mp4");
        let (w, h, n) = (32, 24, 3);
        let frames: Vec<u8> = (0..n * w * h * 3).map(|i| (i % 251) as u8).collect();
        let enc = VideoEncoder {
            codec: "mpeg4".into(),
            preset: None,
            ..VideoEncoder::default()
        };
        encode_frames(&path, &frames, w, h, 10, &enc).unwrap();
        assert_eq!(
            decode_frames(&path, 0.0, 10, n, w, h).unwrap().len(),
            n * w * h * 3
        );
        for (dw, dh) in [(64, 48), (24, 32), (32, 25)] {
            let e = decode_frames(&path, 0.0, 10, n, dw, dh)
                .unwrap_err()
                .to_string();
            assert!(
                e.contains("32x24") && e.contains(&format!("{dw}x{dh}")) && e.contains("info.json"),
                "{e}"
            );
        }
        // Without ffprobe the decoded length catches it.
        std::env::set_var("PEARL_FFPROBE", dir.path().join("no-such-ffprobe"));
        let e = decode_frames(&path, 0.0, 10, n, 64, 48)
            .unwrap_err()
            .to_string();
        std::env::remove_var("PEARL_FFPROBE");
        assert!(e.contains("info.json"), "{e}");
    }
}
