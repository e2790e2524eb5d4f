//! `msfm sim replay` on the real Push-T demonstrations: the fidelity figures the simulator
//! must reach against the reference (gym-pusht 0.1.8 on pymunk 6.11.1).

use crate::common::{msfm, stderr};
use serde_json::Value;

#[test]
fn replaying_the_demonstrations_reproduces_the_reference() {
    let out = msfm(&["sim", "replay"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let report: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(report["episodes"], 206);
    let faithful = report["open_loop_block_error_px"]["episodes_within"]["count"].as_u64().unwrap();
    assert!(faithful >= 200, "{faithful} of 206 episodes within 1e-3 px");
    let agreement = report["success"]["agreement"].as_u64().unwrap();
    assert!(agreement >= 204, "success agrees with replay_reference.csv in {agreement} of 206");
    let forced = report["golden"]["teacher_forced_block_error_px"]["mean"].as_f64().unwrap();
    assert!(forced <= 1e-5, "teacher-forced mean {forced} px");

    let out = msfm(&["sim", "replay", "--episodes", "3..5", "--verbose"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let report: Value = serde_json::from_slice(&out.stdout).unwrap();
    let rows = report["rows"].as_array().unwrap();
    assert_eq!(rows.iter().map(|r| r["episode"].as_u64().unwrap()).collect::<Vec<_>>(), [3, 4]);
    assert!(
        rows.iter()
            .all(|r| r["steps"].as_u64().unwrap() > 0 && r["max_reward"].as_f64().unwrap() <= 1.0)
    );

    for bad in ["300", "5..x", "7..7"] {
        let out = msfm(&["sim", "replay", "--episodes", bad]);
        assert_eq!(out.status.code(), Some(2), "{bad}");
        assert!(stderr(&out).contains("--episodes"), "{}", stderr(&out));
    }
}

#[test]
fn a_bench_report_is_written_and_compared_with_its_baseline() {
    let dir = tempfile::tempdir().unwrap();
    let before = dir.path().join("before.json");
    let out = msfm(&["bench", "sim", "--reps", "1", "--json", before.to_str().unwrap()]);
    assert!(out.status.success(), "{}", stderr(&out));
    let printed: Value = serde_json::from_slice(&out.stdout).unwrap();
    let written: Value = serde_json::from_str(&std::fs::read_to_string(&before).unwrap()).unwrap();
    assert_eq!(printed, written);

    let out = msfm(&["bench", "sim", "--reps", "1", "--baseline", before.to_str().unwrap()]);
    assert!(out.status.success(), "{}", stderr(&out));
    let report: Value = serde_json::from_slice(&out.stdout).unwrap();
    let ratios = &report["against_baseline"]["now_over_before"];
    assert!(ratios["actions_per_second"].as_f64().unwrap() > 0.0, "{ratios}");
    // Settings both runs share are not ratios of measurements.
    assert!(ratios.get("episodes").is_none() && ratios.get("repetitions").is_none(), "{ratios}");

    let broken = dir.path().join("broken.json");
    std::fs::write(&broken, "{ not json").unwrap();
    let out = msfm(&["bench", "sim", "--reps", "1", "--baseline", broken.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(2));
    assert!(
        stderr(&out).contains("broken.json") && stderr(&out).contains("--baseline"),
        "{}",
        stderr(&out)
    );
    let out = msfm(&[
        "bench",
        "sim",
        "--reps",
        "1",
        "--json",
        dir.path().join("absent/x.json").to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("--json"), "{}", stderr(&out));
}
