//! The command line: every subcommand, its flags and their parsers. `main.rs` runs what it
//! parses.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand, ValueEnum};
use msfm_eval::pusht::InitMapping;
use msfm_train::{Split, Which, memory};

#[derive(Parser)]
#[command(
    name = "msfm",
    version,
    about = "Manifold-stable flow matching: train, sample, report, bench"
)]
pub(crate) struct Cli {
    /// Worker threads of the CPU backends and the atlas search (default: every core rayon
    /// sees). Two jobs side by side on a 2-core machine should take 1 each, so that their
    /// workers do not compete for the same cores.
    #[arg(long, global = true, env = "MSFM_THREADS", value_parser = thread_count)]
    pub(crate) threads: Option<usize>,
    #[command(subcommand)]
    pub(crate) command: Command,
}

#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
pub(crate) enum DeviceKind {
    /// Burn's pure-Rust CPU backend (default).
    Flex,
    /// The deprecated ndarray CPU backend.
    Ndarray,
    /// NVIDIA GPU (build with `--features cuda`).
    Cuda,
    /// wgpu (build with `--features wgpu`).
    Wgpu,
}

#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
pub(crate) enum CheckpointKind {
    /// Best by the run's selection metric (`train.select`).
    Best,
    /// The most recent.
    Last,
    /// Best by the integrated score, kept when `train.track_score = true`.
    #[value(name = "best_score")]
    BestScore,
}

/// Which simulator a study's runs are evaluated in.
#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
pub(crate) enum ClosedLoopArg {
    /// Sampled-plan figures only.
    None,
    /// The native Push-T simulator (`msfm eval pusht`).
    Pusht,
    /// Square in robosuite 1.4.1: the policy served on a free loopback port, driven by
    /// `clients/robosuite_square.py`.
    Robosuite,
}

#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
pub(crate) enum SplitArg {
    Train,
    Val,
    Test,
}

impl From<SplitArg> for Split {
    fn from(s: SplitArg) -> Self {
        match s {
            SplitArg::Train => Split::Train,
            SplitArg::Val => Split::Val,
            SplitArg::Test => Split::Test,
        }
    }
}

#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
pub(crate) enum WeightFormat {
    /// safetensors, one file for the model and one for the EMA.
    Safetensors,
    /// A self-contained policy directory (`msfm serve --bundle`, `Deployed::open`): config,
    /// evaluation weights, normalisation, atlas, manifest.
    Bundle,
}

#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
pub(crate) enum BenchTarget {
    /// Train and sample the ellipse config; the proxy atlas at Push-T scale.
    Ellipse,
    /// One training step and one action plan of the Push-T and Square U-Nets.
    Unet,
    /// Push-T simulator actions per second (open-loop replay of the demonstrations).
    Sim,
    /// `msfm serve` under concurrent loopback clients (`--run`, `--clients`, `--requests`).
    Serve,
    /// MSFM's cost over FM on `--config`: training updates under both methods, and plans of
    /// one network (`--run`'s best, or the bench's own MSFM weights) with each method's field,
    /// the methods alternating update by update and call by call (`--reps` rounds, `--steps`
    /// updates and `--samples` plans a round).
    Methods,
}

impl From<CheckpointKind> for Which {
    fn from(kind: CheckpointKind) -> Self {
        match kind {
            CheckpointKind::Best => Which::Best,
            CheckpointKind::Last => Which::Last,
            CheckpointKind::BestScore => Which::BestScore,
        }
    }
}

#[derive(Subcommand)]
pub(crate) enum Command {
    /// Train a policy from a config (or resume a run) and evaluate the selected checkpoint.
    Train(TrainArgs),
    /// Train one config over several seeds, evaluate every run (sampled plans, and closed loop
    /// with `--closed-loop pusht`), and write a table of means with 95 % intervals across seeds
    /// and the pooled Wilson interval; rerun the same command to resume a stopped study.
    Study(StudyArgs),
    /// Sample from a trained run and print its geometric metrics.
    Sample(SampleArgs),
    /// Print what a config will train on, as JSON: splits, normalisation, atlas statistics.
    Inspect(InspectArgs),
    /// Draw the run's figures as PNG: losses, trajectories or plans, terminal errors, and the
    /// closed-loop results beside a baseline run.
    Report(ReportArgs),
    /// Write a checkpoint's weights in a portable format (PyTorch names and layouts).
    Export(ExportArgs),
    /// Closed-loop evaluation in the native simulator.
    #[command(subcommand)]
    Eval(EvalCommand),
    /// Serve a policy over HTTP/JSON: `GET /health`, `GET /info`, `POST /act`.
    Serve(ServeArgs),
    /// The Push-T simulator.
    #[command(subcommand)]
    Sim(SimCommand),
    /// Measure throughput: the ellipse experiment, the U-Net presets, the Push-T simulator,
    /// serving, or MSFM against FM on a config.
    Bench(BenchArgs),
}

#[derive(Args)]
pub(crate) struct TrainArgs {
    /// The experiment config (TOML).
    #[arg(long, required_unless_present = "resume", conflicts_with = "resume")]
    pub(crate) config: Option<PathBuf>,
    /// Override a config value: `--set train.steps=200` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE", conflicts_with = "resume")]
    pub(crate) overrides: Vec<String>,
    /// Continue the run in this directory from its last checkpoint.
    #[arg(long, value_name = "RUN_DIR")]
    pub(crate) resume: Option<PathBuf>,
    /// Where outputs go (default `runs/<experiment.name>`).
    #[arg(long, conflicts_with = "resume")]
    pub(crate) run_dir: Option<PathBuf>,
    /// Compute device (default: `$MSFM_DEVICE`, else flex).
    #[arg(long, value_enum)]
    pub(crate) device: Option<DeviceKind>,
    /// Pause after this many updates, leaving a checkpoint to `--resume` from.
    #[arg(long, value_parser = at_least_one)]
    pub(crate) until_step: Option<usize>,
    /// Refuse a config whose estimated peak memory exceeds this (e.g. `8G`; default: the
    /// memory the system has available).
    #[arg(long, value_parser = memory::parse_bytes)]
    pub(crate) max_memory: Option<u64>,
}

#[derive(Args)]
pub(crate) struct StudyArgs {
    /// The experiment config (TOML).
    #[arg(long)]
    pub(crate) config: PathBuf,
    /// Override a config value for every seed (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub(crate) overrides: Vec<String>,
    /// Training seeds (`experiment.seed`): `a..b` (end excluded) or a comma list.
    #[arg(long, default_value = "0..3")]
    pub(crate) seeds: String,
    /// Study directory, one run per seed in `seed<k>/` (default `runs/study-<experiment.name>`).
    #[arg(long)]
    pub(crate) dir: Option<PathBuf>,
    /// Closed-loop evaluation of each run.
    #[arg(long, value_enum, default_value = "none")]
    pub(crate) closed_loop: ClosedLoopArg,
    /// Checkpoints evaluated closed loop.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "best,last")]
    pub(crate) checkpoints: Vec<CheckpointKind>,
    /// Episodes, `a..b` (end excluded): Push-T protocol seeds (default 0..50) or robosuite
    /// reset seeds (default 1000..1050, which no demonstration starts from).
    #[arg(long)]
    pub(crate) episodes: Option<String>,
    /// The checkpoint's `clients/` folder, with the robosuite client and its venv.
    #[arg(long, default_value = "clients")]
    pub(crate) clients: PathBuf,
    #[command(flatten)]
    pub(crate) protocol: ProtocolArgs,
    /// Train the first seed in stages of this many updates, evaluating its last checkpoint
    /// closed loop after each: success against training.
    #[arg(long, value_parser = at_least_one)]
    pub(crate) curve_every: Option<usize>,
    /// Compute device (default: `$MSFM_DEVICE`, else flex).
    #[arg(long, value_enum)]
    pub(crate) device: Option<DeviceKind>,
    /// Refuse a config whose estimated peak memory exceeds this (e.g. `8G`).
    #[arg(long, value_parser = memory::parse_bytes)]
    pub(crate) max_memory: Option<u64>,
}

#[derive(Args)]
pub(crate) struct SampleArgs {
    /// The run directory.
    #[arg(long)]
    pub(crate) run: PathBuf,
    /// Which checkpoint.
    #[arg(long, value_enum, default_value = "best")]
    pub(crate) checkpoint: CheckpointKind,
    /// Number of samples (default: the config's `sample.count`).
    #[arg(long, value_parser = at_least_one)]
    pub(crate) n: Option<usize>,
    /// Seed of the source draws (default: the config's `sample.seed`).
    #[arg(long)]
    pub(crate) seed: Option<u64>,
    /// Compute device.
    #[arg(long, value_enum)]
    pub(crate) device: Option<DeviceKind>,
    /// Conditioned data: plan for this split's horizons (default: the config's `sample.split`).
    #[arg(long, value_enum)]
    pub(crate) split: Option<SplitArg>,
    /// Solver steps (default: the config's `sample.steps`).
    #[arg(long, value_parser = solver_steps)]
    pub(crate) steps: Option<usize>,
    /// Refuse a sample count whose estimated memory exceeds this (e.g. `8G`; default: the
    /// memory the system has available).
    #[arg(long, value_parser = memory::parse_bytes)]
    pub(crate) max_memory: Option<u64>,
}

#[derive(Args)]
pub(crate) struct InspectArgs {
    /// The experiment config (TOML).
    #[arg(long)]
    pub(crate) config: PathBuf,
    /// Override a config value (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub(crate) overrides: Vec<String>,
    /// Square: print this demo's reconstructed absolute OSC_POSE commands instead (what
    /// `clients/robosuite_square.py --replay` executes).
    #[arg(long)]
    pub(crate) demo: Option<String>,
    /// Also write the rows training sees, normalised, as NumPy arrays in this directory:
    /// `<split>_targets.npy` (`[rows, state_dim]`, f32), `<split>_conditions.npy` and, for
    /// token sequences, `<split>_mask.npy` (`[rows, tokens]`, 1 where a token is valid).
    #[arg(long, conflicts_with = "demo")]
    pub(crate) rows: Option<PathBuf>,
}

#[derive(Args)]
pub(crate) struct ReportArgs {
    /// The run directory.
    #[arg(long, required_unless_present = "study", conflicts_with = "study")]
    pub(crate) run: Option<PathBuf>,
    /// A study directory instead (`msfm study --curve-every`): draws its closed-loop curve
    /// against training into `<study>/figures/curve.png`.
    #[arg(long)]
    pub(crate) study: Option<PathBuf>,
    /// Another run (or study, with `--study`) drawn beside this one (e.g. FM for MSFM).
    #[arg(long)]
    pub(crate) baseline: Option<PathBuf>,
}

#[derive(Args)]
pub(crate) struct ExportArgs {
    /// The run directory.
    #[arg(long)]
    pub(crate) run: PathBuf,
    /// Which checkpoint.
    #[arg(long, value_enum, default_value = "best")]
    pub(crate) checkpoint: CheckpointKind,
    /// Weight format.
    #[arg(long, value_enum, default_value = "safetensors")]
    pub(crate) format: WeightFormat,
    /// Output directory (default `<run>/export/<checkpoint>`, or `<run>/export/<checkpoint>-bundle`).
    #[arg(long)]
    pub(crate) out: Option<PathBuf>,
}

#[derive(Args)]
pub(crate) struct ServeArgs {
    /// The run directory (its `--checkpoint` is served).
    #[arg(long, required_unless_present = "bundle", conflicts_with = "bundle")]
    pub(crate) run: Option<PathBuf>,
    /// Which checkpoint of `--run`.
    #[arg(long, value_enum, default_value = "best")]
    pub(crate) checkpoint: CheckpointKind,
    /// A bundle directory (`msfm export --format bundle`) instead of a run.
    #[arg(long)]
    pub(crate) bundle: Option<PathBuf>,
    /// Where to listen; port 0 picks a free one (the address is printed). Loopback unless
    /// told otherwise.
    #[arg(long, default_value = "127.0.0.1:8000")]
    pub(crate) addr: std::net::SocketAddr,
    /// Require `Authorization: Bearer <token>` on `/act` (default: `$MSFM_TOKEN` if set).
    #[arg(long)]
    pub(crate) token: Option<String>,
    /// The most observations per request, and plans per batch.
    #[arg(long, value_parser = at_least_one, default_value_t = 256)]
    pub(crate) max_batch: usize,
    /// Compute device.
    #[arg(long, value_enum)]
    pub(crate) device: Option<DeviceKind>,
}

#[derive(Args)]
pub(crate) struct BenchArgs {
    /// What to measure.
    #[arg(value_enum, default_value = "ellipse")]
    pub(crate) target: BenchTarget,
    /// U-Net and sim: timed repetitions per figure (the median is reported); methods:
    /// rounds per method.
    #[arg(long, value_parser = at_least_one, default_value_t = 10)]
    pub(crate) reps: usize,
    /// U-Net and ellipse/config: measure only this backend (default: flex and ndarray,
    /// with ratios); serve: the backend.
    #[arg(long, value_enum)]
    pub(crate) device: Option<DeviceKind>,
    /// U-Net: rows per training step (the paper's batch by default; a smaller one checks the
    /// report quickly, its rates are not comparable with the paper's batch).
    #[arg(long, value_parser = at_least_one, default_value_t = 256)]
    pub(crate) batch: usize,
    /// U-Net: rows of the larger plan (the smaller is one row); 50 by default, a closed-loop
    /// evaluation's batch.
    #[arg(long, value_parser = at_least_one, default_value_t = 50)]
    pub(crate) plan_batch: usize,
    /// Training steps per measurement (methods: per round).
    #[arg(long, value_parser = at_least_one, default_value_t = 200)]
    pub(crate) steps: usize,
    /// Samples per sampling measurement (methods: plans per round and batch size).
    #[arg(long, value_parser = at_least_one, default_value_t = 700)]
    pub(crate) samples: usize,
    /// The config to measure.
    #[arg(long, default_value = "configs/ellipse_msfm.toml")]
    pub(crate) config: PathBuf,
    /// Methods: overrides of the config, `key.path=value` (repeatable).
    #[arg(long = "set")]
    pub(crate) overrides: Vec<String>,
    /// Serve: the run whose best checkpoint is served; methods: the run whose best
    /// checkpoint plans.
    #[arg(long)]
    pub(crate) run: Option<PathBuf>,
    /// Serve: a bundle directory (`msfm export --format bundle`) instead of `--run`.
    #[arg(long, conflicts_with = "run")]
    pub(crate) bundle: Option<PathBuf>,
    /// Serve: concurrent clients.
    #[arg(long, value_parser = at_least_one, default_value_t = 50)]
    pub(crate) clients: usize,
    /// Serve: requests in all.
    #[arg(long, value_parser = at_least_one, default_value_t = 1000)]
    pub(crate) requests: usize,
    /// Serve: the `/act` body every request sends (default: a unit vector per observation
    /// key; a real observation measures what a deployment sees).
    #[arg(long)]
    pub(crate) body: Option<PathBuf>,
    /// Also write the report to this file, for a later `--baseline`.
    #[arg(long)]
    pub(crate) json: Option<PathBuf>,
    /// An earlier `--json` report: adds the ratio now / before of every figure both share.
    #[arg(long)]
    pub(crate) baseline: Option<PathBuf>,
}
/// Which reset mapping the initial states come from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub(crate) enum InitArg {
    /// diffusion_policy / gym-pusht ≤ 0.1.5: seed i is demonstration i's start state.
    Legacy,
    /// gym-pusht ≥ 0.1.6 `reset(seed=i)`.
    #[value(name = "gym0.1.8")]
    Gym018,
}

impl From<InitArg> for InitMapping {
    fn from(arg: InitArg) -> Self {
        match arg {
            InitArg::Legacy => Self::Legacy,
            InitArg::Gym018 => Self::Gym018,
        }
    }
}

/// The closed-loop protocol flags that `eval pusht` and `study` share.
#[derive(clap::Args)]
pub(crate) struct ProtocolArgs {
    /// Initial-state mapping.
    #[arg(long, value_enum, default_value = "legacy")]
    pub(crate) init: InitArg,
    /// Apply the protocol's ten block translations per episode.
    #[arg(long)]
    pub(crate) disturb: bool,
    /// Step limit per episode (default: the protocol's 1,000).
    #[arg(long, value_parser = at_least_one)]
    pub(crate) max_steps: Option<usize>,
    /// The protocol file (default: `pusht/eval_protocol.json` under the run's data root).
    #[arg(long)]
    pub(crate) protocol: Option<PathBuf>,
}

#[derive(Subcommand)]
pub(crate) enum EvalCommand {
    /// Receding-horizon Push-T episodes (plan 8 targets, execute the first, replan).
    Pusht(EvalPushtArgs),
}

#[derive(Args)]
pub(crate) struct EvalPushtArgs {
    /// The run directory.
    #[arg(long)]
    pub(crate) run: PathBuf,
    /// Which checkpoint.
    #[arg(long, value_enum, default_value = "best")]
    pub(crate) checkpoint: CheckpointKind,
    /// Seeds of eval_protocol.json, `a..b` (end excluded).
    #[arg(long, default_value = "0..50")]
    pub(crate) seeds: String,
    #[command(flatten)]
    pub(crate) protocol: ProtocolArgs,
    /// Compute device.
    #[arg(long, value_enum)]
    pub(crate) device: Option<DeviceKind>,
    /// Replace an earlier evaluation with the same parameters.
    #[arg(long)]
    pub(crate) force: bool,
}

#[derive(Subcommand)]
pub(crate) enum SimCommand {
    /// Replay the Push-T demonstrations open-loop and print the fidelity figures as JSON.
    Replay(ReplayArgs),
}

#[derive(Args)]
pub(crate) struct ReplayArgs {
    /// Episodes, `a..b` (end excluded) or one number.
    #[arg(long, default_value = "0..206")]
    pub(crate) episodes: String,
    /// Add one row per episode.
    #[arg(long)]
    pub(crate) verbose: bool,
    /// The data root (default `../shared/data` when present, else `data/`).
    #[arg(long)]
    pub(crate) root: Option<PathBuf>,
}

/// A count flag: zero would do nothing (or divide by it), so it is refused at parse time.
pub(crate) fn at_least_one(text: &str) -> Result<usize, String> {
    match text.parse::<usize>() {
        Ok(0) => Err("must be at least 1".into()),
        Ok(n) => Ok(n),
        Err(e) => Err(e.to_string()),
    }
}

/// `--steps` of `msfm sample`: as `sample.steps`, from 1 to [`msfm_train::STEPS_LIMIT`].
pub(crate) fn solver_steps(text: &str) -> Result<usize, String> {
    let steps = at_least_one(text)?;
    if steps > msfm_train::STEPS_LIMIT {
        return Err(format!("must be at most {}", msfm_train::STEPS_LIMIT));
    }
    Ok(steps)
}

/// Threads per core beyond which more workers only contend (and a typo such as 100000 would
/// spawn threads until the system stops it).
const THREADS_PER_CORE: usize = 4;

/// `--threads`: from 1 to [`THREADS_PER_CORE`] × the cores this process may use.
pub(crate) fn thread_count(text: &str) -> Result<usize, String> {
    let threads = at_least_one(text)?;
    let cores = std::thread::available_parallelism().map_or(1, std::num::NonZero::get);
    if threads > THREADS_PER_CORE * cores {
        return Err(format!(
            "{threads} threads on {cores} cores; at most {} ({THREADS_PER_CORE} per core)",
            THREADS_PER_CORE * cores
        ));
    }
    Ok(threads)
}

/// `--seeds` of a study: `a..b` (end excluded) or a comma list, each seed once.
pub(crate) fn parse_seeds(text: &str) -> Result<Vec<u64>> {
    let seeds: Vec<u64> = if text.contains("..") {
        msfm_eval::parse_range("--seeds", text, usize::MAX)?.map(|s| s as u64).collect()
    } else {
        text.split(',')
            .map(|s| {
                s.trim()
                    .parse::<u64>()
                    .with_context(|| format!("--seeds {text:?}: {s:?} is not a seed"))
            })
            .collect::<Result<_>>()?
    };
    if let Some(repeated) =
        seeds.iter().enumerate().find_map(|(i, s)| seeds[..i].contains(s).then_some(s))
    {
        bail!("--seeds {text:?}: seed {repeated} appears twice");
    }
    Ok(seeds)
}
