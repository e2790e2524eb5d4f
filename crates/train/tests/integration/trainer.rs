//! The `Trainer` driven one update at a time writes the same run as `train()` in one call, and
//! reports its train and validation records when the config says.

use std::path::{Path, PathBuf};

use msfm_train::{
    ATLAS_CACHE, ExperimentConfig, MANIFEST_FILE, Manifest, MetricsLog, Policy, Quiet, RecordSplit,
    STATE_FILE, Split, Trainer, TrainerState, Which, existing_dir, train,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use msfm_testkit::device;

fn config() -> ExperimentConfig {
    let path = msfm_testkit::config("ellipse_msfm.toml");
    let overrides =
        ["train.steps=30", "train.val_every=10", "train.log_every=5", "train.val_size=64"]
            .map(String::from);
    ExperimentConfig::load(&path, &overrides).unwrap()
}

fn metrics(run: &Path) -> Vec<msfm_train::MetricsRecord> {
    MetricsLog::read(&run.join("metrics.jsonl")).unwrap()
}

#[test]
fn stepping_the_trainer_equals_one_training_call() {
    let dir = tempfile::tempdir().unwrap();
    let (config, device) = (config(), device());
    let whole: PathBuf = dir.path().join("whole");
    let outcome = train(&config, &whole, &device, false, None, &mut Quiet).unwrap();
    assert!(outcome.finished);

    let stepped = dir.path().join("stepped");
    let mut trainer = Trainer::start(&config, &stepped, &device).unwrap();
    let mut reports = Vec::new();
    while !trainer.done() {
        reports.push(trainer.step().unwrap());
    }
    assert_eq!(reports.len(), 30);
    for report in &reports {
        assert_eq!(report.train.is_some(), report.step % 5 == 0, "step {}", report.step);
        assert_eq!(report.val.is_some(), report.step % 10 == 0, "step {}", report.step);
        let train = report
            .train
            .as_ref()
            .map(|r| (r.split, r.parallel.is_some(), r.normal.is_some(), r.loss.is_some()));
        assert!(train.is_none_or(|t| t == (RecordSplit::Train, true, true, false)));
    }
    assert_eq!(trainer.state().step, 30);
    assert_eq!(trainer.state().best_step, outcome.best_step);
    assert_eq!(metrics(&whole), metrics(&stepped));
    let written: Vec<_> =
        reports.iter().flat_map(|r| r.train.iter().chain(&r.val).cloned()).collect();
    assert_eq!(written, metrics(&stepped));

    // While a trainer owns the run no other may open it; then a fresh trainer refuses the
    // finished run, and resuming it finds nothing left to do.
    let locked = Trainer::resume(&config, &stepped, &device)
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
    assert!(locked.contains("another msfm train"), "{locked}");
    drop(trainer);
    assert!(Trainer::start(&config, &stepped, &device).is_err());
    assert!(Trainer::resume(&config, &stepped, &device).unwrap().done());
}

#[test]
fn a_run_paused_between_train_records_logs_what_an_unpaused_run_logs() {
    let dir = tempfile::tempdir().unwrap();
    let (config, device) = (config(), device());
    let whole = dir.path().join("whole");
    train(&config, &whole, &device, false, None, &mut Quiet).unwrap();

    // Paused three updates into the window of the record at step 15.
    let paused = dir.path().join("paused");
    let outcome =
        Trainer::start(&config, &paused, &device).unwrap().run(Some(13), &mut Quiet).unwrap();
    assert_eq!((outcome.steps, outcome.finished), (13, false));
    let text =
        std::fs::read_to_string(existing_dir(&paused, Which::Last).join(STATE_FILE)).unwrap();
    let state: TrainerState = serde_json::from_str(&text).unwrap();
    assert_eq!(state.window.map(|w| w.steps), Some(3), "{text}");
    assert!(metrics(&paused).iter().all(|r| r.step <= 10));

    let outcome =
        Trainer::resume(&config, &paused, &device).unwrap().run(None, &mut Quiet).unwrap();
    assert!(outcome.finished);
    assert_eq!(metrics(&paused), metrics(&whole));
    // The validation checkpoints in between held no window.
    let text =
        std::fs::read_to_string(existing_dir(&paused, Which::Last).join(STATE_FILE)).unwrap();
    assert!(serde_json::from_str::<TrainerState>(&text).unwrap().window.is_none(), "{text}");
}

/// A tiny Push-T MSFM run, with or without `train.track_score`.
fn pusht(track_score: bool) -> ExperimentConfig {
    let path = msfm_testkit::config("pusht_msfm.toml");
    let overrides = [
        "train.steps=24".into(),
        "train.val_every=4".into(),
        "train.val_size=128".into(),
        "train.score_examples=8".into(),
        "train.score_draws=2".into(),
        "sample.steps=4".into(),
        format!("train.track_score={track_score}"),
    ];
    ExperimentConfig::load(&path, &overrides).unwrap()
}

#[test]
fn a_batch_drawn_beside_the_update_is_the_batch_drawn_after_it() {
    // On two threads each batch (with its proxy search) is drawn while the optimizer updates
    // the weights; on one thread, after the update. The runs must not differ in any digit.
    let dir = tempfile::tempdir().unwrap();
    let device = device();
    let run = |threads: usize, name: &str| {
        let path = dir.path().join(name);
        if threads == 2 {
            std::fs::create_dir_all(&path).unwrap();
            std::fs::copy(dir.path().join("one").join(ATLAS_CACHE), path.join(ATLAS_CACHE))
                .unwrap();
        }
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| train(&pusht(false), &path, &device, false, None, &mut Quiet)).unwrap();
        metrics(&path)
    };
    let one = run(1, "one");
    assert_eq!(one.len(), 12);
    assert_eq!(one, run(2, "two"));
}

#[test]
fn a_plan_split_into_row_blocks_integrates_each_row_as_alone_and_ignores_the_thread_count() {
    // 53 rows: blocks of 25, 25 and 3 integrated side by side, each with its rows' conditions.
    let (_dir, run) = msfm_testkit::scratch_run();
    let device = device();
    train(&pusht(false), &run, &device, false, None, &mut Quiet).unwrap();
    let policy = Policy::load(&run, Which::Last, &device).unwrap();
    let (deployed, rows) = (&policy.deployed, policy.split_rows(Split::Test).unwrap().unwrap());
    let (count, n, c) = (53, rows.dim, rows.cond_dim);
    let solver = deployed.default_solver().unwrap();
    let x0 = deployed.prior.sample(&mut ChaCha8Rng::seed_from_u64(3), count);
    let plan = |x0: &[f64], conditions: &[f64]| {
        let mut states = Vec::new();
        let end = deployed
            .integrate(x0.to_vec(), Some(conditions.to_vec()), &solver, |_, _, x| {
                states.push(x.to_vec())
            })
            .unwrap();
        (end, states)
    };
    let conditions = &rows.conditions[..count * c];
    let (end, states) = plan(&x0, conditions);
    let one_thread = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    assert_eq!(
        one_thread.install(|| plan(&x0, conditions)),
        (end.clone(), states.clone()),
        "the same bits on one thread"
    );
    // Every state is observed whole, the last one being the plans' end.
    assert_eq!(states.len(), deployed.config.sample.steps + 1);
    assert!(states.iter().all(|x| x.len() == count * n));
    assert_eq!(states.last(), Some(&end));
    for b in [0, 24, 25, 52] {
        let (alone, _) = plan(&x0[b * n..(b + 1) * n], &conditions[b * c..(b + 1) * c]);
        for (a, e) in alone.iter().zip(&end[b * n..(b + 1) * n]) {
            assert!(
                (a - e).abs() <= 1e-5 * (1.0 + e.abs()),
                "row {b}: alone {a}, in the batch {e}"
            );
        }
    }
}

fn manifest_step(run: &Path, which: Which) -> usize {
    let text = std::fs::read_to_string(existing_dir(run, which).join(MANIFEST_FILE)).unwrap();
    serde_json::from_str::<Manifest>(&text).unwrap().step
}

#[test]
fn a_tracked_score_keeps_its_own_best_beside_the_velocity_selection_and_changes_nothing_else() {
    let dir = tempfile::tempdir().unwrap();
    let device = device();
    let (plain, tracked) = (dir.path().join("plain"), dir.path().join("tracked"));
    train(&pusht(false), &plain, &device, false, None, &mut Quiet).unwrap();
    std::fs::create_dir_all(&tracked).unwrap();
    std::fs::copy(plain.join(ATLAS_CACHE), tracked.join(ATLAS_CACHE)).unwrap();
    let outcome = train(&pusht(true), &tracked, &device, false, None, &mut Quiet).unwrap();

    let val = |run: &Path| {
        metrics(run).into_iter().filter(|r| r.split == RecordSplit::Val).collect::<Vec<_>>()
    };
    let (plain_val, tracked_val) = (val(&plain), val(&tracked));
    assert_eq!(tracked_val.len(), 6);
    assert!(plain_val.iter().all(|r| r.val_score.is_none()));
    // Scoring plans draws from its own stream: the velocity figures and selection are untouched.
    let parallel = |records: &[msfm_train::MetricsRecord]| {
        records.iter().map(|r| r.val_parallel).collect::<Vec<_>>()
    };
    assert_eq!(parallel(&plain_val), parallel(&tracked_val));
    assert_eq!(manifest_step(&plain, Which::Best), manifest_step(&tracked, Which::Best));
    assert_eq!(outcome.select_metric, "val_parallel");
    assert!(!plain.join("checkpoints").join("best_score").exists());

    // The score's best is the first validation with the lowest score.
    let scores: Vec<(f64, usize)> =
        tracked_val.iter().map(|r| (r.val_score.unwrap(), r.step)).collect();
    let best = scores.iter().fold(scores[0], |best, &s| if s.0 < best.0 { s } else { best });
    assert!(
        scores.iter().any(|s| s.0 != scores[0].0),
        "the score did not change over training: {scores:?}"
    );
    assert_eq!(manifest_step(&tracked, Which::BestScore), best.1);
    let state: TrainerState = serde_json::from_str(
        &std::fs::read_to_string(existing_dir(&tracked, Which::Last).join(STATE_FILE)).unwrap(),
    )
    .unwrap();
    assert_eq!(state.best_score, Some(best));
}
