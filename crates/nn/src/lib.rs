//! Velocity networks `w_θ` as Burn modules (a config + module pair each), and the U-Net's
//! sampling and training passes on host buffers for CPU devices ([`HostUnet`]).

mod activation;
mod cpu;
mod error;
mod host;
mod host_training;
mod init;
mod mlp;
mod sequence;
mod unet;

pub use activation::Activation;
pub use cpu::{CpuReport, KernelLevels, SimdLevel, fma_peak_gflops};
pub use error::NnError;
pub use host::{HostPlan, HostUnet};
pub use host_training::{HostGradients, HostTape};
pub use init::init_seeded;
pub use mlp::{Mlp, MlpConfig};
pub use sequence::InferenceKernels;
pub use unet::{ParameterCounts, TemporalUnet, TemporalUnetConfig};

/// Deterministic test inputs in `[−1, 1)`, different for each `salt`.
#[cfg(test)]
pub(crate) fn values(count: usize, salt: usize) -> Vec<f32> {
    (0..count).map(|i| ((i * 37 + salt * 11) % 101) as f32 / 50.0 - 1.0).collect()
}

/// A small unconditional Mish U-Net with zero-fed FiLM inputs: the paths the presets skip.
#[cfg(test)]
pub(crate) fn unconditional_mish_config() -> TemporalUnetConfig {
    TemporalUnetConfig::new(3, 3, 4, vec![8, 16], 3, 4, Activation::Mish, 1, 1, 8, 16, 0)
        .with_film_extra_dims(5)
}
