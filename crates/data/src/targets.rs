//! The training targets of an experiment as flat f64 rows.

/// `count` target rows of `dim` values, with the condition observed with each row (if any).
#[derive(Clone, Debug, PartialEq)]
pub struct TargetSet {
    /// Row dimension.
    pub dim: usize,
    /// `count × dim` targets `x₁`.
    pub targets: Vec<f64>,
    /// `count × cond_dim` conditions, empty when `cond_dim == 0`.
    pub conditions: Vec<f64>,
    /// Condition dimension.
    pub cond_dim: usize,
    /// Rows that are token sequences with padding: one validity flag per token of every row
    /// (`false` past an episode end, excluded from every loss). Empty when every value counts.
    pub mask: Vec<bool>,
}

impl TargetSet {
    /// Number of rows.
    pub fn len(&self) -> usize {
        self.targets.len() / self.dim
    }

    /// Whether there are no rows.
    pub fn is_empty(&self) -> bool {
        self.targets.is_empty()
    }

    /// Row `i`.
    pub fn target(&self, i: usize) -> &[f64] {
        &self.targets[i * self.dim..(i + 1) * self.dim]
    }

    /// Token validity flags of row `i` (empty without a mask).
    pub fn row_mask(&self, i: usize) -> &[bool] {
        let per_row = self.mask.len() / self.len().max(1);
        &self.mask[i * per_row..(i + 1) * per_row]
    }

    /// Condition of row `i` (empty without conditions).
    pub fn condition(&self, i: usize) -> &[f64] {
        &self.conditions[i * self.cond_dim..(i + 1) * self.cond_dim]
    }
}
