//! Reproducible parameter initialisation.

use std::sync::{Mutex, PoisonError};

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
/// change the weights. The device RNG is process-wide, so the three steps hold one process-wide
/// lock: two threads initialising at once (tests side by side, two trainers) would otherwise
/// interleave their draws and get other weights than either alone.
pub fn init_seeded<M: Module, E>(
    device: &Device,
    seed: u64,
    build: impl FnOnce(&Device) -> Result<M, E>,
) -> Result<M, E> {
    static SEEDED: Mutex<()> = Mutex::new(());
    // A panic while holding it leaves nothing half-done that a later call would read.
    let _alone = SEEDED.lock().unwrap_or_else(PoisonError::into_inner);
    device.seed(seed);
    let module = build(device)?;
    module.visit(&mut Materialize);
    Ok(module)
}
