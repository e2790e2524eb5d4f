//! Repository automation: `cargo xtask ci` (exactly what CI runs), `cargo xtask ellipse` and
//! `cargo xtask pusht` (an experiment end to end: MSFM, the FM baseline, and their figures;
//! for Push-T also the disturbed closed-loop evaluation of both in the native simulator).

use std::process::{Command, ExitCode};

fn run(program: &str, args: &[&str]) -> Result<(), String> {
    eprintln!("+ {program} {}", args.join(" "));
    let status = Command::new(program).args(args).status().map_err(|e| format!("{program}: {e}"))?;
    if status.success() { Ok(()) } else { Err(format!("{program} {} failed with {status}", args.join(" "))) }
}

fn msfm(args: &[&str]) -> Result<(), String> {
    let mut full = vec!["run", "--release", "--quiet", "-p", "msfm", "--"];
    full.extend(args);
    run("cargo", &full)
}

/// Trains and reports `configs/<experiment>_{msfm,fm}.toml` into `runs/`.
fn experiment(name: &str) -> Result<(), String> {
    for method in ["msfm", "fm"] {
        let config = format!("configs/{name}_{method}.toml");
        let run_dir = format!("runs/{name}_{method}");
        msfm(&["train", "--config", &config, "--run-dir", &run_dir])?;
        msfm(&["report", "--run", &run_dir])?;
    }
    if name == "pusht" {
        for method in ["fm", "msfm"] {
            msfm(&["eval", "pusht", "--run", &format!("runs/pusht_{method}"), "--disturb"])?;
        }
        msfm(&["report", "--run", "runs/pusht_msfm", "--baseline", "runs/pusht_fm"])?;
    }
    Ok(())
}

fn main() -> ExitCode {
    let task = std::env::args().nth(1).unwrap_or_default();
    let result = match task.as_str() {
        "ci" => run("bash", &[".ci/run"]),
        "ellipse" | "pusht" => experiment(&task),
        _ => Err(format!("unknown task {task:?}; tasks: ci, ellipse, pusht")),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("xtask: {e}");
            ExitCode::from(2)
        }
    }
}
