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

    /// The same activation on host values, in place (the host sampling pass, `host.rs`). Every
    /// one maps 0 to 0, which lets that pass skip zero-fed inputs.
    pub fn apply_slice(self, values: &mut [f32]) {
        pulp::Arch::new().dispatch(Pointwise { activation: self, values, pass: Pass::Forward });
    }

    /// [`Activation::apply_slice`], compiled into each vector extension's copy of
    /// [`Pointwise`]: one loop per activation, so that each compiles to vector code (bar the
    /// libm calls of tanh and Mish).
    #[inline(always)]
    fn apply_in_place(self, values: &mut [f32]) {
        match self {
            Self::Tanh => values.iter_mut().for_each(|v| *v = v.tanh()),
            Self::Silu => values.iter_mut().for_each(|v| *v = *v / (1.0 + exp(-*v))),
            // Burn's softplus threshold: above 20, softplus(x) = x to f32 precision.
            Self::Mish => values
                .iter_mut()
                .for_each(|v| *v *= if *v > 20.0 { *v } else { exp(*v).ln_1p() }.tanh()),
            Self::Elu => values.iter_mut().for_each(|v| {
                let negative = exp(v.min(0.0)) - 1.0;
                *v = if *v > 0.0 { *v } else { negative };
            }),
        }
    }
}

impl Activation {
    /// Multiplies `grad` by the activation's derivative, in place, at inputs `pre` whose
    /// activations are `post` (the host training pass, `host_training.rs`).
    pub(crate) fn backward_slice(self, pre: &[f32], post: &[f32], grad: &mut [f32]) {
        pulp::Arch::new().dispatch(Pointwise {
            activation: self,
            values: grad,
            pass: Pass::Backward { pre, post },
        });
    }

    /// [`Activation::backward_slice`], compiled as [`Activation::apply_in_place`] is.
    #[inline(always)]
    fn backward_in_place(self, pre: &[f32], post: &[f32], grad: &mut [f32]) {
        let sigmoid = |v: f32| 1.0 / (1.0 + exp(-v));
        let values = grad.iter_mut().zip(pre).zip(post);
        match self {
            Self::Tanh => values.for_each(|((g, _), a)| *g *= 1.0 - a * a),
            Self::Silu => values.for_each(|((g, z), _)| {
                let s = sigmoid(*z);
                *g *= s * (1.0 + z * (1.0 - s));
            }),
            // x·tanh(sp(x)): tanh(sp) + x·(1 − tanh²(sp))·sp'(x), sp' = σ below Burn's
            // softplus threshold and 1 above it.
            Self::Mish => values.for_each(|((g, z), _)| {
                let (softplus, slope) =
                    if *z > 20.0 { (*z, 1.0) } else { (exp(*z).ln_1p(), sigmoid(*z)) };
                let th = softplus.tanh();
                *g *= th + z * (1.0 - th * th) * slope;
            }),
            // `eˣ = a + 1` where `x ≤ 0`, 1 elsewhere: `a ≤ 0` exactly where `x ≤ 0`, so it is
            // `1 + min(a, 0)`, a form that vectorises (a select compiled to a branch).
            Self::Elu => grad.iter_mut().zip(post).for_each(|(g, a)| *g *= 1.0 + a.min(0.0)),
        }
    }
}

/// One activation pass as a [`pulp::WithSimd`] operation: pulp compiles it once per vector
/// extension and runs the widest the CPU has, so the plain loops above vectorise in AVX2 or
/// AVX-512 lanes rather than the baseline build's four SSE lanes (a `perf` profile of a Push-T
/// closed loop put 12 % of it in the activations, all in 4-lane code). Every value is computed
/// alone, with the same operations in the same order on every extension (no fused
/// multiply-adds), so every CPU gets the same bits.
struct Pointwise<'a> {
    activation: Activation,
    /// The values to activate, or the gradient to multiply.
    values: &'a mut [f32],
    pass: Pass<'a>,
}

enum Pass<'a> {
    Forward,
    /// At inputs `pre` whose activations are `post`.
    Backward {
        pre: &'a [f32],
        post: &'a [f32],
    },
}

impl pulp::WithSimd for Pointwise<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _: S) {
        match self.pass {
            Pass::Forward => self.activation.apply_in_place(self.values),
            Pass::Backward { pre, post } => {
                self.activation.backward_in_place(pre, post, self.values)
            }
        }
    }
}

/// `eˣ` in `f32` within 2 ulp, written so that a loop of it vectorises (libm's `expf` is one
/// call per value): `eˣ = 2ⁿ·eʳ` with `n = round(x·log₂e)` and `|r| ≤ ln2/2`, `eʳ` by Cephes'
/// degree-7 polynomial, `2ⁿ` assembled in the exponent bits. Inputs are clamped to where the
/// result is a normal float.
#[inline(always)]
fn exp(x: f32) -> f32 {
    // 1.5·2²³: adding it rounds to an integer (without SSE4.1) that then sits in the low
    // mantissa bits; taking it from there avoids a float-to-int cast, which does not vectorise.
    const ROUND: f32 = 12_582_912.0;
    let x = x.clamp(-87.336_55, 88.376_26);
    let shifted = x * std::f32::consts::LOG2_E + ROUND;
    let n = shifted - ROUND;
    let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 1.666_666_5e-1)
        * r
        + 0.5;
    let e = p * r * r + r + 1.0;
    let biased_exponent = shifted.to_bits().wrapping_sub(ROUND.to_bits()).wrapping_add(127);
    e * f32::from_bits(biased_exponent << 23)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_vectorisable_exp_is_within_two_ulp() {
        for i in -87_000..=88_000 {
            let x = i as f32 / 1000.0 + 3.7e-4;
            let (ours, exact) = (f64::from(exp(x)), f64::from(x).exp());
            assert!(
                ((ours - exact) / exact).abs() <= 2.0 * f64::from(f32::EPSILON),
                "exp({x}) = {ours}, exactly {exact}"
            );
        }
        assert_eq!(exp(-1000.0), exp(-87.336_55));
        assert!(exp(1000.0).is_finite());
    }

    #[test]
    fn every_vector_extension_gives_the_same_bits() {
        let inputs: Vec<f32> = (-3600..=3600)
            .map(|i| i as f32 / 40.0 + 1.3e-3)
            .chain([0.0, -0.0, 1e-30, -1e-30, 25.0, -100.0])
            .collect();
        let grad: Vec<f32> = inputs.iter().map(|x| 0.5 - x.sin()).collect();
        for activation in [Activation::Tanh, Activation::Silu, Activation::Mish, Activation::Elu] {
            let mut post = inputs.clone();
            activation.apply_in_place(&mut post);
            let run = |simd: &dyn Fn(Pointwise<'_>)| {
                let mut forward = inputs.clone();
                simd(Pointwise { activation, values: &mut forward, pass: Pass::Forward });
                let mut backward = grad.clone();
                simd(Pointwise {
                    activation,
                    values: &mut backward,
                    pass: Pass::Backward { pre: &inputs, post: &post },
                });
                [forward, backward]
                    .map(|values| values.iter().map(|v| v.to_bits()).collect::<Vec<u32>>())
            };
            let scalar = run(&|op| pulp::WithSimd::with_simd(op, pulp::Scalar));
            assert_eq!(
                run(&|op| pulp::Arch::new().dispatch(op)),
                scalar,
                "{activation:?}, dispatched"
            );
            #[cfg(target_arch = "x86_64")]
            {
                if let Some(v3) = pulp::x86::V3::try_new() {
                    assert_eq!(
                        run(&|op| v3.vectorize(|| pulp::WithSimd::with_simd(op, v3))),
                        scalar,
                        "{activation:?}, AVX2"
                    );
                }
                if let Some(v4) = pulp::x86::V4::try_new() {
                    assert_eq!(
                        run(&|op| v4.vectorize(|| pulp::WithSimd::with_simd(op, v4))),
                        scalar,
                        "{activation:?}, AVX-512"
                    );
                }
            }
        }
    }

    #[test]
    fn host_activations_match_burn() {
        let device = msfm_testkit::device();
        let inputs: Vec<f32> =
            (-60..=60).map(|i| i as f32 / 4.0).chain([25.0, -30.0, 0.0]).collect();
        for activation in [Activation::Tanh, Activation::Silu, Activation::Mish, Activation::Elu] {
            let burn = activation
                .forward(Tensor::<1>::from_data(
                    burn::tensor::TensorData::new(inputs.clone(), [inputs.len()]),
                    &device,
                ))
                .into_data()
                .try_to_vec::<f32>()
                .unwrap();
            let mut ours = inputs.clone();
            activation.apply_slice(&mut ours);
            for ((x, a), b) in inputs.iter().zip(&ours).zip(&burn) {
                assert!(
                    (a - b).abs() <= 1e-6 * (1.0 + b.abs()),
                    "{activation:?}({x}) = {a}, Burn {b}"
                );
            }
            let mut zero = [0.0];
            activation.apply_slice(&mut zero);
            assert_eq!(zero, [0.0], "{activation:?}(0)");
        }
    }
}
