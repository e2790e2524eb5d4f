//! `msfm report`: the figures of a run, from its `metrics.jsonl` and `samples-best.json`.

use std::path::Path;

use anyhow::{Result, bail};
use msfm_plot::{log_lines, log10_histogram, trajectories_2d};
use msfm_run::RunDir;
use msfm_train::{
    Experiment, ExperimentConfig, MetricsLog, MetricsRecord, PlanView, RecordSplit, Samples, Which,
};

use crate::cli::ReportArgs;
use crate::emit;

mod eval;

/// Plans drawn in `plans.png`.
const PLANS_SHOWN: usize = 48;

/// `(x, y)` pairs of a flat list of 2-D points (a trailing odd value is ignored).
fn pairs(values: &[f64]) -> Vec<(f64, f64)> {
    values.chunks_exact(2).map(|p| (p[0], p[1])).collect()
}

/// The leading two coordinates of each state.
fn points(states: &[Vec<f64>]) -> Vec<(f64, f64)> {
    states.iter().filter(|z| z.len() >= 2).map(|z| (z[0], z[1])).collect()
}

pub(crate) fn run(args: ReportArgs) -> Result<()> {
    match (args.run, args.study) {
        (Some(run), _) => write(&run, args.baseline.as_deref()),
        (None, Some(dir)) => {
            let figure = super::study::curve_figure(&dir, args.baseline.as_deref())?;
            emit(serde_json::json!({ "figure": figure.display().to_string() }).to_string())
        }
        (None, None) => bail!("give --run <RUN_DIR> or --study <DIR>"),
    }
}

/// Writes `figures/losses.png`, `figures/terminal_errors.png`, and `figures/trajectories.png`
/// (2-D states) or `figures/plans.png` (decoded 2-D waypoints) or
/// `figures/rotation_deviation.png` (SO(3) blocks).
fn write(run: &Path, baseline: Option<&Path>) -> Result<()> {
    let metrics_path = RunDir::new(run).metrics_log();
    if !metrics_path.exists() {
        bail!("{}: cannot read (is this a run directory?)", metrics_path.display());
    }
    let records = MetricsLog::read(&metrics_path)?;
    let figures = RunDir::new(run).figures();
    std::fs::create_dir_all(&figures)
        .map_err(|e| anyhow::anyhow!("{}: cannot create: {e}", figures.display()))?;
    type Field = fn(&MetricsRecord) -> Option<f64>;
    let curves: [(RecordSplit, Field, &str); 7] = [
        (RecordSplit::Train, |r| r.parallel, "train parallel ‖P(w−u)‖²"),
        (RecordSplit::Train, |r| r.normal, "train normal residual ‖Qu+αr‖²"),
        (RecordSplit::Train, |r| r.loss, "train loss"),
        (RecordSplit::Val, |r| r.val_parallel, "val parallel"),
        (RecordSplit::Val, |r| r.val_normal, "val normal residual"),
        (RecordSplit::Val, |r| r.val_loss, "val loss"),
        (RecordSplit::Val, |r| r.val_score, "val integrated score"),
    ];
    let mut series = Vec::new();
    for (split, field, label) in curves {
        let points: Vec<(f64, f64)> = records
            .iter()
            .filter(|r| r.split == split)
            .filter_map(|r| Some((r.step as f64, field(r)?)))
            .collect();
        if !points.is_empty() {
            series.push((label.to_string(), points));
        }
    }
    if series.is_empty() {
        bail!("{}: no loss records", metrics_path.display());
    }
    log_lines(&figures.join("losses.png"), "Losses", "step", &series)?;

    let samples = Samples::read(&RunDir::new(run).samples(Which::Best.name()))?;
    let config = ExperimentConfig::load_resolved(&RunDir::new(run).config())?;
    let experiment = Experiment::build(&config, Some(run))?;
    match experiment.task.plan_view() {
        PlanView::Points => {
            let training = experiment.training();
            let data: Vec<(f64, f64)> =
                (0..training.len()).flat_map(|i| pairs(&training.target(i)[..2])).collect();
            let trajectories: Vec<Vec<(f64, f64)>> =
                samples.trajectories.iter().map(|t| points(t)).collect();
            let title = format!("{} sampling trajectories", config.experiment.name);
            trajectories_2d(
                &figures.join("trajectories.png"),
                &title,
                &data,
                &trajectories,
                &points(&samples.points),
            )?;
        }
        PlanView::Waypoints => {
            // Plans are horizons of 2-D pusher targets: draw each as a path, over the
            // demonstrated targets of the same horizons.
            let split = samples.split.unwrap_or(config.sample.split);
            if let Some(rows) = experiment.task.split(split)? {
                let shown = samples.decoded.len().min(PLANS_SHOWN).min(rows.raw.len());
                let demonstrated: Vec<(f64, f64)> =
                    (0..shown).flat_map(|i| pairs(rows.raw.target(i))).collect();
                let paths: Vec<Vec<(f64, f64)>> =
                    samples.decoded[..shown].iter().map(|p| pairs(p)).collect();
                let title = format!(
                    "{}: {shown} decoded plans (lines) and their demonstrations (dots), px",
                    config.experiment.name
                );
                trajectories_2d(&figures.join("plans.png"), &title, &demonstrated, &paths, &[])?;
            }
        }
        PlanView::Commands => {}
    }
    log10_histogram(
        &figures.join("terminal_errors.png"),
        "Terminal off-proxy error",
        "log10 error",
        &samples.off_proxy,
        30,
    )?;
    if !samples.rotation_deviation.is_empty() {
        let title = "Pre-projection rotation deviation ‖M − Π(M)‖_F, every token of every plan";
        log10_histogram(
            &figures.join("rotation_deviation.png"),
            title,
            "log10 deviation",
            &samples.rotation_deviation,
            30,
        )?;
    }
    eval::write(run, baseline, &figures)?;
    say!("figures written to {}", figures.display());
    Ok(())
}
