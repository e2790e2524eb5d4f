//! Principal directions of a set of difference vectors: the local PCA of the affine proxies
//! (Algorithm 1) and the key tree's splitting directions.

use nalgebra::{DMatrix, SymmetricEigen};

/// The left singular vectors of `columns` (`n × m`), from the eigenvectors of `columns·columnsᵀ`:
/// the squared singular values in decreasing order (negative rounding clamped to 0) and the
/// directions in that order, `n` values each, concatenated.
pub(crate) fn leading_directions(columns: &DMatrix<f64>) -> (Vec<f64>, Vec<f64>) {
    let eigen = SymmetricEigen::new(columns * columns.transpose());
    let mut order: Vec<usize> = (0..columns.nrows()).collect();
    order.sort_by(|&a, &b| eigen.eigenvalues[b].total_cmp(&eigen.eigenvalues[a]));
    let energies = order.iter().map(|&k| eigen.eigenvalues[k].max(0.0)).collect();
    let directions = order
        .iter()
        .flat_map(|&k| eigen.eigenvectors.column(k).iter().copied().collect::<Vec<_>>())
        .collect();
    (energies, directions)
}
