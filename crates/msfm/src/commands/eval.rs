//! `msfm eval pusht`: a closed-loop evaluation in the native simulator (the loop, the protocol
//! and its statistics live in `msfm_eval`).

use anyhow::Result;
use msfm_eval::parse_range;
use msfm_eval::pusht::{EvalRequest, evaluate};
use msfm_train::{Deployed, Which};

use crate::cli::{EvalCommand, EvalPushtArgs};
use crate::{device, emit};

pub(crate) fn run(command: EvalCommand) -> Result<()> {
    let EvalCommand::Pusht(args) = command;
    pusht(args)
}

/// Runs the episodes and prints their totals.
fn pusht(args: EvalPushtArgs) -> Result<()> {
    let request = EvalRequest {
        run: args.run,
        which: Which::from(args.checkpoint),
        seeds: parse_range("--seeds", &args.seeds, usize::MAX)?,
        init: args.protocol.init.into(),
        disturb: args.protocol.disturb,
        max_steps: args.protocol.max_steps,
        protocol: args.protocol.protocol,
        force: args.force,
    };
    let device = device(args.device)?;
    // The checkpoint alone: the native simulator needs no training data.
    let policy = Deployed::open_checkpoint(&request.run, request.which, &device)?;
    let totals = evaluate(&policy, &request)?;
    emit(serde_json::to_string_pretty(&totals)?)
}
