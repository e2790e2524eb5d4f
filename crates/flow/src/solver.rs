//! Fixed-step ODE solvers (Euler, midpoint, RK4) in flow time `t` or log time `τ = −log(1 − t)`.

use serde::{Deserialize, Serialize};

use crate::error::FlowError;
use crate::field::VelocityField;
use crate::schedule::{TimeGrid, log_time};

/// The one-step rule (`sample.method` in a config).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StepRule {
    /// Forward Euler (1 evaluation per step).
    Euler,
    /// Explicit midpoint (2 evaluations per step).
    Midpoint,
    /// Classical fourth-order Runge–Kutta (4 evaluations per step).
    Rk4,
}

impl StepRule {
    /// Field evaluations per step.
    pub fn evaluations(&self) -> usize {
        match self {
            Self::Euler => 1,
            Self::Midpoint => 2,
            Self::Rk4 => 4,
        }
    }
}

/// A fixed-step integrator.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Solver {
    /// Step rule.
    pub method: StepRule,
    /// Number of steps.
    pub steps: usize,
    /// Time variable and end point.
    pub grid: TimeGrid,
}

impl Solver {
    /// Validated solver.
    pub fn new(method: StepRule, steps: usize, grid: TimeGrid) -> Result<Self, FlowError> {
        if steps == 0 {
            return Err(FlowError::Solver { name: "steps", value: 0.0 });
        }
        match grid {
            TimeGrid::Flow { end } if !(end > 0.0 && end <= 1.0) => {
                Err(FlowError::Solver { name: "end", value: end })
            }
            TimeGrid::Log { delta } if !(delta > 0.0 && delta < 1.0) => {
                Err(FlowError::Solver { name: "delta", value: delta })
            }
            _ => Ok(Self { method, steps, grid }),
        }
    }

    /// Integrates `rows × n` states from `x0`, calling `observe(step, s, x)` at the start and
    /// after every step (`s` in the grid's own variable) so callers can record trajectories.
    pub fn integrate(
        &self,
        field: &dyn VelocityField,
        x0: Vec<f64>,
        mut observe: impl FnMut(usize, f64, &[f64]),
    ) -> Result<Vec<f64>, FlowError> {
        let (end, log) = match self.grid {
            TimeGrid::Flow { end } => (end, false),
            TimeGrid::Log { delta } => (log_time(1.0 - delta), true),
        };
        let f = |s: f64, x: &[f64]| {
            if log { field.log_time_velocity(s, x) } else { field.velocity(s, x) }
        };
        let axpy = |x: &[f64], k: &[f64], a: f64| -> Vec<f64> {
            x.iter().zip(k).map(|(x, k)| x + a * k).collect()
        };
        let h = end / self.steps as f64;
        let mut x = x0;
        observe(0, 0.0, &x);
        for step in 0..self.steps {
            let s = step as f64 * h;
            x = match self.method {
                StepRule::Euler => axpy(&x, &f(s, &x)?, h),
                StepRule::Midpoint => {
                    let k1 = f(s, &x)?;
                    axpy(&x, &f(s + h / 2.0, &axpy(&x, &k1, h / 2.0))?, h)
                }
                StepRule::Rk4 => {
                    let k1 = f(s, &x)?;
                    let k2 = f(s + h / 2.0, &axpy(&x, &k1, h / 2.0))?;
                    let k3 = f(s + h / 2.0, &axpy(&x, &k2, h / 2.0))?;
                    let k4 = f(s + h, &axpy(&x, &k3, h))?;
                    let mut next = x;
                    for i in 0..next.len() {
                        next[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
                    }
                    next
                }
            };
            observe(step + 1, s + h, &x);
        }
        Ok(x)
    }
}
