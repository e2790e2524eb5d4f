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
pub fn init_seeded<M: Module, E>(device: &Device, seed: u64, build: impl FnOnce(&Device) -> Result<M, E>) -> Result<M, E> {
    static SEEDED: Mutex<()> = Mutex::new(());
    // A panic while holding it leaves nothing half-done that a later call would read.
    let _alone = SEEDED.lock().unwrap_or_else(PoisonError::into_inner);
    device.seed(seed);
    let module = build(device)?;
    module.visit(&mut Materialize);
    Ok(module)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::{Linear, LinearConfig};

    fn weights(layer: &Linear) -> Vec<f32> {
        layer.weight.val().into_data().try_to_vec::<f32>().unwrap()
    }

    #[test]
    fn initialisations_on_two_threads_at_once_get_the_weights_of_each_alone() {
        let device = Device::flex();
        let build = |d: &Device| Ok::<_, ()>(LinearConfig::new(256, 256).init(d));
        let alone = [3, 4].map(|seed| weights(&init_seeded(&device, seed, build).unwrap()));
        assert_ne!(alone[0], alone[1]);
        std::thread::scope(|scope| {
            let workers = [0, 1].map(|k| {
                let (device, expected) = (&device, &alone[k]);
                scope.spawn(move || (0..40).all(|_| weights(&init_seeded(device, 3 + k as u64, build).unwrap()) == *expected))
            });
            for worker in workers {
                assert!(worker.join().unwrap(), "a thread's weights changed while the other initialised");
            }
        });
    }
}
