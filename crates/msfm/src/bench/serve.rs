//! `msfm bench serve`: `msfm serve` under concurrent loopback clients.

use std::path::Path;

use anyhow::{Context, Result, bail};
use burn::tensor::Device;
use msfm_serve::{ServeOptions, Server, load, probe_body};
use msfm_train::Deployed;

use crate::commands::serve::runtime;

/// Serves the bundle in `dir` on a free loopback port and loads it with `body` (or a probe):
/// one client alone (the baseline), then `clients` concurrent ones twice, `requests` each run;
/// prints JSON, with the process's resident memory after each stage: a server that keeps
/// something per request grows from the first concurrent round to the second.
pub(super) fn run(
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
        let loaded = resident();
        let alone = load(addr, 1, requests, body.clone(), None).await;
        let after_alone = resident();
        let together = load(addr, clients, requests, body.clone(), None).await;
        let after_first = resident();
        let again = load(addr, clients, requests, body.clone(), None).await;
        let after_second = resident();
        let _ = stop.send(());
        let _ = serving.await;
        let report = serde_json::json!({
            "policy": dir.display().to_string(),
            "body": String::from_utf8_lossy(&body),
            "one_client": alone,
            "concurrent": together,
            "concurrent_again": again,
            "throughput_ratio": together.requests_per_second / alone.requests_per_second,
            "failed_requests": alone.errors + together.errors + again.errors,
            "resident_bytes": {
                "loaded": loaded,
                "after_one_client": after_alone,
                "after_concurrent": after_first,
                "after_concurrent_again": after_second,
                "peak": msfm_train::memory::resident().map(|r| r.peak),
            },
        });
        Ok(report)
    })
}

/// The process's resident bytes now (`None` where the kernel does not say).
fn resident() -> Option<u64> {
    msfm_train::memory::resident().map(|r| r.now)
}
