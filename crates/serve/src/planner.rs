//! One thread owns the policy and plans every request that is waiting when it becomes free in a
//! single batch: concurrent clients share the network's forward passes, and a request never
//! waits for more than the batch in progress.

use std::panic::AssertUnwindSafe;
use std::sync::mpsc;
use std::time::Instant;

use msfm_eval::plan_sources;
use msfm_flow::Solver;
use msfm_train::Deployed;
use tokio::sync::oneshot;

use crate::request::Row;

/// One plan's result.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Plan {
    /// The decoded actions, first to execute first.
    pub actions: Vec<Vec<f64>>,
    /// The terminal off-manifold measure of the plan (off-proxy error, or the largest
    /// pre-projection rotation deviation).
    pub off_manifold: f64,
    /// The seed its sources were drawn from.
    pub seed: u64,
}

/// What the planner sends back for one request.
#[derive(Clone, Debug)]
pub struct Planned {
    /// One plan per row of the request.
    pub plans: Vec<Plan>,
    /// Wall time of the batch it was planned in.
    pub planning_seconds: f64,
    /// Plans in that batch (this request's and the others').
    pub batch: usize,
}

/// A request waiting for the planner.
pub struct Job {
    /// The plans asked for.
    pub rows: Vec<Row>,
    /// Where the result goes.
    pub reply: oneshot::Sender<Result<Planned, String>>,
}

/// Plans jobs from `jobs` until every sender is gone; takes at most `max_rows` plans per batch.
pub fn run(policy: Deployed, solver: Solver, jobs: mpsc::Receiver<Job>, max_rows: usize) {
    let width = policy.deployment.actions().width;
    while let Ok(first) = jobs.recv() {
        let mut rows = first.rows.len();
        let mut batch = vec![first];
        while rows < max_rows {
            match jobs.try_recv() {
                Ok(job) => {
                    rows += job.rows.len();
                    batch.push(job);
                }
                Err(_) => break,
            }
        }
        let seeds: Vec<u64> = batch.iter().flat_map(|j| &j.rows).map(|r| r.seed.unwrap_or_else(rand::random)).collect();
        let start = Instant::now();
        // A failure inside the network (or a panic in a backend) fails this batch, not the server.
        let outcome = std::panic::catch_unwind(AssertUnwindSafe(|| plan_batch(&policy, &solver, &batch, &seeds)))
            .unwrap_or_else(|_| Err("the planner panicked on this batch".into()));
        let planning_seconds = start.elapsed().as_secs_f64();
        match outcome {
            Ok((decoded, off_manifold)) => {
                let mut plans = decoded.into_iter().zip(off_manifold).zip(&seeds).map(|((plan, off), &seed)| Plan {
                    actions: plan.chunks(width).map(<[f64]>::to_vec).collect(),
                    off_manifold: off,
                    seed,
                });
                for job in batch {
                    let mine: Vec<Plan> = plans.by_ref().take(job.rows.len()).collect();
                    // A client that hung up no longer wants its plans.
                    let _ = job.reply.send(Ok(Planned { plans: mine, planning_seconds, batch: rows }));
                }
            }
            Err(message) => {
                for job in batch {
                    let _ = job.reply.send(Err(message.clone()));
                }
            }
        }
    }
}

type Decoded = (Vec<Vec<f64>>, Vec<f64>);

fn plan_batch(policy: &Deployed, solver: &Solver, batch: &[Job], seeds: &[u64]) -> Result<Decoded, String> {
    let rows = batch.iter().flat_map(|j| &j.rows);
    let mut conditions = Vec::new();
    for row in rows {
        conditions.extend(policy.deployment.condition(&row.current, row.previous.as_deref()));
    }
    let x0: Vec<f64> = seeds.iter().flat_map(|&s| plan_sources(&policy.prior, s)).collect();
    policy.plan(&conditions, x0, solver).map_err(|e| e.to_string())
}
