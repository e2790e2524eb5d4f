//! `cargo xtask unchanged <BASELINE_BIN>`: the proof that a refactor changed no behaviour.
//!
//! The same fixed short runs (ellipse, Push-T and Square on the robosuite-physics fixture, each
//! under MSFM and FM; a resampling of a checkpoint; a Push-T closed loop) are made by the
//! baseline binary and by this checkout's, one thread each, and their results are compared:
//! `metrics.jsonl` exactly, `metrics.json` and every other JSON result without its wall times,
//! and samples, closed-loop records and checkpoint weights byte for byte. Unless
//! `--outputs-only` is given, it also checks that what the baseline wrote still loads: a run it
//! paused is resumed by the candidate and must end as the baseline's uninterrupted run did,
//! and a bundle it exported must serve every request.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use msfm_run::{CHECKPOINTS_DIR, EVAL_DIR, METRICS_FILE, METRICS_LOG_FILE};
use serde_json::Value;

use msfm_testkit::{PUSHT_TINY, SQUARE_SHORT, sets};

use crate::{MSFM, build, run};

/// Where `msfm export` puts a run's weights by default.
const EXPORT_DIR: &str = "export";

/// Where the Push-T run pauses for the candidate to resume it: inside its one epoch.
const PAUSE_AT: &str = "38";

/// The runs, each `(name, config, overrides)`.
fn runs() -> Vec<(String, String, &'static [&'static str])> {
    let mut runs = Vec::new();
    for method in ["msfm", "fm"] {
        runs.push((format!("ellipse_{method}"), format!("configs/ellipse_{method}.toml"), &[][..]));
        runs.push((
            format!("pusht_{method}"),
            format!("configs/pusht_{method}.toml"),
            &PUSHT_TINY[..],
        ));
        runs.push((
            format!("square_{method}"),
            format!("configs/square_{method}.toml"),
            &SQUARE_SHORT[..],
        ));
    }
    runs
}

/// `binary --threads 1 <args>`: one thread, whose results do not depend on the pool.
fn with(binary: &str, args: &[&str]) -> Result<(), String> {
    let mut all = vec!["--threads", "1"];
    all.extend_from_slice(args);
    run(binary, &all)
}

/// A fresh run of `config` with `overrides` in `dir`, with `extra` flags.
fn train_new(
    binary: &str,
    config: &str,
    overrides: &[&str],
    dir: &Path,
    extra: &[&str],
) -> Result<(), String> {
    let (dir, sets) = (dir.display().to_string(), sets(overrides));
    let mut args = vec!["train", "--config", config, "--run-dir", &dir];
    args.extend(sets.iter().map(String::as_str));
    args.extend_from_slice(extra);
    with(binary, &args)
}

/// Makes every run of [`runs`] with `binary` under `out`, then resamples and evaluates closed
/// loop the Push-T runs.
fn make(binary: &str, out: &Path) -> Result<(), String> {
    std::fs::create_dir_all(out).map_err(|e| format!("{}: {e}", out.display()))?;
    for (name, config, overrides) in runs() {
        train_new(binary, &config, overrides, &out.join(&name), &[])?;
    }
    for method in ["msfm", "fm"] {
        resample_and_evaluate(binary, &out.join(format!("pusht_{method}")))?;
    }
    for (name, ..) in runs() {
        export_last(binary, &out.join(&name))?;
    }
    Ok(())
}

/// The run's last checkpoint as safetensors, under `export/last`.
fn export_last(binary: &str, run_dir: &Path) -> Result<(), String> {
    let dir = run_dir.display().to_string();
    with(binary, &["export", "--run", &dir, "--checkpoint", "last"])
}

/// A Push-T run's last checkpoint sampled on the validation split, and its best driven through
/// three protocol episodes in the native simulator.
fn resample_and_evaluate(binary: &str, run_dir: &Path) -> Result<(), String> {
    let dir = run_dir.display().to_string();
    let sample = ["sample", "--run", &dir, "--checkpoint", "last", "--n", "32", "--split", "val"];
    with(binary, &sample)?;
    let eval = ["eval", "pusht", "--run", &dir, "--seeds", "0..3", "--max-steps", "60"];
    with(binary, &eval)
}

/// Every file under `root`, as paths relative to it.
fn files(root: &Path) -> Result<BTreeSet<PathBuf>, String> {
    let mut found = BTreeSet::new();
    let mut pending = vec![root.to_path_buf()];
    while let Some(dir) = pending.pop() {
        let entries = std::fs::read_dir(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        for entry in entries {
            let path = entry.map_err(|e| format!("{}: {e}", dir.display()))?.path();
            // `checkpoints/best` and `last` are links to versions listed on their own.
            if path.is_symlink() {
                continue;
            }
            if path.is_dir() {
                pending.push(path);
            } else if let Ok(relative) = path.strip_prefix(root) {
                found.insert(relative.to_path_buf());
            }
        }
    }
    Ok(found)
}

/// The results the proof compares: the logs, final metrics, samples, closed-loop records and
/// the exported weights. Timing, locks, manifests and resume state are the run's bookkeeping,
/// which a release may change on purpose; checkpoints are compared through their export, since
/// Burn's own files carry parameter ids drawn afresh in every process.
fn is_result(relative: &Path) -> bool {
    let name = relative.file_name().map(|n| n.to_string_lossy()).unwrap_or_default();
    let top = relative.components().next().map(|c| c.as_os_str().to_string_lossy());
    name == METRICS_LOG_FILE
        || name == METRICS_FILE
        || name.starts_with("samples")
        || top.as_deref() == Some(EVAL_DIR)
        || (top.as_deref() == Some(EXPORT_DIR) && name.ends_with(".safetensors"))
}

/// A wall time, rate or memory figure: what differs between two runs of the same binary.
fn is_volatile(key: &str) -> bool {
    ["seconds", "per_second", "rss", "elapsed", "wall"].iter().any(|word| key.contains(word))
}

fn without_volatile(value: Value) -> Value {
    match value {
        Value::Object(map) => Value::Object(
            map.into_iter()
                .filter(|(key, _)| !is_volatile(key))
                .map(|(key, value)| (key, without_volatile(value)))
                .collect(),
        ),
        Value::Array(items) => Value::Array(items.into_iter().map(without_volatile).collect()),
        other => other,
    }
}

/// The records of a `.json` (one value) or `.jsonl` (one per line) file, without their wall
/// times, with the run directory's own path written as `<run>`.
fn json_records(path: &Path, bytes: &[u8], root: &Path) -> Result<Vec<Value>, String> {
    let text = String::from_utf8_lossy(bytes).replace(&root.display().to_string(), "<run>");
    let values: Vec<&str> = if path.extension().is_some_and(|e| e == "jsonl") {
        text.lines().filter(|l| !l.trim().is_empty()).collect()
    } else {
        vec![text.as_str()]
    };
    values
        .into_iter()
        .map(|v| {
            serde_json::from_str(v)
                .map(without_volatile)
                .map_err(|e| format!("{}: not JSON: {e}", path.display()))
        })
        .collect()
}

/// A safetensors file as its header (metadata included, key order and data offsets aside) and
/// each tensor's bytes by name.
struct Tensors {
    header: Value,
    tensors: Vec<(String, Vec<u8>)>,
}

fn safetensors(path: &Path, bytes: &[u8]) -> Result<Tensors, String> {
    let bad = |why: &str| format!("{}: not a safetensors file ({why})", path.display());
    let length: [u8; 8] =
        bytes.get(..8).and_then(|b| b.try_into().ok()).ok_or_else(|| bad("short"))?;
    let end = usize::try_from(u64::from_le_bytes(length)).map_err(|_| bad("header length"))? + 8;
    let header: Value = serde_json::from_slice(bytes.get(8..end).ok_or_else(|| bad("header"))?)
        .map_err(|e| bad(&e.to_string()))?;
    let data = &bytes[end..];
    let mut tensors = Vec::new();
    for (name, entry) in header.as_object().ok_or_else(|| bad("header is not an object"))? {
        if let Some(offsets) = entry["data_offsets"].as_array() {
            let at = |i: usize| offsets.get(i).and_then(Value::as_u64).map(|o| o as usize);
            let (start, stop) = at(0).zip(at(1)).ok_or_else(|| bad("offsets"))?;
            let tensor = data.get(start..stop).ok_or_else(|| bad("offsets past the end"))?;
            tensors.push((name.clone(), tensor.to_vec()));
        }
    }
    tensors.sort();
    let mut header = header;
    for entry in header.as_object_mut().into_iter().flat_map(|o| o.values_mut()) {
        // Where a tensor lies depends on the writer's order, not on its contents.
        if let Some(entry) = entry.as_object_mut() {
            entry.remove("data_offsets");
        }
    }
    Ok(Tensors { header, tensors })
}

/// The first difference between the two copies of one result, if any.
fn differs(before: &Path, after: &Path, relative: &Path) -> Result<Option<String>, String> {
    let (a_path, b_path) = (before.join(relative), after.join(relative));
    let read = |p: &Path| std::fs::read(p).map_err(|e| format!("{}: {e}", p.display()));
    let (a, b) = (read(&a_path)?, read(&b_path)?);
    let extension = relative.extension().map(|e| e.to_string_lossy().into_owned());
    match extension.as_deref() {
        Some("json" | "jsonl") => {
            let (a, b) = (json_records(&a_path, &a, before)?, json_records(&b_path, &b, after)?);
            if a.len() != b.len() {
                return Ok(Some(format!("{} records against {}", b.len(), a.len())));
            }
            let first = a.iter().zip(&b).position(|(x, y)| x != y);
            Ok(first.map(|i| format!("record {} differs: {} against {}", i + 1, b[i], a[i])))
        }
        Some("safetensors") => {
            let (a, b) = (safetensors(&a_path, &a)?, safetensors(&b_path, &b)?);
            if a.header != b.header {
                return Ok(Some(format!("header {} against {}", b.header, a.header)));
            }
            let first = a.tensors.iter().zip(&b.tensors).find(|(x, y)| x != y);
            Ok(first.map(|(x, _)| format!("tensor {} differs", x.0)))
        }
        _ => {
            Ok((a != b).then(|| format!("{} bytes against {}, contents differ", b.len(), a.len())))
        }
    }
}

/// Compares the results of two run directories; returns how many files were compared, or every
/// difference. With `same_versions` false, a checkpoint version only one side keeps is allowed
/// (a paused run keeps the version it paused at).
fn compare(before: &Path, after: &Path, same_versions: bool) -> Result<usize, String> {
    let keep = |set: BTreeSet<PathBuf>| -> BTreeSet<PathBuf> {
        set.into_iter().filter(|p| is_result(p)).collect()
    };
    let (a, b) = (keep(files(before)?), keep(files(after)?));
    let in_checkpoints = |p: &Path| p.starts_with(CHECKPOINTS_DIR);
    let mut problems: Vec<String> = a
        .symmetric_difference(&b)
        .filter(|p| same_versions || !in_checkpoints(p))
        .map(|p| {
            let side = if a.contains(p) { "only the baseline" } else { "only the candidate" };
            format!("{}: written by {side}", p.display())
        })
        .collect();
    for relative in a.intersection(&b) {
        if let Some(difference) = differs(before, after, relative)? {
            problems.push(format!("{}: {difference}", after.join(relative).display()));
        }
    }
    if problems.is_empty() { Ok(a.intersection(&b).count()) } else { Err(problems.join("\n")) }
}

/// What the baseline wrote, loaded by the candidate: its paused Push-T run resumed, resampled
/// and evaluated (ending as its uninterrupted run did), and its bundle served.
fn old_files_load(baseline: &str, root: &Path) -> Result<usize, String> {
    let (_, config, overrides) =
        runs().into_iter().find(|(name, ..)| name == "pusht_msfm").ok_or("no Push-T run")?;
    let paused = root.join("resumed/pusht_msfm");
    train_new(baseline, &config, overrides, &paused, &["--until-step", PAUSE_AT])?;
    with(MSFM, &["train", "--resume", &paused.display().to_string()])?;
    resample_and_evaluate(MSFM, &paused)?;
    export_last(MSFM, &paused)?;
    let uninterrupted = root.join("baseline/pusht_msfm");
    let compared = compare(&uninterrupted, &paused, false)?;
    let bundle = root.join("resumed/bundle").display().to_string();
    let full = uninterrupted.display().to_string();
    with(baseline, &["export", "--run", &full, "--format", "bundle", "--out", &bundle])?;
    // `bench serve` fails when any request fails.
    let serve = ["bench", "serve", "--bundle", &bundle, "--clients", "4", "--requests", "40"];
    with(MSFM, &serve)?;
    Ok(compared)
}

/// `cargo xtask unchanged <BASELINE_BIN> [--outputs-only] [--dir DIR]`.
pub(crate) fn unchanged(args: &[String]) -> Result<(), String> {
    let mut baseline = None;
    let (mut outputs_only, mut root) = (false, PathBuf::from("target/unchanged"));
    let mut rest = args.iter();
    while let Some(arg) = rest.next() {
        match arg.as_str() {
            "--outputs-only" => outputs_only = true,
            "--dir" => root = rest.next().ok_or("--dir needs a directory")?.into(),
            flag if flag.starts_with("--") => return Err(format!("unknown flag {flag}")),
            binary => baseline = Some(binary.to_string()),
        }
    }
    let baseline = baseline.ok_or(
        "usage: cargo xtask unchanged <BASELINE_BIN> [--outputs-only] [--dir DIR] \
         (BASELINE_BIN: an msfm built from the commit to compare with)",
    )?;
    if !Path::new(&baseline).is_file() {
        return Err(format!("{baseline}: no such binary"));
    }
    build()?;
    if root.exists() {
        std::fs::remove_dir_all(&root).map_err(|e| format!("{}: {e}", root.display()))?;
    }
    make(&baseline, &root.join("baseline"))?;
    make(MSFM, &root.join("candidate"))?;
    let mut compared = 0;
    let mut problems = Vec::new();
    for (name, ..) in runs() {
        let (before, after) =
            (root.join("baseline").join(&name), root.join("candidate").join(&name));
        match compare(&before, &after, true) {
            Ok(n) => compared += n,
            Err(e) => problems.push(e),
        }
    }
    if !outputs_only {
        match old_files_load(&baseline, &root) {
            Ok(n) => compared += n,
            Err(e) => problems.push(e),
        }
    }
    if !problems.is_empty() {
        return Err(format!("behaviour changed:\n{}", problems.join("\n")));
    }
    eprintln!(
        "xtask unchanged: {compared} result files identical to {baseline}'s{}",
        if outputs_only {
            ""
        } else {
            "; its paused run resumed identically and its bundle served"
        }
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn results_are_the_logs_samples_evaluations_and_weights() {
        for result in ["metrics.jsonl", "metrics.json", "samples-best.json", "eval/pusht.jsonl"] {
            assert!(is_result(Path::new(result)), "{result}");
        }
        assert!(is_result(Path::new("export/last/model.safetensors")));
        for bookkeeping in [
            "checkpoints/best.00000076/model.bpk",
            "timing.json",
            "config.toml",
            "checkpoints/last.00000076/optimizer.bpk",
            "checkpoints/best.00000076/manifest.json",
            "checkpoints/best.00000076/state.json",
        ] {
            assert!(!is_result(Path::new(bookkeeping)), "{bookkeeping}");
        }
    }

    /// A scratch folder holding a baseline side `a` and a candidate side `b`.
    fn two_sides(tag: &str) -> (PathBuf, PathBuf, PathBuf) {
        let dir = std::env::temp_dir().join(format!("xtask-{tag}-{}", std::process::id()));
        let (a, b) = (dir.join("a"), dir.join("b"));
        for side in [&a, &b] {
            std::fs::create_dir_all(side).unwrap();
        }
        (dir, a, b)
    }

    #[test]
    fn wall_times_and_the_runs_own_path_are_ignored_and_everything_else_is_compared() {
        let (dir, a, b) = two_sides("unchanged");
        let write =
            |side: &Path, name: &str, text: String| std::fs::write(side.join(name), text).unwrap();
        let record = |root: &Path, mse: f64, seconds: f64| {
            format!(
                r#"{{"mse": {mse}, "sampling_seconds": {seconds}, "file": "{}/x", "n": {{"peak_rss": {seconds}}}}}"#,
                root.display()
            )
        };
        write(&a, "m.json", record(&a, 1.0, 2.0));
        write(&b, "m.json", record(&b, 1.0, 9.0));
        assert_eq!(differs(&a, &b, Path::new("m.json")).unwrap(), None);
        write(&b, "m.json", record(&b, 1.0000001, 2.0));
        let found = differs(&a, &b, Path::new("m.json")).unwrap().unwrap();
        assert!(found.contains("record 1 differs"), "{found}");
        write(&a, "l.jsonl", "{\"step\":1}\n{\"step\":2}\n".into());
        write(&b, "l.jsonl", "{\"step\":1}\n".into());
        assert_eq!(differs(&a, &b, Path::new("l.jsonl")).unwrap().unwrap(), "1 records against 2");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// `tensors` in the given order, each `[len]` f32 of its bytes.
    fn safetensors_file(metadata: &str, tensors: &[(&str, [u8; 4])]) -> Vec<u8> {
        let mut header = format!("{{\"__metadata__\":{metadata}");
        for (i, (name, _)) in tensors.iter().enumerate() {
            header.push_str(&format!(
                r#","{name}":{{"dtype":"F32","shape":[1],"data_offsets":[{},{}]}}"#,
                4 * i,
                4 * i + 4
            ));
        }
        header.push('}');
        let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
        bytes.extend(header.as_bytes());
        tensors.iter().for_each(|(_, data)| bytes.extend(data));
        bytes
    }

    #[test]
    fn safetensors_compare_by_tensor_not_by_layout() {
        let (dir, a, b) = two_sides("safetensors");
        let name = Path::new("w.safetensors");
        let write = |side: &Path, bytes: Vec<u8>| std::fs::write(side.join(name), bytes).unwrap();
        write(
            &a,
            safetensors_file(
                r#"{"p":"burn","v":"1"}"#,
                &[("x", [1, 2, 3, 4]), ("y", [5, 6, 7, 8])],
            ),
        );
        write(
            &b,
            safetensors_file(
                r#"{"v":"1","p":"burn"}"#,
                &[("y", [5, 6, 7, 8]), ("x", [1, 2, 3, 4])],
            ),
        );
        assert_eq!(differs(&a, &b, name).unwrap(), None);
        write(
            &b,
            safetensors_file(
                r#"{"p":"burn","v":"1"}"#,
                &[("x", [1, 2, 3, 5]), ("y", [5, 6, 7, 8])],
            ),
        );
        assert_eq!(differs(&a, &b, name).unwrap().unwrap(), "tensor x differs");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
