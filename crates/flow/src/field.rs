//! Sampling fields in the unified notation: FM integrates `w_θ` itself; MSFM integrates
//! `v(t, x) = P(x) w_θ(t, x) − α(t) r(x)` with `(P, r)` from a known manifold or the active proxy.
//!
//! Fields and solver state live on the host in f64; only `w_θ` runs on the device. An f32 state
//! stagnates once `h·(1 − t)·‖v‖` falls below half an ulp of `x` (about 1e-7 at `‖x‖ = 2`): in a
//! 2,000-step log-time solve the increments vanish and the off-proxy error stalls at 1.7e-5
//! instead of decaying to `δ‖r₀‖` (measured in this crate's tests before the state moved to f64).

use burn::tensor::Tensor;
use msfm_geometry::Geometry;

use crate::error::FlowError;
use crate::schedule::{ContractionSchedule, time_from_log};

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
    geometry: &'g dyn Geometry,
    schedule: ContractionSchedule,
    conditions: Option<Vec<f64>>,
}

impl<'g, N: Network> ManifoldStableField<'g, N> {
    /// `conditions` (rows × width) are the fixed observations the geometry's selector may use.
    pub fn new(
        network: N,
        geometry: &'g dyn Geometry,
        schedule: ContractionSchedule,
        conditions: Option<Vec<f64>>,
    ) -> Self {
        Self { network, geometry, schedule, conditions }
    }

    fn eval(&self, t: f64, x: &[f64], c: f64, a: f64) -> Result<Vec<f64>, FlowError> {
        Ok(self.geometry.velocity(x, self.conditions.as_deref(), &self.network.evaluate(x, t)?, c, a)?)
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
