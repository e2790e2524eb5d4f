//! `msfm bench serve`: concurrent loopback clients against a running server, beside one client
//! alone as the baseline measured in the same process.

use std::net::SocketAddr;
use std::time::Instant;

use msfm_train::ObservationKey;
use serde::Serialize;
use serde_json::{Value, json};

use crate::client::send;

/// What one load run measured.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct LoadReport {
    /// Concurrent clients, each sending its requests one after the other.
    pub clients: usize,
    /// Requests sent in all.
    pub requests: usize,
    /// Wall time.
    pub seconds: f64,
    /// Requests answered per second.
    pub requests_per_second: f64,
    /// Median latency.
    pub p50_ms: f64,
    /// 99th-percentile latency.
    pub p99_ms: f64,
    /// Mean plans per planner batch, as the responses report it.
    pub mean_batch: f64,
    /// Largest batch.
    pub max_batch: usize,
    /// Requests that failed or were not answered with 200.
    pub errors: usize,
}

/// A valid single-observation `/act` body for `keys`: every key a unit vector of its width
/// (a unit quaternion where the key has four values), with a fixed seed.
pub fn probe_body(keys: &[ObservationKey]) -> Vec<u8> {
    let observation: serde_json::Map<String, Value> = keys
        .iter()
        .map(|k| (k.key.clone(), json!(vec![1.0 / (k.width as f64).sqrt(); k.width])))
        .collect();
    serde_json::to_vec(&json!({"observation": observation, "seed": 0})).unwrap_or_default()
}

/// Sends `requests` copies of `body` to `/act` at `addr` from `clients` concurrent clients.
pub async fn load(
    addr: SocketAddr,
    clients: usize,
    requests: usize,
    body: Vec<u8>,
    token: Option<String>,
) -> LoadReport {
    let clients = clients.clamp(1, requests.max(1));
    let start = Instant::now();
    let mut tasks = Vec::with_capacity(clients);
    for c in 0..clients {
        let (body, token) = (body.clone(), token.clone());
        let mine = requests / clients + usize::from(c < requests % clients);
        tasks.push(tokio::spawn(async move {
            let auth = token.map(|t| format!("Bearer {t}"));
            let headers: Vec<(&str, &str)> =
                auth.iter().map(|a| ("Authorization", a.as_str())).collect();
            let mut results = Vec::with_capacity(mine);
            for _ in 0..mine {
                let sent = Instant::now();
                let reply = send(addr, "POST", "/act", &headers, &body).await;
                let batch = match &reply {
                    Ok(r) if r.status == 200 => r.json()["batch"].as_u64().map(|b| b as usize),
                    _ => None,
                };
                results.push((sent.elapsed().as_secs_f64(), batch));
            }
            results
        }));
    }
    let mut latencies = Vec::with_capacity(requests);
    let mut batches = Vec::with_capacity(requests);
    let mut errors = 0;
    for task in tasks {
        match task.await {
            Ok(results) => {
                for (latency, batch) in results {
                    latencies.push(latency);
                    match batch {
                        Some(b) => batches.push(b),
                        None => errors += 1,
                    }
                }
            }
            Err(_) => errors += requests / clients,
        }
    }
    let seconds = start.elapsed().as_secs_f64();
    latencies.sort_by(f64::total_cmp);
    let quantile = |q: f64| {
        latencies
            .get(((latencies.len() as f64 - 1.0) * q).round() as usize)
            .map_or(f64::NAN, |s| 1e3 * s)
    };
    LoadReport {
        clients,
        requests,
        seconds,
        requests_per_second: (requests - errors) as f64 / seconds,
        p50_ms: quantile(0.5),
        p99_ms: quantile(0.99),
        mean_batch: batches.iter().sum::<usize>() as f64 / batches.len().max(1) as f64,
        max_batch: batches.iter().copied().max().unwrap_or(0),
        errors,
    }
}
