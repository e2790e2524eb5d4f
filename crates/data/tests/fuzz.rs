//! Byte-level damage to the dataset readers' inputs: flipped bytes and truncations of both
//! square_ph fixtures, and of the chunks and headers of a Push-T zarr store. Every damaged
//! input must either load or fail with an error naming the damaged file; none may panic.

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};

use msfm_data::DataError;
use msfm_data::robomimic::{RobomimicFile, square_obs_keys};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn shared(relative: &str) -> PathBuf {
    msfm_testkit::shared_data().join(relative)
}

/// Opens `path` with `open`, failing the test on a panic or on an error that does not name a
/// path inside `named` (the damaged file or the store holding it).
fn survives(case: &str, named: &Path, open: impl FnOnce() -> Result<(), DataError>) -> bool {
    match catch_unwind(AssertUnwindSafe(open)) {
        Err(panic) => {
            let message = panic
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()));
            panic!("{case}: the reader panicked: {message:?}");
        }
        Ok(Ok(())) => true,
        Ok(Err(e)) => {
            let text = e.to_string();
            assert!(
                text.contains(&named.display().to_string()),
                "{case}: the error does not name {}: {text}",
                named.display()
            );
            false
        }
    }
}

/// Flips `flips` bytes or truncates, `cases` times, each case a fresh copy of `original`.
fn damaged_copies(
    original: &[u8],
    cases: usize,
    seed: u64,
    mut check: impl FnMut(String, Vec<u8>),
) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    for case in 0..cases {
        let mut bytes = original.to_vec();
        let what = if case % 5 == 4 {
            let keep = rng.random_range(0..bytes.len());
            bytes.truncate(keep);
            format!("truncated to {keep} bytes")
        } else {
            let flips = 1 + case % 4;
            let mut at = Vec::with_capacity(flips);
            for _ in 0..flips {
                let i = rng.random_range(0..bytes.len());
                bytes[i] ^= 1 << rng.random_range(0..8);
                at.push(i);
            }
            format!("bits flipped at {at:?}")
        };
        check(what, bytes);
    }
}

#[test]
fn damaged_hdf5_files_fail_with_the_file_named_and_never_panic() {
    let dir = tempfile::tempdir().unwrap();
    for name in ["square_ph_fixture.hdf5", "square_ph_sim_fixture.hdf5"] {
        let original = std::fs::read(shared(&format!("robomimic/{name}"))).unwrap();
        let path = dir.path().join(name);
        let mut refused = 0;
        damaged_copies(&original, 250, 7, |what, bytes| {
            std::fs::write(&path, bytes).unwrap();
            let loaded = survives(&format!("{name} {what}"), &path, || {
                RobomimicFile::open(&path, &square_obs_keys()).map(|_| ())
            });
            refused += usize::from(!loaded);
        });
        // Most damage lands in data the reader checks (every truncation does).
        assert!(refused >= 50, "{name}: only {refused} of 250 damaged copies were refused");
    }
}

#[test]
fn damaged_zarr_chunks_and_headers_fail_with_the_file_named_and_never_panic() {
    let store = shared("pusht/pusht_cchi_v7_replay.zarr");
    let dir = tempfile::tempdir().unwrap();
    let copy = dir.path().join("replay.zarr");
    // The arrays the loader reads (the images it does not read are left out of the copy).
    for array in ["data/state", "data/action", "meta/episode_ends"] {
        let from = store.join(array);
        std::fs::create_dir_all(copy.join(array)).unwrap();
        for entry in std::fs::read_dir(&from).unwrap() {
            let entry = entry.unwrap();
            std::fs::copy(entry.path(), copy.join(array).join(entry.file_name())).unwrap();
        }
    }
    for group in [".zgroup", "data/.zgroup", "meta/.zgroup"] {
        if store.join(group).exists() {
            std::fs::copy(store.join(group), copy.join(group)).unwrap();
        }
    }
    msfm_data::pusht::open(&copy).expect("the undamaged copy loads");
    let targets = [
        "data/state/.zarray",
        "data/state/0.0",
        "data/action/0.0",
        "meta/episode_ends/0",
        "meta/episode_ends/.zarray",
    ];
    for (k, target) in targets.iter().enumerate() {
        let path = copy.join(target);
        let original = std::fs::read(&path).unwrap();
        damaged_copies(&original, 40, 11 + k as u64, |what, bytes| {
            std::fs::write(&path, bytes).unwrap();
            survives(&format!("{target} {what}"), &copy, || {
                msfm_data::pusht::open(&copy).map(|_| ())
            });
        });
        std::fs::write(&path, original).unwrap();
    }
}
