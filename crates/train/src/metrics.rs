//! `metrics.jsonl`: one JSON object per line, train and validation records side by side.

use std::io::Write;
use std::path::{Path, PathBuf};

use serde_json::{Map, Value};

use crate::error::TrainError;

/// Appends records to a run's `metrics.jsonl`.
pub struct MetricsLog {
    path: PathBuf,
}

impl MetricsLog {
    /// Opens the log of a run; with `keep_until = Some(step)` (a resume) drops records written
    /// after that step, so a resumed run's log reads as if it had never stopped.
    pub fn open(path: &Path, keep_until: Option<usize>) -> Result<Self, TrainError> {
        match keep_until {
            Some(step) if path.exists() => {
                let text = std::fs::read_to_string(path).map_err(|e| TrainError::io(path, e))?;
                let kept: String = text
                    .lines()
                    .filter(|line| {
                        serde_json::from_str::<Value>(line)
                            .ok()
                            .and_then(|v| v.get("step").and_then(Value::as_u64))
                            .is_some_and(|s| s as usize <= step)
                    })
                    .map(|line| format!("{line}\n"))
                    .collect();
                write_atomic(path, kept.as_bytes())?;
            }
            Some(_) => {}
            None => write_atomic(path, b"")?,
        }
        Ok(Self { path: path.to_path_buf() })
    }

    /// Appends `{"step": step, "split": split, ...fields}`.
    pub fn record(&self, step: usize, split: &str, fields: &[(&str, f64)]) -> Result<(), TrainError> {
        let mut object = Map::new();
        object.insert("step".into(), step.into());
        object.insert("split".into(), split.into());
        for (k, v) in fields {
            object.insert((*k).into(), serde_json::Number::from_f64(*v).map_or(Value::Null, Value::Number));
        }
        let mut file = std::fs::OpenOptions::new()
            .append(true)
            .create(true)
            .open(&self.path)
            .map_err(|e| TrainError::io(&self.path, e))?;
        writeln!(file, "{}", Value::Object(object)).map_err(|e| TrainError::io(&self.path, e))
    }
}

/// Writes `bytes` to `path` through a temporary file in the same directory and a rename, so a
/// reader never sees a half-written file.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), TrainError> {
    let dir = path.parent().unwrap_or(Path::new("."));
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let tmp = dir.join(format!(".{name}.tmp"));
    std::fs::write(&tmp, bytes).map_err(|e| TrainError::io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| TrainError::io(path, e))
}
