//! The U-Net's layers on channels-last sequences `[batch, length, channels]`, each one matrix
//! product over the whole batch.
//!
//! Burn's CPU convolutions run one small GEMM per sample (and more in the backward pass); at
//! the U-Net's lengths (2 to 64) and batch 256 that per-sample overhead dominates. Here the
//! taps are gathered into `[batch·length, k·C_in]` once and multiplied by the flattened kernel,
//! so the forward and backward passes are a few large GEMMs. Parameters stay in Burn's modules
//! and PyTorch's layouts (`Conv1d [out, in, k]`, `ConvTranspose1d [in, out, k]`), so the
//! checkpoints and the safetensors export do not depend on this choice.

use std::collections::HashMap;

use burn::module::ParamId;
use burn::nn::GroupNorm;
use burn::nn::conv::{Conv1d, ConvTranspose1d};
use burn::tensor::Tensor;
use burn::tensor::ops::PadMode;

/// Convolution kernels flattened for the matrix products below, prepared once for a network
/// whose weights no longer change (sampling): rearranging every kernel at each of a plan's 80
/// evaluations cost as much as the batch-1 convolutions themselves.
///
/// Valid only for the weights it was made from (parameters are looked up by id).
#[derive(Clone, Debug, Default)]
pub struct InferenceKernels {
    kernels: HashMap<ParamId, Vec<Tensor<2>>>,
}

impl InferenceKernels {
    /// Number of prepared convolutions.
    pub fn len(&self) -> usize {
        self.kernels.len()
    }

    /// Whether none are prepared.
    pub fn is_empty(&self) -> bool {
        self.kernels.is_empty()
    }

    pub(crate) fn add_conv(&mut self, conv: &Conv1d) {
        self.kernels.insert(conv.weight.id, vec![flatten_kernel(conv.weight.val())]);
    }

    pub(crate) fn add_transposed(&mut self, conv: &ConvTranspose1d) {
        self.kernels.insert(conv.weight.id, transposed_kernels(conv).to_vec());
    }
}

/// Where the layers get their flattened kernels: from the live weights (training, so the
/// rearrangement is part of the autodiff graph) or from [`InferenceKernels`].
#[derive(Clone, Copy)]
pub(crate) enum Kernels<'a> {
    Live,
    Prepared(&'a InferenceKernels),
}

impl Kernels<'_> {
    fn prepared(&self, id: ParamId) -> Option<&Vec<Tensor<2>>> {
        match self {
            Self::Live => None,
            Self::Prepared(k) => k.kernels.get(&id),
        }
    }

    fn conv(&self, conv: &Conv1d) -> Tensor<2> {
        match self.prepared(conv.weight.id) {
            Some(k) => k[0].clone(),
            None => flatten_kernel(conv.weight.val()),
        }
    }

    fn transposed(&self, conv: &ConvTranspose1d) -> [Tensor<2>; 2] {
        match self.prepared(conv.weight.id) {
            Some(k) => [k[0].clone(), k[1].clone()],
            None => transposed_kernels(conv),
        }
    }
}

/// Zero-pads the length axis by `before` and `after`.
fn pad_length(x: Tensor<3>, before: usize, after: usize) -> Tensor<3> {
    x.pad([(0, 0), (before, after), (0, 0)], PadMode::Constant(0.0))
}

/// `Σ_j taps[j] · W_j + b`: the taps (each `[batch, length, C_in]`) side by side times the
/// `[k·C_in, C_out]` kernel, tap-major.
fn taps_times_kernel(taps: Vec<Tensor<3>>, kernel: Tensor<2>, bias: Option<Tensor<1>>) -> Tensor<3> {
    let [batch, length, _] = taps[0].dims();
    let columns = if taps.len() == 1 { taps.into_iter().next().expect("one tap") } else { Tensor::cat(taps, 2) };
    let width = columns.dims()[2];
    let out_channels = kernel.dims()[1];
    let y = columns.reshape([batch * length, width]).matmul(kernel);
    let y = match bias {
        Some(b) => y + b.reshape([1, out_channels]),
        None => y,
    };
    y.reshape([batch, length, out_channels])
}

/// `[out, in, k]` → `[k·in, out]`, tap-major, matching the tap order of [`taps_times_kernel`].
///
/// Written as a 2-D transpose followed by a swap that keeps rows contiguous: Flex copies both
/// at memory speed, while a single 3-D reversal falls back to an element-wise strided walk
/// that cost more than the convolution itself at batch 1.
fn flatten_kernel(weight: Tensor<3>) -> Tensor<2> {
    let [out_channels, in_channels, k] = weight.dims();
    weight
        .reshape([out_channels, in_channels * k])
        .transpose()
        .reshape([in_channels, k, out_channels])
        .swap_dims(0, 1)
        .reshape([k * in_channels, out_channels])
}

/// A stride-1 `Conv1d` with "same" zero padding `k/2` (odd `k`).
///
/// # Shapes
/// - `x`: `[batch, length, C_in]` → `[batch, length, C_out]`
pub(crate) fn conv_same(conv: &Conv1d, x: Tensor<3>, kernels: Kernels) -> Tensor<3> {
    let k = conv.kernel_size;
    let length = x.dims()[1];
    let taps = if k == 1 {
        vec![x]
    } else {
        let padded = pad_length(x, k / 2, k / 2);
        (0..k).map(|j| padded.clone().narrow(1, j, length)).collect()
    };
    taps_times_kernel(taps, kernels.conv(conv), conv.bias.as_ref().map(|b| b.val()))
}

/// `Conv1d(k, stride 2, padding (k − 1)/2)`: output position `o` reads input `2o + j − p`.
///
/// # Shapes
/// - `x`: `[batch, length, C]` (even `length`) → `[batch, length/2, C_out]`
pub(crate) fn conv_stride2(conv: &Conv1d, x: Tensor<3>, kernels: Kernels) -> Tensor<3> {
    let k = conv.kernel_size;
    let [batch, length, channels] = x.dims();
    let pad = (k - 1) / 2;
    let padded = pad_length(x, pad, pad);
    let taps = (0..k)
        .map(|j| {
            // Positions j, j + 2, …: fold pairs and keep the first of each.
            padded.clone().narrow(1, j, length).reshape([batch, length / 2, 2, channels]).narrow(2, 0, 1).reshape([
                batch,
                length / 2,
                channels,
            ])
        })
        .collect();
    taps_times_kernel(taps, kernels.conv(conv), conv.bias.as_ref().map(|b| b.val()))
}

/// `ConvTranspose1d(k = 4, stride 2, padding 1)`, which doubles the length: with
/// `y[n] = Σ_{n = 2i − 1 + k} x[i] W_k`, the even outputs are `x[m] W₁ + x[m − 1] W₃` and the
/// odd ones `x[m] W₂ + x[m + 1] W₀`.
///
/// # Shapes
/// - `x`: `[batch, length, C_in]` → `[batch, 2·length, C_out]`
pub(crate) fn conv_transpose_double(conv: &ConvTranspose1d, x: Tensor<3>, kernels: Kernels) -> Tensor<3> {
    let [batch, length, _] = x.dims();
    let out_channels = conv.weight.dims()[1];
    let padded = pad_length(x, 1, 1);
    let at = |offset: usize| padded.clone().narrow(1, offset, length);
    let bias = conv.bias.as_ref().map(|b| b.val());
    let [even_kernel, odd_kernel] = kernels.transposed(conv);
    let even = taps_times_kernel(vec![at(1), at(0)], even_kernel, bias.clone());
    let odd = taps_times_kernel(vec![at(1), at(2)], odd_kernel, bias);
    Tensor::stack::<4>(vec![even, odd], 2).reshape([batch, 2 * length, out_channels])
}

/// `[W₁; W₃]` and `[W₂; W₀]` of a `[in, out, 4]` transposed-convolution weight, for the even
/// and odd outputs of [`conv_transpose_double`].
fn transposed_kernels(conv: &ConvTranspose1d) -> [Tensor<2>; 2] {
    let weight = conv.weight.val();
    let [in_channels, out_channels, _] = weight.dims();
    let tap = |k: usize| weight.clone().narrow(2, k, 1).reshape([in_channels, out_channels]);
    [Tensor::cat(vec![tap(1), tap(3)], 0), Tensor::cat(vec![tap(2), tap(0)], 0)]
}

/// GroupNorm over channels-last input: statistics per (sample, group) over the group's
/// channels and the whole length, biased variance, then the per-channel affine map.
///
/// # Shapes
/// - `x`: `[batch, length, C]` → `[batch, length, C]`
pub(crate) fn group_norm(norm: &GroupNorm, x: Tensor<3>) -> Tensor<3> {
    let [batch, length, channels] = x.dims();
    let groups = norm.num_groups;
    let grouped = x.reshape([batch, length, groups, channels / groups]);
    let mean = grouped.clone().mean_dim(3).mean_dim(1);
    let centred = grouped - mean;
    let variance = centred.clone().square().mean_dim(3).mean_dim(1);
    let normalised = (centred / (variance + norm.epsilon).sqrt()).reshape([batch, length, channels]);
    match (&norm.gamma, &norm.beta) {
        (Some(gamma), Some(beta)) => normalised * gamma.val().reshape([1, 1, channels]) + beta.val().reshape([1, 1, channels]),
        _ => normalised,
    }
}

#[cfg(test)]
mod tests {
    use burn::nn::conv::{Conv1dConfig, ConvTranspose1dConfig};
    use burn::nn::{GroupNormConfig, PaddingConfig1d};
    use burn::tensor::{Device, Distribution, TensorData};

    use super::*;

    fn random(shape: [usize; 3], device: &Device) -> Tensor<3> {
        Tensor::random(shape, Distribution::Normal(0.0, 1.0), device)
    }

    /// Channels-last result against Burn's channels-first layer on the same input.
    fn assert_matches(ours: Tensor<3>, reference: Tensor<3>) {
        let reference = reference.swap_dims(1, 2);
        assert_eq!(ours.dims(), reference.dims());
        let diff = (ours - reference.clone()).abs().max().into_scalar::<f32>();
        let scale = reference.abs().max().into_scalar::<f32>();
        assert!(diff <= 1e-5 * scale.max(1.0), "max difference {diff} (scale {scale})");
    }

    #[test]
    fn same_padding_convolutions_match_burn() {
        let device = crate::test_device();
        for (c_in, c_out, k, length) in [(2, 16, 5, 8), (64, 64, 5, 2), (13, 32, 3, 64), (60, 124, 1, 16)] {
            let conv = Conv1dConfig::new(c_in, c_out, k).with_padding(PaddingConfig1d::Explicit(k / 2, k / 2)).init(&device);
            let x = random([3, c_in, length], &device);
            assert_matches(conv_same(&conv, x.clone().swap_dims(1, 2), Kernels::Live), conv.forward(x.clone()));
            let mut prepared = InferenceKernels::default();
            prepared.add_conv(&conv);
            assert_matches(conv_same(&conv, x.clone().swap_dims(1, 2), Kernels::Prepared(&prepared)), conv.forward(x));
        }
    }

    #[test]
    fn strided_downsampling_matches_burn() {
        let device = crate::test_device();
        for (channels, length) in [(16, 8), (60, 32), (32, 2)] {
            let conv = Conv1dConfig::new(channels, channels, 3).with_stride(2).with_padding(PaddingConfig1d::Explicit(1, 1)).init(&device);
            let x = random([3, channels, length], &device);
            assert_matches(conv_stride2(&conv, x.clone().swap_dims(1, 2), Kernels::Live), conv.forward(x));
        }
    }

    #[test]
    fn transposed_upsampling_matches_burn() {
        let device = crate::test_device();
        for (c_in, c_out, length) in [(32, 32, 2), (60, 60, 16), (8, 16, 1)] {
            let conv = ConvTranspose1dConfig::new([c_in, c_out], 4).with_stride(2).with_padding(1).init(&device);
            let x = random([3, c_in, length], &device);
            assert_matches(conv_transpose_double(&conv, x.clone().swap_dims(1, 2), Kernels::Live), conv.forward(x.clone()));
            let mut prepared = InferenceKernels::default();
            prepared.add_transposed(&conv);
            assert_matches(conv_transpose_double(&conv, x.clone().swap_dims(1, 2), Kernels::Prepared(&prepared)), conv.forward(x));
        }
    }

    #[test]
    fn group_norm_matches_burn() {
        let device = crate::test_device();
        for (groups, channels, length) in [(8, 16, 8), (4, 124, 16), (8, 64, 2)] {
            let mut norm = GroupNormConfig::new(groups, channels).init(&device);
            // Non-trivial affine parameters, so a swapped gamma/beta would show.
            let gamma: Vec<f32> = (0..channels).map(|c| 0.5 + c as f32 / channels as f32).collect();
            let beta: Vec<f32> = (0..channels).map(|c| c as f32 * 0.01 - 0.3).collect();
            norm.gamma = Some(burn::module::Param::from_data(TensorData::new(gamma, [channels]), &device));
            norm.beta = Some(burn::module::Param::from_data(TensorData::new(beta, [channels]), &device));
            let x = random([3, channels, length], &device) * 3.0 + 1.0;
            assert_matches(group_norm(&norm, x.clone().swap_dims(1, 2)), norm.forward(x));
        }
    }
}
