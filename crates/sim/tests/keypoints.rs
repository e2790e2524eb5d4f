//! The 9 keypoints computed from each recorded state against the dataset's own keypoint array.

use msfm_sim::PushT;

#[test]
fn keypoints_agree_with_the_dataset() {
    let root = msfm_testkit::shared_data();
    let zarr = msfm_data::pusht::replay_path(&root);
    let data = msfm_data::pusht::open(&zarr).unwrap();
    let recorded = msfm_data::pusht::read_keypoints(&zarr).unwrap();
    let steps = data.states.len() / 5;
    assert_eq!(recorded.len(), steps * 18);
    let mut errors: Vec<f64> = (0..steps)
        .map(|t| {
            let state: [f64; 5] = std::array::from_fn(|k| f64::from(data.states[5 * t + k]));
            let ours = PushT::new(state).keypoints();
            ours.iter()
                .enumerate()
                .map(|(k, p)| {
                    ((p[0] - f64::from(recorded[18 * t + 2 * k])).powi(2)
                        + (p[1] - f64::from(recorded[18 * t + 2 * k + 1])).powi(2))
                    .sqrt()
                })
                .fold(0.0, f64::max)
        })
        .collect();
    errors.sort_by(f64::total_cmp);
    let p99 = errors[steps * 99 / 100];
    eprintln!(
        "keypoint error over {steps} states: median {:e} px, p99 {p99:e} px, max {:e} px",
        errors[steps / 2],
        errors[steps - 1]
    );
    // The local coordinates carry 4 decimals; the dataset's keypoints were computed from the
    // simulator, not from the float32 state, and lag it in about 1 % of steps (shared
    // docs/pusht_env.md §8), so the tail is the data's, measured at the farthest keypoint.
    assert!(
        errors[steps / 2] < 1e-3 && p99 < 0.05,
        "median {} px, p99 {p99} px",
        errors[steps / 2]
    );
}
