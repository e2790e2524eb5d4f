//! Square in robosuite 1.4.1 from Rust: the policy served in process on a free loopback port
//! and `clients/robosuite_square.py` driving it, as `msfm study --closed-loop robosuite` runs it.
//! The client writes its files in `msfm eval`'s schema; this module only names and starts it.

use std::ops::Range;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use anyhow::{Context, Result, bail};
use msfm_run::RunDir;
use msfm_serve::{ServeOptions, Server};
use msfm_train::Deployed;

/// Reset seeds that no demonstration of the scripted set starts from (its `.meta.json`).
pub const PROTOCOL_SEEDS: Range<usize> = 1000..1050;
/// The paper's step limit per episode (Appendix H).
pub const PROTOCOL_STEPS: usize = 500;

/// The robosuite client: its script and the interpreter of its pinned venv.
#[derive(Clone, Debug)]
pub struct Client {
    pub python: PathBuf,
    pub script: PathBuf,
}

impl Client {
    /// The client in `clients/` (the checkout's `clients` folder), run by
    /// `$MSFM_CLIENT_VENVS/robosuite/bin/python`, default `<clients>/.venv/robosuite`.
    pub fn find(clients: &Path) -> Result<Self> {
        let venvs = std::env::var_os("MSFM_CLIENT_VENVS")
            .map(PathBuf::from)
            .unwrap_or_else(|| clients.join(".venv"));
        let client = Self {
            python: venvs.join("robosuite/bin/python"),
            script: clients.join("robosuite_square.py"),
        };
        if !client.script.is_file() {
            bail!(
                "--clients {}: no robosuite_square.py there (give the checkout's clients/ folder)",
                clients.display()
            );
        }
        if !client.python.is_file() {
            bail!(
                "{}: the robosuite venv is missing; run `bash clients/setup.sh robosuite` (or set MSFM_CLIENT_VENVS)",
                client.python.display()
            );
        }
        Ok(client)
    }
}

/// The client's name for an evaluation of `checkpoint`: `robosuite-square-<checkpoint>`, with
/// `-seeds<a>-<b>` and `-steps<n>` when it covers only part of the protocol.
pub fn result_name(checkpoint: &str, seeds: &Range<usize>, max_steps: usize) -> String {
    let mut name = format!("robosuite-square-{checkpoint}");
    if *seeds != PROTOCOL_SEEDS {
        name.push_str(&format!("-seeds{}-{}", seeds.start, seeds.end));
    }
    if max_steps != PROTOCOL_STEPS {
        name.push_str(&format!("-steps{max_steps}"));
    }
    name
}

/// One evaluation: where its files go and what it covers.
pub struct Evaluation<'a> {
    /// The directory whose `eval/` receives the files.
    pub output: &'a Path,
    /// The checkpoint's name in the file names.
    pub checkpoint: &'a str,
    pub seeds: Range<usize>,
    pub max_steps: usize,
    /// The dataset whose `env_args` build the env.
    pub hdf5: &'a Path,
}

/// Serves `policy` on a free loopback port, runs the client against it to the end, and stops
/// the server: the totals are in `<output>/eval/<result_name>.json`, which this returns.
pub fn evaluate(policy: Deployed, evaluation: &Evaluation, client: &Client) -> Result<PathBuf> {
    let solver = policy.default_solver()?;
    let options = ServeOptions { addr: ([127, 0, 0, 1], 0).into(), ..Default::default() };
    let label = evaluation.output.display().to_string();
    let mut command = Command::new(&client.python);
    command
        .arg(&client.script)
        .arg("--run")
        .arg(evaluation.output)
        .args(["--checkpoint", evaluation.checkpoint])
        .args(["--seeds", &format!("{}..{}", evaluation.seeds.start, evaluation.seeds.end)])
        .args(["--max-steps", &evaluation.max_steps.to_string()])
        .arg("--hdf5")
        .arg(evaluation.hdf5)
        // The totals land in the file; the client's progress lines go to our stderr.
        .stdout(Stdio::null());
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    let status = runtime.block_on(async {
        let server = Server::bind(policy, solver, &label, &options).await?;
        let addr = server.local_addr()?;
        command.args(["--url", &format!("http://{addr}")]);
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let serving = tokio::spawn(server.run(async {
            let _ = stopped.await;
        }));
        let status = tokio::task::spawn_blocking(move || command.status()).await;
        let _ = stop.send(());
        serving.await.context("the server task")??;
        anyhow::Ok(
            status
                .context("the client task")?
                .with_context(|| format!("starting {}", client.python.display()))?,
        )
    })?;
    if !status.success() {
        bail!(
            "{}: the robosuite client failed ({status}) for {}",
            client.script.display(),
            evaluation.output.display()
        );
    }
    let file = RunDir::new(evaluation.output).eval_file(&format!(
        "{}.json",
        result_name(evaluation.checkpoint, &evaluation.seeds, evaluation.max_steps)
    ));
    if !file.is_file() {
        bail!("{}: the robosuite client exited without writing it", file.display());
    }
    Ok(file)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_follow_the_clients_rule() {
        assert_eq!(result_name("best", &PROTOCOL_SEEDS, PROTOCOL_STEPS), "robosuite-square-best");
        assert_eq!(
            result_name("last", &(1000..1010), PROTOCOL_STEPS),
            "robosuite-square-last-seeds1000-1010"
        );
        assert_eq!(
            result_name("best_score", &PROTOCOL_SEEDS, 8),
            "robosuite-square-best_score-steps8"
        );
    }
}
