//! LeRobot v3.0 writer, laid out as lerobot 0.6 writes it: several episodes per
//! `data/chunk-XXX/file-XXX.parquet` (HF `Image` structs of PNG bytes for `image` features,
//! fixed-size lists for vectors, the default columns), `videos/<key>/chunk-XXX/file-XXX.mp4`
//! for `video` features (episodes back to back, AV1 by default), the episodes table, the tasks
//! table (task string as the pandas index), `info.json` and `stats.json` (per-episode statistics
//! computed as lerobot does, from the frames before video encoding, aggregated as lerobot does).

use crate::meta::{
    FeatureInfo, Info, CODEBASE_VERSION, DATA_PATH, DEFAULT_FEATURES, EPISODES_PATH, VIDEO_PATH,
};
use crate::stats::FeatureStats;
use crate::stats::{lerobot_episode_stats, lerobot_image_stride, lerobot_sample_indices};
use crate::video::{encode_frames, VideoEncoder};
use anyhow::{bail, Context, Result};
use arrow::array::{
    Array, ArrayRef, BinaryBuilder, FixedSizeListArray, Float32Array, Float64Array, Int64Array,
    ListBuilder, StringArray, StringBuilder, StructArray,
};
use arrow::datatypes::{DataType, Field, Schema};
use arrow::record_batch::RecordBatch;
use image::RgbImage;
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// One value of a frame.
#[derive(Clone, Debug)]
pub enum FrameValue {
    Numeric(Vec<f32>),
    Image(RgbImage),
}

/// A frame: one value per user feature (the default columns are filled in).
pub type Frame = BTreeMap<String, FrameValue>;

/// Writer settings.
#[derive(Clone, Debug)]
pub struct WriterConfig {
    pub fps: u32,
    /// User features (dtype `image`, `video`, `float32`, `float64` or `int64`).
    pub features: BTreeMap<String, FeatureInfo>,
    pub robot_type: Option<String>,
    pub video: VideoEncoder,
    /// Episodes per data/video file before a new file is started.
    pub episodes_per_file: usize,
    pub chunks_size: usize,
}

impl WriterConfig {
    pub fn new(fps: u32, features: BTreeMap<String, FeatureInfo>) -> Self {
        Self {
            fps,
            features,
            robot_type: None,
            video: VideoEncoder::default(),
            episodes_per_file: 1000,
            chunks_size: 1000,
        }
    }
}

#[derive(Clone, Debug)]
struct EpisodeRecord {
    index: usize,
    task: String,
    length: usize,
    file_counter: usize,
    from: usize,
    /// Per video key: frames of this episode's file before it.
    video_offset: usize,
}

/// A buffered data row: frame, frame_index, episode, index, task_index.
type Row = (Frame, usize, usize, usize, usize);
type RowField = fn(&Row) -> i64;

/// Streams episodes to disk (see the module docs).
pub struct DatasetWriter {
    root: PathBuf,
    cfg: WriterConfig,
    tasks: Vec<String>,
    task_ids: HashMap<String, usize>,
    episodes: Vec<EpisodeRecord>,
    /// Frames of the episode being recorded.
    current: Vec<Frame>,
    /// Rows of the data file being filled.
    file_rows: Vec<Row>,
    file_videos: BTreeMap<String, Vec<u8>>,
    file_counter: usize,
    episodes_in_file: usize,
    total_frames: usize,
    episode_stats: BTreeMap<String, Vec<FeatureStats>>,
}

fn check_feature(key: &str, f: &FeatureInfo) -> Result<()> {
    match f.dtype.as_str() {
        "image" | "video" => {
            let (_, _, c) = f.hwc()?;
            if c != 3 {
                bail!("feature `{key}`: only RGB (3-channel) images are written, got {c}");
            }
        }
        "float32" | "float64" | "int64" => {}
        d => bail!(
            "feature `{key}`: dtype {d} cannot be written (image, video, float32, float64, int64)"
        ),
    }
    Ok(())
}

impl DatasetWriter {
    /// Start a dataset in `root`, which must not exist or be empty.
    pub fn create(root: impl AsRef<Path>, cfg: WriterConfig) -> Result<Self> {
        let root = root.as_ref().to_path_buf();
        if root.exists()
            && std::fs::read_dir(&root)
                .with_context(|| format!("cannot list {}", root.display()))?
                .next()
                .is_some()
        {
            bail!("{} already exists and is not empty", root.display());
        }
        for (k, f) in &cfg.features {
            if DEFAULT_FEATURES.contains(&k.as_str()) {
                bail!("feature `{k}` is a default column; do not declare it");
            }
            check_feature(k, f)?;
        }
        std::fs::create_dir_all(root.join("meta"))
            .with_context(|| format!("cannot create {}", root.display()))?;
        Ok(Self {
            root,
            cfg,
            tasks: Vec::new(),
            task_ids: HashMap::new(),
            episodes: Vec::new(),
            current: Vec::new(),
            file_rows: Vec::new(),
            file_videos: BTreeMap::new(),
            file_counter: 0,
            episodes_in_file: 0,
            total_frames: 0,
            episode_stats: BTreeMap::new(),
        })
    }

    /// Add a frame to the current episode (every declared feature, right shapes).
    pub fn add_frame(&mut self, frame: Frame) -> Result<()> {
        for (k, f) in &self.cfg.features {
            let v = frame
                .get(k)
                .with_context(|| format!("frame is missing feature `{k}`"))?;
            match (v, f.is_visual()) {
                (FrameValue::Image(img), true) => {
                    let (h, w, _) = f.hwc()?;
                    if img.dimensions() != (w as u32, h as u32) {
                        bail!(
                            "feature `{k}`: image is {:?}, expected {w}x{h}",
                            img.dimensions()
                        );
                    }
                }
                (FrameValue::Numeric(x), false) => {
                    if x.len() != f.numel() {
                        bail!("feature `{k}`: {} values, expected {:?}", x.len(), f.shape);
                    }
                }
                _ => bail!("feature `{k}`: value kind does not match dtype {}", f.dtype),
            }
        }
        if let Some(extra) = frame.keys().find(|k| !self.cfg.features.contains_key(*k)) {
            bail!("frame has undeclared feature `{extra}`");
        }
        self.current.push(frame);
        Ok(())
    }

    /// Close the current episode with its instruction.
    pub fn save_episode(&mut self, task: &str) -> Result<()> {
        if self.current.is_empty() {
            bail!("save_episode: the episode has no frames");
        }
        let task_index = match self.task_ids.get(task) {
            Some(&i) => i,
            None => {
                self.tasks.push(task.to_string());
                self.task_ids.insert(task.to_string(), self.tasks.len() - 1);
                self.tasks.len() - 1
            }
        };
        let ep = self.episodes.len();
        let frames = std::mem::take(&mut self.current);
        let length = frames.len();
        let from = self.total_frames;
        self.episode_stats_for(&frames, ep, from, task_index)?;
        let video_offset = self
            .cfg
            .features
            .iter()
            .find(|(_, f)| f.is_video())
            .map(|(k, f)| {
                let (h, w, _) = f.hwc().unwrap_or((1, 1, 3));
                self.file_videos.get(k).map_or(0, |v| v.len() / (h * w * 3))
            })
            .unwrap_or(0);
        for (t, fr) in frames.into_iter().enumerate() {
            for (k, f) in &self.cfg.features {
                if let (true, Some(FrameValue::Image(img))) = (f.is_video(), fr.get(k)) {
                    self.file_videos
                        .entry(k.clone())
                        .or_default()
                        .extend_from_slice(img.as_raw());
                }
            }
            self.file_rows.push((fr, t, ep, from + t, task_index));
        }
        self.episodes.push(EpisodeRecord {
            index: ep,
            task: task.to_string(),
            length,
            file_counter: self.file_counter,
            from,
            video_offset,
        });
        self.total_frames += length;
        self.episodes_in_file += 1;
        if self.episodes_in_file >= self.cfg.episodes_per_file.max(1) {
            self.flush_file()?;
        }
        Ok(())
    }

    fn chunk_file(&self, counter: usize) -> (i64, i64) {
        let cs = self.cfg.chunks_size.max(1);
        ((counter / cs) as i64, (counter % cs) as i64)
    }

    fn episode_stats_for(
        &mut self,
        frames: &[Frame],
        ep: usize,
        from: usize,
        task_index: usize,
    ) -> Result<()> {
        let n = frames.len();
        let mut push = |k: &str, s: FeatureStats| {
            self.episode_stats.entry(k.to_string()).or_default().push(s);
        };
        for (k, f) in &self.cfg.features {
            if f.is_visual() {
                let (h, w, _) = f.hwc()?;
                let stride = lerobot_image_stride(h, w);
                let picks = lerobot_sample_indices(n);
                let mut rows = Vec::new();
                for &t in &picks {
                    if let Some(FrameValue::Image(img)) = frames[t].get(k) {
                        for y in (0..h).step_by(stride) {
                            for x in (0..w).step_by(stride) {
                                let p = img.get_pixel(x as u32, y as u32);
                                rows.extend(p.0.iter().map(|&v| v as f32));
                            }
                        }
                    }
                }
                let s = lerobot_episode_stats(&rows, 3, picks.len() as u64)?;
                push(k, crate::dataset_stats::scale_stats(s, 1.0 / 255.0));
            } else {
                let mut rows = Vec::with_capacity(n * f.numel());
                for fr in frames {
                    if let Some(FrameValue::Numeric(x)) = fr.get(k) {
                        rows.extend_from_slice(x);
                    }
                }
                push(k, lerobot_episode_stats(&rows, f.numel(), n as u64)?);
            }
        }
        let col = |g: &dyn Fn(usize) -> f32| (0..n).map(g).collect::<Vec<f32>>();
        let fps = self.cfg.fps as f32;
        let defaults: [(&str, Vec<f32>); 5] = [
            ("timestamp", col(&|t| t as f32 / fps)),
            ("frame_index", col(&|t| t as f32)),
            ("episode_index", col(&|_| ep as f32)),
            ("index", col(&|t| (from + t) as f32)),
            ("task_index", col(&|_| task_index as f32)),
        ];
        for (k, v) in defaults {
            push(k, lerobot_episode_stats(&v, 1, n as u64)?);
        }
        Ok(())
    }

    fn flush_file(&mut self) -> Result<()> {
        if self.file_rows.is_empty() {
            return Ok(());
        }
        let (chunk, file) = self.chunk_file(self.file_counter);
        let rel = crate::meta::format_template(
            DATA_PATH,
            &[("chunk_index", chunk), ("file_index", file)],
            &[],
        );
        let path = self.root.join(&rel);
        let batch = self.data_batch()?;
        write_parquet(&path, &batch)?;
        for (k, frames) in std::mem::take(&mut self.file_videos) {
            let f = &self.cfg.features[&k];
            let (h, w, _) = f.hwc()?;
            let vp = self.root.join(crate::meta::format_template(
                VIDEO_PATH,
                &[("chunk_index", chunk), ("file_index", file)],
                &[("video_key", &k)],
            ));
            encode_frames(&vp, &frames, w, h, self.cfg.fps, &self.cfg.video)?;
        }
        self.file_rows.clear();
        self.file_counter += 1;
        self.episodes_in_file = 0;
        Ok(())
    }

    fn data_batch(&self) -> Result<RecordBatch> {
        let rows = &self.file_rows;
        let mut fields = Vec::new();
        let mut cols: Vec<ArrayRef> = Vec::new();
        let mut hf = serde_json::Map::new();
        for (k, f) in &self.cfg.features {
            if f.is_video() {
                continue;
            }
            if f.dtype == "image" {
                let mut bytes = BinaryBuilder::new();
                let mut paths = StringBuilder::new();
                for (i, (fr, ..)) in rows.iter().enumerate() {
                    let Some(FrameValue::Image(img)) = fr.get(k) else {
                        bail!("row {i}: `{k}` is not an image");
                    };
                    let mut png = Vec::new();
                    img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
                        .with_context(|| format!("PNG encoding of `{k}`"))?;
                    bytes.append_value(&png);
                    paths.append_value(format!("frame-{:06}.png", rows[i].1));
                }
                let st = StructArray::from(vec![
                    (
                        Arc::new(Field::new("bytes", DataType::Binary, true)),
                        Arc::new(bytes.finish()) as ArrayRef,
                    ),
                    (
                        Arc::new(Field::new("path", DataType::Utf8, true)),
                        Arc::new(paths.finish()) as ArrayRef,
                    ),
                ]);
                fields.push(Field::new(k, st.data_type().clone(), true));
                cols.push(Arc::new(st));
                hf.insert(k.clone(), serde_json::json!({"_type": "Image"}));
                continue;
            }
            let numel = f.numel();
            let mut flat = Vec::with_capacity(rows.len() * numel);
            for (fr, ..) in rows {
                if let Some(FrameValue::Numeric(x)) = fr.get(k) {
                    flat.extend_from_slice(x);
                }
            }
            let (arr, dt): (ArrayRef, DataType) = match f.dtype.as_str() {
                "float32" => (Arc::new(Float32Array::from(flat)), DataType::Float32),
                "float64" => (
                    Arc::new(Float64Array::from(
                        flat.iter().map(|&v| v as f64).collect::<Vec<_>>(),
                    )),
                    DataType::Float64,
                ),
                _ => (
                    Arc::new(Int64Array::from(
                        flat.iter().map(|&v| v as i64).collect::<Vec<_>>(),
                    )),
                    DataType::Int64,
                ),
            };
            if f.shape.len() == 1 && f.shape[0] == 1 {
                fields.push(Field::new(k, dt.clone(), true));
                cols.push(arr);
                hf.insert(
                    k.clone(),
                    serde_json::json!({"dtype": f.dtype, "_type": "Value"}),
                );
            } else {
                let item = Arc::new(Field::new("element", dt, true));
                let list = FixedSizeListArray::try_new(item, numel as i32, arr, None)?;
                fields.push(Field::new(k, list.data_type().clone(), true));
                cols.push(Arc::new(list));
                hf.insert(
                    k.clone(),
                    serde_json::json!({"feature": {"dtype": f.dtype, "_type": "Value"},
                                       "length": numel, "_type": "List"}),
                );
            }
        }
        let fps = self.cfg.fps as f32;
        fields.push(Field::new("timestamp", DataType::Float32, true));
        cols.push(Arc::new(Float32Array::from(
            rows.iter().map(|r| r.1 as f32 / fps).collect::<Vec<_>>(),
        )));
        hf.insert(
            "timestamp".into(),
            serde_json::json!({"dtype": "float32", "_type": "Value"}),
        );
        let ints: [(&str, RowField); 4] = [
            ("frame_index", |r| r.1 as i64),
            ("episode_index", |r| r.2 as i64),
            ("index", |r| r.3 as i64),
            ("task_index", |r| r.4 as i64),
        ];
        for (name, g) in ints {
            fields.push(Field::new(name, DataType::Int64, true));
            cols.push(Arc::new(Int64Array::from(
                rows.iter().map(g).collect::<Vec<_>>(),
            )));
            hf.insert(
                name.into(),
                serde_json::json!({"dtype": "int64", "_type": "Value"}),
            );
        }
        let mut md = HashMap::new();
        md.insert(
            "huggingface".to_string(),
            serde_json::json!({"info": {"features": hf}}).to_string(),
        );
        let schema = Arc::new(Schema::new(fields).with_metadata(md));
        Ok(RecordBatch::try_new(schema, cols)?)
    }

    /// Write the remaining file, the episodes and tasks tables, `info.json` and `stats.json`.
    pub fn finalize(mut self) -> Result<()> {
        if !self.current.is_empty() {
            bail!("finalize: the current episode has frames; call save_episode first");
        }
        self.flush_file()?;
        self.write_episodes()?;
        self.write_tasks()?;
        let mut features = self.cfg.features.clone();
        for (k, f) in features.iter_mut() {
            if f.is_video() && f.info.is_none() {
                let (h, w, _) = f.hwc()?;
                f.info = Some(self.cfg.video.info_json(w, h, self.cfg.fps));
            }
            let _ = k;
        }
        features.insert("timestamp".into(), FeatureInfo::new("float32", &[1]));
        for k in ["frame_index", "episode_index", "index", "task_index"] {
            features.insert(k.into(), FeatureInfo::new("int64", &[1]));
        }
        let has_video = features.values().any(|f| f.is_video());
        let mut extra = BTreeMap::new();
        extra.insert("data_files_size_in_mb".into(), serde_json::json!(100));
        extra.insert("video_files_size_in_mb".into(), serde_json::json!(200));
        extra.insert("robot_type".into(), serde_json::json!(self.cfg.robot_type));
        extra.insert(
            "splits".into(),
            serde_json::json!({"train": format!("0:{}", self.episodes.len())}),
        );
        let info = Info {
            codebase_version: CODEBASE_VERSION.into(),
            fps: self.cfg.fps,
            features: features.clone(),
            total_episodes: self.episodes.len(),
            total_frames: self.total_frames,
            total_tasks: self.tasks.len(),
            chunks_size: self.cfg.chunks_size,
            data_path: DATA_PATH.into(),
            video_path: has_video.then(|| VIDEO_PATH.into()),
            extra,
        };
        let p = self.root.join("meta/info.json");
        std::fs::write(&p, serde_json::to_string_pretty(&info)?)
            .with_context(|| format!("cannot write {}", p.display()))?;
        let mut stats = serde_json::Map::new();
        for (k, parts) in &self.episode_stats {
            let agg = FeatureStats::aggregate(parts)?;
            let f = &features[k];
            let shape = if f.is_visual() {
                vec![3, 1, 1]
            } else {
                f.shape.clone()
            };
            stats.insert(k.clone(), agg.to_lerobot_json(&shape));
        }
        let p = self.root.join("meta/stats.json");
        std::fs::write(&p, serde_json::to_string_pretty(&stats)?)
            .with_context(|| format!("cannot write {}", p.display()))?;
        Ok(())
    }

    fn write_episodes(&self) -> Result<()> {
        let eps = &self.episodes;
        let int_col = |f: &dyn Fn(&EpisodeRecord) -> i64| -> ArrayRef {
            Arc::new(Int64Array::from(eps.iter().map(f).collect::<Vec<_>>()))
        };
        let mut fields = vec![Field::new("episode_index", DataType::Int64, true)];
        let mut cols = vec![int_col(&|e| e.index as i64)];
        let mut tasks = ListBuilder::new(StringBuilder::new());
        for e in eps {
            tasks.values().append_value(&e.task);
            tasks.append(true);
        }
        let tasks = tasks.finish();
        fields.push(Field::new("tasks", tasks.data_type().clone(), true));
        cols.push(Arc::new(tasks));
        let cf = |e: &EpisodeRecord| self.chunk_file(e.file_counter);
        let named: Vec<(&str, ArrayRef)> = vec![
            ("length", int_col(&|e| e.length as i64)),
            ("data/chunk_index", int_col(&|e| cf(e).0)),
            ("data/file_index", int_col(&|e| cf(e).1)),
            ("dataset_from_index", int_col(&|e| e.from as i64)),
            ("dataset_to_index", int_col(&|e| (e.from + e.length) as i64)),
        ];
        for (n, c) in named {
            fields.push(Field::new(n, DataType::Int64, true));
            cols.push(c);
        }
        let fps = self.cfg.fps as f64;
        for (k, f) in &self.cfg.features {
            if !f.is_video() {
                continue;
            }
            for (suffix, c) in [
                ("chunk_index", int_col(&|e| cf(e).0)),
                ("file_index", int_col(&|e| cf(e).1)),
            ] {
                fields.push(Field::new(
                    format!("videos/{k}/{suffix}"),
                    DataType::Int64,
                    true,
                ));
                cols.push(c);
            }
            let t0: Vec<f64> = eps.iter().map(|e| e.video_offset as f64 / fps).collect();
            let t1: Vec<f64> = eps
                .iter()
                .map(|e| (e.video_offset + e.length) as f64 / fps)
                .collect();
            fields.push(Field::new(
                format!("videos/{k}/from_timestamp"),
                DataType::Float64,
                true,
            ));
            cols.push(Arc::new(Float64Array::from(t0)));
            fields.push(Field::new(
                format!("videos/{k}/to_timestamp"),
                DataType::Float64,
                true,
            ));
            cols.push(Arc::new(Float64Array::from(t1)));
        }
        for n in ["meta/episodes/chunk_index", "meta/episodes/file_index"] {
            fields.push(Field::new(n, DataType::Int64, true));
            cols.push(int_col(&|_| 0));
        }
        // TODO(pearl): lerobot also stores per-episode `stats/<feature>/<stat>` columns here.
        let batch = RecordBatch::try_new(Arc::new(Schema::new(fields)), cols)?;
        let rel = crate::meta::format_template(
            EPISODES_PATH,
            &[("chunk_index", 0), ("file_index", 0)],
            &[],
        );
        write_parquet(&self.root.join(rel), &batch)
    }

    fn write_tasks(&self) -> Result<()> {
        let idx = Int64Array::from((0..self.tasks.len() as i64).collect::<Vec<_>>());
        let names = StringArray::from(self.tasks.clone());
        let pandas = serde_json::json!({
            "index_columns": ["task"],
            "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode",
                                "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
            "columns": [
                {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                 "numpy_type": "int64", "metadata": null},
                {"name": "task", "field_name": "task", "pandas_type": "unicode",
                 "numpy_type": "object", "metadata": null}],
            "attributes": {}, "creator": {"library": "pearl-data", "version": "0.1"},
            "pandas_version": "2.3.3"
        });
        let mut md = HashMap::new();
        md.insert("pandas".to_string(), pandas.to_string());
        let schema = Schema::new(vec![
            Field::new("task_index", DataType::Int64, true),
            Field::new("task", DataType::Utf8, true),
        ])
        .with_metadata(md);
        let batch = RecordBatch::try_new(Arc::new(schema), vec![Arc::new(idx), Arc::new(names)])?;
        write_parquet(&self.root.join("meta/tasks.parquet"), &batch)
    }
}

fn write_parquet(path: &Path, batch: &RecordBatch) -> Result<()> {
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d).with_context(|| format!("cannot create {}", d.display()))?;
    }
    let file =
        std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
    let props = WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .build();
    let mut w = ArrowWriter::try_new(file, batch.schema(), Some(props))
        .with_context(|| format!("parquet writer for {}", path.display()))?;
    w.write(batch)
        .with_context(|| format!("cannot write {}", path.display()))?;
    w.close()
        .with_context(|| format!("cannot finish {}", path.display()))?;
    Ok(())
}
