//! Velocity networks `w_θ` as Burn modules (a config + module pair each).

mod activation;
mod error;
mod init;
mod mlp;
mod unet;

pub use activation::Activation;
pub use error::NnError;
pub use init::init_seeded;
pub use mlp::{Mlp, MlpConfig};
pub use unet::{ParameterCounts, TemporalUnet, TemporalUnetConfig};
