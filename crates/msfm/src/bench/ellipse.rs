//! `msfm bench ellipse`: training steps/s and samples/s of a config on flex and ndarray, with
//! ndarray's figures as ratios to flex measured in the same process, and the proxy atlas at
//! Push-T scale.

use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result};
use burn::tensor::Device;
use msfm_geometry::{AffineProxyAtlas, AtlasConfig, Geometry, ProxyGeometry, RankRule, Selector};
use msfm_run::RunDir;
use msfm_train::{ExperimentConfig, Policy, Quiet, Which, read_json, train};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

struct Figures {
    steps_per_second: f64,
    samples_per_second: f64,
    evaluations: usize,
}

fn measure(config: &ExperimentConfig, device: &Device, name: &str) -> Result<Figures> {
    let dir = std::env::temp_dir().join(format!("msfm-bench-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    train(config, &dir, device, false, None, &mut Quiet)?;
    // The trainer's own clock covers the update loop only, not data loading or the atlas build.
    let timing: serde_json::Value = read_json(&RunDir::new(&dir).timing())?;
    let steps_per_second =
        timing["steps_per_second"].as_f64().context("timing.json: steps_per_second")?;
    let policy = Policy::load(&dir, Which::Best, device)?;
    let s = &config.sample;
    let solver = policy.deployed.solver(s.steps, s.method, s.delta)?;
    let start = Instant::now();
    policy.sample(s.count, s.seed, &solver, 0, None)?;
    let sample_seconds = start.elapsed().as_secs_f64();
    let evaluations = solver.steps * solver.method.evaluations();
    std::fs::remove_dir_all(&dir).with_context(|| format!("{}: cannot remove", dir.display()))?;
    Ok(Figures {
        steps_per_second,
        samples_per_second: s.count as f64 / sample_seconds,
        evaluations,
    })
}

fn figures_json(f: &Figures) -> serde_json::Value {
    serde_json::json!({"train_steps_per_second": f.steps_per_second, "samples_per_second": f.samples_per_second})
}

/// Trains and samples the config on `only` (a named device) or on flex and ndarray; the atlas
/// at Push-T scale after it. Returns the report.
pub(super) fn run(
    config_path: &Path,
    steps: usize,
    samples: usize,
    only: Option<(String, Device)>,
) -> Result<serde_json::Value> {
    let config = ExperimentConfig::load(
        config_path,
        &[
            format!("train.steps={steps}"),
            format!("train.val_every={steps}"),
            format!("sample.count={samples}"),
        ],
    )?;
    let mut report = serde_json::json!({
        "config": config_path.display().to_string(),
        "train_steps": steps,
        "batch_size": config.train.batch_size,
        "samples": samples,
    });
    let evaluations = match &only {
        Some((name, device)) => {
            let figures = measure(&config, device, name)?;
            report[name.as_str()] = figures_json(&figures);
            figures.evaluations
        }
        None => {
            let flex = measure(&config, &Device::flex(), "flex")?;
            #[allow(deprecated)]
            let ndarray = measure(&config, &Device::ndarray(), "ndarray")?;
            report["flex"] = figures_json(&flex);
            report["ndarray"] = figures_json(&ndarray);
            report["ndarray_over_flex"] = serde_json::json!({
                "train_throughput": ndarray.steps_per_second / flex.steps_per_second,
                "sampling_throughput": ndarray.samples_per_second / flex.samples_per_second,
            });
            flex.evaluations
        }
    };
    report["field_evaluations_per_sample"] = evaluations.into();
    report["atlas_at_pusht_scale"] = atlas_benchmark()?;
    Ok(report)
}

/// Algorithm 1 and batched selection at Push-T scale: 20,000 anchors with 16-d actions and 6-d
/// conditions that are smooth functions of 3 latent coordinates (so the atlas has real structure).
fn atlas_benchmark() -> Result<serde_json::Value> {
    let (count, dim, cond_dim) = (20_000, 16, 6);
    let latent = |i: usize| -> [f64; 3] {
        let f = i as f64;
        [
            (f * 0.618_034).fract() * 2.0 - 1.0,
            (f * 0.414_214).fract() * 2.0 - 1.0,
            (f * 0.732_051).fract() * 2.0 - 1.0,
        ]
    };
    let action = |z: [f64; 3], k: usize| {
        (z[0] * (k as f64 * 0.3 + 1.0)).sin() + z[1] * (k as f64 * 0.2).cos() + 0.3 * z[2] * z[0]
    };
    let anchors: Vec<f64> =
        (0..count).flat_map(|i| (0..dim).map(move |k| action(latent(i), k))).collect();
    let conditions: Vec<f64> =
        (0..count).flat_map(|i| (0..cond_dim).map(move |k| action(latent(i), k + 40))).collect();
    let config = AtlasConfig { neighbours: 64, rank: RankRule::Energy(0.95), action_weight: 0.1 };
    let start = Instant::now();
    let atlas = AffineProxyAtlas::build(anchors, dim, Some((conditions, cond_dim)), &config)?;
    let build_seconds = start.elapsed().as_secs_f64();
    let queries: Vec<f64> =
        (0..256).flat_map(|i| (0..dim).map(move |k| action(latent(i * 7 + 3), k) + 0.01)).collect();
    let query_conditions: Vec<f64> = (0..256)
        .flat_map(|i| (0..cond_dim).map(move |k| action(latent(i * 7 + 3), k + 40)))
        .collect();
    let mut timings = serde_json::Map::new();
    for (name, selector) in [
        ("joint", Selector::Joint),
        ("nearest_anchor", Selector::NearestAnchor),
        ("min_residual", Selector::MinResidual),
    ] {
        let start = Instant::now();
        atlas.select(&queries, Some(&query_conditions), selector)?;
        timings.insert(name.into(), (start.elapsed().as_secs_f64() * 1e3).into());
    }
    let ranks = atlas.rank_statistics();
    let in_plan = joint_velocity_in_a_plan(atlas, &queries, &query_conditions)?;
    Ok(serde_json::json!({
        "atlas": {"anchors": count, "action_dim": dim, "cond_dim": cond_dim, "neighbours": 64, "energy": 0.95},
        "build_seconds": build_seconds,
        "rank_median": ranks.median,
        "select_256_queries_ms": timings,
        "joint_velocity_256_rows_ms": in_plan,
    }))
}

/// The MSFM field's geometry under the joint selector for 256 rows, once per evaluation with
/// no state (every call a fresh search) and within a plan ([`Geometry::plan`]: each row's
/// search starts from its previous argmin), at states on the data and at Gaussian noise
/// (`t = 0`).
fn joint_velocity_in_a_plan(
    atlas: AffineProxyAtlas,
    near: &[f64],
    conditions: &[f64],
) -> Result<serde_json::Value> {
    let geometry = ProxyGeometry { atlas: std::sync::Arc::new(atlas), selector: Selector::Joint };
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let noise: Vec<f64> = (0..near.len()).map(|_| StandardNormal.sample(&mut rng)).collect();
    let w = vec![0.1; near.len()];
    let ms = |start: Instant| start.elapsed().as_secs_f64() * 1e3;
    let mut figures = serde_json::Map::new();
    for (name, x) in [("on_the_data", near), ("gaussian_noise", noise.as_slice())] {
        let start = Instant::now();
        let stateless = geometry.velocity(x, Some(conditions), &w, 1.0, 1.0)?;
        let every_call = ms(start);
        let start = Instant::now();
        let plan = geometry.plan(Some(conditions.to_vec()))?;
        let prepare = ms(start);
        let start = Instant::now();
        let first = plan.velocity(x, &w, 1.0, 1.0)?;
        let first_ms = ms(start);
        let start = Instant::now();
        plan.velocity(x, &w, 1.0, 1.0)?;
        let repeat_ms = ms(start);
        if first != stateless {
            anyhow::bail!("the plan's joint selection differs from the full search at {name}");
        }
        figures.insert(
            name.into(),
            serde_json::json!({"full_search": every_call, "plan_prepare": prepare, "in_plan_first": first_ms, "in_plan_repeat": repeat_ms}),
        );
    }
    Ok(figures.into())
}
