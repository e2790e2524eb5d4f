//! What the end-to-end tests share: running `msfm` from the workspace root and reading what it
//! leaves on disk.

use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::ops::{Deref, DerefMut};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStderr, Command, Output, Stdio};

use serde_json::Value;

/// Runs the binary with `args` in the workspace root.
pub fn msfm(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_msfm"))
        .args(args)
        .current_dir(workspace())
        .output()
        .expect("the msfm binary runs")
}

pub use msfm_testkit::workspace;

/// `configs/<name>` as an argument.
pub fn config(name: &str) -> String {
    msfm_testkit::config(name).display().to_string()
}

/// A JSON file.
pub fn json(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// What the command wrote to stderr.
pub fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// The records of `split` in a run's `metrics.jsonl`.
pub fn records(run: &Path, split: &str) -> Vec<Value> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<Value>(l).unwrap())
        .filter(|r| r["split"] == split)
        .collect()
}

/// Trains `configs/<name>` into `run` with `overrides` (`key=value` each) and returns its
/// `metrics.json`.
pub fn train(run: &Path, name: &str, overrides: &[&str]) -> Value {
    let config = config(name);
    let run_s = run.display().to_string();
    let sets = msfm_testkit::sets(overrides);
    let mut args = vec!["train", "--config", &config, "--run-dir", &run_s];
    args.extend(sets.iter().map(String::as_str));
    let out = msfm(&args);
    assert!(out.status.success(), "{}", stderr(&out));
    json(&run.join("metrics.json"))
}

/// `msfm serve` in `cwd`, and the address it printed.
pub fn serve(cwd: &Path, args: &[&str]) -> (Server, SocketAddr, BufReader<ChildStderr>) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_msfm"))
        .arg("serve")
        .args(args)
        .current_dir(cwd)
        .stderr(Stdio::piped())
        .spawn()
        .expect("msfm serve starts");
    let mut lines = BufReader::new(child.stderr.take().unwrap());
    let mut line = String::new();
    while lines.read_line(&mut line).unwrap() > 0 {
        if let Some(addr) = line.split("http://").nth(1) {
            let addr = addr.split_whitespace().next().unwrap().parse().unwrap();
            return (Server(child), addr, lines);
        }
        line.clear();
    }
    let _ = child.kill();
    let status = child.wait();
    panic!("msfm serve printed no address ({status:?})");
}

/// A running `msfm serve` that is killed when dropped, so a test that fails while the server
/// runs leaves no server behind holding the test harness's pipes.
pub struct Server(Child);

impl Deref for Server {
    type Target = Child;
    fn deref(&self) -> &Child {
        &self.0
    }
}

impl DerefMut for Server {
    fn deref_mut(&mut self) -> &mut Child {
        &mut self.0
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        if matches!(self.0.try_wait(), Ok(None)) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
}

/// The interpreter of client venv `name`, made by `clients/setup.sh` (under
/// `$MSFM_CLIENT_VENVS`, default `clients/.venv`).
pub fn client_python(name: &str) -> PathBuf {
    let venvs = std::env::var_os("MSFM_CLIENT_VENVS")
        .map(PathBuf::from)
        .unwrap_or_else(|| workspace().join("clients/.venv"));
    let python = venvs.join(name).join("bin/python");
    assert!(
        python.exists(),
        "{}: run clients/setup.sh {name} (or set MSFM_CLIENT_VENVS)",
        python.display()
    );
    python
}

/// Runs `msfm bench methods` with `args` (besides `--reps`, `--steps`, `--samples`, `--json`)
/// and checks that its report is what was asked for and agrees with itself: every round
/// timed for both methods, and each ratio the quotient of its round's figures. Returns it.
pub fn bench_methods(dir: &Path, args: &[&str], rounds: usize, plans: usize) -> Value {
    let path = dir.join("methods.json");
    let (rounds_s, plans_s, path_s) =
        (rounds.to_string(), plans.to_string(), path.display().to_string());
    let mut all = vec![
        "bench",
        "methods",
        "--reps",
        &rounds_s,
        "--steps",
        "2",
        "--samples",
        &plans_s,
        "--json",
        &path_s,
    ];
    all.extend(args);
    let out = msfm(&all);
    assert!(out.status.success(), "{}", stderr(&out));
    let report = json(&path);
    assert_eq!(
        report,
        serde_json::from_slice::<Value>(&out.stdout).unwrap(),
        "the printed report is the written one"
    );
    let planning = &report["planning"];
    assert_eq!(planning["plans_per_round"].as_u64(), Some(plans as u64));
    let figures = ["batch_1", "batch_10", "batch_50"].map(|b| &planning[b]);
    for figure in figures.into_iter().chain([&report["training"]["per_update"]]) {
        let rows = |key: &str| {
            figure["rounds"][key]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect::<Vec<_>>()
        };
        let (fm, msfm, ratios) = (rows("fm_ms"), rows("msfm_ms"), rows("msfm_over_fm"));
        assert_eq!((fm.len(), msfm.len(), ratios.len()), (rounds, rounds, rounds), "{figure}");
        for k in 0..rounds {
            assert!(fm[k] > 0.0 && msfm[k] > 0.0, "{figure}");
            assert!((ratios[k] - msfm[k] / fm[k]).abs() < 1e-9 * ratios[k], "{figure}");
        }
        let ratio = figure["msfm_over_fm"].as_f64().unwrap();
        assert!(
            ratios.iter().any(|r| *r <= ratio) && ratios.iter().any(|r| *r >= ratio),
            "the median lies among the rounds: {figure}"
        );
    }
    report
}
