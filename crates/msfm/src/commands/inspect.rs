//! `msfm inspect`: what a config will train on, or one Square demo's reconstructed commands.

use anyhow::{Result, bail};
use msfm_train::{DataSection, Experiment, ExperimentConfig, memory};

use crate::cli::InspectArgs;
use crate::emit;

pub(crate) fn run(args: InspectArgs) -> Result<()> {
    let config = ExperimentConfig::load(&args.config, &args.overrides)?;
    if let Some(demo) = &args.demo {
        let DataSection::Square(square) = &config.data else {
            bail!(
                "{}: --demo needs a Square config (data.kind = \"square\"), this one has data.kind = {}",
                args.config.display(),
                config.data.kind()
            );
        };
        return emit(serde_json::to_string(&square.demo_goals(demo)?)?);
    }
    memory::check(&config, None)?;
    let experiment = Experiment::build(&config, None)?;
    let mut summary = experiment.summary();
    if let Some(dir) = &args.rows {
        summary["rows"] = experiment.write_rows(dir)?;
    }
    let needs = memory::estimate(&config)?;
    summary["memory_estimate_bytes"] =
        needs.iter().map(|n| (n.key.to_string(), serde_json::json!(n.bytes))).collect();
    emit(serde_json::to_string_pretty(&summary)?)
}
