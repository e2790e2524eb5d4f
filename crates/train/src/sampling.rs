//! Sampling a run's checkpoint into the run: the plans for a split, their evaluation, and the
//! files `msfm train` (at its end) and `msfm sample` leave, written atomically.

use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::tensor::Device;
use msfm_run::{RunDir, SampleName};

use crate::checkpoint::Which;
use crate::config::Split;
use crate::error::{TrainError, pretty_json};
use crate::memory;
use crate::metrics::write_atomic;
use crate::policy::Policy;
use crate::samples::Evaluation;

/// What a sample may override of the config's `[sample]`.
#[derive(Clone, Debug, Default)]
pub struct SampleRequest {
    /// Plans (`sample.count`).
    pub n: Option<usize>,
    /// Source seed (`sample.seed`).
    pub seed: Option<u64>,
    /// The split planned for (`sample.split`).
    pub split: Option<Split>,
    /// Solver steps (`sample.steps`).
    pub steps: Option<usize>,
    /// The memory the plans may take, in bytes (default: what the system has available).
    pub max_memory: Option<u64>,
}

/// What a sample wrote.
#[derive(Clone, Debug)]
pub struct SampledRun {
    /// The evaluation of the plans.
    pub evaluation: Evaluation,
    /// The samples file.
    pub samples: PathBuf,
}

/// Samples `which` of the run in `run_dir` and writes the plans: the final evaluation of a
/// training as `samples-<which>.json` with `metrics.json` beside it, any later sample under a
/// name made of everything that determines it ([`RunDir::samples_of`]), so it never replaces a
/// different one. The memory the plans need is checked before anything is planned.
pub fn sample_run(
    run_dir: &Path,
    which: Which,
    request: &SampleRequest,
    device: &Device,
    final_evaluation: bool,
) -> Result<SampledRun, TrainError> {
    let policy = Policy::load(run_dir, which, device)?;
    let s = policy.deployed.config.sample.clone();
    let (count, steps, seed) = (
        request.n.unwrap_or(s.count),
        request.steps.unwrap_or(s.steps),
        request.seed.unwrap_or(s.seed),
    );
    let mut planned = policy.deployed.config.clone();
    (planned.sample.count, planned.sample.steps) = (count, steps);
    let needs: Vec<_> =
        memory::estimate(&planned)?.into_iter().filter(|need| need.key == "sample.count").collect();
    memory::check_needs(&needs, request.max_memory)?;
    let solver = policy.deployed.solver(steps, s.method, s.delta)?;
    let start = Instant::now();
    let samples = policy.sample(count, seed, &solver, s.trajectories, request.split)?;
    let seconds = start.elapsed().as_secs_f64();
    let mut evaluation = policy.evaluate(&samples, &solver)?;
    evaluation.sampling_seconds = Some(seconds);
    let files = RunDir::new(run_dir);
    let path = if final_evaluation {
        files.samples(which.name())
    } else {
        let split = format!("{:?}", request.split.unwrap_or(s.split)).to_lowercase();
        files.samples_of(
            which.name(),
            &SampleName { step: policy.deployed.state.step, split: &split, count, steps, seed },
        )
    };
    write_atomic(
        &path,
        serde_json::to_string(&samples)
            .map_err(|e| TrainError::RunFile { path: path.clone(), message: e.to_string() })?
            .as_bytes(),
    )?;
    if final_evaluation {
        let metrics = files.metrics();
        write_atomic(&metrics, pretty_json(&metrics, &evaluation)?.as_bytes())?;
    }
    Ok(SampledRun { evaluation, samples: path })
}
