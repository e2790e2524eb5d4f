//! `msfm report`: the figures of a run, from its `metrics.jsonl` and `samples-best.json`.

use std::path::Path;

use anyhow::{Context, Result, bail};
use msfm_plot::{log10_histogram, log_lines, trajectories_2d};
use msfm_train::{Decoder, Experiment, ExperimentConfig};
use serde_json::Value;

fn read_json(path: &Path) -> Result<Value> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}: cannot read", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{}: not valid JSON", path.display()))
}

fn pairs(value: &Value) -> Vec<(f64, f64)> {
    value
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|p| Some((p.get(0)?.as_f64()?, p.get(1)?.as_f64()?)))
                .collect()
        })
        .unwrap_or_default()
}

/// Plans drawn in `plans.png`.
const PLANS_SHOWN: usize = 48;

/// Writes `figures/losses.png`, `figures/terminal_errors.png`, and `figures/trajectories.png`
/// (2-D states) or `figures/plans.png` (decoded Push-T plans) or
/// `figures/rotation_deviation.png` (SO(3) blocks).
pub fn write(run: &Path, baseline: Option<&Path>) -> Result<()> {
    let metrics_path = run.join("metrics.jsonl");
    let text = std::fs::read_to_string(&metrics_path)
        .with_context(|| format!("{}: cannot read (is this a run directory?)", metrics_path.display()))?;
    let records: Vec<Value> = text
        .lines()
        .enumerate()
        .map(|(i, l)| serde_json::from_str(l).with_context(|| format!("{} line {}: not JSON", metrics_path.display(), i + 1)))
        .collect::<Result<_>>()?;
    let figures = run.join("figures");
    std::fs::create_dir_all(&figures).with_context(|| format!("{}: cannot create", figures.display()))?;
    let mut series = Vec::new();
    for (split, key, label) in [
        ("train", "parallel", "train parallel ‖P(w−u)‖²"),
        ("train", "normal", "train normal residual ‖Qu+αr‖²"),
        ("train", "loss", "train loss"),
        ("val", "val_parallel", "val parallel"),
        ("val", "val_normal", "val normal residual"),
        ("val", "val_loss", "val loss"),
        ("val", "val_score", "val integrated score (selects)"),
    ] {
        let points: Vec<(f64, f64)> = records
            .iter()
            .filter(|r| r["split"] == split)
            .filter_map(|r| Some((r["step"].as_f64()?, r[key].as_f64()?)))
            .collect();
        if !points.is_empty() {
            series.push((label.to_string(), points));
        }
    }
    if series.is_empty() {
        bail!("{}: no loss records", metrics_path.display());
    }
    log_lines(&figures.join("losses.png"), "Losses", "step", &series)?;

    let samples_path = run.join("samples-best.json");
    let samples = read_json(&samples_path)?;
    let config = ExperimentConfig::load(&run.join("config.toml"), &[])?;
    let experiment = Experiment::build(&config, Some(run))?;
    if experiment.dim() == 2 {
        let data: Vec<(f64, f64)> = (0..experiment.targets.len())
            .map(|i| {
                let z = experiment.targets.target(i);
                (z[0], z[1])
            })
            .collect();
        let trajectories: Vec<Vec<(f64, f64)>> =
            samples["trajectories"].as_array().map(|a| a.iter().map(pairs).collect()).unwrap_or_default();
        let title = format!("{} sampling trajectories", config.experiment.name);
        trajectories_2d(&figures.join("trajectories.png"), &title, &data, &trajectories, &pairs(&samples["points"]))?;
    }
    if let (Some(demos), Some(plans)) = (&experiment.demonstrations, samples["decoded"].as_array())
        && matches!(demos.decoder, Decoder::Clip { .. })
    {
        // Plans are horizons of 2-D pusher targets: draw each as a path, over the demonstrated
        // targets of the same horizons.
        let split = serde_json::from_value(samples["split"].clone()).unwrap_or(config.sample.split);
        let shown = plans.len().min(PLANS_SHOWN);
        let truth = &demos.rows(split)?.raw;
        let demonstrated: Vec<(f64, f64)> =
            (0..shown).flat_map(|i| truth.target(i).chunks(2).map(|p| (p[0], p[1])).collect::<Vec<_>>()).collect();
        let paths: Vec<Vec<(f64, f64)>> = plans[..shown]
            .iter()
            .map(|p| {
                let values: Vec<f64> = p.as_array().map(|a| a.iter().filter_map(Value::as_f64).collect()).unwrap_or_default();
                values.chunks(2).map(|xy| (xy[0], xy[1])).collect()
            })
            .collect();
        let title = format!("{}: {shown} decoded plans (lines) and their demonstrations (dots), px", config.experiment.name);
        trajectories_2d(&figures.join("plans.png"), &title, &demonstrated, &paths, &[])?;
    }
    let errors: Vec<f64> = samples["off_proxy"]
        .as_array()
        .with_context(|| format!("{}: no off_proxy array", samples_path.display()))?
        .iter()
        .filter_map(Value::as_f64)
        .collect();
    log10_histogram(&figures.join("terminal_errors.png"), "Terminal off-proxy error", "log10 error", &errors, 30)?;
    if let Some(deviations) = samples["rotation_deviation"].as_array().filter(|d| !d.is_empty()) {
        let deviations: Vec<f64> = deviations.iter().filter_map(Value::as_f64).collect();
        let title = "Pre-projection rotation deviation ‖M − Π(M)‖_F, every token of every plan";
        log10_histogram(&figures.join("rotation_deviation.png"), title, "log10 deviation", &deviations, 30)?;
    }
    crate::report_eval::write(run, baseline, &figures)?;
    eprintln!("figures written to {}", figures.display());
    Ok(())
}
