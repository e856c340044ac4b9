//! Training metrics as JSON lines: `<run_dir>/metrics.jsonl`, one object per logged record,
//! `{"step": <u64>, "<name>": <number>, "<list>": [<number>, ...], ...}` (lists hold one value
//! per refinement round, e.g. CRG-PRL's `score`). Non-finite values are written as `null` and read
//! back as NaN. Every line is written with one `write` and flushed, so a crash loses at most the
//! line being written; the reader skips a torn last line.
//!
//! Resuming from a checkpoint at step `s` drops the records with `step > s` (they belong to the
//! steps that will be re-run) and appends after the rest, so no step appears twice.

use std::collections::BTreeMap;
use std::fs::{self, File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde_json::{Map, Number, Value};

use crate::checkpoint_io::write_bytes_atomic;

/// File name of the metrics log inside a run directory.
pub const METRICS_FILE: &str = "metrics.jsonl";

/// The record key of the training time since step 0 (seconds).
pub const ELAPSED: &str = "elapsed_s";

/// One logged record: the optimizer step and named scalar values.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct MetricRecord {
    pub step: u64,
    pub values: BTreeMap<String, f64>,
    /// Named lists of numbers (JSON arrays).
    pub lists: BTreeMap<String, Vec<f64>>,
}

fn number(v: f64) -> Value {
    Number::from_f64(v).map_or(Value::Null, Value::Number)
}

impl MetricRecord {
    pub fn new(step: u64) -> Self {
        Self {
            step,
            values: BTreeMap::new(),
            lists: BTreeMap::new(),
        }
    }

    /// Every value as a scalar series name: lists expand to `name[i]`.
    pub fn series(&self) -> Vec<(String, f64)> {
        let mut out: Vec<(String, f64)> =
            self.values.iter().map(|(k, v)| (k.clone(), *v)).collect();
        for (k, vs) in &self.lists {
            out.extend(
                vs.iter()
                    .enumerate()
                    .map(|(i, v)| (format!("{k}[{i}]"), *v)),
            );
        }
        out
    }

    pub fn with(mut self, name: &str, value: f64) -> Self {
        self.values.insert(name.to_string(), value);
        self
    }

    pub fn get(&self, name: &str) -> Option<f64> {
        self.values.get(name).copied()
    }

    /// The JSON line (without the trailing newline).
    pub fn to_json_line(&self) -> Result<String> {
        let mut m = Map::new();
        m.insert("step".into(), Value::from(self.step));
        for (k, v) in &self.values {
            if k == "step" {
                bail!("metric name `step` is reserved");
            }
            m.insert(k.clone(), number(*v));
        }
        for (k, vs) in &self.lists {
            if k == "step" || self.values.contains_key(k) {
                bail!("metric list name `{k}` is reserved or also a scalar");
            }
            m.insert(
                k.clone(),
                Value::Array(vs.iter().map(|v| number(*v)).collect()),
            );
        }
        Ok(serde_json::to_string(&Value::Object(m))?)
    }

    /// Parse one JSON line. Numbers become values, `null` becomes NaN, arrays of numbers become
    /// lists, other JSON types are ignored (so foreign fields such as strings do not break
    /// reading).
    pub fn from_json_line(line: &str) -> Result<Self> {
        let v: Value = serde_json::from_str(line)?;
        let Value::Object(m) = v else {
            bail!("not a JSON object");
        };
        let step = m
            .get("step")
            .and_then(Value::as_u64)
            .context("missing or invalid `step`")?;
        let mut values = BTreeMap::new();
        let mut lists = BTreeMap::new();
        for (k, v) in m {
            if k == "step" {
                continue;
            }
            match v {
                Value::Number(n) => {
                    values.insert(k, n.as_f64().unwrap_or(f64::NAN));
                }
                Value::Null => {
                    values.insert(k, f64::NAN);
                }
                Value::Array(xs) => {
                    let nums = xs.iter().map(|x| x.as_f64().unwrap_or(f64::NAN)).collect();
                    lists.insert(k, nums);
                }
                _ => {}
            }
        }
        Ok(Self {
            step,
            values,
            lists,
        })
    }
}

/// Read every record of a metrics file. A malformed line is an error naming `file:line`, except
/// an unterminated last line (a write cut short by a crash), which is skipped.
pub fn read_metrics(path: &Path) -> Result<Vec<MetricRecord>> {
    let text = fs::read_to_string(path)
        .with_context(|| format!("cannot read metrics file `{}`", path.display()))?;
    parse_metrics(&text, path)
}

fn parse_metrics(text: &str, path: &Path) -> Result<Vec<MetricRecord>> {
    let terminated = text.ends_with('\n');
    let lines: Vec<&str> = text.lines().collect();
    let mut out = Vec::with_capacity(lines.len());
    for (i, line) in lines.iter().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        match MetricRecord::from_json_line(line) {
            Ok(r) => out.push(r),
            Err(_) if i + 1 == lines.len() && !terminated => break,
            Err(e) => bail!("{}:{}: bad metrics line: {e}", path.display(), i + 1),
        }
    }
    Ok(out)
}

/// Appending JSON-lines writer for `metrics.jsonl`.
#[derive(Debug)]
pub struct MetricsWriter {
    path: PathBuf,
    file: File,
    last_step: Option<u64>,
    elapsed_s: f64,
}

impl MetricsWriter {
    /// Start a fresh log in `run_dir` (an existing `metrics.jsonl` is replaced).
    pub fn create(run_dir: &Path) -> Result<Self> {
        fs::create_dir_all(run_dir)
            .with_context(|| format!("cannot create run directory `{}`", run_dir.display()))?;
        let path = run_dir.join(METRICS_FILE);
        let file =
            File::create(&path).with_context(|| format!("cannot create `{}`", path.display()))?;
        Ok(Self {
            path,
            file,
            last_step: None,
            elapsed_s: 0.0,
        })
    }

    /// Continue the log in `run_dir` after resuming from a checkpoint taken at `resume_step`:
    /// records with `step > resume_step` and a torn last line are dropped (the file is rewritten
    /// atomically when that happens), later records are appended. A missing file starts a new log.
    pub fn resume(run_dir: &Path, resume_step: u64) -> Result<Self> {
        let path = run_dir.join(METRICS_FILE);
        if !path.exists() {
            return Self::create(run_dir);
        }
        let text = fs::read_to_string(&path)
            .with_context(|| format!("cannot read `{}`", path.display()))?;
        let records = parse_metrics(&text, &path)?;
        let kept: Vec<&MetricRecord> = records.iter().filter(|r| r.step <= resume_step).collect();
        let clean = kept.len() == records.len() && (text.is_empty() || text.ends_with('\n'));
        if !clean {
            let mut body = String::new();
            for r in &kept {
                body.push_str(&r.to_json_line()?);
                body.push('\n');
            }
            write_bytes_atomic(&path, body.as_bytes())?;
        }
        let file = OpenOptions::new()
            .append(true)
            .open(&path)
            .with_context(|| format!("cannot open `{}` for appending", path.display()))?;
        Ok(Self {
            path,
            file,
            last_step: kept.iter().map(|r| r.step).max(),
            elapsed_s: kept
                .iter()
                .filter_map(|r| r.values.get(ELAPSED).copied())
                .fold(0.0, f64::max),
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Training seconds the kept records had reached when the log was resumed (0 for a new log):
    /// a resumed run adds its own time to it, so `elapsed_s` counts every segment (not the steps
    /// after the checkpoint that the stop threw away).
    pub fn resumed_elapsed_s(&self) -> f64 {
        self.elapsed_s
    }

    /// Largest step written so far (including records kept on resume).
    pub fn last_step(&self) -> Option<u64> {
        self.last_step
    }

    /// Append one record and flush it. Several records may share a step (e.g. training and
    /// validation values logged separately).
    pub fn write(&mut self, record: &MetricRecord) -> Result<()> {
        let mut line = record.to_json_line()?;
        line.push('\n');
        self.file
            .write_all(line.as_bytes())
            .and_then(|_| self.file.flush())
            .with_context(|| format!("cannot append to `{}`", self.path.display()))?;
        self.last_step = Some(self.last_step.map_or(record.step, |s| s.max(record.step)));
        Ok(())
    }

    /// Append `{"step": step, name: value, ...}`.
    pub fn log(&mut self, step: u64, values: &[(&str, f64)]) -> Result<()> {
        let mut r = MetricRecord::new(step);
        for (k, v) in values {
            r.values.insert((*k).to_string(), *v);
        }
        self.write(&r)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn write_read_round_trip_with_nan() -> Result<()> {
        let dir = tempfile::tempdir()?;
        let mut w = MetricsWriter::create(dir.path())?;
        w.log(1, &[("loss", 0.5), ("lr", 1e-4)])?;
        w.log(2, &[("loss", f64::NAN)])?;
        let rs = read_metrics(&dir.path().join(METRICS_FILE))?;
        assert_eq!(rs.len(), 2);
        assert_eq!(rs[0].get("lr"), Some(1e-4));
        assert!(rs[1].get("loss").unwrap().is_nan());
        let text = fs::read_to_string(w.path())?;
        assert_eq!(
            text.lines().next().unwrap(),
            r#"{"loss":0.5,"lr":0.0001,"step":1}"#
        );
        assert!(w.log(3, &[("step", 1.0)]).is_err());
        Ok(())
    }

    #[test]
    fn lists_round_trip_and_expand_to_series() -> Result<()> {
        let mut r = MetricRecord::new(4).with("loss", 1.0);
        r.lists.insert("score".into(), vec![0.5, f64::NAN, 0.25]);
        let line = r.to_json_line()?;
        assert_eq!(line, r#"{"loss":1.0,"score":[0.5,null,0.25],"step":4}"#);
        let back = MetricRecord::from_json_line(&line)?;
        assert_eq!(back.lists["score"][0], 0.5);
        assert!(back.lists["score"][1].is_nan());
        let names: Vec<String> = back.series().into_iter().map(|(k, _)| k).collect();
        assert_eq!(names, vec!["loss", "score[0]", "score[1]", "score[2]"]);
        r.values.insert("score".into(), 0.0);
        assert!(r.to_json_line().is_err(), "a name cannot be both");
        Ok(())
    }

    #[test]
    fn resume_drops_steps_after_checkpoint_and_torn_lines() -> Result<()> {
        let dir = tempfile::tempdir()?;
        let mut w = MetricsWriter::create(dir.path())?;
        for s in 1..=10 {
            w.log(s, &[("loss", s as f64)])?;
        }
        drop(w);
        // A crash mid-write leaves a torn last line.
        let p = dir.path().join(METRICS_FILE);
        let mut f = OpenOptions::new().append(true).open(&p)?;
        f.write_all(b"{\"step\": 11, \"lo")?;
        drop(f);
        assert_eq!(read_metrics(&p)?.len(), 10);
        // Checkpoint was at step 6: steps 7..10 will be re-run.
        let mut w = MetricsWriter::resume(dir.path(), 6)?;
        assert_eq!(w.last_step(), Some(6));
        for s in 7..=8 {
            w.log(s, &[("loss", -(s as f64))])?;
        }
        let rs = read_metrics(&p)?;
        let steps: Vec<u64> = rs.iter().map(|r| r.step).collect();
        assert_eq!(steps, vec![1, 2, 3, 4, 5, 6, 7, 8]);
        assert_eq!(rs[7].get("loss"), Some(-8.0));
        // Resume with nothing to drop keeps the file and appends.
        let mut w = MetricsWriter::resume(dir.path(), 100)?;
        w.log(9, &[("loss", 9.0)])?;
        assert_eq!(read_metrics(&p)?.len(), 9);
        // Resume without a file starts one.
        let other = dir.path().join("fresh");
        let w = MetricsWriter::resume(&other, 5)?;
        assert_eq!(w.last_step(), None);
        Ok(())
    }

    #[test]
    fn resumed_log_continues_the_training_time() -> Result<()> {
        let dir = tempfile::tempdir()?;
        assert_eq!(MetricsWriter::create(dir.path())?.resumed_elapsed_s(), 0.0);
        let mut w = MetricsWriter::create(dir.path())?;
        for (step, t) in [(10, 4.0), (20, 9.0), (30, 15.0)] {
            w.log(step, &[("loss", 1.0), (ELAPSED, t)])?;
        }
        w.log(20, &[("val_loss", 0.5)])?;
        drop(w);
        // The checkpoint was at step 20: the time of step 30 was thrown away with its step.
        let w = MetricsWriter::resume(dir.path(), 20)?;
        assert_eq!(w.resumed_elapsed_s(), 9.0);
        Ok(())
    }

    #[test]
    fn corrupt_middle_line_names_file_and_line() -> Result<()> {
        let dir = tempfile::tempdir()?;
        let p = dir.path().join(METRICS_FILE);
        fs::write(&p, "{\"step\":1,\"loss\":1}\nnot json\n{\"step\":3}\n")?;
        let e = read_metrics(&p).unwrap_err().to_string();
        assert!(e.contains("metrics.jsonl:2"), "{e}");
        // Foreign non-numeric fields are ignored.
        fs::write(&p, "{\"step\":1,\"phase\":\"sft\",\"loss\":2}\n")?;
        let rs = read_metrics(&p)?;
        assert_eq!(rs[0].values.len(), 1);
        Ok(())
    }
}
