//! The closed-loop figures of `msfm report`: success rates with Wilson intervals and mean max
//! rewards with normal intervals (the run beside a baseline run), and one matched episode of
//! both as frames and GIFs, re-simulated from the recorded actions and disturbances.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use msfm_plot::{Bar, bars};
use msfm_sim::{Frame, PushT, write_gif};
use serde_json::Value;

use crate::eval::wilson;

fn read_lines(path: &Path) -> Result<Vec<Value>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}: cannot read", path.display()))?;
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .enumerate()
        .map(|(i, l)| serde_json::from_str(l).with_context(|| format!("{} line {}: not JSON", path.display(), i + 1)))
        .collect()
}

fn numbers(v: &Value) -> Vec<f64> {
    v.as_array().map(|a| a.iter().filter_map(Value::as_f64).collect()).unwrap_or_default()
}

/// Frames of one recorded episode at `every`-step intervals (and its last step).
fn frames(episode: &Value, every: usize, size: usize) -> Vec<Frame> {
    let init = numbers(&episode["init_state"]);
    let Ok(init) = <[f64; 5]>::try_from(init) else { return Vec::new() };
    let mut env = PushT::new(init);
    let actions = episode["actions"].as_array().cloned().unwrap_or_default();
    let disturbances = episode["disturbances"].as_array().cloned().unwrap_or_default();
    let mut out = vec![env.render(size)];
    for (k, action) in actions.iter().enumerate() {
        for d in disturbances.iter().filter(|d| d["step"].as_u64() == Some(k as u64)) {
            if let Ok(xy) = <[f64; 2]>::try_from(numbers(&d["block_xy"])) {
                env.place_block(xy);
            }
        }
        let a = numbers(action);
        if a.len() == 2 {
            env.step([a[0], a[1]]);
        }
        if (k + 1) % every == 0 || k + 1 == actions.len() {
            out.push(env.render(size));
        }
    }
    out
}

/// Draws `eval_<protocol>_success.png`, `_reward.png`, `_episode.png` and one GIF per run for
/// every protocol file the run has (with the baseline's, when it has the same file).
pub fn write(run: &Path, baseline: Option<&Path>, figures: &Path) -> Result<()> {
    let dir = run.join("eval");
    let Ok(entries) = std::fs::read_dir(&dir) else { return Ok(()) };
    let mut names: Vec<String> = entries
        .filter_map(|e| e.ok()?.file_name().into_string().ok())
        .filter_map(|n| n.strip_suffix(".jsonl").map(str::to_string))
        .collect();
    names.sort();
    for name in names {
        let mut runs: Vec<(String, PathBuf)> = Vec::new();
        if let Some(b) = baseline.filter(|b| b.join("eval").join(format!("{name}.jsonl")).exists()) {
            runs.push((label(b)?, b.to_path_buf()));
        }
        runs.push((label(run)?, run.to_path_buf()));
        let episodes: Vec<Vec<Value>> = runs.iter().map(|(_, r)| read_lines(&r.join("eval").join(format!("{name}.jsonl")))).collect::<Result<_>>()?;
        let (mut success, mut reward) = (Vec::new(), Vec::new());
        for ((method, _), rows) in runs.iter().zip(&episodes) {
            let n = rows.len();
            let k = rows.iter().filter(|r| r["success"].as_bool() == Some(true)).count();
            success.push(Bar { label: format!("{method} ({k}/{n})"), value: k as f64 / n.max(1) as f64, interval: Some(wilson(k, n)) });
            let values: Vec<f64> = rows.iter().filter_map(|r| r["max_reward"].as_f64()).collect();
            let mean = values.iter().sum::<f64>() / values.len().max(1) as f64;
            let sd = (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (values.len().max(2) - 1) as f64).sqrt();
            let half = 1.96 * sd / (values.len().max(1) as f64).sqrt();
            reward.push(Bar { label: format!("{method} ({mean:.3})"), value: mean, interval: Some((mean - half, (mean + half).min(1.0))) });
        }
        bars(&figures.join(format!("eval_{name}_success.png")), &format!("{name}: success (Wilson 95 %)"), "success rate", 1.0, &success)?;
        bars(&figures.join(format!("eval_{name}_reward.png")), &format!("{name}: mean max reward (95 %)"), "mean max reward", 1.0, &reward)?;
        // The matched episode: the first seed the run solves and the baseline does not.
        if episodes.iter().any(Vec::is_empty) {
            continue;
        }
        let pick = if episodes.len() == 2 {
            episodes[1]
                .iter()
                .zip(&episodes[0])
                .position(|(a, b)| a["success"].as_bool() == Some(true) && b["success"].as_bool() != Some(true))
                .unwrap_or(0)
        } else {
            0
        };
        let strips: Vec<Vec<Frame>> = episodes.iter().map(|rows| rows.get(pick).map_or_else(Vec::new, |e| frames(e, 1, 128))).collect();
        if strips.iter().any(Vec::is_empty) {
            eprintln!("{name}: the episode files hold no actions to re-simulate (written by an older msfm); no episode frames");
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
            Frame::tile(&grid, shown).write_png(&figures.join(format!("eval_{name}_episode.png")))?;
        }
        for ((method, _), strip) in runs.iter().zip(&strips) {
            let every: Vec<Frame> = strip.iter().step_by(2).cloned().collect();
            if !every.is_empty() {
                write_gif(&figures.join(format!("eval_{name}_episode_{method}.gif")), &every, 10)?;
            }
        }
        eprintln!("{name}: episode seed {} drawn (rows: {})", episodes[0][pick]["seed"], runs.iter().map(|r| r.0.as_str()).collect::<Vec<_>>().join(", "));
    }
    Ok(())
}

fn label(run: &Path) -> Result<String> {
    let config = std::fs::read_to_string(run.join("config.toml")).with_context(|| format!("{}: no config.toml", run.display()))?;
    let table: toml::Table = toml::from_str(&config).with_context(|| format!("{}/config.toml: not TOML", run.display()))?;
    Ok(table["experiment"]["method"].as_str().unwrap_or("?").to_uppercase())
}
