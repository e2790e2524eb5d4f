//! The Push-T replay dataset (`pusht_cchi_v7_replay.zarr`, zarr v2 with Blosc chunks): states,
//! absolute pusher-target actions and episode ends, the episode split, and the policy's
//! condition of a state.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use zarrs::array::Array;
use zarrs::filesystem::FilesystemStore;

use crate::error::DataError;
use crate::replay::{Replay, Source};

/// Width of a recorded state: agent x, agent y, block x, block y, block angle.
pub const STATE_DIM: usize = 5;
/// Width of an action: the absolute pusher target (x, y).
pub const ACTION_DIM: usize = 2;
/// Width of the policy condition `(p_a, p_b, cos θ_b, sin θ_b)`.
pub const COND_DIM: usize = 6;

fn format_error(path: &Path, what: impl Into<String>) -> DataError {
    DataError::Format { path: path.to_path_buf(), message: what.into() }
}

/// The `.zarray` fields the loader relies on, checked before any chunk is read.
#[derive(Deserialize)]
struct ArrayHeader {
    shape: Vec<u64>,
    dtype: String,
    order: String,
    zarr_format: u32,
}

fn check_header(
    root: &Path,
    name: &str,
    dtype: &str,
    trailing: &[u64],
) -> Result<Vec<u64>, DataError> {
    let path = root.join(name).join(".zarray");
    let text = std::fs::read_to_string(&path)
        .map_err(|e| format_error(&path, format!("array {name} is missing or unreadable: {e}")))?;
    let header: ArrayHeader = serde_json::from_str(&text)
        .map_err(|e| format_error(&path, format!("array {name}: bad metadata: {e}")))?;
    if header.zarr_format != 2 || header.order != "C" {
        return Err(format_error(&path, format!("array {name}: expected zarr v2 in C order")));
    }
    if header.dtype != dtype {
        return Err(format_error(
            &path,
            format!("array {name}: dtype = {:?}, expected {dtype:?}", header.dtype),
        ));
    }
    if header.shape.len() != 1 + trailing.len() || header.shape[1..] != *trailing {
        let expected = std::iter::once("N".to_string())
            .chain(trailing.iter().map(u64::to_string))
            .collect::<Vec<_>>()
            .join(", ");
        let expected = format!("[{expected}]");
        return Err(format_error(
            &path,
            format!("array {name}: shape = {:?}, expected {expected}", header.shape),
        ));
    }
    Ok(header.shape)
}

/// Reads a whole array chunk by chunk, so a missing or corrupt chunk is reported by its key.
fn read_array<T>(store: &Arc<FilesystemStore>, root: &Path, name: &str) -> Result<Vec<T>, DataError>
where
    T: Copy + zarrs::array::ElementOwned,
    Vec<T>: zarrs::array::FromArrayBytes,
{
    let array = Array::open(store.clone(), &format!("/{name}"))
        .map_err(|e| format_error(&root.join(name), format!("array {name}: cannot open: {e}")))?;
    let grid = array.chunk_grid_shape().to_vec();
    let mut values = Vec::new();
    for chunk in 0..grid[0] {
        let mut indices = vec![0u64; grid.len()];
        indices[0] = chunk;
        let key = array.chunk_key(&indices);
        let chunk_path = root.join(key.as_str());
        let stored: Option<Vec<T>> = array
            .retrieve_chunk_if_exists(&indices)
            .map_err(|e| format_error(&chunk_path, format!("array {name}, chunk {chunk}: {e}")))?;
        let stored = stored.ok_or_else(|| {
            format_error(&chunk_path, format!("array {name}, chunk {chunk} is missing"))
        })?;
        // Edge chunks are stored whole; keep the rows inside the array.
        let bounded = array
            .chunk_subset_bounded(&indices)
            .map_err(|e| format_error(&chunk_path, format!("array {name}, chunk {chunk}: {e}")))?;
        let kept = bounded.num_elements_usize();
        values.extend_from_slice(&stored[..kept]);
    }
    Ok(values)
}

/// The replay of the zarr directory at `path`: `data/state`, `data/action` and
/// `meta/episode_ends`, their shapes, dtypes and episode ends validated.
pub fn open(path: &Path) -> Result<Replay, DataError> {
    if !path.is_dir() {
        return Err(DataError::Io {
            path: path.to_path_buf(),
            message: "no such directory (download pusht.zip and unpack it under the data root, see data/README.md; point at another data root with data.root or $MSFM_DATA)".into(),
        });
    }
    let state_shape = check_header(path, "data/state", "<f4", &[STATE_DIM as u64])?;
    let action_shape = check_header(path, "data/action", "<f4", &[ACTION_DIM as u64])?;
    let ends_shape = check_header(path, "meta/episode_ends", "<i8", &[])?;
    if state_shape[0] != action_shape[0] {
        return Err(format_error(
            &path.join("data/action"),
            format!(
                "data/action has {} rows but data/state has {}",
                action_shape[0], state_shape[0]
            ),
        ));
    }
    let store = Arc::new(
        FilesystemStore::new(path)
            .map_err(|e| DataError::Io { path: path.to_path_buf(), message: e.to_string() })?,
    );
    let states: Vec<f32> = read_array(&store, path, "data/state")?;
    let actions: Vec<f32> = read_array(&store, path, "data/action")?;
    let ends: Vec<i64> = read_array(&store, path, "meta/episode_ends")?;
    debug_assert_eq!(ends.len() as u64, ends_shape[0]);
    let ends_path = path.join("meta/episode_ends");
    let ends = ends
        .iter()
        .enumerate()
        .map(|(e, &end)| {
            usize::try_from(end).map_err(|_| {
                format_error(&ends_path, format!("episode_ends[{e}] = {end} is negative"))
            })
        })
        .collect::<Result<Vec<usize>, DataError>>()?;
    Replay::new(
        states,
        actions,
        ends,
        (STATE_DIM, ACTION_DIM),
        Source { path, states: "data/state", actions: "data/action" },
    )
}

/// The dataset's `data/keypoint` array of the zarr directory at `path` (`steps × 9 × 2`,
/// world pixels): the 9 block keypoints recorded with each state.
pub fn read_keypoints(path: &Path) -> Result<Vec<f32>, DataError> {
    check_header(path, "data/keypoint", "<f4", &[9, 2])?;
    let store = Arc::new(
        FilesystemStore::new(path)
            .map_err(|e| DataError::Io { path: path.to_path_buf(), message: e.to_string() })?,
    );
    read_array(&store, path, "data/keypoint")
}

/// Episode indices of the train / validation / test splits.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct EpisodeSplit {
    /// Training episodes.
    pub train: Vec<usize>,
    /// Validation episodes (checkpoint selection).
    pub val: Vec<usize>,
    /// Held-out test episodes.
    pub test: Vec<usize>,
}

impl EpisodeSplit {
    /// Reads `train`, `val` and `test` from a split file such as `split_episodes.json`, and
    /// checks they are disjoint indices below `episodes`.
    pub fn from_file(path: &Path, episodes: usize) -> Result<Self, DataError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| DataError::Io { path: path.to_path_buf(), message: e.to_string() })?;
        let split: Self = serde_json::from_str(&text)
            .map_err(|e| format_error(path, format!("not a split file: {e}")))?;
        split.check(episodes).map_err(|m| format_error(path, m))?;
        Ok(split)
    }

    /// A seeded random split with `val` and `test` episodes; the rest train.
    pub fn random(episodes: usize, val: usize, test: usize, seed: u64) -> Result<Self, DataError> {
        if val + test >= episodes {
            return Err(DataError::Invalid {
                field: "data.split",
                value: format!("val {val} + test {test}"),
                reason: "must leave at least one training episode",
            });
        }
        let mut order: Vec<usize> = (0..episodes).collect();
        order.shuffle(&mut ChaCha8Rng::seed_from_u64(seed));
        let sorted = |s: &[usize]| {
            let mut v = s.to_vec();
            v.sort_unstable();
            v
        };
        Ok(Self {
            val: sorted(&order[..val]),
            test: sorted(&order[val..val + test]),
            train: sorted(&order[val + test..]),
        })
    }

    fn check(&self, episodes: usize) -> Result<(), String> {
        let mut seen = vec![false; episodes];
        for (name, list) in [("train", &self.train), ("val", &self.val), ("test", &self.test)] {
            if list.is_empty() {
                return Err(format!("split {name} is empty"));
            }
            for &e in list {
                if e >= episodes {
                    return Err(format!(
                        "split {name} names episode {e}, but there are {episodes}"
                    ));
                }
                if std::mem::replace(&mut seen[e], true) {
                    return Err(format!("episode {e} appears twice ({name})"));
                }
            }
        }
        Ok(())
    }
}

/// The policy's condition of a state `[p_a, p_b, θ_b]`: `(p_a, p_b, cos θ_b, sin θ_b)`.
pub fn condition_of(state: [f64; STATE_DIM]) -> [f64; COND_DIM] {
    [state[0], state[1], state[2], state[3], state[4].cos(), state[4].sin()]
}

/// Where the Push-T files live under a data root.
pub fn replay_path(data_root: &Path) -> PathBuf {
    data_root.join("pusht").join("pusht_cchi_v7_replay.zarr")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn random_splits_are_seeded_disjoint_and_complete() {
        let a = EpisodeSplit::random(206, 21, 21, 3).unwrap();
        assert_eq!(a, EpisodeSplit::random(206, 21, 21, 3).unwrap());
        assert_ne!(a, EpisodeSplit::random(206, 21, 21, 4).unwrap());
        assert_eq!((a.train.len(), a.val.len(), a.test.len()), (164, 21, 21));
        a.check(206).unwrap();
        assert!(EpisodeSplit::random(10, 5, 5, 0).is_err());
    }

    #[test]
    fn split_files_with_overlaps_or_bad_indices_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("split.json");
        std::fs::write(&path, r#"{"train": [0, 1], "val": [2], "test": [1]}"#).unwrap();
        let err = EpisodeSplit::from_file(&path, 4).unwrap_err().to_string();
        assert!(err.contains("split.json") && err.contains("episode 1 appears twice"), "{err}");
        std::fs::write(&path, r#"{"train": [0, 9], "val": [2], "test": [3]}"#).unwrap();
        let err = EpisodeSplit::from_file(&path, 4).unwrap_err().to_string();
        assert!(err.contains("episode 9"), "{err}");
    }
}
