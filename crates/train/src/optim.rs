//! Optimizer pieces Burn does not provide in the form we need: a step-based warmup + cosine
//! learning rate, global gradient-norm clipping, and an exponential moving average of weights.

use std::collections::HashMap;

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::optim::GradientsParams;
use burn::tensor::Tensor;

use crate::config::{LrDecay, TrainSection};

/// Learning rate at `step` (0-based): linear warmup from `peak/warmup` to `peak`, then constant
/// or cosine to `min_lr` at the last step. A pure function of the step, so resuming needs only
/// the step to restore the scheduler exactly.
pub fn learning_rate(train: &TrainSection, peak: f64, step: usize) -> f64 {
    if step < train.warmup_steps {
        return peak * (step + 1) as f64 / train.warmup_steps as f64;
    }
    match train.lr_decay {
        LrDecay::Constant => peak,
        LrDecay::Cosine => {
            let span = (train.steps - train.warmup_steps).saturating_sub(1).max(1) as f64;
            let progress = ((step - train.warmup_steps) as f64 / span).min(1.0);
            train.min_lr
                + (peak - train.min_lr) * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos())
        }
    }
}

struct SquaredNorm<'a> {
    grads: &'a GradientsParams,
    total: Option<Tensor<1>>,
}

impl ModuleVisitor for SquaredNorm<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.grads.get::<D>(param.id) {
            let s = g.powi_scalar(2).sum();
            self.total = Some(match self.total.take() {
                Some(t) => t + s,
                None => s,
            });
        }
    }
}

struct Scale<'a> {
    grads: &'a mut GradientsParams,
    factor: f64,
}

impl ModuleVisitor for Scale<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.grads.remove::<D>(param.id) {
            self.grads.register::<D>(param.id, g.mul_scalar(self.factor));
        }
    }
}

/// Global L2 norm of all gradients (PyTorch's `clip_grad_norm_` norm); rescales them to
/// `max_norm` when it is exceeded and `max_norm > 0`. Returns the norm before clipping.
pub fn clip_global_norm<M: Module>(model: &M, grads: &mut GradientsParams, max_norm: f64) -> f64 {
    let mut visitor = SquaredNorm { grads, total: None };
    model.visit(&mut visitor);
    let norm = visitor.total.map_or(0.0, |t| t.into_scalar::<f64>().sqrt());
    if max_norm > 0.0 && norm > max_norm {
        model.visit(&mut Scale { grads, factor: max_norm / (norm + 1e-6) });
    }
    norm
}

struct Collect {
    values: HashMap<ParamId, Tensor<1>>,
}

impl ModuleVisitor for Collect {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let value = param.val().detach().inner();
        let numel = value.shape().num_elements();
        self.values.insert(param.id, value.reshape([numel]));
    }
}

struct Blend {
    live: HashMap<ParamId, Tensor<1>>,
    decay: f64,
}

impl ModuleMapper for Blend {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let Some(live) = self.live.remove(&param.id) else { return param };
        let decay = self.decay;
        param.map(|ema| {
            let shape = ema.shape();
            ema.mul_scalar(decay) + live.reshape(shape).mul_scalar(1.0 - decay)
        })
    }
}

/// `ema ← d·ema + (1 − d)·live` with the warm-up `d_n = min(decay, (1 + n)/(10 + n))` at update `n`.
/// Parameters are matched by id, which `valid()`, `clone()` and optimizer steps preserve.
pub fn update_ema<M: Module>(ema: M, live: &M, decay: f64, update: usize) -> M {
    let mut collect = Collect { values: HashMap::new() };
    live.visit(&mut collect);
    let warm = ((1 + update) as f64 / (10 + update) as f64).min(decay);
    ema.map(&mut Blend { live: collect.values, decay: warm })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::TrainSection;

    fn train(warmup: usize, decay: LrDecay) -> TrainSection {
        TrainSection {
            steps: 100,
            batch_size: 1,
            warmup_steps: warmup,
            lr_decay: decay,
            min_lr: 0.1,
            grad_clip: 0.0,
            ema_decay: 0.0,
            val_every: 1,
            val_size: 1,
            patience_steps: 0,
            t_gap: 1e-6,
            log_every: 1,
            batches: crate::config::BatchOrder::Random,
            select: crate::config::Selection::Velocity,
            track_score: false,
            score_examples: 1,
            score_draws: 1,
            score_actions: 1,
        }
    }

    use burn::tensor::Device;
    use msfm_nn::MlpConfig;

    fn net(device: &Device) -> msfm_nn::Mlp {
        MlpConfig::new(2).with_hidden(vec![8]).init(device)
    }

    fn flat(model: &msfm_nn::Mlp) -> Vec<f64> {
        let mut c = Collect { values: HashMap::new() };
        model.visit(&mut c);
        let mut ids: Vec<_> = c.values.keys().copied().collect();
        ids.sort_by_key(|id| id.to_string());
        ids.iter().flat_map(|id| c.values[id].clone().try_into_vec_as::<f64>().unwrap()).collect()
    }

    #[test]
    fn global_norm_clipping_rescales_all_gradients_together() {
        let device = msfm_testkit::device().autodiff();
        let model = net(&device);
        let x = Tensor::<2>::ones([4, 2], &device).mul_scalar(3.0);
        let loss = model.forward(x, Tensor::ones([4, 1], &device), None).powi_scalar(2).sum();
        let mut grads = GradientsParams::from_grads(loss.backward(), &model);
        let before = clip_global_norm(&model, &mut grads, 0.0);
        assert!(before > 0.0);
        let max = before / 4.0;
        assert!((clip_global_norm(&model, &mut grads, max) - before).abs() < 1e-4 * before);
        let after = clip_global_norm(&model, &mut grads, 0.0);
        assert!((after - max).abs() < 1e-4 * max, "{after} vs {max}");
    }

    struct AddOne;

    impl ModuleMapper for AddOne {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            param.map(|t| t.add_scalar(1.0))
        }
    }

    #[test]
    fn ema_blends_towards_the_live_weights_with_warmup() {
        let device = msfm_testkit::device();
        let ema = net(&device).valid();
        let start = flat(&ema);
        // Same parameter ids, every weight one larger.
        let live = ema.clone().map(&mut AddOne);
        let check = |blended: &msfm_nn::Mlp, shift: f64| {
            for (x, y) in flat(blended).iter().zip(&start) {
                assert!((x - y - shift).abs() < 1e-6, "{x} vs {y} + {shift}");
            }
        };
        check(&update_ema(ema.clone(), &live, 0.5, 1_000), 0.5);
        // At update 0 the warm-up caps the decay at 1/10.
        check(&update_ema(ema, &live, 0.999, 0), 0.9);
    }

    #[test]
    fn warmup_then_cosine_hits_its_end_points() {
        let t = train(10, LrDecay::Cosine);
        assert!((learning_rate(&t, 1.0, 0) - 0.1).abs() < 1e-12);
        assert!((learning_rate(&t, 1.0, 9) - 1.0).abs() < 1e-12);
        assert!((learning_rate(&t, 1.0, 10) - 1.0).abs() < 1e-12);
        assert!((learning_rate(&t, 1.0, 99) - 0.1).abs() < 1e-12);
        let c = train(0, LrDecay::Constant);
        assert_eq!(learning_rate(&c, 0.5, 50), 0.5);
    }
}
