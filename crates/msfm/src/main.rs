//! `msfm`: train, sample, report on and benchmark flow-matching policies.
//!
//! Every error ends the process with exit code 2 and one message naming the file, key or value
//! at fault; nothing here panics on user input.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use burn::tensor::Device;
use clap::{Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use msfm_eval::pusht::EvalRequest;
use msfm_run::{RunDir, SampleName};
use msfm_train::{
    DataSection, Experiment, ExperimentConfig, Policy, Split, TrainObserver, Which, existing_dir, export_bundle, export_run, memory,
    read_json, train, write_atomic,
};

/// `eprintln!` that never panics: a message stderr cannot take (closed, full) is dropped, and
/// the exit code still tells the outcome.
macro_rules! say {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        let _ = writeln!(std::io::stderr(), $($arg)*);
    }};
}

mod bench;
mod bench_methods;
mod bench_unet;
mod eval;
mod report;
mod report_eval;
mod robosuite;
mod serve;
mod sim;
mod study;

#[derive(Parser)]
#[command(name = "msfm", version, about = "Manifold-stable flow matching: train, sample, report, bench")]
struct Cli {
    /// Worker threads of the CPU backends and the atlas search (default: every core rayon
    /// sees). Two jobs side by side on a 2-core machine should take 1 each, so that their
    /// workers do not compete for the same cores.
    #[arg(long, global = true, env = "MSFM_THREADS", value_parser = thread_count)]
    threads: Option<usize>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
enum DeviceKind {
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
enum CheckpointKind {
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
enum ClosedLoopArg {
    /// Sampled-plan figures only.
    None,
    /// The native Push-T simulator (`msfm eval pusht`).
    Pusht,
    /// Square in robosuite 1.4.1: the policy served on a free loopback port, driven by
    /// `clients/robosuite_square.py`.
    Robosuite,
}

#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
enum SplitArg {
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
enum WeightFormat {
    /// safetensors, one file for the model and one for the EMA.
    Safetensors,
    /// A self-contained policy directory (`msfm serve --bundle`, `Deployed::open`): config,
    /// evaluation weights, normalisation, atlas, manifest.
    Bundle,
}

#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, Eq)]
enum BenchTarget {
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
enum Command {
    /// Train a policy from a config (or resume a run) and evaluate the selected checkpoint.
    Train {
        /// The experiment config (TOML).
        #[arg(long, required_unless_present = "resume", conflicts_with = "resume")]
        config: Option<PathBuf>,
        /// Override a config value: `--set train.steps=200` (repeatable).
        #[arg(long = "set", value_name = "KEY=VALUE", conflicts_with = "resume")]
        overrides: Vec<String>,
        /// Continue the run in this directory from its last checkpoint.
        #[arg(long, value_name = "RUN_DIR")]
        resume: Option<PathBuf>,
        /// Where outputs go (default `runs/<experiment.name>`).
        #[arg(long, conflicts_with = "resume")]
        run_dir: Option<PathBuf>,
        /// Compute device (default: `$MSFM_DEVICE`, else flex).
        #[arg(long, value_enum)]
        device: Option<DeviceKind>,
        /// Pause after this many updates, leaving a checkpoint to `--resume` from.
        #[arg(long, value_parser = at_least_one)]
        until_step: Option<usize>,
        /// Refuse a config whose estimated peak memory exceeds this (e.g. `8G`; default: the
        /// memory the system has available).
        #[arg(long, value_parser = memory::parse_bytes)]
        max_memory: Option<u64>,
    },
    /// Train one config over several seeds, evaluate every run (sampled plans, and closed loop
    /// with `--closed-loop pusht`), and write a table of means with 95 % intervals across seeds
    /// and the pooled Wilson interval; rerun the same command to resume a stopped study.
    Study {
        /// The experiment config (TOML).
        #[arg(long)]
        config: PathBuf,
        /// Override a config value for every seed (repeatable).
        #[arg(long = "set", value_name = "KEY=VALUE")]
        overrides: Vec<String>,
        /// Training seeds (`experiment.seed`): `a..b` (end excluded) or a comma list.
        #[arg(long, default_value = "0..3")]
        seeds: String,
        /// Study directory, one run per seed in `seed<k>/` (default `runs/study-<experiment.name>`).
        #[arg(long)]
        dir: Option<PathBuf>,
        /// Closed-loop evaluation of each run.
        #[arg(long, value_enum, default_value = "none")]
        closed_loop: ClosedLoopArg,
        /// Checkpoints evaluated closed loop.
        #[arg(long, value_enum, value_delimiter = ',', default_value = "best,last")]
        checkpoints: Vec<CheckpointKind>,
        /// Episodes, `a..b` (end excluded): Push-T protocol seeds (default 0..50) or robosuite
        /// reset seeds (default 1000..1050, which no demonstration starts from).
        #[arg(long)]
        episodes: Option<String>,
        /// The checkpoint's `clients/` folder, with the robosuite client and its venv.
        #[arg(long, default_value = "clients")]
        clients: PathBuf,
        #[command(flatten)]
        protocol: eval::ProtocolArgs,
        /// Train the first seed in stages of this many updates, evaluating its last checkpoint
        /// closed loop after each: success against training.
        #[arg(long, value_parser = at_least_one)]
        curve_every: Option<usize>,
        /// Compute device (default: `$MSFM_DEVICE`, else flex).
        #[arg(long, value_enum)]
        device: Option<DeviceKind>,
        /// Refuse a config whose estimated peak memory exceeds this (e.g. `8G`).
        #[arg(long, value_parser = memory::parse_bytes)]
        max_memory: Option<u64>,
    },
    /// Sample from a trained run and print its geometric metrics.
    Sample {
        /// The run directory.
        #[arg(long)]
        run: PathBuf,
        /// Which checkpoint.
        #[arg(long, value_enum, default_value = "best")]
        checkpoint: CheckpointKind,
        /// Number of samples (default: the config's `sample.count`).
        #[arg(long, value_parser = at_least_one)]
        n: Option<usize>,
        /// Seed of the source draws (default: the config's `sample.seed`).
        #[arg(long)]
        seed: Option<u64>,
        /// Compute device.
        #[arg(long, value_enum)]
        device: Option<DeviceKind>,
        /// Conditioned data: plan for this split's horizons (default: the config's `sample.split`).
        #[arg(long, value_enum)]
        split: Option<SplitArg>,
        /// Solver steps (default: the config's `sample.steps`).
        #[arg(long, value_parser = solver_steps)]
        steps: Option<usize>,
        /// Refuse a sample count whose estimated memory exceeds this (e.g. `8G`; default: the
        /// memory the system has available).
        #[arg(long, value_parser = memory::parse_bytes)]
        max_memory: Option<u64>,
    },
    /// Print what a config will train on, as JSON: splits, normalisation, atlas statistics.
    Inspect {
        /// The experiment config (TOML).
        #[arg(long)]
        config: PathBuf,
        /// Override a config value (repeatable).
        #[arg(long = "set", value_name = "KEY=VALUE")]
        overrides: Vec<String>,
        /// Square: print this demo's reconstructed absolute OSC_POSE commands instead (what
        /// `clients/robosuite_square.py --replay` executes).
        #[arg(long)]
        demo: Option<String>,
        /// Also write the rows training sees, normalised, as NumPy arrays in this directory:
        /// `<split>_targets.npy` (`[rows, state_dim]`, f32), `<split>_conditions.npy` and, for
        /// token sequences, `<split>_mask.npy` (`[rows, tokens]`, 1 where a token is valid).
        #[arg(long, conflicts_with = "demo")]
        rows: Option<PathBuf>,
    },
    /// Draw the run's figures as PNG: losses, trajectories or plans, terminal errors, and the
    /// closed-loop results beside a baseline run.
    Report {
        /// The run directory.
        #[arg(long, required_unless_present = "study", conflicts_with = "study")]
        run: Option<PathBuf>,
        /// A study directory instead (`msfm study --curve-every`): draws its closed-loop curve
        /// against training into `<study>/figures/curve.png`.
        #[arg(long)]
        study: Option<PathBuf>,
        /// Another run (or study, with `--study`) drawn beside this one (e.g. FM for MSFM).
        #[arg(long)]
        baseline: Option<PathBuf>,
    },
    /// Write a checkpoint's weights in a portable format (PyTorch names and layouts).
    Export {
        /// The run directory.
        #[arg(long)]
        run: PathBuf,
        /// Which checkpoint.
        #[arg(long, value_enum, default_value = "best")]
        checkpoint: CheckpointKind,
        /// Weight format.
        #[arg(long, value_enum, default_value = "safetensors")]
        format: WeightFormat,
        /// Output directory (default `<run>/export/<checkpoint>`, or `<run>/export/<checkpoint>-bundle`).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Closed-loop evaluation in the native simulator.
    Eval {
        #[command(subcommand)]
        command: EvalCommand,
    },
    /// Serve a policy over HTTP/JSON: `GET /health`, `GET /info`, `POST /act`.
    Serve {
        /// The run directory (its `--checkpoint` is served).
        #[arg(long, required_unless_present = "bundle", conflicts_with = "bundle")]
        run: Option<PathBuf>,
        /// Which checkpoint of `--run`.
        #[arg(long, value_enum, default_value = "best")]
        checkpoint: CheckpointKind,
        /// A bundle directory (`msfm export --format bundle`) instead of a run.
        #[arg(long)]
        bundle: Option<PathBuf>,
        /// Where to listen; port 0 picks a free one (the address is printed). Loopback unless
        /// told otherwise.
        #[arg(long, default_value = "127.0.0.1:8000")]
        addr: std::net::SocketAddr,
        /// Require `Authorization: Bearer <token>` on `/act` (default: `$MSFM_TOKEN` if set).
        #[arg(long)]
        token: Option<String>,
        /// The most observations per request, and plans per batch.
        #[arg(long, value_parser = at_least_one, default_value_t = 256)]
        max_batch: usize,
        /// Compute device.
        #[arg(long, value_enum)]
        device: Option<DeviceKind>,
    },
    /// The Push-T simulator.
    Sim {
        #[command(subcommand)]
        command: SimCommand,
    },
    /// Measure throughput: the ellipse experiment, the U-Net presets, the Push-T simulator,
    /// serving, or MSFM against FM on a config.
    Bench {
        /// What to measure.
        #[arg(value_enum, default_value = "ellipse")]
        target: BenchTarget,
        /// U-Net and sim: timed repetitions per figure (the median is reported); methods:
        /// rounds per method.
        #[arg(long, value_parser = at_least_one, default_value_t = 10)]
        reps: usize,
        /// U-Net and ellipse/config: measure only this backend (default: flex and ndarray,
        /// with ratios); serve: the backend.
        #[arg(long, value_enum)]
        device: Option<DeviceKind>,
        /// Training steps per measurement (methods: per round).
        #[arg(long, value_parser = at_least_one, default_value_t = 200)]
        steps: usize,
        /// Samples per sampling measurement (methods: plans per round and batch size).
        #[arg(long, value_parser = at_least_one, default_value_t = 700)]
        samples: usize,
        /// The config to measure.
        #[arg(long, default_value = "configs/ellipse_msfm.toml")]
        config: PathBuf,
        /// Methods: overrides of the config, `key.path=value` (repeatable).
        #[arg(long = "set")]
        overrides: Vec<String>,
        /// Serve: the run whose best checkpoint is served; methods: the run whose best
        /// checkpoint plans.
        #[arg(long)]
        run: Option<PathBuf>,
        /// Serve: concurrent clients.
        #[arg(long, value_parser = at_least_one, default_value_t = 50)]
        clients: usize,
        /// Serve: requests in all.
        #[arg(long, value_parser = at_least_one, default_value_t = 1000)]
        requests: usize,
        /// Serve: the `/act` body every request sends (default: a unit vector per observation
        /// key; a real observation measures what a deployment sees).
        #[arg(long)]
        body: Option<PathBuf>,
        /// Also write the report to this file, for a later `--baseline`.
        #[arg(long)]
        json: Option<PathBuf>,
        /// An earlier `--json` report: adds the ratio now / before of every figure both share.
        #[arg(long)]
        baseline: Option<PathBuf>,
    },
}

#[derive(Subcommand)]
enum EvalCommand {
    /// Receding-horizon Push-T episodes (plan 8 targets, execute the first, replan).
    Pusht {
        /// The run directory.
        #[arg(long)]
        run: PathBuf,
        /// Which checkpoint.
        #[arg(long, value_enum, default_value = "best")]
        checkpoint: CheckpointKind,
        /// Seeds of eval_protocol.json, `a..b` (end excluded).
        #[arg(long, default_value = "0..50")]
        seeds: String,
        #[command(flatten)]
        protocol: eval::ProtocolArgs,
        /// Compute device.
        #[arg(long, value_enum)]
        device: Option<DeviceKind>,
        /// Replace an earlier evaluation with the same parameters.
        #[arg(long)]
        force: bool,
    },
}

#[derive(Subcommand)]
enum SimCommand {
    /// Replay the Push-T demonstrations open-loop and print the fidelity figures as JSON.
    Replay {
        /// Episodes, `a..b` (end excluded) or one number.
        #[arg(long, default_value = "0..206")]
        episodes: String,
        /// Add one row per episode.
        #[arg(long)]
        verbose: bool,
        /// The data root (default `../shared/data` when present, else `data/`).
        #[arg(long)]
        root: Option<PathBuf>,
    },
}

/// Keeps freed memory in the process rather than handing it back to the kernel at once.
///
/// glibc serves every block above a threshold (128 KiB at first) with its own `mmap`, unmaps it
/// when freed, and trims the heap whenever its free top passes 128 KiB. The host U-Net passes
/// allocate and free buffers of a few MB at every layer, so each one cost fresh page faults
/// and, with two threads, an `munmap` whose TLB shootdown stalled the other core: two threads
/// trained no faster than one. Blocks up to 32 MiB (glibc's largest threshold) now come from
/// the heap, which keeps up to 1 GiB of free space.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn keep_freed_memory() {
    // SAFETY: `mallopt` only sets allocator parameters, and it runs before any other thread.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
    }
}

fn main() -> ExitCode {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    keep_freed_memory();
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        // The reader of stdout has gone (`msfm inspect … | head`): it has what it wanted.
        Err(e) if e.downcast_ref::<std::io::Error>().is_some_and(|e| e.kind() == std::io::ErrorKind::BrokenPipe) => ExitCode::SUCCESS,
        Err(e) => {
            say!("error: {e:#}");
            ExitCode::from(2)
        }
    }
}

/// Prints `text` and a newline on stdout, flushed. A closed pipe surfaces as a `BrokenPipe`
/// error that `main` ends on quietly; any other failure (a full disk) is an error.
pub(crate) fn emit(text: impl std::fmt::Display) -> Result<()> {
    use std::io::Write as _;
    let mut out = std::io::stdout().lock();
    let written = writeln!(out, "{text}").and_then(|()| out.flush());
    match written {
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Err(e.into()),
        other => other.context("writing to stdout"),
    }
}

/// A count flag: zero would do nothing (or divide by it), so it is refused at parse time.
fn at_least_one(text: &str) -> Result<usize, String> {
    match text.parse::<usize>() {
        Ok(0) => Err("must be at least 1".into()),
        Ok(n) => Ok(n),
        Err(e) => Err(e.to_string()),
    }
}

/// `--steps` of `msfm sample`: as `sample.steps`, from 1 to [`msfm_train::STEPS_LIMIT`].
fn solver_steps(text: &str) -> Result<usize, String> {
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
fn thread_count(text: &str) -> Result<usize, String> {
    let threads = at_least_one(text)?;
    let cores = std::thread::available_parallelism().map_or(1, std::num::NonZero::get);
    if threads > THREADS_PER_CORE * cores {
        return Err(format!("{threads} threads on {cores} cores; at most {} ({THREADS_PER_CORE} per core)", THREADS_PER_CORE * cores));
    }
    Ok(threads)
}

/// `--seeds` of a study: `a..b` (end excluded) or a comma list, each seed once.
fn parse_seeds(text: &str) -> Result<Vec<u64>> {
    let seeds: Vec<u64> = if text.contains("..") {
        sim::parse_range("--seeds", text, usize::MAX)?.map(|s| s as u64).collect()
    } else {
        text.split(',')
            .map(|s| s.trim().parse::<u64>().with_context(|| format!("--seeds {text:?}: {s:?} is not a seed")))
            .collect::<Result<_>>()?
    };
    if let Some(repeated) = seeds.iter().enumerate().find_map(|(i, s)| seeds[..i].contains(s).then_some(s)) {
        bail!("--seeds {text:?}: seed {repeated} appears twice");
    }
    Ok(seeds)
}

/// The device for `kind`, falling back to `$MSFM_DEVICE` and then flex.
pub(crate) fn device(kind: Option<DeviceKind>) -> Result<Device> {
    let kind = match kind {
        Some(k) => k,
        None => match std::env::var("MSFM_DEVICE") {
            Ok(v) => {
                DeviceKind::from_str(&v, true).map_err(|_| anyhow::anyhow!("MSFM_DEVICE = {v:?}: expected flex, ndarray, cuda or wgpu"))?
            }
            Err(_) => DeviceKind::Flex,
        },
    };
    #[allow(deprecated)]
    match kind {
        DeviceKind::Flex => Ok(Device::flex()),
        DeviceKind::Ndarray => Ok(Device::ndarray()),
        #[cfg(feature = "cuda")]
        DeviceKind::Cuda => Ok(Device::cuda(0)),
        #[cfg(feature = "wgpu")]
        DeviceKind::Wgpu => Ok(Device::wgpu(Default::default())),
        #[allow(unreachable_patterns)]
        other => bail!(
            "--device {other:?}: this msfm was built without that backend (rebuild with --features {})",
            format!("{other:?}").to_lowercase()
        ),
    }
}

struct Bar(ProgressBar);

impl TrainObserver for Bar {
    fn step(&mut self, step: usize, total: usize, summary: &str) {
        self.0.set_length(total as u64);
        self.0.set_position(step as u64);
        self.0.set_message(summary.to_string());
    }
}

fn progress_bar() -> Bar {
    let bar = ProgressBar::new(0);
    let style = ProgressStyle::with_template("{bar:30} {pos}/{len} steps  {msg}  [{elapsed} < {eta}]")
        .unwrap_or_else(|_| ProgressStyle::default_bar());
    bar.set_style(style);
    Bar(bar)
}

fn run(cli: Cli) -> Result<()> {
    if let Some(threads) = cli.threads {
        // Before any kernel runs, so the global pool is this one and not rayon's default.
        rayon::ThreadPoolBuilder::new().num_threads(threads).build_global().with_context(|| format!("--threads {threads}"))?;
    }
    match cli.command {
        Command::Train { config, overrides, resume, run_dir, device: kind, until_step, max_memory } => {
            let device = device(kind)?;
            let (config, run_dir, resuming) = match resume {
                Some(dir) => {
                    let path = RunDir::new(&dir).config();
                    if !path.exists() {
                        bail!("--resume {}: no config.toml there, so it is not a run directory", dir.display());
                    }
                    (ExperimentConfig::load_resolved(&path)?, dir, true)
                }
                None => {
                    let path = config.context("--config is required")?;
                    let config = ExperimentConfig::load(&path, &overrides)?;
                    let dir = run_dir.unwrap_or_else(|| Path::new("runs").join(&config.experiment.name));
                    (config, dir, false)
                }
            };
            memory::check(&config, max_memory)?;
            let mut bar = progress_bar();
            let outcome = train(&config, &run_dir, &device, resuming, until_step, &mut bar)?;
            bar.0.finish_and_clear();
            say!(
                "trained {} steps{}; selected step {} ({} = {:.6})",
                outcome.steps,
                if outcome.stopped_early { " (stopped early)" } else { "" },
                outcome.best_step,
                outcome.select_metric,
                outcome.best_metric
            );
            if !outcome.finished {
                say!("paused; continue with: msfm train --resume {}", run_dir.display());
                return Ok(());
            }
            let evaluation = sample_and_write(&run_dir, Which::Best, SampleRequest::default(), &device, true)?;
            emit(&evaluation)?;
            Ok(())
        }
        Command::Study {
            config,
            overrides,
            seeds,
            dir,
            closed_loop,
            checkpoints,
            episodes,
            clients,
            protocol: p,
            curve_every,
            device: kind,
            max_memory,
        } => {
            let checkpoints = checkpoints.into_iter().map(Which::from).collect();
            let episodes = |default: std::ops::Range<usize>| match &episodes {
                Some(text) => sim::parse_range("--episodes", text, usize::MAX),
                None => Ok(default),
            };
            let closed_loop = match closed_loop {
                ClosedLoopArg::None => None,
                ClosedLoopArg::Pusht => Some(study::ClosedLoop {
                    checkpoints,
                    episodes: episodes(0..50)?,
                    max_steps: p.max_steps,
                    simulator: study::Simulator::Pusht { init: p.init.into(), disturb: p.disturb, protocol: p.protocol },
                }),
                ClosedLoopArg::Robosuite => {
                    if p.disturb || p.protocol.is_some() || p.init != eval::InitArg::Legacy {
                        bail!("--disturb, --protocol and --init are Push-T protocol flags; --closed-loop robosuite takes none of them");
                    }
                    Some(study::ClosedLoop {
                        checkpoints,
                        episodes: episodes(robosuite::PROTOCOL_SEEDS)?,
                        max_steps: p.max_steps,
                        simulator: study::Simulator::Robosuite(robosuite::Client::find(&clients)?),
                    })
                }
            };
            let request = study::StudyRequest { config, overrides, seeds: parse_seeds(&seeds)?, dir, closed_loop, curve_every, max_memory };
            let mut bar = progress_bar();
            let done = study::run(&request, &device(kind)?, &mut bar);
            bar.0.finish_and_clear();
            done
        }
        Command::Sample { run, checkpoint, n, seed, device: kind, split, steps, max_memory } => {
            let which = Which::from(checkpoint);
            let request = SampleRequest { n, seed, split: split.map(Split::from), steps, max_memory };
            let evaluation = sample_and_write(&run, which, request, &device(kind)?, false)?;
            emit(&evaluation)?;
            Ok(())
        }
        Command::Sim { command: SimCommand::Replay { episodes, verbose, root } } => sim::run(root, &episodes, verbose),
        Command::Eval { command: EvalCommand::Pusht { run, checkpoint, seeds, protocol: p, device: kind, force } } => {
            let seeds = sim::parse_range("--seeds", &seeds, usize::MAX)?;
            let request = EvalRequest {
                run,
                which: Which::from(checkpoint),
                seeds,
                init: p.init.into(),
                disturb: p.disturb,
                max_steps: p.max_steps,
                protocol: p.protocol,
                force,
            };
            eval::run(request, &device(kind)?)
        }
        Command::Inspect { config: path, overrides, demo: Some(demo), .. } => {
            let config = ExperimentConfig::load(&path, &overrides)?;
            let DataSection::Square(square) = &config.data else {
                bail!(
                    "{}: --demo needs a Square config (data.kind = \"square\"), this one has data.kind = {}",
                    path.display(),
                    config.data.kind()
                );
            };
            emit(serde_json::to_string(&square.demo_goals(&demo)?)?)?;
            Ok(())
        }
        Command::Inspect { config, overrides, demo: None, rows } => {
            let config = ExperimentConfig::load(&config, &overrides)?;
            memory::check(&config, None)?;
            let experiment = Experiment::build(&config, None)?;
            let mut summary = experiment.summary();
            if let Some(dir) = rows {
                summary["rows"] = write_rows(&experiment, &dir)?;
            }
            let needs = memory::estimate(&config)?;
            summary["memory_estimate_bytes"] = needs.iter().map(|n| (n.key.to_string(), serde_json::json!(n.bytes))).collect();
            emit(serde_json::to_string_pretty(&summary)?)?;
            Ok(())
        }
        Command::Report { run: Some(run), baseline, .. } => report::write(&run, baseline.as_deref()),
        Command::Report { study: Some(dir), baseline, .. } => {
            let figure = study::curve_figure(&dir, baseline.as_deref())?;
            emit(serde_json::json!({ "figure": figure.display().to_string() }).to_string())
        }
        Command::Report { run: None, study: None, .. } => unreachable!("clap requires --run or --study"),
        Command::Export { run, checkpoint, format, out } => {
            let which = Which::from(checkpoint);
            let exported = match format {
                WeightFormat::Safetensors => {
                    let out = out.unwrap_or_else(|| run.join("export").join(which.name()));
                    serde_json::to_value(export_run(&run, which, &out, &device(None)?)?)?
                }
                WeightFormat::Bundle => {
                    let out = out.unwrap_or_else(|| run.join("export").join(format!("{}-bundle", which.name())));
                    serde_json::to_value(export_bundle(&existing_dir(&run, which), &out)?)?
                }
            };
            emit(serde_json::to_string_pretty(&exported)?)?;
            Ok(())
        }
        Command::Bench { target, reps, device: kind, steps, samples, config, overrides, run, clients, requests, body, json, baseline } => {
            // Read before measuring, so a bad file fails in a second rather than after the run.
            let baseline = baseline
                .map(|path| read_json::<serde_json::Value>(&path).map(|before| (path, before)).with_context(|| "--baseline".to_string()))
                .transpose()?;
            let only = || kind.map(|k| device(Some(k)).map(|d| (format!("{k:?}").to_lowercase(), d))).transpose();
            let report = match target {
                BenchTarget::Ellipse => bench::run(&config, steps, samples, only()?)?,
                BenchTarget::Unet => bench_unet::run(reps, only()?)?,
                BenchTarget::Sim => sim::bench(reps)?,
                BenchTarget::Serve => {
                    let run = run.context("bench serve needs --run <RUN_DIR>")?;
                    serve::bench(&existing_dir(&run, Which::Best), clients, requests, body.as_deref(), &device(kind)?)?
                }
                BenchTarget::Methods => bench_methods::run(&config, &overrides, run.as_deref(), reps, steps, samples, &device(kind)?)?,
            };
            let failed = report["failed_requests"].as_u64().unwrap_or(0);
            bench::publish(report, json.as_deref(), baseline.as_ref().map(|(p, v)| (p.as_path(), v)))?;
            if failed > 0 {
                bail!("{failed} requests failed");
            }
            Ok(())
        }
        Command::Serve { run, checkpoint, bundle, addr, token, max_batch, device: kind } => {
            let dir = match (bundle, run) {
                (Some(bundle), _) => bundle,
                (None, Some(run)) => existing_dir(&run, Which::from(checkpoint)),
                (None, None) => bail!("give --run <RUN_DIR> or --bundle <DIR>"),
            };
            let (token, given) = match token {
                Some(token) => (Some(token), "--token ''"),
                None => (std::env::var("MSFM_TOKEN").ok(), "MSFM_TOKEN is set but empty"),
            };
            if token.as_deref() == Some("") {
                bail!("{given}: an empty token would turn authentication off; leave it out to serve without one");
            }
            let options = msfm_serve::ServeOptions { addr, token, max_batch, ..Default::default() };
            serve::run(&dir, &options, &device(kind)?)
        }
    }
}

/// What `msfm sample` may override of the config's `[sample]`.
#[derive(Default)]
pub(crate) struct SampleRequest {
    n: Option<usize>,
    seed: Option<u64>,
    split: Option<Split>,
    steps: Option<usize>,
    max_memory: Option<u64>,
}

/// Writes each split's normalised rows as `.npy` arrays into `dir` (`msfm inspect --rows`) and
/// returns what it wrote, split by split: file name and shape.
fn write_rows(experiment: &Experiment, dir: &Path) -> Result<serde_json::Value> {
    fn save<T: msfm_data::npy::NpyElement>(
        dir: &Path,
        file: String,
        shape: [usize; 2],
        values: &[T],
        files: &mut serde_json::Map<String, serde_json::Value>,
    ) -> Result<()> {
        msfm_data::npy::write_npy(&dir.join(&file), &shape, values)?;
        files.insert(file, serde_json::json!(shape));
        Ok(())
    }
    std::fs::create_dir_all(dir).with_context(|| format!("{}: cannot create", dir.display()))?;
    let mut written = serde_json::Map::new();
    // The rows the flow trains and validates on; a test split where the data has one (Square
    // has none and says so, which here only means there is nothing more to write).
    let test = experiment.task.split(Split::Test).ok().flatten().map(|rows| &rows.normalized);
    let splits = [("train", Some(experiment.task.training())), ("val", Some(experiment.task.validation())), ("test", test)];
    for (name, set) in splits {
        let Some(set) = set else { continue };
        let mut files = serde_json::Map::new();
        let f32s = |values: &[f64]| values.iter().map(|&v| v as f32).collect::<Vec<_>>();
        save(dir, format!("{name}_targets.npy"), [set.len(), set.dim], &f32s(&set.targets), &mut files)?;
        if set.cond_dim > 0 {
            save(dir, format!("{name}_conditions.npy"), [set.len(), set.cond_dim], &f32s(&set.conditions), &mut files)?;
        }
        if !set.mask.is_empty() {
            let mask: Vec<u8> = set.mask.iter().map(|&m| u8::from(m)).collect();
            save(dir, format!("{name}_mask.npy"), [set.len(), mask.len() / set.len().max(1)], &mask, &mut files)?;
        }
        written.insert(name.to_string(), files.into());
    }
    Ok(written.into())
}

/// Samples a checkpoint, writes `samples-<which>.json` (and `metrics.json` for the final
/// evaluation) atomically, and returns the evaluation as pretty JSON.
pub(crate) fn sample_and_write(
    run_dir: &Path,
    which: Which,
    request: SampleRequest,
    device: &Device,
    final_evaluation: bool,
) -> Result<String> {
    let SampleRequest { n, seed, split, steps, max_memory } = request;
    let policy = Policy::load(run_dir, which, device)?;
    let s = policy.deployed.config.sample.clone();
    let mut planned = policy.deployed.config.clone();
    (planned.sample.count, planned.sample.steps) = (n.unwrap_or(s.count), steps.unwrap_or(s.steps));
    memory::check_needs(
        &memory::estimate(&planned)?.into_iter().filter(|need| need.key == "sample.count").collect::<Vec<_>>(),
        max_memory,
    )?;
    let solver = policy.deployed.solver(steps.unwrap_or(s.steps), s.method, s.delta)?;
    let start = Instant::now();
    let samples = policy.sample(n.unwrap_or(s.count), seed.unwrap_or(s.seed), &solver, s.trajectories, split)?;
    let seconds = start.elapsed().as_secs_f64();
    let mut evaluation = policy.evaluate(&samples, &solver)?;
    evaluation.sampling_seconds = Some(seconds);
    let text = serde_json::to_string_pretty(&evaluation)?;
    let files = RunDir::new(run_dir);
    let path = if final_evaluation {
        files.samples(which.name())
    } else {
        let split = format!("{:?}", split.unwrap_or(s.split)).to_lowercase();
        let name = SampleName {
            step: policy.deployed.state.step,
            split: &split,
            count: n.unwrap_or(s.count),
            steps: steps.unwrap_or(s.steps),
            seed: seed.unwrap_or(s.seed),
        };
        files.samples_of(which.name(), &name)
    };
    write_atomic(&path, serde_json::to_string(&samples)?.as_bytes())?;
    if final_evaluation {
        write_atomic(&files.metrics(), text.as_bytes())?;
    } else {
        say!("samples written to {}", path.display());
    }
    Ok(text)
}
