//! The memory a run needs, estimated from its config before anything is allocated: an absurd
//! batch size, validation set or sample count becomes a config error naming the key, instead of
//! an allocation abort minutes later with a half-made run directory.
//!
//! The estimate counts what dominates at scale (per-sample activations from the network's
//! layer widths, their gradients, the rows on host and device, the solver's stages); fixed
//! costs (parameters, the dataset itself, the binary) are one allowance.

use msfm_nn::MlpConfig;

use crate::config::{
    DataSection, ExperimentConfig, GeometrySection, ModelSection, Selection, invalid,
};
use crate::error::TrainError;

/// Batches drawn together, one after another, when no idle core can draw the next batch beside
/// an update: a batch's proxy search right after another batch's took 0.74 × the time of one
/// right after an update (0.96 against 1.29 ms on Push-T, one thread), since the atlas it
/// reads is still in cache. Eight batches of 256 Push-T rows hold about 5 MB.
pub(crate) const DRAWN_AHEAD: usize = 8;

/// Fixed costs: the binary, the loaded dataset, parameters and optimizer state.
const BASELINE_BYTES: u64 = 512 << 20;

/// One term of the estimate.
#[derive(Clone, Debug, PartialEq)]
pub struct MemoryNeed {
    /// The config key that sets its size.
    pub key: &'static str,
    /// That key's value.
    pub value: usize,
    /// Bytes it needs at its peak.
    pub bytes: u64,
}

/// Floats per sample a training pass keeps for backward, and an inference pass at its peak.
fn activation_floats(config: &ExperimentConfig) -> Result<(u64, u64), TrainError> {
    let (state_dim, cond_dim) = (config.data.state_dim(), config.data.cond_dim());
    let floats = match &config.model {
        ModelSection::Mlp(m) => {
            let mlp =
                MlpConfig::new(state_dim).with_cond_dim(cond_dim).with_hidden(m.hidden.clone());
            (mlp.activation_floats(), mlp.inference_floats())
        }
        ModelSection::Unet(u) => {
            let unet = u.unet_config(state_dim, cond_dim)?;
            (unet.activation_floats(), unet.inference_floats())
        }
    };
    Ok((floats.0 as u64, floats.1 as u64))
}

/// The peak of each phase of a run of `config`: a training step, the validation batch, the
/// integrated score's plans, the final sampling. Phases run one after another, so the run's
/// peak is the largest, plus [`BASELINE_BYTES`].
pub fn estimate(config: &ExperimentConfig) -> Result<Vec<MemoryNeed>, TrainError> {
    let (activations, inference) = activation_floats(config)?;
    let (dim, cond) = (config.data.state_dim() as u64, config.data.cond_dim() as u64);
    // A row on the host (f64) and on the device (f32): x₀, x₁, x_t, u_t and the condition.
    let row = (4 * dim + cond) * (8 + 4);
    // Forward activations (f32), as many gradients, and as much again in temporaries.
    let trained = 3 * activations * 4;
    // The batches drawn ahead of their steps on one thread: x_t, u_t, the condition and what
    // the loss projects with per row (f64), a dense `n × n` projector or at most `n` rotation
    // entries.
    let projection = match config.geometry {
        GeometrySection::AffineProxies(_) => dim * dim,
        GeometrySection::RotationBlocks(_) => dim,
    };
    let ahead = DRAWN_AHEAD as u64 * (2 * dim + cond + projection) * 8;
    // RK4 keeps the state and four stages per plan (f64 host, f32 device), and one forward.
    let planned = 6 * dim * (8 + 4) + inference * 4;
    let t = &config.train;
    // Saturating: an absurd value must give an absurd estimate, not wrap around to a small one.
    let times = |count: usize, bytes: u64| (count as u64).saturating_mul(bytes);
    let trajectories =
        times(config.sample.trajectories, times(config.sample.steps.saturating_add(1), dim * 8));
    let mut needs = vec![
        MemoryNeed {
            key: "train.batch_size",
            value: t.batch_size,
            bytes: times(t.batch_size, trained + row + ahead),
        },
        MemoryNeed {
            key: "train.val_size",
            value: t.val_size,
            bytes: times(t.val_size, row + inference * 4),
        },
        MemoryNeed {
            key: "sample.count",
            value: config.sample.count,
            bytes: times(config.sample.count, planned).saturating_add(trajectories),
        },
    ];
    if t.select == Selection::IntegratedScore || t.track_score {
        let plans = t.score_examples.saturating_mul(t.score_draws);
        needs.push(MemoryNeed {
            key: "train.score_examples",
            value: t.score_examples,
            bytes: times(plans, planned),
        });
    }
    // The generated ellipse: its points and their atlas (anchor and basis per point), and the
    // neighbour search's block of distances.
    if let DataSection::Ellipse(ellipse) = &config.data {
        let per_point = (dim + dim * dim + 2 * dim) * 8 + 256 * 8;
        needs.push(MemoryNeed {
            key: "data.count",
            value: ellipse.count,
            bytes: times(ellipse.count, per_point),
        });
    }
    Ok(needs)
}

/// What a run of `config` may use: `limit` when given, else the memory the system reports
/// available (`MemAvailable`); `None` when neither is known.
pub fn budget(limit: Option<u64>) -> Option<(u64, &'static str)> {
    limit
        .map(|l| (l, "--max-memory"))
        .or_else(|| available_bytes().map(|a| (a, "available (MemAvailable)")))
}

fn available_bytes() -> Option<u64> {
    kib_field(&std::fs::read_to_string("/proc/meminfo").ok()?, "MemAvailable:")
}

/// A `Name:  1234 kB` line of a `/proc` file, in bytes.
fn kib_field(text: &str, name: &str) -> Option<u64> {
    let line = text.lines().find(|l| l.starts_with(name))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

/// This process's resident memory now and at its peak so far, in bytes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub struct Resident {
    /// `VmRSS`.
    pub now: u64,
    /// `VmHWM`, the high-water mark.
    pub peak: u64,
}

/// [`Resident`] from `/proc/self/status`; `None` where the kernel does not report it.
pub fn resident() -> Option<Resident> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    Some(Resident { now: kib_field(&status, "VmRSS:")?, peak: kib_field(&status, "VmHWM:")? })
}

/// Refuses `config` when its largest phase would not fit the budget, naming the key that sets
/// that phase's size.
pub fn check(config: &ExperimentConfig, limit: Option<u64>) -> Result<(), TrainError> {
    check_needs(&estimate(config)?, limit)
}

/// Refuses the largest of `needs` when it would not fit the budget, naming its key.
pub fn check_needs(needs: &[MemoryNeed], limit: Option<u64>) -> Result<(), TrainError> {
    let Some((budget, source)) = budget(limit) else { return Ok(()) };
    let Some(peak) = needs.iter().max_by_key(|n| n.bytes) else { return Ok(()) };
    let total = BASELINE_BYTES.saturating_add(peak.bytes);
    if total > budget {
        let gib = |b: u64| b as f64 / f64::from(1u32 << 30);
        return Err(invalid(
            peak.key,
            peak.value,
            &format!(
                "needs about {:.1} GiB at its peak, more than the {:.1} GiB {source}; lower it",
                gib(total),
                gib(budget)
            ),
        ));
    }
    Ok(())
}

/// Parses a `--max-memory` value: bytes, or a number with K, M, G or T (binary units).
pub fn parse_bytes(text: &str) -> Result<u64, String> {
    let text = text.trim();
    let (number, unit) = match text.char_indices().find(|(_, c)| c.is_ascii_alphabetic()) {
        Some((at, _)) => (&text[..at], &text[at..]),
        None => (text, ""),
    };
    let shift = match unit.to_ascii_uppercase().trim_end_matches("IB").trim_end_matches('B') {
        "" => 0,
        "K" => 10,
        "M" => 20,
        "G" => 30,
        "T" => 40,
        other => return Err(format!("unknown unit {other:?} (use K, M, G or T)")),
    };
    let value: f64 = number.trim().parse().map_err(|e| format!("{number:?}: {e}"))?;
    if !(value.is_finite() && value > 0.0) {
        return Err("must be positive".into());
    }
    Ok((value * (1u64 << shift) as f64) as u64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_parse_in_binary_units() {
        assert_eq!(parse_bytes("1024"), Ok(1024));
        assert_eq!(parse_bytes("2G"), Ok(2 << 30));
        assert_eq!(parse_bytes("1.5GiB"), Ok(3 << 29));
        assert_eq!(parse_bytes("512m"), Ok(512 << 20));
        assert!(
            parse_bytes("3X").is_err() && parse_bytes("-1G").is_err() && parse_bytes("G").is_err()
        );
    }

    #[test]
    fn the_paper_configs_fit_and_absurd_sizes_are_named() {
        for name in ["ellipse_msfm.toml", "pusht_msfm.toml", "square_msfm.toml"] {
            let config = ExperimentConfig::load(&msfm_testkit::config(name), &[]).unwrap();
            check(&config, Some(4 << 30)).unwrap_or_else(|e| panic!("{name}: {e}"));
        }
        let square = msfm_testkit::config("square_msfm.toml");
        for (set, key) in [
            ("train.batch_size=200000", "train.batch_size"),
            ("train.val_size=2000000", "train.val_size"),
            ("sample.count=9000000", "sample.count"),
            ("train.batch_size=9223372036854775807", "train.batch_size"),
        ] {
            let config = ExperimentConfig::load(&square, &[set.to_string()]).unwrap();
            let err = check(&config, Some(4 << 30)).unwrap_err().to_string();
            assert!(err.contains(key) && err.contains("--max-memory"), "{set}: {err}");
        }
        let ellipse = ExperimentConfig::load(
            &msfm_testkit::config("ellipse_msfm.toml"),
            &["data.count=4000000000".to_string()],
        )
        .unwrap();
        assert!(check(&ellipse, Some(4 << 30)).unwrap_err().to_string().contains("data.count"));
    }
}
