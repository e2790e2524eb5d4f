//! `msfm bench methods`: what MSFM costs over FM on one config. Training updates of the config
//! under both methods, and plans of one checkpoint's network with MSFM's field and with FM's,
//! measured in one process with the two methods interleaved update by update and call by
//! call: this machine's speed drifts by more than the difference being measured, and an
//! interleaved ratio does not see the drift.

use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result};
use burn::tensor::Device;
use msfm_train::{
    ATLAS_CACHE, ExperimentConfig, Manifest, Method, Policy, Summary, Trainer, Which, existing_dir,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Updates run once per method before the timed rounds (first allocations, the pool's warm-up).
const WARMUP_STEPS: usize = 10;

/// Rows per planning call: one robot, the closed loop's batched episodes, a serving batch.
const PLAN_BATCHES: [usize; 3] = [1, 10, 50];

/// Seconds per round of each method, and their ratio per round.
#[derive(Default)]
struct Rounds {
    fm: Vec<f64>,
    msfm: Vec<f64>,
}

impl Rounds {
    /// Times `rounds` rounds of `units` units of work (`work(method, unit)`: one update, or
    /// one planning call) for each method. The methods alternate unit by unit, the first of
    /// each pair alternating too, so a drift of the machine's speed on any time scale longer
    /// than a unit falls on both alike.
    fn interleaved(
        rounds: usize,
        units: usize,
        mut work: impl FnMut(Method, usize) -> Result<()>,
    ) -> Result<Self> {
        let mut times = Self::default();
        for round in 0..rounds {
            let (mut fm, mut msfm) = (0.0, 0.0);
            for unit in 0..units {
                let order = if (round + unit) % 2 == 0 {
                    [Method::Fm, Method::Msfm]
                } else {
                    [Method::Msfm, Method::Fm]
                };
                for method in order {
                    let start = Instant::now();
                    work(method, unit)?;
                    let seconds = start.elapsed().as_secs_f64();
                    match method {
                        Method::Fm => fm += seconds,
                        Method::Msfm => msfm += seconds,
                    }
                }
            }
            times.fm.push(fm);
            times.msfm.push(msfm);
        }
        Ok(times)
    }

    /// Milliseconds per `per` (update or plan) of each round, their medians, and MSFM ÷ FM:
    /// the median of the rounds' ratios.
    fn report(&self, per: usize) -> serde_json::Value {
        let per_unit =
            |seconds: &[f64]| seconds.iter().map(|s| s * 1e3 / per as f64).collect::<Vec<_>>();
        let ratios: Vec<f64> = self.msfm.iter().zip(&self.fm).map(|(m, f)| m / f).collect();
        let (fm, msfm) = (per_unit(&self.fm), per_unit(&self.msfm));
        serde_json::json!({
            "fm_ms": median(&fm),
            "msfm_ms": median(&msfm),
            "msfm_over_fm": median(&ratios),
            "rounds": {"fm_ms": fm, "msfm_ms": msfm, "msfm_over_fm": ratios},
        })
    }
}

fn median(values: &[f64]) -> f64 {
    Summary::of(values).median
}

/// `fm` or `msfm`, as configs and directories spell it.
fn method_name(method: Method) -> &'static str {
    match method {
        Method::Fm => "fm",
        Method::Msfm => "msfm",
    }
}

/// The config under `method`, for `steps` updates with one validation, at the end, and no
/// score: the timed updates are updates only. The learning-rate warmup is dropped (its length
/// may exceed the bench's updates, and the rate does not change what an update costs).
fn twin(
    config_path: &Path,
    overrides: &[String],
    method: Method,
    steps: usize,
) -> Result<ExperimentConfig> {
    let name = method_name(method);
    let mut all = overrides.to_vec();
    all.extend([
        format!("experiment.method={name}"),
        format!("train.steps={steps}"),
        format!("train.val_every={steps}"),
        format!("train.log_every={steps}"),
        "train.warmup_steps=0".into(),
        "train.track_score=false".into(),
        "train.select=velocity".into(),
    ]);
    ExperimentConfig::load(config_path, &all)
        .with_context(|| format!("{}, as its {name} twin", config_path.display()))
}

/// Measures `config_path` (with `overrides`) under both methods on `device`: `rounds` rounds of
/// `steps` training updates each, then `rounds` rounds of planning `plans` rows of the sample
/// split at each of [`PLAN_BATCHES`] rows per call, with `run`'s best checkpoint (or, without
/// one, the MSFM trainer's weights after its updates). Returns the report.
pub(super) fn run(
    config_path: &Path,
    overrides: &[String],
    run: Option<&Path>,
    rounds: usize,
    steps: usize,
    plans: usize,
    device: &Device,
) -> Result<serde_json::Value> {
    let total = WARMUP_STEPS + rounds * steps + 1;
    let scratch = tempfile::tempdir().context("a scratch directory for the two training runs")?;
    let dir = |method: Method| scratch.path().join(method_name(method));
    let msfm_config = twin(config_path, overrides, Method::Msfm, total)?;
    let fm_config = twin(config_path, overrides, Method::Fm, total)?;
    // Both methods use the same atlas (FM scores its plans against it): `run`'s cache, when it
    // was built from the same data and geometry config (the trainer checks), or else the one
    // the MSFM trainer builds, copied for FM.
    let share_atlas = |from: &Path, to: &[Method]| -> Result<()> {
        let atlas = from.join(ATLAS_CACHE);
        if atlas.exists() {
            for method in to {
                std::fs::create_dir_all(dir(*method))?;
                std::fs::copy(&atlas, dir(*method).join(ATLAS_CACHE))
                    .with_context(|| format!("{}: cannot copy", atlas.display()))?;
            }
        }
        Ok(())
    };
    if let Some(run) = run {
        // Checked before the training rounds, so a wrong path fails at once.
        Manifest::verify(&existing_dir(run, Which::Best))
            .with_context(|| format!("--run {}", run.display()))?;
        share_atlas(run, &[Method::Msfm])?;
    }
    let mut msfm = Trainer::start(&msfm_config, &dir(Method::Msfm), device)?;
    share_atlas(&dir(Method::Msfm), &[Method::Fm])?;
    let mut fm = Trainer::start(&fm_config, &dir(Method::Fm), device)?;
    for _ in 0..WARMUP_STEPS {
        fm.step()?;
        msfm.step()?;
    }
    let training = Rounds::interleaved(rounds, steps, |method, _| {
        match method {
            Method::Fm => fm.step()?,
            Method::Msfm => msfm.step()?,
        };
        Ok(())
    })?;
    // The last update validates and saves the checkpoint planned from below.
    fm.step()?;
    msfm.step()?;
    drop((fm, msfm));

    let source = run.map_or_else(|| dir(Method::Msfm), Path::to_path_buf);
    let planning = plan_rounds(&source, rounds, plans, device)?;
    Ok(serde_json::json!({
        "config": config_path.display().to_string(),
        "overrides": overrides,
        "threads": rayon::current_num_threads(),
        "training": {
            "batch_size": msfm_config.train.batch_size,
            "updates_per_round": steps,
            "per_update": training.report(steps),
        },
        "planning": planning,
    }))
}

/// Plans from `run_dir`'s best checkpoint with its own network under both methods' fields and
/// solvers (FM integrates `w_θ` in `t`, MSFM `P w − α r` in log time; the network's work is
/// the same), each plan followed by its off-manifold error as in the closed loop.
fn plan_rounds(
    run_dir: &Path,
    rounds: usize,
    plans: usize,
    device: &Device,
) -> Result<serde_json::Value> {
    let load = |method: Method| -> Result<Policy> {
        let mut policy = Policy::load(run_dir, Which::Best, device)?;
        policy.deployed.config.experiment.method = method;
        Ok(policy)
    };
    let (fm, msfm) = (&load(Method::Fm)?, &load(Method::Msfm)?);
    let deployed = &msfm.deployed;
    let n = deployed.dim();
    let split = deployed.config.sample.split;
    let (plans, conditions, width) = match msfm.split_rows(split)? {
        Some(rows) => {
            let plans = plans.min(rows.len());
            (plans, Some(&rows.conditions[..plans * rows.cond_dim]), rows.cond_dim)
        }
        None => (plans, None, 0),
    };
    let x0 =
        deployed.prior.sample(&mut ChaCha8Rng::seed_from_u64(deployed.config.sample.seed), plans);
    let solvers = [fm.deployed.default_solver()?, msfm.deployed.default_solver()?];
    let mut report = serde_json::json!({
        "checkpoint": run_dir.display().to_string(),
        "split": format!("{split:?}").to_lowercase(),
        "plans_per_round": plans,
        "field_evaluations_per_plan": solvers[1].steps * solvers[1].method.evaluations(),
    });
    for batch in PLAN_BATCHES {
        let calls = plans.div_ceil(batch);
        let times = Rounds::interleaved(rounds, calls, |method, call| {
            let (policy, solver) = match method {
                Method::Fm => (fm, &solvers[0]),
                Method::Msfm => (msfm, &solvers[1]),
            };
            let rows = batch.min(plans - call * batch);
            let sources = x0[call * batch * n..(call * batch + rows) * n].to_vec();
            let condition =
                conditions.map(|c| c[call * batch * width..(call * batch + rows) * width].to_vec());
            let end =
                policy.deployed.integrate(sources, condition.clone(), solver, |_, _, _| {})?;
            policy.deployed.geometry.as_dyn().distances(&end, condition.as_deref())?;
            Ok(())
        })?;
        report[format!("batch_{batch}")] = times.report(plans);
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_median_of_an_even_count_is_the_mean_of_the_middle_two() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 3.0, 2.0]), 2.5);
    }

    #[test]
    fn units_alternate_which_method_goes_first() {
        let mut order = Vec::new();
        let rounds = Rounds::interleaved(2, 3, |method, unit| {
            order.push((method, unit));
            Ok(())
        })
        .unwrap();
        use Method::{Fm, Msfm};
        let expected = [
            (Fm, 0),
            (Msfm, 0),
            (Msfm, 1),
            (Fm, 1),
            (Fm, 2),
            (Msfm, 2),
            (Msfm, 0),
            (Fm, 0),
            (Fm, 1),
            (Msfm, 1),
            (Msfm, 2),
            (Fm, 2),
        ];
        assert_eq!(order, expected);
        assert_eq!((rounds.fm.len(), rounds.msfm.len()), (2, 2));
    }

    #[test]
    fn the_report_is_per_unit_with_the_ratios_of_each_round() {
        let rounds = Rounds { fm: vec![1.0, 2.0, 1.0], msfm: vec![2.0, 3.0, 2.5] };
        let report = rounds.report(4);
        assert_eq!(report["fm_ms"], 250.0);
        assert_eq!(report["msfm_ms"], 625.0);
        assert_eq!(report["msfm_over_fm"], 2.0);
        assert_eq!(report["rounds"]["msfm_over_fm"], serde_json::json!([2.0, 1.5, 2.5]));
    }
}
