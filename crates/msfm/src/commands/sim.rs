//! `msfm sim replay`: the simulator's fidelity figures, computed by `msfm_eval::replay`.

use anyhow::Result;
use msfm_eval::parse_range;
use msfm_eval::replay::fidelity;

use crate::cli::{ReplayArgs, SimCommand};
use crate::emit;

pub(crate) fn run(command: SimCommand) -> Result<()> {
    let SimCommand::Replay(args) = command;
    replay(args)
}

/// Replays the episodes and prints the fidelity figures.
fn replay(args: ReplayArgs) -> Result<()> {
    let root = args.root.unwrap_or_else(msfm_data::default_root);
    let range = parse_range("--episodes", &args.episodes, usize::MAX)?;
    let report = fidelity(&root, range, args.verbose)?;
    emit(serde_json::to_string_pretty(&report)?)
}
