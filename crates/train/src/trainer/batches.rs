//! The host side of a training batch: sources, rows, times and the path through them drawn from
//! the run's seeded RNG, the projectors the parallel loss needs at each `x_t`, draws made ahead
//! of their steps, and the row order of each step (random or by epoch).

use burn::tensor::Device;
use msfm_data::TargetSet;
use msfm_flow::{LossWeights, PathGeometry, PathSample, TrainingPath, normal_residual};
use rand::seq::SliceRandom;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::config::{BatchOrder, Method};
use crate::error::TrainError;
use crate::experiment::Experiment;
use crate::network::RegressionInputs;
use crate::selection::TrainingSearch;
use crate::task::ExperimentGeometry;

/// What the parallel loss projects with, host side.
pub(super) enum Tangent {
    /// FM: nothing, the full error is regressed.
    Full,
    /// Proxies: one dense `n × n` projector per row.
    Dense(Vec<f64>),
    /// SO(3) blocks: the nearest rotation of every block of every row (`rows × blocks × 9`).
    Rotations(Vec<f64>),
}

/// One batch of regression data, host side.
pub(super) struct Batch {
    pub(super) rows: usize,
    pub(super) xt: Vec<f64>,
    pub(super) t: Vec<f64>,
    pub(super) ut: Vec<f64>,
    pub(super) conditions: Vec<f64>,
    pub(super) tangent: Tangent,
    pub(super) weights: LossWeights,
    pub(super) normal: f64,
}

/// A batch's draws and the path through them, before the geometry at its `x_t`.
pub(super) struct Drawn {
    pub(super) rows: usize,
    pub(super) t: Vec<f64>,
    pub(super) path: PathSample,
    pub(super) conditions: Vec<f64>,
    pub(super) cond_dim: usize,
    pub(super) weights: LossWeights,
    pub(super) alpha: Vec<f64>,
}

/// `rows` rows of `source` and their path: sources, then the rows `pick` chooses, then times,
/// all from `rng` in that order (nothing after this takes from `rng`).
pub(super) fn draw_rows(
    exp: &Experiment,
    source: &TargetSet,
    rows: usize,
    rng: &mut ChaCha8Rng,
    pick: impl FnOnce(&mut ChaCha8Rng) -> Vec<usize>,
) -> Result<Drawn, TrainError> {
    let n = exp.dim();
    let x0 = exp.prior.sample(rng, rows);
    let index = pick(rng);
    let t_max = 1.0 - exp.config.train.t_gap;
    let t: Vec<f64> = (0..rows).map(|_| rng.random_range(0.0..t_max)).collect();
    let x1: Vec<f64> = index.iter().flat_map(|&i| source.target(i).to_vec()).collect();
    let conditions: Vec<f64> = index.iter().flat_map(|&i| source.condition(i).to_vec()).collect();
    // Only the affine-compatible path needs the targets' own proxies (training rows only).
    let target_projectors: Option<Vec<f64>> = match (exp.path, &exp.geometry) {
        (TrainingPath::AffineProxy, ExperimentGeometry::Proxies(proxies)) => {
            Some(proxies.projectors_at(&index))
        }
        _ => None,
    };
    let path = exp.path.sample(
        &x0,
        &x1,
        &t,
        n,
        &exp.schedule,
        PathGeometry {
            target_projectors: target_projectors.as_deref(),
            rotation_offsets: exp.geometry.rotation_offsets(),
        },
    )?;
    let weights = exp.loss_weights(source, &index);
    let alpha: Vec<f64> = t.iter().map(|&ti| exp.schedule.alpha(ti)).collect();
    Ok(Drawn { rows, t, path, conditions, cond_dim: source.cond_dim, weights, alpha })
}

/// The proxies active at a drawn batch's `x_t` (and observed conditions) under the sampling
/// selector, for MSFM on proxies; `None` otherwise.
pub(super) fn active_proxies(
    exp: &Experiment,
    selection: Option<&(TrainingSearch, Device)>,
    drawn: &Drawn,
) -> Result<Option<Vec<usize>>, TrainError> {
    let (Method::Msfm, ExperimentGeometry::Proxies(proxies)) =
        (exp.config.experiment.method, &exp.geometry)
    else {
        return Ok(None);
    };
    let (xt, conditions) = (&drawn.path.xt, &drawn.conditions);
    Ok(Some(match selection {
        Some((search, device)) => search.select(proxies, xt, conditions, device)?,
        None => proxies.atlas.select(
            xt,
            (drawn.cond_dim > 0).then_some(conditions.as_slice()),
            proxies.selector,
        )?,
    }))
}

/// The regression batch of `drawn`, with the geometry evaluated at its `x_t` (Algorithm 2: with
/// the sampling selector, never at the target); `active` is what [`active_proxies`] found.
pub(super) fn with_geometry(
    exp: &Experiment,
    drawn: Drawn,
    active: Option<Vec<usize>>,
) -> Result<Batch, TrainError> {
    let n = exp.dim();
    let Drawn { rows, t, path, conditions, weights, alpha, .. } = drawn;
    let (tangent, normal) = match (exp.config.experiment.method, &exp.geometry, active) {
        (Method::Fm, _, _) => (Tangent::Full, 0.0),
        (Method::Msfm, ExperimentGeometry::Proxies(proxies), Some(active)) => {
            // The mismatch through the proxies' bases; only the loss needs their dense projectors.
            let mismatch = proxies.normal_mismatch_at(&path.xt, &active, &path.ut, &alpha)?;
            (
                Tangent::Dense(proxies.projectors_at(&active)),
                normal_residual(&mismatch, n, &weights),
            )
        }
        (Method::Msfm, ExperimentGeometry::Rotations(blocks), _) => {
            let rotations = blocks.rotations(&path.xt)?;
            let mismatch = blocks.normal_mismatch_at(&path.xt, &rotations, &path.ut, &alpha)?;
            (Tangent::Rotations(rotations), normal_residual(&mismatch, n, &weights))
        }
        (Method::Msfm, ExperimentGeometry::Proxies(_), None) => {
            unreachable!("active_proxies selects for MSFM on proxies")
        }
    };
    Ok(Batch { rows, xt: path.xt, t, ut: path.ut, conditions, tangent, weights, normal })
}

/// A regression batch of `rows` rows of `source` ([`draw_rows`]) with its geometry.
pub(super) fn draw_batch(
    exp: &Experiment,
    selection: Option<&(TrainingSearch, Device)>,
    source: &TargetSet,
    rows: usize,
    rng: &mut ChaCha8Rng,
    pick: impl FnOnce(&mut ChaCha8Rng) -> Vec<usize>,
) -> Result<Batch, TrainError> {
    let drawn = draw_rows(exp, source, rows, rng, pick)?;
    let active = active_proxies(exp, selection, &drawn)?;
    with_geometry(exp, drawn, active)
}

/// The batches of `steps`, drawn one after another from a copy of `rng`, each with the RNG as
/// it is after it; the draws stop at the first that fails. Their proxy searches run back to
/// back, after every draw and before the rest of any batch's geometry, whose projectors would
/// push the atlas out of cache between them.
pub(super) fn draw_ahead(
    exp: &Experiment,
    selection: Option<&(TrainingSearch, Device)>,
    indices: &mut BatchIndices,
    steps: std::ops::Range<usize>,
    rng: &ChaCha8Rng,
) -> Vec<Prefetched> {
    let mut rng = rng.clone();
    let mut drawn = Vec::with_capacity(steps.len());
    for step in steps {
        let rows = draw_rows(exp, exp.training(), indices.rows_at(step), &mut rng, |r| {
            indices.at(step, r)
        });
        let failed = rows.is_err();
        drawn.push((step, rows, rng.clone()));
        if failed {
            break;
        }
    }
    let active: Vec<_> = drawn
        .iter()
        .map(|(_, rows, _)| rows.as_ref().ok().map(|rows| active_proxies(exp, selection, rows)))
        .collect();
    drawn
        .into_iter()
        .zip(active)
        .map(|((step, rows, rng), active)| {
            let batch =
                rows.and_then(|rows| with_geometry(exp, rows, active.transpose()?.flatten()));
            Prefetched { step, batch, rng }
        })
        .collect()
}

/// A step's batch drawn before its step, with the RNG as it is after the draw.
pub(super) struct Prefetched {
    pub(super) step: usize,
    pub(super) batch: Result<Batch, TrainError>,
    pub(super) rng: ChaCha8Rng,
}

/// Rows of one training step under the config's batch order.
pub(super) struct BatchIndices {
    pub(super) order: BatchOrder,
    pub(super) rows: usize,
    pub(super) batch: usize,
    pub(super) seed: u64,
    pub(super) epoch: Option<(usize, Vec<usize>)>,
}

/// Seeds each epoch's permutation apart from the sources and times.
pub(super) const EPOCH_SEED_SALT: u64 = 0x0e90_c4ba_7c4e_5eed;

impl BatchIndices {
    /// Steps per epoch: `ceil(rows / batch)`.
    pub(super) fn steps_per_epoch(&self) -> usize {
        self.rows.div_ceil(self.batch)
    }

    /// With epoch batches, the epoch `step` updates complete.
    pub(super) fn epoch_of(&self, step: usize) -> Option<usize> {
        (self.order == BatchOrder::Epochs).then(|| step / self.steps_per_epoch())
    }

    /// Rows in the batch of `step`.
    pub(super) fn rows_at(&self, step: usize) -> usize {
        match self.order {
            BatchOrder::Random => self.batch,
            BatchOrder::Epochs => {
                let within = step % self.steps_per_epoch();
                ((within + 1) * self.batch).min(self.rows) - within * self.batch
            }
        }
    }

    pub(super) fn at(&mut self, step: usize, rng: &mut ChaCha8Rng) -> Vec<usize> {
        match self.order {
            BatchOrder::Random => (0..self.batch).map(|_| rng.random_range(0..self.rows)).collect(),
            BatchOrder::Epochs => {
                let (epoch, within) =
                    (step / self.steps_per_epoch(), step % self.steps_per_epoch());
                if self.epoch.as_ref().is_none_or(|(e, _)| *e != epoch) {
                    // A pure function of (seed, epoch), so a resumed run walks the same order.
                    let mut epoch_rng = ChaCha8Rng::seed_from_u64(self.seed ^ EPOCH_SEED_SALT);
                    epoch_rng.set_stream(epoch as u64);
                    let mut order: Vec<usize> = (0..self.rows).collect();
                    order.shuffle(&mut epoch_rng);
                    self.epoch = Some((epoch, order));
                }
                let order = &self.epoch.as_ref().expect("set above").1;
                order[within * self.batch..((within + 1) * self.batch).min(self.rows)].to_vec()
            }
        }
    }
}

impl Batch {
    pub(super) fn inputs(&self) -> RegressionInputs<'_> {
        RegressionInputs { xt: &self.xt, t: &self.t, conditions: &self.conditions }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn epochs(rows: usize, batch: usize) -> BatchIndices {
        BatchIndices { order: BatchOrder::Epochs, rows, batch, seed: 3, epoch: None }
    }

    #[test]
    fn epoch_batches_cover_every_row_once_and_resume_identically() {
        let (rows, batch) = (1_000, 64);
        let mut walk = epochs(rows, batch);
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let spe = walk.steps_per_epoch();
        assert_eq!(spe, 16);
        let all: Vec<Vec<usize>> = (0..3 * spe).map(|s| walk.at(s, &mut rng)).collect();
        for (s, b) in all.iter().enumerate() {
            assert_eq!(b.len(), walk.rows_at(s));
        }
        for epoch in all.chunks(spe) {
            let mut seen: Vec<usize> = epoch.iter().flatten().copied().collect();
            seen.sort_unstable();
            assert_eq!(seen, (0..rows).collect::<Vec<_>>());
        }
        assert_ne!(all[0], all[spe], "each epoch has its own order");
        // A fresh walker (a resumed run) starting mid-epoch draws the same rows.
        let mut resumed = epochs(rows, batch);
        for (s, rows) in all.iter().enumerate().skip(20) {
            assert_eq!(&resumed.at(s, &mut rng), rows);
        }
    }
}
