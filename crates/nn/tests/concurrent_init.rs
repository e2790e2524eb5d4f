//! One test per binary: the device RNG is process-wide, so no other test may draw from it
//! while the two threads here initialise.

use std::sync::Barrier;

use burn::nn::{Linear, LinearConfig};
use burn::tensor::Device;
use msfm_nn::init_seeded;

fn weights(layer: &Linear) -> Vec<f32> {
    layer.weight.val().into_data().try_to_vec::<f32>().unwrap()
}

#[test]
fn initialisations_on_two_threads_at_once_get_the_weights_of_each_alone() {
    let device = msfm_testkit::device();
    let build = |d: &Device| Ok::<_, ()>(LinearConfig::new(256, 256).init(d));
    let alone = [3, 4].map(|seed| weights(&init_seeded(&device, seed, build).unwrap()));
    assert_ne!(alone[0], alone[1]);
    // Both threads start together, so that their initialisations overlap.
    let start = Barrier::new(2);
    std::thread::scope(|scope| {
        let workers = [0, 1].map(|k| {
            let (device, expected, start) = (&device, &alone[k], &start);
            scope.spawn(move || {
                start.wait();
                (0..200).all(|_| {
                    weights(&init_seeded(device, 3 + k as u64, build).unwrap()) == *expected
                })
            })
        });
        for worker in workers {
            assert!(
                worker.join().unwrap(),
                "a thread's weights changed while the other initialised"
            );
        }
    });
}
