//! The orthogonal loss decomposition (Proposition 1):
//! `‖v − u‖² = ‖P(w − u)‖² + ‖Qu + αr‖²`, the first term learned, the second model-independent.

use burn::tensor::{Int, Tensor, TensorData};

use crate::field::apply_projector;

/// How a batch's squared errors `e_ij` are summed: `Σ_i rows_i Σ_j coordinates_ij e_ij² / n`.
///
/// `rows` sum to 1 for a plain mean over rows. `coordinates` (absent: all ones) carry what a
/// token sequence needs: zero on padded tokens and the canonical ½ on rotation-matrix entries,
/// which makes `½‖ΔM‖²_F` the squared length of a rotation error in the bi-invariant metric.
#[derive(Clone, Debug, PartialEq)]
pub struct LossWeights {
    /// One weight per row.
    pub rows: Vec<f64>,
    /// One weight per coordinate of every row, `rows × n`.
    pub coordinates: Option<Vec<f64>>,
}

impl LossWeights {
    /// The plain mean over `rows` rows.
    pub fn mean(rows: usize) -> Self {
        Self { rows: vec![1.0 / rows as f64; rows], coordinates: None }
    }

    /// Rows of `mask.len() / rows` tokens, each of `token_weights.len()` coordinates weighted
    /// by `token_weights` where the token is valid and by 0 where it pads an episode end. The
    /// sum is divided by the token width and the number of valid tokens, so the value is the
    /// mean weighted squared error per coordinate of a valid token.
    pub fn tokens(rows: usize, mask: &[bool], token_weights: &[f64]) -> Self {
        let valid = mask.iter().filter(|&&m| m).count();
        let n = mask.len() / rows.max(1) * token_weights.len();
        let row_weight =
            if valid == 0 { 0.0 } else { n as f64 / (token_weights.len() * valid) as f64 };
        let coordinates = mask
            .iter()
            .flat_map(|&m| token_weights.iter().map(move |w| if m { *w } else { 0.0 }))
            .collect();
        Self { rows: vec![row_weight; rows], coordinates: Some(coordinates) }
    }

    /// The weighted sum of `errors` (`rows × n`, host side).
    pub fn total(&self, errors: &[f64], n: usize) -> f64 {
        errors
            .chunks(n)
            .enumerate()
            .map(|(i, row)| {
                let sum: f64 = match &self.coordinates {
                    Some(c) => row.iter().zip(&c[i * n..(i + 1) * n]).map(|(e, w)| w * e * e).sum(),
                    None => row.iter().map(|e| e * e).sum(),
                };
                self.rows[i] * sum / n as f64
            })
            .sum()
    }

    /// The weighted mean square of `diff` on the device, `[1]`; `order` permutes the
    /// coordinate weights into the order of `diff`'s columns when the caller rearranged them.
    fn mean_square(&self, diff: Tensor<2>, order: Option<&[usize]>) -> Tensor<1> {
        let [rows, n] = diff.dims();
        let device = diff.device();
        let squares = diff.powi_scalar(2);
        let squares = match &self.coordinates {
            Some(c) => {
                let permuted: Vec<f64> = match order {
                    Some(order) => {
                        (0..rows).flat_map(|i| order.iter().map(move |&j| c[i * n + j])).collect()
                    }
                    None => c.clone(),
                };
                squares * Tensor::<2>::from_data(TensorData::new(permuted, [rows, n]), &device)
            }
            None => squares,
        };
        let per_row = squares.sum_dim(1).squeeze_dim::<1>(1);
        let weights = Tensor::<1>::from_data(TensorData::new(self.rows.clone(), [rows]), &device);
        (per_row * weights).sum().div_scalar(n as f64)
    }
}

/// The parallel loss `‖P(w − u)‖²` MSFM regresses, with `P` a dense projector per row.
///
/// # Shapes
/// - `projectors`: `[rows, n, n]`; `w`, `u`: `[rows, n]`
/// - output: `[1]`
pub fn parallel_loss(
    projectors: Tensor<3>,
    w: Tensor<2>,
    u: Tensor<2>,
    weights: &LossWeights,
) -> Tensor<1> {
    weights.mean_square(apply_projector(projectors, w - u), None)
}

/// The parallel loss on rows whose rotation blocks start at `offsets`: each block's error is
/// projected by `P_R(Δ) = R skew(RᵀΔ) = ½(Δ − RΔᵀR)` (eq. so3_tangent_projector) at the
/// nearest rotation `R` of the current state; the other coordinates are unconstrained.
///
/// # Shapes
/// - `rotations`: `[rows · blocks, 3, 3]`, `R` of every block in row order
/// - `w`, `u`: `[rows, n]`
/// - output: `[1]`
pub fn rotation_parallel_loss(
    rotations: Tensor<3>,
    offsets: &[usize],
    w: Tensor<2>,
    u: Tensor<2>,
    weights: &LossWeights,
) -> Tensor<1> {
    let [rows, n] = w.dims();
    let device = w.device();
    let rotation_columns: Vec<usize> = offsets.iter().flat_map(|&o| o..o + 9).collect();
    let mut constrained = vec![false; n];
    rotation_columns.iter().for_each(|&j| constrained[j] = true);
    let free_columns: Vec<usize> = (0..n).filter(|&j| !constrained[j]).collect();
    let index = |columns: &[usize]| {
        let values: Vec<i64> = columns.iter().map(|&j| j as i64).collect();
        Tensor::<1, Int>::from_data(TensorData::new(values, [columns.len()]), &device)
    };
    let diff = w - u;
    let blocks =
        diff.clone().select(1, index(&rotation_columns)).reshape([rows * offsets.len(), 3, 3]);
    let turned = rotations.clone().matmul(blocks.clone().swap_dims(1, 2)).matmul(rotations);
    let tangent = (blocks - turned).mul_scalar(0.5).reshape([rows, offsets.len() * 9]);
    let projected = Tensor::cat(vec![diff.select(1, index(&free_columns)), tangent], 1);
    let order: Vec<usize> = free_columns.iter().chain(&rotation_columns).copied().collect();
    weights.mean_square(projected, Some(&order))
}

/// The FM loss `‖w − u‖²`.
///
/// # Shapes
/// - `w`, `u`: `[rows, n]`; output `[1]`
pub fn flow_matching_loss(w: Tensor<2>, u: Tensor<2>, weights: &LossWeights) -> Tensor<1> {
    weights.mean_square(w - u, None)
}

/// The normal residual `‖Qu + αr‖²` from each row's mismatch `Qu + αr` (`rows × n`): it
/// depends on the path and the geometry only, never on the network.
pub fn normal_residual(mismatch: &[f64], n: usize, weights: &LossWeights) -> f64 {
    weights.total(mismatch, n)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn token_weights_mask_padding_and_average_over_valid_tokens() {
        // Two rows of two tokens of width 2, the last token padded.
        let weights = LossWeights::tokens(2, &[true, true, true, false], &[1.0, 0.5]);
        let errors = [1.0, 2.0, 1.0, 2.0, 1.0, 2.0, 100.0, 100.0];
        // Each valid token contributes 1 + 0.5·4 = 3 over its 2 coordinates.
        assert!((weights.total(&errors, 4) - 1.5).abs() < 1e-12);
        assert_eq!(LossWeights::tokens(1, &[false], &[1.0]).total(&[5.0], 1), 0.0);
    }
}
