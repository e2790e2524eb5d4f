//! Square on the robosuite-physics fixture (read from the data root beside the checkout): short
//! FM and MSFM runs through the binary with integrated-score selection, the pre-projection
//! rotation deviation of their plans, decoding, and `msfm inspect`.

use std::path::Path;
use std::process::Command;

use crate::common::{json, msfm, records, stderr, workspace};
use serde_json::Value;

fn config(method: &str) -> String {
    crate::common::config(&format!("square_{method}.toml"))
}

use msfm_testkit::{SQUARE_FIXTURE as SIM_FIXTURE, SQUARE_SHORT as SHORT};

fn short_run(run: &Path, method: &str) -> Value {
    crate::common::train(run, &format!("square_{method}.toml"), &SHORT)
}

#[test]
fn msfm_plans_stay_on_so3_while_fm_plans_do_not() {
    let dir = tempfile::tempdir().unwrap();
    let msfm_run = dir.path().join("msfm");
    let msfm_metrics = short_run(&msfm_run, "msfm");
    let fm_metrics = short_run(&dir.path().join("fm"), "fm");

    // Selection by the integrated score, logged beside the velocity losses at every validation.
    let records = records(&msfm_run, "val");
    assert_eq!(records.len(), 2);
    let scores: Vec<f64> = records.iter().map(|r| r["val_score"].as_f64().unwrap()).collect();
    let best = scores.iter().copied().fold(f64::INFINITY, f64::min);
    assert_eq!(msfm_metrics["select_metric"], "val_score");
    assert_eq!(msfm_metrics["select_value"].as_f64().unwrap(), best);
    // The tubular path is compatible: its normal residual vanishes to rounding.
    assert!(records.iter().all(|r| r["val_normal"].as_f64().unwrap() < 1e-20), "{records:?}");
    assert!(records.iter().all(|r| r["val_parallel"].as_f64().unwrap().is_finite()));

    let deviation = |m: &Value| m["rotation_deviation"]["mean"].as_f64().unwrap();
    let (msfm_deviation, fm_deviation) = (deviation(&msfm_metrics), deviation(&fm_metrics));
    assert!(msfm_deviation < 1e-5, "MSFM mean pre-projection deviation {msfm_deviation}");
    assert!(fm_deviation > 1e3 * msfm_deviation, "FM {fm_deviation} vs MSFM {msfm_deviation}");
    for metrics in [&msfm_metrics, &fm_metrics] {
        assert_eq!(
            (metrics["split"].as_str(), metrics["samples"].as_u64()),
            (Some("val"), Some(43))
        );
        assert!(metrics["integrated_score"].as_f64().unwrap().is_finite());
    }

    // Each plan decodes its first four tokens to absolute [p, axis-angle, g] commands.
    let samples = json(&msfm_run.join("samples-best.json"));
    let plans = samples["decoded"].as_array().unwrap();
    assert_eq!(plans.len(), 43);
    for plan in plans {
        let values: Vec<f64> =
            plan.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        assert_eq!(values.len(), 4 * 7);
        for command in values.chunks(7) {
            let angle = command[3..6].iter().map(|v| v * v).sum::<f64>().sqrt();
            assert!(
                angle <= std::f64::consts::PI + 1e-9 && (-1.0..=1.0).contains(&command[6]),
                "{command:?}"
            );
            assert!(
                command[..3].iter().all(|p| p.abs() < 5.0),
                "positions are metres near the robot: {command:?}"
            );
        }
    }

    // Served: the 11 low-dim keys (and the previous observation) in, four absolute OSC_POSE
    // goals out, on SO(3) to the solver's precision.
    let run_s = msfm_run.display().to_string();
    let (mut server, addr, _log) =
        crate::common::serve(&workspace(), &["--run", &run_s, "--addr", "127.0.0.1:0"]);
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    let info = runtime.block_on(msfm_serve::send(addr, "GET", "/info", &[], b"")).unwrap().json();
    assert_eq!(info["observation"].as_array().unwrap().len(), 11);
    assert_eq!(
        (info["previous_observation"].as_bool(), info["horizon"].as_u64()),
        (Some(true), Some(64))
    );
    assert_eq!(
        (
            info["actions"]["width"].as_u64(),
            info["actions"]["count"].as_u64(),
            info["actions"]["execute"].as_u64()
        ),
        (Some(7), Some(4), Some(4))
    );
    let keys: Vec<msfm_train::ObservationKey> = info["observation"]
        .as_array()
        .unwrap()
        .iter()
        .map(|k| msfm_train::ObservationKey {
            key: k["key"].as_str().unwrap().into(),
            width: k["width"].as_u64().unwrap() as usize,
        })
        .collect();
    let reply = runtime
        .block_on(msfm_serve::send(addr, "POST", "/act", &[], &msfm_serve::probe_body(&keys)))
        .unwrap();
    assert_eq!(reply.status, 200, "{}", String::from_utf8_lossy(&reply.body));
    let reply = reply.json();
    assert_eq!(reply["actions"].as_array().unwrap().len(), 4);
    assert!(reply["actions"].as_array().unwrap().iter().all(|a| a.as_array().unwrap().len() == 7));
    assert!(reply["off_manifold"].as_f64().unwrap() < 1e-3, "{reply}");

    // Two short robosuite episodes through the server, two plans of four absolute goals each:
    // stepped by two worker processes, then again in the client's own process, action for action.
    let fixture = msfm_testkit::shared_data().join("robomimic/square_ph_sim_fixture.hdf5");
    let name = "eval/robosuite-square-best-seeds1000-1002-steps8";
    let mut episodes = Vec::new();
    for workers in ["2", "1"] {
        let client = Command::new(crate::common::client_python("robosuite"))
            .arg(workspace().join("clients/robosuite_square.py"))
            .args(["--url", &format!("http://{addr}"), "--run", &run_s, "--seeds", "1000..1002"])
            .args(["--max-steps", "8", "--workers", workers, "--force"])
            .args(["--hdf5", &fixture.display().to_string()])
            .output()
            .unwrap();
        assert!(client.status.success(), "--workers {workers}: {}", stderr(&client));
        episodes.push(std::fs::read_to_string(msfm_run.join(format!("{name}.jsonl"))).unwrap());
    }
    server.kill().unwrap();
    server.wait().unwrap();
    assert_eq!(episodes[0], episodes[1], "the episodes do not depend on the number of workers");
    let totals = json(&msfm_run.join(format!("{name}.json")));
    assert_eq!(
        (totals["episodes"].as_u64(), totals["plans"].as_u64(), totals["execute"].as_u64()),
        (Some(2), Some(4), Some(4))
    );
    assert_eq!(
        (totals["method"].as_str(), totals["robosuite"].as_str()),
        (Some("msfm"), Some("1.4.1"))
    );
    let episode: Value = serde_json::from_str(episodes[0].lines().next().unwrap()).unwrap();
    assert_eq!((episode["seed"].as_u64(), episode["steps"].as_u64()), (Some(1000), Some(8)));
    assert_eq!(
        episode["init_state"].as_array().unwrap().len(),
        45,
        "the flattened MuJoCo state [time, qpos, qvel]"
    );
    let executed = episode["actions"].as_array().unwrap();
    assert!(executed.len() == 8 && executed.iter().all(|a| a.as_array().unwrap().len() == 7));
    let off: Vec<f64> = episode["off_proxy_per_plan"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert!(off.len() == 2 && off.iter().all(|v| *v < 1e-3), "{off:?}");
    let progress = episode["max_coverage"].as_f64().unwrap();
    assert!(
        (0.0..=1.0).contains(&progress) && episode["success"] == (progress == 1.0),
        "{episode}"
    );
    let out = msfm(&["report", "--run", &run_s]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(
        msfm_run
            .join("figures/eval_robosuite-square-best-seeds1000-1002-steps8_success.png")
            .exists()
    );

    // square_ph has no test partition.
    let out = msfm(&["sample", "--run", &run_s, "--split", "test"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("no test partition"), "{}", stderr(&out));
}

#[test]
fn inspect_reports_demos_horizons_sigma_and_the_observation_layout() {
    let expected =
        json(&msfm_testkit::shared_data().join("robomimic/square_ph_sim_fixture.expected.json"));
    let out = msfm(&["inspect", "--config", &config("msfm"), "--set", SIM_FIXTURE]);
    assert!(out.status.success(), "{}", stderr(&out));
    let summary: Value = serde_json::from_slice(&out.stdout).unwrap();
    for (split, key) in [("train", "train_horizons"), ("val", "valid_horizons")] {
        let entry = &summary["splits"][split];
        assert_eq!(entry["samples"], expected[key], "{split}: one horizon per timestep");
        let tokens =
            entry["valid_tokens"].as_u64().unwrap() + entry["padded_tokens"].as_u64().unwrap();
        assert_eq!(tokens, 64 * entry["samples"].as_u64().unwrap());
    }
    assert_eq!(
        (
            summary["splits"]["train"]["episodes"].as_u64(),
            summary["splits"]["val"]["episodes"].as_u64()
        ),
        (Some(3), Some(1))
    );
    assert!(summary["splits"].get("test").is_none());
    assert_eq!(
        (summary["state_dim"].as_u64(), summary["cond_dim"].as_u64()),
        (Some(832), Some(118))
    );
    assert_eq!(summary["observation"]["dim"], 59);
    assert_eq!(
        summary["observation"]["layout"][1],
        serde_json::json!({"key": "robot0_eef_pos", "width": 3, "offset": 14})
    );
    // The training rule gives unit mean square translation tokens.
    let rms: Vec<f64> = summary["tokens"]["train"]["translation_rms"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert!((rms.iter().map(|r| r * r).sum::<f64>() / 3.0 - 1.0).abs() < 1e-9, "{rms:?}");

    let out = msfm(&[
        "inspect",
        "--config",
        &config("msfm"),
        "--set",
        SIM_FIXTURE,
        "--set",
        "data.sigma_p=0.106773",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let summary: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(
        (summary["sigma_p"]["value"].as_f64(), summary["sigma_p"]["source"].as_str()),
        (Some(0.106773), Some("data.sigma_p"))
    );

    // The default path names the file to download when it is missing.
    let out =
        msfm(&["inspect", "--config", &config("msfm"), "--set", "data.root=\"/nonexistent\""]);
    assert_eq!(out.status.code(), Some(2));
    assert!(
        stderr(&out).contains("/nonexistent/robomimic/square_ph_low_dim.hdf5"),
        "{}",
        stderr(&out)
    );
    let out = msfm(&[
        "inspect",
        "--config",
        &config("msfm"),
        "--set",
        SIM_FIXTURE,
        "--set",
        "data.train_mask=\"90_percent\"",
    ]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("90_percent"), "{}", stderr(&out));
}

/// `inspect --rows` writes what training sees as NumPy arrays: the shapes of the splits, the
/// mask's valid tokens as `inspect` counts them, and tokens laid out `[row, token, 13]` (every
/// valid token's nine rotation entries form a rotation).
#[test]
fn inspect_writes_the_rows_training_sees_as_numpy_arrays() {
    let dir = tempfile::tempdir().unwrap();
    let rows = dir.path().join("rows");
    let out = msfm(&[
        "inspect",
        "--config",
        &config("msfm"),
        "--set",
        SIM_FIXTURE,
        "--rows",
        &rows.display().to_string(),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let summary: Value = serde_json::from_slice(&out.stdout).unwrap();
    // The header's shape and the data after it.
    let read = |name: &str| {
        let bytes = std::fs::read(rows.join(name)).unwrap();
        let length = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
        let header = String::from_utf8(bytes[10..10 + length].to_vec()).unwrap();
        let shape =
            header.split("'shape': (").nth(1).unwrap().split(')').next().unwrap().to_string();
        (shape, bytes[10 + length..].to_vec())
    };
    for split in ["train", "val"] {
        let samples = summary["splits"][split]["samples"].as_u64().unwrap() as usize;
        let (shape, targets) = read(&format!("{split}_targets.npy"));
        assert_eq!(
            (shape.as_str(), targets.len()),
            (format!("{samples}, 832").as_str(), samples * 832 * 4)
        );
        assert_eq!(read(&format!("{split}_conditions.npy")).0, format!("{samples}, 118"));
        let (shape, mask) = read(&format!("{split}_mask.npy"));
        assert_eq!(shape, format!("{samples}, 64"));
        assert_eq!(
            mask.iter().filter(|&&m| m == 1).count() as u64,
            summary["splits"][split]["valid_tokens"].as_u64().unwrap()
        );
        let values: Vec<f64> =
            targets.chunks(4).map(|b| f32::from_le_bytes(b.try_into().unwrap()) as f64).collect();
        for (token, _) in mask.iter().enumerate().filter(|(_, m)| **m == 1) {
            let m = &values[token * 13 + 3..token * 13 + 12];
            let det = m[0] * (m[4] * m[8] - m[5] * m[7]) - m[1] * (m[3] * m[8] - m[5] * m[6])
                + m[2] * (m[3] * m[7] - m[4] * m[6]);
            assert!((det - 1.0).abs() < 1e-5, "{split} token {token}: det {det}");
        }
    }
    assert_eq!(summary["rows"]["train"]["train_targets.npy"], serde_json::json!([158, 832]));
}

/// The frames of the decoded goals are the controller's: a demonstration's absolute goals,
/// reconstructed from its delta actions, replayed from its reset seed through the robosuite
/// client's absolute OSC_POSE env, place the nut as the demonstration did.
#[test]
fn a_demonstrations_absolute_goals_succeed_in_robosuite_as_the_demo_did() {
    let out = msfm(&["inspect", "--config", &config("msfm_cpu"), "--demo", "demo_118"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let dir = tempfile::tempdir().unwrap();
    let goals = dir.path().join("demo_118.json");
    std::fs::write(&goals, &out.stdout).unwrap();
    let client = Command::new(crate::common::client_python("robosuite"))
        .arg(workspace().join("clients/robosuite_square.py"))
        .args(["--replay", &goals.display().to_string()])
        .output()
        .unwrap();
    assert!(
        client.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&client.stdout),
        stderr(&client)
    );
    let result: Value = serde_json::from_slice(&client.stdout).unwrap();
    assert_eq!(
        (result["seed"].as_u64(), result["demo_steps"].as_u64()),
        (Some(119), Some(120)),
        "{result}"
    );
    // The dataset's reset rule gives the demo's first observation, all 11 keys (float32 poses).
    assert!(result["reset_observation_error"].as_f64().unwrap() < 1e-6, "{result}");
    let (ours, demo) = (
        result["steps_to_success"].as_i64().unwrap(),
        result["demo_steps_to_success"].as_i64().unwrap(),
    );
    assert!((ours - demo).abs() <= 3, "replayed goals succeed at step {ours}, the demo at {demo}");
}

#[test]
fn a_study_draws_its_curve_in_robosuite_from_the_kept_stages() {
    crate::common::client_python("robosuite");
    let dir = tempfile::tempdir().unwrap();
    let (cfg, study_dir, clients) = (
        config("msfm"),
        dir.path().display().to_string(),
        workspace().join("clients").display().to_string(),
    );
    let mut args =
        vec!["study", "--config", &cfg, "--dir", &study_dir, "--seeds", "0", "--clients", &clients];
    let sets = msfm_testkit::sets(&SHORT);
    args.extend(sets.iter().map(String::as_str));
    args.extend([
        "--closed-loop",
        "robosuite",
        "--episodes",
        "1000..1001",
        "--max-steps",
        "8",
        "--checkpoints",
        "best",
        "--curve-every",
        "20",
    ]);
    let out = msfm(&args);
    assert!(out.status.success(), "{}", stderr(&out));
    let report = json(&dir.path().join("study.json"));
    let points = report["curve"]["points"].as_array().unwrap();
    assert_eq!(points.iter().map(|p| p["step"].as_u64().unwrap()).collect::<Vec<_>>(), [20, 40]);
    assert!(points.iter().all(|p| p["episodes"] == 1), "{report}");
    let run = dir.path().join("seed0");
    let name = "eval/robosuite-square-last-seeds1000-1001-steps8";
    for step in [20, 40] {
        let point = run.join(format!("curve/step{step}"));
        let manifest = json(&point.join("bundle/manifest.json"));
        assert_eq!(manifest["step"], step, "the bundle keeps the checkpoint of its stage");
        let totals = json(&point.join(format!("{name}.json")));
        assert_eq!((totals["episodes"].as_u64(), totals["max_steps"].as_u64()), (Some(1), Some(8)));
    }
    let best = &report["closed_loop"][0];
    assert_eq!(
        (best["checkpoint"].as_str(), best["pooled"]["episodes"].as_u64()),
        (Some("best"), Some(1))
    );
    assert!(run.join("eval/robosuite-square-best-seeds1000-1001-steps8.json").exists());
    let off = best["off_proxy_per_plan"]["mean"].as_f64().unwrap();
    assert!(off < 1e-3, "MSFM's executed plans are rotations: {off}");
    assert_eq!(report["simulator"], "robosuite");
    let out = msfm(&["report", "--study", &study_dir]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(dir.path().join("figures/curve.png").exists());

    // A stage whose evaluation is lost is evaluated again from its bundle, not from the final
    // weights, and nothing trains: the same episode, action for action.
    let first = point_episode(&run, name);
    std::fs::remove_file(run.join(format!("curve/step20/{name}.json"))).unwrap();
    std::fs::remove_file(run.join(format!("curve/step20/{name}.jsonl"))).unwrap();
    let log = std::fs::read(run.join("metrics.jsonl")).unwrap();
    let out = msfm(&args);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(stderr(&out).contains("finished before, reusing it"), "{}", stderr(&out));
    assert_eq!(point_episode(&run, name), first);
    assert_eq!(std::fs::read(run.join("metrics.jsonl")).unwrap(), log);

    // robosuite evaluates Square policies only.
    let push = crate::common::config("pusht_msfm.toml");
    let out = msfm(&[
        "study",
        "--config",
        &push,
        "--dir",
        &study_dir,
        "--closed-loop",
        "robosuite",
        "--clients",
        &clients,
    ]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("is not a Square config"), "{}", stderr(&out));
    let out = msfm(&[
        "study",
        "--config",
        &cfg,
        "--dir",
        &study_dir,
        "--closed-loop",
        "robosuite",
        "--disturb",
        "--clients",
        &clients,
    ]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("--disturb"), "{}", stderr(&out));
}

/// The actions of the step-20 curve point's one episode.
fn point_episode(run: &Path, name: &str) -> Value {
    let text = std::fs::read_to_string(run.join(format!("curve/step20/{name}.jsonl"))).unwrap();
    serde_json::from_str::<Value>(text.lines().next().unwrap()).unwrap()["actions"].clone()
}
