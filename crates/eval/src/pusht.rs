//! The Push-T protocol (`<data root>/pusht/eval_protocol.json`): 50 seeds with their initial
//! states under two reset mappings and ten block translations each, run in the native simulator
//! and written to the run's `eval/` as one JSONL line per episode and a JSON total.

use std::path::{Path, PathBuf};

use msfm_run::RunDir;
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

/// The largest pose coordinate or translation a protocol may hold: the arena is 512 px wide.
pub const PROTOCOL_POSE_LIMIT: f64 = 1e4;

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
        let format = |message: String| EvalError::Format { path: path.to_path_buf(), message };
        let protocol: Self =
            read_json(path).map_err(|e| format(format!("not an evaluation protocol: {e}")))?;
        protocol.check().map_err(format)?;
        Ok(protocol)
    }

    /// Each seed once, every pose and translation within [`PROTOCOL_POSE_LIMIT`], a step limit
    /// of at least one: a protocol that breaks any of these would report episodes that do not
    /// mean what their seeds say.
    fn check(&self) -> Result<(), String> {
        if self.max_steps == 0 {
            return Err("max_steps = 0: an episode needs at least one step".into());
        }
        let mut seen = std::collections::HashMap::new();
        for (i, entry) in self.seeds.iter().enumerate() {
            if let Some(first) = seen.insert(entry.seed, i) {
                return Err(format!(
                    "seeds[{i}].seed = {} repeats seeds[{first}]: each seed is one episode",
                    entry.seed
                ));
            }
            let values = [
                ("init_legacy_randomstate", &entry.init_legacy_randomstate[..]),
                ("init_gym_pusht_0.1.8", &entry.init_gym[..]),
            ]
            .into_iter()
            .chain(entry.disturbances.iter().map(|d| ("disturbances.delta", &d.delta[..])));
            for (field, values) in values {
                if let Some(v) = values.iter().find(|v| v.is_nan() || v.abs() > PROTOCOL_POSE_LIMIT)
                {
                    return Err(format!(
                        "seeds[{i}].{field} holds {v}: poses lie within ±{PROTOCOL_POSE_LIMIT} (px, rad)"
                    ));
                }
            }
        }
        Ok(())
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
    let mut name = format!(
        "pusht-{}-{}-{}",
        init.name(),
        if disturb { "disturbed" } else { "nominal" },
        which.name()
    );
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
    let protocol_path =
        request.protocol.clone().unwrap_or_else(|| Protocol::path(&config.data.data_root()));
    let protocol = Protocol::read(&protocol_path)?;
    if request.seeds.end > protocol.seeds.len() || request.seeds.is_empty() {
        return Err(EvalError::invalid(
            "--seeds",
            format!("{:?}", request.seeds),
            format!("{} has seeds 0..{}", protocol_path.display(), protocol.seeds.len()),
        ));
    }
    let max_steps = request.max_steps.unwrap_or(protocol.max_steps);
    let name = protocol_name(
        request.init,
        request.disturb,
        request.which,
        &request.seeds,
        max_steps,
        &protocol,
    );
    let dir = RunDir::new(&request.run).eval_dir();
    let totals_file = dir.join(format!("{name}.json"));
    if totals_file.exists() && !request.force {
        return Err(EvalError::invalid(
            "--force",
            "absent",
            format!(
                "{} holds an earlier evaluation with these parameters; pass --force to replace it",
                totals_file.display()
            ),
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
    let environments: Vec<Box<dyn Environment>> = specs
        .iter()
        .map(|s| {
            Box::new(NativePushT::new(std::array::from_fn(|k| s.init[k]))) as Box<dyn Environment>
        })
        .collect();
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
    let to_success: Vec<f64> =
        episodes.iter().filter_map(|e| e.steps_to_success.map(|s| s as f64)).collect();
    let all_errors: Vec<f64> =
        episodes.iter().flat_map(|e| e.off_proxy_per_plan.iter().copied()).collect();
    let totals = EvalTotals {
        run: request.run.display().to_string(),
        method: config.experiment.method,
        checkpoint: request.which.name().into(),
        init: request.init.name().into(),
        disturbed: request.disturb,
        episodes: n,
        max_steps,
        success: SuccessTotals {
            count: successes,
            rate: successes as f64 / n as f64,
            wilson95: [low, high],
        },
        mean_max_reward: mean(&|e| e.max_reward),
        mean_final_coverage: mean(&|e| e.final_coverage),
        mean_max_coverage: mean(&|e| e.max_coverage),
        steps_to_success: Summary::of(&to_success),
        off_proxy_per_plan: Summary::of(&all_errors),
        sampler: SamplerInfo {
            steps: solver.steps,
            method: format!("{:?}", solver.method),
            grid: format!("{:?}", solver.grid),
        },
        plans: done.plans,
        seconds: done.seconds,
        planning_seconds: done.planning_seconds,
        episodes_file: episodes_file.display().to_string(),
    };
    let text = serde_json::to_string_pretty(&totals).map_err(|e| EvalError::io(&dir, e))?;
    write_atomic(&dir.join(format!("{name}.json")), text.as_bytes())?;
    Ok(totals)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn entry(seed: u64, pose: [f64; 5]) -> serde_json::Value {
        serde_json::json!({"seed": seed, "init_legacy_randomstate": pose, "init_gym_pusht_0.1.8": pose,
                           "disturbances": [{"step": 3, "delta": [1.0, -2.0]}]})
    }

    fn read(seeds: Vec<serde_json::Value>, max_steps: usize) -> Result<Protocol, String> {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("eval_protocol.json");
        std::fs::write(
            &path,
            serde_json::json!({"max_steps": max_steps, "seeds": seeds}).to_string(),
        )
        .unwrap();
        Protocol::read(&path).map_err(|e| {
            let message = e.to_string();
            assert!(message.contains("eval_protocol.json"), "{message}");
            message
        })
    }

    #[test]
    fn a_protocol_with_a_repeated_seed_a_far_pose_or_no_steps_is_refused_by_name() {
        let pose = [222.0, 97.0, 223.0, 381.6, 3.0];
        assert_eq!(read(vec![entry(0, pose), entry(4, pose)], 300).unwrap().seeds.len(), 2);
        let repeated = read(vec![entry(0, pose), entry(4, pose), entry(0, pose)], 300).unwrap_err();
        assert!(repeated.contains("seeds[2].seed = 0 repeats seeds[0]"), "{repeated}");
        let far = read(vec![entry(0, [1e30, 97.0, 223.0, 381.6, 3.0])], 300).unwrap_err();
        assert!(
            far.contains("seeds[0].init_legacy_randomstate holds 1000000000000000000000000000000"),
            "{far}"
        );
        let mut moved = entry(1, pose);
        moved["disturbances"][0]["delta"][1] = serde_json::json!(-2e9);
        assert!(
            read(vec![moved], 300)
                .unwrap_err()
                .contains("seeds[0].disturbances.delta holds -2000000000")
        );
        assert!(read(vec![entry(0, pose)], 0).unwrap_err().contains("max_steps = 0"));
    }

    /// Seeded edits of the real protocol (extreme numbers, repeated seeds, wrong types, cut
    /// text): reading never panics, and whatever is accepted keeps every rule of `check`.
    #[test]
    fn mutated_protocols_never_panic_and_what_is_read_keeps_the_rules() {
        use rand::{RngExt, SeedableRng};
        let real = msfm_testkit::shared_data().join("pusht/eval_protocol.json");
        let original: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(real).unwrap()).unwrap();
        let extremes = [
            serde_json::json!(1e30),
            serde_json::json!(-1e300),
            serde_json::json!(5e-324),
            serde_json::json!(0),
            serde_json::json!("7"),
            serde_json::json!(null),
            serde_json::json!(-1),
            serde_json::json!(18446744073709551615u64),
        ];
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(38);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("eval_protocol.json");
        let (mut accepted, mut refused) = (0, 0);
        for _ in 0..400 {
            let mut protocol = original.clone();
            for _ in 0..rng.random_range(1..4) {
                let seeds = protocol["seeds"].as_array_mut().unwrap();
                let n = seeds.len();
                let i = rng.random_range(0..n);
                let extreme = extremes[rng.random_range(0..extremes.len())].clone();
                match rng.random_range(0..5) {
                    0 => seeds[i]["init_legacy_randomstate"][rng.random_range(0..5)] = extreme,
                    1 => seeds[i]["init_gym_pusht_0.1.8"][rng.random_range(0..5)] = extreme,
                    2 => seeds[i]["disturbances"][0]["delta"][rng.random_range(0..2)] = extreme,
                    3 => seeds[i]["seed"] = seeds[rng.random_range(0..n)]["seed"].clone(),
                    _ => protocol["max_steps"] = extreme,
                }
            }
            let mut text = protocol.to_string();
            if rng.random_bool(0.05) {
                text.truncate(rng.random_range(0..text.len()));
            }
            std::fs::write(&path, &text).unwrap();
            match Protocol::read(&path) {
                Ok(read) => {
                    accepted += 1;
                    assert!(read.check().is_ok() && read.max_steps > 0);
                }
                Err(e) => {
                    refused += 1;
                    assert!(e.to_string().contains("eval_protocol.json"), "{e}");
                }
            }
        }
        assert!(accepted > 20 && refused > 200, "{accepted} accepted, {refused} refused");
    }
}
