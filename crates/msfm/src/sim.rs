//! `msfm sim replay`: the simulator against the Push-T demonstrations and the reference's own
//! trajectories, as fidelity figures in JSON.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use msfm_data::PushtReplay;
use msfm_sim::{EpisodeReplay, State, read_trajectories, replay, teacher_forced_errors};
use serde_json::json;

/// An open-loop replay is faithful when its T never drifts further than this (px).
pub const FAITHFUL_PX: f64 = 1e-3;

/// `a..b` (end excluded) or a single episode number.
pub fn parse_range(text: &str, episodes: usize) -> Result<std::ops::Range<usize>> {
    let range = match text.split_once("..") {
        Some((a, b)) => {
            let parse = |s: &str, what: &str| s.trim().parse::<usize>().with_context(|| format!("--episodes {text:?}: {what} {s:?} is not a number"));
            parse(a, "start")?..parse(b, "end")?
        }
        None => {
            let e: usize = text.trim().parse().with_context(|| format!("--episodes {text:?}: expected a..b or a number"))?;
            e..e + 1
        }
    };
    if range.is_empty() || range.end > episodes {
        bail!("--episodes {text:?}: must be a non-empty range within 0..{episodes}");
    }
    Ok(range)
}

/// `replay_reference.csv`: per episode, the reference's own max reward and drift.
fn reference_rows(path: &Path) -> Result<Vec<(usize, f64, f64)>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}: cannot read", path.display()))?;
    let mut rows = Vec::new();
    for (i, line) in text.lines().enumerate().skip(1).filter(|(_, l)| !l.trim().is_empty()) {
        let fields: Vec<&str> = line.split(',').collect();
        let number = |k: usize| -> Result<f64> {
            fields.get(k).and_then(|f| f.trim().parse().ok()).with_context(|| format!("{} line {}: column {} is not a number", path.display(), i + 1, k + 1))
        };
        rows.push((number(0)? as usize, number(4)?, number(5)?));
    }
    Ok(rows)
}

fn state(values: &[f32]) -> State {
    std::array::from_fn(|k| f64::from(values[k]))
}

/// Replays the episodes and prints the fidelity figures.
pub fn run(root: Option<PathBuf>, episodes: Option<String>, verbose: bool) -> Result<()> {
    let root = root.unwrap_or_else(msfm_data::default_root);
    let data = PushtReplay::open(&msfm_data::pusht::replay_path(&root))?;
    let range = parse_range(episodes.as_deref().unwrap_or("0..206").trim(), data.episodes())?;
    let reference_path = root.join("pusht/replay_reference.csv");
    let reference = reference_rows(&reference_path)?;
    let start = Instant::now();
    let (mut replays, mut actions_run) = (Vec::new(), 0usize);
    for e in range.clone() {
        let steps = data.episode_range(e);
        let states: Vec<State> = steps.clone().map(|t| state(&data.states[5 * t..5 * t + 5])).collect();
        let actions: Vec<[f64; 2]> = steps.map(|t| [f64::from(data.actions[2 * t]), f64::from(data.actions[2 * t + 1])]).collect();
        actions_run += actions.len();
        replays.push((e, replay(states[0], &actions, &states[1..])));
    }
    let seconds = start.elapsed().as_secs_f64();
    let lookup = |e: usize| reference.iter().find(|r| r.0 == e);
    let success = |r: f64| r >= 0.95;
    let faithful = replays.iter().filter(|(_, r)| r.max_block_error <= FAITHFUL_PX).count();
    let (mut agree, mut ours, mut theirs, mut flips) = (0, 0, 0, Vec::new());
    for (e, r) in &replays {
        let reference = lookup(*e).with_context(|| format!("{}: no row for episode {e}", reference_path.display()))?;
        ours += usize::from(success(r.max_reward));
        theirs += usize::from(success(reference.1));
        if success(r.max_reward) == success(reference.1) {
            agree += 1;
        } else {
            flips.push(json!({"episode": e, "max_reward": r.max_reward, "reference_max_reward": reference.1}));
        }
    }
    let mut errors: Vec<f64> = replays.iter().map(|(_, r)| r.max_block_error).collect();
    errors.sort_by(f64::total_cmp);
    let mut report = json!({
        "data_root": root.display().to_string(),
        "episodes": replays.len(),
        "init": "each episode's recorded first state (float32), the T placed at its recorded origin",
        "open_loop_block_error_px": {
            "episodes_within": {"threshold_px": FAITHFUL_PX, "count": faithful},
            "median_of_episode_max": errors[errors.len() / 2],
            "max": errors[errors.len() - 1],
        },
        "success": {
            "rule": "max reward ≥ 0.95",
            "ours": ours,
            "reference": theirs,
            "agreement": agree,
            "disagreements": flips,
        },
        "seconds": seconds,
        "actions_per_second": actions_run as f64 / seconds,
    });
    let golden = root.join("pusht/golden/replay_ep0-9.jsonl");
    if golden.exists() {
        let trajectories = read_trajectories(&golden)?;
        let forced: Vec<f64> = trajectories.iter().filter_map(teacher_forced_errors).flatten().collect();
        let open: Vec<EpisodeReplay> = trajectories.iter().map(|t| replay(t.init_state, &t.actions, &t.states)).collect();
        report["golden"] = json!({
            "file": golden.display().to_string(),
            "episodes": trajectories.len(),
            "teacher_forced_block_error_px": {
                "steps": forced.len(),
                "mean": forced.iter().sum::<f64>() / forced.len().max(1) as f64,
                "max": forced.iter().copied().fold(0.0, f64::max),
            },
            "open_loop_block_error_px_max": open.iter().map(|r| r.max_block_error).fold(0.0, f64::max),
        });
    }
    if verbose {
        report["rows"] = replays
            .iter()
            .map(|(e, r)| {
                let mut row = serde_json::to_value(r).unwrap_or_default();
                row["episode"] = (*e).into();
                row["reference_max_reward"] = lookup(*e).map(|x| x.1).into();
                row["reference_block_error_px"] = lookup(*e).map(|x| x.2).into();
                row
            })
            .collect();
    }
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}

/// `msfm bench sim`: open-loop replay of every demonstration, `reps` times on one thread;
/// prints actions (and substeps) per second, the median over repetitions.
pub fn bench(reps: usize) -> Result<()> {
    let root = msfm_data::default_root();
    let data = PushtReplay::open(&msfm_data::pusht::replay_path(&root))?;
    let episodes: Vec<(State, Vec<[f64; 2]>)> = (0..data.episodes())
        .map(|e| {
            let steps = data.episode_range(e);
            let init = state(&data.states[5 * steps.start..5 * steps.start + 5]);
            (init, steps.map(|t| [f64::from(data.actions[2 * t]), f64::from(data.actions[2 * t + 1])]).collect())
        })
        .collect();
    let actions: usize = episodes.iter().map(|(_, a)| a.len()).sum();
    let mut rates: Vec<f64> = (0..reps.max(1))
        .map(|_| {
            let start = Instant::now();
            let mut checksum = 0.0;
            for (init, acts) in &episodes {
                checksum += replay(*init, acts, &[]).final_coverage;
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
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}
