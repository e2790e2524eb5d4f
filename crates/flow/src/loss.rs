//! The orthogonal loss decomposition (Proposition 1):
//! `‖v − u‖² = ‖P(w − u)‖² + ‖Qu + αr‖²`, the first term learned, the second model-independent.

use burn::tensor::Tensor;
use msfm_geometry::Frames;

use crate::field::apply_projector;

/// Mean over rows of `‖P(w − u)‖²/n`: the parallel loss MSFM regresses.
///
/// # Shapes
/// - `projectors`: `[rows, n, n]`; `w`, `u`: `[rows, n]`; `weights`: `[rows]` (row weights that
///   sum to 1, e.g. `1/rows`, or zero for masked rows)
/// - output: `[1]`
pub fn parallel_loss(projectors: Tensor<3>, w: Tensor<2>, u: Tensor<2>, weights: Tensor<1>) -> Tensor<1> {
    let [_, n] = w.dims();
    let diff = apply_projector(projectors, w - u);
    weighted_mean_square(diff, weights, n)
}

/// Mean over rows of `‖w − u‖²/n`: the FM loss.
///
/// # Shapes
/// - `w`, `u`: `[rows, n]`; `weights`: `[rows]`; output `[1]`
pub fn flow_matching_loss(w: Tensor<2>, u: Tensor<2>, weights: Tensor<1>) -> Tensor<1> {
    let [_, n] = w.dims();
    weighted_mean_square(w - u, weights, n)
}

fn weighted_mean_square(diff: Tensor<2>, weights: Tensor<1>, n: usize) -> Tensor<1> {
    let per_row = diff.powi_scalar(2).sum_dim(1).squeeze_dim::<1>(1);
    (per_row * weights).sum().div_scalar(n as f64)
}

/// Per-row `‖Qu + αr‖²/n`, the normal residual: it depends on the path and the geometry only.
pub fn normal_residual(frames: &Frames, u: &[f64], alpha: &[f64]) -> Vec<f64> {
    let n = frames.dim;
    frames
        .normal_mismatch(u, alpha)
        .chunks(n)
        .map(|row| row.iter().map(|v| v * v).sum::<f64>() / n as f64)
        .collect()
}
