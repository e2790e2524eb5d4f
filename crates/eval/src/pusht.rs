//! The Push-T protocol (`<data root>/pusht/eval_protocol.json`): 50 seeds with their initial
//! states under two reset mappings and ten block translations each, run in the native simulator
//! and written to the run's `eval/` as one JSONL line per episode and a JSON total.

use std::path::{Path, PathBuf};

use msfm_train::{Deployed, Method, Summary, Which, read_json, read_jsonl, write_atomic};
use serde::{Deserialize, Serialize};

use crate::environment::{Environment, NativePushT};
use crate::error::EvalError;
use crate::rollout::{EpisodeRecord, EpisodeSpec, rollout};
use crate::stats::wilson;

/// Which reset mapping the initial states come from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum InitMapping {
    /// diffusion_policy / gym-pusht ≤ 0.1.5: seed i is demonstration i's start state.
    Legacy,
    /// gym-pusht ≥ 0.1.6 `reset(seed=i)`.
    Gym018,
}

impl InitMapping {
    /// The name used in file names and totals.
    pub fn name(self) -> &'static str {
        match self {
            Self::Legacy => "legacy",
            Self::Gym018 => "gym0.1.8",
        }
    }
}

/// `eval_protocol.json`.
#[derive(Clone, Debug, Deserialize)]
pub struct Protocol {
    /// Step limit per episode.
    pub max_steps: usize,
    /// The seeds, in order.
    pub seeds: Vec<SeedEntry>,
}

/// One seed of the protocol.
#[derive(Clone, Debug, Deserialize)]
pub struct SeedEntry {
    /// The seed.
    pub seed: u64,
    /// Initial state under the legacy mapping.
    pub init_legacy_randomstate: [f64; 5],
    /// Initial state of gym-pusht 0.1.8's `reset(seed)`.
    #[serde(rename = "init_gym_pusht_0.1.8")]
    pub init_gym: [f64; 5],
    /// Block translations.
    pub disturbances: Vec<Disturbance>,
}

/// One block translation of the protocol.
#[derive(Clone, Copy, Debug, Deserialize)]
pub struct Disturbance {
    /// After this many actions.
    pub step: usize,
    /// Translation (px).
    pub delta: [f64; 2],
}

impl Protocol {
    /// Reads the protocol; errors name the file.
    pub fn read(path: &Path) -> Result<Self, EvalError> {
        read_json(path).map_err(|e| EvalError::Format { path: path.to_path_buf(), message: format!("not an evaluation protocol: {e}") })
    }

    /// Where the protocol lives under a data root.
    pub fn path(data_root: &Path) -> PathBuf {
        data_root.join("pusht/eval_protocol.json")
    }
}

/// What `msfm eval pusht` was asked.
pub struct EvalRequest {
    /// The run directory.
    pub run: PathBuf,
    /// Which checkpoint.
    pub which: Which,
    /// Seeds `a..b` of the protocol.
    pub seeds: std::ops::Range<usize>,
    /// Initial-state mapping.
    pub init: InitMapping,
    /// Apply the protocol's disturbances.
    pub disturb: bool,
    /// Step limit (default: the protocol's).
    pub max_steps: Option<usize>,
    /// The protocol file (default: `pusht/eval_protocol.json` under the config's data root).
    pub protocol: Option<PathBuf>,
    /// Replace an earlier evaluation with the same parameters.
    pub force: bool,
}

/// Success counts with their interval.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct SuccessTotals {
    /// Successful episodes.
    pub count: usize,
    /// Their share.
    pub rate: f64,
    /// Wilson 95 % interval of the rate.
    pub wilson95: [f64; 2],
}

/// The sampler the policy planned with.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct SamplerInfo {
    /// Solver steps.
    pub steps: usize,
    /// Step rule.
    pub method: String,
    /// Time grid and end point.
    pub grid: String,
}

/// `eval/<protocol>.json`: the totals of one evaluation.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct EvalTotals {
    /// The run directory.
    pub run: String,
    /// FM or MSFM.
    pub method: Method,
    /// `best` or `last`.
    pub checkpoint: String,
    /// Reset mapping.
    pub init: String,
    /// Whether the protocol's disturbances were applied.
    pub disturbed: bool,
    /// Episodes run.
    pub episodes: usize,
    /// Step limit.
    pub max_steps: usize,
    /// Successes.
    pub success: SuccessTotals,
    /// Mean over episodes of the max reward.
    pub mean_max_reward: f64,
    /// Mean final coverage.
    pub mean_final_coverage: f64,
    /// Mean max coverage.
    pub mean_max_coverage: f64,
    /// Actions to success over the successful episodes.
    pub steps_to_success: Summary,
    /// Terminal off-manifold error over every executed plan.
    pub off_proxy_per_plan: Summary,
    /// The sampler.
    pub sampler: SamplerInfo,
    /// Plans made.
    pub plans: usize,
    /// Wall time.
    pub seconds: f64,
    /// Of which planning.
    pub planning_seconds: f64,
    /// The per-episode file.
    pub episodes_file: String,
}

/// The name of an evaluation's files: `pusht-<init>-<disturbed|nominal>-<checkpoint>` for the
/// whole protocol, with `-seeds<a>-<b>` and `-steps<n>` appended when a run evaluates a part
/// of it, so a partial evaluation never takes the name of a full one.
pub fn protocol_name(
    init: InitMapping,
    disturb: bool,
    which: Which,
    seeds: &std::ops::Range<usize>,
    max_steps: usize,
    protocol: &Protocol,
) -> String {
    let mut name = format!("pusht-{}-{}-{}", init.name(), if disturb { "disturbed" } else { "nominal" }, which.name());
    if *seeds != (0..protocol.seeds.len()) {
        name.push_str(&format!("-seeds{}-{}", seeds.start, seeds.end));
    }
    if max_steps != protocol.max_steps {
        name.push_str(&format!("-steps{max_steps}"));
    }
    name
}

/// Reads one evaluation's episode records; errors name the file and line.
pub fn read_episodes(path: &Path) -> Result<Vec<EpisodeRecord>, EvalError> {
    Ok(read_jsonl(path)?)
}

/// Runs the evaluation, writes `<run>/eval/<name>.jsonl` (one line per episode) and
/// `<name>.json` (the totals), and returns the totals.
pub fn evaluate(policy: &Deployed, request: &EvalRequest) -> Result<EvalTotals, EvalError> {
    let config = &policy.config;
    let width = policy.cond_dim();
    if width != msfm_data::pusht::COND_DIM {
        return Err(EvalError::invalid(
            "--run",
            request.run.display(),
            format!(
                "msfm eval pusht needs a policy conditioned on the Push-T state ({} values); this run (data.kind = {}) plans from {width}",
                msfm_data::pusht::COND_DIM,
                config.data.kind()
            ),
        ));
    }
    let protocol_path = request.protocol.clone().unwrap_or_else(|| Protocol::path(&config.data.data_root()));
    let protocol = Protocol::read(&protocol_path)?;
    if request.seeds.end > protocol.seeds.len() || request.seeds.is_empty() {
        return Err(EvalError::invalid(
            "--seeds",
            format!("{:?}", request.seeds),
            format!("{} has seeds 0..{}", protocol_path.display(), protocol.seeds.len()),
        ));
    }
    let max_steps = request.max_steps.unwrap_or(protocol.max_steps);
    let name = protocol_name(request.init, request.disturb, request.which, &request.seeds, max_steps, &protocol);
    let dir = request.run.join("eval");
    let totals_file = dir.join(format!("{name}.json"));
    if totals_file.exists() && !request.force {
        return Err(EvalError::invalid(
            "--force",
            "absent",
            format!("{} holds an earlier evaluation with these parameters; pass --force to replace it", totals_file.display()),
        ));
    }
    let solver = policy.default_solver()?;
    let specs: Vec<EpisodeSpec> = protocol.seeds[request.seeds.clone()]
        .iter()
        .map(|entry| EpisodeSpec {
            seed: entry.seed,
            init: match request.init {
                InitMapping::Legacy => entry.init_legacy_randomstate,
                InitMapping::Gym018 => entry.init_gym,
            }
            .to_vec(),
            disturbances: if request.disturb {
                entry.disturbances.iter().map(|d| (d.step, d.delta.to_vec())).collect()
            } else {
                Vec::new()
            },
        })
        .collect();
    let environments: Vec<Box<dyn Environment>> =
        specs.iter().map(|s| Box::new(NativePushT::new(std::array::from_fn(|k| s.init[k]))) as Box<dyn Environment>).collect();
    let done = rollout(policy, &solver, environments, &specs, max_steps)?;

    std::fs::create_dir_all(&dir).map_err(|e| EvalError::io(&dir, e))?;
    let mut lines = String::new();
    for episode in &done.episodes {
        lines.push_str(&serde_json::to_string(episode).map_err(|e| EvalError::io(&dir, e))?);
        lines.push('\n');
    }
    let episodes_file = dir.join(format!("{name}.jsonl"));
    write_atomic(&episodes_file, lines.as_bytes())?;
    let episodes = &done.episodes;
    let n = episodes.len();
    let successes = episodes.iter().filter(|e| e.success).count();
    let (low, high) = wilson(successes, n);
    let mean = |f: &dyn Fn(&EpisodeRecord) -> f64| episodes.iter().map(f).sum::<f64>() / n as f64;
    let to_success: Vec<f64> = episodes.iter().filter_map(|e| e.steps_to_success.map(|s| s as f64)).collect();
    let all_errors: Vec<f64> = episodes.iter().flat_map(|e| e.off_proxy_per_plan.iter().copied()).collect();
    let totals = EvalTotals {
        run: request.run.display().to_string(),
        method: config.experiment.method,
        checkpoint: request.which.name().into(),
        init: request.init.name().into(),
        disturbed: request.disturb,
        episodes: n,
        max_steps,
        success: SuccessTotals { count: successes, rate: successes as f64 / n as f64, wilson95: [low, high] },
        mean_max_reward: mean(&|e| e.max_reward),
        mean_final_coverage: mean(&|e| e.final_coverage),
        mean_max_coverage: mean(&|e| e.max_coverage),
        steps_to_success: Summary::of(&to_success),
        off_proxy_per_plan: Summary::of(&all_errors),
        sampler: SamplerInfo { steps: solver.steps, method: format!("{:?}", solver.method), grid: format!("{:?}", solver.grid) },
        plans: done.plans,
        seconds: done.seconds,
        planning_seconds: done.planning_seconds,
        episodes_file: episodes_file.display().to_string(),
    };
    let text = serde_json::to_string_pretty(&totals).map_err(|e| EvalError::io(&dir, e))?;
    write_atomic(&dir.join(format!("{name}.json")), text.as_bytes())?;
    Ok(totals)
}
