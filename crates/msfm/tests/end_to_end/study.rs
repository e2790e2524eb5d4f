//! `msfm study` on a tiny Push-T config: two seeds trained, sampled and evaluated closed loop,
//! the table checked against the files each run left, a rerun that trains nothing, and the
//! refusals.

use std::path::Path;

use crate::common::{config, json, msfm, stderr};
use serde_json::Value;

/// Two short seeds: 30 updates, 16 test plans, two disturbed episodes of 8 steps per checkpoint.
fn study(dir: &Path, extra: &[&str]) -> std::process::Output {
    let (cfg, dir) = (config("pusht_msfm.toml"), dir.display().to_string());
    let mut args = vec![
        "study",
        "--config",
        &cfg,
        "--dir",
        &dir,
        "--seeds",
        "3,5",
        "--set",
        "train.steps=30",
        "--set",
        "train.val_every=15",
        "--set",
        "train.val_size=256",
        "--set",
        "sample.count=16",
        "--set",
        "sample.trajectories=1",
        "--closed-loop",
        "pusht",
        "--episodes",
        "0..2",
        "--max-steps",
        "8",
        "--disturb",
    ];
    args.extend(extra);
    msfm(&args)
}

fn numbers(value: &Value) -> Vec<f64> {
    value.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect()
}

#[test]
fn a_study_tabulates_its_seeds_and_resumes_without_retraining() {
    let dir = tempfile::tempdir().unwrap();
    let checkpoints = ["--checkpoints", "best,last,best_score"];
    let out = study(dir.path(), &checkpoints);
    assert!(out.status.success(), "{}", stderr(&out));
    let report = json(&dir.path().join("study.json"));
    assert_eq!(
        report,
        serde_json::from_slice::<Value>(&out.stdout).unwrap(),
        "printed and written reports differ"
    );
    assert_eq!(report["seeds"], serde_json::json!([3, 5]));
    // Each seed is evaluated before the next one trains, so a stopped study keeps it.
    let log = stderr(&out);
    let at = |line: &str| log.find(line).unwrap_or_else(|| panic!("no {line:?} in {log}"));
    assert!(
        at("seed3: closed loop, best_score checkpoint") < at("seed5: training (seed 5)"),
        "{log}"
    );
    let runs = ["seed3", "seed5"].map(|s| dir.path().join(s));
    for (run, seed) in runs.iter().zip([3, 5]) {
        let saved = std::fs::read_to_string(run.join("config.toml")).unwrap();
        assert!(saved.contains(&format!("seed = {seed}")), "{}", run.display());
    }

    // The sampled-plan figures are the runs' own metrics.json values, with their mean.
    let off_proxy = report["samples"]
        .as_array()
        .unwrap()
        .iter()
        .find(|f| f["figure"] == "off_proxy_mean")
        .unwrap();
    let per_seed: Vec<f64> = runs
        .iter()
        .map(|r| json(&r.join("metrics.json"))["off_proxy"]["mean"].as_f64().unwrap())
        .collect();
    assert_eq!(numbers(&off_proxy["values"]), per_seed);
    assert_ne!(per_seed[0], per_seed[1], "the two seeds trained the same network");
    let mean = off_proxy["mean"].as_f64().unwrap();
    let [low, high] = [0, 1].map(|k| off_proxy["ci95"][k].as_f64().unwrap());
    assert!((mean - (per_seed[0] + per_seed[1]) / 2.0).abs() <= 1e-15 * mean.abs());
    // Two seeds: Student's t with one degree of freedom, 12.7 standard errors.
    let half = 12.706_205 * (per_seed[0] - per_seed[1]).abs() / 2.0;
    assert!(
        (high - mean - half).abs() <= 1e-9 * half && (mean - low - half).abs() <= 1e-9 * half,
        "{low} {mean} {high}"
    );

    // Closed loop: each checkpoint's figures come from the evaluation files, pooled over 4 episodes.
    let closed = report["closed_loop"].as_array().unwrap();
    assert_eq!(
        closed.iter().map(|c| c["checkpoint"].as_str().unwrap()).collect::<Vec<_>>(),
        ["best", "last", "best_score"]
    );
    for summary in closed {
        let checkpoint = summary["checkpoint"].as_str().unwrap();
        let epochs: Vec<f64> = runs
            .iter()
            .map(|r| {
                json(&r.join("checkpoints").join(checkpoint).join("manifest.json"))["epoch"]
                    .as_f64()
                    .unwrap()
            })
            .collect();
        assert_eq!(numbers(&summary["epoch"]["values"]), epochs, "{checkpoint}");
        let files: Vec<Value> = summary["files"]
            .as_array()
            .unwrap()
            .iter()
            .map(|f| json(Path::new(f.as_str().unwrap())))
            .collect();
        assert_eq!(files.len(), 2);
        let rates: Vec<f64> =
            files.iter().map(|f| f["success"]["rate"].as_f64().unwrap()).collect();
        assert_eq!(numbers(&summary["success_rate"]["values"]), rates);
        let rewards: Vec<f64> =
            files.iter().map(|f| f["mean_max_reward"].as_f64().unwrap()).collect();
        assert_eq!(numbers(&summary["mean_max_reward"]["values"]), rewards);
        let errors: Vec<f64> =
            files.iter().map(|f| f["off_proxy_per_plan"]["mean"].as_f64().unwrap()).collect();
        assert_eq!(numbers(&summary["off_proxy_per_plan"]["values"]), errors);
        assert!(
            errors.iter().all(|&e| e < 1e-3),
            "MSFM's executed plans left their proxies: {errors:?}"
        );
        assert!(
            files
                .iter()
                .all(|f| f["episodes"] == 2 && f["max_steps"] == 8 && f["disturbed"] == true)
        );
        let pooled = &summary["pooled"];
        let successes: u64 = files.iter().map(|f| f["success"]["count"].as_u64().unwrap()).sum();
        assert_eq!(
            (pooled["episodes"].as_u64(), pooled["successes"].as_u64()),
            (Some(4), Some(successes))
        );
        let rate = pooled["rate"].as_f64().unwrap();
        assert!(
            pooled["wilson95"][0].as_f64().unwrap() <= rate
                && rate <= pooled["wilson95"][1].as_f64().unwrap()
        );
    }
    let table = std::fs::read_to_string(dir.path().join("study.md")).unwrap();
    assert!(
        table.contains("| off_proxy_mean |")
            && table.contains("| last: success rate |")
            && table.contains("/4 episodes"),
        "{table}"
    );

    // The same command again trains and evaluates nothing and writes the same report.
    let history = std::fs::read(runs[0].join("metrics.jsonl")).unwrap();
    let timing = std::fs::read(runs[1].join("timing.json")).unwrap();
    let again = study(dir.path(), &checkpoints);
    assert!(again.status.success(), "{}", stderr(&again));
    assert_eq!(std::fs::read(runs[0].join("metrics.jsonl")).unwrap(), history);
    assert_eq!(std::fs::read(runs[1].join("timing.json")).unwrap(), timing);
    assert_eq!(json(&dir.path().join("study.json")), report);

    // A different config for runs that exist is refused, naming the run's config file.
    let changed = study(dir.path(), &["--set", "optimizer.lr=0.002"]);
    assert_eq!(changed.status.code(), Some(2));
    assert!(
        stderr(&changed).contains("seed3/config.toml")
            && stderr(&changed).contains("different config"),
        "{}",
        stderr(&changed)
    );
    // Runs that track no score have no score-selected checkpoint to evaluate.
    let untracked =
        study(dir.path(), &["--set", "train.track_score=false", "--checkpoints", "best_score"]);
    assert_eq!(untracked.status.code(), Some(2));
    assert!(
        stderr(&untracked).contains("--checkpoints best_score")
            && stderr(&untracked).contains("train.track_score"),
        "{}",
        stderr(&untracked)
    );
    assert_eq!(
        json(&dir.path().join("study.json")),
        report,
        "a refused study left its report alone"
    );

    // The curve: seed 3 again, trained in stages of 12 updates with its last checkpoint
    // evaluated after each (steps 12, 24, 30). Staged training is the same run as above, and
    // the final point is the `last` evaluation of that run.
    let staged = dir.path().join("staged");
    let (cfg, staged_s) = (config("pusht_msfm.toml"), staged.display().to_string());
    let mut args =
        vec!["study", "--config", &cfg, "--dir", &staged_s, "--seeds", "3", "--curve-every", "12"];
    args.extend([
        "--set",
        "train.steps=30",
        "--set",
        "train.val_every=15",
        "--set",
        "train.val_size=256",
    ]);
    args.extend([
        "--set",
        "sample.count=16",
        "--set",
        "sample.trajectories=1",
        "--closed-loop",
        "pusht",
        "--checkpoints",
        "last",
    ]);
    args.extend(["--episodes", "0..2", "--max-steps", "8", "--disturb"]);
    let out = msfm(&args);
    assert!(out.status.success(), "{}", stderr(&out));
    let curve = &json(&staged.join("study.json"))["curve"];
    let points = curve["points"].as_array().unwrap();
    assert_eq!(
        points.iter().map(|p| p["step"].as_u64().unwrap()).collect::<Vec<_>>(),
        [12, 24, 30]
    );
    assert_eq!(curve["selected_step"], json(&runs[0].join("metrics.json"))["checkpoint_step"]);
    let without_time = |mut v: Value| {
        v.as_object_mut().unwrap().remove("sampling_seconds");
        v
    };
    assert_eq!(
        without_time(json(&staged.join("seed3/metrics.json"))),
        without_time(json(&runs[0].join("metrics.json")))
    );
    let last = &report["closed_loop"][1];
    let final_point = &points[2];
    assert_eq!(
        final_point["mean_max_reward"].as_f64(),
        last["mean_max_reward"]["values"][0].as_f64()
    );
    assert_eq!(
        final_point["off_proxy_per_plan"].as_f64(),
        last["off_proxy_per_plan"]["values"][0].as_f64()
    );
    assert!(std::fs::read_to_string(staged.join("study.md")).unwrap().contains("| 24 |"));
    assert_eq!(
        curve["score_selected_step"],
        json(&staged.join("seed3/checkpoints/best_score/manifest.json"))["step"]
    );

    // A run that patience stops inside a stage (no update moves the weights at lr 1e-30, so
    // the first validation stays the best and step 30 ends the run): its last point is step 30,
    // not the stage's 48, and a rerun of the finished study reuses it.
    let stopped = dir.path().join("stopped").display().to_string();
    let mut args =
        vec!["study", "--config", &cfg, "--dir", &stopped, "--seeds", "3", "--curve-every", "24"];
    args.extend([
        "--set",
        "train.steps=60",
        "--set",
        "train.val_every=15",
        "--set",
        "train.patience_steps=15",
    ]);
    args.extend([
        "--set",
        "optimizer.lr=1e-30",
        "--set",
        "train.val_size=256",
        "--set",
        "sample.count=16",
    ]);
    args.extend([
        "--set",
        "sample.trajectories=1",
        "--closed-loop",
        "pusht",
        "--checkpoints",
        "last",
    ]);
    args.extend(["--episodes", "0..2", "--max-steps", "8", "--disturb"]);
    assert!(msfm(&args).status.success());
    let steps = |report: &Value| {
        report["curve"]["points"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| p["step"].as_u64().unwrap())
            .collect::<Vec<_>>()
    };
    let first = json(&Path::new(&stopped).join("study.json"));
    assert_eq!(steps(&first), [24, 30]);
    let log = std::fs::read(Path::new(&stopped).join("seed3/metrics.jsonl")).unwrap();
    let out = msfm(&args);
    assert!(out.status.success(), "{}", stderr(&out));
    assert_eq!(
        std::fs::read(Path::new(&stopped).join("seed3/metrics.jsonl")).unwrap(),
        log,
        "the rerun trained"
    );
    assert_eq!(steps(&json(&Path::new(&stopped).join("study.json"))), [24, 30]);

    // The curve as a figure, with the same study as its own baseline; a study without a curve
    // has nothing to draw.
    let out = msfm(&["report", "--study", &staged_s, "--baseline", &staged_s]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(std::fs::read(staged.join("figures/curve.png")).unwrap().starts_with(b"\x89PNG"));
    let out = msfm(&["report", "--study", &dir.path().display().to_string()]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("no curve"), "{}", stderr(&out));
}

#[test]
fn bad_seed_lists_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    for (seeds, needle) in
        [("1,1", "appears twice"), ("1,x", "\"x\" is not a seed"), ("4..4", "--seeds")]
    {
        let out = msfm(&[
            "study",
            "--config",
            &config("ellipse_msfm.toml"),
            "--dir",
            &dir.path().display().to_string(),
            "--seeds",
            seeds,
        ]);
        assert_eq!(out.status.code(), Some(2), "{seeds}");
        assert!(stderr(&out).contains(needle), "{seeds}: {}", stderr(&out));
    }
    assert!(!dir.path().join("seed1").exists(), "nothing is trained for a bad seed list");
}
