//! `msfm serve` and `msfm bench serve`: load a bundle, run the server on a tokio runtime.

use std::path::Path;

use anyhow::{Context, Result, bail};
use burn::tensor::Device;
use msfm_serve::{ServeOptions, Server, load, probe_body, shutdown_signal};
use msfm_train::Deployed;

fn runtime() -> Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_multi_thread().enable_all().build()?)
}

/// Serves the bundle in `dir` until SIGINT or SIGTERM.
pub fn run(dir: &Path, options: &ServeOptions, device: &Device) -> Result<()> {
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

/// Serves the bundle in `dir` on a free loopback port and loads it with `body` (or a probe):
/// one client alone (the baseline), then `clients` concurrent ones, `requests` each run; prints
/// JSON.
pub fn bench(
    dir: &Path,
    clients: usize,
    requests: usize,
    body: Option<&Path>,
    device: &Device,
) -> Result<serde_json::Value> {
    if clients == 0 || requests == 0 {
        bail!("--clients and --requests must be at least 1");
    }
    let policy = Deployed::open(dir, device)?;
    let solver = policy.default_solver()?;
    let body = match body {
        Some(path) => std::fs::read(path).with_context(|| format!("--body {}", path.display()))?,
        None => probe_body(&policy.deployment.observation()),
    };
    let options = ServeOptions { addr: ([127, 0, 0, 1], 0).into(), ..Default::default() };
    runtime()?.block_on(async {
        let server = Server::bind(policy, solver, &dir.display().to_string(), &options).await?;
        let addr = server.local_addr()?;
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let serving = tokio::spawn(server.run(async {
            let _ = stopped.await;
        }));
        let alone = load(addr, 1, requests, body.clone(), None).await;
        let together = load(addr, clients, requests, body.clone(), None).await;
        let _ = stop.send(());
        let _ = serving.await;
        let report = serde_json::json!({
            "policy": dir.display().to_string(),
            "body": String::from_utf8_lossy(&body),
            "one_client": alone,
            "concurrent": together,
            "throughput_ratio": together.requests_per_second / alone.requests_per_second,
            "failed_requests": alone.errors + together.errors,
        });
        Ok(report)
    })
}
