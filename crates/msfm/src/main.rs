//! `msfm`: train, sample, report on and benchmark flow-matching policies.
//!
//! Every error ends the process with exit code 2 and one message naming the file, key or value
//! at fault; nothing here panics on user input.

use std::path::Path;
use std::process::ExitCode;

use anyhow::{Context, Result, bail};
use burn::tensor::Device;
use clap::{Parser, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use msfm_eval::pusht::EvalRequest;
use msfm_run::RunDir;
use msfm_train::{
    DataSection, Experiment, ExperimentConfig, SampleRequest, Split, TrainObserver, Which,
    existing_dir, export_bundle, export_run, memory, read_json, sample_run, train,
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
mod cli;
mod eval;
mod report;
mod report_eval;
mod robosuite;
mod serve;
mod sim;
mod study;

use cli::{
    BenchTarget, Cli, ClosedLoopArg, Command, DeviceKind, EvalCommand, SimCommand, WeightFormat,
    parse_seeds,
};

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
        Err(e)
            if e.downcast_ref::<std::io::Error>()
                .is_some_and(|e| e.kind() == std::io::ErrorKind::BrokenPipe) =>
        {
            ExitCode::SUCCESS
        }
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

/// The device for `kind`, falling back to `$MSFM_DEVICE` and then flex.
pub(crate) fn device(kind: Option<DeviceKind>) -> Result<Device> {
    let kind = match kind {
        Some(k) => k,
        None => match std::env::var("MSFM_DEVICE") {
            Ok(v) => DeviceKind::from_str(&v, true).map_err(|_| {
                anyhow::anyhow!("MSFM_DEVICE = {v:?}: expected flex, ndarray, cuda or wgpu")
            })?,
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
    let style =
        ProgressStyle::with_template("{bar:30} {pos}/{len} steps  {msg}  [{elapsed} < {eta}]")
            .unwrap_or_else(|_| ProgressStyle::default_bar());
    bar.set_style(style);
    Bar(bar)
}

fn run(cli: Cli) -> Result<()> {
    if let Some(threads) = cli.threads {
        // Before any kernel runs, so the global pool is this one and not rayon's default.
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build_global()
            .with_context(|| format!("--threads {threads}"))?;
    }
    match cli.command {
        Command::Train {
            config,
            overrides,
            resume,
            run_dir,
            device: kind,
            until_step,
            max_memory,
        } => {
            let device = device(kind)?;
            let (config, run_dir, resuming) = match resume {
                Some(dir) => {
                    let path = RunDir::new(&dir).config();
                    if !path.exists() {
                        bail!(
                            "--resume {}: no config.toml there, so it is not a run directory",
                            dir.display()
                        );
                    }
                    (ExperimentConfig::load_resolved(&path)?, dir, true)
                }
                None => {
                    let path = config.context("--config is required")?;
                    let config = ExperimentConfig::load(&path, &overrides)?;
                    let dir =
                        run_dir.unwrap_or_else(|| Path::new("runs").join(&config.experiment.name));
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
            let evaluation =
                sample_and_write(&run_dir, Which::Best, SampleRequest::default(), &device, true)?;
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
                    simulator: study::Simulator::Pusht {
                        init: p.init.into(),
                        disturb: p.disturb,
                        protocol: p.protocol,
                    },
                }),
                ClosedLoopArg::Robosuite => {
                    if p.disturb || p.protocol.is_some() || p.init != eval::InitArg::Legacy {
                        bail!(
                            "--disturb, --protocol and --init are Push-T protocol flags; --closed-loop robosuite takes none of them"
                        );
                    }
                    Some(study::ClosedLoop {
                        checkpoints,
                        episodes: episodes(robosuite::PROTOCOL_SEEDS)?,
                        max_steps: p.max_steps,
                        simulator: study::Simulator::Robosuite(robosuite::Client::find(&clients)?),
                    })
                }
            };
            let request = study::StudyRequest {
                config,
                overrides,
                seeds: parse_seeds(&seeds)?,
                dir,
                closed_loop,
                curve_every,
                max_memory,
            };
            let mut bar = progress_bar();
            let done = study::run(&request, &device(kind)?, &mut bar);
            bar.0.finish_and_clear();
            done
        }
        Command::Sample { run, checkpoint, n, seed, device: kind, split, steps, max_memory } => {
            let which = Which::from(checkpoint);
            let request =
                SampleRequest { n, seed, split: split.map(Split::from), steps, max_memory };
            let evaluation = sample_and_write(&run, which, request, &device(kind)?, false)?;
            emit(&evaluation)?;
            Ok(())
        }
        Command::Sim { command: SimCommand::Replay { episodes, verbose, root } } => {
            sim::run(root, &episodes, verbose)
        }
        Command::Eval {
            command: EvalCommand::Pusht { run, checkpoint, seeds, protocol: p, device: kind, force },
        } => {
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
                summary["rows"] = experiment.write_rows(&dir)?;
            }
            let needs = memory::estimate(&config)?;
            summary["memory_estimate_bytes"] =
                needs.iter().map(|n| (n.key.to_string(), serde_json::json!(n.bytes))).collect();
            emit(serde_json::to_string_pretty(&summary)?)?;
            Ok(())
        }
        Command::Report { run: Some(run), baseline, .. } => {
            report::write(&run, baseline.as_deref())
        }
        Command::Report { study: Some(dir), baseline, .. } => {
            let figure = study::curve_figure(&dir, baseline.as_deref())?;
            emit(serde_json::json!({ "figure": figure.display().to_string() }).to_string())
        }
        Command::Report { run: None, study: None, .. } => {
            unreachable!("clap requires --run or --study")
        }
        Command::Export { run, checkpoint, format, out } => {
            let which = Which::from(checkpoint);
            let exported = match format {
                WeightFormat::Safetensors => {
                    let out = out.unwrap_or_else(|| run.join("export").join(which.name()));
                    serde_json::to_value(export_run(&run, which, &out, &device(None)?)?)?
                }
                WeightFormat::Bundle => {
                    let out = out.unwrap_or_else(|| {
                        run.join("export").join(format!("{}-bundle", which.name()))
                    });
                    serde_json::to_value(export_bundle(&existing_dir(&run, which), &out)?)?
                }
            };
            emit(serde_json::to_string_pretty(&exported)?)?;
            Ok(())
        }
        Command::Bench {
            target,
            reps,
            device: kind,
            steps,
            samples,
            config,
            overrides,
            run,
            clients,
            requests,
            body,
            json,
            baseline,
        } => {
            // Read before measuring, so a bad file fails in a second rather than after the run.
            let baseline = baseline
                .map(|path| {
                    read_json::<serde_json::Value>(&path)
                        .map(|before| (path, before))
                        .with_context(|| "--baseline".to_string())
                })
                .transpose()?;
            let only = || {
                kind.map(|k| device(Some(k)).map(|d| (format!("{k:?}").to_lowercase(), d)))
                    .transpose()
            };
            let report = match target {
                BenchTarget::Ellipse => bench::run(&config, steps, samples, only()?)?,
                BenchTarget::Unet => bench_unet::run(reps, only()?)?,
                BenchTarget::Sim => sim::bench(reps)?,
                BenchTarget::Serve => {
                    let run = run.context("bench serve needs --run <RUN_DIR>")?;
                    serve::bench(
                        &existing_dir(&run, Which::Best),
                        clients,
                        requests,
                        body.as_deref(),
                        &device(kind)?,
                    )?
                }
                BenchTarget::Methods => bench_methods::run(
                    &config,
                    &overrides,
                    run.as_deref(),
                    reps,
                    steps,
                    samples,
                    &device(kind)?,
                )?,
            };
            let failed = report["failed_requests"].as_u64().unwrap_or(0);
            bench::publish(
                report,
                json.as_deref(),
                baseline.as_ref().map(|(p, v)| (p.as_path(), v)),
            )?;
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
                bail!(
                    "{given}: an empty token would turn authentication off; leave it out to serve without one"
                );
            }
            let options = msfm_serve::ServeOptions { addr, token, max_batch, ..Default::default() };
            serve::run(&dir, &options, &device(kind)?)
        }
    }
}

/// Samples a checkpoint into its run ([`sample_run`]) and returns the evaluation as pretty
/// JSON, saying where a later sample's plans went.
pub(crate) fn sample_and_write(
    run_dir: &Path,
    which: Which,
    request: SampleRequest,
    device: &Device,
    final_evaluation: bool,
) -> Result<String> {
    let sampled = sample_run(run_dir, which, &request, device, final_evaluation)?;
    if !final_evaluation {
        say!("samples written to {}", sampled.samples.display());
    }
    Ok(serde_json::to_string_pretty(&sampled.evaluation)?)
}
