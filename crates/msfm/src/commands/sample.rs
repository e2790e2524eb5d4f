//! `msfm sample`: a checkpoint's plans or samples, written into its run, and their metrics.

use std::path::Path;

use anyhow::Result;
use burn::tensor::Device;
use msfm_train::{SampleRequest, Split, Which, sample_run};

use crate::cli::SampleArgs;
use crate::{device, emit};

pub(crate) fn run(args: SampleArgs) -> Result<()> {
    let request = SampleRequest {
        n: args.n,
        seed: args.seed,
        split: args.split.map(Split::from),
        steps: args.steps,
        max_memory: args.max_memory,
    };
    let evaluation = sample_and_write(
        &args.run,
        Which::from(args.checkpoint),
        request,
        &device(args.device)?,
        false,
    )?;
    emit(&evaluation)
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
