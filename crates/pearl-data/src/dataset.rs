//! LeRobot v3.0 reader: `meta/info.json`, `meta/tasks.parquet`, `meta/episodes/**.parquet`,
//! `data/chunk-XXX/file-XXX.parquet` (several episodes per file) and
//! `videos/<key>/chunk-XXX/file-XXX.mp4` (episodes back to back, located by the episodes
//! table's `from_timestamp`).
//!
//! Numeric columns are held in memory as f32; image-in-parquet features keep their encoded
//! PNG/JPEG bytes (decoded on access); video features are decoded one episode at a time by
//! ffmpeg into a cache bounded in bytes (oldest episode evicted first).

use crate::meta::{EpisodeMeta, FeatureInfo, Info, VideoSpan};
use crate::parquet_io::{self as pio, read_batches};
use crate::stats::FeatureStats;
use anyhow::{bail, Context, Result};
use image::RgbImage;
use std::collections::{BTreeMap, HashMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

/// Bytes of decoded video episodes kept in memory per dataset (RGB frames at native size).
pub const VIDEO_CACHE_BYTES: usize = 1 << 30;

type VideoKey = (String, usize);

#[derive(Default)]
struct VideoCache {
    map: HashMap<VideoKey, Arc<Vec<u8>>>,
    order: VecDeque<VideoKey>,
    bytes: usize,
}

/// A LeRobot v3.0 dataset opened from a local directory.
pub struct LeRobotDataset {
    root: PathBuf,
    info: Info,
    tasks: Vec<String>,
    episodes: Vec<EpisodeMeta>,
    numeric: BTreeMap<String, (usize, Vec<f32>)>,
    images: BTreeMap<String, Vec<Option<Vec<u8>>>>,
    /// Data file (index into `data_files`) of each row, for error messages.
    row_file: Vec<u32>,
    data_files: Vec<PathBuf>,
    /// Episode position (into `episodes`) of each row.
    row_episode: Vec<u32>,
    task_index: Vec<i64>,
    video_cache: Mutex<VideoCache>,
    video_cache_bytes: usize,
}

impl std::fmt::Debug for LeRobotDataset {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LeRobotDataset")
            .field("root", &self.root)
            .field("episodes", &self.episodes.len())
            .field("frames", &self.row_episode.len())
            .finish()
    }
}

fn parquet_files_under(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let rd = std::fs::read_dir(&d).with_context(|| format!("cannot list {}", d.display()))?;
        for e in rd {
            let p = e?.path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().is_some_and(|x| x == "parquet") {
                out.push(p);
            }
        }
    }
    out.sort();
    Ok(out)
}

fn read_tasks(root: &Path) -> Result<Vec<String>> {
    let path = root.join("meta/tasks.parquet");
    let mut pairs = Vec::new();
    for b in read_batches(&path)? {
        let idx = pio::i64_values(pio::column(&b, "task_index", &path)?)
            .with_context(|| format!("{}: column task_index", path.display()))?;
        // pandas writes the index (the task string) as a column named `task` (or
        // `__index_level_0__` when unnamed).
        let name = ["task", "__index_level_0__"]
            .into_iter()
            .find(|n| pio::has_column(&b, n))
            .with_context(|| format!("{}: no `task` column", path.display()))?;
        let strs = pio::string_lists(pio::column(&b, name, &path)?)
            .with_context(|| format!("{}: column {name}", path.display()))?;
        for (i, s) in idx.into_iter().zip(strs) {
            pairs.push((i, s.into_iter().next().unwrap_or_default()));
        }
    }
    pairs.sort();
    let tasks: Vec<String> = pairs.iter().map(|(_, s)| s.clone()).collect();
    for (k, (i, _)) in pairs.iter().enumerate() {
        if *i != k as i64 {
            bail!(
                "{}: task_index values are not 0..{}",
                path.display(),
                pairs.len()
            );
        }
    }
    Ok(tasks)
}

fn read_episodes(root: &Path, info: &Info) -> Result<Vec<EpisodeMeta>> {
    let dir = root.join("meta/episodes");
    let files = parquet_files_under(&dir)?;
    if files.is_empty() {
        bail!("no episodes parquet files under {}", dir.display());
    }
    let video_keys: Vec<&String> = info
        .features
        .iter()
        .filter(|(_, f)| f.is_video())
        .map(|(k, _)| k)
        .collect();
    let mut eps = Vec::new();
    for path in &files {
        for b in read_batches(path)? {
            let ctx = |c: &str| format!("{}: column {c}", path.display());
            let ints = |c: &str| -> Result<Vec<i64>> {
                pio::i64_values(pio::column(&b, c, path)?).with_context(|| ctx(c))
            };
            let ep_idx = ints("episode_index")?;
            let length = ints("length")?;
            let chunk = ints("data/chunk_index")?;
            let file = ints("data/file_index")?;
            let from = ints("dataset_from_index")?;
            let to = ints("dataset_to_index")?;
            let tasks = if pio::has_column(&b, "tasks") {
                pio::string_lists(pio::column(&b, "tasks", path)?).with_context(|| ctx("tasks"))?
            } else {
                vec![Vec::new(); b.num_rows()]
            };
            let mut vids: BTreeMap<String, Vec<VideoSpan>> = BTreeMap::new();
            for key in &video_keys {
                let p = format!("videos/{key}/");
                let vc = ints(&format!("{p}chunk_index"))?;
                let vf = ints(&format!("{p}file_index"))?;
                let c = format!("{p}from_timestamp");
                let t0 = pio::f64_values(pio::column(&b, &c, path)?).with_context(|| ctx(&c))?;
                let c = format!("{p}to_timestamp");
                let t1 = pio::f64_values(pio::column(&b, &c, path)?).with_context(|| ctx(&c))?;
                vids.insert(
                    key.to_string(),
                    (0..b.num_rows())
                        .map(|i| VideoSpan {
                            chunk: vc[i],
                            file: vf[i],
                            from_timestamp: t0[i],
                            to_timestamp: t1[i],
                        })
                        .collect(),
                );
            }
            for i in 0..b.num_rows() {
                if from[i] < 0 || to[i] < from[i] || length[i] != to[i] - from[i] {
                    bail!(
                        "{}: episode {} has inconsistent range [{}, {}) for length {}",
                        path.display(),
                        ep_idx[i],
                        from[i],
                        to[i],
                        length[i]
                    );
                }
                eps.push(EpisodeMeta {
                    episode_index: ep_idx[i] as usize,
                    tasks: tasks[i].clone(),
                    length: length[i] as usize,
                    data_chunk: chunk[i],
                    data_file: file[i],
                    from: from[i] as usize,
                    to: to[i] as usize,
                    videos: vids
                        .iter()
                        .map(|(k, v)| (k.clone(), v[i].clone()))
                        .collect(),
                });
            }
        }
    }
    eps.sort_by_key(|e| e.episode_index);
    Ok(eps)
}

/// Refuse an image of `w` x `h` pixels for feature `key` whose `info.json` shape says otherwise.
fn check_image_size(
    feat: &FeatureInfo,
    key: &str,
    w: u32,
    h: u32,
    file: &str,
    row: usize,
) -> Result<()> {
    let (fh, fw, _) = feat.hwc()?;
    if (h as usize, w as usize) != (fh, fw) {
        bail!(
            "{file}: `{key}` frame {row} is {w}x{h} (width x height) but meta/info.json declares {fw}x{fh} (shape {:?})",
            feat.shape
        );
    }
    Ok(())
}

impl LeRobotDataset {
    /// Open a dataset directory (reads metadata and all data parquet files).
    pub fn open(root: impl AsRef<Path>) -> Result<Self> {
        let root = root.as_ref().to_path_buf();
        if !root.is_dir() {
            bail!("dataset directory {} does not exist", root.display());
        }
        let info = Info::load(&root)?;
        let tasks = read_tasks(&root)?;
        let episodes = read_episodes(&root, &info)?;

        // Data files in the order the episodes reference them.
        let mut file_ids: Vec<(i64, i64)> = Vec::new();
        for e in &episodes {
            if !file_ids.contains(&(e.data_chunk, e.data_file)) {
                file_ids.push((e.data_chunk, e.data_file));
            }
        }
        let data_files: Vec<PathBuf> = file_ids
            .iter()
            .map(|&(c, f)| root.join(info.data_file(c, f)))
            .collect();

        let mut numeric: BTreeMap<String, (usize, Vec<f32>)> = BTreeMap::new();
        let mut images: BTreeMap<String, Vec<Option<Vec<u8>>>> = BTreeMap::new();
        let mut index = Vec::new();
        let mut row_file = Vec::new();
        for (fi, path) in data_files.iter().enumerate() {
            for b in read_batches(path)? {
                let n = b.num_rows();
                let idx = pio::i64_values(pio::column(&b, "index", path)?)
                    .with_context(|| format!("{}: column index", path.display()))?;
                index.extend(idx);
                row_file.extend(std::iter::repeat_n(fi as u32, n));
                for (key, feat) in &info.features {
                    if feat.is_video() || !(feat.is_numeric() || feat.dtype == "image") {
                        continue;
                    }
                    let col = pio::column(&b, key, path)?;
                    if feat.dtype == "image" {
                        let v = pio::image_bytes(col)
                            .with_context(|| format!("{}: column {key}", path.display()))?;
                        images.entry(key.clone()).or_default().extend(v);
                    } else {
                        let e = numeric
                            .entry(key.clone())
                            .or_insert_with(|| (feat.numel(), Vec::new()));
                        pio::numeric_rows(col, feat.numel(), &mut e.1).with_context(|| {
                            format!("{}: column {key} (shape {:?})", path.display(), feat.shape)
                        })?;
                    }
                }
            }
        }

        // Order rows by the global `index` column; it must be 0..N.
        let n = index.len();
        let mut order: Vec<usize> = (0..n).collect();
        if !index.windows(2).all(|w| w[0] < w[1]) {
            order.sort_by_key(|&i| index[i]);
        }
        for (k, &i) in order.iter().enumerate() {
            if index[i] != k as i64 {
                bail!(
                    "{}: the `index` column is not 0..{n} (found {} at position {k})",
                    root.display(),
                    index[i]
                );
            }
        }
        if order.iter().enumerate().any(|(k, &i)| k != i) {
            let reorder = |v: &mut Vec<f32>, d: usize| {
                let mut out = Vec::with_capacity(v.len());
                for &i in &order {
                    out.extend_from_slice(&v[i * d..(i + 1) * d]);
                }
                *v = out;
            };
            for (d, v) in numeric.values_mut() {
                reorder(v, *d);
            }
            for v in images.values_mut() {
                let mut old: Vec<Option<Vec<u8>>> = std::mem::take(v);
                *v = order.iter().map(|&i| old[i].take()).collect();
            }
            row_file = order.iter().map(|&i| row_file[i]).collect();
        }

        let mut row_episode = vec![u32::MAX; n];
        for (pos, e) in episodes.iter().enumerate() {
            if e.to > n {
                bail!(
                    "episode {} covers frames [{}, {}) but the data files hold {n} frames",
                    e.episode_index,
                    e.from,
                    e.to
                );
            }
            row_episode[e.from..e.to].fill(pos as u32);
        }
        if let Some(r) = row_episode.iter().position(|&p| p == u32::MAX) {
            bail!("frame {r} belongs to no episode of the episodes table");
        }
        let task_index: Vec<i64> = numeric
            .get("task_index")
            .map(|(_, v)| v.iter().map(|&x| x as i64).collect())
            .unwrap_or_else(|| vec![0; n]);
        if let Some(t) = task_index
            .iter()
            .find(|&&t| t < 0 || t as usize >= tasks.len())
        {
            bail!("task_index {t} is out of range for {} tasks", tasks.len());
        }
        if let Some((_, ep)) = numeric.get("episode_index") {
            for (r, &e) in ep.iter().enumerate() {
                if e as usize != episodes[row_episode[r] as usize].episode_index {
                    bail!("frame {r}: episode_index {e} disagrees with the episodes table");
                }
            }
        }
        // Stored images must have the size `info.json` declares: check the first frame of each
        // image feature here (its header only; an undecodable frame is reported when read),
        // every frame when it is decoded.
        for (key, col) in &images {
            let feat = &info.features[key];
            let Some(Some(bytes)) = col.first() else {
                continue;
            };
            let dims = image::ImageReader::new(std::io::Cursor::new(bytes))
                .with_guessed_format()
                .ok()
                .and_then(|r| r.into_dimensions().ok());
            if let Some((w, h)) = dims {
                let file = row_file
                    .first()
                    .and_then(|&f| data_files.get(f as usize))
                    .map(|p| p.display().to_string())
                    .unwrap_or_default();
                check_image_size(feat, key, w, h, &file, 0)?;
            }
        }
        Ok(Self {
            root,
            info,
            tasks,
            episodes,
            numeric,
            images,
            row_file,
            data_files,
            row_episode,
            task_index,
            video_cache: Mutex::new(VideoCache::default()),
            video_cache_bytes: VIDEO_CACHE_BYTES,
        })
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    pub fn info(&self) -> &Info {
        &self.info
    }

    pub fn fps(&self) -> u32 {
        self.info.fps
    }

    pub fn features(&self) -> &BTreeMap<String, FeatureInfo> {
        &self.info.features
    }

    pub fn feature(&self, key: &str) -> Result<&FeatureInfo> {
        self.info.feature(key)
    }

    pub fn num_frames(&self) -> usize {
        self.row_episode.len()
    }

    pub fn num_episodes(&self) -> usize {
        self.episodes.len()
    }

    pub fn episodes(&self) -> &[EpisodeMeta] {
        &self.episodes
    }

    pub fn tasks(&self) -> &[String] {
        &self.tasks
    }

    /// Episode position (into [`Self::episodes`]) and frame offset within it of a global row.
    pub fn locate(&self, row: usize) -> Result<(usize, usize)> {
        let p = *self
            .row_episode
            .get(row)
            .with_context(|| format!("frame {row} out of range ({})", self.num_frames()))?
            as usize;
        Ok((p, row - self.episodes[p].from))
    }

    pub fn task_index(&self, row: usize) -> usize {
        self.task_index.get(row).copied().unwrap_or(0) as usize
    }

    /// The instruction of a frame.
    pub fn task(&self, row: usize) -> &str {
        self.tasks
            .get(self.task_index(row))
            .map(|s| s.as_str())
            .unwrap_or("")
    }

    /// All values of a numeric feature as `(dim, [frames * dim])`.
    pub fn numeric(&self, key: &str) -> Result<(usize, &[f32])> {
        let (d, v) = self.numeric.get(key).with_context(|| {
            format!(
                "numeric feature `{key}` not found in {} (numeric: {})",
                self.root.display(),
                self.numeric.keys().cloned().collect::<Vec<_>>().join(", ")
            )
        })?;
        Ok((*d, v))
    }

    /// One frame of a numeric feature.
    pub fn row(&self, key: &str, row: usize) -> Result<&[f32]> {
        let (d, v) = self.numeric(key)?;
        v.get(row * d..(row + 1) * d)
            .with_context(|| format!("frame {row} out of range for `{key}`"))
    }

    /// The RGB image of a visual feature at a global row (native resolution).
    pub fn image(&self, key: &str, row: usize) -> Result<RgbImage> {
        let feat = self.feature(key)?;
        match feat.dtype.as_str() {
            "image" => {
                let col = self
                    .images
                    .get(key)
                    .with_context(|| format!("image feature `{key}` has no column"))?;
                let file = || {
                    self.row_file
                        .get(row)
                        .and_then(|&f| self.data_files.get(f as usize))
                        .map(|p| p.display().to_string())
                        .unwrap_or_default()
                };
                let bytes = col
                    .get(row)
                    .with_context(|| format!("frame {row} out of range for `{key}`"))?
                    .as_ref()
                    .with_context(|| format!("{}: `{key}` frame {row} has no bytes", file()))?;
                let img = image::load_from_memory(bytes).with_context(|| {
                    format!("{}: `{key}` frame {row} is not a valid image", file())
                })?;
                check_image_size(feat, key, img.width(), img.height(), &file(), row)?;
                Ok(img.to_rgb8())
            }
            "video" => {
                let (ep, off) = self.locate(row)?;
                let (h, w, _) = feat.hwc()?;
                let frames = self.video_episode(key, ep)?;
                let sz = h * w * 3;
                let buf = frames
                    .get(off * sz..(off + 1) * sz)
                    .with_context(|| format!("video `{key}` frame {off} of episode {ep}"))?
                    .to_vec();
                RgbImage::from_raw(w as u32, h as u32, buf).context("video frame buffer")
            }
            d => bail!("feature `{key}` has dtype {d}, not image/video"),
        }
    }

    /// Path of the mp4 that holds an episode's frames of a video feature.
    pub fn video_path(&self, key: &str, episode_pos: usize) -> Result<PathBuf> {
        let e = self
            .episodes
            .get(episode_pos)
            .with_context(|| format!("episode {episode_pos} out of range"))?;
        let span = e
            .videos
            .get(key)
            .with_context(|| format!("episode {} has no video `{key}`", e.episode_index))?;
        Ok(self
            .root
            .join(self.info.video_file(key, span.chunk, span.file)))
    }

    /// All frames of one episode of a video feature (HWC RGB, frame-major), cached.
    pub fn video_episode(&self, key: &str, episode_pos: usize) -> Result<Arc<Vec<u8>>> {
        let ck = (key.to_string(), episode_pos);
        if let Some(v) = self.lock_cache().map.get(&ck) {
            return Ok(v.clone());
        }
        let feat = self.feature(key)?;
        let (h, w, _) = feat.hwc()?;
        let path = self.video_path(key, episode_pos)?;
        let e = &self.episodes[episode_pos];
        let span = e
            .videos
            .get(key)
            .with_context(|| format!("episode {} has no video `{key}`", e.episode_index))?;
        let frames = Arc::new(super::video::decode_frames(
            &path,
            span.from_timestamp,
            self.fps(),
            e.length,
            w,
            h,
        )?);
        let mut c = self.lock_cache();
        if !c.map.contains_key(&ck) {
            c.bytes += frames.len();
            c.order.push_back(ck.clone());
            c.map.insert(ck, frames.clone());
            // Evict oldest first, always keeping the episode just decoded.
            while c.bytes > self.video_cache_bytes && c.order.len() > 1 {
                if let Some(old) = c.order.pop_front() {
                    if let Some(v) = c.map.remove(&old) {
                        c.bytes -= v.len();
                    }
                }
            }
        }
        Ok(frames)
    }

    fn lock_cache(&self) -> std::sync::MutexGuard<'_, VideoCache> {
        self.video_cache.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Memory budget of the decoded-video cache (default [`VIDEO_CACHE_BYTES`]).
    pub fn set_video_cache_bytes(&mut self, bytes: usize) {
        self.video_cache_bytes = bytes;
    }

    /// `meta/stats.json` as written by the dataset's producer (None if absent).
    pub fn stored_stats(&self) -> Result<Option<BTreeMap<String, FeatureStats>>> {
        let path = self.root.join("meta/stats.json");
        if !path.exists() {
            return Ok(None);
        }
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        let v: serde_json::Value = serde_json::from_str(&text)
            .with_context(|| format!("{} is not valid JSON", path.display()))?;
        let obj = v
            .as_object()
            .with_context(|| format!("{}: expected an object", path.display()))?;
        let mut out = BTreeMap::new();
        for (k, s) in obj {
            out.insert(
                k.clone(),
                FeatureStats::from_lerobot_json(s)
                    .with_context(|| format!("{}: feature {k}", path.display()))?,
            );
        }
        Ok(Some(out))
    }
}
