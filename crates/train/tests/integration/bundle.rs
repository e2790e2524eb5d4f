//! Every checkpoint is a self-contained policy bundle: `Deployed` plans from it what `Policy`
//! samples with the data at hand, bit for bit; the manifest refuses a changed file or another
//! format by name; an opened bundle plans after its files are gone; a checkpoint without its
//! manifest is never read, a bundle reads nothing outside itself, and a resume neither takes a
//! cut log nor deletes an intact version.

use std::path::{Path, PathBuf};

use msfm_train::{
    Deployed, ExperimentConfig, MANIFEST_FILE, Manifest, Policy, Quiet, Which, checkpoint_dir,
    export_bundle, train,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use msfm_testkit::device;

fn config(name: &str, overrides: &[&str]) -> ExperimentConfig {
    ExperimentConfig::load(&msfm_testkit::config(name), &msfm_testkit::owned(overrides)).unwrap()
}

fn error_of(result: Result<Deployed, msfm_train::TrainError>) -> String {
    result.err().expect("the bundle is refused").to_string()
}

#[test]
fn a_checkpoint_plans_alone_what_the_policy_samples_with_its_data() {
    let (dir, run) = msfm_testkit::scratch_run();
    let config = config("ellipse_msfm.toml", &msfm_testkit::ELLIPSE_TINY);
    let device = device();
    train(&config, &run, &device, false, None, &mut Quiet).unwrap();

    let policy = Policy::load(&run, Which::Best, &device).unwrap();
    let solver = policy.deployed.default_solver().unwrap();
    let samples = policy.sample(40, 5, &solver, 0, None).unwrap();
    let exported = dir.path().join("bundle");
    let summary = export_bundle(&checkpoint_dir(&run, Which::Best), &exported).unwrap();
    assert!(
        summary.files.contains_key("atlas.bin") && !summary.files.contains_key("optimizer.bpk")
    );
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
    let mut manifest: Manifest =
        serde_json::from_str(&std::fs::read_to_string(other.join(MANIFEST_FILE)).unwrap()).unwrap();
    manifest.format = "msfm-policy/99".into();
    std::fs::write(other.join(MANIFEST_FILE), serde_json::to_string(&manifest).unwrap()).unwrap();
    let err = error_of(Deployed::open(&other, &device));
    assert!(err.contains("manifest.json") && err.contains("msfm-policy/99"), "{err}");
    assert!(export_bundle(&exported, &other).unwrap_err().to_string().contains("already exists"));
}

/// A short ellipse run with a checkpoint every 10 steps, trained to its end.
fn short_run(run: &Path) -> ExperimentConfig {
    let config =
        config("ellipse_fm.toml", &["train.steps=20", "train.val_every=10", "train.val_size=64"]);
    train(&config, run, &device(), false, None, &mut Quiet).unwrap();
    config
}

fn resume_error(config: &ExperimentConfig, run: &Path) -> String {
    train(config, run, &device(), true, None, &mut Quiet)
        .map(|_| ())
        .expect_err("the resume is refused")
        .to_string()
}

fn flip_last_byte(path: &Path) {
    let mut bytes = std::fs::read(path).unwrap();
    *bytes.last_mut().unwrap() ^= 1;
    std::fs::write(path, bytes).unwrap();
}

#[test]
fn a_checkpoint_without_its_manifest_or_with_a_false_step_is_never_read() {
    let dir = tempfile::tempdir().unwrap();
    let device = device();
    // No manifest behind `last`: a flipped optimizer would otherwise resume unnoticed.
    let run = dir.path().join("no-last-manifest");
    let config = short_run(&run);
    std::fs::remove_file(checkpoint_dir(&run, Which::Last).join(MANIFEST_FILE)).unwrap();
    flip_last_byte(&checkpoint_dir(&run, Which::Last).join("optimizer.bpk"));
    let err = resume_error(&config, &run);
    assert!(err.contains("manifest.json") && err.contains("no manifest"), "{err}");
    // No manifest behind `best`, its weights flipped: the resume writes none for them, and
    // sampling refuses them.
    let run = dir.path().join("no-best-manifest");
    let config = short_run(&run);
    let best = checkpoint_dir(&run, Which::Best);
    std::fs::remove_file(best.join(MANIFEST_FILE)).unwrap();
    flip_last_byte(&best.join("model.bpk"));
    assert!(resume_error(&config, &run).contains("no manifest"));
    assert!(!best.join(MANIFEST_FILE).exists());
    assert!(
        Policy::load(&run, Which::Best, &device).err().unwrap().to_string().contains("no manifest")
    );
    // A step no digest covers is checked against the state.json that one does.
    let run = dir.path().join("false-step");
    short_run(&run);
    let path = checkpoint_dir(&run, Which::Best).join(MANIFEST_FILE);
    let mut manifest: Manifest =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    manifest.step = 999;
    std::fs::write(&path, serde_json::to_string(&manifest).unwrap()).unwrap();
    let err = error_of(Deployed::open(&checkpoint_dir(&run, Which::Best), &device));
    assert!(err.contains("manifest.json") && err.contains("step = 999"), "{err}");
}

#[test]
fn a_resume_refuses_a_cut_log_and_never_deletes_an_intact_version() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let config = config(
        "ellipse_fm.toml",
        &["train.steps=40", "train.val_every=10", "train.val_size=64", "train.log_every=5"],
    );
    let device = device();
    train(&config, &run, &device, false, Some(30), &mut Quiet).unwrap();
    let log = run.join("metrics.jsonl");
    let whole = std::fs::read_to_string(&log).unwrap();
    let cut: String = whole.lines().take(5).map(|l| format!("{l}\n")).collect();
    std::fs::write(&log, &cut).unwrap();
    let err = resume_error(&config, &run);
    assert!(err.contains("metrics.jsonl") && err.contains("truncated or edited"), "{err}");
    std::fs::remove_file(&log).unwrap();
    assert!(resume_error(&config, &run).contains("metrics.jsonl"));
    std::fs::write(&log, &whole).unwrap();

    // The version behind `last` loses its state: the one before is intact, and both stay.
    let versions = || {
        let mut names: Vec<String> = std::fs::read_dir(run.join("checkpoints"))
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with("last."))
            .collect();
        names.sort();
        names
    };
    assert_eq!(versions(), ["last.00000020", "last.00000030"]);
    std::fs::remove_file(checkpoint_dir(&run, Which::Last).join("state.json")).unwrap();
    for resume in [true, false] {
        let err = train(&config, &run, &device, resume, None, &mut Quiet)
            .map(|_| ())
            .expect_err("refused")
            .to_string();
        assert!(
            err.contains("intact: last.00000020") && err.contains("nothing was deleted"),
            "{err}"
        );
        assert_eq!(versions(), ["last.00000020", "last.00000030"]);
    }
    // So does a link to a version that is gone; the advice then works.
    std::fs::remove_dir_all(run.join("checkpoints/last.00000030")).unwrap();
    assert!(resume_error(&config, &run).contains("intact: last.00000020"));
    std::os::unix::fs::symlink("last.00000020", run.join("checkpoints/.relink")).unwrap();
    std::fs::rename(run.join("checkpoints/.relink"), checkpoint_dir(&run, Which::Last)).unwrap();
    let outcome = train(&config, &run, &device, true, None, &mut Quiet).unwrap();
    assert_eq!(outcome.steps, 40);
}

/// A short run's `best` checkpoint exported as `dir/bundle`.
fn short_run_bundle(dir: &Path) -> PathBuf {
    let run = dir.join("run");
    short_run(&run);
    let exported = dir.join("bundle");
    export_bundle(&checkpoint_dir(&run, Which::Best), &exported).unwrap();
    exported
}

#[test]
fn a_bundle_is_a_closed_box() {
    let dir = tempfile::tempdir().unwrap();
    let exported = short_run_bundle(dir.path());
    let device = device();
    let outside = dir.path().join("outside");
    std::fs::create_dir_all(&outside).unwrap();
    std::fs::copy(exported.join("model.bpk"), outside.join("model.bpk")).unwrap();
    let case = |name: &str, change: &dyn Fn(&Path, &mut Manifest)| {
        let copy = dir.path().join(name);
        export_bundle(&exported, &copy).unwrap();
        let mut manifest: Manifest =
            serde_json::from_str(&std::fs::read_to_string(copy.join(MANIFEST_FILE)).unwrap())
                .unwrap();
        change(&copy, &mut manifest);
        std::fs::write(copy.join(MANIFEST_FILE), serde_json::to_string(&manifest).unwrap())
            .unwrap();
        error_of(Deployed::open(&copy, &device))
    };
    let renamed = |to: &'static str| {
        move |_: &Path, m: &mut Manifest| {
            let digest = m.files.remove(&m.weights).unwrap();
            m.files.insert(to.into(), digest);
            m.weights = to.into();
        }
    };
    for (i, to) in
        ["../outside/model.bpk", "/etc/passwd", "./model.bpk", ""].into_iter().enumerate()
    {
        let err = case(&format!("names-{i}"), &renamed(to));
        assert!(err.contains("plain file names") && !err.contains("SHA-256"), "{to}: {err}");
    }
    let err = case("linked", &|copy, _| {
        std::fs::remove_file(copy.join("model.bpk")).unwrap();
        std::os::unix::fs::symlink(outside.join("model.bpk"), copy.join("model.bpk")).unwrap();
    });
    assert!(err.contains("model.bpk") && err.contains("a link"), "{err}");
    let err = case("extra", &|copy, _| std::fs::write(copy.join("notes.txt"), "hello").unwrap());
    assert!(err.contains("notes.txt") && err.contains("not listed"), "{err}");
}

#[test]
fn neither_a_resume_nor_a_sample_reads_data_that_changed_since_training() {
    let dir = tempfile::tempdir().unwrap();
    let fixture = msfm_testkit::shared_data().join("robomimic/square_ph_sim_fixture.hdf5");
    let data = dir.path().join("square.hdf5");
    std::fs::copy(&fixture, &data).unwrap();
    let path = format!("data.path={:?}", data.display().to_string());
    let config = config(
        "square_msfm.toml",
        &[
            &path,
            "train.steps=4",
            "train.val_every=2",
            "train.val_size=16",
            "train.batch_size=16",
            "train.score_examples=4",
        ]
        .into_iter()
        .chain(["train.score_draws=1", "sample.count=4", "train.warmup_steps=0"])
        .collect::<Vec<_>>(),
    );
    let run = dir.path().join("run");
    let device = device();
    train(&config, &run, &device, false, Some(2), &mut Quiet).unwrap();
    assert!(Policy::load(&run, Which::Best, &device).is_ok());
    // One byte more: HDF5 still reads it, and nothing else would notice.
    let mut bytes = std::fs::read(&data).unwrap();
    bytes.push(0);
    std::fs::write(&data, bytes).unwrap();
    let sampled = Policy::load(&run, Which::Best, &device)
        .err()
        .expect("changed data is refused")
        .to_string();
    let resumed = resume_error(&config, &run);
    for err in [sampled, resumed] {
        assert!(
            err.contains("square.hdf5") && err.contains("changed since the run trained on it"),
            "{err}"
        );
    }
}

/// Seeded damage to an exported bundle's manifest and files (names with paths, links and odd
/// characters, false steps and epochs, lost entries, flipped and cut bytes, extra files): every
/// damaged copy is refused with an error, none panics, and the untouched one opens.
#[test]
fn damaged_bundles_are_refused_without_a_panic() {
    use rand::{RngExt, SeedableRng};
    let dir = tempfile::tempdir().unwrap();
    let exported = short_run_bundle(dir.path());
    let device = device();
    assert!(Deployed::open(&exported, &device).is_ok());
    let mut rng = ChaCha8Rng::seed_from_u64(38);
    let names = [
        "../model.bpk",
        "/dev/zero",
        "a/b",
        "..",
        ".",
        "",
        "model.bpk\0",
        "x".repeat(300).leak(),
        "ünïcode.bpk",
        "manifest.json",
    ];
    for case in 0..120 {
        let copy = dir.path().join(format!("case{case}"));
        export_bundle(&exported, &copy).unwrap();
        let path = copy.join(MANIFEST_FILE);
        let mut manifest: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        let files: Vec<String> = manifest["files"].as_object().unwrap().keys().cloned().collect();
        let file = files[rng.random_range(0..files.len())].clone();
        match rng.random_range(0..8) {
            0 => {
                let digest = manifest["files"].as_object_mut().unwrap().remove(&file).unwrap();
                manifest["files"][names[rng.random_range(0..names.len())]] = digest;
            }
            1 => {
                manifest["step"] =
                    serde_json::json!(rng.random_range(0..u32::MAX) as u64 * 4_000_000_001)
            }
            2 => {
                manifest["epoch"] = serde_json::json!(
                    [serde_json::json!(-1), serde_json::json!(1e300), serde_json::json!("x")]
                        [rng.random_range(0..3)]
                )
            }
            3 => {
                manifest["files"].as_object_mut().unwrap().remove(&file);
            }
            4 => {
                manifest["files"][&file]["bytes"] =
                    serde_json::json!(rng.random_range(0..1u64 << 40))
            }
            5 => {
                let target = copy.join(&file);
                let mut bytes = std::fs::read(&target).unwrap();
                let at = rng.random_range(0..bytes.len());
                if rng.random_bool(0.5) {
                    bytes[at] ^= 1 << rng.random_range(0..8)
                } else {
                    bytes.truncate(at)
                }
                std::fs::write(&target, bytes).unwrap();
            }
            6 => {
                std::fs::remove_file(copy.join(&file)).unwrap();
                std::os::unix::fs::symlink(exported.join(&file), copy.join(&file)).unwrap();
            }
            _ => std::fs::write(copy.join(format!("extra{case}")), b"?").unwrap(),
        }
        let text = serde_json::to_string(&manifest).unwrap();
        let text =
            if rng.random_bool(0.1) { &text[..rng.random_range(0..text.len())] } else { &text[..] };
        std::fs::write(&path, text).unwrap();
        let result = std::panic::catch_unwind(|| Deployed::open(&copy, &device).map(|_| ()));
        assert!(
            matches!(result, Ok(Err(_))),
            "case {case}: {file} was damaged and the bundle opened (or panicked)"
        );
    }
}
