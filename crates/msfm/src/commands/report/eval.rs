//! The closed-loop figures of `msfm report`: success rates with Wilson intervals and mean max
//! rewards with normal intervals (the run beside a baseline run), and one matched episode of
//! both as frames and GIFs, re-simulated from the recorded actions and disturbances.

use std::path::{Path, PathBuf};

use anyhow::Result;
use msfm_eval::pusht::read_episodes;
use msfm_eval::{EpisodeRecord, mean_interval, wilson};
use msfm_plot::{Bar, bars};
use msfm_run::RunDir;
use msfm_sim::{Frame, PushT, write_gif};
use msfm_train::ExperimentConfig;

/// Frames of one recorded episode at `every`-step intervals (and its last step); none when the
/// record holds no Push-T state.
fn frames(episode: &EpisodeRecord, every: usize, size: usize) -> Vec<Frame> {
    let Ok(init) = <[f64; 5]>::try_from(episode.init_state.as_slice()) else { return Vec::new() };
    let mut env = PushT::new(init);
    let mut out = vec![env.render(size)];
    for (k, action) in episode.actions.iter().enumerate() {
        for d in episode.disturbances.iter().filter(|d| d.step == k) {
            if let Ok(xy) = <[f64; 2]>::try_from(d.block_xy.as_slice()) {
                env.place_block(xy);
            }
        }
        if let Ok(a) = <[f64; 2]>::try_from(action.as_slice()) {
            env.step(a);
        }
        if (k + 1) % every == 0 || k + 1 == episode.actions.len() {
            out.push(env.render(size));
        }
    }
    out
}

/// Draws `eval_<protocol>_success.png`, `_reward.png`, `_episode.png` and one GIF per run for
/// every protocol file the run has (with the baseline's, when it has the same file).
pub(super) fn write(run: &Path, baseline: Option<&Path>, figures: &Path) -> Result<()> {
    let dir = RunDir::new(run).eval_dir();
    let Ok(entries) = std::fs::read_dir(&dir) else { return Ok(()) };
    let mut names: Vec<String> = entries
        .filter_map(|e| e.ok()?.file_name().into_string().ok())
        .filter_map(|n| n.strip_suffix(".jsonl").map(str::to_string))
        .collect();
    names.sort();
    for name in names {
        let mut runs: Vec<(String, PathBuf)> = Vec::new();
        if let Some(b) =
            baseline.filter(|b| RunDir::new(b).eval_file(&format!("{name}.jsonl")).exists())
        {
            runs.push((label(b)?, b.to_path_buf()));
        }
        runs.push((label(run)?, run.to_path_buf()));
        let episodes: Vec<Vec<EpisodeRecord>> = runs
            .iter()
            .map(|(_, r)| read_episodes(&RunDir::new(r).eval_file(&format!("{name}.jsonl"))))
            .collect::<Result<_, _>>()?;
        let (mut success, mut reward) = (Vec::new(), Vec::new());
        for ((method, _), rows) in runs.iter().zip(&episodes) {
            let n = rows.len();
            let k = rows.iter().filter(|r| r.success).count();
            success.push(Bar {
                label: format!("{method} ({k}/{n})"),
                value: k as f64 / n.max(1) as f64,
                interval: Some(wilson(k, n)),
            });
            let values: Vec<f64> = rows.iter().map(|r| r.max_reward).collect();
            let (mean, (low, high)) =
                if values.is_empty() { (0.0, (0.0, 0.0)) } else { mean_interval(&values) };
            reward.push(Bar {
                label: format!("{method} ({mean:.3})"),
                value: mean,
                interval: Some((low, high.min(1.0))),
            });
        }
        bars(
            &figures.join(format!("eval_{name}_success.png")),
            &format!("{name}: success (Wilson 95 %)"),
            "success rate",
            1.0,
            &success,
        )?;
        bars(
            &figures.join(format!("eval_{name}_reward.png")),
            &format!("{name}: mean max reward (95 %)"),
            "mean max reward",
            1.0,
            &reward,
        )?;
        // The matched episode: the first seed the run solves and the baseline does not.
        if episodes.iter().any(Vec::is_empty) {
            continue;
        }
        let pick = if episodes.len() == 2 {
            episodes[1]
                .iter()
                .zip(&episodes[0])
                .position(|(a, b)| a.success && !b.success)
                .unwrap_or(0)
        } else {
            0
        };
        let strips: Vec<Vec<Frame>> = episodes
            .iter()
            .map(|rows| rows.get(pick).map_or_else(Vec::new, |e| frames(e, 1, 128)))
            .collect();
        if strips.iter().any(Vec::is_empty) {
            say!(
                "{name}: the episode files hold no Push-T states to re-simulate; no episode frames"
            );
            continue;
        }
        let longest = strips.iter().map(Vec::len).max().unwrap_or(1);
        let shown = 8;
        let mut grid = Vec::new();
        for strip in &strips {
            for j in 0..shown {
                let at = (j * (longest - 1) / (shown - 1)).min(strip.len().saturating_sub(1));
                grid.push(strip[at].clone());
            }
        }
        if !grid.is_empty() {
            Frame::tile(&grid, shown)
                .write_png(&figures.join(format!("eval_{name}_episode.png")))?;
        }
        for ((method, _), strip) in runs.iter().zip(&strips) {
            let every: Vec<Frame> = strip.iter().step_by(2).cloned().collect();
            if !every.is_empty() {
                write_gif(&figures.join(format!("eval_{name}_episode_{method}.gif")), &every, 10)?;
            }
        }
        say!(
            "{name}: episode seed {} drawn (rows: {})",
            episodes[0][pick].seed,
            runs.iter().map(|r| r.0.as_str()).collect::<Vec<_>>().join(", ")
        );
    }
    Ok(())
}

/// FM or MSFM, from the run's resolved config.
fn label(run: &Path) -> Result<String> {
    let config = ExperimentConfig::load_resolved(&RunDir::new(run).config())?;
    Ok(format!("{:?}", config.experiment.method).to_uppercase())
}
