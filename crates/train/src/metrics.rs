//! The run files: `metrics.jsonl` (one [`MetricsRecord`] per line, train and validation records
//! side by side) and the atomic writes and typed reads every run file goes through.

use std::io::Write;
use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::error::TrainError;

/// Which loop wrote a record.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum RecordSplit {
    /// Training metrics, averaged over the steps since the previous record.
    Train,
    /// Validation on the fixed tuples (and the integrated score, if it selects).
    Val,
}

/// One line of `metrics.jsonl`. Absent fields are not written: MSFM writes the parallel loss,
/// the normal residual and their total, FM its loss.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
pub struct MetricsRecord {
    /// Optimizer updates done.
    pub step: usize,
    /// Training or validation.
    pub split: RecordSplit,
    /// Learning rate of the last update.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lr: Option<f64>,
    /// MSFM: `‖P(w − u)‖²`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub parallel: Option<f64>,
    /// MSFM: the normal residual `‖Qu + αr‖²`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub normal: Option<f64>,
    /// MSFM: parallel + normal.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub total: Option<f64>,
    /// FM: `‖w − u‖²`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub loss: Option<f64>,
    /// Mean global gradient norm before clipping.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grad_norm: Option<f64>,
    /// MSFM: validation parallel loss.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub val_parallel: Option<f64>,
    /// MSFM: validation normal residual (model-independent).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub val_normal: Option<f64>,
    /// MSFM: validation total.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub val_total: Option<f64>,
    /// FM: validation loss.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub val_loss: Option<f64>,
    /// The integrated validation score of sampled plans.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub val_score: Option<f64>,
    /// With epoch batches: epochs completed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub epoch: Option<usize>,
}

impl MetricsRecord {
    /// An empty record of `split` at `step`.
    pub fn new(step: usize, split: RecordSplit) -> Self {
        Self {
            step,
            split,
            lr: None,
            parallel: None,
            normal: None,
            total: None,
            loss: None,
            grad_norm: None,
            val_parallel: None,
            val_normal: None,
            val_total: None,
            val_loss: None,
            val_score: None,
            epoch: None,
        }
    }
}

/// Appends records to a run's `metrics.jsonl`.
#[derive(Debug)]
pub struct MetricsLog {
    path: PathBuf,
}

impl MetricsLog {
    /// Opens the log of a run. A fresh run (`resume = None`) starts it empty. A resume at
    /// `step` keeps the records the checkpoint's [`LogDigest`] vouches for and drops what was
    /// written after it (and a line a kill cut short), so a resumed run's log reads as if it
    /// had never stopped; a log that no longer holds them whole is refused. A checkpoint from
    /// before log digests keeps the records up to its step.
    pub fn open(
        path: &Path,
        resume: Option<(usize, Option<&LogDigest>)>,
    ) -> Result<Self, TrainError> {
        match resume {
            Some((_, Some(digest))) => {
                let text = std::fs::read(path).map_err(|e| TrainError::io(path, e))?;
                let ends =
                    text.iter().enumerate().filter(|(_, b)| **b == b'\n').map(|(i, _)| i + 1);
                let kept = match digest.records {
                    0 => Some(0),
                    n => ends.clone().nth(n - 1),
                };
                let found = kept.map(|end| LogDigest::of(&text[..end]));
                if found.as_ref() != Some(digest) {
                    return Err(TrainError::RunFile {
                        path: path.to_path_buf(),
                        message: format!(
                            "holds {} whole records where the checkpoint vouches for the first {} (SHA-256 {}): it was truncated or \
                             edited; restore it, or start a new run",
                            ends.count(),
                            digest.records,
                            digest.sha256
                        ),
                    });
                }
                write_atomic(path, &text[..kept.unwrap_or(0)])?;
            }
            Some((step, None)) if path.exists() => {
                let text = std::fs::read_to_string(path).map_err(|e| TrainError::io(path, e))?;
                let kept: String = text
                    .lines()
                    .filter(|line| {
                        serde_json::from_str::<MetricsRecord>(line).is_ok_and(|r| r.step <= step)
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

    /// The digest of every record written so far, for the checkpoint saved now.
    pub fn digest(&self) -> Result<LogDigest, TrainError> {
        Ok(LogDigest::of(&std::fs::read(&self.path).map_err(|e| TrainError::io(&self.path, e))?))
    }

    /// Appends one record.
    pub fn record(&self, record: &MetricsRecord) -> Result<(), TrainError> {
        let line = serde_json::to_string(record).map_err(|e| TrainError::io(&self.path, e))?;
        let mut file = std::fs::OpenOptions::new()
            .append(true)
            .create(true)
            .open(&self.path)
            .map_err(|e| TrainError::io(&self.path, e))?;
        // One write of the whole line: a kill cannot leave half of it behind.
        file.write_all(format!("{line}\n").as_bytes()).map_err(|e| TrainError::io(&self.path, e))
    }

    /// Every record of the log at `path`; a malformed line is an error naming its number.
    pub fn read(path: &Path) -> Result<Vec<MetricsRecord>, TrainError> {
        read_jsonl(path)
    }
}

/// How many records of `metrics.jsonl` a checkpoint follows, and the SHA-256 of their lines.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq, Eq)]
pub struct LogDigest {
    /// Whole lines.
    pub records: usize,
    /// Lowercase hex SHA-256 of those lines, newlines included.
    pub sha256: String,
}

impl LogDigest {
    fn of(lines: &[u8]) -> Self {
        use sha2::Digest;
        let sha256 = sha2::Sha256::digest(lines).iter().map(|b| format!("{b:02x}")).collect();
        Self { records: lines.iter().filter(|b| **b == b'\n').count(), sha256 }
    }
}

/// Writes `bytes` to `path` through a temporary file in the same directory and a rename, so a
/// reader never sees a half-written file.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), TrainError> {
    msfm_run::write_atomic(path, bytes).map_err(|e| TrainError::io(path, e))
}

/// Reads a JSON run file into its type; errors name the file.
pub fn read_json<T: DeserializeOwned>(path: &Path) -> Result<T, TrainError> {
    let text = std::fs::read_to_string(path).map_err(|e| TrainError::io(path, e))?;
    serde_json::from_str(&text)
        .map_err(|e| TrainError::RunFile { path: path.to_path_buf(), message: e.to_string() })
}

/// Reads a JSON Lines run file, one value of `T` per non-empty line; errors name the file and
/// the line.
pub fn read_jsonl<T: DeserializeOwned>(path: &Path) -> Result<Vec<T>, TrainError> {
    let text = std::fs::read_to_string(path).map_err(|e| TrainError::io(path, e))?;
    text.lines()
        .enumerate()
        .filter(|(_, line)| !line.trim().is_empty())
        .map(|(i, line)| {
            serde_json::from_str(line).map_err(|e| TrainError::RunFile {
                path: path.to_path_buf(),
                message: format!("line {}: {e}", i + 1),
            })
        })
        .collect()
}

/// Readers for run-file numbers that may be NaN: JSON has no NaN, so serde_json writes `null`
/// and these read it back as NaN (for `#[serde(deserialize_with = "...")]`).
pub mod nullable {
    use serde::{Deserialize, Deserializer};

    /// One number.
    pub fn f64<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
    }

    /// A list of numbers.
    pub fn vec<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f64>, D::Error> {
        Ok(Vec::<Option<f64>>::deserialize(d)?.into_iter().map(|v| v.unwrap_or(f64::NAN)).collect())
    }

    /// A list of lists of numbers.
    pub fn vec2<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<Vec<f64>>, D::Error> {
        let rows = Vec::<Vec<Option<f64>>>::deserialize(d)?;
        Ok(rows
            .into_iter()
            .map(|r| r.into_iter().map(|v| v.unwrap_or(f64::NAN)).collect())
            .collect())
    }

    /// A list of lists of lists of numbers.
    pub fn vec3<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<Vec<Vec<f64>>>, D::Error> {
        let rows = Vec::<Vec<Vec<Option<f64>>>>::deserialize(d)?;
        Ok(rows
            .into_iter()
            .map(|r| {
                r.into_iter()
                    .map(|s| s.into_iter().map(|v| v.unwrap_or(f64::NAN)).collect())
                    .collect()
            })
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn records_round_trip_and_a_resume_drops_later_and_cut_lines() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("metrics.jsonl");
        let log = MetricsLog::open(&path, None).unwrap();
        let mut train = MetricsRecord::new(10, RecordSplit::Train);
        (train.lr, train.parallel, train.normal, train.total) =
            (Some(1e-3), Some(0.5), Some(f64::NAN), Some(0.75));
        let mut val = MetricsRecord::new(20, RecordSplit::Val);
        (val.val_loss, val.epoch) = (Some(0.25), Some(2));
        log.record(&train).unwrap();
        log.record(&val).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(text.starts_with(r#"{"step":10,"split":"train","lr":0.001,"parallel":0.5,"normal":null,"total":0.75}"#), "{text}");
        let read = MetricsLog::read(&path).unwrap();
        train.normal = None; // NaN is written as null
        assert_eq!(read, [train.clone(), val]);
        std::fs::write(&path, format!("{text}{{\"step\":30,\"spl")).unwrap();
        MetricsLog::open(&path, Some((10, None))).unwrap();
        assert_eq!(MetricsLog::read(&path).unwrap(), [train.clone()]);
        // With a digest, the records it covers must be there whole; later ones go.
        let log = MetricsLog::open(&path, None).unwrap();
        log.record(&train).unwrap();
        let digest = log.digest().unwrap();
        assert_eq!(digest.records, 1);
        log.record(&MetricsRecord::new(20, RecordSplit::Train)).unwrap();
        MetricsLog::open(&path, Some((10, Some(&digest)))).unwrap();
        assert_eq!(MetricsLog::read(&path).unwrap(), [train.clone()]);
        for damaged in ["", "{\"step\":10,\"split\":\"train\"}\n"] {
            std::fs::write(&path, damaged).unwrap();
            let err = MetricsLog::open(&path, Some((10, Some(&digest)))).unwrap_err().to_string();
            assert!(
                err.contains("metrics.jsonl") && err.contains("vouches for the first 1"),
                "{err}"
            );
        }
        std::fs::remove_file(&path).unwrap();
        assert!(
            MetricsLog::open(&path, Some((10, Some(&digest))))
                .unwrap_err()
                .to_string()
                .contains("metrics.jsonl")
        );
        std::fs::write(&path, "{\"step\": 1}\n").unwrap();
        assert!(MetricsLog::read(&path).unwrap_err().to_string().contains("line 1"));
    }
}
