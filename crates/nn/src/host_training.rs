//! The U-Net's training pass on host `f32` buffers, for training on a CPU device: a forward
//! pass that keeps what the backward pass needs ([`HostUnet::forward_tape`]) and that backward
//! pass ([`HostTape::backward`]), which returns the gradient of every parameter.
//!
//! Burn's autodiff records each of the forward pass's ~150 tensor operations and replays a
//! backward operation for each, every one a whole-tensor pass with its own allocations; at the
//! U-Net's sizes that costs more than the products (a Push-T step was 35 ms for about
//! 0.5 GFLOP). Here every convolution's backward pass is two GEMMs on the taps its forward
//! pass kept, and normalisation, activation and FiLM are differentiated in one pass each. The
//! gradients go back into Burn's optimizer ([`HostGradients::for_each`] gives them in the
//! module's layouts), so checkpoints and optimizer state do not depend on which pass trained.
//!
//! Tested against Burn's autodiff gradients for both presets and an unconditional Mish net.

use burn::module::ParamId;
use burn::nn::conv::{Conv1d, ConvTranspose1d};
use burn::nn::{GroupNorm, Linear};
use burn::tensor::TensorData;

use crate::Activation;
use crate::host::{
    Block, Conv, Dense, HostUnet, NormAct, Stored, TRANSPOSED_BLOCKS, add_product_of, flat_index,
    modulate,
};
use crate::unet::{ResidualBlock, TemporalUnet};

/// Adds every row of `dy` (`[rows, n]`) into `sum` (`[n]`).
fn add_row_sums(sum: &mut [f32], dy: &[f32]) {
    for row in dy.chunks_exact(sum.len()) {
        sum.iter_mut().zip(row).for_each(|(s, v)| *s += v);
    }
}

impl Dense {
    /// Adds the gradients of `y = x W + b` to `grads`.
    ///
    /// # Shapes
    /// - `x`: `[rows, in]`, `dy`: `[rows, out]`
    fn add_gradients(&self, x: &[f32], dy: &[f32], grads: &mut Dense) {
        let rows = dy.len() / self.outputs;
        add_row_sums(&mut grads.bias, dy);
        add_product_of(
            &mut grads.weight,
            (x, Stored::Transposed),
            (dy, Stored::AsIs),
            self.inputs(),
            rows,
            self.outputs,
        );
    }

    /// [`Dense::add_gradients`], returning `∂/∂x`.
    ///
    /// # Shapes
    /// - `x`: `[rows, in]`, `dy`: `[rows, out]` → `[rows, in]`
    fn backward(&self, x: &[f32], dy: &[f32], grads: &mut Dense) -> Vec<f32> {
        self.add_gradients(x, dy, grads);
        let rows = dy.len() / self.outputs;
        let mut dx = vec![0.0; rows * self.inputs()];
        add_product_of(
            &mut dx,
            (dy, Stored::AsIs),
            (&self.weight, Stored::Transposed),
            rows,
            self.outputs,
            self.inputs(),
        );
        dx
    }
}

/// What a convolution's backward pass needs: its left operand (the gathered taps, or the input
/// of a 1×1 convolution) and the input's length.
struct ConvTape {
    operand: Vec<f32>,
    length: usize,
}

impl Conv {
    /// # Shapes
    /// - `x`: `[rows, length, c_in]` → `[rows, out_length, c_out]`
    fn forward_tape(&self, x: &[f32], rows: usize, length: usize) -> (Vec<f32>, ConvTape) {
        let mut operand = Vec::new();
        if self.reads_input_directly() {
            operand.extend_from_slice(x);
        } else {
            self.gather(x, rows, length, &mut operand);
        }
        (self.times_kernel(&operand), ConvTape { operand, length })
    }

    /// Adds the kernel and bias gradients to `grads`; returns `∂/∂x` (the taps' gradients
    /// scattered back to the positions they were read from).
    ///
    /// # Shapes
    /// - `dy`: `[rows, out_length, c_out]` → `[rows, length, c_in]`
    fn backward(&self, tape: &ConvTape, dy: &[f32], grads: &mut Conv) -> Vec<f32> {
        let width = self.taps * self.c_in;
        let positions = dy.len() / self.c_out;
        add_row_sums(&mut grads.bias, dy);
        add_product_of(
            &mut grads.kernel,
            (&tape.operand, Stored::Transposed),
            (dy, Stored::AsIs),
            width,
            positions,
            self.c_out,
        );
        let mut d_operand = vec![0.0; positions * width];
        add_product_of(
            &mut d_operand,
            (dy, Stored::AsIs),
            (&self.kernel, Stored::Transposed),
            positions,
            self.c_out,
            width,
        );
        if self.reads_input_directly() {
            return d_operand;
        }
        let (length, out_length) = (tape.length, self.out_length(tape.length));
        let rows = positions / out_length;
        let mut dx = vec![0.0; rows * length * self.c_in];
        for (b, sample) in dx.chunks_exact_mut(length * self.c_in).enumerate() {
            for o in 0..out_length {
                let row = &d_operand[(b * out_length + o) * width..][..width];
                for j in 0..self.taps {
                    if let Some(i) = self.source(o, j, length) {
                        let target = &mut sample[i * self.c_in..][..self.c_in];
                        target
                            .iter_mut()
                            .zip(&row[j * self.c_in..][..self.c_in])
                            .for_each(|(t, g)| *t += g);
                    }
                }
            }
        }
        dx
    }
}

/// What the backward pass of `act(GroupNorm(h))` (and FiLM after it) needs.
struct NormTape {
    /// `(h − mean)/√(var + ε)`.
    normalised: Vec<f32>,
    /// `1/√(var + ε)` per row and channel (equal within a group).
    inverse_std: Vec<f32>,
    /// The activation's input.
    pre: Vec<f32>,
    /// The activation's output (FiLM's input).
    post: Vec<f32>,
}

impl NormAct {
    /// `scale·act(GroupNorm(h)) + shift` with `film = [scale, shift]` per row (or without FiLM).
    ///
    /// # Shapes
    /// - `h`: `[rows, length, C]`, `film`: `[rows, 2C]` → `[rows, length, C]`
    fn forward_tape(
        &self,
        h: &[f32],
        rows: usize,
        activation: Activation,
        film: Option<&[f32]>,
    ) -> (Vec<f32>, NormTape) {
        let channels = self.channels();
        let length = h.len() / (rows * channels);
        let (mut mean, mut variance) = (vec![0.0f32; channels], vec![0.0f32; channels]);
        let mut normalised = vec![0.0; h.len()];
        let mut inverse_std = vec![0.0; rows * channels];
        for ((sample, out), inverse) in h
            .chunks_exact(length * channels)
            .zip(normalised.chunks_exact_mut(length * channels))
            .zip(inverse_std.chunks_exact_mut(channels))
        {
            self.moments(sample, &mut mean, &mut variance);
            inverse
                .iter_mut()
                .zip(&variance)
                .for_each(|(i, v)| *i = 1.0 / (v + self.epsilon).sqrt());
            for (step, out_step) in
                sample.chunks_exact(channels).zip(out.chunks_exact_mut(channels))
            {
                for (((o, v), m), i) in out_step.iter_mut().zip(step).zip(&mean).zip(&*inverse) {
                    *o = (v - m) * i;
                }
            }
        }
        let mut pre = normalised.clone();
        for step in pre.chunks_exact_mut(channels) {
            for ((v, g), b) in step.iter_mut().zip(&self.gamma).zip(&self.beta) {
                *v = *v * g + b;
            }
        }
        let mut post = pre.clone();
        activation.apply_slice(&mut post);
        let mut y = post.clone();
        if let Some(film) = film {
            for (b, sample) in y.chunks_exact_mut(length * channels).enumerate() {
                modulate(sample, &film[b * 2 * channels..][..2 * channels]);
            }
        }
        (y, NormTape { normalised, inverse_std, pre, post })
    }

    /// Turns `dy` into `∂/∂h` in place, adding the affine map's gradients to `grads` and, with
    /// FiLM, the gradient of `[scale, shift]` to `film_grad`.
    ///
    /// # Shapes
    /// - `dy`: `[rows, length, C]`, `film`, `film_grad`: `[rows, 2C]`
    fn backward(
        &self,
        tape: &NormTape,
        dy: &mut [f32],
        activation: Activation,
        film: Option<(&[f32], &mut [f32])>,
        grads: &mut NormAct,
    ) {
        let channels = self.channels();
        let rows = tape.inverse_std.len() / channels;
        let sample_len = dy.len() / rows;
        if let Some((film, film_grad)) = film {
            for (b, (grad, post)) in
                dy.chunks_exact_mut(sample_len).zip(tape.post.chunks_exact(sample_len)).enumerate()
            {
                let (scale, _) = film[b * 2 * channels..][..2 * channels].split_at(channels);
                let (d_scale, d_shift) =
                    film_grad[b * 2 * channels..][..2 * channels].split_at_mut(channels);
                for (g_step, a_step) in
                    grad.chunks_exact_mut(channels).zip(post.chunks_exact(channels))
                {
                    let lanes = g_step
                        .iter_mut()
                        .zip(a_step)
                        .zip(d_scale.iter_mut())
                        .zip(d_shift.iter_mut())
                        .zip(scale);
                    for ((((g, a), ds), dt), s) in lanes {
                        *ds += *g * a;
                        *dt += *g;
                        *g *= s;
                    }
                }
            }
        }
        activation.backward_slice(&tape.pre, &tape.post, dy);
        for (g_step, n_step) in
            dy.chunks_exact(channels).zip(tape.normalised.chunks_exact(channels))
        {
            for (((g, x), dg), db) in
                g_step.iter().zip(n_step).zip(grads.gamma.iter_mut()).zip(grads.beta.iter_mut())
            {
                *dg += g * x;
                *db += g;
            }
        }
        // ∂h = σ⁻¹·(∂x̂ − mean(∂x̂) − x̂·mean(∂x̂·x̂)) over each group, with ∂x̂ = γ·∂z.
        let per_group = channels / self.groups;
        let count = (sample_len / channels * per_group) as f32;
        let (mut sum_g, mut sum_gx) = (vec![0.0f32; channels], vec![0.0f32; channels]);
        for ((grad, normalised), inverse) in dy
            .chunks_exact_mut(sample_len)
            .zip(tape.normalised.chunks_exact(sample_len))
            .zip(tape.inverse_std.chunks_exact(channels))
        {
            sum_g.fill(0.0);
            sum_gx.fill(0.0);
            for (g_step, n_step) in
                grad.chunks_exact_mut(channels).zip(normalised.chunks_exact(channels))
            {
                let lanes = g_step
                    .iter_mut()
                    .zip(n_step)
                    .zip(&self.gamma)
                    .zip(sum_g.iter_mut())
                    .zip(sum_gx.iter_mut());
                for ((((g, x), gamma), sg), sgx) in lanes {
                    *g *= gamma;
                    *sg += *g;
                    *sgx += *g * x;
                }
            }
            for sums in [&mut sum_g, &mut sum_gx] {
                for group in sums.chunks_exact_mut(per_group) {
                    let mean = group.iter().sum::<f32>() / count;
                    group.fill(mean);
                }
            }
            for (g_step, n_step) in
                grad.chunks_exact_mut(channels).zip(normalised.chunks_exact(channels))
            {
                for ((((g, x), i), sg), sgx) in
                    g_step.iter_mut().zip(n_step).zip(inverse).zip(&sum_g).zip(&sum_gx)
                {
                    *g = i * (*g - sg - x * sgx);
                }
            }
        }
    }
}

struct BlockTape {
    conv1: ConvTape,
    norm1: NormTape,
    film: Vec<f32>,
    conv2: ConvTape,
    norm2: NormTape,
    skip: Option<ConvTape>,
}

impl Block {
    /// # Shapes
    /// - `x`: `[rows, length, c_in]`, `film_input` (activated): `[rows, g]` → `[rows, length, c_out]`
    fn forward_tape(
        &self,
        x: &[f32],
        rows: usize,
        length: usize,
        film_input: &[f32],
        activation: Activation,
    ) -> (Vec<f32>, BlockTape) {
        let film = self.film.forward(film_input);
        let (h, conv1) = self.conv1.forward_tape(x, rows, length);
        let (h, norm1) = self.norm1.forward_tape(&h, rows, activation, Some(&film));
        let (h, conv2) = self.conv2.forward_tape(&h, rows, length);
        let (mut out, norm2) = self.norm2.forward_tape(&h, rows, activation, None);
        let skip = match &self.skip {
            Some(conv) => {
                let (residual, tape) = conv.forward_tape(x, rows, length);
                accumulate(&mut out, &residual);
                Some(tape)
            }
            None => {
                accumulate(&mut out, x);
                None
            }
        };
        (out, BlockTape { conv1, norm1, film, conv2, norm2, skip })
    }

    /// Adds the block's gradients to `grads` and `∂/∂film_input` to `film_input_grad`; returns
    /// `∂/∂x`.
    fn backward(
        &self,
        tape: &BlockTape,
        d_out: &[f32],
        film_input: &[f32],
        film_input_grad: &mut [f32],
        activation: Activation,
        grads: &mut Block,
    ) -> Vec<f32> {
        let mut dx = match (&self.skip, &tape.skip, &mut grads.skip) {
            (Some(conv), Some(skip_tape), Some(skip_grads)) => {
                conv.backward(skip_tape, d_out, skip_grads)
            }
            _ => d_out.to_vec(),
        };
        let mut dh = d_out.to_vec();
        self.norm2.backward(&tape.norm2, &mut dh, activation, None, &mut grads.norm2);
        let mut dh = self.conv2.backward(&tape.conv2, &dh, &mut grads.conv2);
        let mut film_grad = vec![0.0; tape.film.len()];
        self.norm1.backward(
            &tape.norm1,
            &mut dh,
            activation,
            Some((&tape.film, &mut film_grad)),
            &mut grads.norm1,
        );
        let d_input = self.conv1.backward(&tape.conv1, &dh, &mut grads.conv1);
        accumulate(&mut dx, &d_input);
        let d_film_input = self.film.backward(film_input, &film_grad, &mut grads.film);
        accumulate(film_input_grad, &d_film_input);
        dx
    }
}

/// One forward pass of [`HostUnet::forward_tape`]: its output and what its backward pass needs.
pub struct HostTape {
    rows: usize,
    output: Vec<f32>,
    raw_cond: Vec<f32>,
    embedding: Vec<f32>,
    time_hidden_pre: Vec<f32>,
    time_hidden: Vec<f32>,
    /// `[time_mlp(emb(t)), c, 0]` per row, before and after the activation.
    film_pre: Vec<f32>,
    film_input: Vec<f32>,
    /// Per residual block in [`HostUnet::blocks`] order.
    blocks: Vec<BlockTape>,
    downsample: Vec<ConvTape>,
    /// Per decoder level: its `[x, skip]` channel counts, its upsampling tape.
    up: Vec<(usize, usize, ConvTape)>,
    head_conv: ConvTape,
    head_norm: NormTape,
    head_out: ConvTape,
}

/// Gradients of every parameter of a [`HostUnet`], in its layouts (a copy of the network
/// holding gradients instead of weights).
pub struct HostGradients(HostUnet);

impl HostUnet {
    /// `w_θ(x, t, c)` per row (each row its own time), keeping what [`HostTape::backward`]
    /// needs. `cond` is the raw condition: a network with an encoder encodes it here.
    ///
    /// # Shapes
    /// - `x`: `[rows, horizon · input_channels]`, `t`: `[rows]`, `cond`: `[rows, cond_dim]`
    pub fn forward_tape(&self, x: &[f32], t: &[f32], cond: Option<&[f32]>) -> HostTape {
        let rows = t.len();
        let act = self.activation;
        let raw_cond = cond.map_or_else(Vec::new, <[f32]>::to_vec);
        let embedding: Vec<f32> = t.iter().flat_map(|&ti| self.time_embedding(ti)).collect();
        let time_hidden_pre = self.time_hidden.forward(&embedding);
        let mut time_hidden = time_hidden_pre.clone();
        act.apply_slice(&mut time_hidden);
        let time = self.time_output.forward(&time_hidden);
        let encoded = match &self.cond_encoder {
            Some(encoder) => encoder.forward(&raw_cond),
            None => raw_cond.clone(),
        };
        let time_dim = self.time_output.outputs;
        let width = time_dim + self.cond_width + self.film_extra_dims;
        let mut film_pre = vec![0.0; rows * width];
        for (b, row) in film_pre.chunks_exact_mut(width).enumerate() {
            row[..time_dim].copy_from_slice(&time[b * time_dim..][..time_dim]);
            row[time_dim..][..self.cond_width]
                .copy_from_slice(&encoded[b * self.cond_width..][..self.cond_width]);
        }
        let mut film_input = film_pre.clone();
        act.apply_slice(&mut film_input);

        let mut blocks = Vec::new();
        let mut block = |block: &Block, x: &[f32], length: usize| {
            let (out, tape) = block.forward_tape(x, rows, length, &film_input, act);
            blocks.push(tape);
            out
        };
        let mut length = self.horizon;
        let mut x = x.to_vec();
        let (mut skips, mut downsample) = (Vec::new(), Vec::new());
        for (level, level_blocks) in self.down.iter().enumerate() {
            for b in level_blocks {
                x = block(b, &x, length);
            }
            skips.push(x.clone());
            if let Some(conv) = self.downsample.get(level) {
                let (out, tape) = conv.forward_tape(&x, rows, length);
                (x, length) = (out, conv.out_length(length));
                downsample.push(tape);
            }
        }
        for b in &self.mid {
            x = block(b, &x, length);
        }
        let mut up = Vec::new();
        for ((level_blocks, upsample), skip) in
            self.up.iter().zip(&self.upsample).zip(skips.into_iter().rev())
        {
            let (channels, skip_channels) =
                (x.len() / (rows * length), skip.len() / (rows * length));
            x = join_channels(&x, &skip, channels, skip_channels);
            for b in level_blocks {
                x = block(b, &x, length);
            }
            // `[rows, length, 2·C]` with even and odd outputs side by side is `[rows, 2·length, C]`.
            let (out, tape) = upsample.forward_tape(&x, rows, length);
            up.push((channels, skip_channels, tape));
            (x, length) = (out, 2 * length);
        }
        let (h, head_conv) = self.head_conv.forward_tape(&x, rows, length);
        let (h, head_norm) = self.head_norm.forward_tape(&h, rows, act, None);
        let (output, head_out) = self.head_out.forward_tape(&h, rows, length);
        HostTape {
            rows,
            output,
            raw_cond,
            embedding,
            time_hidden_pre,
            time_hidden,
            film_pre,
            film_input,
            blocks,
            downsample,
            up,
            head_conv,
            head_norm,
            head_out,
        }
    }
}

/// `[a, b]` channel by channel at every position.
fn join_channels(a: &[f32], b: &[f32], a_channels: usize, b_channels: usize) -> Vec<f32> {
    let mut joined = Vec::with_capacity(a.len() + b.len());
    for (x, y) in a.chunks_exact(a_channels).zip(b.chunks_exact(b_channels)) {
        joined.extend_from_slice(x);
        joined.extend_from_slice(y);
    }
    joined
}

/// The inverse of [`join_channels`].
fn split_channels(joined: &[f32], a_channels: usize, b_channels: usize) -> (Vec<f32>, Vec<f32>) {
    let steps = joined.len() / (a_channels + b_channels);
    let (mut a, mut b) =
        (Vec::with_capacity(steps * a_channels), Vec::with_capacity(steps * b_channels));
    for step in joined.chunks_exact(a_channels + b_channels) {
        a.extend_from_slice(&step[..a_channels]);
        b.extend_from_slice(&step[a_channels..]);
    }
    (a, b)
}

/// `d += g` elementwise.
fn accumulate(d: &mut [f32], g: &[f32]) {
    d.iter_mut().zip(g).for_each(|(d, g)| *d += g);
}

impl HostTape {
    /// The forward pass's output, `[rows, horizon · output_channels]`.
    pub fn output(&self) -> &[f32] {
        &self.output
    }

    /// The gradients of a loss whose gradient with respect to the output is `d_output`
    /// (`[rows, horizon · output_channels]`), for the network `net` that made this tape.
    pub fn backward(&self, net: &HostUnet, d_output: &[f32]) -> HostGradients {
        assert_eq!(d_output.len(), self.output.len(), "the output gradient must match the output");
        let act = net.activation;
        let mut grads = HostGradients::zeros(net);
        let HostUnet {
            cond_encoder,
            time_hidden,
            time_output,
            down,
            downsample,
            mid,
            up,
            upsample,
            head_conv,
            head_norm,
            head_out,
            ..
        } = &mut grads.0;
        let mut dh = net.head_out.backward(&self.head_out, d_output, head_out);
        net.head_norm.backward(&self.head_norm, &mut dh, act, None, head_norm);
        let mut dx = net.head_conv.backward(&self.head_conv, &dh, head_conv);

        // Blocks in exactly the reverse of the forward pass's order, which is `blocks()`'s.
        let mut film_input_grad = vec![0.0; self.film_input.len()];
        let net_blocks: Vec<&Block> = net.blocks().collect();
        let block_grads: Vec<&mut Block> = down
            .iter_mut()
            .flatten()
            .chain(mid.iter_mut())
            .chain(up.iter_mut().flatten())
            .collect();
        let mut pending = net_blocks.into_iter().zip(&self.blocks).zip(block_grads).rev();
        let mut back = |dx: &[f32]| {
            let ((block, tape), block_grads) = pending.next().expect("one tape per block");
            block.backward(tape, dx, &self.film_input, &mut film_input_grad, act, block_grads)
        };
        let levels = net.down.len();
        let mut skip_grads: Vec<Option<Vec<f32>>> = vec![None; levels];
        let decoder = net
            .up
            .iter()
            .zip(&net.upsample)
            .zip(&self.up)
            .zip(upsample.iter_mut())
            .enumerate()
            .rev();
        for (u, (((level_blocks, conv), (channels, skip_channels, tape)), conv_grads)) in decoder {
            dx = conv.backward(tape, &dx, conv_grads);
            for _ in level_blocks {
                dx = back(&dx);
            }
            let (d_x, d_skip) = split_channels(&dx, *channels, *skip_channels);
            skip_grads[levels - 1 - u] = Some(d_skip);
            dx = d_x;
        }
        for _ in &net.mid {
            dx = back(&dx);
        }
        for level in (0..levels).rev() {
            if let Some(conv) = net.downsample.get(level) {
                dx = conv.backward(&self.downsample[level], &dx, &mut downsample[level]);
            }
            if let Some(d_skip) = &skip_grads[level] {
                accumulate(&mut dx, d_skip);
            }
            for _ in &net.down[level] {
                dx = back(&dx);
            }
        }

        // The FiLM input `act([time, c, 0])` back to the time MLP and the condition encoder.
        act.backward_slice(&self.film_pre, &self.film_input, &mut film_input_grad);
        let time_dim = net.time_output.outputs;
        let width = film_input_grad.len() / self.rows;
        let row_part = |offset: usize, count: usize| -> Vec<f32> {
            film_input_grad
                .chunks_exact(width)
                .flat_map(|row| row[offset..][..count].iter().copied())
                .collect()
        };
        let mut d_hidden =
            net.time_output.backward(&self.time_hidden, &row_part(0, time_dim), time_output);
        act.backward_slice(&self.time_hidden_pre, &self.time_hidden, &mut d_hidden);
        net.time_hidden.add_gradients(&self.embedding, &d_hidden, time_hidden);
        if let (Some(encoder), Some(encoder_grads)) = (&net.cond_encoder, cond_encoder) {
            encoder.add_gradients(
                &self.raw_cond,
                &row_part(time_dim, net.cond_width),
                encoder_grads,
            );
        }
        grads
    }
}

impl Dense {
    fn tensors_mut(&mut self) -> [&mut Vec<f32>; 2] {
        [&mut self.weight, &mut self.bias]
    }
}

impl Conv {
    fn tensors_mut(&mut self) -> [&mut Vec<f32>; 2] {
        [&mut self.kernel, &mut self.bias]
    }
}

impl NormAct {
    fn tensors_mut(&mut self) -> [&mut Vec<f32>; 2] {
        [&mut self.gamma, &mut self.beta]
    }
}

impl Block {
    fn tensors_mut(&mut self) -> Vec<&mut Vec<f32>> {
        let mut tensors: Vec<&mut Vec<f32>> = Vec::new();
        tensors.extend(self.conv1.tensors_mut());
        tensors.extend(self.norm1.tensors_mut());
        tensors.extend(self.film.tensors_mut());
        tensors.extend(self.conv2.tensors_mut());
        tensors.extend(self.norm2.tensors_mut());
        tensors.extend(self.skip.iter_mut().flat_map(Conv::tensors_mut));
        tensors
    }
}

impl HostGradients {
    fn zeros(net: &HostUnet) -> Self {
        let mut grads = Self(net.clone());
        grads.tensors_mut().into_iter().for_each(|t| t.fill(0.0));
        grads
    }

    /// Every parameter's buffer, in one fixed order.
    fn tensors_mut(&mut self) -> Vec<&mut Vec<f32>> {
        let net = &mut self.0;
        let mut tensors: Vec<&mut Vec<f32>> = Vec::new();
        tensors.extend(net.cond_encoder.iter_mut().flat_map(Dense::tensors_mut));
        tensors.extend(net.time_hidden.tensors_mut());
        tensors.extend(net.time_output.tensors_mut());
        for block in net
            .down
            .iter_mut()
            .flatten()
            .chain(net.mid.iter_mut())
            .chain(net.up.iter_mut().flatten())
        {
            tensors.extend(block.tensors_mut());
        }
        tensors.extend(
            net.downsample.iter_mut().chain(net.upsample.iter_mut()).flat_map(Conv::tensors_mut),
        );
        tensors.extend(net.head_conv.tensors_mut());
        tensors.extend(net.head_norm.tensors_mut());
        tensors.extend(net.head_out.tensors_mut());
        tensors
    }

    /// Adds `other`'s gradients (of another batch of rows) to these.
    pub fn add(&mut self, mut other: HostGradients) {
        for (mine, theirs) in self.tensors_mut().into_iter().zip(other.tensors_mut()) {
            accumulate(mine, theirs);
        }
    }

    /// Calls `f` with the id and the gradient of every parameter of `unet` (the network the
    /// [`HostUnet`] was made from), in the parameter's own shape and layout.
    pub fn for_each(&self, unet: &TemporalUnet, f: &mut dyn FnMut(ParamId, TensorData)) {
        let g = &self.0;
        if let (Some(linear), Some(grads)) = (&unet.cond_encoder, &g.cond_encoder) {
            dense_gradients(linear, grads, f);
        }
        dense_gradients(&unet.time_mlp.hidden, &g.time_hidden, f);
        dense_gradients(&unet.time_mlp.output, &g.time_output, f);
        let blocks = unet.down.iter().flatten().chain(&unet.mid).chain(unet.up.iter().flatten());
        for (block, grads) in blocks.zip(g.blocks()) {
            block_gradients(block, grads, f);
        }
        for (conv, grads) in unet.downsample.iter().zip(&g.downsample) {
            conv_gradients(conv, grads, f);
        }
        for (conv, grads) in unet.upsample.iter().zip(&g.upsample) {
            transposed_gradients(conv, grads, f);
        }
        conv_gradients(&unet.head.block.conv, &g.head_conv, f);
        norm_gradients(&unet.head.block.norm, &g.head_norm, f);
        conv_gradients(&unet.head.out, &g.head_out, f);
    }
}

fn emit(id: ParamId, values: Vec<f32>, shape: &[usize], f: &mut dyn FnMut(ParamId, TensorData)) {
    f(id, TensorData::new(values, shape.to_vec()));
}

fn dense_gradients(linear: &Linear, grads: &Dense, f: &mut dyn FnMut(ParamId, TensorData)) {
    emit(linear.weight.id, grads.weight.clone(), &linear.weight.dims(), f);
    if let Some(bias) = &linear.bias {
        emit(bias.id, grads.bias.clone(), &[grads.outputs], f);
    }
}

/// The `[taps·c_in, c_out]` kernel gradient back in `Conv1d`'s `[c_out, c_in, taps]`.
fn conv_gradients(conv: &Conv1d, grads: &Conv, f: &mut dyn FnMut(ParamId, TensorData)) {
    let [c_out, c_in, taps] = conv.weight.dims();
    let mut weight = Vec::with_capacity(c_out * c_in * taps);
    for co in 0..c_out {
        for ci in 0..c_in {
            weight.extend((0..taps).map(|j| grads.kernel[flat_index(co, ci, j, c_in, c_out)]));
        }
    }
    emit(conv.weight.id, weight, &[c_out, c_in, taps], f);
    if let Some(bias) = &conv.bias {
        emit(bias.id, grads.bias.clone(), &[c_out], f);
    }
}

/// The three-tap kernel's gradient back in `ConvTranspose1d`'s `[c_in, c_out, 4]` (the zero
/// blocks are not weights), the bias gradient summed over the even and odd halves.
fn transposed_gradients(
    conv: &ConvTranspose1d,
    grads: &Conv,
    f: &mut dyn FnMut(ParamId, TensorData),
) {
    let [c_in, c_out, taps] = conv.weight.dims();
    let mut weight = vec![0.0; c_in * c_out * taps];
    for (tap, half, k) in TRANSPOSED_BLOCKS {
        for ci in 0..c_in {
            for co in 0..c_out {
                weight[(ci * c_out + co) * taps + k] =
                    grads.kernel[(tap * c_in + ci) * 2 * c_out + half * c_out + co];
            }
        }
    }
    emit(conv.weight.id, weight, &[c_in, c_out, taps], f);
    if let Some(bias) = &conv.bias {
        let (even, odd) = grads.bias.split_at(c_out);
        emit(bias.id, even.iter().zip(odd).map(|(a, b)| a + b).collect(), &[c_out], f);
    }
}

fn norm_gradients(norm: &GroupNorm, grads: &NormAct, f: &mut dyn FnMut(ParamId, TensorData)) {
    if let (Some(gamma), Some(beta)) = (&norm.gamma, &norm.beta) {
        emit(gamma.id, grads.gamma.clone(), &[grads.channels()], f);
        emit(beta.id, grads.beta.clone(), &[grads.channels()], f);
    }
}

fn block_gradients(block: &ResidualBlock, grads: &Block, f: &mut dyn FnMut(ParamId, TensorData)) {
    conv_gradients(&block.block1.conv, &grads.conv1, f);
    norm_gradients(&block.block1.norm, &grads.norm1, f);
    dense_gradients(&block.film, &grads.film, f);
    conv_gradients(&block.block2.conv, &grads.conv2, f);
    norm_gradients(&block.block2.norm, &grads.norm2, f);
    if let (Some(conv), Some(skip)) = (&block.skip, &grads.skip) {
        conv_gradients(conv, skip, f);
    }
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use burn::module::{Module, ModuleVisitor, Param};
    use burn::tensor::{Gradients, Tensor};

    use super::*;
    use crate::{TemporalUnetConfig, init_seeded, values};

    /// Every parameter's gradient from Burn's autodiff, by id.
    struct BurnGradients<'a> {
        grads: &'a Gradients,
        found: HashMap<ParamId, Vec<f32>>,
        tensors: usize,
    }

    impl ModuleVisitor for BurnGradients<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            self.tensors += 1;
            if let Some(g) = param.val().grad(self.grads) {
                self.found
                    .insert(param.id, g.into_data().convert::<f32>().try_to_vec::<f32>().unwrap());
            }
        }
    }

    /// The host gradients of `Σ r·w` (rows split in two tapes) against Burn's, parameter by
    /// parameter, relative to each parameter's largest gradient.
    fn assert_gradients_match_burn(config: TemporalUnetConfig) {
        let device = msfm_testkit::device().autodiff();
        let unet = init_seeded(&device, 5, |d| config.init(d)).unwrap();
        let rows = 5;
        let (n, out) =
            (config.horizon * config.input_channels, config.horizon * config.output_channels);
        let x = values(rows * n, 1);
        let t: Vec<f32> = (0..rows).map(|i| 0.13 + 0.17 * i as f32).collect();
        let cond = values(rows * config.cond_dim, 2);
        let r = values(rows * out, 3);
        let tensor = |v: &[f32], shape: [usize; 2]| {
            Tensor::<2>::from_data(TensorData::new(v.to_vec(), shape), &device)
        };
        let cond_tensor = (config.cond_dim > 0)
            .then(|| unet.encode_condition(tensor(&cond, [rows, config.cond_dim])));
        let w = unet.forward_rows(tensor(&x, [rows, n]), tensor(&t, [rows, 1]), cond_tensor);
        let reference = w.clone().into_data().convert::<f32>().try_to_vec::<f32>().unwrap();
        let burn_grads = (w * tensor(&r, [rows, out])).sum().backward();
        let mut visitor = BurnGradients { grads: &burn_grads, found: HashMap::new(), tensors: 0 };
        unet.visit(&mut visitor);

        let net = HostUnet::new(&unet);
        let split = 2;
        let cond_part = |range: std::ops::Range<usize>| {
            (config.cond_dim > 0)
                .then(|| cond[range.start * config.cond_dim..range.end * config.cond_dim].to_vec())
        };
        let first = net.forward_tape(&x[..split * n], &t[..split], cond_part(0..split).as_deref());
        let second =
            net.forward_tape(&x[split * n..], &t[split..], cond_part(split..rows).as_deref());
        let output: Vec<f32> = first.output().iter().chain(second.output()).copied().collect();
        for (a, b) in output.iter().zip(&reference) {
            assert!((a - b).abs() <= 1e-5 * (1.0 + b.abs()), "output {a} against Burn's {b}");
        }
        let mut grads = first.backward(&net, &r[..split * out]);
        grads.add(second.backward(&net, &r[split * out..]));
        let mut seen = 0;
        grads.for_each(&unet, &mut |id, data| {
            seen += 1;
            let ours = data.clone().try_to_vec::<f32>().unwrap();
            let theirs = &visitor.found[&id];
            assert_eq!(ours.len(), theirs.len());
            let scale = theirs.iter().fold(0.0f32, |m, v| m.max(v.abs())).max(1e-3);
            for (a, b) in ours.iter().zip(theirs) {
                assert!(
                    (a - b).abs() <= 2e-4 * scale,
                    "gradient {a} against Burn's {b} (largest {scale}), shape {:?}",
                    data.shape()
                );
            }
        });
        assert_eq!(seen, visitor.tensors, "every parameter has a gradient");
    }

    #[test]
    fn pusht_gradients_match_burn() {
        assert_gradients_match_burn(TemporalUnetConfig::pusht());
    }

    #[test]
    fn square_gradients_match_burn() {
        assert_gradients_match_burn(TemporalUnetConfig::square());
    }

    #[test]
    fn unconditional_mish_gradients_with_zero_fed_film_inputs_match_burn() {
        assert_gradients_match_burn(crate::unconditional_mish_config());
    }
}
