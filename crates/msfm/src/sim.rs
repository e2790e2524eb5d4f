//! `msfm sim replay` and `msfm bench sim`: the simulator's fidelity figures (computed by
//! `msfm_eval::replay`) and its speed.

use crate::emit;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use msfm_data::PushtReplay;
use msfm_eval::replay::{demonstrations, fidelity};
use msfm_sim::replay;
use serde_json::json;

/// `a..b` (end excluded) or a single number, within `0..limit`; errors name `flag`.
pub fn parse_range(flag: &str, text: &str, limit: usize) -> Result<std::ops::Range<usize>> {
    let range = match text.split_once("..") {
        Some((a, b)) => {
            let parse = |s: &str, what: &str| {
                s.trim()
                    .parse::<usize>()
                    .with_context(|| format!("{flag} {text:?}: {what} {s:?} is not a number"))
            };
            parse(a, "start")?..parse(b, "end")?
        }
        None => {
            let e: usize = text
                .trim()
                .parse()
                .with_context(|| format!("{flag} {text:?}: expected a..b or a number"))?;
            e..e + 1
        }
    };
    if range.is_empty() || range.end > limit {
        bail!("{flag} {text:?}: must be a non-empty range within 0..{limit}");
    }
    Ok(range)
}

/// Replays the episodes and prints the fidelity figures.
pub fn run(root: Option<PathBuf>, episodes: &str, verbose: bool) -> Result<()> {
    let root = root.unwrap_or_else(msfm_data::default_root);
    let range = parse_range("--episodes", episodes, usize::MAX)?;
    let report = fidelity(&root, range, verbose)?;
    emit(serde_json::to_string_pretty(&report)?)?;
    Ok(())
}

/// `msfm bench sim`: open-loop replay of every demonstration, `reps` times on one thread;
/// reports actions (and substeps) per second, the median over repetitions.
pub fn bench(reps: usize) -> Result<serde_json::Value> {
    let root = msfm_data::default_root();
    let data = PushtReplay::open(&msfm_data::pusht::replay_path(&root))?;
    let episodes = demonstrations(&data, 0..data.episodes());
    let actions: usize = episodes.iter().map(|d| d.actions.len()).sum();
    let mut rates: Vec<f64> = (0..reps.max(1))
        .map(|_| {
            let start = Instant::now();
            let mut checksum = 0.0;
            for demo in &episodes {
                checksum += replay(demo.init, &demo.actions, &[], &[]).final_coverage;
            }
            std::hint::black_box(checksum);
            actions as f64 / start.elapsed().as_secs_f64()
        })
        .collect();
    rates.sort_by(f64::total_cmp);
    let median = rates[rates.len() / 2];
    let report = json!({
        "what": "open-loop replay of all demonstrations (reset, then 10 substeps per action), one thread",
        "episodes": episodes.len(),
        "actions_per_repetition": actions,
        "repetitions": rates.len(),
        "actions_per_second": median,
        "substeps_per_second": median * msfm_sim::SUBSTEPS as f64,
        "over_the_20000_target": median / 20_000.0,
    });
    Ok(report)
}
