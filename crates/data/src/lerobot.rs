//! A local LeRobot dataset (format v3.0, what `lerobot` 0.4 and later write): `meta/info.json`
//! with its features, the frames in `data/**/*.parquet` (several episodes to a file, one row a
//! frame) and the episode table in `meta/episodes/**/*.parquet`. One float32 state column and
//! one float32 action column, named by the config, become a [`Replay`]; video and image
//! features are not read.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};

use parquet::column::reader::get_typed_column_reader;
use parquet::data_type::{DataType, FloatType, Int64Type};
use parquet::file::reader::{FileReader, SerializedFileReader};
use serde::Deserialize;

use crate::error::DataError;
use crate::replay::{Replay, Source};

/// The state column LeRobot policies read when the config names none.
pub const DEFAULT_STATE: &str = "observation.state";
/// The action column when the config names none.
pub const DEFAULT_ACTION: &str = "action";

/// The fields of `meta/info.json` msfm reads.
#[derive(Clone, Debug, Deserialize, PartialEq)]
pub struct Info {
    /// The format version, `v3.0` for the datasets read here.
    pub codebase_version: String,
    /// The robot, if the writer named it.
    #[serde(default)]
    pub robot_type: Option<String>,
    /// Frames per second.
    pub fps: f64,
    /// Episodes in the dataset.
    pub total_episodes: usize,
    /// Frames in the dataset.
    pub total_frames: usize,
    /// Named episode ranges (`"train": "0:206"`).
    #[serde(default)]
    pub splits: BTreeMap<String, String>,
    /// Every column, by name.
    pub features: BTreeMap<String, Feature>,
}

/// One feature of `meta/info.json`.
#[derive(Clone, Debug, Deserialize, PartialEq)]
pub struct Feature {
    /// `float32`, `int64`, `video`, `image`, `string`, ...
    pub dtype: String,
    /// The shape of one frame's value.
    pub shape: Vec<usize>,
}

fn format_error(path: &Path, message: String) -> DataError {
    DataError::Format { path: path.to_path_buf(), message }
}

/// Reads and checks `meta/info.json` of the dataset directory `dir`.
pub fn read_info(dir: &Path) -> Result<Info, DataError> {
    if !dir.is_dir() {
        return Err(DataError::Io {
            path: dir.to_path_buf(),
            message: "no such LeRobot dataset directory (data.path is relative to the data root unless absolute)".into(),
        });
    }
    let path = dir.join("meta/info.json");
    let text = std::fs::read_to_string(&path)
        .map_err(|e| DataError::Io { path: path.clone(), message: e.to_string() })?;
    let info: Info = serde_json::from_str(&text)
        .map_err(|e| format_error(&path, format!("not a LeRobot info file: {e}")))?;
    if !info.codebase_version.starts_with("v3.") {
        return Err(format_error(
            &path,
            format!(
                "codebase_version = {:?}: msfm reads the v3.0 layout (lerobot 0.4 and later); \
                 convert older datasets with lerobot's v2.1 → v3.0 converter",
                info.codebase_version
            ),
        ));
    }
    Ok(info)
}

/// The width of the float32 vector feature `name`, or an error naming it and what it is.
fn vector_width(info: &Info, info_path: &Path, name: &str) -> Result<usize, DataError> {
    let Some(feature) = info.features.get(name) else {
        let vectors: Vec<&str> = info
            .features
            .iter()
            .filter(|(_, f)| f.dtype == "float32" && f.shape.len() == 1)
            .map(|(n, _)| n.as_str())
            .collect();
        return Err(format_error(
            info_path,
            format!("no feature {name:?}; its float32 vector features are {}", vectors.join(", ")),
        ));
    };
    match (feature.dtype.as_str(), feature.shape.as_slice()) {
        ("float32", &[width]) if width > 0 => Ok(width),
        (dtype, shape) => Err(format_error(
            info_path,
            format!(
                "feature {name:?} is {dtype} of shape {shape:?}; msfm reads float32 vectors (shape [n])"
            ),
        )),
    }
}

/// The `.parquet` files under `dir`, in path order (LeRobot's chunk and file indices are
/// zero-padded, so path order is their order).
fn parquet_files(dir: &Path) -> Result<Vec<PathBuf>, DataError> {
    let mut files = Vec::new();
    let mut pending = vec![dir.to_path_buf()];
    while let Some(next) = pending.pop() {
        let entries = std::fs::read_dir(&next)
            .map_err(|e| DataError::Io { path: next.clone(), message: e.to_string() })?;
        for entry in entries {
            let path = entry
                .map_err(|e| DataError::Io { path: next.clone(), message: e.to_string() })?
                .path();
            if path.is_dir() {
                pending.push(path);
            } else if path.extension().is_some_and(|e| e == "parquet") {
                files.push(path);
            }
        }
    }
    files.sort();
    if files.is_empty() {
        return Err(DataError::Io { path: dir.to_path_buf(), message: "no .parquet files".into() });
    }
    Ok(files)
}

/// Every value of the column `name` of `file`, checked to be `width` non-null values a row
/// (`width` 1 with no list: a plain column).
fn read_column<T: DataType>(
    reader: &SerializedFileReader<File>,
    file: &Path,
    name: &str,
    width: Option<usize>,
) -> Result<Vec<T::T>, DataError> {
    let schema = reader.metadata().file_metadata().schema_descr_ptr();
    let leaves: Vec<usize> = (0..schema.num_columns())
        .filter(|&i| schema.column(i).path().parts().first().is_some_and(|p| p == name))
        .collect();
    let column = match leaves[..] {
        [i] => i,
        [] => return Err(format_error(file, format!("no column {name:?}"))),
        _ => {
            return Err(format_error(
                file,
                format!("column {name:?} is a nested group, not numbers"),
            ));
        }
    };
    let descr = schema.column(column);
    let want = T::get_physical_type();
    if descr.physical_type() != want {
        return Err(format_error(
            file,
            format!("column {name:?} holds {} values, expected {want}", descr.physical_type()),
        ));
    }
    let listed = descr.max_rep_level() > 0;
    if listed != width.is_some() {
        let shape = if listed { "a list a row" } else { "one value a row" };
        return Err(format_error(
            file,
            format!("column {name:?} holds {shape}, unlike its feature"),
        ));
    }
    let width = width.unwrap_or(1);
    let max_def = descr.max_def_level();
    let mut values = Vec::new();
    for group in 0..reader.num_row_groups() {
        let at = |e: parquet::errors::ParquetError| {
            format_error(file, format!("column {name:?}, row group {group}: {e}"))
        };
        let row_group = reader.get_row_group(group).map_err(at)?;
        let rows = usize::try_from(row_group.metadata().num_rows()).unwrap_or(0);
        let mut reader =
            get_typed_column_reader::<T>(row_group.get_column_reader(column).map_err(at)?);
        let (mut def, mut rep, mut read) = (Vec::new(), Vec::new(), Vec::new());
        let mut records = 0;
        while records < rows {
            let (got, _, _) = reader
                .read_records(
                    rows - records,
                    (max_def > 0).then_some(&mut def),
                    listed.then_some(&mut rep),
                    &mut read,
                )
                .map_err(at)?;
            if got == 0 {
                break;
            }
            records += got;
        }
        let whole = records == rows
            && read.len() == rows * width
            && def.iter().all(|&d| d == max_def)
            && rep.iter().enumerate().all(|(k, &r)| (r == 0) == (k % width == 0));
        if !whole {
            return Err(format_error(
                file,
                format!(
                    "column {name:?}, row group {group}: expected {rows} rows of {width} non-null values, read {records} rows and {} values",
                    read.len()
                ),
            ));
        }
        values.extend(read);
    }
    Ok(values)
}

/// The replay of the LeRobot dataset `dir`: the float32 vector columns `state` and `action`,
/// episodes from `episode_index` (consecutive from 0, each episode's `frame_index` counting up
/// from 0), checked against the episode lengths of `meta/episodes` and the totals of
/// `meta/info.json`, with that info.
pub fn open(dir: &Path, state: &str, action: &str) -> Result<(Info, Replay), DataError> {
    let info = read_info(dir)?;
    let info_path = dir.join("meta/info.json");
    let widths =
        (vector_width(&info, &info_path, state)?, vector_width(&info, &info_path, action)?);
    let (mut states, mut actions, mut episode_ends) = (Vec::new(), Vec::new(), Vec::new());
    let mut frames = 0usize;
    for file in parquet_files(&dir.join("data"))? {
        let reader = SerializedFileReader::try_from(file.as_path())
            .map_err(|e| format_error(&file, format!("not a parquet file: {e}")))?;
        let episodes = read_column::<Int64Type>(&reader, &file, "episode_index", None)?;
        let frame_index = read_column::<Int64Type>(&reader, &file, "frame_index", None)?;
        states.extend(read_column::<FloatType>(&reader, &file, state, Some(widths.0))?);
        actions.extend(read_column::<FloatType>(&reader, &file, action, Some(widths.1))?);
        for (row, (&episode, &frame)) in episodes.iter().zip(&frame_index).enumerate() {
            // The next frame of the current episode, or frame 0 of the next one.
            let current = if frames > 0 { episode_ends.len() as i64 } else { -1 };
            let in_current = (frames - episode_ends.last().copied().unwrap_or(0)) as i64;
            let next_of_current = frames > 0 && episode == current && frame == in_current;
            let starts_next = episode == current + 1 && frame == 0;
            if !(next_of_current || starts_next) {
                return Err(format_error(
                    &file,
                    format!(
                        "row {row}: (episode_index, frame_index) = ({episode}, {frame}) after ({current}, {}); \
                         msfm reads episodes in order from 0, each from frame 0",
                        in_current - 1
                    ),
                ));
            }
            if starts_next && frames > 0 {
                episode_ends.push(frames);
            }
            frames += 1;
        }
    }
    if frames > 0 {
        episode_ends.push(frames);
    }
    check_episode_table(dir, &episode_ends)?;
    if (episode_ends.len(), frames) != (info.total_episodes, info.total_frames) {
        return Err(format_error(
            &info_path,
            format!(
                "total_episodes = {}, total_frames = {}, but data/ holds {} episodes of {frames} frames",
                info.total_episodes,
                info.total_frames,
                episode_ends.len()
            ),
        ));
    }
    let replay = Replay::new(
        states,
        actions,
        episode_ends,
        widths,
        Source { path: dir, states: state, actions: action },
    )?;
    Ok((info, replay))
}

/// Checks that `meta/episodes` lists the episodes found in `data/` with their lengths.
fn check_episode_table(dir: &Path, episode_ends: &[usize]) -> Result<(), DataError> {
    let mut listed = Vec::new();
    let mut files = Vec::new();
    for file in parquet_files(&dir.join("meta/episodes"))? {
        let reader = SerializedFileReader::try_from(file.as_path())
            .map_err(|e| format_error(&file, format!("not a parquet file: {e}")))?;
        let index = read_column::<Int64Type>(&reader, &file, "episode_index", None)?;
        let length = read_column::<Int64Type>(&reader, &file, "length", None)?;
        listed.extend(index.into_iter().zip(length));
        files.push(file);
    }
    let found = episode_ends.iter().scan(0, |start, &end| {
        let length = end - *start;
        *start = end;
        Some(length)
    });
    let found: Vec<(i64, i64)> =
        found.enumerate().map(|(e, length)| (e as i64, length as i64)).collect();
    if listed != found {
        let first = listed
            .iter()
            .zip(&found)
            .position(|(a, b)| a != b)
            .unwrap_or(listed.len().min(found.len()));
        return Err(format_error(
            &dir.join("meta/episodes"),
            format!(
                "the episode table lists {} episodes and data/ holds {}; they first differ at entry {first}: \
                 (episode_index, length) {:?} listed, {:?} in data/",
                listed.len(),
                found.len(),
                listed.get(first),
                found.get(first)
            ),
        ));
    }
    Ok(())
}
