//! The `Trainer` driven one update at a time writes the same run as `train()` in one call, and
//! reports its train and validation records when the config says.

use std::path::{Path, PathBuf};

use burn::tensor::Device;
use msfm_train::{ExperimentConfig, MetricsLog, Quiet, RecordSplit, Trainer, train};

#[allow(deprecated)]
fn device() -> Device {
    if std::env::var("MSFM_DEVICE").as_deref() == Ok("ndarray") { Device::ndarray() } else { Device::flex() }
}

fn config() -> ExperimentConfig {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/ellipse_msfm.toml");
    let overrides = ["train.steps=30", "train.val_every=10", "train.log_every=5", "train.val_size=64"].map(String::from);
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
        let train = report.train.as_ref().map(|r| (r.split, r.parallel.is_some(), r.normal.is_some(), r.loss.is_some()));
        assert!(train.is_none_or(|t| t == (RecordSplit::Train, true, true, false)));
    }
    assert_eq!(trainer.state().step, 30);
    assert_eq!(trainer.state().best_step, outcome.best_step);
    assert_eq!(metrics(&whole), metrics(&stepped));
    let written: Vec<_> = reports.iter().flat_map(|r| r.train.iter().chain(&r.val).cloned()).collect();
    assert_eq!(written, metrics(&stepped));

    // While a trainer owns the run no other may open it; then a fresh trainer refuses the
    // finished run, and resuming it finds nothing left to do.
    let locked = Trainer::resume(&config, &stepped, &device).err().map(|e| e.to_string()).unwrap_or_default();
    assert!(locked.contains("another msfm train"), "{locked}");
    drop(trainer);
    assert!(Trainer::start(&config, &stepped, &device).is_err());
    assert!(Trainer::resume(&config, &stepped, &device).unwrap().done());
}
