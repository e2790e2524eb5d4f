//! Repository automation: `cargo xtask test` (the test command: the pinned client venvs, then
//! the workspace tests on flex and on ndarray), `cargo xtask ci` (exactly what CI runs: the
//! lint gates, then `cargo xtask test`), `cargo xtask ellipse` and
//! `cargo xtask pusht` (an experiment end to end: MSFM, the FM baseline, and their figures;
//! for Push-T also the disturbed closed-loop evaluation of both in the native simulator), and
//! `cargo xtask square` (the paper's protocol of both methods on the scripted set, a study each,
//! evaluated in robosuite along training), and `cargo xtask unchanged <BASELINE_BIN>` (a
//! refactor's proof: fixed short runs by both binaries give the same results, and what the
//! baseline wrote still loads). Training steps resume a run that is already there.

use std::process::{Command, ExitCode};

use msfm_run::RunDir;

mod unchanged;

const MSFM: &str = "target/release/msfm";

fn run(program: &str, args: &[&str]) -> Result<(), String> {
    eprintln!("+ {program} {}", args.join(" "));
    let status =
        Command::new(program).args(args).status().map_err(|e| format!("{program}: {e}"))?;
    if status.success() {
        Ok(())
    } else {
        Err(format!("{program} {} failed with {status}", args.join(" ")))
    }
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
    if RunDir::new(run_dir).is_started() {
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

fn experiment(name: &str) -> Result<(), String> {
    build()?;
    match name {
        "pusht" => {
            train_both("pusht", "")?;
            for method in ["fm", "msfm"] {
                msfm(&[
                    "eval",
                    "pusht",
                    "--run",
                    &format!("runs/pusht_{method}"),
                    "--disturb",
                    "--force",
                ])?;
            }
            msfm(&["report", "--run", "runs/pusht_msfm", "--baseline", "runs/pusht_fm"])
        }
        "square" => {
            // The paper's protocol on the scripted set, one study per method: the curve every
            // 5,000 updates and the score-selected checkpoint in robosuite; rerun to resume.
            // `MSFM_STUDIES` puts the studies outside the checkout (a run of hours).
            run("bash", &["clients/setup.sh", "robosuite"])?;
            let root = std::env::var("MSFM_STUDIES").unwrap_or_else(|_| "runs".into());
            for method in ["msfm", "fm"] {
                let (config, dir) = (
                    format!("configs/square_{method}_scripted.toml"),
                    format!("{root}/study-square_{method}_scripted"),
                );
                msfm(&[
                    "study",
                    "--config",
                    &config,
                    "--seeds",
                    "0",
                    "--dir",
                    &dir,
                    "--closed-loop",
                    "robosuite",
                    "--checkpoints",
                    "best",
                    "--curve-every",
                    "5000",
                ])?;
            }
            msfm(&[
                "report",
                "--study",
                &format!("{root}/study-square_msfm_scripted"),
                "--baseline",
                &format!("{root}/study-square_fm_scripted"),
            ])
        }
        _ => train_both(name, ""),
    }
}

/// Crates that never meet a burn backend: the ndarray pass leaves them out, since running them
/// again would repeat the flex pass exactly.
const BACKEND_FREE: [&str; 8] = [
    "msfm-data",
    "msfm-eval",
    "msfm-geometry",
    "msfm-plot",
    "msfm-run",
    "msfm-sim",
    "msfm-testkit",
    "xtask",
];

/// End-to-end tests whose subject is the run directory under processes that die or race
/// (atomic saves, SIGKILL and resume), not the numbers. The ndarray pass skips them: their
/// backend-dependent half, an exact resume, is `cli::resume_continues_exactly_where_it_stopped`,
/// which it runs. Together they are a quarter of the end-to-end target's summed test time.
const BACKEND_FREE_TESTS: [&str; 2] = [
    "reliability::killed_at_random_moments_and_resumed_a_run_ends_as_if_never_stopped",
    "reliability::readers_always_find_a_whole_checkpoint_while_training_saves",
];

/// The test command: the serve and Square tests drive the Python clients, so their pinned venvs
/// are made first (kept when up to date); then the workspace tests on each backend asked for
/// (`flex`, `ndarray`; both when none is named).
fn test(backends: &[String]) -> Result<(), String> {
    let backends: Vec<&str> = if backends.is_empty() {
        vec!["flex", "ndarray"]
    } else {
        backends.iter().map(String::as_str).collect()
    };
    if let Some(unknown) = backends.iter().find(|b| !matches!(**b, "flex" | "ndarray")) {
        return Err(format!(
            "unknown backend {unknown:?} for `cargo xtask test`; backends: flex, ndarray"
        ));
    }
    run("bash", &["clients/setup.sh"])?;
    // The end-to-end tests wait on the processes they start (the binary, the Python clients)
    // for about a third of their time: one test more than the CPU has cores fills those waits
    // (the ndarray pass of the end-to-end target on two cores: 113 s with two, 93 s with three).
    let test_threads = std::env::var("RUST_TEST_THREADS").unwrap_or_else(|_| {
        (std::thread::available_parallelism().map_or(1, usize::from) + 1).to_string()
    });
    for backend in backends {
        // The `ci` profile (Cargo.toml): dependencies as in release, the workspace at opt-level 1.
        let mut args = vec!["test", "--profile", "ci", "--workspace"];
        if backend == "ndarray" {
            args.extend(BACKEND_FREE.iter().flat_map(|name| ["--exclude", name]));
            args.push("--");
            args.extend(BACKEND_FREE_TESTS.iter().flat_map(|name| ["--skip", name]));
        }
        eprintln!("+ MSFM_DEVICE={backend}");
        let status = Command::new("cargo")
            .args(&args)
            .env("MSFM_DEVICE", backend)
            .env("RUST_TEST_THREADS", &test_threads)
            .status()
            .map_err(|e| format!("cargo: {e}"))?;
        if !status.success() {
            return Err(format!(
                "MSFM_DEVICE={backend} cargo {} failed with {status}",
                args.join(" ")
            ));
        }
    }
    Ok(())
}

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let task = args.first().cloned().unwrap_or_default();
    let result = match task.as_str() {
        "test" => test(&args[1..]),
        "ci" => run("bash", &[".ci/run"]),
        "ellipse" | "pusht" | "square" => experiment(&task),
        "unchanged" => unchanged::unchanged(&args[1..]),
        _ => Err(format!(
            "unknown task {task:?}; tasks: test, ci, ellipse, pusht, square, unchanged"
        )),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("xtask: {e}");
            ExitCode::from(2)
        }
    }
}
