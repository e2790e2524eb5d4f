//! Repository automation: `cargo xtask ci` (exactly what CI runs), `cargo xtask ellipse` and
//! `cargo xtask pusht` (an experiment end to end: MSFM, the FM baseline, and their figures;
//! for Push-T also the disturbed closed-loop evaluation of both in the native simulator), and
//! `cargo xtask square` (the CPU protocol of both methods, each evaluated in robosuite through
//! `msfm serve`). Training steps resume a run that is already there.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, ExitCode, Stdio};

const MSFM: &str = "target/release/msfm";

fn run(program: &str, args: &[&str]) -> Result<(), String> {
    eprintln!("+ {program} {}", args.join(" "));
    let status = Command::new(program).args(args).status().map_err(|e| format!("{program}: {e}"))?;
    if status.success() { Ok(()) } else { Err(format!("{program} {} failed with {status}", args.join(" "))) }
}

/// Builds the whole workspace once (a build of `-p msfm` alone would unify Burn's features
/// differently and rebuild it), so every later step runs the same binary.
fn build() -> Result<(), String> {
    run("cargo", &["build", "--release", "--quiet", "--workspace"])
}

fn msfm(args: &[&str]) -> Result<(), String> {
    run(MSFM, args)
}

/// Trains `config` into `run_dir`, or resumes the run already there.
fn train(config: &str, run_dir: &str) -> Result<(), String> {
    if Path::new(run_dir).join("config.toml").exists() {
        msfm(&["train", "--resume", run_dir])
    } else {
        msfm(&["train", "--config", config, "--run-dir", run_dir])
    }
}

/// Trains and reports `configs/<experiment>_{msfm,fm}<suffix>.toml` into `runs/`.
fn train_both(name: &str, suffix: &str) -> Result<(), String> {
    for method in ["msfm", "fm"] {
        let run_dir = format!("runs/{name}_{method}{suffix}");
        train(&format!("configs/{name}_{method}{suffix}.toml"), &run_dir)?;
        msfm(&["report", "--run", &run_dir])?;
    }
    Ok(())
}

/// Serves `run_dir`'s best checkpoint on a free loopback port while `client` runs against it.
fn with_server(run_dir: &str, client: impl FnOnce(&str) -> Result<(), String>) -> Result<(), String> {
    eprintln!("+ {MSFM} serve --run {run_dir} --addr 127.0.0.1:0");
    let mut server = Command::new(MSFM)
        .args(["serve", "--run", run_dir, "--addr", "127.0.0.1:0"])
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| format!("{MSFM} serve: {e}"))?;
    let mut lines = BufReader::new(server.stderr.take().ok_or("msfm serve: no stderr")?).lines();
    let url = lines.by_ref().map_while(Result::ok).find_map(|l| {
        let addr = l.split("http://").nth(1)?.split_whitespace().next()?.to_string();
        Some(format!("http://{addr}"))
    });
    // Keep draining the request log so the server never blocks on a full pipe.
    let drain = std::thread::spawn(move || lines.map_while(Result::ok).count());
    let result = match url {
        Some(url) => client(&url),
        None => Err(format!("msfm serve --run {run_dir} printed no address")),
    };
    let _ = server.kill();
    let _ = server.wait();
    let _ = drain.join();
    result
}

fn experiment(name: &str) -> Result<(), String> {
    build()?;
    match name {
        "pusht" => {
            train_both("pusht", "")?;
            for method in ["fm", "msfm"] {
                msfm(&["eval", "pusht", "--run", &format!("runs/pusht_{method}"), "--disturb", "--force"])?;
            }
            msfm(&["report", "--run", "runs/pusht_msfm", "--baseline", "runs/pusht_fm"])
        }
        "square" => {
            run("bash", &["clients/setup.sh", "robosuite"])?;
            train_both("square", "_cpu")?;
            for method in ["fm", "msfm"] {
                let run_dir = format!("runs/square_{method}_cpu");
                with_server(&run_dir, |url| {
                    run("clients/.venv/robosuite/bin/python", &["clients/robosuite_square.py", "--url", url, "--run", &run_dir])
                })?;
            }
            msfm(&["report", "--run", "runs/square_msfm_cpu", "--baseline", "runs/square_fm_cpu"])
        }
        _ => train_both(name, ""),
    }
}

fn main() -> ExitCode {
    let task = std::env::args().nth(1).unwrap_or_default();
    let result = match task.as_str() {
        "ci" => run("bash", &[".ci/run"]),
        "ellipse" | "pusht" | "square" => experiment(&task),
        _ => Err(format!("unknown task {task:?}; tasks: ci, ellipse, pusht, square")),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("xtask: {e}");
            ExitCode::from(2)
        }
    }
}
