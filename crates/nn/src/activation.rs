//! The activations the paper's networks use, selectable from a config.

use burn::tensor::{Tensor, activation};
use serde::{Deserialize, Serialize};

/// A pointwise activation (`model.activation` in a config). Burn's own `Activation` enum lacks
/// SiLU and Mish, hence this one.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Activation {
    /// `tanh(x)`.
    Tanh,
    /// `x·σ(x)`.
    Silu,
    /// `x·tanh(softplus(x))`.
    Mish,
    /// `x` for `x > 0`, `eˣ − 1` otherwise.
    Elu,
}

impl Activation {
    /// Applies the activation elementwise.
    ///
    /// # Shapes
    /// - input and output: any shape
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        match self {
            Self::Tanh => x.tanh(),
            Self::Silu => activation::silu(x),
            Self::Mish => activation::mish(x),
            Self::Elu => activation::elu(x, 1.0),
        }
    }
}
