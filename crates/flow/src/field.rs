//! Sampling fields in the unified notation: FM integrates `w_θ` itself; MSFM integrates
//! `v(t, x) = P(x) w_θ(t, x) − α(t) r(x)` with `(P, r)` from a known manifold or the active proxy.
//!
//! Fields and solver state live on the host in f64; only `w_θ` runs on the device. An f32 state
//! stagnates once `h·(1 − t)·‖v‖` falls below half an ulp of `x` (about 1e-7 at `‖x‖ = 2`): in a
//! 2,000-step log-time solve the increments vanish and the off-proxy error stalls at 1.7e-5
//! instead of decaying to `δ‖r₀‖` (measured in this crate's tests before the state moved to f64).

use burn::tensor::Tensor;
use msfm_geometry::{Geometry, PlanGeometry};
use serde::{Deserialize, Serialize};

use crate::error::FlowError;
use crate::schedule::TimeGrid;
use crate::schedule::{ContractionSchedule, time_from_log};

/// FM or MSFM (`experiment.method` in a config): which field is sampled, on which time grid.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// Plain flow matching: regress `w_θ` on `u_t`, integrate `w_θ` in `t`.
    Fm,
    /// Manifold-stable flow matching: regress `P(w_θ − u_t)`, integrate `Pw_θ − αr` in log time.
    Msfm,
}

impl Method {
    /// The grid the method integrates on: MSFM uniformly in log time to `t = 1 − δ`, FM
    /// uniformly in `t` to `1 − δ` (`δ = 0`: to `t = 1`).
    pub fn time_grid(self, delta: f64) -> TimeGrid {
        match self {
            Self::Msfm => TimeGrid::Log { delta },
            Self::Fm => TimeGrid::Flow { end: 1.0 - delta },
        }
    }

    /// The sampling field: `w_θ` for FM, `P w_θ − α r` over `geometry` for MSFM.
    pub fn field<'g, N: Network + 'g>(
        self,
        network: N,
        geometry: &'g dyn Geometry,
        schedule: ContractionSchedule,
        conditions: Option<Vec<f64>>,
    ) -> Result<Box<dyn VelocityField + 'g>, FlowError> {
        Ok(match self {
            Self::Msfm => {
                Box::new(ManifoldStableField::new(network, geometry, schedule, conditions)?)
            }
            Self::Fm => Box::new(FlowMatchingField::new(network)),
        })
    }
}

/// `P v` row by row, on tensors (the training loss).
///
/// # Shapes
/// - `projectors`: `[rows, n, n]`
/// - `v`: `[rows, n]`
/// - output: `[rows, n]`
pub fn apply_projector(projectors: Tensor<3>, v: Tensor<2>) -> Tensor<2> {
    projectors.matmul(v.unsqueeze_dim::<3>(2)).squeeze_dim::<2>(2)
}

/// The network `w_θ(x, t)` as the solvers see it: host rows in, host rows out.
pub trait Network {
    /// `w_θ(x, t)` for `rows × n` states.
    fn evaluate(&self, x: &[f64], t: f64) -> Result<Vec<f64>, FlowError>;
}

impl<F: Fn(&[f64], f64) -> Result<Vec<f64>, FlowError>> Network for F {
    fn evaluate(&self, x: &[f64], t: f64) -> Result<Vec<f64>, FlowError> {
        self(x, t)
    }
}

/// A velocity field the solvers integrate.
pub trait VelocityField {
    /// `v(t, x)` for `rows × n` states.
    fn velocity(&self, t: f64, x: &[f64]) -> Result<Vec<f64>, FlowError>;

    /// `dx/dτ = (1 − t) v(t, x)` at log time `τ = −log(1 − t)`. Fields with a singular rate
    /// override this so that `α(t)` is never formed.
    fn log_time_velocity(&self, tau: f64, x: &[f64]) -> Result<Vec<f64>, FlowError> {
        let t = time_from_log(tau);
        Ok(self.velocity(t, x)?.into_iter().map(|v| v * (1.0 - t)).collect())
    }
}

/// The FM field: the network output itself.
pub struct FlowMatchingField<N> {
    network: N,
}

impl<N: Network> FlowMatchingField<N> {
    /// Wraps `w_θ`.
    pub fn new(network: N) -> Self {
        Self { network }
    }
}

impl<N: Network> VelocityField for FlowMatchingField<N> {
    fn velocity(&self, t: f64, x: &[f64]) -> Result<Vec<f64>, FlowError> {
        self.network.evaluate(x, t)
    }
}

/// The MSFM field over a geometry, with the frame evaluated at the current state.
pub struct ManifoldStableField<'g, N> {
    network: N,
    geometry: Box<dyn PlanGeometry + 'g>,
    schedule: ContractionSchedule,
}

impl<'g, N: Network> ManifoldStableField<'g, N> {
    /// `conditions` (rows × width) are the fixed observations the geometry's selector may use;
    /// they hold for the whole plan, so the geometry prepares them once (see [`Geometry::plan`]).
    pub fn new(
        network: N,
        geometry: &'g dyn Geometry,
        schedule: ContractionSchedule,
        conditions: Option<Vec<f64>>,
    ) -> Result<Self, FlowError> {
        Ok(Self { network, geometry: geometry.plan(conditions)?, schedule })
    }

    fn eval(&self, t: f64, x: &[f64], c: f64, a: f64) -> Result<Vec<f64>, FlowError> {
        Ok(self.geometry.velocity(x, &self.network.evaluate(x, t)?, c, a)?)
    }
}

impl<N: Network> VelocityField for ManifoldStableField<'_, N> {
    fn velocity(&self, t: f64, x: &[f64]) -> Result<Vec<f64>, FlowError> {
        self.eval(t, x, 1.0, self.schedule.alpha(t))
    }

    fn log_time_velocity(&self, tau: f64, x: &[f64]) -> Result<Vec<f64>, FlowError> {
        let t = time_from_log(tau);
        self.eval(t, x, 1.0 - t, self.schedule.scaled_alpha(tau))
    }
}
