//! A LeRobot dataset through the binary: the first six Push-T episodes as lerobot's own writer
//! stores them (`crates/testkit/fixtures/pusht_lerobot_6ep`, written by
//! `clients/pusht_to_lerobot.py --episodes 6`) train exactly as the same episodes of the zarr.

use std::path::Path;

use crate::common::{msfm, stderr, workspace};
use serde_json::Value;

/// Train on episodes 0–3, validate on 4, test on 5: a split both copies hold.
fn split_file(dir: &Path) -> String {
    let path = dir.join("split.json");
    std::fs::write(&path, r#"{"train": [0, 1, 2, 3], "val": [4], "test": [5]}"#).unwrap();
    format!("data.split_file={:?}", path.display().to_string())
}

fn lerobot(layout: &str) -> Vec<String> {
    let fixture = msfm_testkit::fixture("pusht_lerobot_6ep").display().to_string();
    vec![
        "data.kind=lerobot".into(),
        format!("data.path={fixture:?}"),
        format!("data.layout={layout:?}"),
    ]
}

fn inspect_output(overrides: &[String]) -> std::process::Output {
    let config = workspace().join("configs/pusht_msfm.toml").display().to_string();
    let mut args = vec!["inspect".to_string(), "--config".into(), config];
    args.extend(overrides.iter().flat_map(|o| ["--set".to_string(), o.clone()]));
    msfm(&args.iter().map(String::as_str).collect::<Vec<_>>())
}

fn inspect(overrides: &[String]) -> Value {
    let out = inspect_output(overrides);
    assert!(out.status.success(), "{}", stderr(&out));
    serde_json::from_slice(&out.stdout).unwrap()
}

/// The error `msfm inspect` exits 2 with.
fn refused(overrides: &[String]) -> String {
    let out = inspect_output(overrides);
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    stderr(&out)
}

#[test]
fn a_lerobot_copy_of_pusht_trains_bit_for_bit_as_the_zarr_does() {
    let dir = tempfile::tempdir().unwrap();
    let split = split_file(dir.path());
    let mut overrides: Vec<String> =
        msfm_testkit::PUSHT_TINY.iter().map(|s| s.to_string()).collect();
    overrides.extend([split, "train.val_every=19".into(), "train.score_examples=16".into()]);
    let with_lerobot: Vec<String> = overrides.iter().cloned().chain(lerobot("pusht")).collect();

    let zarr = inspect(&overrides);
    let ours = inspect(&with_lerobot);
    assert_eq!(ours["source"]["format"], "LeRobot v3.0");
    assert_eq!(ours["source"]["frames"], 895);
    for key in ["splits", "normalization", "state_dim", "cond_dim", "training_rows"] {
        assert_eq!(ours[key], zarr[key], "{key}");
    }
    let horizons = |split: &str| ours["splits"][split]["complete_horizons"].as_u64().unwrap();
    assert_eq!([horizons("train"), horizons("val"), horizons("test")], [551, 152, 150]);

    let config = workspace().join("configs/pusht_msfm.toml").display().to_string();
    let train = |run: &Path, overrides: &[String]| {
        let run_s = run.display().to_string();
        let mut args =
            vec!["train".to_string(), "--config".into(), config.clone(), "--run-dir".into(), run_s];
        args.extend(overrides.iter().flat_map(|o| ["--set".to_string(), o.clone()]));
        let out = msfm(&args.iter().map(String::as_str).collect::<Vec<_>>());
        assert!(out.status.success(), "{}", stderr(&out));
        std::fs::read(run.join("metrics.jsonl")).unwrap()
    };
    let from_zarr = train(&dir.path().join("zarr"), &overrides);
    let from_lerobot = train(&dir.path().join("lerobot"), &with_lerobot);
    assert!(from_zarr.len() > 1000, "{} bytes of metrics", from_zarr.len());
    assert!(from_zarr == from_lerobot, "the two runs' metrics.jsonl differ");
}

#[test]
fn the_state_layout_conditions_on_the_column_as_recorded_and_needs_its_widths() {
    let dir = tempfile::tempdir().unwrap();
    let mut overrides = vec![split_file(dir.path())];
    overrides.extend(lerobot("state"));
    let err = refused(&overrides);
    assert!(
        err.contains("data.state_width")
            && err.contains("observation.state is float32 of shape [5]"),
        "{err}"
    );

    overrides.extend(["data.state_width=5".to_string(), "data.action_width=2".to_string()]);
    let summary = inspect(&overrides);
    assert_eq!((summary["cond_dim"].as_u64(), summary["state_dim"].as_u64()), (Some(5), Some(16)));
    // The block angle is normalised like every other feature; Push-T's layout keeps cos and sin.
    assert_eq!(summary["normalization"]["condition"]["low"].as_array().unwrap().len(), 5);

    overrides.push("data.state_width=4".into());
    let err = refused(&overrides);
    assert!(
        err.contains("data.state_width = 4")
            && err.contains("observation.state holds 5 values a frame")
            && err.contains("pusht_lerobot_6ep"),
        "{err}"
    );
}
