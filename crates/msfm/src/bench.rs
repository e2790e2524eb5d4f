//! `msfm bench`: training steps/s and samples/s of a config on flex and ndarray, with ndarray's
//! figures as ratios to flex measured in the same process.

use crate::emit;
use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result};
use burn::tensor::Device;
use msfm_geometry::{AffineProxyAtlas, AtlasConfig, RankRule, Selector};
use msfm_train::{ExperimentConfig, Policy, Quiet, Which, train};

struct Figures {
    steps_per_second: f64,
    samples_per_second: f64,
    evaluations: usize,
}

fn measure(config: &ExperimentConfig, device: &Device, name: &str) -> Result<Figures> {
    let dir = std::env::temp_dir().join(format!("msfm-bench-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let start = Instant::now();
    train(config, &dir, device, false, None, &mut Quiet)?;
    let train_seconds = start.elapsed().as_secs_f64();
    let policy = Policy::load(&dir, Which::Best, device)?;
    let s = &config.sample;
    let solver = policy.deployed.solver(s.steps, s.method, s.delta)?;
    let start = Instant::now();
    policy.sample(s.count, s.seed, &solver, 0, None)?;
    let sample_seconds = start.elapsed().as_secs_f64();
    let evaluations = solver.steps * solver.method.evaluations();
    std::fs::remove_dir_all(&dir).with_context(|| format!("{}: cannot remove", dir.display()))?;
    Ok(Figures {
        steps_per_second: config.train.steps as f64 / train_seconds,
        samples_per_second: s.count as f64 / sample_seconds,
        evaluations,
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
        "field_evaluations_per_sample": flex.evaluations,
        "flex": {"train_steps_per_second": flex.steps_per_second, "samples_per_second": flex.samples_per_second},
        "ndarray": {"train_steps_per_second": ndarray.steps_per_second, "samples_per_second": ndarray.samples_per_second},
        "ndarray_over_flex": {
            "train_throughput": ndarray.steps_per_second / flex.steps_per_second,
            "sampling_throughput": ndarray.samples_per_second / flex.samples_per_second,
        },
    });
    emit(serde_json::to_string_pretty(&report)?)?;
    emit(serde_json::to_string_pretty(&atlas_benchmark()?)?)?;
    Ok(())
}

/// Algorithm 1 and batched selection at Push-T scale: 20,000 anchors with 16-d actions and 6-d
/// conditions that are smooth functions of 3 latent coordinates (so the atlas has real structure).
fn atlas_benchmark() -> Result<serde_json::Value> {
    let (count, dim, cond_dim) = (20_000, 16, 6);
    let latent = |i: usize| -> [f64; 3] {
        let f = i as f64;
        [(f * 0.618_034).fract() * 2.0 - 1.0, (f * 0.414_214).fract() * 2.0 - 1.0, (f * 0.732_051).fract() * 2.0 - 1.0]
    };
    let action = |z: [f64; 3], k: usize| (z[0] * (k as f64 * 0.3 + 1.0)).sin() + z[1] * (k as f64 * 0.2).cos() + 0.3 * z[2] * z[0];
    let anchors: Vec<f64> = (0..count).flat_map(|i| (0..dim).map(move |k| action(latent(i), k))).collect();
    let conditions: Vec<f64> = (0..count).flat_map(|i| (0..cond_dim).map(move |k| action(latent(i), k + 40))).collect();
    let config = AtlasConfig { neighbours: 64, rank: RankRule::Energy(0.95), action_weight: 0.1 };
    let start = Instant::now();
    let atlas = AffineProxyAtlas::build(anchors, dim, Some((conditions, cond_dim)), &config)?;
    let build_seconds = start.elapsed().as_secs_f64();
    let queries: Vec<f64> = (0..256).flat_map(|i| (0..dim).map(move |k| action(latent(i * 7 + 3), k) + 0.01)).collect();
    let query_conditions: Vec<f64> = (0..256).flat_map(|i| (0..cond_dim).map(move |k| action(latent(i * 7 + 3), k + 40))).collect();
    let mut timings = serde_json::Map::new();
    for (name, selector) in
        [("joint", Selector::Joint), ("nearest_anchor", Selector::NearestAnchor), ("min_residual", Selector::MinResidual)]
    {
        let start = Instant::now();
        atlas.select(&queries, Some(&query_conditions), selector)?;
        timings.insert(name.into(), (start.elapsed().as_secs_f64() * 1e3).into());
    }
    let ranks = atlas.rank_statistics();
    Ok(serde_json::json!({
        "atlas": {"anchors": count, "action_dim": dim, "cond_dim": cond_dim, "neighbours": 64, "energy": 0.95},
        "build_seconds": build_seconds,
        "rank_median": ranks.median,
        "select_256_queries_ms": timings,
    }))
}
