//! The U-Net's sampling pass on host `f32` buffers, for plans on a CPU device.
//!
//! A plan evaluates the network 80 times on a few dozen rows at most. There each of the Burn
//! pass's tensor operations (about 150 per evaluation) costs more in allocation, dispatch and
//! whole-tensor memory passes than in arithmetic: a `perf` profile of a batch-50 Push-T plan
//! put 22 % of its time in GEMMs and the rest in the elementwise operations around them. Here
//! every convolution is one GEMM (the `gemm` crate, which Flex itself calls) on taps gathered
//! into a reused buffer, and normalisation, activation and FiLM are one pass over its output
//! while it is in cache. The condition's share of every FiLM layer is the same at all of a
//! plan's evaluations, so [`HostUnet::plan`] computes it once.
//!
//! The weights and the kernel layouts come from the Burn module ([`HostUnet::new`]); the
//! arithmetic is the Burn pass's in a different order, so results agree to rounding (tested
//! against [`TemporalUnet::forward_rows`] for both presets). The layers here are also those of
//! the training pass (`host_training.rs`), which adds their backward passes.

use burn::nn::conv::{Conv1d, ConvTranspose1d};
use burn::nn::{GroupNorm, Linear};
use burn::tensor::Tensor;

use crate::Activation;
use crate::unet::{ConvNormAct, ResidualBlock, TemporalUnet};

/// How an operand of [`add_product_of`] lies in memory.
#[derive(Clone, Copy)]
pub(crate) enum Stored {
    /// As the product reads it, row-major.
    AsIs,
    /// Its transpose, row-major (read through strides: no copy).
    Transposed,
}

/// The deepest sum one `gemm` call of [`add_product`] makes. gemm cuts a deeper product into
/// blocks whose sizes depend on its other dimensions: blocks of 512 and the rest where
/// `m, n ≤ 64`, balanced blocks of at most 512 (on common caches) above, so a row's bits would
/// depend on how many rows share the product. Cut here, balanced and at most this deep, every
/// `m` sums the same blocks: the ones gemm chooses for large products on such caches, so the
/// training pass's forward products keep their bits.
const DEPTH_BLOCK: usize = 512;

/// `dst += op(lhs) · op(rhs)` for row-major `dst [m, n]`, `op(lhs) [m, k]` and `op(rhs) [k, n]`,
/// each operand stored as it is read or as its transpose, summed over `k` in gemm's own blocks.
pub(crate) fn add_product_of(
    dst: &mut [f32],
    lhs: (&[f32], Stored),
    rhs: (&[f32], Stored),
    m: usize,
    k: usize,
    n: usize,
) {
    add_product_in_blocks(dst, lhs, rhs, (m, k, n), k);
}

/// `dst += lhs · rhs` for row-major `dst [m, n]`, `lhs [m, k]`, `rhs [k, n]`, summed over `k` in
/// balanced blocks of at most [`DEPTH_BLOCK`]: a row's result is the same bits for any `m` of
/// two or more rows (one row takes gemm's matrix-vector path), so a plan's rows do not depend on
/// the rows beside them.
pub(crate) fn add_product(dst: &mut [f32], lhs: &[f32], rhs: &[f32], m: usize, k: usize, n: usize) {
    let depth = k.div_ceil(k.div_ceil(DEPTH_BLOCK).max(1));
    add_product_in_blocks(dst, (lhs, Stored::AsIs), (rhs, Stored::AsIs), (m, k, n), depth);
}

/// `dst += op(lhs) · op(rhs)` as one gemm call per `depth` columns of `op(lhs)` (and rows of
/// `op(rhs)`).
fn add_product_in_blocks(
    dst: &mut [f32],
    lhs: (&[f32], Stored),
    rhs: (&[f32], Stored),
    (m, k, n): (usize, usize, usize),
    depth: usize,
) {
    let ((lhs, lhs_stored), (rhs, rhs_stored)) = (lhs, rhs);
    assert!(
        dst.len() == m * n && lhs.len() == m * k && rhs.len() == k * n,
        "add_product: shapes do not match the buffers"
    );
    if m == 0 || n == 0 || k == 0 {
        return;
    }
    // (column stride, row stride) of each operand as the product reads it.
    let (lhs_cs, lhs_rs) = match lhs_stored {
        Stored::AsIs => (1, k as isize),
        Stored::Transposed => (m as isize, 1),
    };
    let (rhs_cs, rhs_rs) = match rhs_stored {
        Stored::AsIs => (1, n as isize),
        Stored::Transposed => (k as isize, 1),
    };
    for first in (0..k).step_by(depth) {
        let block = depth.min(k - first);
        // SAFETY: the three buffers hold exactly `m·n`, `m·k` and `k·n` floats (checked above),
        // the strides address dense row-major matrices (or their transposes) inside them, the
        // block's columns of `op(lhs)` and rows of `op(rhs)` start `first` steps in and end
        // within them, and `dst` is borrowed mutably, so it aliases neither operand.
        unsafe {
            gemm::gemm(
                m,
                n,
                block,
                dst.as_mut_ptr(),
                1,
                n as isize,
                true,
                lhs.as_ptr().offset(first as isize * lhs_cs),
                lhs_cs,
                lhs_rs,
                rhs.as_ptr().offset(first as isize * rhs_rs),
                rhs_cs,
                rhs_rs,
                1.0,
                1.0,
                false,
                false,
                false,
                gemm::Parallelism::None,
            );
        }
    }
}

pub(crate) fn host<const D: usize>(tensor: Tensor<D>) -> Vec<f32> {
    tensor.into_data().convert::<f32>().try_to_vec::<f32>().expect("converted to f32 above")
}

/// `y = x W + b` (Burn's `[in, out]` weight layout).
#[derive(Clone)]
pub(crate) struct Dense {
    pub(crate) weight: Vec<f32>,
    pub(crate) bias: Vec<f32>,
    pub(crate) outputs: usize,
}

impl Dense {
    fn new(linear: &Linear) -> Self {
        let outputs = linear.weight.dims()[1];
        let bias = linear.bias.as_ref().map_or_else(|| vec![0.0; outputs], |b| host(b.val()));
        Self { weight: host(linear.weight.val()), bias, outputs }
    }

    pub(crate) fn inputs(&self) -> usize {
        self.weight.len() / self.outputs
    }

    /// # Shapes
    /// - `x`: `[rows, in]` → `[rows, out]`
    pub(crate) fn forward(&self, x: &[f32]) -> Vec<f32> {
        let rows = x.len() / self.inputs();
        let mut y = self.bias.repeat(rows);
        add_product(&mut y, x, &self.weight, rows, self.inputs(), self.outputs);
        y
    }
}

/// Where weight `[c_out, c_in, j]` of a `Conv1d` sits in the `[taps·c_in, c_out]` kernel
/// (tap-major, the order in which [`Conv::gather`] lays out the taps).
pub(crate) fn flat_index(co: usize, ci: usize, j: usize, c_in: usize, c_out: usize) -> usize {
    (j * c_in + ci) * c_out + co
}

/// The length-doubling `ConvTranspose1d` (kernel 4, stride 2, padding 1) as a three-tap
/// convolution with `[even, odd]` outputs side by side: `(tap, half, k)` says that tap `tap`
/// (input `m − 1`, `m`, `m + 1`) reaches output half `half` through weight `[:, :, k]`; the
/// other blocks of the `[3·c_in, 2·c_out]` kernel are zero.
pub(crate) const TRANSPOSED_BLOCKS: [(usize, usize, usize); 4] =
    [(0, 0, 3), (1, 0, 1), (1, 1, 2), (2, 1, 0)];

/// A convolution as one product: output position `o` reads input positions
/// `o·stride + j − pad`, `j < taps` (zeros outside), times the `[taps·c_in, c_out]` kernel.
#[derive(Clone)]
pub(crate) struct Conv {
    pub(crate) kernel: Vec<f32>,
    pub(crate) bias: Vec<f32>,
    pub(crate) taps: usize,
    pub(crate) stride: usize,
    pub(crate) pad: usize,
    pub(crate) c_in: usize,
    pub(crate) c_out: usize,
}

impl Conv {
    /// `Conv1d` with stride 1 and "same" padding, or the stride-2 downsampling.
    pub(crate) fn new(conv: &Conv1d) -> Self {
        let [c_out, c_in, taps] = conv.weight.dims();
        let pad = if conv.stride == 1 { taps / 2 } else { (taps - 1) / 2 };
        let bias = conv.bias.as_ref().map_or_else(|| vec![0.0; c_out], |b| host(b.val()));
        let weight = host(conv.weight.val());
        let mut kernel = vec![0.0; weight.len()];
        for (co, per_output) in weight.chunks_exact(c_in * taps).enumerate() {
            for (ci, per_input) in per_output.chunks_exact(taps).enumerate() {
                for (j, &w) in per_input.iter().enumerate() {
                    kernel[flat_index(co, ci, j, c_in, c_out)] = w;
                }
            }
        }
        Self { kernel, bias, taps, stride: conv.stride, pad, c_in, c_out }
    }

    /// The length-doubling `ConvTranspose1d` as the three-tap product of [`TRANSPOSED_BLOCKS`].
    pub(crate) fn transposed(conv: &ConvTranspose1d) -> Self {
        let [c_in, c_out, taps] = conv.weight.dims();
        let bias = conv.bias.as_ref().map_or_else(|| vec![0.0; c_out], |b| host(b.val())).repeat(2);
        let weight = host(conv.weight.val());
        let mut kernel = vec![0.0; 3 * c_in * 2 * c_out];
        for (tap, half, k) in TRANSPOSED_BLOCKS {
            for ci in 0..c_in {
                for co in 0..c_out {
                    kernel[(tap * c_in + ci) * 2 * c_out + half * c_out + co] =
                        weight[(ci * c_out + co) * taps + k];
                }
            }
        }
        Self { kernel, bias, taps: 3, stride: 1, pad: 1, c_in, c_out: 2 * c_out }
    }

    pub(crate) fn out_length(&self, length: usize) -> usize {
        (length + 2 * self.pad - self.taps) / self.stride + 1
    }

    /// Whether the input itself is the product's left operand (a 1×1 convolution).
    pub(crate) fn reads_input_directly(&self) -> bool {
        self.taps == 1 && self.stride == 1
    }

    /// Input position `o·stride + j − pad`, if it lies inside.
    pub(crate) fn source(&self, o: usize, j: usize, length: usize) -> Option<usize> {
        (o * self.stride + j).checked_sub(self.pad).filter(|&i| i < length)
    }

    /// The taps of every output position, `[rows·out_length, taps·c_in]`, into `columns`.
    ///
    /// # Shapes
    /// - `x`: `[rows, length, c_in]`
    pub(crate) fn gather(&self, x: &[f32], rows: usize, length: usize, columns: &mut Vec<f32>) {
        let out_length = self.out_length(length);
        let width = self.taps * self.c_in;
        columns.clear();
        columns.resize(rows * out_length * width, 0.0);
        for (b, sample) in x.chunks_exact(length * self.c_in).enumerate() {
            for o in 0..out_length {
                let row = &mut columns[(b * out_length + o) * width..][..width];
                for j in 0..self.taps {
                    if let Some(i) = self.source(o, j, length) {
                        row[j * self.c_in..][..self.c_in]
                            .copy_from_slice(&sample[i * self.c_in..][..self.c_in]);
                    }
                }
            }
        }
    }

    /// `lhs · kernel + bias` for gathered taps (or the input of a 1×1 convolution).
    ///
    /// # Shapes
    /// - `lhs`: `[positions, taps·c_in]` → `[positions, c_out]`
    pub(crate) fn times_kernel(&self, lhs: &[f32]) -> Vec<f32> {
        let positions = lhs.len() / (self.taps * self.c_in);
        let mut y = self.bias.repeat(positions);
        add_product(&mut y, lhs, &self.kernel, positions, self.taps * self.c_in, self.c_out);
        y
    }

    /// # Shapes
    /// - `x`: `[rows, length, c_in]` → `[rows, out_length, c_out]`
    fn forward(&self, x: &[f32], rows: usize, length: usize, columns: &mut Vec<f32>) -> Vec<f32> {
        if self.reads_input_directly() {
            return self.times_kernel(x);
        }
        self.gather(x, rows, length, columns);
        self.times_kernel(columns)
    }
}

/// GroupNorm (biased variance over each group's channels and the whole length) followed by
/// the activation.
#[derive(Clone)]
pub(crate) struct NormAct {
    pub(crate) groups: usize,
    pub(crate) gamma: Vec<f32>,
    pub(crate) beta: Vec<f32>,
    pub(crate) epsilon: f32,
}

impl NormAct {
    fn new(norm: &GroupNorm) -> Self {
        let channels = norm.num_channels;
        let gamma = norm.gamma.as_ref().map_or_else(|| vec![1.0; channels], |g| host(g.val()));
        let beta = norm.beta.as_ref().map_or_else(|| vec![0.0; channels], |b| host(b.val()));
        Self { groups: norm.num_groups, gamma, beta, epsilon: norm.epsilon as f32 }
    }

    pub(crate) fn channels(&self) -> usize {
        self.gamma.len()
    }

    /// Each channel's group mean and biased group variance over one sample.
    ///
    /// Sums per channel first (vector code across channels), then per group, each group's
    /// figure written back to all its channels. The per-channel sums are kept in `mean` and
    /// `variance` themselves: a scratch buffer here cost an allocation per sample and layer.
    ///
    /// # Shapes
    /// - `sample`: `[length, C]`; `mean`, `variance`: `[C]`
    pub(crate) fn moments(&self, sample: &[f32], mean: &mut [f32], variance: &mut [f32]) {
        let channels = self.channels();
        let per_group = channels / self.groups;
        let count = (sample.len() / channels * per_group) as f32;
        let group_means = |sums: &mut [f32]| {
            for group in sums.chunks_exact_mut(per_group) {
                let m = group.iter().sum::<f32>() / count;
                group.fill(m);
            }
        };
        mean.fill(0.0);
        for step in sample.chunks_exact(channels) {
            mean.iter_mut().zip(step).for_each(|(s, v)| *s += v);
        }
        group_means(mean);
        variance.fill(0.0);
        for step in sample.chunks_exact(channels) {
            variance
                .iter_mut()
                .zip(step)
                .zip(&*mean)
                .for_each(|((s, v), m)| *s += (v - m) * (v - m));
        }
        group_means(variance);
    }

    /// `act(GroupNorm(h))` in place, then, with `film = [scale, shift]` per row, `scale·h + shift`.
    ///
    /// # Shapes
    /// - `h`: `[rows, length, C]`, `film`: `[rows, 2C]`
    fn apply(&self, h: &mut [f32], rows: usize, activation: Activation, film: Option<&[f32]>) {
        let channels = self.channels();
        let length = h.len() / (rows * channels);
        // One allocation per call, not four: each sample's moments are replaced by the
        // affine map `scale·h + shift` they give, the variance by the scale, the mean by the
        // shift.
        let mut buffer = vec![0.0f32; 2 * channels];
        let (mean, variance) = buffer.split_at_mut(channels);
        for (b, sample) in h.chunks_exact_mut(length * channels).enumerate() {
            self.moments(sample, mean, variance);
            for c in 0..channels {
                let scale = self.gamma[c] / (variance[c] + self.epsilon).sqrt();
                (variance[c], mean[c]) = (scale, self.beta[c] - mean[c] * scale);
            }
            let (scale, shift) = (&*variance, &*mean);
            for step in sample.chunks_exact_mut(channels) {
                for ((v, a), b) in step.iter_mut().zip(scale).zip(shift) {
                    *v = *v * a + b;
                }
            }
            activation.apply_slice(sample);
            if let Some(film) = film {
                modulate(sample, &film[b * 2 * channels..][..2 * channels]);
            }
        }
    }
}

/// FiLM: `scale·h + shift` at every step of one sample, `film = [scale, shift]`.
///
/// # Shapes
/// - `sample`: `[length, C]`, `film`: `[2C]`
pub(crate) fn modulate(sample: &mut [f32], film: &[f32]) {
    let (scale, shift) = film.split_at(film.len() / 2);
    for step in sample.chunks_exact_mut(scale.len()) {
        for ((v, a), b) in step.iter_mut().zip(scale).zip(shift) {
            *v = *v * a + b;
        }
    }
}

/// A residual block. Its FiLM weight's first rows take the time embedding, the next the
/// condition, the last the zero-fed extra inputs (which contribute nothing: `act(0) = 0`).
#[derive(Clone)]
pub(crate) struct Block {
    pub(crate) conv1: Conv,
    pub(crate) norm1: NormAct,
    pub(crate) film: Dense,
    pub(crate) conv2: Conv,
    pub(crate) norm2: NormAct,
    pub(crate) skip: Option<Conv>,
}

impl Block {
    fn new(block: &ResidualBlock) -> Self {
        let ConvNormAct { conv, norm } = &block.block1;
        let (conv1, norm1) = (Conv::new(conv), NormAct::new(norm));
        Self {
            conv1,
            norm1,
            film: Dense::new(&block.film),
            conv2: Conv::new(&block.block2.conv),
            norm2: NormAct::new(&block.block2.norm),
            skip: block.skip.as_ref().map(Conv::new),
        }
    }

    /// The FiLM output without its time share: `act(c) W_c + b`.
    ///
    /// One product per row: gemm sums a single row in another order than several, and a plan
    /// must not depend on which other rows share its batch (a served plan equals the one the
    /// native evaluation made beside other episodes).
    ///
    /// # Shapes
    /// - `activated_cond`: `[rows, c]` → `[rows, 2C]`
    fn film_of_condition(&self, activated_cond: &[f32], rows: usize, time_dim: usize) -> Vec<f32> {
        let outputs = self.film.outputs;
        let mut y = self.film.bias.repeat(rows);
        let width = activated_cond.len() / rows.max(1);
        let weight = &self.film.weight[time_dim * outputs..][..width * outputs];
        if width > 0 {
            for (row, cond) in y.chunks_exact_mut(outputs).zip(activated_cond.chunks_exact(width)) {
                add_product(row, cond, weight, 1, width, outputs);
            }
        }
        y
    }

    /// # Shapes
    /// - `x`: `[rows, length, c_in]`, `film`: `[rows, 2·c_out]` → `[rows, length, c_out]`
    fn forward(
        &self,
        x: &[f32],
        rows: usize,
        length: usize,
        film: &[f32],
        activation: Activation,
        columns: &mut Vec<f32>,
    ) -> Vec<f32> {
        let mut h = self.conv1.forward(x, rows, length, columns);
        self.norm1.apply(&mut h, rows, activation, Some(film));
        let mut out = self.conv2.forward(&h, rows, length, columns);
        self.norm2.apply(&mut out, rows, activation, None);
        match &self.skip {
            Some(conv) => out
                .iter_mut()
                .zip(conv.forward(x, rows, length, columns))
                .for_each(|(o, r)| *o += r),
            None => out.iter_mut().zip(x).for_each(|(o, r)| *o += r),
        }
        out
    }
}

/// A [`TemporalUnet`]'s weights on the host, for sampling and training on a CPU device. Valid
/// only for the weights it was made from.
#[derive(Clone)]
pub struct HostUnet {
    pub(crate) activation: Activation,
    /// Width of the encoded condition.
    pub(crate) cond_width: usize,
    pub(crate) film_extra_dims: usize,
    pub(crate) horizon: usize,
    pub(crate) input_channels: usize,
    pub(crate) time_scale: f32,
    pub(crate) frequencies: Vec<f32>,
    pub(crate) cond_encoder: Option<Dense>,
    pub(crate) time_hidden: Dense,
    pub(crate) time_output: Dense,
    pub(crate) down: Vec<Vec<Block>>,
    pub(crate) downsample: Vec<Conv>,
    pub(crate) mid: Vec<Block>,
    pub(crate) up: Vec<Vec<Block>>,
    pub(crate) upsample: Vec<Conv>,
    pub(crate) head_conv: Conv,
    pub(crate) head_norm: NormAct,
    pub(crate) head_out: Conv,
}

impl HostUnet {
    /// Copies the network's weights to the host, the kernels in the layouts of its products.
    pub fn new(unet: &TemporalUnet) -> Self {
        let time_dim = unet.time_mlp.output.weight.dims()[1];
        let blocks = |level: &Vec<ResidualBlock>| level.iter().map(Block::new).collect::<Vec<_>>();
        let film_inputs = unet.mid[0].film.weight.dims()[0];
        Self {
            cond_width: film_inputs - time_dim - unet.film_extra_dims,
            film_extra_dims: unet.film_extra_dims,
            cond_encoder: unet.cond_encoder.as_ref().map(Dense::new),
            activation: unet.activation,
            horizon: unet.horizon,
            input_channels: unet.input_channels,
            time_scale: unet.time_scale as f32,
            frequencies: unet.frequencies.clone(),
            time_hidden: Dense::new(&unet.time_mlp.hidden),
            time_output: Dense::new(&unet.time_mlp.output),
            down: unet.down.iter().map(blocks).collect(),
            downsample: unet.downsample.iter().map(Conv::new).collect(),
            mid: blocks(&unet.mid),
            up: unet.up.iter().map(blocks).collect(),
            upsample: unet.upsample.iter().map(Conv::transposed).collect(),
            head_conv: Conv::new(&unet.head.block.conv),
            head_norm: NormAct::new(&unet.head.block.norm),
            head_out: Conv::new(&unet.head.out),
        }
    }

    pub(crate) fn blocks(&self) -> impl Iterator<Item = &Block> {
        self.down.iter().flatten().chain(&self.mid).chain(self.up.iter().flatten())
    }

    /// Fixes the plan's already encoded conditions (`[rows, c]`, row-major) for every
    /// evaluation of one solve; `None` for an unconditional network, whose plans take any
    /// number of rows. The weights stay here, so that a policy copies them once for all of
    /// its plans.
    pub fn plan(&self, encoded_cond: Option<&[f32]>) -> HostPlan<'_> {
        let time_dim = self.time_output.outputs;
        let rows = encoded_cond.map(|c| c.len() / self.cond_width.max(1));
        let mut activated = encoded_cond.map_or_else(Vec::new, <[f32]>::to_vec);
        self.activation.apply_slice(&mut activated);
        let film_of_condition = self
            .blocks()
            .map(|b| b.film_of_condition(&activated, rows.unwrap_or(1), time_dim))
            .collect();
        HostPlan { net: self, rows, film_of_condition }
    }

    /// `emb(t) = [sin(s·t·f), cos(s·t·f)]` of one time.
    pub(crate) fn time_embedding(&self, t: f32) -> impl Iterator<Item = f32> + '_ {
        let phase = self.frequencies.iter().map(move |f| (t * self.time_scale) * f);
        phase.clone().map(f32::sin).chain(phase.map(f32::cos))
    }

    /// `act(time_mlp(emb(t)))`, the time share of every FiLM input; one `t` for all rows.
    fn activated_time(&self, t: f32) -> Vec<f32> {
        let embedding: Vec<f32> = self.time_embedding(t).collect();
        let mut hidden = self.time_hidden.forward(&embedding);
        self.activation.apply_slice(&mut hidden);
        let mut time = self.time_output.forward(&hidden);
        self.activation.apply_slice(&mut time);
        time
    }
}

/// A [`HostUnet`] with one plan's conditions applied (see [`HostUnet::plan`]).
pub struct HostPlan<'a> {
    net: &'a HostUnet,
    /// The plan's rows, if it has conditions.
    rows: Option<usize>,
    /// Per residual block in [`HostUnet::blocks`] order: `[rows, 2C]` (one row without
    /// conditions).
    film_of_condition: Vec<Vec<f32>>,
}

impl HostPlan<'_> {
    /// `w_θ(x, t, c)` for the plan's rows `start..start + rows`, on flattened action sequences
    /// (as [`TemporalUnet::forward_rows`]).
    ///
    /// # Shapes
    /// - `x`: `[rows, horizon · input_channels]` → `[rows, horizon · output_channels]`
    pub fn forward(&self, x: &[f32], t: f32, start: usize) -> Vec<f32> {
        let net = self.net;
        let rows = x.len() / (net.horizon * net.input_channels);
        if let Some(total) = self.rows {
            assert!(
                start + rows <= total,
                "rows {start}..{} outside the plan's {total}",
                start + rows
            );
        }
        let time = net.activated_time(t);
        let mut films = net.blocks().zip(&self.film_of_condition).map(|(block, condition)| {
            let width = block.film.outputs;
            // One `t` for all rows: its share of the FiLM input is one product, added to each row.
            let mut time_share = vec![0.0; width];
            add_product(
                &mut time_share,
                &time,
                &block.film.weight[..time.len() * width],
                1,
                time.len(),
                width,
            );
            let mut film = match self.rows {
                Some(_) => condition[start * width..][..rows * width].to_vec(),
                None => condition.repeat(rows),
            };
            for row in film.chunks_exact_mut(width) {
                row.iter_mut().zip(&time_share).for_each(|(v, s)| *v += s);
            }
            film
        });
        let mut columns = Vec::new();
        let mut length = net.horizon;
        let mut x = x.to_vec();
        let mut skips = Vec::with_capacity(net.down.len());
        for (level, blocks) in net.down.iter().enumerate() {
            for block in blocks {
                x = block.forward(
                    &x,
                    rows,
                    length,
                    &films.next().expect("one FiLM per block"),
                    net.activation,
                    &mut columns,
                );
            }
            skips.push(x.clone());
            if let Some(downsample) = net.downsample.get(level) {
                x = downsample.forward(&x, rows, length, &mut columns);
                length = downsample.out_length(length);
            }
        }
        for block in &net.mid {
            x = block.forward(
                &x,
                rows,
                length,
                &films.next().expect("one FiLM per block"),
                net.activation,
                &mut columns,
            );
        }
        for ((blocks, upsample), skip) in
            net.up.iter().zip(&net.upsample).zip(skips.into_iter().rev())
        {
            let (channels, skip_channels) =
                (x.len() / (rows * length), skip.len() / (rows * length));
            let mut joined = Vec::with_capacity(x.len() + skip.len());
            for (a, b) in x.chunks_exact(channels).zip(skip.chunks_exact(skip_channels)) {
                joined.extend_from_slice(a);
                joined.extend_from_slice(b);
            }
            x = joined;
            for block in blocks {
                x = block.forward(
                    &x,
                    rows,
                    length,
                    &films.next().expect("one FiLM per block"),
                    net.activation,
                    &mut columns,
                );
            }
            // `[rows, length, 2·C]` with even and odd outputs side by side is `[rows, 2·length, C]`.
            x = upsample.forward(&x, rows, length, &mut columns);
            length *= 2;
        }
        let mut h = net.head_conv.forward(&x, rows, length, &mut columns);
        net.head_norm.apply(&mut h, rows, net.activation, None);
        net.head_out.forward(&h, rows, length, &mut columns)
    }
}

#[cfg(test)]
mod tests {
    use burn::tensor::TensorData;

    use super::*;
    use crate::{TemporalUnetConfig, init_seeded, values};

    /// The host pass against Burn's for `rows` rows evaluated as two plan slices; and each row
    /// alone the same bits as in the whole batch (a served plan must not depend on what other
    /// clients sent at the same time).
    fn assert_matches_burn(config: TemporalUnetConfig) {
        let device = msfm_testkit::device();
        let unet = init_seeded(&device, 7, |d| config.init(d)).unwrap();
        let rows = 5;
        let n = config.horizon * config.input_channels;
        let x = values(rows * n, 1);
        let cond = values(rows * config.cond_dim, 2);
        let t = 0.37f32;
        let encoded = unet.encode_condition(Tensor::<2>::from_data(
            TensorData::new(cond, [rows, config.cond_dim]),
            &device,
        ));
        let reference = host(unet.forward_rows(
            Tensor::<2>::from_data(TensorData::new(x.clone(), [rows, n]), &device),
            Tensor::<2>::full([rows, 1], t, &device),
            Some(encoded.clone()),
        ));
        let engine = HostUnet::new(&unet);
        let plan = engine.plan(Some(&host(encoded)));
        let out_width = config.horizon * config.output_channels;
        let mut ours = plan.forward(&x[..2 * n], t, 0);
        ours.extend(plan.forward(&x[2 * n..], t, 2));
        assert_eq!(ours.len(), rows * out_width);
        let scale = reference.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        for (a, b) in ours.iter().zip(&reference) {
            assert!((a - b).abs() <= 1e-5 * scale.max(1.0), "{a} against {b} (scale {scale})");
        }
        let batch = plan.forward(&x, t, 0);
        for row in 0..rows {
            let alone = plan.forward(&x[row * n..][..n], t, row);
            assert_eq!(alone, batch[row * out_width..][..out_width], "row {row} alone");
        }
    }

    #[test]
    fn the_pusht_host_pass_matches_burn() {
        assert_matches_burn(TemporalUnetConfig::pusht());
    }

    #[test]
    fn the_square_host_pass_matches_burn() {
        assert_matches_burn(TemporalUnetConfig::square());
    }

    #[test]
    fn zero_fed_film_inputs_and_an_unconditional_net_match_burn() {
        let config = crate::unconditional_mish_config();
        let device = msfm_testkit::device();
        let unet = init_seeded(&device, 3, |d| config.init(d)).unwrap();
        let x = values(2 * 12, 4);
        let reference = host(unet.forward_rows(
            Tensor::<2>::from_data(TensorData::new(x.clone(), [2, 12]), &device),
            Tensor::<2>::full([2, 1], 0.8, &device),
            None,
        ));
        let engine = HostUnet::new(&unet);
        let ours = engine.plan(None).forward(&x, 0.8, 0);
        for (a, b) in ours.iter().zip(&reference) {
            assert!((a - b).abs() <= 1e-5 * (1.0 + b.abs()), "{a} against {b}");
        }
    }
}
