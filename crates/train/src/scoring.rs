//! The selection score at every validation: fixed validation examples and Gaussian draws,
//! planned with the weights being validated and scored with the task's integrated score, so
//! scores at different steps compare the same plans.

use burn::tensor::Device;
use msfm_data::TargetSet;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

use crate::error::TrainError;
use crate::experiment::Experiment;
use crate::network::VelocityNet;

/// The fixed validation examples and Gaussian draws the score is computed on at every
/// validation, so scores at different steps compare the same plans.
pub struct ScoreSet {
    rows: Vec<usize>,
    x0: Vec<f64>,
    conditions: Vec<f64>,
}

/// Seeds the score's examples and draws apart from training and the velocity validation.
const SCORE_SEED_SALT: u64 = 0x5c0e_1a7e_5eed_0002;

impl ScoreSet {
    /// `train.score_examples` distinct rows of `validation` (all of them if fewer), each with
    /// `train.score_draws` sources from `seed`.
    pub fn draw(exp: &Experiment, validation: &TargetSet, seed: u64) -> Self {
        let train = &exp.config.train;
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ SCORE_SEED_SALT);
        let mut order: Vec<usize> = (0..validation.len()).collect();
        order.shuffle(&mut rng);
        order.truncate(train.score_examples);
        let rows: Vec<usize> =
            order.iter().flat_map(|&r| std::iter::repeat_n(r, train.score_draws)).collect();
        let x0 = exp.prior.sample(&mut rng, rows.len());
        let conditions = rows.iter().flat_map(|&r| validation.condition(r).to_vec()).collect();
        Self { rows, x0, conditions }
    }

    /// Plans every example with `network` under the config's sampler and scores them against
    /// `validation` with the task's integrated score.
    pub fn score(
        &self,
        exp: &Experiment,
        network: &VelocityNet,
        validation: &TargetSet,
        device: &Device,
    ) -> Result<f64, TrainError> {
        let s = &exp.config.sample;
        let solver = exp.solver(s.steps, s.method, s.delta)?;
        let plans = exp.plan(
            network,
            self.x0.clone(),
            Some(self.conditions.clone()),
            &solver,
            device,
            |_, _, _| {},
        )?;
        exp.task.score(&plans, validation, &self.rows)
    }
}
