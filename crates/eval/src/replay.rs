//! The native simulator against the Push-T demonstrations and the reference's own trajectories:
//! open-loop replay of every episode from its recorded first state, success agreement with
//! `replay_reference.csv`, and teacher-forced and open-loop errors against the golden episodes.

use std::path::{Path, PathBuf};
use std::time::Instant;

use msfm_data::Replay;
use msfm_sim::{EpisodeReplay, State, read_trajectories, replay, teacher_forced_errors};
use serde::Serialize;

use crate::error::EvalError;

/// An open-loop replay is faithful when its T never drifts further than this (px).
pub const FAITHFUL_PX: f64 = 1e-3;

/// Success of a demonstration: max reward ≥ 0.95.
const SUCCESS_REWARD: f64 = 0.95;

/// One row of `replay_reference.csv`: the reference's own replay of an episode.
struct ReferenceRow {
    episode: usize,
    max_reward: f64,
    block_error: f64,
}

/// `replay_reference.csv`: per episode, the reference's own max reward and drift.
fn reference_rows(path: &Path) -> Result<Vec<ReferenceRow>, EvalError> {
    let text = std::fs::read_to_string(path).map_err(|e| EvalError::io(path, e))?;
    let mut rows = Vec::new();
    for (i, line) in text.lines().enumerate().skip(1).filter(|(_, l)| !l.trim().is_empty()) {
        let fields: Vec<&str> = line.split(',').collect();
        let number = |k: usize| -> Result<f64, EvalError> {
            fields.get(k).and_then(|f| f.trim().parse().ok()).ok_or_else(|| EvalError::Format {
                path: path.to_path_buf(),
                message: format!("line {}: column {} is not a number", i + 1, k + 1),
            })
        };
        rows.push(ReferenceRow {
            episode: number(0)? as usize,
            max_reward: number(4)?,
            block_error: number(5)?,
        });
    }
    Ok(rows)
}

fn state(values: &[f32]) -> State {
    std::array::from_fn(|k| f64::from(values[k]))
}

/// One recorded demonstration, ready to replay.
pub struct Demonstration {
    /// Its episode index.
    pub episode: usize,
    /// The first recorded state.
    pub init: State,
    /// The recorded actions.
    pub actions: Vec<[f64; 2]>,
    /// The recorded states after each action but the last.
    pub recorded: Vec<State>,
}

/// The demonstrations `episodes` of the replay.
pub fn demonstrations(data: &Replay, episodes: std::ops::Range<usize>) -> Vec<Demonstration> {
    episodes
        .map(|episode| {
            let steps = data.episode_range(episode);
            let states: Vec<State> =
                steps.clone().map(|t| state(&data.states[5 * t..5 * t + 5])).collect();
            let actions = steps
                .map(|t| [f64::from(data.actions[2 * t]), f64::from(data.actions[2 * t + 1])])
                .collect();
            Demonstration { episode, init: states[0], actions, recorded: states[1..].to_vec() }
        })
        .collect()
}

/// Open-loop drift of the replayed episodes.
#[derive(Clone, Debug, Serialize)]
pub struct DriftTotals {
    /// Episodes within [`FAITHFUL_PX`].
    pub episodes_within: Within,
    /// Median of the per-episode maxima (px).
    pub median_of_episode_max: f64,
    /// Largest drift (px).
    pub max: f64,
}

/// How many episodes stay within a threshold.
#[derive(Clone, Debug, Serialize)]
pub struct Within {
    /// The threshold (px).
    pub threshold_px: f64,
    /// Episodes within it.
    pub count: usize,
}

/// One episode whose success differs from the reference's.
#[derive(Clone, Debug, Serialize)]
pub struct Disagreement {
    /// The episode.
    pub episode: usize,
    /// Our max reward.
    pub max_reward: f64,
    /// The reference's.
    pub reference_max_reward: f64,
}

/// Success agreement with the reference.
#[derive(Clone, Debug, Serialize)]
pub struct SuccessAgreement {
    /// The success rule.
    pub rule: &'static str,
    /// Successes here.
    pub ours: usize,
    /// Successes in the reference.
    pub reference: usize,
    /// Episodes that agree.
    pub agreement: usize,
    /// Episodes that do not.
    pub disagreements: Vec<Disagreement>,
}

/// Errors against the golden episodes.
#[derive(Clone, Debug, Serialize)]
pub struct GoldenTotals {
    /// The golden file.
    pub file: String,
    /// Its episodes.
    pub episodes: usize,
    /// One-step errors from the recorded states.
    pub teacher_forced_block_error_px: StepErrors,
    /// Largest open-loop drift from their exact initial states.
    pub open_loop_block_error_px_max: f64,
}

/// Mean and max of per-step errors.
#[derive(Clone, Debug, Serialize)]
pub struct StepErrors {
    /// Steps compared.
    pub steps: usize,
    /// Mean error (px).
    pub mean: f64,
    /// Largest error (px).
    pub max: f64,
}

/// One replayed episode beside the reference's own replay of it.
#[derive(Clone, Debug, Serialize)]
pub struct ReplayRow {
    /// The episode.
    pub episode: usize,
    /// Our replay.
    #[serde(flatten)]
    pub replay: EpisodeReplay,
    /// The reference's max reward.
    pub reference_max_reward: Option<f64>,
    /// The reference's drift (px).
    pub reference_block_error_px: Option<f64>,
}

/// What `msfm sim replay` prints.
#[derive(Clone, Debug, Serialize)]
pub struct ReplayReport {
    /// The data root read.
    pub data_root: String,
    /// Episodes replayed.
    pub episodes: usize,
    /// How each episode starts.
    pub init: &'static str,
    /// Open-loop drift.
    pub open_loop_block_error_px: DriftTotals,
    /// Success agreement.
    pub success: SuccessAgreement,
    /// Wall time of the replays.
    pub seconds: f64,
    /// Actions simulated per second.
    pub actions_per_second: f64,
    /// The golden episodes, when the file is there.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub golden: Option<GoldenTotals>,
    /// One row per episode (`--verbose`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rows: Option<Vec<ReplayRow>>,
}

/// Replays `episodes` of the replay under `root` and compares them with the reference files.
pub fn fidelity(
    root: &Path,
    episodes: std::ops::Range<usize>,
    verbose: bool,
) -> Result<ReplayReport, EvalError> {
    let data = msfm_data::pusht::open(&msfm_data::pusht::replay_path(root))?;
    if episodes.is_empty() || episodes.end > data.episodes() {
        return Err(EvalError::invalid(
            "--episodes",
            format!("{episodes:?}"),
            format!("must be a non-empty range within 0..{}", data.episodes()),
        ));
    }
    let reference_path = root.join("pusht/replay_reference.csv");
    let reference = reference_rows(&reference_path)?;
    let start = Instant::now();
    let (mut replays, mut actions_run) = (Vec::new(), 0usize);
    for demo in demonstrations(&data, episodes) {
        actions_run += demo.actions.len();
        replays.push((demo.episode, replay(demo.init, &demo.actions, &demo.recorded, &[])));
    }
    let seconds = start.elapsed().as_secs_f64();
    let lookup = |e: usize| reference.iter().find(|r| r.episode == e);
    let success = |r: f64| r >= SUCCESS_REWARD;
    let faithful = replays.iter().filter(|(_, r)| r.max_block_error <= FAITHFUL_PX).count();
    let (mut agree, mut ours, mut theirs, mut disagreements) = (0, 0, 0, Vec::new());
    for (e, r) in &replays {
        let reference = lookup(*e).ok_or_else(|| EvalError::Format {
            path: reference_path.clone(),
            message: format!("no row for episode {e}"),
        })?;
        ours += usize::from(success(r.max_reward));
        theirs += usize::from(success(reference.max_reward));
        if success(r.max_reward) == success(reference.max_reward) {
            agree += 1;
        } else {
            disagreements.push(Disagreement {
                episode: *e,
                max_reward: r.max_reward,
                reference_max_reward: reference.max_reward,
            });
        }
    }
    let mut errors: Vec<f64> = replays.iter().map(|(_, r)| r.max_block_error).collect();
    errors.sort_by(f64::total_cmp);
    let golden_path: PathBuf = root.join("pusht/golden/replay_ep0-9.jsonl");
    let golden = if golden_path.exists() {
        let trajectories = read_trajectories(&golden_path)?;
        let forced: Vec<f64> =
            trajectories.iter().filter_map(teacher_forced_errors).flatten().collect();
        let open: Vec<EpisodeReplay> = trajectories
            .iter()
            .map(|t| replay(t.init_state, &t.actions, &t.states, &t.disturbances))
            .collect();
        Some(GoldenTotals {
            file: golden_path.display().to_string(),
            episodes: trajectories.len(),
            teacher_forced_block_error_px: StepErrors {
                steps: forced.len(),
                mean: forced.iter().sum::<f64>() / forced.len().max(1) as f64,
                max: forced.iter().copied().fold(0.0, f64::max),
            },
            open_loop_block_error_px_max: open
                .iter()
                .map(|r| r.max_block_error)
                .fold(0.0, f64::max),
        })
    } else {
        None
    };
    let rows = verbose.then(|| {
        replays
            .iter()
            .map(|(e, r)| ReplayRow {
                episode: *e,
                replay: r.clone(),
                reference_max_reward: lookup(*e).map(|x| x.max_reward),
                reference_block_error_px: lookup(*e).map(|x| x.block_error),
            })
            .collect()
    });
    Ok(ReplayReport {
        data_root: root.display().to_string(),
        episodes: replays.len(),
        init: "each episode's recorded first state (float32), the T placed at its recorded origin",
        open_loop_block_error_px: DriftTotals {
            episodes_within: Within { threshold_px: FAITHFUL_PX, count: faithful },
            median_of_episode_max: errors[errors.len() / 2],
            max: errors[errors.len() - 1],
        },
        success: SuccessAgreement {
            rule: "max reward ≥ 0.95",
            ours,
            reference: theirs,
            agreement: agree,
            disagreements,
        },
        seconds,
        actions_per_second: actions_run as f64 / seconds,
        golden,
        rows,
    })
}
