//! Reproducible parameter initialisation.

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Device, Tensor};

struct Materialize;

impl ModuleVisitor for Materialize {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        // Reading a lazy parameter draws its initial value.
        let _ = param.val();
    }
}

/// Seeds `device`, builds a module with `build` and draws every parameter at once.
///
/// Burn parameters are lazy: without the last step each one takes its value from the device
/// RNG at first use, so anything drawn in between (another module, a random tensor) would
/// change the weights. The device RNG is process-wide, so two threads initialising on the same
/// backend at once still race; training initialises once, before anything else runs.
pub fn init_seeded<M: Module, E>(device: &Device, seed: u64, build: impl FnOnce(&Device) -> Result<M, E>) -> Result<M, E> {
    device.seed(seed);
    let module = build(device)?;
    module.visit(&mut Materialize);
    Ok(module)
}
