//! The loader against both square_ph fixtures and their `.expected.json` sidecars.

use std::path::{Path, PathBuf};

use msfm_data::robomimic::{
    RobomimicFile, absolute_goals, anchor_at, decode_token, hand_to_site, square_obs_keys, tokens,
};
use msfm_geometry::so3::{from_row_major, geodesic_angle, quaternion_xyzw_to_matrix, to_row_major};
use serde_json::Value;

fn fixture(name: &str) -> PathBuf {
    msfm_testkit::shared_data().join("robomimic").join(name)
}

fn expected(name: &str) -> Value {
    serde_json::from_str(
        &std::fs::read_to_string(fixture(&format!("{name}.expected.json"))).unwrap(),
    )
    .unwrap()
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()
}

/// Counts, masks, the first observation, and every goal to ≤ 1e-9 m and ≤ 1e-6 rad.
fn check(name: &str) -> (f64, f64) {
    let file = RobomimicFile::open(&fixture(&format!("{name}.hdf5")), &square_obs_keys()).unwrap();
    let want = expected(name);
    assert_eq!(file.total as u64, want["total"].as_u64().unwrap());
    assert_eq!(file.obs_dim, 59);
    assert_eq!(file.env_args["env_kwargs"]["controller_configs"]["type"], "OSC_POSE");
    if let Some(keys) = want["obs_keys_h5_order"].as_array() {
        let ours: Vec<String> = square_obs_keys().into_iter().map(|(k, _)| k).collect();
        assert_eq!(keys.iter().map(|k| k.as_str().unwrap()).collect::<Vec<_>>(), ours);
    }
    let lengths = want["lengths"].as_object().unwrap();
    assert_eq!(file.demos.len(), lengths.len());
    // Numeric order: demo_2 before demo_10.
    let numbers: Vec<u64> = file.demos.iter().map(|d| d.name[5..].parse().unwrap()).collect();
    assert!(numbers.windows(2).all(|w| w[0] < w[1]), "{numbers:?}");
    for split in ["train", "valid"] {
        let names: Vec<&str> =
            want["masks"][split].as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
        assert_eq!(file.masks[split], names);
        let horizons: usize = file.masked(split).unwrap().iter().map(|d| d.len()).sum();
        let key = if split == "train" { "train_horizons" } else { "valid_horizons" };
        assert_eq!(
            horizons as u64,
            want[key].as_u64().unwrap(),
            "{split}: one horizon per timestep"
        );
    }
    let (mut position_error, mut angle_error) = (0.0f64, 0.0f64);
    for demo in &file.demos {
        let w = &want["demos"][&demo.name];
        assert_eq!(demo.len() as u64, lengths[&demo.name].as_u64().unwrap());
        assert_eq!(demo.observations[..59], floats(&w["obs59_t0_h5_order"])[..]);
        if !w["R_site_t0_rowmajor"].is_null() {
            let (_, r_site) = demo.site_pose(0);
            assert!(
                geodesic_angle(&r_site, &from_row_major(&floats(&w["R_site_t0_rowmajor"]))) < 1e-6
            );
        }
        let goals = absolute_goals(demo);
        for (t, goal) in goals.iter().enumerate() {
            let p = floats(&w["goal_pos"][t]);
            position_error = position_error
                .max((0..3).map(|i| (goal.position[i] - p[i]).abs()).fold(0.0, f64::max));
            let r = from_row_major(&floats(&w["goal_rot_rowmajor"][t]));
            angle_error = angle_error.max(geodesic_angle(&goal.rotation, &r));
            assert_eq!(goal.gripper, w["gripper"][t].as_f64().unwrap());
        }
    }
    assert!(position_error <= 1e-9, "{name}: position error {position_error} m");
    assert!(angle_error <= 1e-6, "{name}: orientation error {angle_error} rad");
    eprintln!("{name}: max goal error {position_error:e} m, {angle_error:e} rad");
    (position_error, angle_error)
}

#[test]
fn synthetic_fixture_goals_match() {
    check("square_ph_fixture");
}

#[test]
fn robosuite_fixture_goals_match() {
    check("square_ph_sim_fixture");
}

#[test]
fn tokens_pad_with_a_mask_and_decode_back_to_the_goals() {
    let file =
        RobomimicFile::open(&fixture("square_ph_sim_fixture.hdf5"), &square_obs_keys()).unwrap();
    let demo = &file.demos[0];
    let goals = absolute_goals(demo);
    let k = demo.len() - 10;
    let anchor = anchor_at(demo, k);
    // The anchor is the grip site: the hand quaternion corrected by C = Rz(−90°).
    let q: [f64; 4] = demo.eef_quat[4 * k..4 * k + 4].try_into().unwrap();
    assert!(
        geodesic_angle(&anchor.rotation, &(quaternion_xyzw_to_matrix(&q) * hand_to_site())) < 1e-15
    );
    let sigma_p = 0.106773;
    let (values, mask) = tokens(&goals, &anchor, k, 64, sigma_p);
    assert_eq!(values.len(), 64 * 13);
    assert_eq!(mask.iter().filter(|m| **m).count(), 10);
    assert!(mask[..10].iter().all(|m| *m) && mask[10..].iter().all(|m| !*m));
    // Padding repeats the last goal.
    assert_eq!(values[10 * 13..11 * 13], values[63 * 13..64 * 13]);
    for j in 0..10 {
        let goal = decode_token(&values[j * 13..(j + 1) * 13], &anchor, sigma_p).unwrap();
        assert!((goal.position - goals[k + j].position).norm() < 1e-12);
        assert!(geodesic_angle(&goal.rotation, &goals[k + j].rotation) < 1e-9);
        assert_eq!(to_row_major(&goal.rotation).len(), 9);
    }
}

#[test]
fn missing_and_unknown_keys_name_the_demo_and_key() {
    let path = fixture("square_ph_fixture.hdf5");
    let mut keys = square_obs_keys();
    keys.push(("robot0_joint_acc".into(), 7));
    let err = RobomimicFile::open(&path, &keys).unwrap_err().to_string();
    assert!(
        err.contains("data/demo_0/obs/robot0_joint_acc") && err.contains("unknown observation key"),
        "{err}"
    );
    let mut keys = square_obs_keys();
    keys[1].1 = 4;
    let err = RobomimicFile::open(&path, &keys).unwrap_err().to_string();
    assert!(err.contains("data/demo_0/obs/robot0_eef_pos") && err.contains("shape"), "{err}");
    let err =
        RobomimicFile::open(Path::new("/nonexistent/square.hdf5"), &keys).unwrap_err().to_string();
    assert!(err.contains("/nonexistent/square.hdf5"), "{err}");
}

#[test]
fn one_sample_per_timestep_with_stacked_conditions_and_a_training_sigma() {
    let file =
        RobomimicFile::open(&fixture("square_ph_sim_fixture.hdf5"), &square_obs_keys()).unwrap();
    let want = expected("square_ph_sim_fixture");
    let train = file.masked("train").unwrap();
    let sigma_p = msfm_data::robomimic::sigma_p_rule(&train, 64);
    assert!(sigma_p > 0.005 && sigma_p < 0.5, "σ_p = {sigma_p} m");
    let samples = msfm_data::robomimic::token_samples(&train, 64, sigma_p);
    assert_eq!(samples.set.len() as u64, want["train_horizons"].as_u64().unwrap());
    assert_eq!((samples.set.dim, samples.set.cond_dim), (64 * 13, 118));
    // The first step's condition repeats its observation; later ones stack the previous one.
    let first = samples.set.condition(0);
    assert_eq!(first[..59], first[59..]);
    assert_eq!(samples.set.condition(1)[..59], train[0].observations[..59]);
    assert_eq!(samples.set.condition(1)[59..], train[0].observations[59..118]);
    // Translation tokens have unit mean square over valid tokens, by the rule's definition.
    let (mut sum, mut count) = (0.0, 0);
    for (row, token_mask) in samples.set.mask.chunks(64).enumerate() {
        for (j, valid) in token_mask.iter().enumerate() {
            if *valid {
                let t = &samples.set.target(row)[j * 13..j * 13 + 3];
                sum += t.iter().map(|v| v * v).sum::<f64>();
                count += 3;
            }
        }
    }
    assert!((sum / count as f64 - 1.0).abs() < 1e-9);
}

#[test]
fn a_non_finite_observation_names_the_demo_key_and_position() {
    let dir = tempfile::tempdir().unwrap();
    let copy = dir.path().join("square.hdf5");
    std::fs::copy(fixture("square_ph_sim_fixture.hdf5"), &copy).unwrap();
    // The fixture's datasets are contiguous little-endian f64 (as robomimic writes them): find
    // the dataset's bytes, which occur once in the file, and put a NaN at row 3, column 4.
    let file = hdf5_pure::File::open(fixture("square_ph_sim_fixture.hdf5")).unwrap();
    let values = file.dataset("data/demo_2/obs/robot0_joint_vel").unwrap().read_f64().unwrap();
    let needle: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    let mut bytes = std::fs::read(&copy).unwrap();
    let at: Vec<usize> = bytes
        .windows(needle.len())
        .enumerate()
        .filter(|(_, w)| *w == needle)
        .map(|(i, _)| i)
        .collect();
    assert_eq!(at.len(), 1, "the dataset's bytes must be unique in the file");
    let element = at[0] + (3 * 7 + 4) * 8;
    bytes[element..element + 8].copy_from_slice(&f64::NAN.to_le_bytes());
    std::fs::write(&copy, bytes).unwrap();
    let err = RobomimicFile::open(&copy, &square_obs_keys()).unwrap_err().to_string();
    assert!(
        err.contains("square.hdf5") && err.contains("data/demo_2/obs/robot0_joint_vel"),
        "{err}"
    );
    assert!(err.contains("non-finite value at row 3, column 4"), "{err}");
}
