//! Turning a config into the pieces a run needs: targets, the proxy atlas, the source
//! distribution, the schedule, the training path and the network.

use std::sync::Arc;

use burn::tensor::Device;
use msfm_data::{EllipseConfig, TargetSet};
use msfm_flow::{ContractionSchedule, TrainingPath};
use msfm_geometry::{AffineProxyAtlas, AtlasConfig, ProxyGeometry, RankRule, Selector};
use msfm_nn::{MlpConfig, init_seeded};
use rand::RngExt;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::config::*;
use crate::error::TrainError;
use crate::network::VelocityNet;

/// The source distribution `p₀`.
#[derive(Clone, Debug)]
pub enum Prior {
    /// Uniform on a box.
    Uniform {
        /// Lower corner.
        low: Vec<f64>,
        /// Upper corner.
        high: Vec<f64>,
    },
    /// `N(0, std² I)` in `dim` dimensions.
    Gaussian {
        /// Dimension.
        dim: usize,
        /// Standard deviation.
        std: f64,
    },
}

impl Prior {
    /// `rows` draws, flattened.
    pub fn sample(&self, rng: &mut ChaCha8Rng, rows: usize) -> Vec<f64> {
        match self {
            Self::Uniform { low, high } => (0..rows)
                .flat_map(|_| low.iter().zip(high).map(|(l, h)| rng.random_range(*l..*h)).collect::<Vec<_>>())
                .collect(),
            Self::Gaussian { dim, std } => (0..rows * dim)
                .map(|_| {
                    let z: f64 = StandardNormal.sample(rng);
                    z * std
                })
                .collect(),
        }
    }
}

/// Everything a run derives from its config.
pub struct Experiment {
    /// The config.
    pub config: ExperimentConfig,
    /// Training targets.
    pub targets: TargetSet,
    /// The atlas with its selector (MSFM's geometry; FM is evaluated against it too).
    pub geometry: ProxyGeometry,
    /// `p₀`.
    pub prior: Prior,
    /// `α`, `q⊥`.
    pub schedule: ContractionSchedule,
    /// Where the regression targets come from.
    pub path: TrainingPath,
}

impl Experiment {
    /// Builds the data, atlas and flow pieces of `config`.
    pub fn build(config: &ExperimentConfig) -> Result<Self, TrainError> {
        let targets = match config.data.kind {
            DataKind::Ellipse => EllipseConfig {
                count: config.data.count,
                phi_start: config.data.phi_start,
                phi_end: config.data.phi_end,
            }
            .generate()?,
        };
        let g = &config.geometry;
        let rank = match (g.rank, g.energy) {
            (Some(r), _) => RankRule::Fixed(r),
            (None, Some(e)) => RankRule::Energy(e),
            (None, None) => unreachable!("validated: one of rank and energy is set"),
        };
        let atlas = AffineProxyAtlas::build(
            targets.targets.clone(),
            targets.dim,
            (targets.cond_dim > 0).then(|| (targets.conditions.clone(), targets.cond_dim)),
            &AtlasConfig { neighbours: g.neighbours, rank, action_weight: g.action_weight },
        )?;
        let selector = match g.selector {
            SelectorKind::NearestAnchor => Selector::NearestAnchor,
            SelectorKind::MinResidual => Selector::MinResidual,
            SelectorKind::Joint => Selector::Joint,
        };
        let prior = match config.prior.kind {
            PriorKind::Uniform => Prior::Uniform { low: config.prior.low.clone(), high: config.prior.high.clone() },
            PriorKind::Gaussian => Prior::Gaussian { dim: targets.dim, std: config.prior.std },
        };
        let schedule = ContractionSchedule::new(config.schedule.alpha0, config.schedule.beta)?;
        let path = match config.path.kind {
            PathKind::Linear => TrainingPath::Linear,
            PathKind::AffineProxy => TrainingPath::AffineProxy,
        };
        Ok(Self {
            config: config.clone(),
            targets,
            geometry: ProxyGeometry { atlas: Arc::new(atlas), selector },
            prior,
            schedule,
            path,
        })
    }

    /// State dimension `n`.
    pub fn dim(&self) -> usize {
        self.targets.dim
    }

    /// The network the config describes, initialised from `seed` on `device` with every
    /// parameter drawn at once (see [`init_seeded`]).
    pub fn init_network(&self, device: &Device, seed: u64) -> Result<VelocityNet, TrainError> {
        let m = &self.config.model;
        match m.kind {
            ModelKind::Mlp => {
                let activation = m.activation.unwrap_or(ActivationKind::Tanh).activation();
                let config = MlpConfig::new(self.dim())
                    .with_cond_dim(self.targets.cond_dim)
                    .with_hidden(m.hidden.clone())
                    .with_activation(activation);
                let net = init_seeded(device, seed, |d| Ok::<_, TrainError>(config.init(d)))?;
                Ok(VelocityNet::Mlp(net))
            }
            ModelKind::Unet => {
                let config = m.unet_config(self.dim(), self.targets.cond_dim)?;
                let net = init_seeded(device, seed, |d| config.init(d)).map_err(|e| TrainError::Config {
                    key: "model".into(),
                    value: String::new(),
                    reason: e.to_string(),
                })?;
                Ok(VelocityNet::Unet(net))
            }
        }
    }
}
