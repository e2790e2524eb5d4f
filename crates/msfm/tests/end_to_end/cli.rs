//! Runs the real `msfm` binary and checks what it leaves on disk.

use std::path::Path;
use std::process::Output;

use crate::common::{config, json, msfm, stderr};
use serde_json::Value;

/// A short run: the tiny overrides keep it to a couple of seconds.
const SHORT: [&str; 6] =
    ["--set", "train.steps=60", "--set", "train.val_every=20", "--set", "sample.count=50"];

fn short_run(dir: &Path, method: &str) -> Output {
    let dir = dir.display().to_string();
    let cfg = config(&format!("ellipse_{method}.toml"));
    let mut args = vec!["train", "--config", &cfg, "--run-dir", &dir];
    args.extend(SHORT);
    msfm(&args)
}

#[test]
fn ellipse_msfm_reaches_the_off_proxy_bound() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("ellipse_msfm");
    let run_s = run.display().to_string();
    let out = msfm(&["train", "--config", &config("ellipse_msfm.toml"), "--run-dir", &run_s]);
    assert!(out.status.success(), "{}", stderr(&out));
    let metrics = json(&run.join("metrics.json"));
    let mean = metrics["off_proxy"]["mean"].as_f64().unwrap();
    let max = metrics["off_proxy"]["max"].as_f64().unwrap();
    assert!(mean <= 2e-6, "mean off-proxy {mean}");
    assert!(max <= 5e-6, "max off-proxy {max}");
    assert_eq!(metrics["samples"], 700);

    let fm_run = dir.path().join("ellipse_fm").display().to_string();
    let out = msfm(&["train", "--config", &config("ellipse_fm.toml"), "--run-dir", &fm_run]);
    assert!(out.status.success(), "{}", stderr(&out));
    let fm = json(&dir.path().join("ellipse_fm/metrics.json"));
    let fm_mean = fm["off_proxy"]["mean"].as_f64().unwrap();
    assert!(fm_mean > 1e3 * mean, "FM {fm_mean} vs MSFM {mean}");

    let out = msfm(&["report", "--run", &run_s]);
    assert!(out.status.success(), "{}", stderr(&out));
    for figure in ["losses.png", "trajectories.png", "terminal_errors.png"] {
        let bytes = std::fs::read(run.join("figures").join(figure)).unwrap();
        assert!(bytes.starts_with(b"\x89PNG") && bytes.len() > 10_000, "{figure}");
    }
}

#[test]
fn training_writes_metrics_and_checkpoints() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let out = short_run(&run, "msfm");
    assert!(out.status.success(), "{}", stderr(&out));
    let lines: Vec<Value> = std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let train = lines.iter().find(|r| r["split"] == "train").unwrap();
    for key in ["parallel", "normal", "total", "lr"] {
        assert!(train[key].is_number(), "train record lacks {key}: {train}");
    }
    let val = lines.iter().find(|r| r["split"] == "val").unwrap();
    for key in ["val_parallel", "val_normal", "val_total"] {
        assert!(val[key].is_number(), "val record lacks {key}: {val}");
    }
    // The normal residual of the fixed validation set is model-independent.
    let normals: Vec<f64> = lines.iter().filter_map(|r| r["val_normal"].as_f64()).collect();
    assert!(normals.len() == 3 && normals.iter().all(|v| *v == normals[0]));
    for file in ["model.bpk", "state.json", "config.toml"] {
        assert!(run.join("checkpoints/best").join(file).exists(), "best/{file}");
    }
    assert!(run.join("checkpoints/last/optimizer.bpk").exists());
    assert!(run.join("config.toml").exists());
    let metrics = json(&run.join("metrics.json"));
    assert_eq!(metrics["method"], "msfm");
    assert!(metrics["checkpoint_step"].as_u64().unwrap().is_multiple_of(20));

    let out =
        msfm(&["sample", "--run", &run.display().to_string(), "--checkpoint", "last", "--n", "7"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let printed: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(printed["samples"], 7);
    // Named by what determines it, beside (not over) what training wrote.
    let step = json(&run.join("checkpoints/last/state.json"))["step"].as_u64().unwrap();
    let written = stderr(&out)
        .lines()
        .find_map(|l| l.strip_prefix("samples written to "))
        .map(str::to_string)
        .unwrap();
    assert!(
        written.contains(&format!("samples-last-step{step}-")) && written.contains("-n7-"),
        "{written}"
    );
    assert_eq!(json(Path::new(&written))["points"].as_array().unwrap().len(), 7);
    assert!(run.join("samples-best.json").exists(), "training's own samples stay");

    // A finished run is never overwritten by accident.
    let again = short_run(&run, "msfm");
    assert_eq!(again.status.code(), Some(2));
    assert!(stderr(&again).contains("--resume"), "{}", stderr(&again));
}

#[test]
fn resume_continues_exactly_where_it_stopped() {
    let dir = tempfile::tempdir().unwrap();
    let whole = dir.path().join("whole");
    assert!(short_run(&whole, "msfm").status.success());

    let split = dir.path().join("split");
    let split_s = split.display().to_string();
    let cfg = config("ellipse_msfm.toml");
    let mut args = vec!["train", "--config", &cfg, "--run-dir", &split_s, "--until-step", "25"];
    args.extend(SHORT);
    let out = msfm(&args);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(!split.join("metrics.json").exists(), "a paused run is not evaluated");
    let state = json(&split.join("checkpoints/last/state.json"));
    assert_eq!(state["step"], 25);
    let out = msfm(&["train", "--resume", &split_s]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert_eq!(json(&split.join("checkpoints/last/state.json"))["step"], 60);

    // Paused five updates into a logging window: the record at step 30 still averages all ten.
    let log = |run: &Path| std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    assert_eq!(log(&whole), log(&split));
    let strip = |mut v: Value| {
        v.as_object_mut().unwrap().remove("sampling_seconds");
        v
    };
    assert_eq!(strip(json(&whole.join("metrics.json"))), strip(json(&split.join("metrics.json"))));
}

#[test]
fn bad_input_exits_2_and_names_the_key() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config("ellipse_msfm.toml");
    let run = dir.path().join("r").display().to_string();
    for (set, needle) in [
        ("optimizer.lr=-0.1", "optimizer.lr"),
        ("train.bogus=3", "bogus"),
        ("geometry.rank=7", "geometry.rank"),
        ("sample.delta=0", "sample.delta"),
        ("prior.low=[1.0]", "prior.low"),
    ] {
        let out = msfm(&["train", "--config", &cfg, "--run-dir", &run, "--set", set]);
        assert_eq!(out.status.code(), Some(2), "{set}");
        assert!(stderr(&out).contains(needle), "{set}: {}", stderr(&out));
        assert!(!dir.path().join("r").exists(), "{set}: nothing is written for a bad config");
    }
    let broken = dir.path().join("broken.toml");
    std::fs::write(&broken, "[experiment\nname = 1").unwrap();
    let out = msfm(&["train", "--config", &broken.display().to_string()]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("broken.toml"), "{}", stderr(&out));
    let out = msfm(&["sample", "--run", &dir.path().join("missing").display().to_string()]);
    assert_eq!(out.status.code(), Some(2));
    // Range flags name themselves.
    let out = msfm(&["eval", "pusht", "--run", &run, "--seeds", "a..3"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(
        stderr(&out).contains("--seeds \"a..3\"") && !stderr(&out).contains("--episodes"),
        "{}",
        stderr(&out)
    );
}

#[test]
fn bench_methods_times_both_methods_round_by_round() {
    let dir = tempfile::tempdir().unwrap();
    let report = crate::common::bench_methods(
        dir.path(),
        &["--config", &config("ellipse_msfm.toml")],
        3,
        20,
    );
    assert_eq!(report["training"]["updates_per_round"], 2);
    assert_eq!(report["planning"]["field_evaluations_per_plan"], 80);
    // Without --run the plans come from the bench's own MSFM run, gone with its scratch space.
    assert!(!Path::new(report["planning"]["checkpoint"].as_str().unwrap()).exists());

    let missing = dir.path().join("missing").display().to_string();
    let out =
        msfm(&["bench", "methods", "--config", &config("ellipse_msfm.toml"), "--run", &missing]);
    assert_ne!(out.status.code(), Some(0));
    assert!(stderr(&out).contains(&missing), "{}", stderr(&out));
    // A config the other method cannot run says which twin and which key.
    let out = msfm(&[
        "bench",
        "methods",
        "--config",
        &config("ellipse_fm.toml"),
        "--set",
        "sample.delta=0",
    ]);
    assert_ne!(out.status.code(), Some(0));
    assert!(
        stderr(&out).contains("as its msfm twin") && stderr(&out).contains("sample.delta"),
        "{}",
        stderr(&out)
    );
}

/// The ellipse with a one-level U-Net (2 channels × 1 step) in place of the MLP.
const UNET_MODEL: [&str; 16] = [
    "--set",
    "model={kind = \"unet\", channels = 2, horizon = 1, widths = [8], kernel = 1, groups = 4, activation = \"silu\", blocks_per_level = 1, mid_blocks = 1, time_dim = 8, time_hidden = 16}",
    "--set",
    "train.steps=40",
    "--set",
    "train.val_every=20",
    "--set",
    "sample.count=50",
    "--set",
    "train.ema_decay=0.9",
    "--set",
    "experiment.name=unet",
    "--set",
    "sample.trajectories=4",
    "--set",
    "train.log_every=10",
];

#[test]
fn export_writes_pytorch_named_safetensors_for_model_and_ema() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("unet");
    let run_s = run.display().to_string();
    let cfg = config("ellipse_msfm.toml");
    let mut args = vec!["train", "--config", &cfg, "--run-dir", &run_s];
    args.extend(UNET_MODEL);
    let out = msfm(&args);
    assert!(out.status.success(), "{}", stderr(&out));

    // `best` keeps the selected evaluation weights (here the EMA) as its model; `last` keeps
    // the live weights and the EMA.
    for (checkpoint, files) in [("best", vec!["model"]), ("last", vec!["model", "ema"])] {
        let out = msfm(&[
            "export",
            "--run",
            &run_s,
            "--format",
            "safetensors",
            "--checkpoint",
            checkpoint,
        ]);
        assert!(out.status.success(), "{}", stderr(&out));
        let report: Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(report["ema"].is_null(), files.len() == 1);
        for file in files {
            let path = run.join("export").join(checkpoint).join(format!("{file}.safetensors"));
            assert_eq!(report[file].as_str().unwrap(), path.display().to_string());
            let bytes = std::fs::read(&path).unwrap();
            let header_len = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
            let header: Value = serde_json::from_slice(&bytes[8..8 + header_len]).unwrap();
            assert_eq!(header["time_mlp.0.weight"]["shape"], serde_json::json!([16, 8]));
            assert_eq!(
                header["down.0.0.block1.conv.weight"]["shape"],
                serde_json::json!([8, 2, 1])
            );
            assert_eq!(header["head.1.bias"]["shape"], serde_json::json!([2]));
            assert_eq!(
                header.as_object().unwrap().len() - 1,
                report["tensors"].as_u64().unwrap() as usize
            );
        }
    }
    assert!(!run.join("export/best/model.safetensors.tmp").exists());

    let out = msfm(&["export", "--run", &dir.path().join("nothing").display().to_string()]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("nothing"), "{}", stderr(&out));
}

#[test]
fn bench_unet_reports_each_figure_as_median_and_fastest() {
    let device = std::env::var("MSFM_DEVICE").unwrap_or_else(|_| "flex".into());
    // Small batches: this checks the report, not the speed.
    let out = msfm(&[
        "bench",
        "unet",
        "--device",
        &device,
        "--reps",
        "2",
        "--batch",
        "8",
        "--plan-batch",
        "4",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let report: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!((&report["train_batch"], &report["plan_batches"]), (&8.into(), &vec![1, 4].into()));
    for preset in ["pusht", "square"] {
        let figures = &report["presets"][preset][device.as_str()];
        let pairs = [
            (&figures["train_step_ms"], &figures["train_step_fastest_ms"]),
            (&figures["plan_ms"]["batch_1"], &figures["plan_fastest_ms"]["batch_1"]),
            (&figures["plan_ms"]["batch_4"], &figures["plan_fastest_ms"]["batch_4"]),
        ];
        for (median, fastest) in pairs.map(|(m, f)| (m.as_f64().unwrap(), f.as_f64().unwrap())) {
            assert!(
                0.0 < fastest && fastest <= median,
                "{preset}: fastest {fastest}, median {median}"
            );
        }
        let rate = |key: &str| figures[key].as_f64().unwrap();
        assert!(rate("train_gflops_fastest") >= rate("train_gflops"), "{figures}");
    }
}
