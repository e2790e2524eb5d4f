//! `msfm train`: a run from a config (or resumed), then the selected checkpoint sampled.

use std::path::Path;

use anyhow::{Context, Result, bail};
use msfm_run::RunDir;
use msfm_train::{ExperimentConfig, SampleRequest, Which, memory, train};

use super::Bar;
use super::sample::sample_and_write;
use crate::cli::TrainArgs;
use crate::{device, emit};

pub(crate) fn run(args: TrainArgs) -> Result<()> {
    let device = device(args.device)?;
    let (config, run_dir, resuming) = match args.resume {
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
            let path = args.config.context("--config is required")?;
            let config = ExperimentConfig::load(&path, &args.overrides)?;
            let dir =
                args.run_dir.unwrap_or_else(|| Path::new("runs").join(&config.experiment.name));
            (config, dir, false)
        }
    };
    memory::check(&config, args.max_memory)?;
    let mut bar = Bar::new();
    let outcome = train(&config, &run_dir, &device, resuming, args.until_step, &mut bar)?;
    bar.finish();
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
    emit(&evaluation)
}
