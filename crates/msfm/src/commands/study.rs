//! `msfm study`: one config trained over several seeds, each run evaluated (its sampled plans
//! and, for Push-T, closed loop for each chosen checkpoint), and one table of the means with
//! 95 % intervals across seeds and the pooled Wilson interval over every episode.
//!
//! Resumable by construction: each seed is an ordinary run directory (`seed<k>/`), resumed from
//! its last checkpoint when it did not finish, and an evaluation that already has its file is
//! read rather than run again. A rerun of the same command after a stopped session therefore
//! continues where it stopped; a changed config for an existing run is refused.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use burn::tensor::Device;
use msfm_eval::pusht::{
    EvalRequest, InitMapping, Protocol, SuccessTotals, evaluate, protocol_name,
};
use msfm_eval::{mean_interval, wilson};
use msfm_run::RunDir;
use msfm_train::{
    DataSection, Deployed, ExperimentConfig, MANIFEST_FILE, Manifest, MetricsLog, STATE_FILE,
    Summary, TrainObserver, TrainerState, Which, existing_dir, export_bundle, memory, read_json,
    train, write_atomic,
};
use serde::{Deserialize, Serialize};
use serde_json::Value;

use super::Bar;
use super::sample::sample_and_write;
use crate::cli::{ClosedLoopArg, InitArg, StudyArgs, parse_seeds};
use crate::{device, emit};

mod robosuite;

/// The closed-loop part of a study.
#[derive(Clone, Debug)]
struct ClosedLoop {
    /// Checkpoints to evaluate in each run.
    checkpoints: Vec<Which>,
    /// Episodes: protocol seeds (Push-T) or reset seeds (robosuite).
    episodes: std::ops::Range<usize>,
    /// Step limit per episode (default: the protocol's).
    max_steps: Option<usize>,
    simulator: Simulator,
}

/// Where the episodes run.
#[derive(Clone, Debug)]
enum Simulator {
    /// The native Push-T simulator (`msfm eval pusht`).
    Pusht {
        init: InitMapping,
        disturb: bool,
        /// The protocol file (default: under the config's data root).
        protocol: Option<PathBuf>,
    },
    /// Square in robosuite 1.4.1, through the policy served on a loopback port.
    Robosuite(robosuite::Client),
}

impl Simulator {
    fn name(&self) -> &'static str {
        match self {
            Self::Pusht { .. } => "pusht",
            Self::Robosuite(_) => "robosuite",
        }
    }
}

/// What `msfm study` was asked for.
struct StudyRequest {
    config: PathBuf,
    overrides: Vec<String>,
    seeds: Vec<u64>,
    dir: Option<PathBuf>,
    closed_loop: Option<ClosedLoop>,
    /// Train the first seed in stages of this many updates and evaluate its last checkpoint
    /// closed loop after each: the success-against-training curve.
    curve_every: Option<usize>,
    max_memory: Option<u64>,
}

/// The figures of the runs' sampled-plan evaluations (`metrics.json`) that the table carries,
/// as JSON pointers; an absent or null figure (the ellipse has no action error) is left out.
const SAMPLE_FIGURES: [(&str, &str); 8] = [
    ("selected_epoch", "/checkpoint_epoch"),
    ("off_proxy_mean", "/off_proxy/mean"),
    ("off_proxy_median", "/off_proxy/median"),
    ("nearest_data_mean", "/nearest_data_mean"),
    ("analytic_residual_mean", "/analytic_residual_mean"),
    ("action_mse_normalized", "/action_mse_normalized"),
    ("integrated_score", "/integrated_score"),
    ("rotation_deviation", "/rotation_deviation/mean"),
];

/// A sampled-plan figure across seeds.
#[derive(Debug, Serialize)]
struct SampleFigure {
    figure: &'static str,
    #[serde(flatten)]
    across: AcrossSeeds,
}

/// One figure across seeds.
#[derive(Debug, Serialize)]
struct AcrossSeeds {
    mean: f64,
    /// Student-t 95 % interval of the mean over seeds (zero width for one seed).
    ci95: [f64; 2],
    /// Per seed, in the study's seed order.
    values: Vec<f64>,
}

impl AcrossSeeds {
    fn of(values: Vec<f64>) -> Self {
        let (mean, (low, high)) = mean_interval(&values);
        Self { mean, ci95: [low, high], values }
    }
}

/// One checkpoint's closed-loop figures across seeds.
#[derive(Debug, Serialize)]
struct ClosedLoopSummary {
    checkpoint: String,
    /// The epoch each seed's checkpoint completes (absent without epoch batches).
    epoch: Option<AcrossSeeds>,
    success_rate: AcrossSeeds,
    mean_max_reward: AcrossSeeds,
    mean_final_coverage: AcrossSeeds,
    /// Mean off-proxy error of the executed plans (MSFM's bound, FM's distance from it).
    off_proxy_per_plan: AcrossSeeds,
    /// Every episode of every seed as one sample.
    pooled: Pooled,
    /// The evaluation file of each seed.
    files: Vec<String>,
}

#[derive(Debug, Serialize)]
struct Pooled {
    successes: usize,
    episodes: usize,
    rate: f64,
    wilson95: [f64; 2],
}

#[derive(Debug, Serialize)]
struct StudyReport {
    config: String,
    overrides: Vec<String>,
    method: String,
    seeds: Vec<u64>,
    runs: Vec<String>,
    /// The selected checkpoint's sampled-plan figures.
    samples: Vec<SampleFigure>,
    closed_loop: Vec<ClosedLoopSummary>,
    /// Where the episodes ran: `pusht` or `robosuite` (whose reward is the shaped task progress).
    simulator: Option<String>,
    curve: Option<Curve>,
}

/// The first seed's last checkpoint, evaluated closed loop after every stage of training.
#[derive(Debug, Serialize, Deserialize)]
struct Curve {
    seed: u64,
    every: usize,
    /// The update of the checkpoint validation selected, for reading it off the curve.
    selected_step: Option<u64>,
    /// The update of the checkpoint the integrated score ranked best (`train.track_score`).
    score_selected_step: Option<u64>,
    points: Vec<CurvePoint>,
}

/// Point `step`: the last checkpoint after `step` updates (fewer if the run stopped early).
#[derive(Debug, Serialize, Deserialize)]
struct CurvePoint {
    step: usize,
    successes: usize,
    episodes: usize,
    wilson95: [f64; 2],
    mean_max_reward: f64,
    off_proxy_per_plan: f64,
    file: String,
}

pub(crate) fn run(args: StudyArgs) -> Result<()> {
    let checkpoints = args.checkpoints.into_iter().map(Which::from).collect();
    let episodes = |default: std::ops::Range<usize>| match &args.episodes {
        Some(text) => msfm_eval::parse_range("--episodes", text, usize::MAX),
        None => Ok(default),
    };
    let p = args.protocol;
    let closed_loop = match args.closed_loop {
        ClosedLoopArg::None => None,
        ClosedLoopArg::Pusht => Some(ClosedLoop {
            checkpoints,
            episodes: episodes(0..50)?,
            max_steps: p.max_steps,
            simulator: Simulator::Pusht {
                init: p.init.into(),
                disturb: p.disturb,
                protocol: p.protocol,
            },
        }),
        ClosedLoopArg::Robosuite => {
            if p.disturb || p.protocol.is_some() || p.init != InitArg::Legacy {
                bail!(
                    "--disturb, --protocol and --init are Push-T protocol flags; --closed-loop robosuite takes none of them"
                );
            }
            Some(ClosedLoop {
                checkpoints,
                episodes: episodes(robosuite::PROTOCOL_SEEDS)?,
                max_steps: p.max_steps,
                simulator: Simulator::Robosuite(robosuite::Client::find(&args.clients)?),
            })
        }
    };
    let request = StudyRequest {
        config: args.config,
        overrides: args.overrides,
        seeds: parse_seeds(&args.seeds)?,
        dir: args.dir,
        closed_loop,
        curve_every: args.curve_every,
        max_memory: args.max_memory,
    };
    let mut bar = Bar::new();
    let done = study(&request, &device(args.device)?, &mut bar);
    bar.finish();
    done
}

/// Trains and evaluates every seed (resuming whatever is there), then writes `study.json` and
/// `study.md` in the study directory and prints the JSON.
fn study(request: &StudyRequest, device: &Device, observer: &mut dyn TrainObserver) -> Result<()> {
    if request.seeds.is_empty() {
        bail!("--seeds: a study needs at least one seed");
    }
    let base = ExperimentConfig::load(&request.config, &request.overrides)?;
    let dir = request
        .dir
        .clone()
        .unwrap_or_else(|| Path::new("runs").join(format!("study-{}", base.experiment.name)));
    let curve = match (request.curve_every, &request.closed_loop) {
        (Some(every), Some(spec)) => Some((every, spec)),
        (Some(_), None) => {
            bail!("--curve-every needs a closed-loop evaluation (--closed-loop pusht or robosuite)")
        }
        (None, _) => None,
    };
    if let Some(ClosedLoop { simulator: Simulator::Robosuite(_), .. }) = &request.closed_loop
        && !matches!(base.data, DataSection::Square(_))
    {
        bail!(
            "--closed-loop robosuite: {} is not a Square config (data.kind = \"square\")",
            request.config.display()
        );
    }
    if let Some(spec) = &request.closed_loop
        && spec.checkpoints.contains(&Which::BestScore)
        && !base.train.track_score
    {
        bail!(
            "--checkpoints best_score: the runs keep no such checkpoint; add --set train.track_score=true (or set it in the config)"
        );
    }
    let mut runs = Vec::new();
    for &seed in &request.seeds {
        let run_dir = dir.join(format!("seed{seed}"));
        let mut overrides = request.overrides.clone();
        overrides.push(format!("experiment.seed={seed}"));
        let config = ExperimentConfig::load(&request.config, &overrides)?;
        let staged = if runs.is_empty() { curve } else { None };
        train_seed(&config, &run_dir, runs.first(), staged, device, request.max_memory, observer)?;
        // Evaluated as soon as it has trained, so that a study stopped in a later seed keeps
        // this one's evaluations; `closed_loop_across` reads them back.
        if let Some(spec) = &request.closed_loop {
            for &which in &spec.checkpoints {
                evaluated(&run_dir, &run_dir, which, spec, None, device)?;
            }
        }
        runs.push(run_dir);
    }
    let samples = SAMPLE_FIGURES
        .iter()
        .filter_map(|&(name, pointer)| {
            let values: Vec<f64> = runs
                .iter()
                .filter_map(|run| {
                    read_json::<Value>(&RunDir::new(run).metrics()).ok()?.pointer(pointer)?.as_f64()
                })
                .collect();
            (values.len() == runs.len())
                .then(|| SampleFigure { figure: name, across: AcrossSeeds::of(values) })
        })
        .collect();
    let closed_loop = match &request.closed_loop {
        Some(spec) => spec
            .checkpoints
            .iter()
            .map(|&which| closed_loop_across(&runs, which, spec, device))
            .collect::<Result<_>>()?,
        None => Vec::new(),
    };
    let report = StudyReport {
        config: request.config.display().to_string(),
        overrides: request.overrides.clone(),
        method: format!("{:?}", base.experiment.method).to_lowercase(),
        seeds: request.seeds.clone(),
        runs: runs.iter().map(|r| r.display().to_string()).collect(),
        samples,
        closed_loop,
        simulator: request.closed_loop.as_ref().map(|spec| spec.simulator.name().into()),
        curve: match curve {
            Some((every, spec)) => {
                Some(read_curve(&runs[0], request.seeds[0], every, &base, spec)?)
            }
            None => None,
        },
    };
    let text = serde_json::to_string_pretty(&report)?;
    write_atomic(&dir.join("study.json"), text.as_bytes())?;
    write_atomic(&dir.join("study.md"), markdown(&report).as_bytes())?;
    emit(text)
}

/// Trains one seed's run to the end unless it finished before (its `metrics.json`, written
/// after the final evaluation, is there), resuming a partial one. With `curve` it trains in
/// stages first ([`train_curve`]). A new run reuses the first run's atlas cache, which depends
/// on the data and geometry only.
fn train_seed(
    config: &ExperimentConfig,
    run_dir: &Path,
    first_run: Option<&PathBuf>,
    curve: Option<(usize, &ClosedLoop)>,
    device: &Device,
    max_memory: Option<u64>,
    observer: &mut dyn TrainObserver,
) -> Result<()> {
    let files = RunDir::new(run_dir);
    let saved = files.config();
    if saved.exists() {
        let recorded =
            ExperimentConfig { data: config.data.with_recorded_root(), ..config.clone() };
        if ExperimentConfig::load_resolved(&saved)? != recorded {
            bail!(
                "{}: this run was trained with a different config than the study's now (changed --set or config file); \
                 use another --dir or restore the config",
                saved.display()
            );
        }
    }
    let finished_before = files.metrics().exists();
    if !finished_before {
        memory::check(config, max_memory)?;
        if let Some(first) = first_run.map(RunDir::new)
            && !files.atlas_cache().exists()
            && first.atlas_cache().exists()
        {
            std::fs::create_dir_all(run_dir)
                .with_context(|| format!("creating {}", run_dir.display()))?;
            std::fs::copy(first.atlas_cache(), files.atlas_cache())
                .with_context(|| format!("copying the atlas into {}", run_dir.display()))?;
        }
    }
    if let Some((every, spec)) = curve {
        train_curve(config, run_dir, every, spec, device, observer)?;
    }
    if finished_before {
        say!("{}: finished before, reusing it", run_dir.display());
        return Ok(());
    }
    say!("{}: training (seed {})", run_dir.display(), config.experiment.seed);
    let outcome = train(config, run_dir, device, true, None, observer)?;
    if !outcome.finished {
        bail!("{}: training stopped before its last step", run_dir.display());
    }
    sample_and_write(run_dir, Which::Best, msfm_train::SampleRequest::default(), device, true)?;
    Ok(())
}

/// The curve: trains to each stage's last step, keeps the `last` checkpoint of that moment as a
/// bundle (`curve/step<N>/bundle/`) and evaluates it closed loop. A stage with its evaluation is
/// done; one with its bundle only (a session stopped during the evaluation, or training
/// driven stage by stage outside the study) is evaluated without training again.
fn train_curve(
    config: &ExperimentConfig,
    run_dir: &Path,
    every: usize,
    spec: &ClosedLoop,
    device: &Device,
    observer: &mut dyn TrainObserver,
) -> Result<()> {
    for stop in curve_stops(every, config.train.steps) {
        let point = curve_point(run_dir, stop);
        let bundle = point.join(CURVE_BUNDLE);
        if !evaluation_file(config, &point, Which::Last, spec)?.exists() {
            if !bundle.join(MANIFEST_FILE).exists() {
                if let Some(state) = last_state(run_dir)?
                    && state.step > stop
                {
                    bail!(
                        "{}: trained to step {} without keeping step {stop}; a curve needs a run trained in stages (use another --dir)",
                        run_dir.display(),
                        state.step
                    );
                }
                say!(
                    "{}: training to step {stop} (seed {}, curve)",
                    run_dir.display(),
                    config.experiment.seed
                );
                train(config, run_dir, device, true, Some(stop), observer)?;
                export_bundle(&existing_dir(run_dir, Which::Last), &bundle)?;
            }
            evaluated(run_dir, &point, Which::Last, spec, Some(&bundle), device)?;
        }
        // A run that ended inside this stage (early, by patience, or at its last step) has no later one.
        if let Some(state) = last_state(run_dir)?
            && state.step <= stop
            && (state.stopped_early || state.step >= config.train.steps)
        {
            break;
        }
    }
    Ok(())
}

/// The bundle a curve point keeps of the `last` checkpoint it evaluated.
const CURVE_BUNDLE: &str = "bundle";

/// The state of a run's `last` checkpoint, if it has one.
fn last_state(run: &Path) -> Result<Option<TrainerState>> {
    let file = existing_dir(run, Which::Last).join(STATE_FILE);
    Ok(if file.exists() { Some(read_json(&file)?) } else { None })
}

/// What a study reads of an evaluation's totals, in `msfm eval pusht`'s schema, which the
/// robosuite client writes too.
#[derive(Debug, Deserialize)]
struct Outcome {
    episodes: usize,
    success: SuccessTotals,
    mean_max_reward: f64,
    mean_final_coverage: f64,
    off_proxy_per_plan: Summary,
}

/// One checkpoint's closed-loop evaluation in every run (read from its file when it exists).
fn closed_loop_across(
    runs: &[PathBuf],
    which: Which,
    spec: &ClosedLoop,
    device: &Device,
) -> Result<ClosedLoopSummary> {
    let totals: Vec<(PathBuf, Outcome)> = runs
        .iter()
        .map(|run| evaluated(run, run, which, spec, None, device))
        .collect::<Result<_>>()?;
    let across = |figure: fn(&Outcome) -> f64| {
        AcrossSeeds::of(totals.iter().map(|(_, t)| figure(t)).collect())
    };
    let (successes, episodes) =
        totals.iter().fold((0, 0), |(k, n), (_, t)| (k + t.success.count, n + t.episodes));
    let (low, high) = wilson(successes, episodes);
    let epochs: Option<Vec<f64>> = runs
        .iter()
        .map(|run| {
            Ok(read_json::<Manifest>(&existing_dir(run, which).join(MANIFEST_FILE))?
                .epoch
                .map(|e| e as f64))
        })
        .collect::<Result<_>>()?;
    Ok(ClosedLoopSummary {
        checkpoint: which.name().into(),
        epoch: epochs.map(AcrossSeeds::of),
        success_rate: across(|t| t.success.rate),
        mean_max_reward: across(|t| t.mean_max_reward),
        mean_final_coverage: across(|t| t.mean_final_coverage),
        off_proxy_per_plan: across(|t| t.off_proxy_per_plan.mean),
        pooled: Pooled {
            successes,
            episodes,
            rate: successes as f64 / episodes.max(1) as f64,
            wilson95: [low, high],
        },
        files: totals.iter().map(|(f, _)| f.display().to_string()).collect(),
    })
}

/// The closed-loop evaluation of `run`'s `which` checkpoint (or of `bundle`, a copy of it),
/// written under `output` (a run, or one of its curve points), or read back when its file
/// exists: the file and its totals.
fn evaluated(
    run: &Path,
    output: &Path,
    which: Which,
    spec: &ClosedLoop,
    bundle: Option<&Path>,
    device: &Device,
) -> Result<(PathBuf, Outcome)> {
    let config = ExperimentConfig::load_resolved(&RunDir::new(run).config())?;
    let file = evaluation_file(&config, output, which, spec)?;
    if !file.exists() {
        say!("{}: closed loop, {} checkpoint", output.display(), which.name());
        let policy = match bundle {
            Some(dir) => Deployed::open(dir, device)?,
            None => Deployed::open_checkpoint(run, which, device)?,
        };
        match &spec.simulator {
            Simulator::Pusht { init, disturb, protocol } => {
                let request = EvalRequest {
                    run: output.to_path_buf(),
                    which,
                    seeds: spec.episodes.clone(),
                    init: *init,
                    disturb: *disturb,
                    max_steps: spec.max_steps,
                    protocol: protocol.clone(),
                    force: false,
                };
                evaluate(&policy, &request)?;
            }
            Simulator::Robosuite(client) => {
                let DataSection::Square(square) = &config.data else {
                    bail!("{}: --closed-loop robosuite needs a Square run", run.display());
                };
                let evaluation = robosuite::Evaluation {
                    output,
                    checkpoint: which.name(),
                    seeds: spec.episodes.clone(),
                    max_steps: spec.max_steps.unwrap_or(robosuite::PROTOCOL_STEPS),
                    hdf5: &square.file(),
                };
                robosuite::evaluate(policy, &evaluation, client)?;
            }
        }
    }
    let totals = read_json(&file)?;
    Ok((file, totals))
}

/// Where [`evaluated`] writes: `eval pusht`'s or the robosuite client's file name under `output`.
fn evaluation_file(
    config: &ExperimentConfig,
    output: &Path,
    which: Which,
    spec: &ClosedLoop,
) -> Result<PathBuf> {
    let name = match &spec.simulator {
        Simulator::Pusht { init, disturb, protocol } => {
            let protocol_path =
                protocol.clone().unwrap_or_else(|| Protocol::path(&config.data.data_root()));
            let protocol = Protocol::read(&protocol_path)?;
            let max_steps = spec.max_steps.unwrap_or(protocol.max_steps);
            protocol_name(*init, *disturb, which, &spec.episodes, max_steps, &protocol)
        }
        Simulator::Robosuite(_) => robosuite::result_name(
            which.name(),
            &spec.episodes,
            spec.max_steps.unwrap_or(robosuite::PROTOCOL_STEPS),
        ),
    };
    Ok(RunDir::new(output).eval_file(&format!("{name}.json")))
}

/// The curve's stages: every `every` updates, and the last step.
fn curve_stops(every: usize, total: usize) -> Vec<usize> {
    (1..).map(|k| k * every).take_while(|&stop| stop < total).chain([total]).collect()
}

/// The step of a run's `last` checkpoint.
fn last_step(run: &Path) -> Result<usize> {
    Ok(read_json::<Manifest>(&existing_dir(run, Which::Last).join(MANIFEST_FILE))?.step)
}

/// The directory of one curve point's evaluation.
fn curve_point(run: &Path, stop: usize) -> PathBuf {
    run.join("curve").join(format!("step{stop}"))
}

/// The curve's points from their evaluation files.
fn read_curve(
    run: &Path,
    seed: u64,
    every: usize,
    config: &ExperimentConfig,
    spec: &ClosedLoop,
) -> Result<Curve> {
    let mut points = Vec::new();
    // A run that stops early (patience) ends inside a stage: that stage's point is its last step.
    let last_step = last_step(run)?;
    for stop in curve_stops(every, config.train.steps) {
        let file = evaluation_file(config, &curve_point(run, stop), Which::Last, spec)?;
        if !file.exists() {
            break; // the run stopped early before this stage
        }
        let totals: Outcome = read_json(&file)?;
        points.push(CurvePoint {
            step: stop.min(last_step),
            successes: totals.success.count,
            episodes: totals.episodes,
            wilson95: totals.success.wilson95,
            mean_max_reward: totals.mean_max_reward,
            off_proxy_per_plan: totals.off_proxy_per_plan.mean,
            file: file.display().to_string(),
        });
    }
    let selected_step = read_json::<Value>(&RunDir::new(run).metrics())
        .ok()
        .and_then(|m| m["checkpoint_step"].as_u64());
    let score_manifest = existing_dir(run, Which::BestScore).join(MANIFEST_FILE);
    let score_selected_step = read_json::<Manifest>(&score_manifest).ok().map(|m| m.step as u64);
    Ok(Curve { seed, every, selected_step, score_selected_step, points })
}

/// The study as a Markdown table: one row per figure, mean [interval] and the per-seed values.
fn markdown(report: &StudyReport) -> String {
    let seeds: Vec<String> = report.seeds.iter().map(|s| format!("seed {s}")).collect();
    let mut text = format!(
        "# Study: {} ({}), seeds {:?}\n\n`{}`{}\n\n| figure | mean [95 % interval] | {} |\n|---|---|{}\n",
        report.config,
        report.method,
        report.seeds,
        report.config,
        report.overrides.iter().map(|o| format!(" `--set {o}`")).collect::<String>(),
        seeds.join(" | "),
        "---|".repeat(seeds.len())
    );
    let mut row = |name: &str, figure: &AcrossSeeds| {
        let values: Vec<String> = figure.values.iter().map(|&v| readable(v)).collect();
        let [low, high] = figure.ci95.map(readable);
        text.push_str(&format!(
            "| {name} | {} [{low}, {high}] | {} |\n",
            readable(figure.mean),
            values.join(" | ")
        ));
    };
    for sample in &report.samples {
        row(sample.figure, &sample.across);
    }
    for summary in &report.closed_loop {
        let c = &summary.checkpoint;
        if let Some(epoch) = &summary.epoch {
            row(&format!("{c}: epoch"), epoch);
        }
        row(&format!("{c}: success rate"), &summary.success_rate);
        row(&format!("{c}: mean max reward"), &summary.mean_max_reward);
        row(&format!("{c}: mean final coverage"), &summary.mean_final_coverage);
        row(&format!("{c}: off-proxy error per plan"), &summary.off_proxy_per_plan);
    }
    if let Some(curve) = &report.curve {
        text.push_str(&format!(
            "\nClosed loop against training, seed {} (last checkpoint every {} updates; validation selected step {}{}):\n\n\
             | step | successes [Wilson 95 %] | mean max reward | off-proxy error per plan |\n|---|---|---|---|\n",
            curve.seed,
            curve.every,
            curve.selected_step.map_or("?".into(), |s| s.to_string()),
            curve.score_selected_step.map_or(String::new(), |s| format!(", the integrated score step {s}"))
        ));
        for p in &curve.points {
            text.push_str(&format!(
                "| {} | {}/{} [{}, {}] | {} | {} |\n",
                p.step,
                p.successes,
                p.episodes,
                readable(p.wilson95[0]),
                readable(p.wilson95[1]),
                readable(p.mean_max_reward),
                readable(p.off_proxy_per_plan)
            ));
        }
    }
    for summary in &report.closed_loop {
        let p = &summary.pooled;
        text.push_str(&format!(
            "\n{} checkpoint, pooled: {}/{} episodes succeed ({:.3}, Wilson 95 % [{:.3}, {:.3}])\n",
            summary.checkpoint, p.successes, p.episodes, p.rate, p.wilson95[0], p.wilson95[1]
        ));
    }
    text
}

/// Four decimals between 0.01 and 10,000, else four significant digits in scientific notation.
fn readable(value: f64) -> String {
    if value == 0.0 || (1e-2..1e4).contains(&value.abs()) {
        format!("{value:.4}")
    } else {
        format!("{value:.3e}")
    }
}

/// What [`curve_figure`] reads of a `study.json`.
#[derive(Deserialize)]
struct StudyCurve {
    method: String,
    runs: Vec<PathBuf>,
    #[serde(default)]
    simulator: Option<String>,
    curve: Option<Curve>,
}

/// Draws `<dir>/figures/curve.png` from a study's curve (and a baseline study's beside it):
/// closed-loop success with Wilson whiskers and mean max reward against the training epoch
/// (the update where the runs have no epochs), the velocity-selected epoch dashed.
pub(crate) fn curve_figure(dir: &Path, baseline: Option<&Path>) -> Result<PathBuf> {
    let mut series = Vec::new();
    let mut shaped_progress = false;
    for study in baseline.into_iter().chain([dir]) {
        let file = study.join("study.json");
        let report: StudyCurve = read_json(&file)?;
        shaped_progress |= report.simulator.as_deref() == Some("robosuite");
        let (Some(curve), Some(run)) = (report.curve, report.runs.first()) else {
            bail!("{}: this study has no curve (run it with --curve-every)", file.display());
        };
        // The run's validation records give the epoch a step completes.
        let records = MetricsLog::read(&RunDir::new(run).metrics_log())?;
        let epochs: HashMap<u64, u64> =
            records.iter().filter_map(|r| Some((r.step as u64, r.epoch? as u64))).collect();
        series.push((report.method.to_uppercase(), curve, epochs));
    }
    let by_epoch = series.iter().all(|(_, curve, epochs)| {
        curve.points.iter().all(|p| epochs.contains_key(&(p.step as u64)))
    });
    let x_of = |epochs: &HashMap<u64, u64>, step: u64| {
        if by_epoch { epochs[&step] as f64 } else { step as f64 }
    };
    let mut success = Vec::new();
    let mut reward = Vec::new();
    for (method, curve, epochs) in &series {
        let selected = |step: Option<u64>| {
            step.filter(|s| !by_epoch || epochs.contains_key(s)).map(|s| x_of(epochs, s))
        };
        let marked_x = selected(curve.selected_step);
        let name = match (marked_x, selected(curve.score_selected_step)) {
            (Some(x), Some(score)) => {
                format!("{method} (selected: {x}, dashed; by score: {score})")
            }
            (Some(x), None) => format!("{method} (selected: {x}, dashed)"),
            _ => method.clone(),
        };
        let point = |p: &CurvePoint, y: f64, interval: Option<(f64, f64)>| msfm_plot::CurvePoint {
            x: x_of(epochs, p.step as u64),
            y,
            interval,
        };
        let rate = curve
            .points
            .iter()
            .map(|p| {
                point(
                    p,
                    p.successes as f64 / p.episodes.max(1) as f64,
                    Some((p.wilson95[0], p.wilson95[1])),
                )
            })
            .collect();
        let max_reward = curve.points.iter().map(|p| point(p, p.mean_max_reward, None)).collect();
        success.push(msfm_plot::Curve { name: name.clone(), points: rate, marked_x });
        reward.push(msfm_plot::Curve { name, points: max_reward, marked_x });
    }
    let panels = [
        msfm_plot::Panel { y_label: "closed-loop success rate".into(), top: 1.0, curves: success },
        // robosuite's reward is the task's shaped progress (reach, grasp, lift, hover; 1 at success).
        msfm_plot::Panel {
            y_label: if shaped_progress { "mean max shaped progress" } else { "mean max reward" }
                .into(),
            top: 1.0,
            curves: reward,
        },
    ];
    let figures = RunDir::new(dir).figures();
    std::fs::create_dir_all(&figures).with_context(|| format!("creating {}", figures.display()))?;
    let path = figures.join("curve.png");
    let x_label = if by_epoch {
        "training epoch (last checkpoint)"
    } else {
        "training update (last checkpoint)"
    };
    msfm_plot::panels(&path, "Closed loop against training", x_label, &panels)?;
    Ok(path)
}
