//! The GPU path, run where the binary is built with `--features wgpu` (without a GPU, on Mesa's
//! software Vulkan driver, lavapipe): the ellipse and one epoch of Push-T train on wgpu as they
//! do on flex. Both start from the same weights (GPU modules are drawn on the CPU, see
//! `msfm_nn::init_seeded`); the kernels differ, so the figures agree to a tolerance, not bit
//! for bit.

use std::path::Path;

use crate::common::{config, json, msfm, records, stderr};
use serde_json::Value;

/// `|a − b| ≤ tolerance · |b|`, with what was compared in the message.
fn close(what: &str, a: f64, b: f64, tolerance: f64) {
    assert!((a - b).abs() <= tolerance * b.abs(), "{what}: wgpu {a} against flex {b}");
}

fn on(device: &str, dir: &Path, name: &str, overrides: &[&str]) -> (Value, Vec<Value>) {
    let run = dir.join(device);
    let (config, run_s) = (config(name), run.display().to_string());
    let sets = msfm_testkit::sets(overrides);
    let mut args = vec!["train", "--config", &config, "--run-dir", &run_s, "--device", device];
    args.extend(sets.iter().map(String::as_str));
    let out = msfm(&args);
    assert!(out.status.success(), "{}", stderr(&out));
    (json(&run.join("metrics.json")), records(&run, "val"))
}

#[test]
fn the_ellipse_and_a_pusht_epoch_train_on_wgpu_as_on_flex() {
    let dir = tempfile::tempdir().unwrap();
    for (config, overrides, key) in [
        ("ellipse_msfm.toml", &msfm_testkit::ELLIPSE_TINY[..], "val_parallel"),
        ("pusht_msfm.toml", &msfm_testkit::PUSHT_TINY[..], "val_score"),
    ] {
        let (gpu, gpu_val) = on("wgpu", &dir.path().join(config), config, overrides);
        let (cpu, cpu_val) = on("flex", &dir.path().join(config), config, overrides);
        assert_eq!(gpu_val.len(), cpu_val.len(), "{config}");
        for (g, c) in gpu_val.iter().zip(&cpu_val) {
            close(
                &format!("{config} {key} at {}", c["step"]),
                g[key].as_f64().unwrap(),
                c[key].as_f64().unwrap(),
                1e-3,
            );
        }
        // MSFM's plans reach the proxies on the GPU as on the CPU.
        let off = |m: &Value| m["off_proxy"]["mean"].as_f64().unwrap();
        close(&format!("{config} mean off-proxy error"), off(&gpu), off(&cpu), 0.05);
    }
}
