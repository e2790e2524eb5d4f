//! `msfm bench unet`: the paper's two U-Net presets on flex and ndarray — one training step
//! (forward, backward, AdamW) at batch 256 (or `--batch`) and one action plan (20 RK4 steps, 80
//! network evaluations, through the sampler the policies use) at batch 1 and 50 (or
//! `--plan-batch`). Medians of repeated runs after a warm-up; ndarray is reported as a ratio to
//! flex measured in the same process, and on a CPU device the host training and sampling passes as
//! ratios to Burn's passes on the same batches and plans. Training steps also report their FLOP
//! rate (`TemporalUnetConfig::multiply_adds`) and its share of the CPU's f32 FMA peak, measured in
//! the same process on every pool thread; the report names the CPU and each kernel family's vector
//! extension.

use std::time::Instant;

use anyhow::Result;
use burn::module::Module;
use burn::optim::AdamWConfig;
use burn::tensor::{Device, Tensor, TensorData};
use msfm_flow::{FlowMatchingField, Solver, StepRule, TimeGrid};
use msfm_nn::{CpuReport, TemporalUnetConfig, fma_peak_gflops, init_seeded};
use msfm_train::{RegressionInputs, Summary, VelocityNet};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

const PLAN_STEPS: usize = 20;

/// How long each thread's FMA peak is timed.
const PEAK_SECONDS: f64 = 0.3;

/// Rows of the measured training steps and plans.
#[derive(Clone, Copy)]
pub(super) struct Batches {
    /// Rows per training step.
    pub(super) train: usize,
    /// Rows of the larger plan (the smaller is one row).
    pub(super) plan: usize,
}

impl Batches {
    /// The plan batches measured: one row, and `plan` rows.
    fn plans(self) -> Vec<usize> {
        if self.plan == 1 { vec![1] } else { vec![1, self.plan] }
    }
}

fn gaussian(rng: &mut ChaCha8Rng, count: usize) -> Vec<f32> {
    (0..count).map(|_| StandardNormal.sample(rng)).collect()
}

fn tensor(values: Vec<f32>, shape: [usize; 2], device: &Device) -> Tensor<2> {
    Tensor::from_data(TensorData::new(values, shape), device)
}

/// Milliseconds of the timed repetitions.
#[derive(Clone, Copy)]
struct Timed {
    median: f64,
    /// The fastest: on a machine shared with other tenants the median moves with their load,
    /// the fastest far less, so the two together tell the code's speed from the hour's.
    fastest: f64,
}

/// Times `run` `reps` times after one warm-up call.
fn time_ms(reps: usize, mut run: impl FnMut() -> Result<()>) -> Result<Timed> {
    run()?;
    let mut samples = Vec::with_capacity(reps);
    for _ in 0..reps {
        let start = Instant::now();
        run()?;
        samples.push(start.elapsed().as_secs_f64() * 1e3);
    }
    let fastest = samples.iter().copied().fold(f64::INFINITY, f64::min);
    Ok(Timed { median: Summary::of(&samples).median, fastest })
}

struct Figures {
    train_step_ms: Timed,
    /// On a CPU device, where training steps take the host pass: the same steps through Burn's
    /// autodiff, measured in the same process.
    burn_train_step_ms: Option<f64>,
    /// The process's resident high-water mark once the training steps ran (it only grows, so
    /// a later preset's figure includes the earlier ones' peak when that was larger).
    peak_resident_bytes: Option<u64>,
    plan_ms: Vec<Timed>,
    /// On a CPU device, where plans take the host pass: the same plans through Burn's pass,
    /// the baseline measured in the same process.
    burn_plan_ms: Option<Vec<f64>>,
}

fn measure(
    config: &TemporalUnetConfig,
    device: &Device,
    reps: usize,
    batches: Batches,
) -> Result<Figures> {
    let rows = batches.train;
    let n = config.input_channels * config.horizon;
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let on_cpu = msfm_train::is_cpu(device);

    // Training: flow-matching regression on host-drawn batches, as the trainer feeds them,
    // through the trainer's step (on a CPU the host pass) and, on a CPU, Burn's autodiff.
    let ad = device.clone().autodiff();
    let mut model = Some(VelocityNet::Unet(init_seeded(&ad, 0, |d| config.init(d))?));
    let mut optim = AdamWConfig::new().with_epsilon(1e-8).with_weight_decay(1e-5).init();
    let mut step = |through_burn: bool| -> Result<()> {
        let wide = |values: Vec<f32>| values.into_iter().map(f64::from).collect::<Vec<f64>>();
        let xt = wide(gaussian(&mut rng, rows * n));
        let u = gaussian(&mut rng, rows * n);
        let t = wide(gaussian(&mut rng, rows).iter().map(|z| z.abs().min(1.0)).collect());
        let conditions = wide(gaussian(&mut rng, rows * config.cond_dim));
        let inputs = RegressionInputs { xt: &xt, t: &t, conditions: &conditions };
        let loss = |w: Tensor<2>| (w - tensor(u, [rows, n], &ad)).powi_scalar(2).mean();
        let net = model.take().expect("the weights are back after every step");
        let (_, grads) = if through_burn {
            net.burn_loss_and_gradients(&inputs, &ad, loss)
        } else {
            net.loss_and_gradients(&inputs, &ad, loss)?
        };
        model = Some(optim.step(1e-4, net, grads));
        Ok(())
    };
    let train_step_ms = time_ms(reps, || step(false))?;
    let burn_train_step_ms =
        on_cpu.then(|| time_ms(reps, || step(true)).map(|t| t.median)).transpose()?;
    let peak_resident_bytes = msfm_train::memory::resident().map(|r| r.peak);
    let model = model.expect("the weights are back after every step");

    // Planning: the policy sampler (host f64 state, RK4 in t), condition encoded once per plan.
    let net = model.valid();
    // Made once, as a policy does: a plan pays for its conditions, not for copying weights.
    let host = net.host_copy(device);
    let solver = Solver::new(StepRule::Rk4, PLAN_STEPS, TimeGrid::Flow { end: 1.0 })?;
    let (mut plan_ms, mut burn_plan_ms) = (Vec::new(), Vec::new());
    for batch in batches.plans() {
        let cond_values = gaussian(&mut rng, batch * config.cond_dim);
        let x0: Vec<f64> = gaussian(&mut rng, batch * n).into_iter().map(f64::from).collect();
        // With the host copy the host pass, without it Burn's.
        let plan = |host| {
            let planner = net.planner(
                n,
                Some(tensor(cond_values.clone(), [batch, config.cond_dim], device)),
                device,
                host,
            )?;
            planner.integrate(
                &solver,
                x0.clone(),
                |rows, _| Ok(Box::new(FlowMatchingField::new(rows))),
                |_, _, _| {},
            )?;
            Ok(())
        };
        plan_ms.push(time_ms(reps, || plan(host.as_ref()))?);
        if on_cpu {
            burn_plan_ms.push(time_ms(reps, || plan(None))?.median);
        }
    }
    let burn_plan_ms = on_cpu.then_some(burn_plan_ms);
    Ok(Figures { train_step_ms, burn_train_step_ms, peak_resident_bytes, plan_ms, burn_plan_ms })
}

/// `{"batch_1": …, "batch_50": …}`.
fn per_batch(batches: Batches, values: impl Iterator<Item = f64>) -> serde_json::Value {
    batches
        .plans()
        .iter()
        .zip(values)
        .map(|(b, v)| (format!("batch_{b}"), serde_json::Value::from(v)))
        .collect::<serde_json::Map<_, _>>()
        .into()
}

/// FLOP per second of a training step of `batch` rows: forward and backward,
/// `6 · rows · multiply_adds`.
fn train_gflops(config: &TemporalUnetConfig, batch: usize, step_ms: f64) -> f64 {
    6.0 * batch as f64 * config.multiply_adds() as f64 / (step_ms * 1e-3) / 1e9
}

fn figures_json(
    config: &TemporalUnetConfig,
    batches: Batches,
    f: &Figures,
    peak_gflops: f64,
) -> serde_json::Value {
    let step = f.train_step_ms.median;
    let gflops = |ms| train_gflops(config, batches.train, ms);
    let mut figures = serde_json::json!({
        "train_step_ms": step,
        "train_step_fastest_ms": f.train_step_ms.fastest,
        "train_gflops": gflops(step),
        "train_gflops_fastest": gflops(f.train_step_ms.fastest),
        "train_gflops_over_fma_peak": gflops(step) / peak_gflops,
        "peak_resident_bytes_after_training": f.peak_resident_bytes,
        "plan_ms": per_batch(batches, f.plan_ms.iter().map(|t| t.median)),
        "plan_fastest_ms": per_batch(batches, f.plan_ms.iter().map(|t| t.fastest)),
    });
    if let Some(burn) = f.burn_train_step_ms {
        figures["burn_train_step_ms"] = burn.into();
        figures["burn_train_gflops"] = gflops(burn).into();
        figures["train_step_over_burn_train_step_time"] = (step / burn).into();
    }
    if let Some(burn) = &f.burn_plan_ms {
        figures["burn_plan_ms"] = per_batch(batches, burn.iter().copied());
        figures["plan_over_burn_plan_time"] =
            per_batch(batches, f.plan_ms.iter().zip(burn).map(|(ours, burn)| ours.median / burn));
    }
    figures
}

/// Runs the benchmark at `batches` on `only` (a named device) or on flex and ndarray; returns
/// the report.
pub(super) fn run(
    reps: usize,
    batches: Batches,
    only: Option<(String, Device)>,
) -> Result<serde_json::Value> {
    let cpu = CpuReport::detect();
    // Every thread of the pool at once, as a training step runs them.
    let per_thread: Vec<f64> = rayon::broadcast(|_| fma_peak_gflops(PEAK_SECONDS));
    let peak: f64 = per_thread.iter().sum();
    let mut presets = serde_json::Map::new();
    for (name, config) in
        [("pusht", TemporalUnetConfig::pusht()), ("square", TemporalUnetConfig::square())]
    {
        let counts = config.init(&Device::flex())?.parameter_counts();
        let mut entry = serde_json::json!({
            "parameters": counts.unet,
            "cond_encoder_parameters": counts.cond_encoder,
            "multiply_adds_per_row": config.multiply_adds(),
        });
        match &only {
            Some((device_name, device)) => {
                entry[device_name.as_str()] =
                    figures_json(&config, batches, &measure(&config, device, reps, batches)?, peak);
            }
            None => {
                let flex = measure(&config, &Device::flex(), reps, batches)?;
                #[allow(deprecated)]
                let ndarray = measure(&config, &Device::ndarray(), reps, batches)?;
                let plan_ratios = per_batch(
                    batches,
                    flex.plan_ms.iter().zip(&ndarray.plan_ms).map(|(f, nd)| nd.median / f.median),
                );
                entry["flex"] = figures_json(&config, batches, &flex, peak);
                entry["ndarray"] = figures_json(&config, batches, &ndarray, peak);
                entry["ndarray_over_flex_time"] = serde_json::json!({"train_step": ndarray.train_step_ms.median / flex.train_step_ms.median, "plan": plan_ratios});
            }
        }
        presets.insert(name.into(), entry);
    }
    let report = serde_json::json!({
        "train_batch": batches.train,
        "plan_batches": batches.plans(),
        "plan": {"solver": "rk4", "steps": PLAN_STEPS, "network_evaluations": PLAN_STEPS * 4},
        "repetitions": reps,
        "statistic": "median milliseconds after one warm-up run (and the fastest repetition, `_fastest`)",
        "threads": rayon::current_num_threads(),
        "cpu": cpu,
        "fma_peak": {
            "what": "f32 fused multiply-adds in registers at the widest extension pulp dispatches to, every pool thread at once",
            "gflops": peak,
            "per_thread_gflops": per_thread,
            "flop_per_cycle_per_thread": cpu.mhz.map(|mhz| per_thread.iter().sum::<f64>() / per_thread.len() as f64 * 1e3 / mhz),
        },
        "presets": presets,
    });
    Ok(report)
}
