//! The temporal conditional U-Net of the paper's Push-T and Square policies (shared
//! docs/unet.md): Diffusion Policy's `ConditionalUnet1D` layout with a 2d-wide time MLP and
//! FiLM on `[time_mlp(emb(t)), c, extra]`.
//!
//! Module paths equal the reference's (`down.0.0.block1.conv`, `mid.0.film`, `upsample.1`),
//! except `time_mlp.{hidden,output}` and `head.{block,out}`, which a PyTorch `Sequential` numbers
//! `0, 2` and `0, 1`; the safetensors export renames those.

use burn::config::Config;
use burn::module::Module;
use burn::nn::conv::{Conv1d, Conv1dConfig, ConvTranspose1d, ConvTranspose1dConfig};
use burn::nn::{GroupNorm, GroupNormConfig, Linear, LinearConfig, PaddingConfig1d};
use burn::tensor::{Device, Tensor, TensorData};

use crate::activation::Activation;
use crate::error::{NnError, invalid};
use crate::sequence::{
    InferenceKernels, Kernels, conv_same, conv_stride2, conv_transpose_double, group_norm,
};

/// Configuration of [`TemporalUnet`]. [`TemporalUnetConfig::pusht`] and
/// [`TemporalUnetConfig::square`] are the paper's presets.
#[derive(Config, Debug)]
pub struct TemporalUnetConfig {
    /// Channels of the noisy action sequence (the per-step action width).
    pub input_channels: usize,
    /// Channels of the predicted velocity.
    pub output_channels: usize,
    /// Sequence length `H`; must be divisible by `2^(levels − 1)`.
    pub horizon: usize,
    /// Channel width of each level, shallowest first.
    pub widths: Vec<usize>,
    /// Kernel size of the residual-block and head convolutions (odd, "same" padding).
    pub kernel: usize,
    /// GroupNorm groups (every width must be divisible by it).
    pub groups: usize,
    /// Activation of the conv blocks, the time MLP and the FiLM input.
    pub activation: Activation,
    /// Residual blocks per encoder and per decoder level.
    pub blocks_per_level: usize,
    /// Residual blocks at the bottleneck.
    pub mid_blocks: usize,
    /// Width `d` of the sinusoidal time embedding and of the time MLP's output.
    pub time_dim: usize,
    /// Hidden width of the time MLP (the paper's nets use `2d`).
    pub time_hidden: usize,
    /// The embedding sees `time_scale · t` (diffusion-policy code feeds integer steps 0..99).
    #[config(default = 100.0)]
    pub time_scale: f64,
    /// Width of the raw condition vector (0: unconditional).
    pub cond_dim: usize,
    /// Output width of the condition encoder `Linear(cond_dim → cond_embed)`; `None` feeds the
    /// raw condition to FiLM.
    pub cond_embed: Option<usize>,
    /// Extra FiLM inputs, fed zeros. 5 reproduces the paper's parameter counts; 0 is the
    /// clean network (zero inputs make both compute the same function).
    #[config(default = 0)]
    pub film_extra_dims: usize,
}

impl TemporalUnetConfig {
    /// Push-T: 2 channels × 8 steps, widths 16/32/64, k5, 8 groups, ELU, one block per level,
    /// one middle block, d = 32, the raw 6-dim condition.
    pub fn pusht() -> Self {
        Self::new(2, 2, 8, vec![16, 32, 64], 5, 8, Activation::Elu, 1, 1, 32, 64, 6)
    }

    /// Square: 13 channels × 64 steps, widths 32/60/124, k3, 4 groups, SiLU, two blocks per level,
    /// two middle blocks, d = 78, a 118 → 74 condition encoder.
    pub fn square() -> Self {
        Self::new(13, 13, 64, vec![32, 60, 124], 3, 4, Activation::Silu, 2, 2, 78, 156, 118)
            .with_cond_embed(Some(74))
    }

    /// Width of the global FiLM vector `g = [time, condition, extra]`.
    pub fn film_dim(&self) -> usize {
        self.time_dim + self.cond_embed.unwrap_or(self.cond_dim) + self.film_extra_dims
    }

    /// Floats one sample's forward pass keeps alive, layer by layer, for memory estimates:
    /// per convolution its gathered taps (`k·C_in` per step), its output, the normalised and
    /// activated copies and the FiLM-modulated one; the skip concatenations and resampling
    /// outputs. Autodiff holds about these for the backward pass and makes gradients of the
    /// same size.
    pub fn activation_floats(&self) -> usize {
        let k = self.kernel;
        let conv = |c_in: usize, c_out: usize, length: usize| length * (k * c_in + 4 * c_out);
        let block = |c_in: usize, c_out: usize, length: usize| {
            conv(c_in, c_out, length)
                + conv(c_out, c_out, length)
                + length * (c_out + if c_in == c_out { 0 } else { c_in + c_out })
        };
        let levels = self.widths.len();
        let length = |i: usize| self.horizon >> i;
        let mut total = 0;
        let mut previous = self.input_channels;
        for (i, &w) in self.widths.iter().enumerate() {
            total += (0..self.blocks_per_level)
                .map(|j| block(if j == 0 { previous } else { w }, w, length(i)))
                .sum::<usize>();
            if i + 1 < levels {
                total += length(i) * 3 * w + length(i + 1) * w;
            }
            previous = w;
        }
        let deepest = self.widths[levels - 1];
        total += self.mid_blocks * block(deepest, deepest, length(levels - 1));
        for i in (1..levels).rev() {
            let (w, target) = (self.widths[i], self.widths[i - 1]);
            total += length(i) * 2 * w;
            total += (0..self.blocks_per_level)
                .map(|j| block(if j == 0 { 2 * w } else { target }, target, length(i)))
                .sum::<usize>();
            total += length(i - 1) * (4 * target + target);
        }
        total
            + self.horizon * (k * self.widths[0] + self.output_channels)
            + 4 * self.film_dim()
            + 2 * self.time_hidden
    }

    /// Multiply-adds of one sample's forward pass: every convolution weight once per output
    /// position (a transposed convolution's once per input position), every dense weight once.
    /// A training step costs about three times this per row (forward, and the backward
    /// pass's two products per layer), so `6 · rows · multiply_adds()` FLOP.
    pub fn multiply_adds(&self) -> usize {
        let k = self.kernel;
        let film = self.film_dim();
        let block = |c_in: usize, c_out: usize, length: usize| {
            length
                * (k * c_in * c_out
                    + k * c_out * c_out
                    + if c_in == c_out { 0 } else { c_in * c_out })
                + film * 2 * c_out
        };
        let levels = self.widths.len();
        let length = |i: usize| self.horizon >> i;
        let mut total =
            self.time_dim * self.time_hidden * 2 + self.cond_embed.map_or(0, |e| e * self.cond_dim);
        let mut previous = self.input_channels;
        for (i, &w) in self.widths.iter().enumerate() {
            total += (0..self.blocks_per_level)
                .map(|j| block(if j == 0 { previous } else { w }, w, length(i)))
                .sum::<usize>();
            if i + 1 < levels {
                total += length(i + 1) * 3 * w * w;
            }
            previous = w;
        }
        let deepest = self.widths[levels - 1];
        total += self.mid_blocks * block(deepest, deepest, length(levels - 1));
        for i in (1..levels).rev() {
            let (w, target) = (self.widths[i], self.widths[i - 1]);
            total += (0..self.blocks_per_level)
                .map(|j| block(if j == 0 { 2 * w } else { target }, target, length(i)))
                .sum::<usize>();
            total += length(i) * 4 * target * target;
        }
        let w0 = self.widths[0];
        total + self.horizon * (k * w0 * w0 + w0 * self.output_channels)
    }

    /// Floats one sample's inference pass holds at its peak, for memory estimates: without
    /// autodiff a layer's inputs are freed as it finishes, so the peak is the largest
    /// convolution (taps, output and its normalised and activated copies) beside the encoder
    /// outputs the skip connections keep.
    pub fn inference_floats(&self) -> usize {
        let levels = self.widths.len();
        let mut previous = self.input_channels;
        let (mut largest, mut skips) = (0, 0);
        for (i, &w) in self.widths.iter().enumerate() {
            let length = self.horizon >> i;
            largest = largest.max(
                length
                    * (self.kernel
                        * previous.max(w).max(if i + 1 < levels {
                            2 * self.widths[i + 1]
                        } else {
                            w
                        })
                        + 4 * w),
            );
            skips += length * w;
            previous = w;
        }
        largest + skips
    }

    /// Checks every constraint the layers impose, naming the field at fault.
    pub fn validate(&self) -> Result<(), NnError> {
        let positive = [
            ("input_channels", self.input_channels),
            ("output_channels", self.output_channels),
            ("horizon", self.horizon),
            ("kernel", self.kernel),
            ("groups", self.groups),
            ("blocks_per_level", self.blocks_per_level),
            ("time_hidden", self.time_hidden),
        ];
        for (field, value) in positive {
            if value == 0 {
                return Err(invalid(field, value, "must be at least 1"));
            }
        }
        if self.widths.is_empty() {
            return Err(invalid("widths", &self.widths, "needs at least one level"));
        }
        if let Some(w) = self.widths.iter().find(|&&w| w == 0 || w % self.groups != 0) {
            return Err(invalid(
                "widths",
                &self.widths,
                format!(
                    "every width must be a positive multiple of groups = {} ({w} is not)",
                    self.groups
                ),
            ));
        }
        if self.kernel.is_multiple_of(2) {
            return Err(invalid(
                "kernel",
                self.kernel,
                "must be odd so that 'same' padding keeps the length",
            ));
        }
        let factor = 1usize << (self.widths.len() - 1);
        if !self.horizon.is_multiple_of(factor) {
            return Err(invalid(
                "horizon",
                self.horizon,
                format!("must be divisible by 2^(levels − 1) = {factor} so the skip lengths match"),
            ));
        }
        if self.time_dim < 4 || !self.time_dim.is_multiple_of(2) {
            return Err(invalid(
                "time_dim",
                self.time_dim,
                "must be even and at least 4 (half sine, half cosine)",
            ));
        }
        if !(self.time_scale.is_finite() && self.time_scale > 0.0) {
            return Err(invalid("time_scale", self.time_scale, "must be positive and finite"));
        }
        match self.cond_embed {
            Some(0) => return Err(invalid("cond_embed", 0, "must be at least 1 (or absent)")),
            Some(_) if self.cond_dim == 0 => {
                return Err(invalid("cond_embed", self.cond_embed, "needs cond_dim > 0"));
            }
            _ => {}
        }
        Ok(())
    }

    /// Builds the network on `device`. Parameters are lazy: seed the device first and
    /// materialise them (e.g. `valid()`) before drawing anything else from its RNG.
    pub fn init(&self, device: &Device) -> Result<TemporalUnet, NnError> {
        self.validate()?;
        let film = self.film_dim();
        let block = |c_in, c_out| ResidualBlock::new(c_in, c_out, film, self, device);
        let levels = self.widths.len();
        let mut down = Vec::with_capacity(levels);
        let mut downsample = Vec::with_capacity(levels - 1);
        let mut previous = self.input_channels;
        for (i, &w) in self.widths.iter().enumerate() {
            let blocks = (0..self.blocks_per_level)
                .map(|j| block(if j == 0 { previous } else { w }, w))
                .collect();
            down.push(blocks);
            if i + 1 < levels {
                downsample.push(
                    Conv1dConfig::new(w, w, 3)
                        .with_stride(2)
                        .with_padding(PaddingConfig1d::Explicit(1, 1))
                        .init(device),
                );
            }
            previous = w;
        }
        let deepest = self.widths[levels - 1];
        let mid = (0..self.mid_blocks).map(|_| block(deepest, deepest)).collect();
        let mut up = Vec::with_capacity(levels - 1);
        let mut upsample = Vec::with_capacity(levels - 1);
        for i in (1..levels).rev() {
            let (w, target) = (self.widths[i], self.widths[i - 1]);
            let blocks = (0..self.blocks_per_level)
                .map(|j| block(if j == 0 { 2 * w } else { target }, target))
                .collect();
            up.push(blocks);
            upsample.push(
                ConvTranspose1dConfig::new([target, target], 4)
                    .with_stride(2)
                    .with_padding(1)
                    .init(device),
            );
        }
        let w0 = self.widths[0];
        let half = self.time_dim / 2;
        let frequencies = (0..half)
            .map(|i| (-(10_000f64.ln()) * i as f64 / (half - 1) as f64).exp() as f32)
            .collect();
        Ok(TemporalUnet {
            time_mlp: TimeMlp {
                hidden: LinearConfig::new(self.time_dim, self.time_hidden).init(device),
                output: LinearConfig::new(self.time_hidden, self.time_dim).init(device),
            },
            cond_encoder: self.cond_embed.map(|e| LinearConfig::new(self.cond_dim, e).init(device)),
            down,
            downsample,
            mid,
            up,
            upsample,
            head: Head {
                block: ConvNormAct::new(w0, w0, self, device),
                out: Conv1dConfig::new(w0, self.output_channels, 1).init(device),
            },
            activation: self.activation,
            input_channels: self.input_channels,
            output_channels: self.output_channels,
            horizon: self.horizon,
            frequencies,
            time_scale: self.time_scale,
            film_extra_dims: self.film_extra_dims,
        })
    }
}

/// `Linear(d, hidden) → act → Linear(hidden, d)` on the sinusoidal embedding.
#[derive(Module, Debug)]
pub(crate) struct TimeMlp {
    pub(crate) hidden: Linear,
    pub(crate) output: Linear,
}

/// `Conv1d(k, same) → GroupNorm → act`.
#[derive(Module, Debug)]
pub(crate) struct ConvNormAct {
    pub(crate) conv: Conv1d,
    pub(crate) norm: GroupNorm,
}

impl ConvNormAct {
    fn new(c_in: usize, c_out: usize, config: &TemporalUnetConfig, device: &Device) -> Self {
        let pad = config.kernel / 2;
        Self {
            conv: Conv1dConfig::new(c_in, c_out, config.kernel)
                .with_padding(PaddingConfig1d::Explicit(pad, pad))
                .init(device),
            norm: GroupNormConfig::new(config.groups, c_out).init(device),
        }
    }

    /// # Shapes
    /// - `x`: `[batch, length, c_in]` → `[batch, length, c_out]`
    fn forward(&self, x: Tensor<3>, activation: Activation, kernels: Kernels) -> Tensor<3> {
        activation.forward(group_norm(&self.norm, conv_same(&self.conv, x, kernels)))
    }
}

/// Two conv blocks with FiLM between them and a residual connection.
#[derive(Module, Debug)]
pub(crate) struct ResidualBlock {
    pub(crate) block1: ConvNormAct,
    pub(crate) film: Linear,
    pub(crate) block2: ConvNormAct,
    /// 1×1 convolution when the channel count changes, identity otherwise.
    pub(crate) skip: Option<Conv1d>,
}

impl ResidualBlock {
    fn new(
        c_in: usize,
        c_out: usize,
        film: usize,
        config: &TemporalUnetConfig,
        device: &Device,
    ) -> Self {
        Self {
            block1: ConvNormAct::new(c_in, c_out, config, device),
            film: LinearConfig::new(film, 2 * c_out).init(device),
            block2: ConvNormAct::new(c_out, c_out, config, device),
            skip: (c_in != c_out).then(|| Conv1dConfig::new(c_in, c_out, 1).init(device)),
        }
    }

    /// `h = block1(x); h = scale·h + shift` with `[scale, shift] = film(act(g))` (first half
    /// scale, no `1 +`), then `block2(h) + skip(x)`.
    ///
    /// # Shapes
    /// - `x`: `[batch, length, c_in]`, `film_input` (already activated): `[batch, g]`
    /// - output: `[batch, length, c_out]`
    fn forward(
        &self,
        x: Tensor<3>,
        film_input: Tensor<2>,
        activation: Activation,
        kernels: Kernels,
    ) -> Tensor<3> {
        let h = self.block1.forward(x.clone(), activation, kernels);
        let h = self.block2.forward(
            film_modulate(h, self.film.forward(film_input)),
            activation,
            kernels,
        );
        let residual = match &self.skip {
            Some(conv) => conv_same(conv, x, kernels),
            None => x,
        };
        h + residual
    }
}

/// `scale·h + shift` with `scale = e[:, :C]`, `shift = e[:, C:]` (Diffusion Policy's
/// `reshape(B, 2, C, 1)` order).
///
/// # Shapes
/// - `h`: `[batch, length, C]`, `e`: `[batch, 2C]` → `[batch, length, C]`
fn film_modulate(h: Tensor<3>, e: Tensor<2>) -> Tensor<3> {
    let [batch, _, channels] = h.dims();
    let e = e.reshape([batch, 1, 2 * channels]);
    let scale = e.clone().narrow(2, 0, channels);
    let shift = e.narrow(2, channels, channels);
    h * scale + shift
}

/// `ConvNormAct(w0 → w0) → Conv1d(w0 → out, 1)`.
#[derive(Module, Debug)]
pub(crate) struct Head {
    pub(crate) block: ConvNormAct,
    pub(crate) out: Conv1d,
}

fn channels_first(x: &Tensor<3>) -> [usize; 3] {
    let [batch, length, channels] = x.dims();
    [batch, channels, length]
}

/// Trainable parameters, with the condition encoder counted apart as the paper does.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ParameterCounts {
    /// Everything except the condition encoder.
    pub unet: usize,
    /// The `Linear(cond_dim → cond_embed)` encoder (0 without one).
    pub cond_encoder: usize,
}

/// The temporal U-Net `w_θ(x, t, c)` over action sequences.
#[derive(Module, Debug)]
pub struct TemporalUnet {
    pub(crate) time_mlp: TimeMlp,
    pub(crate) cond_encoder: Option<Linear>,
    pub(crate) down: Vec<Vec<ResidualBlock>>,
    pub(crate) downsample: Vec<Conv1d>,
    pub(crate) mid: Vec<ResidualBlock>,
    pub(crate) up: Vec<Vec<ResidualBlock>>,
    pub(crate) upsample: Vec<ConvTranspose1d>,
    pub(crate) head: Head,
    #[module(skip)]
    pub(crate) activation: Activation,
    pub(crate) input_channels: usize,
    pub(crate) output_channels: usize,
    pub(crate) horizon: usize,
    #[module(skip)]
    pub(crate) frequencies: Vec<f32>,
    pub(crate) time_scale: f64,
    pub(crate) film_extra_dims: usize,
}

impl TemporalUnet {
    /// Parameter counts, U-Net and condition encoder apart.
    pub fn parameter_counts(&self) -> ParameterCounts {
        let cond_encoder = self.cond_encoder.as_ref().map_or(0, |e| e.num_params());
        ParameterCounts { unet: self.num_params() - cond_encoder, cond_encoder }
    }

    /// The condition as FiLM sees it: encoded if the network has an encoder. Sampling calls
    /// this once per plan and passes the result to [`TemporalUnet::forward_encoded`] at every
    /// solver evaluation.
    ///
    /// # Shapes
    /// - `cond`: `[batch, cond_dim]` → `[batch, cond_embed or cond_dim]`
    pub fn encode_condition(&self, cond: Tensor<2>) -> Tensor<2> {
        match &self.cond_encoder {
            Some(encoder) => encoder.forward(cond),
            None => cond,
        }
    }

    /// `w_θ(x, t, c)` from the raw condition.
    ///
    /// # Shapes
    /// - `x`: `[batch, input_channels, horizon]`, `t`: `[batch, 1]`, `cond`: `[batch, cond_dim]`
    /// - output: `[batch, output_channels, horizon]`
    pub fn forward(&self, x: Tensor<3>, t: Tensor<2>, cond: Option<Tensor<2>>) -> Tensor<3> {
        let encoded = cond.map(|c| self.encode_condition(c));
        self.forward_encoded(x, t, encoded)
    }

    /// `w_θ` on flattened action sequences, the layout of the flow code: row `b` holds the
    /// horizon step by step, `[a₀, a₁, …]`, each `a_k` with `channels` entries.
    ///
    /// # Shapes
    /// - `x`: `[batch, horizon · input_channels]`, `t`: `[batch, 1]`, `cond` (encoded): `[batch, c]`
    /// - output: `[batch, horizon · output_channels]`
    pub fn forward_rows(&self, x: Tensor<2>, t: Tensor<2>, cond: Option<Tensor<2>>) -> Tensor<2> {
        self.rows_with(x, t, cond, Kernels::Live)
    }

    fn rows_with(
        &self,
        x: Tensor<2>,
        t: Tensor<2>,
        cond: Option<Tensor<2>>,
        kernels: Kernels,
    ) -> Tensor<2> {
        let batch = x.dims()[0];
        // Row-major `[horizon, channels]` rows are already the channels-last layout.
        let sequence = x.reshape([batch, self.horizon, self.input_channels]);
        let out = self.forward_channels_last(sequence, t, cond, kernels, &mut |_, _, _| {});
        out.reshape([batch, self.horizon * self.output_channels])
    }

    /// The kernels of this network rearranged once for [`TemporalUnet::forward_rows_prepared`].
    pub fn inference_kernels(&self) -> InferenceKernels {
        let mut kernels = InferenceKernels::default();
        let blocks = self.down.iter().flatten().chain(&self.mid).chain(self.up.iter().flatten());
        for block in blocks {
            kernels.add_conv(&block.block1.conv);
            kernels.add_conv(&block.block2.conv);
            if let Some(skip) = &block.skip {
                kernels.add_conv(skip);
            }
        }
        self.downsample.iter().for_each(|c| kernels.add_conv(c));
        self.upsample.iter().for_each(|c| kernels.add_transposed(c));
        kernels.add_conv(&self.head.block.conv);
        kernels.add_conv(&self.head.out);
        kernels
    }

    /// [`TemporalUnet::forward_rows`] with kernels prepared by
    /// [`TemporalUnet::inference_kernels`] from these same weights (no autodiff through them).
    ///
    /// # Shapes
    /// - as [`TemporalUnet::forward_rows`]
    pub fn forward_rows_prepared(
        &self,
        x: Tensor<2>,
        t: Tensor<2>,
        cond: Option<Tensor<2>>,
        kernels: &InferenceKernels,
    ) -> Tensor<2> {
        self.rows_with(x, t, cond, Kernels::Prepared(kernels))
    }

    /// `emb(t) = [sin(s·t·f), cos(s·t·f)]`, `f_i = exp(−ln(10⁴)·i/(d/2 − 1))`.
    ///
    /// # Shapes
    /// - `t`: `[batch, 1]` → `[batch, d]`
    fn sinusoidal_embedding(&self, t: Tensor<2>) -> Tensor<2> {
        let half = self.frequencies.len();
        let frequencies = Tensor::<2>::from_data(
            TensorData::new(self.frequencies.clone(), [1, half]),
            &t.device(),
        );
        let phase = (t * self.time_scale) * frequencies;
        Tensor::cat(vec![phase.clone().sin(), phase.cos()], 1)
    }

    /// `w_θ` given the already encoded condition (see [`TemporalUnet::encode_condition`]).
    ///
    /// # Shapes
    /// - `x`: `[batch, input_channels, horizon]`, `t`: `[batch, 1]`, `cond`: `[batch, c]`
    /// - output: `[batch, output_channels, horizon]`
    pub fn forward_encoded(
        &self,
        x: Tensor<3>,
        t: Tensor<2>,
        cond: Option<Tensor<2>>,
    ) -> Tensor<3> {
        self.forward_channels_last(x.swap_dims(1, 2), t, cond, Kernels::Live, &mut |_, _, _| {})
            .swap_dims(1, 2)
    }

    /// The forward pass on `[batch, horizon, channels]` (see `sequence.rs` for why), reporting
    /// `(stage, index, [batch, channels, length])` after every residual block, resampling layer
    /// and the head, so tests can check each stage against unet.md.
    fn forward_channels_last(
        &self,
        x: Tensor<3>,
        t: Tensor<2>,
        cond: Option<Tensor<2>>,
        kernels: Kernels,
        trace: &mut dyn FnMut(&'static str, usize, [usize; 3]),
    ) -> Tensor<3> {
        let act = self.activation;
        let batch = x.dims()[0];
        let time = self
            .time_mlp
            .output
            .forward(act.forward(self.time_mlp.hidden.forward(self.sinusoidal_embedding(t))));
        let mut global = vec![time];
        global.extend(cond);
        if self.film_extra_dims > 0 {
            global.push(Tensor::zeros([batch, self.film_extra_dims], &x.device()));
        }
        // Every FiLM layer applies the activation to the same vector first: do it once.
        let film_input = act.forward(Tensor::cat(global, 1));
        let mut x = x;
        let mut skips = Vec::with_capacity(self.down.len());
        for (level, blocks) in self.down.iter().enumerate() {
            for block in blocks {
                x = block.forward(x, film_input.clone(), act, kernels);
                trace("down", level, channels_first(&x));
            }
            skips.push(x.clone());
            if let Some(downsample) = self.downsample.get(level) {
                x = conv_stride2(downsample, x, kernels);
                trace("downsample", level, channels_first(&x));
            }
        }
        for (i, block) in self.mid.iter().enumerate() {
            x = block.forward(x, film_input.clone(), act, kernels);
            trace("mid", i, channels_first(&x));
        }
        // Decoder level i concatenates encoder level i's output; level 0's is never used (as
        // in the reference), so the stack keeps one more entry than the decoder pops.
        let decoder = self.up.iter().zip(&self.upsample).zip(skips.into_iter().rev());
        for (level, ((blocks, upsample), skip)) in decoder.enumerate() {
            x = Tensor::cat(vec![x, skip], 2);
            for block in blocks {
                x = block.forward(x, film_input.clone(), act, kernels);
                trace("up", level, channels_first(&x));
            }
            x = conv_transpose_double(upsample, x, kernels);
            trace("upsample", level, channels_first(&x));
        }
        let out = conv_same(&self.head.out, self.head.block.forward(x, act, kernels), kernels);
        trace("head", 0, channels_first(&out));
        out
    }
}

#[cfg(test)]
mod tests {
    use burn::module::{ModuleVisitor, Param};
    use burn::tensor::Gradients;

    use super::*;

    fn host_tensor<const D: usize>(shape: [usize; D], salt: f32, device: &Device) -> Tensor<D> {
        let n: usize = shape.iter().product();
        let values =
            (0..n).map(|i| ((i as f32 * 0.618 + salt).fract() - 0.5) * 2.0).collect::<Vec<_>>();
        Tensor::from_data(TensorData::new(values, shape), device)
    }

    #[test]
    fn presets_reproduce_the_papers_parameter_counts() {
        let device = msfm_testkit::device();
        let count = |config: TemporalUnetConfig| config.init(&device).unwrap().parameter_counts();
        let paper = |config: TemporalUnetConfig| config.with_film_extra_dims(5);
        assert_eq!(
            count(paper(TemporalUnetConfig::pusht())),
            ParameterCounts { unet: 156_338, cond_encoder: 0 }
        );
        assert_eq!(
            count(paper(TemporalUnetConfig::square())),
            ParameterCounts { unet: 859_347, cond_encoder: 8_806 }
        );
        assert_eq!(count(TemporalUnetConfig::pusht()).unet, 154_098);
        assert_eq!(count(TemporalUnetConfig::square()).unet, 850_707);
    }

    fn stages(config: TemporalUnetConfig) -> Vec<(&'static str, usize, [usize; 2])> {
        let device = msfm_testkit::device();
        let net = config.init(&device).unwrap();
        let batch = 3;
        let x = host_tensor([batch, config.input_channels, config.horizon], 0.1, &device);
        let cond = host_tensor([batch, config.cond_dim], 0.2, &device);
        let mut seen = Vec::new();
        let encoded = net.encode_condition(cond);
        let x = x.swap_dims(1, 2);
        net.forward_channels_last(
            x,
            Tensor::full([batch, 1], 0.3, &device),
            Some(encoded),
            Kernels::Live,
            &mut |stage, i, [b, c, h]| {
                assert_eq!(b, batch);
                seen.push((stage, i, [c, h]));
            },
        );
        seen
    }

    #[test]
    fn pusht_stage_shapes_follow_the_reference_table() {
        let expected = vec![
            ("down", 0, [16, 8]),
            ("downsample", 0, [16, 4]),
            ("down", 1, [32, 4]),
            ("downsample", 1, [32, 2]),
            ("down", 2, [64, 2]),
            ("mid", 0, [64, 2]),
            ("up", 0, [32, 2]),
            ("upsample", 0, [32, 4]),
            ("up", 1, [16, 4]),
            ("upsample", 1, [16, 8]),
            ("head", 0, [2, 8]),
        ];
        assert_eq!(stages(TemporalUnetConfig::pusht()), expected);
    }

    #[test]
    fn square_stage_shapes_follow_the_reference_table() {
        let expected = vec![
            ("down", 0, [32, 64]),
            ("down", 0, [32, 64]),
            ("downsample", 0, [32, 32]),
            ("down", 1, [60, 32]),
            ("down", 1, [60, 32]),
            ("downsample", 1, [60, 16]),
            ("down", 2, [124, 16]),
            ("down", 2, [124, 16]),
            ("mid", 0, [124, 16]),
            ("mid", 1, [124, 16]),
            ("up", 0, [60, 16]),
            ("up", 0, [60, 16]),
            ("upsample", 0, [60, 32]),
            ("up", 1, [32, 32]),
            ("up", 1, [32, 32]),
            ("upsample", 1, [32, 64]),
            ("head", 0, [13, 64]),
        ];
        assert_eq!(stages(TemporalUnetConfig::square()), expected);
    }

    #[test]
    fn multiply_adds_count_every_weight_at_every_position() {
        // Two levels of widths 8, 16 at lengths 4, 2, kernel 3, FiLM width 8 + 2 = 10:
        // down 0: 4·(3·2·8 + 3·8·8 + 2·8) + 10·16 = 1,184; downsample 2·3·8·8 = 384;
        // down 1: 2·(3·8·16 + 3·16·16 + 8·16) + 10·32 = 2,880; mid: 2·(2·3·16·16) + 320 = 3,392;
        // up: 2·(3·32·8 + 3·8·8 + 32·8) + 160 = 2,592; upsample 2·4·8·8 = 512;
        // head 4·(3·8·8 + 8·2) = 832; time MLP 2·8·16 = 256; encoder 2·3 = 6.
        let config =
            TemporalUnetConfig::new(2, 2, 4, vec![8, 16], 3, 4, Activation::Mish, 1, 1, 8, 16, 3)
                .with_cond_embed(Some(2));
        assert_eq!(
            config.multiply_adds(),
            1_184 + 384 + 2_880 + 3_392 + 2_592 + 512 + 832 + 256 + 6
        );
    }

    #[test]
    fn prepared_kernels_cover_every_convolution_and_change_nothing() {
        let device = msfm_testkit::device();
        for (config, convolutions) in
            [(TemporalUnetConfig::pusht(), 23), (TemporalUnetConfig::square(), 35)]
        {
            let net = config.init(&device).unwrap();
            let kernels = net.inference_kernels();
            assert_eq!(kernels.len(), convolutions);
            let n = config.input_channels * config.horizon;
            let x = host_tensor([2, n, 1], 0.4, &device).reshape([2, n]);
            let t = Tensor::full([2, 1], 0.25, &device);
            let cond = net.encode_condition(
                host_tensor([2, config.cond_dim, 1], 0.8, &device).reshape([2, config.cond_dim]),
            );
            let live = net.forward_rows(x.clone(), t.clone(), Some(cond.clone()));
            let prepared = net.forward_rows_prepared(x, t, Some(cond), &kernels);
            let diff = (live - prepared).abs().max().into_scalar::<f32>();
            assert_eq!(diff, 0.0);
        }
    }

    #[test]
    fn film_scale_is_the_first_half_and_shift_the_second() {
        let device = msfm_testkit::device();
        // Channels-last h: two steps of two channels, [[1, 3], [2, 4]].
        let h = Tensor::<3>::from_data(
            TensorData::new(vec![1.0f32, 3.0, 2.0, 4.0], [1, 2, 2]),
            &device,
        );
        let e = Tensor::<2>::from_data(
            TensorData::new(vec![10.0f32, 100.0, 0.5, 0.25], [1, 4]),
            &device,
        );
        let out = film_modulate(h, e).into_data().try_to_vec::<f32>().unwrap();
        assert_eq!(out, vec![10.5, 300.25, 20.5, 400.25]);
    }

    struct GradientCheck<'a> {
        grads: &'a Gradients,
        path: Vec<String>,
        film_weights: usize,
        extra_dims: usize,
        tensors: usize,
        zero: Vec<String>,
        extra_nonzero: Vec<String>,
    }

    impl ModuleVisitor for GradientCheck<'_> {
        fn enter_module(&mut self, name: &str, _: &str) {
            self.path.push(name.to_string());
        }

        fn exit_module(&mut self, _: &str, _: &str) {
            self.path.pop();
        }

        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            self.tensors += 1;
            let path = &self.path;
            let name = path.join(".");
            let tensor = param.val();
            let grad = tensor
                .grad(self.grads)
                .map(|g| g.into_data().try_to_vec::<f32>().unwrap())
                .unwrap_or_default();
            let film_weight = path.len() >= 2
                && path[path.len() - 2] == "film"
                && path[path.len() - 1] == "weight";
            self.film_weights += film_weight as usize;
            let (live, extra) = if film_weight {
                // Burn's Linear weight is [in, out]; the extra inputs are the last rows.
                let out = tensor.dims()[D - 1];
                grad.split_at(grad.len() - self.extra_dims * out)
            } else {
                (&grad[..], &[][..])
            };
            if !live.iter().any(|g| *g != 0.0) {
                self.zero.push(name.clone());
            }
            if extra.iter().any(|g| *g != 0.0) {
                self.extra_nonzero.push(name);
            }
        }
    }

    fn gradients_reach_every_parameter(config: TemporalUnetConfig, residual_blocks: usize) {
        let device = msfm_testkit::device().autodiff();
        let config = config.with_film_extra_dims(5);
        let net = config.init(&device).unwrap();
        let batch = 4;
        let x = host_tensor([batch, config.input_channels, config.horizon], 0.1, &device);
        let t = host_tensor([batch, 1], 0.7, &device).abs();
        let cond = host_tensor([batch, config.cond_dim], 0.3, &device);
        let target = host_tensor([batch, config.output_channels, config.horizon], 0.9, &device);
        let loss = (net.forward(x, t, Some(cond)) - target).powi_scalar(2).mean();
        let grads = loss.backward();
        let mut check = GradientCheck {
            grads: &grads,
            path: vec![],
            film_weights: 0,
            extra_dims: 5,
            tensors: 0,
            zero: vec![],
            extra_nonzero: vec![],
        };
        net.visit(&mut check);
        assert!(check.tensors > 40, "visited only {} tensors", check.tensors);
        assert_eq!(check.film_weights, residual_blocks);
        assert!(check.zero.is_empty(), "no gradient reaches {:?}", check.zero);
        assert!(
            check.extra_nonzero.is_empty(),
            "zero extra FiLM inputs got gradient in {:?}",
            check.extra_nonzero
        );
    }

    #[test]
    fn gradients_reach_every_pusht_parameter() {
        gradients_reach_every_parameter(TemporalUnetConfig::pusht(), 6);
    }

    #[test]
    fn gradients_reach_every_square_parameter() {
        gradients_reach_every_parameter(TemporalUnetConfig::square(), 12);
    }

    #[test]
    fn impossible_configs_name_the_field() {
        let device = msfm_testkit::device();
        let message = |config: TemporalUnetConfig| config.init(&device).unwrap_err().to_string();
        let pusht = TemporalUnetConfig::pusht;
        let cases = [
            (TemporalUnetConfig { groups: 5, ..pusht() }, "widths"),
            (TemporalUnetConfig { horizon: 6, ..pusht() }, "horizon = 6"),
            (TemporalUnetConfig { widths: vec![16, 0, 64], ..pusht() }, "widths = [16, 0, 64]"),
            (TemporalUnetConfig { widths: vec![], ..pusht() }, "widths = []"),
            (TemporalUnetConfig { kernel: 4, ..pusht() }, "kernel = 4"),
            (TemporalUnetConfig { time_dim: 7, ..pusht() }, "time_dim = 7"),
            (TemporalUnetConfig { input_channels: 0, ..pusht() }, "input_channels = 0"),
            (TemporalUnetConfig { cond_dim: 0, cond_embed: Some(8), ..pusht() }, "cond_embed"),
        ];
        for (config, expected) in cases {
            let message = message(config);
            assert!(message.contains(expected), "{message:?} does not name {expected:?}");
        }
    }
}
