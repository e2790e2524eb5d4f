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
    run_with(&|batch, seeds| plan_batch(&policy, &solver, batch, seeds), width, jobs, max_rows);
}

/// [`run`] with `plan` as the planner, for actions of `width` values.
fn run_with(plan: &PlanFn<'_>, width: usize, jobs: mpsc::Receiver<Job>, max_rows: usize) {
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
        let seeds: Vec<u64> = batch
            .iter()
            .flat_map(|j| &j.rows)
            .map(|r| r.seed.unwrap_or_else(rand::random))
            .collect();
        let start = Instant::now();
        match plan_guarded(plan, &batch, &seeds) {
            Ok(decoded) => reply(batch, decoded, &seeds, width, start, rows),
            // One bad request fails alone: each job of the batch is planned again by itself,
            // so only the one that cannot be planned hears the error.
            Err(_) if batch.len() > 1 => {
                let mut offset = 0;
                for job in batch {
                    let mine = &seeds[offset..offset + job.rows.len()];
                    offset += job.rows.len();
                    let job = vec![job];
                    match plan_guarded(plan, &job, mine) {
                        Ok(decoded) => reply(job, decoded, mine, width, start, rows),
                        Err(message) => fail(job, &message),
                    }
                }
            }
            Err(message) => fail(batch, &message),
        }
    }
}

/// Plans a batch's rows from their seeds.
type PlanFn<'a> = dyn Fn(&[Job], &[u64]) -> Result<Decoded, String> + 'a;

/// `plan`, with a failure inside the network (or a panic in a backend) reported as an error of
/// this batch rather than taking the server down.
fn plan_guarded(plan: &PlanFn<'_>, batch: &[Job], seeds: &[u64]) -> Result<Decoded, String> {
    std::panic::catch_unwind(AssertUnwindSafe(|| plan(batch, seeds)))
        .unwrap_or_else(|_| Err("the planner panicked on this request".into()))
}

/// Sends each job its share of `decoded`, in job order.
fn reply(
    batch: Vec<Job>,
    (decoded, off_manifold): Decoded,
    seeds: &[u64],
    width: usize,
    start: Instant,
    rows: usize,
) {
    let planning_seconds = start.elapsed().as_secs_f64();
    let mut plans = decoded.into_iter().zip(off_manifold).zip(seeds).map(|((plan, off), &seed)| {
        Plan { actions: plan.chunks(width).map(<[f64]>::to_vec).collect(), off_manifold: off, seed }
    });
    for job in batch {
        let mine: Vec<Plan> = plans.by_ref().take(job.rows.len()).collect();
        // A client that hung up no longer wants its plans.
        let _ = job.reply.send(Ok(Planned { plans: mine, planning_seconds, batch: rows }));
    }
}

fn fail(batch: Vec<Job>, message: &str) {
    for job in batch {
        let _ = job.reply.send(Err(message.to_string()));
    }
}

type Decoded = (Vec<Vec<f64>>, Vec<f64>);

fn plan_batch(
    policy: &Deployed,
    solver: &Solver,
    batch: &[Job],
    seeds: &[u64],
) -> Result<Decoded, String> {
    let rows = batch.iter().flat_map(|j| &j.rows);
    let mut conditions = Vec::new();
    for row in rows {
        conditions.extend(policy.deployment.condition(&row.current, row.previous.as_deref()));
    }
    let x0: Vec<f64> = seeds.iter().flat_map(|&s| plan_sources(&policy.prior, s)).collect();
    policy.plan(&conditions, x0, solver).map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn job(first: f64, seed: u64) -> (Job, oneshot::Receiver<Result<Planned, String>>) {
        let (reply, answer) = oneshot::channel();
        (
            Job {
                rows: vec![Row { current: vec![first], previous: None, seed: Some(seed) }],
                reply,
            },
            answer,
        )
    }

    #[test]
    fn a_request_that_breaks_the_planner_fails_alone_and_its_batch_is_answered() {
        // Panics on a row whose value is 13, as the search once did on huge coordinates.
        let plan = |batch: &[Job], seeds: &[u64]| -> Result<Decoded, String> {
            let rows: Vec<&Row> = batch.iter().flat_map(|j| &j.rows).collect();
            assert!(rows.iter().all(|r| r.current[0] != 13.0), "bad row");
            Ok((
                rows.iter().map(|r| vec![r.current[0], 2.0 * r.current[0]]).collect(),
                seeds.iter().map(|&s| s as f64).collect(),
            ))
        };
        let (send, queue) = mpsc::channel();
        let mut answers = Vec::new();
        // Queued before the planner starts, so that the five share one batch.
        for (i, first) in [1.0, 2.0, 13.0, 4.0, 5.0].into_iter().enumerate() {
            let (job, answer) = job(first, i as u64);
            send.send(job).unwrap();
            answers.push((first, i as u64, answer));
        }
        drop(send);
        run_with(&plan, 1, queue, 16);
        for (first, seed, answer) in answers {
            match answer.blocking_recv().unwrap() {
                Ok(planned) if first != 13.0 => {
                    assert_eq!(
                        planned.plans,
                        vec![Plan {
                            actions: vec![vec![first], vec![2.0 * first]],
                            off_manifold: seed as f64,
                            seed
                        }]
                    );
                    assert_eq!(planned.batch, 5);
                }
                Err(message) if first == 13.0 => assert!(message.contains("panicked"), "{message}"),
                other => panic!("row {first}: {other:?}"),
            }
        }
    }
}
