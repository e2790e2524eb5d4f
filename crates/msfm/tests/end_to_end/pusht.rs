//! Push-T on the real replay (read from the data root beside the checkout): short FM and MSFM
//! runs through the binary, and `msfm inspect`.

use std::path::Path;

use crate::common::{json, msfm, stderr, workspace};
use serde_json::Value;

/// Three epochs (76 steps each), validated every epoch, 256 test plans.
const SHORT: [&str; 5] = [
    "train.steps=228",
    "train.patience_steps=0",
    "sample.count=256",
    "sample.trajectories=2",
    "train.val_size=1024",
];

fn records(run: &Path, split: &str, key: &str) -> Vec<f64> {
    crate::common::records(run, split).iter().map(|r| r[key].as_f64().unwrap()).collect()
}

fn short_run(run: &Path, method: &str) -> Value {
    crate::common::train(run, &format!("pusht_{method}.toml"), &SHORT)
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
    let written = stderr(&out)
        .lines()
        .find_map(|l| l.strip_prefix("samples written to "))
        .map(str::to_string)
        .unwrap();
    assert!(written.ends_with("-val-n40-steps20-seed0.json"), "{written}");
    let decoded = &json(Path::new(&written))["decoded"];
    let plans = decoded.as_array().unwrap();
    assert_eq!(plans.len(), 40);
    assert!(
        plans
            .iter()
            .flat_map(|p| p.as_array().unwrap())
            .all(|v| (0.0..=512.0).contains(&v.as_f64().unwrap()))
    );

    // Closed loop in the native simulator: three disturbed episodes of 32 steps each (seed 0's
    // first translation comes after step 31).
    let eval = |run: &Path| -> Value {
        let run_s = run.display().to_string();
        let out = msfm(&[
            "eval",
            "pusht",
            "--run",
            &run_s,
            "--seeds",
            "0..3",
            "--max-steps",
            "32",
            "--disturb",
        ]);
        assert!(out.status.success(), "{}", stderr(&out));
        serde_json::from_slice(&out.stdout).unwrap()
    };
    let (msfm_eval, fm_eval) = (eval(&msfm_run), eval(&fm_run));
    for summary in [&msfm_eval, &fm_eval] {
        assert_eq!(
            (summary["episodes"].as_u64(), summary["max_steps"].as_u64()),
            (Some(3), Some(32))
        );
        let rate = summary["success"]["rate"].as_f64().unwrap();
        let [low, high] = [0, 1].map(|k| summary["success"]["wilson95"][k].as_f64().unwrap());
        assert!(low <= rate && rate <= high);
    }
    let msfm_errors = msfm_eval["off_proxy_per_plan"]["mean"].as_f64().unwrap();
    let fm_errors = fm_eval["off_proxy_per_plan"]["mean"].as_f64().unwrap();
    assert!(
        msfm_errors < 1e-3 && fm_errors > 10.0 * msfm_errors,
        "executed plans off their proxies: FM {fm_errors}, MSFM {msfm_errors}"
    );
    let rows = std::fs::read_to_string(
        msfm_run.join("eval/pusht-legacy-disturbed-best-seeds0-3-steps32.jsonl"),
    )
    .unwrap();
    let rows: Vec<Value> = rows.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(rows.len(), 3);
    for row in &rows {
        let steps = row["steps"].as_u64().unwrap() as usize;
        assert_eq!(
            (
                row["actions"].as_array().unwrap().len(),
                row["off_proxy_per_plan"].as_array().unwrap().len()
            ),
            (steps, steps)
        );
    }
    let moved = rows[0]["disturbances"].as_array().unwrap();
    assert_eq!(moved.len(), 1, "{moved:?}");
    assert_eq!(moved[0]["step"], 31);
    let out = msfm(&[
        "report",
        "--run",
        &msfm_run.display().to_string(),
        "--baseline",
        &fm_run.display().to_string(),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    for figure in ["success.png", "reward.png", "episode.png", "episode_FM.gif", "episode_MSFM.gif"]
    {
        assert!(
            msfm_run
                .join(format!("figures/eval_pusht-legacy-disturbed-best-seeds0-3-steps32_{figure}"))
                .exists(),
            "{figure}"
        );
    }
    let out =
        msfm(&["eval", "pusht", "--run", &msfm_run.display().to_string(), "--seeds", "40..60"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("--seeds"), "{}", stderr(&out));

    // MSFM's cost over FM, planned with this run's network (its atlas is the bench's too).
    let report = crate::common::bench_methods(
        dir.path(),
        &["--config", &crate::common::config("pusht_msfm.toml"), "--run", &run_s],
        2,
        12,
    );
    assert_eq!(report["planning"]["checkpoint"], run_s.as_str());
    assert_eq!(report["planning"]["split"], "test");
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
    assert!(
        stderr(&out).contains("/nonexistent/pusht/pusht_cchi_v7_replay.zarr"),
        "{}",
        stderr(&out)
    );
}
