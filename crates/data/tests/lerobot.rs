//! The LeRobot reader against a dataset written by lerobot's own writer: the first six Push-T
//! episodes, converted by `clients/pusht_to_lerobot.py --episodes 6` (lerobot 0.4.4, format
//! v3.0), which must read back as exactly those episodes of the zarr replay.

use std::path::{Path, PathBuf};

use msfm_data::{Condition, lerobot, pusht};

fn fixture() -> PathBuf {
    msfm_testkit::fixture("pusht_lerobot_6ep")
}

#[test]
fn a_converted_dataset_reads_back_as_the_zarr_episodes_it_was_written_from() {
    let (info, ours) =
        lerobot::open(&fixture(), lerobot::DEFAULT_STATE, lerobot::DEFAULT_ACTION).unwrap();
    let zarr = pusht::open(&pusht::replay_path(&msfm_testkit::shared_data())).unwrap();
    assert_eq!(ours.episodes(), 6);
    assert_eq!(ours.episode_ends, zarr.episode_ends[..6]);
    let steps = ours.episode_ends[5];
    assert_eq!((ours.state_width, ours.action_width), (5, 2));
    assert_eq!(ours.states, zarr.states[..steps * 5]);
    assert_eq!(ours.actions, zarr.actions[..steps * 2]);
    let episodes = [0, 2, 5];
    assert_eq!(
        ours.horizons(&episodes, 8, Condition::Pusht),
        zarr.horizons(&episodes, 8, Condition::Pusht)
    );
    assert_eq!(
        (info.codebase_version.as_str(), info.fps, info.total_frames),
        ("v3.0", 10.0, steps)
    );
}

#[test]
fn missing_or_misshapen_columns_and_broken_tables_are_errors_naming_file_and_column() {
    let err = |dir: &Path, state: &str, action: &str| {
        lerobot::open(dir, state, action).unwrap_err().to_string()
    };
    let e = err(&fixture(), "observation.environment_state", "action");
    assert!(
        e.contains("info.json")
            && e.contains("no feature \"observation.environment_state\"")
            && e.contains("action, observation.state"),
        "{e}"
    );
    let e = err(&fixture(), "observation.state", "frame_index");
    assert!(e.contains("feature \"frame_index\" is int64 of shape [1]"), "{e}");

    let dir = tempfile::tempdir().unwrap();
    let copy = dir.path().join("ds");
    msfm_testkit::copy_dir(&fixture(), &copy);
    let info = copy.join("meta/info.json");
    let text = std::fs::read_to_string(&info).unwrap();
    std::fs::write(
        &info,
        text.replace("\"shape\": [\n                2\n", "\"shape\": [\n                3\n"),
    )
    .unwrap();
    let e = err(&copy, "observation.state", "action");
    assert!(e.contains("column \"action\"") && e.contains("rows of 3 non-null values"), "{e}");
    std::fs::write(&info, text.replace("\"v3.0\"", "\"v2.1\"")).unwrap();
    let e = err(&copy, "observation.state", "action");
    assert!(e.contains("codebase_version = \"v2.1\""), "{e}");
    std::fs::write(&info, text.replace("\"total_frames\": 895", "\"total_frames\": 896")).unwrap();
    let e = err(&copy, "observation.state", "action");
    assert!(e.contains("total_frames = 896") && e.contains("895 frames"), "{e}");
    std::fs::write(&info, &text).unwrap();

    let data = copy.join("data/chunk-000/file-000.parquet");
    let bytes = std::fs::read(&data).unwrap();
    std::fs::write(&data, &bytes[..bytes.len() / 2]).unwrap();
    let e = err(&copy, "observation.state", "action");
    assert!(e.contains("file-000.parquet") && e.contains("not a parquet file"), "{e}");
    std::fs::write(&data, &bytes).unwrap();

    std::fs::remove_dir_all(copy.join("meta/episodes")).unwrap();
    let e = err(&copy, "observation.state", "action");
    assert!(e.contains("meta/episodes"), "{e}");
    let e = err(&dir.path().join("absent"), "observation.state", "action");
    assert!(e.contains("absent") && e.contains("no such LeRobot dataset"), "{e}");
}
