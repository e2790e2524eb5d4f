//! A fully connected velocity network `w_θ(x, t, c)` on the concatenation `[x, t, c]`.

use burn::config::Config;
use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::{Device, Tensor};

use crate::activation::Activation;

/// Configuration of [`Mlp`].
#[derive(Config, Debug)]
pub struct MlpConfig {
    /// State dimension `n` (also the output dimension).
    pub state_dim: usize,
    /// Condition dimension (0 for unconditional fields).
    #[config(default = 0)]
    pub cond_dim: usize,
    /// Hidden layer widths.
    #[config(default = "vec![64, 64]")]
    pub hidden: Vec<usize>,
    /// Hidden activation.
    #[config(default = "Activation::Tanh")]
    pub activation: Activation,
}

/// Linear layers with an activation between them; the time enters as one extra input.
#[derive(Module, Debug)]
pub struct Mlp {
    layers: Vec<Linear>,
    #[module(skip)]
    activation: Activation,
}

impl MlpConfig {
    /// Floats one sample's forward pass keeps alive (every layer's input, pre-activation and
    /// output), for memory estimates.
    pub fn activation_floats(&self) -> usize {
        let input = self.state_dim + self.cond_dim + 1;
        input + self.hidden.iter().map(|h| 2 * h).sum::<usize>() + self.state_dim
    }

    /// Floats one sample's inference pass holds at its peak: the widest layer's input and
    /// output.
    pub fn inference_floats(&self) -> usize {
        let widths: Vec<usize> = std::iter::once(self.state_dim + self.cond_dim + 1)
            .chain(self.hidden.iter().copied())
            .chain([self.state_dim])
            .collect();
        widths.windows(2).map(|w| w[0] + 2 * w[1]).max().unwrap_or(0)
    }

    /// Builds the network on `device`.
    pub fn init(&self, device: &Device) -> Mlp {
        let mut widths = vec![self.state_dim + 1 + self.cond_dim];
        widths.extend(&self.hidden);
        widths.push(self.state_dim);
        let layers =
            widths.windows(2).map(|w| LinearConfig::new(w[0], w[1]).init(device)).collect();
        Mlp { layers, activation: self.activation }
    }
}

impl Mlp {
    /// `w_θ(x, t, c)`.
    ///
    /// # Shapes
    /// - `x`: `[batch, n]`, `t`: `[batch, 1]`, `cond`: `[batch, cond_dim]` (if any)
    /// - output: `[batch, n]`
    pub fn forward(&self, x: Tensor<2>, t: Tensor<2>, cond: Option<Tensor<2>>) -> Tensor<2> {
        let mut inputs = vec![x, t];
        inputs.extend(cond);
        let mut h = Tensor::cat(inputs, 1);
        let last = self.layers.len() - 1;
        for (i, layer) in self.layers.iter().enumerate() {
            h = layer.forward(h);
            if i < last {
                h = self.activation.forward(h);
            }
        }
        h
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ellipse_network_has_the_papers_parameter_count() {
        let device = msfm_testkit::device();
        let mlp = MlpConfig::new(2).init(&device);
        assert_eq!(mlp.num_params(), 4_546);
        let out = mlp.forward(Tensor::zeros([5, 2], &device), Tensor::ones([5, 1], &device), None);
        assert_eq!(out.dims(), [5, 2]);
    }
}
