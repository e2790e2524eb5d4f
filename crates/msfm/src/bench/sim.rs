//! `msfm bench sim`: the Push-T simulator's speed, replaying the demonstrations open loop.

use std::time::Instant;

use anyhow::Result;
use msfm_eval::replay::demonstrations;
use msfm_sim::replay;
use serde_json::json;

/// `msfm bench sim`: open-loop replay of every demonstration, `reps` times on one thread;
/// reports actions (and substeps) per second, the median over repetitions.
pub(super) fn run(reps: usize) -> Result<serde_json::Value> {
    let root = msfm_data::default_root();
    let data = msfm_data::pusht::open(&msfm_data::pusht::replay_path(&root))?;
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
