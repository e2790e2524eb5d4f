//! Push-T on the real replay (read from the data root beside the checkout): short FM and MSFM
//! runs through the binary, and `msfm inspect`.

mod common;

use std::path::Path;

use common::{json, msfm, stderr, workspace};
use serde_json::Value;

/// Three epochs (76 steps each), validated every epoch, 256 test plans.
const SHORT: [&str; 10] = [
    "--set", "train.steps=228", "--set", "train.patience_steps=0", "--set", "sample.count=256", "--set", "sample.trajectories=2",
    "--set", "train.val_size=1024",
];

fn records(run: &Path, split: &str, key: &str) -> Vec<f64> {
    common::records(run, split).iter().map(|r| r[key].as_f64().unwrap()).collect()
}

fn short_run(run: &Path, method: &str) -> Value {
    common::train(run, &format!("pusht_{method}.toml"), &SHORT)
}

#[test]
fn short_fm_and_msfm_runs_learn_and_msfm_plans_stay_on_their_proxies() {
    let dir = tempfile::tempdir().unwrap();
    let msfm_run = dir.path().join("msfm");
    let msfm_metrics = short_run(&msfm_run, "msfm");
    let parallel = records(&msfm_run, "train", "parallel");
    assert!(parallel.last() < parallel.first(), "parallel loss did not decrease: {parallel:?}");
    assert_eq!(records(&msfm_run, "val", "epoch"), [1.0, 2.0, 3.0]);
    let off_proxy = msfm_metrics["off_proxy"]["mean"].as_f64().unwrap();
    assert!(off_proxy < 1e-4, "MSFM mean terminal off-proxy error {off_proxy}");
    assert_eq!(msfm_metrics["split"], "test");
    assert_eq!(msfm_metrics["samples"], 256);
    assert!(msfm_metrics["action_mse"].as_f64().unwrap().is_finite());
    assert!(msfm_run.join("checkpoints/best/normalization.json").exists());

    // The FM run reads the atlas cache the MSFM run left (same data, same geometry config).
    let fm_run = dir.path().join("fm");
    std::fs::create_dir_all(&fm_run).unwrap();
    std::fs::copy(msfm_run.join("atlas.bin"), fm_run.join("atlas.bin")).unwrap();
    let fm_metrics = short_run(&fm_run, "fm");
    let loss = records(&fm_run, "train", "loss");
    assert!(loss.last() < loss.first(), "FM loss did not decrease: {loss:?}");
    let fm_off_proxy = fm_metrics["off_proxy"]["mean"].as_f64().unwrap();
    assert!(fm_off_proxy > 100.0 * off_proxy, "FM {fm_off_proxy} vs MSFM {off_proxy}");

    let run_s = msfm_run.display().to_string();
    let out = msfm(&["sample", "--run", &run_s, "--split", "val", "--n", "40"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let printed: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!((printed["split"].as_str(), printed["samples"].as_u64()), (Some("val"), Some(40)));
    let decoded = &json(&msfm_run.join("samples-best.json"))["decoded"];
    let plans = decoded.as_array().unwrap();
    assert_eq!(plans.len(), 40);
    assert!(plans.iter().flat_map(|p| p.as_array().unwrap()).all(|v| (0.0..=512.0).contains(&v.as_f64().unwrap())));
}

#[test]
fn inspect_reports_the_split_counts_and_the_atlas() {
    let config = workspace().join("configs/pusht_msfm.toml").display().to_string();
    let out = msfm(&["inspect", "--config", &config]);
    assert!(out.status.success(), "{}", stderr(&out));
    let summary: Value = serde_json::from_slice(&out.stdout).unwrap();
    let horizons = |split: &str| summary["splits"][split]["complete_horizons"].as_u64().unwrap();
    assert_eq!([horizons("train"), horizons("val"), horizons("test")], [19_232, 2_469, 2_507]);
    assert_eq!(summary["splits"]["train"]["episodes"], 164);
    assert_eq!(summary["atlas"]["retained_dim"]["median"], 3);
    assert_eq!(summary["normalization"]["target"]["high"], serde_json::json!([511.0, 511.0]));

    let out = msfm(&["inspect", "--config", &config, "--set", "data.root=\"/nonexistent\""]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("/nonexistent/pusht/pusht_cchi_v7_replay.zarr"), "{}", stderr(&out));
}
