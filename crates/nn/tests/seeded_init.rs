//! One test per binary: the device RNG is process-wide, so no other test may draw from it
//! between the two initialisations compared here.

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::Tensor;
use msfm_nn::{TemporalUnetConfig, init_seeded};

struct Values(Vec<f32>);

impl ModuleVisitor for Values {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0.extend(param.val().into_data().try_to_vec::<f32>().unwrap());
    }
}

fn values(net: &impl Module) -> Vec<f32> {
    let mut values = Values(Vec::new());
    net.visit(&mut values);
    assert_eq!(values.0.len(), net.num_params());
    values.0
}

#[test]
fn the_same_seed_gives_identical_weights() {
    let config = TemporalUnetConfig::square();
    let base = msfm_testkit::device();
    for device in [base.clone(), base.autodiff()] {
        // Two initialisations before either is read: lazy parameters would draw both from one
        // continuing stream and differ.
        let a = init_seeded(&device, 7, |d| config.init(d)).unwrap();
        let b = init_seeded(&device, 7, |d| config.init(d)).unwrap();
        let c = init_seeded(&device, 8, |d| config.init(d)).unwrap();
        let _noise = Tensor::<2>::random([64, 64], burn::tensor::Distribution::Default, &device);
        let a = values(&a);
        assert!(values(&b) == a, "same seed, different weights");
        assert!(values(&c) != a, "different seeds, same weights");
    }
}
