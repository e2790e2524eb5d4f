//! `msfm bench`: training steps/s and samples/s of a config on flex and ndarray, with ndarray's
//! figures as ratios to flex measured in the same process.

use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result};
use burn::tensor::Device;
use msfm_train::{ExperimentConfig, Policy, Quiet, Which, train};

struct Figures {
    steps_per_second: f64,
    samples_per_second: f64,
}

fn measure(config: &ExperimentConfig, device: &Device, name: &str) -> Result<Figures> {
    let dir = std::env::temp_dir().join(format!("msfm-bench-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let start = Instant::now();
    train(config, &dir, device, false, None, &mut Quiet)?;
    let train_seconds = start.elapsed().as_secs_f64();
    let policy = Policy::load(&dir, Which::Best, device)?;
    let s = &config.sample;
    let solver = policy.solver(s.steps, s.method, s.delta)?;
    let start = Instant::now();
    policy.sample(s.count, s.seed, &solver, 0)?;
    let sample_seconds = start.elapsed().as_secs_f64();
    std::fs::remove_dir_all(&dir).with_context(|| format!("{}: cannot remove", dir.display()))?;
    Ok(Figures {
        steps_per_second: config.train.steps as f64 / train_seconds,
        samples_per_second: s.count as f64 / sample_seconds,
    })
}

/// Runs the benchmark and prints JSON.
pub fn run(config_path: &Path, steps: usize, samples: usize) -> Result<()> {
    let config = ExperimentConfig::load(
        config_path,
        &[format!("train.steps={steps}"), format!("train.val_every={steps}"), format!("sample.count={samples}")],
    )?;
    let flex = measure(&config, &Device::flex(), "flex")?;
    #[allow(deprecated)]
    let ndarray = measure(&config, &Device::ndarray(), "ndarray")?;
    let report = serde_json::json!({
        "config": config_path.display().to_string(),
        "train_steps": steps,
        "batch_size": config.train.batch_size,
        "samples": samples,
        "field_evaluations_per_sample": config.sample.steps * 4,
        "flex": {"train_steps_per_second": flex.steps_per_second, "samples_per_second": flex.samples_per_second},
        "ndarray": {"train_steps_per_second": ndarray.steps_per_second, "samples_per_second": ndarray.samples_per_second},
        "ndarray_over_flex": {
            "train_throughput": ndarray.steps_per_second / flex.steps_per_second,
            "sampling_throughput": ndarray.samples_per_second / flex.samples_per_second,
        },
    });
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}
