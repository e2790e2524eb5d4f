//! Nothing lost, nothing silently wrong: what the binary does with damaged checkpoints, a second
//! writer, a start that never reached its first checkpoint, damaged data, closed and full
//! output streams. Ellipse runs of a few seconds each.

use std::io::Read;
use std::path::Path;
use std::process::{Command, Output, Stdio};

use crate::common::{config, msfm, stderr};

fn train(run: &Path, method: &str, extra: &[&str]) -> Output {
    let run_s = run.display().to_string();
    let cfg = config(&format!("ellipse_{method}.toml"));
    let mut args = vec![
        "train",
        "--config",
        &cfg,
        "--run-dir",
        &run_s,
        "--set",
        "train.steps=60",
        "--set",
        "train.val_every=20",
    ];
    args.extend(extra);
    msfm(&args)
}

fn resume(run: &Path) -> Output {
    msfm(&["train", "--resume", &run.display().to_string()])
}

fn flip_a_byte(path: &Path) {
    let mut bytes = std::fs::read(path).unwrap();
    let middle = bytes.len() / 2;
    bytes[middle] ^= 0x10;
    std::fs::write(path, bytes).unwrap();
}

#[test]
fn resume_refuses_damaged_or_foreign_checkpoints_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    // With an EMA, `last` holds all three weight files.
    let ema = ["--until-step", "40", "--set", "train.ema_decay=0.99"];
    assert!(train(&run, "msfm", &ema).status.success());
    let last = std::fs::canonicalize(run.join("checkpoints/last")).unwrap();

    // A flipped byte in any weight file, or a deleted EMA, is named.
    for file in ["optimizer.bpk", "model.bpk", "ema.bpk"] {
        let saved = std::fs::read(last.join(file)).unwrap();
        flip_a_byte(&last.join(file));
        let out = resume(&run);
        assert_eq!(out.status.code(), Some(2), "{file}");
        assert!(
            stderr(&out).contains(file) && stderr(&out).contains("SHA-256"),
            "{file}: {}",
            stderr(&out)
        );
        std::fs::write(last.join(file), saved).unwrap();
    }
    let saved = std::fs::read(last.join("ema.bpk")).unwrap();
    std::fs::remove_file(last.join("ema.bpk")).unwrap();
    let out = resume(&run);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("ema.bpk"), "{}", stderr(&out));
    std::fs::write(last.join("ema.bpk"), saved).unwrap();

    // A checkpoint of the other method, copied in, is refused as another run's.
    let fm = dir.path().join("fm");
    assert!(train(&fm, "fm", &ema).status.success());
    let fm_last = std::fs::canonicalize(fm.join("checkpoints/last")).unwrap();
    let own = dir.path().join("own");
    std::fs::rename(&last, &own).unwrap();
    let copy = Command::new("cp").arg("-r").arg(&fm_last).arg(&last).status().unwrap();
    assert!(copy.success());
    let out = resume(&run);
    assert_eq!(out.status.code(), Some(2));
    assert!(
        stderr(&out).contains("another run") && stderr(&out).contains("method"),
        "{}",
        stderr(&out)
    );
    std::fs::remove_dir_all(&last).unwrap();
    std::fs::rename(&own, &last).unwrap();

    // Undamaged, it continues.
    let out = resume(&run);
    assert!(out.status.success(), "{}", stderr(&out));
}

#[test]
fn one_writer_per_run_and_stopped_starts_restart_cleanly() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let run_s = run.display().to_string();
    // A long run holds the lock; a second writer is refused while it trains.
    let cfg = config("ellipse_msfm.toml");
    let mut first = Command::new(env!("CARGO_BIN_EXE_msfm"))
        .args([
            "train",
            "--config",
            &cfg,
            "--run-dir",
            &run_s,
            "--set",
            "train.steps=1000000",
            "--set",
            "train.val_every=1000000",
        ])
        .stderr(Stdio::null())
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let lock = run.join(".lock");
    while !lock.exists() {
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    std::thread::sleep(std::time::Duration::from_millis(300));
    let second = train(&run, "msfm", &[]);
    assert_eq!(second.status.code(), Some(2));
    assert!(stderr(&second).contains("another msfm train"), "{}", stderr(&second));

    // Killed before its first checkpoint: the next start (and a resume) begins again.
    first.kill().unwrap();
    first.wait().unwrap();
    assert!(!run.join("checkpoints/last").exists());
    let out = train(&run, "msfm", &["--until-step", "20"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let out = resume(&run);
    assert!(out.status.success(), "{}", stderr(&out));
    let text = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    assert!(
        text.ends_with('\n')
            && text.lines().all(|l| serde_json::from_str::<serde_json::Value>(l).is_ok())
    );

    // A start that fails on its data leaves nothing behind.
    let failed = dir.path().join("failed");
    let out = msfm(&[
        "train",
        "--config",
        &config("pusht_fm.toml"),
        "--run-dir",
        &failed.display().to_string(),
        "--set",
        "data.root=\"/nonexistent\"",
    ]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("MSFM_DATA"), "{}", stderr(&out));
    assert!(!failed.exists(), "a failed start left {}", failed.display());
}

#[test]
fn readers_always_find_a_whole_checkpoint_while_training_saves() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    assert!(train(&run, "msfm", &["--until-step", "20"]).status.success());
    let run_s = run.display().to_string();
    // Checkpoints every 2 steps while a reader samples `last` over and over.
    let cfg_resume = ["train", "--resume", &run_s];
    std::fs::write(
        run.join("config.toml"),
        std::fs::read_to_string(run.join("config.toml"))
            .unwrap()
            .replace("val_every = 20", "val_every = 2")
            .replace("steps = 60", "steps = 2000"),
    )
    .unwrap();
    let mut trainer = Command::new(env!("CARGO_BIN_EXE_msfm"))
        .args(cfg_resume)
        .stderr(Stdio::null())
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let mut reads = 0;
    while trainer.try_wait().unwrap().is_none() {
        let out = msfm(&["sample", "--run", &run_s, "--checkpoint", "last", "--n", "3"]);
        assert!(out.status.success(), "read {reads} during the swaps: {}", stderr(&out));
        reads += 1;
    }
    assert!(reads >= 3, "only {reads} reads overlapped the training");
    let versions = std::fs::read_dir(run.join("checkpoints"))
        .unwrap()
        .filter(|e| e.as_ref().unwrap().file_name().to_string_lossy().starts_with("last."))
        .count();
    assert_eq!(versions, 2, "the current version and the one before");
}

#[test]
fn damaged_data_and_closed_or_full_streams_end_with_a_clear_exit() {
    let dir = tempfile::tempdir().unwrap();
    let fixture = msfm_testkit::shared_data().join("robomimic/square_ph_sim_fixture.hdf5");
    let damaged = dir.path().join("damaged.hdf5");
    let mut bytes = std::fs::read(&fixture).unwrap();
    bytes.truncate(bytes.len() / 2);
    std::fs::write(&damaged, bytes).unwrap();
    let out = msfm(&[
        "inspect",
        "--config",
        &config("square_msfm.toml"),
        "--set",
        &format!("data.path=\"{}\"", damaged.display()),
    ]);
    assert_eq!(out.status.code(), Some(2));
    assert!(
        stderr(&out).contains("damaged.hdf5") && !stderr(&out).contains("panicked"),
        "{}",
        stderr(&out)
    );

    // A reader that stops early: quiet, exit 0. A full disk: exit 2, said on stderr.
    let mut child = Command::new(env!("CARGO_BIN_EXE_msfm"))
        .args(["inspect", "--config", &config("ellipse_msfm.toml")])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let mut err = String::new();
    child.stderr.take().unwrap().read_to_string(&mut err).unwrap();
    assert!(child.wait().unwrap().success() && err.is_empty(), "{err}");
    let full = std::fs::OpenOptions::new().write(true).open("/dev/full").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_msfm"))
        .args(["inspect", "--config", &config("ellipse_msfm.toml")])
        .stdout(full)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("No space left"), "{}", stderr(&out));

    // Counts of zero are refused by name.
    for args in [
        vec!["bench", "sim", "--reps", "0"],
        vec!["train", "--config", &config("ellipse_msfm.toml"), "--until-step", "0"],
        vec!["--threads", "0", "inspect", "--config", &config("ellipse_msfm.toml")],
    ] {
        let out = msfm(&args);
        assert_eq!(out.status.code(), Some(2), "{args:?}");
        assert!(stderr(&out).contains("at least 1"), "{args:?}: {}", stderr(&out));
    }
}

/// SIGKILLs at seeded random moments (with a checkpoint every 3 steps most land inside a save),
/// each followed by `--resume` (or a fresh start when the kill came before the first
/// checkpoint), until the run finishes: its log and final metrics equal an uninterrupted run's.
#[test]
fn killed_at_random_moments_and_resumed_a_run_ends_as_if_never_stopped() {
    let dir = tempfile::tempdir().unwrap();
    // Long enough for about a dozen kills of 150–900 ms on a quiet machine (14 measured; 300
    // steps once gave only two).
    let overrides =
        ["--set", "train.steps=2400", "--set", "train.val_every=3", "--set", "sample.count=50"];
    let reference = dir.path().join("reference");
    assert!(train(&reference, "msfm", &overrides).status.success());

    let run = dir.path().join("killed");
    let run_s = run.display().to_string();
    let cfg = config("ellipse_msfm.toml");
    let mut fresh: Vec<&str> = vec!["train", "--config", &cfg, "--run-dir", &run_s];
    fresh.extend(overrides);
    let mut delay = 0x2545_f491_u64;
    let mut kills = 0;
    loop {
        let args: Vec<&str> = if run.join("checkpoints/last").exists() {
            vec!["train", "--resume", &run_s]
        } else {
            fresh.clone()
        };
        let mut child = Command::new(env!("CARGO_BIN_EXE_msfm"))
            .args(&args)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        // A xorshift draw of 150–900 ms.
        delay ^= delay << 13;
        delay ^= delay >> 7;
        delay ^= delay << 17;
        std::thread::sleep(std::time::Duration::from_millis(150 + delay % 750));
        if child.try_wait().unwrap().is_some_and(|s| s.success()) {
            break;
        }
        child.kill().unwrap();
        if child.wait().unwrap().success() {
            break;
        }
        kills += 1;
        assert!(kills < 200, "the run never finished");
    }
    assert!(kills >= 3, "only {kills} kills");
    let log = |r: &Path| std::fs::read_to_string(r.join("metrics.jsonl")).unwrap();
    assert_eq!(log(&run), log(&reference), "after {kills} kills");
    let mut metrics = [&run, &reference].map(|r| crate::common::json(&r.join("metrics.json")));
    for m in &mut metrics {
        m.as_object_mut().unwrap().remove("sampling_seconds");
    }
    assert_eq!(metrics[0], metrics[1]);
}

#[test]
fn hostile_flags_and_absurd_sizes_are_refused_naming_themselves() {
    let dir = tempfile::tempdir().unwrap();
    let ellipse = config("ellipse_msfm.toml");
    let square = config("square_msfm.toml");
    let run = dir.path().join("run");
    let run_s = run.display().to_string();
    for (cfg, set, key) in [
        (&ellipse, "model.hidden=[4611686018427387904]", "model.hidden"),
        (&square, "model.widths=[32, 60, 1000000]", "model.widths"),
        (&square, "model.time_dim=1000000", "model.time_dim"),
        (&square, "data.horizon=4611686018427387904", "data.horizon"),
        (&square, "sample.steps=100000000", "sample.steps"),
        (&square, "train.score_draws=100000", "train.score_draws"),
    ] {
        let out = msfm(&["train", "--config", cfg, "--run-dir", &run_s, "--set", set]);
        assert_eq!(out.status.code(), Some(2), "{set}: {}", stderr(&out));
        let err = stderr(&out);
        assert!(
            err.contains(key) && !err.contains("train.batch_size") && !err.contains("panicked"),
            "{set}: {err}"
        );
        assert!(!run.exists(), "{set} left {} behind", run.display());
    }
    let threads = msfm(&["--threads", "100000", "inspect", "--config", &ellipse]);
    assert_eq!(threads.status.code(), Some(2));
    assert!(
        stderr(&threads).contains("--threads") && stderr(&threads).contains("per core"),
        "{}",
        stderr(&threads)
    );
    let steps = msfm(&["sample", "--run", &run_s, "--steps", "100000000"]);
    assert_eq!(steps.status.code(), Some(2));
    assert!(
        stderr(&steps).contains("--steps") && stderr(&steps).contains("at most"),
        "{}",
        stderr(&steps)
    );
    // An empty token would serve without authentication: refused, from the flag or the environment.
    let bundle = dir.path().join("no-bundle").display().to_string();
    let empty = msfm(&["serve", "--bundle", &bundle, "--token", ""]);
    assert!(!empty.status.success() && stderr(&empty).contains("--token ''"), "{}", stderr(&empty));
    let empty = Command::new(env!("CARGO_BIN_EXE_msfm"))
        .args(["serve", "--bundle", &bundle])
        .env("MSFM_TOKEN", "")
        .output()
        .unwrap();
    assert!(
        !empty.status.success() && stderr(&empty).contains("MSFM_TOKEN is set but empty"),
        "{}",
        stderr(&empty)
    );
}
