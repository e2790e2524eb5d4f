//! The receding-horizon loop: every step each running episode plans from fresh noise with the
//! policy's own sampler (all running episodes in one batch), executes the plan's first action
//! and replans; the protocol's disturbances move the object between actions.

use std::time::Instant;

use msfm_flow::Solver;
use msfm_train::{Deployed, Prior, Summary};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::environment::{Environment, Reset};
use crate::error::EvalError;

/// One episode of a protocol.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeSpec {
    /// The protocol's seed (it also seeds the planner's noise).
    pub seed: u64,
    /// The initial state.
    pub init: Vec<f64>,
    /// `(step, delta)`: after `step` actions and before the next, move the object by `delta`.
    pub disturbances: Vec<(usize, Vec<f64>)>,
}

/// A disturbance as it happened: after `step` actions the object was put at `block_xy`.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Moved {
    /// Actions executed before it.
    pub step: usize,
    /// Where the object ended up.
    pub block_xy: Vec<f64>,
}

/// One line of `eval/<protocol>.jsonl`: the episode's result and everything needed to
/// re-simulate it.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct EpisodeRecord {
    /// The protocol's seed.
    pub seed: u64,
    /// Whether the environment's success rule held.
    pub success: bool,
    /// Actions until the first success.
    pub steps_to_success: Option<usize>,
    /// Actions executed.
    pub steps: usize,
    /// Largest reward.
    pub max_reward: f64,
    /// Largest coverage (task progress).
    pub max_coverage: f64,
    /// Coverage at the end.
    pub final_coverage: f64,
    /// The executed plans' terminal off-manifold errors, summarised.
    pub off_proxy: Summary,
    /// The same, one per executed plan.
    #[serde(deserialize_with = "msfm_train::nullable::vec")]
    pub off_proxy_per_plan: Vec<f64>,
    /// The initial state.
    pub init_state: Vec<f64>,
    /// Every executed action.
    pub actions: Vec<Vec<f64>>,
    /// Every disturbance applied.
    pub disturbances: Vec<Moved>,
}

/// A finished rollout.
pub struct Rollout {
    /// One record per episode, in the order of the specs.
    pub episodes: Vec<EpisodeRecord>,
    /// Plans made.
    pub plans: usize,
    /// Wall time of the loop.
    pub seconds: f64,
    /// Of which planning.
    pub planning_seconds: f64,
}

/// Keeps the planner's noise apart from every other seeded stream.
const NOISE_SEED_SALT: u64 = 0x9e3b_c10c_ed10_0b5e;

/// The seed of the sources of episode `episode_seed`'s plan after `step` actions:
/// `SALT ⊕ (episode_seed · 2³² + step)`. Each plan's noise depends on nothing else, so FM and
/// MSFM episodes are paired, and a client driving another simulator through `msfm serve`
/// (whose `/act` draws a plan's sources from its `seed`) replays the same draws.
pub fn plan_seed(episode_seed: u64, step: usize) -> u64 {
    NOISE_SEED_SALT ^ ((episode_seed << 32) | step as u64)
}

/// The sources of one plan: `prior` drawn once from ChaCha8 seeded with `seed`, as `/act` does.
pub fn plan_sources(prior: &Prior, seed: u64) -> Vec<f64> {
    prior.sample(&mut ChaCha8Rng::seed_from_u64(seed), 1)
}

struct Running {
    env: Box<dyn Environment>,
    spec: EpisodeSpec,
    record: EpisodeRecord,
    done: bool,
}

/// Runs one episode per spec, each in its own environment, for at most `max_steps` actions.
pub fn rollout(
    policy: &Deployed,
    solver: &Solver,
    environments: Vec<Box<dyn Environment>>,
    specs: &[EpisodeSpec],
    max_steps: usize,
) -> Result<Rollout, EvalError> {
    if environments.len() != specs.len() {
        return Err(EvalError::invalid(
            "environments",
            environments.len(),
            format!("one per episode ({})", specs.len()),
        ));
    }
    let mut episodes = Vec::with_capacity(specs.len());
    for (mut env, spec) in environments.into_iter().zip(specs) {
        env.reset(Reset::State(&spec.init))?;
        let record = EpisodeRecord {
            seed: spec.seed,
            success: false,
            steps_to_success: None,
            steps: 0,
            max_reward: 0.0,
            max_coverage: 0.0,
            final_coverage: env.coverage(),
            off_proxy: Summary::of(&[]),
            off_proxy_per_plan: Vec::new(),
            init_state: spec.init.clone(),
            actions: Vec::new(),
            disturbances: Vec::new(),
        };
        episodes.push(Running { env, spec: spec.clone(), record, done: false });
    }
    let prior = &policy.prior;
    let start = Instant::now();
    let (mut plans, mut planning_seconds) = (0usize, 0.0);
    for step in 0..max_steps {
        for episode in episodes.iter_mut().filter(|e| !e.done) {
            for (_, delta) in episode.spec.disturbances.iter().filter(|(at, _)| *at == step) {
                let to = episode.env.disturb(delta)?;
                episode.record.disturbances.push(Moved { step, block_xy: to });
            }
        }
        let active: Vec<usize> = (0..episodes.len()).filter(|&i| !episodes[i].done).collect();
        if active.is_empty() {
            break;
        }
        let mut conditions = Vec::new();
        let mut x0 = Vec::new();
        for &i in &active {
            conditions.extend(episodes[i].env.observe()?);
            x0.extend(plan_sources(prior, plan_seed(episodes[i].spec.seed, step)));
        }
        let planned = Instant::now();
        let (decoded, off_manifold) = policy.plan(&conditions, x0, solver)?;
        planning_seconds += planned.elapsed().as_secs_f64();
        plans += active.len();
        for ((&i, plan), error) in active.iter().zip(&decoded).zip(off_manifold) {
            let episode = &mut episodes[i];
            let width = episode.env.action_width();
            let action = plan.get(..width).ok_or_else(|| {
                EvalError::invalid("plan", plan.len(), format!("an action has {width} values"))
            })?;
            let out = episode.env.step(action)?;
            let record = &mut episode.record;
            record.actions.push(action.to_vec());
            record.steps += 1;
            record.off_proxy_per_plan.push(error);
            record.final_coverage = out.coverage;
            record.max_coverage = record.max_coverage.max(out.coverage);
            record.max_reward = record.max_reward.max(out.reward);
            if episode.env.success(out.reward) && record.steps_to_success.is_none() {
                record.steps_to_success = Some(record.steps);
            }
            episode.done = out.terminated;
        }
    }
    let seconds = start.elapsed().as_secs_f64();
    let episodes = episodes
        .into_iter()
        .map(|mut e| {
            e.record.success = e.record.steps_to_success.is_some();
            e.record.off_proxy = Summary::of(&e.record.off_proxy_per_plan);
            e.record
        })
        .collect();
    Ok(Rollout { episodes, plans, seconds, planning_seconds })
}
