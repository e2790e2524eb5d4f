//! `msfm serve`: a bundle or a run's checkpoint served over HTTP on a tokio runtime.

use std::path::Path;

use anyhow::{Result, bail};
use burn::tensor::Device;
use msfm_serve::{ServeOptions, Server, shutdown_signal};
use msfm_train::{Deployed, Which, existing_dir};

use crate::cli::ServeArgs;
use crate::device;

pub(crate) fn run(args: ServeArgs) -> Result<()> {
    let dir = match (args.bundle, args.run) {
        (Some(bundle), _) => bundle,
        (None, Some(run)) => existing_dir(&run, Which::from(args.checkpoint)),
        (None, None) => bail!("give --run <RUN_DIR> or --bundle <DIR>"),
    };
    let (token, given) = match args.token {
        Some(token) => (Some(token), "--token ''"),
        None => (std::env::var("MSFM_TOKEN").ok(), "MSFM_TOKEN is set but empty"),
    };
    if token.as_deref() == Some("") {
        bail!(
            "{given}: an empty token would turn authentication off; leave it out to serve without one"
        );
    }
    let options =
        ServeOptions { addr: args.addr, token, max_batch: args.max_batch, ..Default::default() };
    serve(&dir, &options, &device(args.device)?)
}

/// The runtime the server and its load generator run on.
pub(crate) fn runtime() -> Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_multi_thread().enable_all().build()?)
}

/// Serves the bundle in `dir` until SIGINT or SIGTERM.
fn serve(dir: &Path, options: &ServeOptions, device: &Device) -> Result<()> {
    if options.max_batch == 0 {
        bail!("--max-batch 0: a batch needs at least one plan");
    }
    let policy = Deployed::open(dir, device)?;
    let solver = policy.default_solver()?;
    runtime()?.block_on(async {
        let server = Server::bind(policy, solver, &dir.display().to_string(), options).await?;
        let addr = server.local_addr()?;
        let auth = if options.token.is_some() { " (POST /act needs the bearer token)" } else { "" };
        say!("msfm serve: {} on http://{addr}{auth}", dir.display());
        server.run(shutdown_signal()).await?;
        say!("msfm serve: stopped");
        Ok(())
    })
}
