//! Every checkpoint is a self-contained policy bundle: `Deployed` plans from it what `Policy`
//! samples with the data at hand, bit for bit; the manifest refuses a changed file or another
//! format by name; an opened bundle plans after its files are gone; a checkpoint written before
//! bundles becomes one when its run is resumed.

use std::path::Path;

use burn::tensor::Device;
use msfm_train::{Deployed, ExperimentConfig, MANIFEST_FILE, Manifest, Policy, Quiet, Which, checkpoint_dir, export_bundle, train};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

#[allow(deprecated)]
fn device() -> Device {
    if std::env::var("MSFM_DEVICE").as_deref() == Ok("ndarray") { Device::ndarray() } else { Device::flex() }
}

fn config(name: &str, overrides: &[&str]) -> ExperimentConfig {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs").join(name);
    ExperimentConfig::load(&path, &overrides.iter().map(|s| s.to_string()).collect::<Vec<_>>()).unwrap()
}

fn error_of(result: Result<Deployed, msfm_train::TrainError>) -> String {
    result.err().expect("the bundle is refused").to_string()
}

#[test]
fn a_checkpoint_plans_alone_what_the_policy_samples_with_its_data() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let config = config("ellipse_msfm.toml", &["train.steps=30", "train.val_every=10", "train.val_size=64"]);
    let device = device();
    train(&config, &run, &device, false, None, &mut Quiet).unwrap();

    let policy = Policy::load(&run, Which::Best, &device).unwrap();
    let solver = policy.deployed.default_solver().unwrap();
    let samples = policy.sample(40, 5, &solver, 0, None).unwrap();
    let exported = dir.path().join("bundle");
    let summary = export_bundle(&checkpoint_dir(&run, Which::Best), &exported).unwrap();
    assert!(summary.files.contains_key("atlas.bin") && !summary.files.contains_key("optimizer.bpk"));
    std::fs::remove_dir_all(&run).unwrap();

    let deployed = Deployed::open(&exported, &device).unwrap();
    assert_eq!(deployed.manifest.fingerprint(), summary.fingerprint);
    let x0 = deployed.prior.sample(&mut ChaCha8Rng::seed_from_u64(5), 40);
    let (decoded, off) = deployed.plan(&[], x0, &solver).unwrap();
    assert_eq!(decoded, samples.points);
    assert_eq!(off, samples.off_proxy);
    // The network is spelled out, not named by a preset.
    let text = std::fs::read_to_string(exported.join("config.toml")).unwrap();
    assert!(text.contains("hidden"), "{text}");

    // A changed byte, a missing file, another format: refused, naming the file.
    let copy = |name: &str| {
        let to = dir.path().join(name);
        export_bundle(&exported, &to).unwrap();
        to
    };
    // The weights are read whole when the bundle opens: one swapped away afterwards (a
    // training run replacing `last` under a reader) still plans.
    let vanishing = copy("vanishing");
    let opened = Deployed::open(&vanishing, &device).unwrap();
    std::fs::remove_dir_all(&vanishing).unwrap();
    let x0 = opened.prior.sample(&mut ChaCha8Rng::seed_from_u64(5), 40);
    assert_eq!(opened.plan(&[], x0, &solver).unwrap().0, samples.points);

    let tampered = copy("tampered");
    let mut bytes = std::fs::read(tampered.join("atlas.bin")).unwrap();
    *bytes.last_mut().unwrap() ^= 1;
    std::fs::write(tampered.join("atlas.bin"), bytes).unwrap();
    let err = error_of(Deployed::open(&tampered, &device));
    assert!(err.contains("atlas.bin") && err.contains("fingerprint"), "{err}");
    let missing = copy("missing");
    std::fs::remove_file(missing.join("state.json")).unwrap();
    assert!(error_of(Deployed::open(&missing, &device)).contains("state.json"));
    let other = copy("other");
    let mut manifest: Manifest = serde_json::from_str(&std::fs::read_to_string(other.join(MANIFEST_FILE)).unwrap()).unwrap();
    manifest.format = "msfm-policy/99".into();
    std::fs::write(other.join(MANIFEST_FILE), serde_json::to_string(&manifest).unwrap()).unwrap();
    let err = error_of(Deployed::open(&other, &device));
    assert!(err.contains("manifest.json") && err.contains("msfm-policy/99"), "{err}");
    assert!(export_bundle(&exported, &other).unwrap_err().to_string().contains("already exists"));
}

#[test]
fn resuming_a_run_turns_its_old_checkpoints_into_bundles() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let config = config("ellipse_fm.toml", &["train.steps=20", "train.val_every=10", "train.val_size=64"]);
    let device = device();
    train(&config, &run, &device, false, None, &mut Quiet).unwrap();
    let before = Deployed::open(&checkpoint_dir(&run, Which::Best), &device).unwrap().manifest;
    for which in [Which::Best, Which::Last] {
        std::fs::remove_file(checkpoint_dir(&run, which).join(MANIFEST_FILE)).unwrap();
    }
    assert!(error_of(Deployed::open(&checkpoint_dir(&run, Which::Best), &device)).contains("no manifest"));
    train(&config, &run, &device, true, None, &mut Quiet).unwrap();
    let after = Deployed::open(&checkpoint_dir(&run, Which::Best), &device).unwrap().manifest;
    assert_eq!(after, before);
    assert!(Deployed::open(&checkpoint_dir(&run, Which::Last), &device).is_ok());
}
