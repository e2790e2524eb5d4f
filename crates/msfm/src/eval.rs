//! `msfm eval pusht`: closed-loop receding-horizon evaluation in the native simulator. Every
//! step each running episode plans 8 pusher targets from Gaussian noise with the policy's own
//! sampler (all episodes in one batch), executes the first and replans. The disturbed protocol
//! of `eval_protocol.json` teleports the T ten times per episode, identically for every policy.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use burn::tensor::Device;
use msfm_data::pusht::condition_of;
use msfm_sim::PushT;
use msfm_train::{DataKind, Policy, Summary, Which, write_atomic};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Deserialize;
use serde_json::json;

/// Which reset mapping the initial states come from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum InitMapping {
    /// diffusion_policy / gym-pusht ≤ 0.1.5: seed i is demonstration i's start state.
    Legacy,
    /// gym-pusht ≥ 0.1.6 `reset(seed=i)`.
    #[value(name = "gym0.1.8")]
    Gym018,
}

#[derive(Deserialize)]
struct Protocol {
    max_steps: usize,
    seeds: Vec<SeedEntry>,
}

#[derive(Deserialize)]
struct SeedEntry {
    seed: u64,
    init_legacy_randomstate: [f64; 5],
    #[serde(rename = "init_gym_pusht_0.1.8")]
    init_gym: [f64; 5],
    disturbances: Vec<Disturbance>,
}

#[derive(Clone, Copy, Deserialize)]
struct Disturbance {
    step: usize,
    delta: [f64; 2],
}

/// What `msfm eval pusht` was asked.
pub struct EvalRequest {
    /// The run directory.
    pub run: PathBuf,
    /// Which checkpoint.
    pub which: Which,
    /// Seeds `a..b`.
    pub seeds: std::ops::Range<usize>,
    /// Initial-state mapping.
    pub init: InitMapping,
    /// Apply the protocol's disturbances.
    pub disturb: bool,
    /// Step limit (default: the protocol's).
    pub max_steps: Option<usize>,
}

/// Seeds the planner's noise per episode apart from everything else, identically for FM and
/// MSFM so paired episodes see the same draws.
const NOISE_SEED_SALT: u64 = 0x9e3b_c10c_ed10_0b5e;

struct Episode {
    seed: u64,
    init: [f64; 5],
    env: PushT,
    actions: Vec<[f64; 2]>,
    rng: ChaCha8Rng,
    disturbances: Vec<Disturbance>,
    steps: usize,
    max_reward: f64,
    max_coverage: f64,
    final_coverage: f64,
    success_step: Option<usize>,
    off_proxy: Vec<f64>,
    done: bool,
    moved_to: Vec<(usize, [f64; 2])>,
}

/// The Wilson score interval of `k` successes in `n` at 95 %.
pub fn wilson(k: usize, n: usize) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let (p, n, z) = (k as f64 / n as f64, n as f64, 1.959_963_984_540_054);
    let denom = 1.0 + z * z / n;
    let centre = (p + z * z / (2.0 * n)) / denom;
    let half = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / denom;
    // At k = 0 or k = n the bound is exactly 0 or 1; rounding would leave 1e-17.
    let low = if k == 0 { 0.0 } else { (centre - half).max(0.0) };
    let high = if k as f64 == n { 1.0 } else { (centre + half).min(1.0) };
    (low, high)
}

fn read_protocol(path: &Path) -> Result<Protocol> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}: cannot read", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{}: not an evaluation protocol", path.display()))
}

/// Runs the evaluation, writes `<run>/eval/<name>.jsonl` (one line per episode) and
/// `<name>.json` (the totals), and prints the totals.
pub fn run(request: EvalRequest, device: &Device) -> Result<()> {
    let policy = Policy::load(&request.run, request.which, device)?;
    let config = &policy.experiment.config;
    if config.data.kind != DataKind::Pusht {
        bail!("{}: msfm eval pusht needs a Push-T run (data.kind = {:?})", request.run.display(), config.data.kind);
    }
    let protocol_path = config.data.data_root().join("pusht/eval_protocol.json");
    let protocol = read_protocol(&protocol_path)?;
    if request.seeds.end > protocol.seeds.len() || request.seeds.is_empty() {
        bail!("--seeds {:?}: {} has seeds 0..{}", request.seeds, protocol_path.display(), protocol.seeds.len());
    }
    let max_steps = request.max_steps.unwrap_or(protocol.max_steps);
    let s = &config.sample;
    let solver = policy.solver(s.steps, s.method, s.delta)?;
    let mut episodes: Vec<Episode> = protocol.seeds[request.seeds.clone()]
        .iter()
        .map(|entry| {
            let init = match request.init {
                InitMapping::Legacy => entry.init_legacy_randomstate,
                InitMapping::Gym018 => entry.init_gym,
            };
            let env = PushT::new(init);
            Episode {
                seed: entry.seed,
                init,
                final_coverage: env.coverage(),
                env,
                actions: Vec::new(),
                rng: ChaCha8Rng::seed_from_u64(entry.seed ^ NOISE_SEED_SALT),
                disturbances: if request.disturb { entry.disturbances.clone() } else { Vec::new() },
                steps: 0,
                max_reward: 0.0,
                max_coverage: 0.0,
                success_step: None,
                off_proxy: Vec::new(),
                done: false,
                moved_to: Vec::new(),
            }
        })
        .collect();
    let start = Instant::now();
    let (mut plans_made, mut plan_seconds) = (0usize, 0.0);
    for step in 0..max_steps {
        for episode in episodes.iter_mut().filter(|e| !e.done) {
            // "After `step` actions and before the next action."
            for d in episode.disturbances.iter().filter(|d| d.step == step) {
                let to = episode.env.disturb(d.delta);
                episode.moved_to.push((step, to));
            }
        }
        let active: Vec<usize> = (0..episodes.len()).filter(|&i| !episodes[i].done).collect();
        if active.is_empty() {
            break;
        }
        let conditions: Vec<f64> = active.iter().flat_map(|&i| condition_of(episodes[i].env.state())).collect();
        let x0: Vec<f64> = active.iter().flat_map(|&i| policy.experiment.prior.sample(&mut episodes[i].rng, 1)).collect();
        let planned = Instant::now();
        let (plans, off_proxy) = policy.plan(&conditions, x0, &solver)?;
        plan_seconds += planned.elapsed().as_secs_f64();
        plans_made += active.len();
        for ((&i, plan), error) in active.iter().zip(&plans).zip(off_proxy) {
            let episode = &mut episodes[i];
            let out = episode.env.step([plan[0], plan[1]]);
            episode.actions.push([plan[0], plan[1]]);
            episode.steps += 1;
            episode.off_proxy.push(error);
            episode.final_coverage = out.coverage;
            episode.max_coverage = episode.max_coverage.max(out.coverage);
            episode.max_reward = episode.max_reward.max(out.reward);
            if out.reward >= 0.95 && episode.success_step.is_none() {
                episode.success_step = Some(episode.steps);
            }
            // gym-pusht terminates once the coverage exceeds 0.95.
            episode.done = out.coverage > msfm_sim::SUCCESS_COVERAGE;
        }
    }
    let seconds = start.elapsed().as_secs_f64();

    let init_name = match request.init {
        InitMapping::Legacy => "legacy",
        InitMapping::Gym018 => "gym0.1.8",
    };
    let checkpoint_name = match request.which {
        Which::Best => "best",
        Which::Last => "last",
    };
    let name = format!("pusht-{init_name}-{}-{checkpoint_name}", if request.disturb { "disturbed" } else { "nominal" });
    let dir = request.run.join("eval");
    std::fs::create_dir_all(&dir).with_context(|| format!("{}: cannot create", dir.display()))?;
    let mut lines = String::new();
    for e in &episodes {
        let row = json!({
            "seed": e.seed,
            "success": e.success_step.is_some(),
            "steps_to_success": e.success_step,
            "steps": e.steps,
            "max_reward": e.max_reward,
            "max_coverage": e.max_coverage,
            "final_coverage": e.final_coverage,
            "off_proxy": Summary::of(&e.off_proxy),
            "off_proxy_per_plan": e.off_proxy,
            "init_state": e.init,
            "actions": e.actions,
            "disturbances": e.moved_to.iter().map(|(step, to)| json!({"step": step, "block_xy": to})).collect::<Vec<_>>(),
        });
        lines.push_str(&row.to_string());
        lines.push('\n');
    }
    write_atomic(&dir.join(format!("{name}.jsonl")), lines.as_bytes())?;
    let successes = episodes.iter().filter(|e| e.success_step.is_some()).count();
    let (low, high) = wilson(successes, episodes.len());
    let mean = |f: &dyn Fn(&Episode) -> f64| episodes.iter().map(f).sum::<f64>() / episodes.len() as f64;
    let to_success: Vec<f64> = episodes.iter().filter_map(|e| e.success_step.map(|s| s as f64)).collect();
    let all_errors: Vec<f64> = episodes.iter().flat_map(|e| e.off_proxy.iter().copied()).collect();
    let summary = json!({
        "run": request.run.display().to_string(),
        "method": config.experiment.method,
        "checkpoint": checkpoint_name,
        "init": init_name,
        "disturbed": request.disturb,
        "episodes": episodes.len(),
        "max_steps": max_steps,
        "success": {"count": successes, "rate": successes as f64 / episodes.len() as f64, "wilson95": [low, high]},
        "mean_max_reward": mean(&|e| e.max_reward),
        "mean_final_coverage": mean(&|e| e.final_coverage),
        "mean_max_coverage": mean(&|e| e.max_coverage),
        "steps_to_success": Summary::of(&to_success),
        "off_proxy_per_plan": Summary::of(&all_errors),
        "sampler": {"steps": solver.steps, "method": format!("{:?}", solver.method), "grid": format!("{:?}", solver.grid)},
        "plans": plans_made,
        "seconds": seconds,
        "planning_seconds": plan_seconds,
        "episodes_file": dir.join(format!("{name}.jsonl")).display().to_string(),
    });
    let text = serde_json::to_string_pretty(&summary)?;
    write_atomic(&dir.join(format!("{name}.json")), text.as_bytes())?;
    println!("{text}");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_interval_matches_known_values() {
        let (low, high) = wilson(37, 50);
        assert!((low - 0.6045).abs() < 1e-4 && (high - 0.8413).abs() < 1e-4, "{low} {high}");
        assert_eq!(wilson(0, 10).0, 0.0);
        assert_eq!(wilson(10, 10).1, 1.0);
    }
}
