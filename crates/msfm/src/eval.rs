//! `msfm eval pusht`: the flags of a closed-loop evaluation in the native simulator (the loop,
//! the protocol and its statistics live in `msfm_eval`).

use std::path::PathBuf;

use anyhow::Result;
use burn::tensor::Device;
use msfm_eval::pusht::{EvalRequest, InitMapping, evaluate};
use msfm_train::Deployed;

use crate::emit;

/// Which reset mapping the initial states come from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum InitArg {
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
pub struct ProtocolArgs {
    /// Initial-state mapping.
    #[arg(long, value_enum, default_value = "legacy")]
    pub init: InitArg,
    /// Apply the protocol's ten block translations per episode.
    #[arg(long)]
    pub disturb: bool,
    /// Step limit per episode (default: the protocol's 1,000).
    #[arg(long, value_parser = crate::cli::at_least_one)]
    pub max_steps: Option<usize>,
    /// The protocol file (default: `pusht/eval_protocol.json` under the run's data root).
    #[arg(long)]
    pub protocol: Option<PathBuf>,
}

/// Runs the evaluation and prints its totals.
pub fn run(request: EvalRequest, device: &Device) -> Result<()> {
    // The checkpoint alone: the native simulator needs no training data.
    let policy = Deployed::open_checkpoint(&request.run, request.which, device)?;
    let totals = evaluate(&policy, &request)?;
    emit(serde_json::to_string_pretty(&totals)?)?;
    Ok(())
}
