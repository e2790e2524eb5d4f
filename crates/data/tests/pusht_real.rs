//! Against the real replay in the shared data root (the counts the paper reports).

use std::path::{Path, PathBuf};

use msfm_data::pusht::{ACTION_DIM, COND_DIM, replay_path};
use msfm_data::{Condition, EpisodeSplit};

fn data_root() -> PathBuf {
    msfm_testkit::shared_data()
}

#[test]
fn the_split_gives_the_papers_horizon_counts() {
    let root = data_root();
    let replay = msfm_data::pusht::open(&replay_path(&root)).unwrap();
    assert_eq!(replay.episodes(), 206);
    assert_eq!(replay.states.len(), 25_650 * 5);
    assert_eq!(replay.states[..5], [222.0, 97.0, 222.99382, 381.59903, 3.0079994]);
    assert_eq!(replay.actions[..2], [233.0, 71.0]);
    let split = EpisodeSplit::from_file(&root.join("pusht/split_episodes.json"), replay.episodes())
        .unwrap();
    let counts: Vec<usize> = [&split.train, &split.val, &split.test]
        .iter()
        .map(|episodes| replay.horizons(episodes, 8, Condition::Pusht).set.len())
        .collect();
    assert_eq!(counts, [19_232, 2_469, 2_507]);
    let all: Vec<usize> = (0..206).collect();
    let horizons = replay.horizons(&all, 8, Condition::Pusht);
    assert_eq!(horizons.dropped, 1_442);
    // A horizon is the next eight actions of its own episode, and its condition the state then.
    let i = 1000;
    let t = horizons.steps[i];
    assert_eq!(horizons.set.target(i).len(), 8 * ACTION_DIM);
    assert_eq!(
        horizons.set.target(i)[..2],
        [f64::from(replay.actions[2 * t]), f64::from(replay.actions[2 * t + 1])]
    );
    assert_eq!(horizons.set.condition(i).len(), COND_DIM);
    assert_eq!(horizons.set.condition(i)[2], f64::from(replay.states[5 * t + 2]));
}

/// A copy of the low-dimensional arrays (no images), for damaging.
fn low_dim_copy(dir: &Path) -> PathBuf {
    let source = replay_path(&data_root());
    let copy = dir.join("replay.zarr");
    for name in [".zgroup", ".zattrs"] {
        std::fs::create_dir_all(&copy).unwrap();
        let _ = std::fs::copy(source.join(name), copy.join(name));
    }
    for array in ["data/state", "data/action", "meta/episode_ends"] {
        msfm_testkit::copy_dir(&source.join(array), &copy.join(array));
    }
    for group in ["data", "meta"] {
        for name in [".zgroup", ".zattrs"] {
            let _ = std::fs::copy(source.join(group).join(name), copy.join(group).join(name));
        }
    }
    copy
}

#[test]
fn damaged_arrays_are_reported_by_array_and_chunk() {
    let dir = tempfile::tempdir().unwrap();
    let copy = low_dim_copy(dir.path());
    msfm_data::pusht::open(&copy).unwrap();

    std::fs::write(copy.join("data/action/3.0"), b"not blosc").unwrap();
    let err = msfm_data::pusht::open(&copy).unwrap_err().to_string();
    assert!(err.contains("data/action") && err.contains("chunk 3"), "{err}");

    std::fs::remove_file(copy.join("data/action/3.0")).unwrap();
    let err = msfm_data::pusht::open(&copy).unwrap_err().to_string();
    assert!(err.contains("chunk 3 is missing"), "{err}");

    std::fs::remove_dir_all(copy.join("data/state")).unwrap();
    let err = msfm_data::pusht::open(&copy).unwrap_err().to_string();
    assert!(err.contains("data/state") && err.contains("missing"), "{err}");

    let err = msfm_data::pusht::open(&dir.path().join("absent.zarr")).unwrap_err().to_string();
    assert!(err.contains("absent.zarr") && err.contains("pusht.zip"), "{err}");
}
