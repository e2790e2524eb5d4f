//! Reproducible parameter initialisation.

use std::sync::{Mutex, PoisonError};

use burn::backend::DispatchDevice;
use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Device, Tensor};

struct Materialize;

impl ModuleVisitor for Materialize {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        // Reading a lazy parameter draws its initial value.
        let _ = param.val();
    }
}

/// Seeds the host, builds a module with `build` and draws every parameter at once, on `device`.
///
/// Burn parameters are lazy: without the last step each one takes its value from the device
/// RNG at first use, so anything drawn in between (another module, a random tensor) would
/// change the weights. The device RNG is process-wide, so the three steps hold one process-wide
/// lock: two threads initialising at once (tests side by side, two trainers) would otherwise
/// interleave their draws and get other weights than either alone.
///
/// The parameters are drawn on a CPU backend (flex and ndarray draw the same numbers from a
/// seed) and moved to a GPU device afterwards: a GPU's RNG draws other numbers from the same
/// seed, and a run on it would start from other weights than the same run on the CPU.
pub fn init_seeded<M: Module, E>(
    device: &Device,
    seed: u64,
    build: impl FnOnce(&Device) -> Result<M, E>,
) -> Result<M, E> {
    static SEEDED: Mutex<()> = Mutex::new(());
    // A panic while holding it leaves nothing half-done that a later call would read.
    let _alone = SEEDED.lock().unwrap_or_else(PoisonError::into_inner);
    let host = drawing_device(device);
    host.seed(seed);
    let module = build(&host)?;
    module.visit(&mut Materialize);
    Ok(if host == *device { module } else { module.fork(device) })
}

/// `device` itself when it is a CPU backend, else flex with the same autodiff.
fn drawing_device(device: &Device) -> Device {
    match device.as_dispatch().clone().inner() {
        DispatchDevice::Flex(_) | DispatchDevice::NdArray(_) => device.clone(),
        _ if device.is_autodiff() => Device::flex().autodiff(),
        _ => Device::flex(),
    }
}
