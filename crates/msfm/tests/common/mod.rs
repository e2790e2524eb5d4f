//! What every binary test shares: running `msfm` from the workspace root and reading what it
//! leaves on disk.

#![allow(dead_code)] // each test binary uses its own subset

use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStderr, Command, Output, Stdio};

use serde_json::Value;

/// Runs the binary with `args` in the workspace root.
pub fn msfm(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_msfm")).args(args).current_dir(workspace()).output().expect("the msfm binary runs")
}

/// The workspace root.
pub fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// `configs/<name>` as an argument.
pub fn config(name: &str) -> String {
    workspace().join("configs").join(name).display().to_string()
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

/// Trains `configs/<name>` into `run` with `overrides` and returns its `metrics.json`.
pub fn train(run: &Path, name: &str, overrides: &[&str]) -> Value {
    let config = config(name);
    let run_s = run.display().to_string();
    let mut args = vec!["train", "--config", &config, "--run-dir", &run_s];
    args.extend(overrides);
    let out = msfm(&args);
    assert!(out.status.success(), "{}", stderr(&out));
    json(&run.join("metrics.json"))
}

/// `msfm serve` in `cwd`, and the address it printed.
pub fn serve(cwd: &Path, args: &[&str]) -> (Child, SocketAddr, BufReader<ChildStderr>) {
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
            return (child, addr, lines);
        }
        line.clear();
    }
    let _ = child.kill();
    let status = child.wait();
    panic!("msfm serve printed no address ({status:?})");
}

/// The interpreter of client venv `name`, made by `clients/setup.sh` (under
/// `$MSFM_CLIENT_VENVS`, default `clients/.venv`).
pub fn client_python(name: &str) -> PathBuf {
    let venvs = std::env::var_os("MSFM_CLIENT_VENVS").map(PathBuf::from).unwrap_or_else(|| workspace().join("clients/.venv"));
    let python = venvs.join(name).join("bin/python");
    assert!(python.exists(), "{}: run clients/setup.sh {name} (or set MSFM_CLIENT_VENVS)", python.display());
    python
}
