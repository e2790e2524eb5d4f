//! `msfm eval pusht`: the flags of a closed-loop evaluation in the native simulator (the loop,
//! the protocol and its statistics live in `msfm_eval`).

use crate::emit;
use anyhow::Result;
use burn::tensor::Device;
use msfm_eval::pusht::{EvalRequest, InitMapping, evaluate};
use msfm_train::{Deployed, existing_dir};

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

/// Runs the evaluation and prints its totals.
pub fn run(request: EvalRequest, device: &Device) -> Result<()> {
    // The checkpoint alone: the native simulator needs no training data.
    let policy = Deployed::open(&existing_dir(&request.run, request.which), device)?;
    let totals = evaluate(&policy, &request)?;
    emit(serde_json::to_string_pretty(&totals)?)?;
    Ok(())
}
