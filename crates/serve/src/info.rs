//! `GET /info`: what a client needs to drive the policy without reading its config.

use msfm_flow::Solver;
use msfm_train::{ActionFormat, Deployed, ExperimentGeometry, Method, ObservationKey};
use serde::Serialize;

use crate::request::OBSERVATION_LIMIT;

/// The sampler, as the server runs it.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct SolverInfo {
    /// The step rule.
    pub rule: String,
    /// Steps per plan.
    pub steps: usize,
    /// The time variable and end point.
    pub grid: String,
    /// Network evaluations per plan.
    pub field_evaluations: usize,
}

/// The body of `GET /info`.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Info {
    /// The msfm that serves.
    pub msfm_version: String,
    /// `data.kind` of the run: ellipse, pusht, square.
    pub task: String,
    /// `fm` or `msfm`.
    pub method: Method,
    /// The bundle served (a checkpoint directory or an exported bundle).
    pub policy: String,
    /// The bundle's content fingerprint (SHA-256 over its manifest's digests).
    pub fingerprint: String,
    /// Training step of the weights.
    pub step: usize,
    /// With epoch batches, the epoch that step completes.
    pub epoch: Option<usize>,
    /// The observation a request sends, keys and widths in order.
    pub observation: Vec<ObservationKey>,
    /// Whether requests also send `previous_observation` (`o_{k−1}`; absent on the first step).
    pub previous_observation: bool,
    /// Steps a plan spans.
    pub horizon: usize,
    /// What `actions` holds, and how many to execute before asking again.
    pub actions: ActionFormat,
    /// What `off_manifold` measures.
    pub off_manifold: &'static str,
    /// The sampler.
    pub solver: SolverInfo,
    /// The most observations one request may carry.
    pub max_batch: usize,
    /// Every observation value must lie in `[−observation_limit, observation_limit]`.
    pub observation_limit: f64,
}

impl Info {
    /// The info of `policy` served from `source` with `solver`.
    pub fn of(policy: &Deployed, solver: &Solver, source: &str, max_batch: usize) -> Self {
        let config = &policy.config;
        Self {
            msfm_version: env!("CARGO_PKG_VERSION").into(),
            task: config.data.kind().into(),
            method: config.experiment.method,
            policy: source.into(),
            fingerprint: policy.manifest.fingerprint(),
            step: policy.manifest.step,
            epoch: policy.manifest.epoch,
            observation: policy.deployment.observation(),
            previous_observation: policy.deployment.uses_previous(),
            horizon: config.data.section().horizon(),
            actions: policy.deployment.actions(),
            off_manifold: match policy.geometry {
                ExperimentGeometry::Proxies(_) => {
                    "off-proxy error ‖Q_i(z − a_i)‖ of the plan's active proxy (normalised units)"
                }
                ExperimentGeometry::Rotations(_) => {
                    "pre-projection rotation deviation √Σ‖M − Π(M)‖²_F over the plan's rotation blocks"
                }
            },
            solver: SolverInfo {
                rule: format!("{:?}", solver.method).to_lowercase(),
                steps: solver.steps,
                grid: format!("{:?}", solver.grid),
                field_evaluations: solver.steps * solver.method.evaluations(),
            },
            max_batch,
            observation_limit: OBSERVATION_LIMIT,
        }
    }
}
