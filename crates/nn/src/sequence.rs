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
use burn::tensor::{Int, Tensor, TensorData};

/// Convolution kernels flattened for the matrix products below, prepared once for a network
/// whose weights no longer change (sampling): rearranging every kernel at each of a plan's 80
/// evaluations cost as much as the batch-1 convolutions themselves.
///
/// Valid only for the weights it was made from (parameters are looked up by id).
#[derive(Clone, Debug, Default)]
pub struct InferenceKernels {
    kernels: HashMap<ParamId, Tensor<2>>,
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
        self.kernels.insert(conv.weight.id, flatten_kernel(conv.weight.val()));
    }

    pub(crate) fn add_transposed(&mut self, conv: &ConvTranspose1d) {
        self.kernels.insert(conv.weight.id, transposed_kernel(conv));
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
    fn prepared(&self, id: ParamId) -> Option<Tensor<2>> {
        match self {
            Self::Live => None,
            Self::Prepared(k) => k.kernels.get(&id).cloned(),
        }
    }

    fn conv(&self, conv: &Conv1d) -> Tensor<2> {
        self.prepared(conv.weight.id).unwrap_or_else(|| flatten_kernel(conv.weight.val()))
    }

    fn transposed(&self, conv: &ConvTranspose1d) -> Tensor<2> {
        self.prepared(conv.weight.id).unwrap_or_else(|| transposed_kernel(conv))
    }
}

/// The im2col matrix of a 1-D convolution in one gather: row `(b, o)` holds, tap by tap, input
/// position `source(o, j)` of sample `b`, or zeros where it is `None` (the padding).
///
/// One `select` of whole channel rows, from the input with a zero row appended: its backward
/// pass is one scatter-add, where narrowed taps of a padded copy cost a zero-filled tensor,
/// an assignment and an addition per tap.
///
/// # Shapes
/// - `x`: `[batch, length, C]` → `[batch, out_length, taps·C]`
fn gather_taps(
    x: Tensor<3>,
    out_length: usize,
    taps: usize,
    source: impl Fn(usize, usize) -> Option<usize>,
) -> Tensor<3> {
    let [batch, length, channels] = x.dims();
    let device = x.device();
    let zero_row = batch * length;
    let rows = Tensor::cat(
        vec![x.reshape([batch * length, channels]), Tensor::zeros([1, channels], &device)],
        0,
    );
    let source = &source;
    let index: Vec<i64> = (0..batch)
        .flat_map(|b| {
            (0..out_length).flat_map(move |o| {
                (0..taps).map(move |j| source(o, j).map_or(zero_row, |i| b * length + i) as i64)
            })
        })
        .collect();
    let count = index.len();
    let index = Tensor::<1, Int>::from_data(TensorData::new(index, [count]), &device);
    rows.select(0, index).reshape([batch, out_length, taps * channels])
}

/// `columns · kernel + b`: the gathered taps times the `[taps·C_in, C_out]` kernel.
///
/// # Shapes
/// - `columns`: `[batch, length, taps·C_in]` → `[batch, length, C_out]`
fn columns_times_kernel(
    columns: Tensor<3>,
    kernel: Tensor<2>,
    bias: Option<Tensor<1>>,
) -> Tensor<3> {
    let [batch, length, width] = columns.dims();
    let out_channels = kernel.dims()[1];
    let y = columns.reshape([batch * length, width]).matmul(kernel);
    let y = match bias {
        Some(b) => y + b.reshape([1, out_channels]),
        None => y,
    };
    y.reshape([batch, length, out_channels])
}

/// `[out, in, k]` → `[k·in, out]`, tap-major, matching the tap order of [`gather_taps`].
///
/// Written as a 2-D transpose followed by a swap that keeps rows contiguous: Flex copies both
/// at memory speed, while a single 3-D reversal falls back to an element-wise strided walk
/// that cost more than the convolution itself at batch 1.
pub(crate) fn flatten_kernel(weight: Tensor<3>) -> Tensor<2> {
    let [out_channels, in_channels, k] = weight.dims();
    weight
        .reshape([out_channels, in_channels * k])
        .transpose()
        .reshape([in_channels, k, out_channels])
        .swap_dims(0, 1)
        .reshape([k * in_channels, out_channels])
}

/// Position `o·stride + j − pad` of an input of `length`, if it lies inside.
fn tap_source(stride: usize, pad: usize, length: usize) -> impl Fn(usize, usize) -> Option<usize> {
    move |o, j| (o * stride + j).checked_sub(pad).filter(|&i| i < length)
}

/// A stride-1 `Conv1d` with "same" zero padding `k/2` (odd `k`).
///
/// # Shapes
/// - `x`: `[batch, length, C_in]` → `[batch, length, C_out]`
pub(crate) fn conv_same(conv: &Conv1d, x: Tensor<3>, kernels: Kernels) -> Tensor<3> {
    let k = conv.kernel_size;
    let length = x.dims()[1];
    let columns = if k == 1 { x } else { gather_taps(x, length, k, tap_source(1, k / 2, length)) };
    columns_times_kernel(columns, kernels.conv(conv), conv.bias.as_ref().map(|b| b.val()))
}

/// `Conv1d(k, stride 2, padding (k − 1)/2)`: output position `o` reads input `2o + j − p`.
///
/// # Shapes
/// - `x`: `[batch, length, C]` (even `length`) → `[batch, length/2, C_out]`
pub(crate) fn conv_stride2(conv: &Conv1d, x: Tensor<3>, kernels: Kernels) -> Tensor<3> {
    let k = conv.kernel_size;
    let length = x.dims()[1];
    let columns = gather_taps(x, length / 2, k, tap_source(2, (k - 1) / 2, length));
    columns_times_kernel(columns, kernels.conv(conv), conv.bias.as_ref().map(|b| b.val()))
}

/// `ConvTranspose1d(k = 4, stride 2, padding 1)`, which doubles the length: with
/// `y[n] = Σ_{n = 2i − 1 + k} x[i] W_k`, the even outputs are `x[m] W₁ + x[m − 1] W₃` and the
/// odd ones `x[m] W₂ + x[m + 1] W₀`. Both come from one product: the taps `x[m − 1], x[m],
/// x[m + 1]` times [`transposed_kernel`] give `[even, odd]` side by side, which is the
/// interleaved output as it lies in memory.
///
/// # Shapes
/// - `x`: `[batch, length, C_in]` → `[batch, 2·length, C_out]`
pub(crate) fn conv_transpose_double(
    conv: &ConvTranspose1d,
    x: Tensor<3>,
    kernels: Kernels,
) -> Tensor<3> {
    let [batch, length, _] = x.dims();
    let out_channels = conv.weight.dims()[1];
    let columns = gather_taps(x, length, 3, tap_source(1, 1, length));
    let bias = conv.bias.as_ref().map(|b| Tensor::cat(vec![b.val(), b.val()], 0));
    columns_times_kernel(columns, kernels.transposed(conv), bias).reshape([
        batch,
        2 * length,
        out_channels,
    ])
}

/// The `[3·in, 2·out]` kernel of [`conv_transpose_double`] from a `[in, out, 4]` weight: rows
/// for the taps `x[m − 1], x[m], x[m + 1]`, columns for the even and odd outputs,
/// `[[W₃, 0], [W₁, W₂], [0, W₀]]`.
pub(crate) fn transposed_kernel(conv: &ConvTranspose1d) -> Tensor<2> {
    let weight = conv.weight.val();
    let [in_channels, out_channels, _] = weight.dims();
    let tap = |k: usize| weight.clone().narrow(2, k, 1).reshape([in_channels, out_channels]);
    let zeros = Tensor::zeros([in_channels, out_channels], &weight.device());
    let row = |even: Tensor<2>, odd: Tensor<2>| Tensor::cat(vec![even, odd], 1);
    Tensor::cat(vec![row(tap(3), zeros.clone()), row(tap(1), tap(2)), row(zeros, tap(0))], 0)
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
    let normalised =
        (centred / (variance + norm.epsilon).sqrt()).reshape([batch, length, channels]);
    match (&norm.gamma, &norm.beta) {
        (Some(gamma), Some(beta)) => {
            normalised * gamma.val().reshape([1, 1, channels])
                + beta.val().reshape([1, 1, channels])
        }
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
        let device = msfm_testkit::device();
        for (c_in, c_out, k, length) in
            [(2, 16, 5, 8), (64, 64, 5, 2), (13, 32, 3, 64), (60, 124, 1, 16)]
        {
            let conv = Conv1dConfig::new(c_in, c_out, k)
                .with_padding(PaddingConfig1d::Explicit(k / 2, k / 2))
                .init(&device);
            let x = random([3, c_in, length], &device);
            assert_matches(
                conv_same(&conv, x.clone().swap_dims(1, 2), Kernels::Live),
                conv.forward(x.clone()),
            );
            let mut prepared = InferenceKernels::default();
            prepared.add_conv(&conv);
            assert_matches(
                conv_same(&conv, x.clone().swap_dims(1, 2), Kernels::Prepared(&prepared)),
                conv.forward(x),
            );
        }
    }

    #[test]
    fn strided_downsampling_matches_burn() {
        let device = msfm_testkit::device();
        for (channels, length) in [(16, 8), (60, 32), (32, 2)] {
            let conv = Conv1dConfig::new(channels, channels, 3)
                .with_stride(2)
                .with_padding(PaddingConfig1d::Explicit(1, 1))
                .init(&device);
            let x = random([3, channels, length], &device);
            assert_matches(
                conv_stride2(&conv, x.clone().swap_dims(1, 2), Kernels::Live),
                conv.forward(x),
            );
        }
    }

    #[test]
    fn transposed_upsampling_matches_burn() {
        let device = msfm_testkit::device();
        for (c_in, c_out, length) in [(32, 32, 2), (60, 60, 16), (8, 16, 1)] {
            let conv = ConvTranspose1dConfig::new([c_in, c_out], 4)
                .with_stride(2)
                .with_padding(1)
                .init(&device);
            let x = random([3, c_in, length], &device);
            assert_matches(
                conv_transpose_double(&conv, x.clone().swap_dims(1, 2), Kernels::Live),
                conv.forward(x.clone()),
            );
            let mut prepared = InferenceKernels::default();
            prepared.add_transposed(&conv);
            assert_matches(
                conv_transpose_double(
                    &conv,
                    x.clone().swap_dims(1, 2),
                    Kernels::Prepared(&prepared),
                ),
                conv.forward(x),
            );
        }
    }

    /// The input and weight gradients of `ours` (channels-last) against Burn's layer, for the
    /// loss `Σ y ⊙ r` with a fixed random `r`.
    fn assert_gradients_match(
        x: Tensor<3>,
        weight: &burn::module::Param<Tensor<3>>,
        ours: impl Fn(Tensor<3>) -> Tensor<3>,
        reference: impl Fn(Tensor<3>) -> Tensor<3>,
    ) {
        let probe = reference(x.clone()).detach();
        let r = random(probe.dims(), &x.device());
        let grads_of = |channels_last: bool| {
            let x = x.clone().detach().require_grad();
            let y = if channels_last {
                ours(x.clone().swap_dims(1, 2)).swap_dims(1, 2)
            } else {
                reference(x.clone())
            };
            let grads = (y * r.clone()).sum().backward();
            (x.grad(&grads).unwrap(), weight.grad(&grads).unwrap())
        };
        let ((x_ours, w_ours), (x_ref, w_ref)) = (grads_of(true), grads_of(false));
        for (a, b) in [(x_ours, x_ref), (w_ours, w_ref)] {
            let diff = (a - b.clone()).abs().max().into_scalar::<f32>();
            let scale = b.abs().max().into_scalar::<f32>();
            assert!(diff <= 1e-5 * scale.max(1.0), "gradient differs by {diff} (scale {scale})");
        }
    }

    #[test]
    fn gradients_through_the_gathered_taps_match_burn() {
        let device = msfm_testkit::device().autodiff();
        for (c_in, c_out, k, length) in [(2, 16, 5, 8), (13, 32, 3, 4)] {
            let conv = Conv1dConfig::new(c_in, c_out, k)
                .with_padding(PaddingConfig1d::Explicit(k / 2, k / 2))
                .init(&device);
            let x = random([3, c_in, length], &device);
            assert_gradients_match(
                x,
                &conv.weight,
                |x| conv_same(&conv, x, Kernels::Live),
                |x| conv.forward(x),
            );
        }
        let conv = Conv1dConfig::new(16, 16, 3)
            .with_stride(2)
            .with_padding(PaddingConfig1d::Explicit(1, 1))
            .init(&device);
        assert_gradients_match(
            random([3, 16, 8], &device),
            &conv.weight,
            |x| conv_stride2(&conv, x, Kernels::Live),
            |x| conv.forward(x),
        );
        let conv =
            ConvTranspose1dConfig::new([8, 16], 4).with_stride(2).with_padding(1).init(&device);
        let x = random([3, 8, 4], &device);
        assert_gradients_match(
            x,
            &conv.weight,
            |x| conv_transpose_double(&conv, x, Kernels::Live),
            |x| conv.forward(x),
        );
    }

    #[test]
    fn group_norm_matches_burn() {
        let device = msfm_testkit::device();
        for (groups, channels, length) in [(8, 16, 8), (4, 124, 16), (8, 64, 2)] {
            let mut norm = GroupNormConfig::new(groups, channels).init(&device);
            // Non-trivial affine parameters, so a swapped gamma/beta would show.
            let gamma: Vec<f32> = (0..channels).map(|c| 0.5 + c as f32 / channels as f32).collect();
            let beta: Vec<f32> = (0..channels).map(|c| c as f32 * 0.01 - 0.3).collect();
            norm.gamma =
                Some(burn::module::Param::from_data(TensorData::new(gamma, [channels]), &device));
            norm.beta =
                Some(burn::module::Param::from_data(TensorData::new(beta, [channels]), &device));
            let x = random([3, channels, length], &device) * 3.0 + 1.0;
            assert_matches(group_norm(&norm, x.clone().swap_dims(1, 2)), norm.forward(x));
        }
    }
}
