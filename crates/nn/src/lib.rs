//! Velocity networks `w_θ` as Burn modules (a config + module pair each).

mod activation;
mod mlp;

pub use activation::Activation;
pub use mlp::{Mlp, MlpConfig};
