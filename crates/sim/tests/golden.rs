//! Against the reference simulator's own trajectories (gym-pusht 0.1.8 on pymunk 6.11.1) for
//! dataset episodes 0–9, which carry velocities: open-loop and teacher-forced.

use std::path::PathBuf;

use msfm_sim::{read_trajectories, replay, teacher_forced_errors};

fn golden() -> PathBuf {
    msfm_testkit::shared_data().join("pusht/golden/replay_ep0-9.jsonl")
}

#[test]
fn open_loop_replay_follows_the_reference_to_a_micropixel() {
    let episodes = read_trajectories(&golden()).unwrap();
    assert_eq!(episodes.len(), 10);
    for episode in &episodes {
        let out =
            replay(episode.init_state, &episode.actions, &episode.states, &episode.disturbances);
        eprintln!(
            "{}: max block error {:e} px, angle {:e} rad",
            episode.id, out.max_block_error, out.max_angle_error
        );
        assert!(
            out.max_block_error < 1e-5 && out.max_angle_error < 1e-7,
            "{}: {out:?}",
            episode.id
        );
    }
}

#[test]
fn teacher_forced_steps_match_the_reference() {
    let errors: Vec<f64> = read_trajectories(&golden())
        .unwrap()
        .iter()
        .flat_map(|e| teacher_forced_errors(e).unwrap())
        .collect();
    let mean = errors.iter().sum::<f64>() / errors.len() as f64;
    let max = errors.iter().copied().fold(0.0, f64::max);
    eprintln!(
        "teacher-forced one-step block error over {} steps: mean {mean:e} px, max {max:e} px",
        errors.len()
    );
    assert!(mean <= 1e-5 && max < 1e-6, "mean {mean} px, max {max} px");
}

#[test]
fn a_malformed_line_is_named() {
    let dir = std::env::temp_dir().join(format!("msfm-sim-traj-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("bad.jsonl");
    std::fs::write(&path, "# comment\n{\"id\": \"x\", \"init_state\": [1, 2, 3, 4, 5], \"actions\": [[1, 2]], \"states\": []}\n").unwrap();
    let err = read_trajectories(&path).unwrap_err().to_string();
    assert!(err.contains("bad.jsonl line 2") && err.contains("0 states for 1 actions"), "{err}");
    std::fs::remove_dir_all(dir).unwrap();
}
