//! The Square task plans from raw observations: decoding against the grip-site pose read from
//! each condition's current observation gives the same commands as decoding against the
//! dataset's own anchors.

use msfm_train::{Deployment, Experiment, ExperimentConfig, Split};

/// The task's deployment, as a checkpoint would build it: from the resolved config and the
/// training normalisation, with no data.
fn deployment(experiment: &Experiment) -> Result<Box<dyn Deployment>, msfm_train::TrainError> {
    let mut config = experiment.config.clone();
    config.data = experiment.task.resolved(&config.data);
    config.data.section().deployment(&config, experiment.task.normalization())
}

/// The sim fixture under the shared data root beside the checkout (tests run in the crate's
/// directory, so the default root would not find it).
fn fixture() -> Vec<String> {
    let root = msfm_testkit::shared_data();
    vec![
        format!("data.root={:?}", root.display().to_string()),
        "data.path=\"robomimic/square_ph_sim_fixture.hdf5\"".into(),
    ]
}

#[test]
fn observed_anchors_decode_like_the_dataset_anchors() {
    let path = msfm_testkit::config("square_msfm.toml");
    let config = ExperimentConfig::load(&path, &fixture()).unwrap();
    let experiment = Experiment::build(&config, None).unwrap();
    let task = &experiment.task;
    let rows = task.split(Split::Val).unwrap().expect("square has a validation split");
    let count = 12;
    let plans = rows.normalized.targets[..count * rows.normalized.dim].to_vec();
    let conditions = &rows.raw.conditions[..count * rows.raw.cond_dim];
    let by_dataset = task.decode(&plans, Split::Val).unwrap();
    let deployed = deployment(&experiment).unwrap();
    let by_observation = deployed.decode_observed(&plans, conditions).unwrap();
    assert_eq!(by_dataset.len(), count);
    assert_eq!(by_observation.len(), count);
    for (a, b) in by_dataset.iter().zip(&by_observation) {
        assert_eq!(a.len(), 4 * 7, "four commands of [p, axis-angle, g]");
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() < 1e-12, "{a:?}\n{b:?}");
        }
    }
    // The network sees the training normalisation of the same conditions.
    let normalized = deployed.normalize_conditions(conditions);
    assert_eq!(normalized, rows.normalized.conditions[..count * rows.normalized.cond_dim]);

    // Without the end-effector keys there is no anchor to decode against.
    let keys = "data.obs_keys=[[\"object\", 14], [\"robot0_joint_pos\", 7]]";
    let config = ExperimentConfig::load(&path, &[fixture(), vec![keys.into()]].concat()).unwrap();
    let experiment = Experiment::build(&config, None).unwrap();
    let err = deployment(&experiment).err().expect("no anchor to decode against").to_string();
    assert!(err.contains("robot0_eef_pos"), "{err}");
}
