//! LeRobot v3.0 metadata: `meta/info.json`, path templates, feature descriptions.

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// The codebase version this crate reads and writes.
pub const CODEBASE_VERSION: &str = "v3.0";
/// lerobot's default templates.
pub const DATA_PATH: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
pub const VIDEO_PATH: &str = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4";
pub const EPISODES_PATH: &str =
    "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";

/// Columns lerobot adds to every dataset.
pub const DEFAULT_FEATURES: [&str; 5] = [
    "timestamp",
    "frame_index",
    "episode_index",
    "index",
    "task_index",
];

/// One entry of `info.json`'s `features`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FeatureInfo {
    pub dtype: String,
    pub shape: Vec<usize>,
    #[serde(default)]
    pub names: serde_json::Value,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub info: Option<serde_json::Value>,
}

impl FeatureInfo {
    pub fn new(dtype: &str, shape: &[usize]) -> Self {
        Self {
            dtype: dtype.into(),
            shape: shape.to_vec(),
            names: serde_json::Value::Null,
            info: None,
        }
    }

    /// `image` (bytes in the parquet) or `video` (an mp4 file per chunk/file).
    pub fn is_visual(&self) -> bool {
        self.dtype == "image" || self.dtype == "video"
    }

    pub fn is_video(&self) -> bool {
        self.dtype == "video"
    }

    /// Numeric features (stored as scalars or fixed-size lists in the parquet).
    pub fn is_numeric(&self) -> bool {
        matches!(
            self.dtype.as_str(),
            "float32"
                | "float64"
                | "float16"
                | "int64"
                | "int32"
                | "int16"
                | "int8"
                | "uint8"
                | "bool"
        )
    }

    /// Number of scalars per frame.
    pub fn numel(&self) -> usize {
        self.shape.iter().product::<usize>().max(1)
    }

    /// `(height, width, channels)` for a visual feature (lerobot stores `[H, W, C]`; names
    /// `["channel", "height", "width"]` mark a channel-first shape).
    pub fn hwc(&self) -> Result<(usize, usize, usize)> {
        if self.shape.len() != 3 {
            bail!("visual feature has shape {:?}, expected 3 dims", self.shape);
        }
        let channel_first = self
            .names
            .as_array()
            .and_then(|n| n.first())
            .and_then(|n| n.as_str())
            .is_some_and(|n| n.starts_with("channel"));
        let s = &self.shape;
        Ok(if channel_first {
            (s[1], s[2], s[0])
        } else {
            (s[0], s[1], s[2])
        })
    }
}

/// `meta/info.json`. Fields not named here are kept in `extra` and written back unchanged.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Info {
    pub codebase_version: String,
    pub fps: u32,
    pub features: BTreeMap<String, FeatureInfo>,
    pub total_episodes: usize,
    pub total_frames: usize,
    pub total_tasks: usize,
    #[serde(default = "default_chunks_size")]
    pub chunks_size: usize,
    pub data_path: String,
    #[serde(default)]
    pub video_path: Option<String>,
    #[serde(flatten)]
    pub extra: BTreeMap<String, serde_json::Value>,
}

fn default_chunks_size() -> usize {
    1000
}

impl Info {
    pub fn load(root: &Path) -> Result<Info> {
        let path = root.join("meta/info.json");
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        let info: Info = serde_json::from_str(&text)
            .with_context(|| format!("{} is not a valid LeRobot info.json", path.display()))?;
        if info.codebase_version != CODEBASE_VERSION {
            bail!(
                "{}: codebase_version {} is not supported (only {CODEBASE_VERSION})",
                path.display(),
                info.codebase_version
            );
        }
        Ok(info)
    }

    pub fn feature(&self, key: &str) -> Result<&FeatureInfo> {
        self.features.get(key).with_context(|| {
            format!(
                "feature `{key}` is not in info.json (features: {})",
                self.features.keys().cloned().collect::<Vec<_>>().join(", ")
            )
        })
    }

    pub fn data_file(&self, chunk: i64, file: i64) -> String {
        format_template(
            &self.data_path,
            &[("chunk_index", chunk), ("file_index", file)],
            &[],
        )
    }

    pub fn video_file(&self, key: &str, chunk: i64, file: i64) -> String {
        let tpl = self.video_path.as_deref().unwrap_or(VIDEO_PATH);
        format_template(
            tpl,
            &[("chunk_index", chunk), ("file_index", file)],
            &[("video_key", key)],
        )
    }
}

/// Python-style `{name}` / `{name:03d}` substitution for lerobot's path templates.
pub fn format_template(tpl: &str, ints: &[(&str, i64)], strs: &[(&str, &str)]) -> String {
    let mut out = String::new();
    let mut rest = tpl;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let Some(close) = rest[open..].find('}') else {
            out.push_str(&rest[open..]);
            return out;
        };
        let field = &rest[open + 1..open + close];
        let (name, spec) = field.split_once(':').unwrap_or((field, ""));
        if let Some((_, v)) = ints.iter().find(|(n, _)| *n == name) {
            let width: usize = spec
                .trim_end_matches('d')
                .trim_start_matches('0')
                .parse()
                .unwrap_or(0);
            out.push_str(&format!("{v:0width$}"));
        } else if let Some((_, v)) = strs.iter().find(|(n, _)| *n == name) {
            out.push_str(v);
        } else {
            out.push_str(&rest[open..open + close + 1]);
        }
        rest = &rest[open + close + 1..];
    }
    out.push_str(rest);
    out
}

/// One row of the episodes table.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeMeta {
    pub episode_index: usize,
    pub tasks: Vec<String>,
    pub length: usize,
    pub data_chunk: i64,
    pub data_file: i64,
    /// Global frame range `[from, to)` (the `index` column).
    pub from: usize,
    pub to: usize,
    /// Per video key: (chunk, file, from_timestamp, to_timestamp).
    pub videos: BTreeMap<String, VideoSpan>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct VideoSpan {
    pub chunk: i64,
    pub file: i64,
    pub from_timestamp: f64,
    pub to_timestamp: f64,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn templates_format_like_python() {
        assert_eq!(
            format_template(DATA_PATH, &[("chunk_index", 3), ("file_index", 12)], &[]),
            "data/chunk-003/file-012.parquet"
        );
        assert_eq!(
            format_template(
                VIDEO_PATH,
                &[("chunk_index", 0), ("file_index", 1)],
                &[("video_key", "observation.images.wrist_image")]
            ),
            "videos/observation.images.wrist_image/chunk-000/file-001.mp4"
        );
    }

    #[test]
    fn hwc_from_names() {
        let mut f = FeatureInfo::new("image", &[3, 8, 16]);
        f.names = serde_json::json!(["channel", "height", "width"]);
        assert_eq!(f.hwc().unwrap(), (8, 16, 3));
        assert_eq!(
            FeatureInfo::new("video", &[8, 16, 3]).hwc().unwrap(),
            (8, 16, 3)
        );
    }
}
