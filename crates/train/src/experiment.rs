//! Turning a config into the pieces a run needs: the task (targets, splits, decoding), its
//! geometry, the source distribution, the schedule, the training path and the network.

use std::path::Path;

use burn::tensor::Device;
use msfm_data::TargetSet;
use msfm_flow::tensor::matrix;
use msfm_flow::{ContractionSchedule, LossWeights, Solver, StepRule, TrainingPath};
use msfm_nn::{HostUnet, MlpConfig, init_seeded};
use rand::RngExt;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::config::{
    ExperimentConfig, GeometrySection, ModelSection, PriorSection, Split, invalid,
};
use crate::error::TrainError;
use crate::network::VelocityNet;
use crate::task::{ExperimentGeometry, Task};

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
    /// The source distribution `config.prior` describes.
    pub fn of(config: &ExperimentConfig) -> Self {
        match &config.prior {
            PriorSection::Uniform(u) => Self::Uniform { low: u.low.clone(), high: u.high.clone() },
            PriorSection::Gaussian(g) => {
                Self::Gaussian { dim: config.data.state_dim(), std: g.std }
            }
        }
    }

    /// `rows` draws, flattened.
    pub fn sample(&self, rng: &mut ChaCha8Rng, rows: usize) -> Vec<f64> {
        match self {
            Self::Uniform { low, high } => (0..rows)
                .flat_map(|_| {
                    low.iter().zip(high).map(|(l, h)| rng.random_range(*l..*h)).collect::<Vec<_>>()
                })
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
    /// The dataset: its rows, splits, decoding and metrics.
    pub task: Box<dyn Task>,
    /// MSFM's geometry (FM is evaluated against it too).
    pub geometry: ExperimentGeometry,
    /// Seconds spent building the atlas (0 when read from the cache).
    pub atlas_seconds: f64,
    /// `p₀`.
    pub prior: Prior,
    /// `α`, `q⊥`.
    pub schedule: ContractionSchedule,
    /// Where the regression targets come from.
    pub path: TrainingPath,
}

impl Experiment {
    /// Builds the data, atlas and flow pieces of `config`. With `cache_dir` the atlas is read
    /// from `cache_dir/atlas.bin` when that was built from the same data and geometry config,
    /// and written there otherwise.
    pub fn build(config: &ExperimentConfig, cache_dir: Option<&Path>) -> Result<Self, TrainError> {
        let task = config.data.section().load(config)?;
        // Empty demos or masks can leave a split with nothing to draw from.
        for (split, rows) in
            [("training", task.training().len()), ("validation", task.validation().len())]
        {
            if rows == 0 {
                return Err(invalid(
                    "data",
                    config.data.kind(),
                    &format!("the {split} split holds no samples (empty episodes or demos?)"),
                ));
            }
        }
        let (geometry, atlas_seconds) = task.geometry(&config.geometry, cache_dir)?;
        let prior = Prior::of(config);
        let schedule = ContractionSchedule::new(config.schedule.alpha0, config.schedule.beta)?;
        Ok(Self {
            config: config.clone(),
            task,
            geometry,
            atlas_seconds,
            prior,
            schedule,
            path: config.path.kind,
        })
    }

    /// What `msfm inspect` prints: data, splits, normalisation and the geometry's statistics.
    pub fn summary(&self) -> serde_json::Value {
        let mut summary = serde_json::json!({
            "data": self.config.data.kind(),
            "state_dim": self.dim(),
            "cond_dim": self.training().cond_dim,
            "training_rows": self.training().len(),
        });
        match (&self.geometry, &self.config.geometry) {
            (ExperimentGeometry::Proxies(proxies), GeometrySection::AffineProxies(g)) => {
                let ranks = proxies.atlas.rank_statistics();
                summary["atlas"] = serde_json::json!({
                    "anchors": proxies.atlas.len(),
                    "neighbours": g.neighbours,
                    "energy": g.energy,
                    "rank": g.rank,
                    "action_weight": g.action_weight,
                    "selector": g.selector,
                    "retained_dim": {"min": ranks.min, "median": ranks.median, "mean": ranks.mean, "max": ranks.max,
                                     "histogram": ranks.histogram},
                    "build_seconds": self.atlas_seconds,
                });
            }
            (geometry, _) => {
                let offsets = geometry.rotation_offsets();
                let stride = offsets.get(1).zip(offsets.first()).map_or(0, |(b, a)| b - a);
                summary["geometry"] = serde_json::json!({
                    "kind": "rotation_blocks",
                    "blocks_per_row": offsets.len(),
                    "offsets": format!("{stride}j + {}, j = 0..{}", offsets.first().copied().unwrap_or(0), offsets.len()),
                });
            }
        }
        if let (Some(summary), serde_json::Value::Object(task)) =
            (summary.as_object_mut(), self.task.summary())
        {
            summary.extend(task);
        }
        summary
    }

    /// How the squared errors of rows `index` of `source` are weighted (the task decides).
    pub fn loss_weights(&self, source: &TargetSet, index: &[usize]) -> LossWeights {
        self.task.loss_weights(source, index)
    }

    /// The solver the method prescribes: MSFM in log time to `1 − δ`, FM uniformly in `t` to
    /// `1 − δ` (`δ = 0`: to `t = 1`).
    pub fn solver(&self, steps: usize, rule: StepRule, delta: f64) -> Result<Solver, TrainError> {
        Ok(Solver::new(rule, steps, self.config.experiment.method.time_grid(delta))?)
    }

    /// Integrates plans from the sources `x0` with the method's field, each row with its
    /// (normalised) condition; `observe` sees every solver state.
    pub fn plan(
        &self,
        network: &VelocityNet,
        x0: Vec<f64>,
        conditions: Option<Vec<f64>>,
        solver: &Solver,
        device: &Device,
        observe: impl FnMut(usize, f64, &[f64]),
    ) -> Result<Vec<f64>, TrainError> {
        // Weights that change between calls (the score during training) get a fresh host copy.
        let host = network.host_copy(device);
        let flow = Flow {
            config: &self.config,
            network,
            host: host.as_ref(),
            geometry: &self.geometry,
            schedule: self.schedule,
            device,
        };
        flow.integrate(x0, conditions, solver, observe)
    }

    /// The training rows (normalised for demonstration data).
    pub fn training(&self) -> &TargetSet {
        self.task.training()
    }

    /// The rows validation draws from: the validation split, or the training targets.
    pub fn validation_rows(&self) -> &TargetSet {
        self.task.validation()
    }

    /// State dimension `n`.
    pub fn dim(&self) -> usize {
        self.training().dim
    }

    /// The network the config describes, initialised from `seed` on `device` (see
    /// [`init_network`]).
    pub fn init_network(&self, device: &Device, seed: u64) -> Result<VelocityNet, TrainError> {
        init_network(&self.config, device, seed)
    }

    /// Writes each split's normalised rows as `.npy` arrays into `dir` (`msfm inspect --rows`), so
    /// another framework trains on exactly these rows, and returns what it wrote, split by split:
    /// file name and shape.
    pub fn write_rows(&self, dir: &Path) -> Result<serde_json::Value, TrainError> {
        fn save<T: msfm_data::npy::NpyElement>(
            dir: &Path,
            file: String,
            shape: [usize; 2],
            values: &[T],
            files: &mut serde_json::Map<String, serde_json::Value>,
        ) -> Result<(), TrainError> {
            msfm_data::npy::write_npy(&dir.join(&file), &shape, values)?;
            files.insert(file, serde_json::json!(shape));
            Ok(())
        }
        std::fs::create_dir_all(dir).map_err(|e| TrainError::io(dir, e))?;
        let mut written = serde_json::Map::new();
        // The rows the flow trains and validates on; a test split where the data has one (Square
        // has none and says so, which here only means there is nothing more to write).
        let test = self.task.split(Split::Test).ok().flatten().map(|rows| &rows.normalized);
        let splits = [
            ("train", Some(self.task.training())),
            ("val", Some(self.task.validation())),
            ("test", test),
        ];
        for (name, set) in splits {
            let Some(set) = set else { continue };
            let mut files = serde_json::Map::new();
            let f32s = |values: &[f64]| values.iter().map(|&v| v as f32).collect::<Vec<_>>();
            save(
                dir,
                format!("{name}_targets.npy"),
                [set.len(), set.dim],
                &f32s(&set.targets),
                &mut files,
            )?;
            if set.cond_dim > 0 {
                save(
                    dir,
                    format!("{name}_conditions.npy"),
                    [set.len(), set.cond_dim],
                    &f32s(&set.conditions),
                    &mut files,
                )?;
            }
            if !set.mask.is_empty() {
                let mask: Vec<u8> = set.mask.iter().map(|&m| u8::from(m)).collect();
                save(
                    dir,
                    format!("{name}_mask.npy"),
                    [set.len(), mask.len() / set.len().max(1)],
                    &mask,
                    &mut files,
                )?;
            }
            written.insert(name.to_string(), files.into());
        }
        Ok(written.into())
    }
}

/// What integrating plans needs: the method's field over a network, a geometry and a schedule.
pub(crate) struct Flow<'a> {
    pub config: &'a ExperimentConfig,
    pub network: &'a VelocityNet,
    /// `network`'s host copy, on a CPU device ([`VelocityNet::host_copy`]).
    pub host: Option<&'a HostUnet>,
    pub geometry: &'a ExperimentGeometry,
    pub schedule: ContractionSchedule,
    pub device: &'a Device,
}

impl Flow<'_> {
    /// Integrates plans from the sources `x0`, each row with its (normalised) condition;
    /// `observe` sees every solver state.
    pub fn integrate(
        &self,
        x0: Vec<f64>,
        conditions: Option<Vec<f64>>,
        solver: &Solver,
        observe: impl FnMut(usize, f64, &[f64]),
    ) -> Result<Vec<f64>, TrainError> {
        let (n, width) = (self.config.data.state_dim(), self.config.data.cond_dim());
        let rows = x0.len() / n;
        let cond_tensor = conditions.as_ref().map(|c| matrix(c, rows, width, self.device));
        let planner = self.network.planner(n, cond_tensor, self.device, self.host)?;
        let method = self.config.experiment.method;
        let geometry = self.geometry.as_dyn();
        let field_of = |network, block: std::ops::Range<usize>| {
            let conditions =
                conditions.as_ref().map(|all| all[block.start * width..block.end * width].to_vec());
            method.field(network, geometry, self.schedule, conditions)
        };
        Ok(planner.integrate(solver, x0, field_of, observe)?)
    }
}

/// The network `config` describes, initialised from `seed` on `device` with every parameter
/// drawn at once (see [`init_seeded`]).
pub fn init_network(
    config: &ExperimentConfig,
    device: &Device,
    seed: u64,
) -> Result<VelocityNet, TrainError> {
    let (state_dim, cond_dim) = (config.data.state_dim(), config.data.cond_dim());
    match &config.model {
        ModelSection::Mlp(m) => {
            let mlp = MlpConfig::new(state_dim)
                .with_cond_dim(cond_dim)
                .with_hidden(m.hidden.clone())
                .with_activation(m.activation);
            let net = init_seeded(device, seed, |d| Ok::<_, TrainError>(mlp.init(d)))?;
            Ok(VelocityNet::Mlp(net))
        }
        ModelSection::Unet(u) => {
            let unet = u.unet_config(state_dim, cond_dim)?;
            let net =
                init_seeded(device, seed, |d| unet.init(d)).map_err(|e| TrainError::Config {
                    key: "model".into(),
                    value: String::new(),
                    reason: e.to_string(),
                })?;
            Ok(VelocityNet::Unet(net))
        }
    }
}
