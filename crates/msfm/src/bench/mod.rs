//! `msfm bench`: throughput of the ellipse experiment, the U-Net presets, the simulator,
//! serving, and MSFM against FM; each target returns a JSON report that [`publish`] prints,
//! writes and compares with an earlier one.

mod ellipse;
mod methods;
mod serve;
mod sim;
mod unet;

use std::path::Path;

use anyhow::{Context, Result, bail};
use msfm_train::{Which, existing_dir, read_json, write_atomic};

use crate::cli::{BenchArgs, BenchTarget};
use crate::{device, emit};

pub(crate) fn run(args: BenchArgs) -> Result<()> {
    // Read before measuring, so a bad file fails in a second rather than after the run.
    let baseline = args
        .baseline
        .map(|path| {
            read_json::<serde_json::Value>(&path)
                .map(|before| (path, before))
                .with_context(|| "--baseline".to_string())
        })
        .transpose()?;
    let kind = args.device;
    let only =
        || kind.map(|k| device(Some(k)).map(|d| (format!("{k:?}").to_lowercase(), d))).transpose();
    let report = match args.target {
        BenchTarget::Ellipse => ellipse::run(&args.config, args.steps, args.samples, only()?)?,
        BenchTarget::Unet => {
            let batches = unet::Batches { train: args.batch, plan: args.plan_batch };
            unet::run(args.reps, batches, only()?)?
        }
        BenchTarget::Sim => sim::run(args.reps)?,
        BenchTarget::Serve => {
            let dir = match (&args.bundle, &args.run) {
                (Some(bundle), _) => bundle.clone(),
                (None, Some(run)) => existing_dir(run, Which::Best),
                (None, None) => bail!("bench serve needs --run <RUN_DIR> or --bundle <DIR>"),
            };
            serve::run(&dir, args.clients, args.requests, args.body.as_deref(), &device(kind)?)?
        }
        BenchTarget::Methods => methods::run(
            &args.config,
            &args.overrides,
            args.run.as_deref(),
            args.reps,
            args.steps,
            args.samples,
            &device(kind)?,
        )?,
    };
    let failed = report["failed_requests"].as_u64().unwrap_or(0);
    publish(report, args.json.as_deref(), baseline.as_ref().map(|(p, v)| (p.as_path(), v)))?;
    if failed > 0 {
        bail!("{failed} requests failed");
    }
    Ok(())
}

/// Prints `report` and writes it to `json` (atomically); with a `baseline` report (an earlier
/// `--json` file), first adds the ratio now / before of every figure the two share.
fn publish(
    mut report: serde_json::Value,
    json: Option<&Path>,
    baseline: Option<(&Path, &serde_json::Value)>,
) -> Result<()> {
    if let Some((path, before)) = baseline {
        let mut ratios = serde_json::Map::new();
        shared_ratios(before, &report, String::new(), &mut ratios);
        report["against_baseline"] =
            serde_json::json!({"file": path.display().to_string(), "now_over_before": ratios});
    }
    let text = serde_json::to_string_pretty(&report)?;
    if let Some(path) = json {
        write_atomic(path, format!("{text}\n").as_bytes())
            .with_context(|| format!("--json {}", path.display()))?;
    }
    emit(text)
}

/// `now / before` for every number at the same path (`a.b.c`) in both reports.
fn shared_ratios(
    before: &serde_json::Value,
    now: &serde_json::Value,
    path: String,
    out: &mut serde_json::Map<String, serde_json::Value>,
) {
    use serde_json::Value;
    match (before, now) {
        (Value::Object(b), Value::Object(n)) => {
            for (key, value) in n {
                if let Some(old) = b.get(key) {
                    let child = if path.is_empty() { key.clone() } else { format!("{path}.{key}") };
                    shared_ratios(old, value, child, out);
                }
            }
        }
        // Equal integers are settings (batch sizes, counts), not measurements.
        (Value::Number(b), Value::Number(n)) if !(b.is_u64() && b == n) => {
            if let (Some(b), Some(n)) = (b.as_f64(), n.as_f64())
                && b != 0.0
            {
                out.insert(path, (n / b).into());
            }
        }
        _ => {}
    }
}
