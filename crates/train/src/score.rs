//! The integrated validation score of Square plans (Appendix H): sampled plans, not velocity
//! regression, select the checkpoint a rollout would use.

use msfm_data::TargetSet;
use msfm_data::robomimic::TOKEN_DIM;
use msfm_geometry::so3::{from_row_major, geodesic_angle, projx};

use crate::error::TrainError;

/// The score of one generated token against its demonstration:
/// `(‖u − u*‖² + θ(Π(M), M*)² + (clip(g, −1, 1) − g*)²) / 7`, with `u` in σ_p units and `θ` the
/// geodesic angle after the final projection; 7 is the width of the executed command.
pub fn token_score(token: &[f64], truth: &[f64]) -> Result<f64, TrainError> {
    Ok(ScoreTerms::of_token(token, truth)?.score())
}

/// The three terms of the integrated score, each a mean over the scored tokens: where a
/// policy's score comes from (its position, its rotation or its gripper).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ScoreTerms {
    /// `‖u − u*‖²`, σ_p units.
    pub position: f64,
    /// `θ(Π(M), M*)²`, rad².
    pub rotation: f64,
    /// `(clip(g, −1, 1) − g*)²`.
    pub gripper: f64,
}

impl ScoreTerms {
    fn of_token(token: &[f64], truth: &[f64]) -> Result<Self, TrainError> {
        let position: f64 = (0..3).map(|i| (token[i] - truth[i]).powi(2)).sum();
        let rotation = projx(&from_row_major(&token[3..12]))?;
        let angle = geodesic_angle(&rotation, &from_row_major(&truth[3..12]));
        let gripper = (token[12].clamp(-1.0, 1.0) - truth[12]).powi(2);
        Ok(Self { position, rotation: angle * angle, gripper })
    }

    /// The integrated score these terms make.
    pub fn score(&self) -> f64 {
        (self.position + self.rotation + self.gripper) / 7.0
    }

    /// The mean terms over the tokens [`integrated_score`] scores.
    pub fn of_plans(
        plans: &[f64],
        truth: &TargetSet,
        rows: &[usize],
        actions: usize,
    ) -> Result<Self, TrainError> {
        let (mut sum, mut count) = (Self::default(), 0usize);
        for (token, target) in scored_tokens(plans, truth, rows, actions) {
            let terms = Self::of_token(token, target)?;
            sum = Self {
                position: sum.position + terms.position,
                rotation: sum.rotation + terms.rotation,
                gripper: sum.gripper + terms.gripper,
            };
            count += 1;
        }
        let n = count.max(1) as f64;
        Ok(Self {
            position: sum.position / n,
            rotation: sum.rotation / n,
            gripper: sum.gripper / n,
        })
    }
}

/// The first `actions` valid tokens of every plan beside their demonstrations; plan `p`
/// (`horizon × 13` values) belongs to row `rows[p]` of `truth`.
fn scored_tokens<'a>(
    plans: &'a [f64],
    truth: &'a TargetSet,
    rows: &'a [usize],
    actions: usize,
) -> impl Iterator<Item = (&'a [f64], &'a [f64])> {
    plans.chunks(truth.dim).zip(rows).flat_map(move |(plan, &row)| {
        let (mask, target) = (truth.row_mask(row), truth.target(row));
        (0..actions).filter(move |&j| mask[j]).map(move |j| {
            (&plan[j * TOKEN_DIM..(j + 1) * TOKEN_DIM], &target[j * TOKEN_DIM..(j + 1) * TOKEN_DIM])
        })
    })
}

/// The mean [`token_score`] over the first `actions` valid tokens of every plan; plan `p`
/// (`horizon × 13` values) is scored against row `rows[p]` of `truth`.
pub fn integrated_score(
    plans: &[f64],
    truth: &TargetSet,
    rows: &[usize],
    actions: usize,
) -> Result<f64, TrainError> {
    let (mut total, mut count) = (0.0, 0usize);
    for (token, target) in scored_tokens(plans, truth, rows, actions) {
        total += token_score(token, target)?;
        count += 1;
    }
    Ok(total / count.max(1) as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn token(angle: f64, position: [f64; 3], gripper: f64) -> Vec<f64> {
        let (c, s) = (angle.cos(), angle.sin());
        let mut t = position.to_vec();
        t.extend([c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0]);
        t.push(gripper);
        t
    }

    #[test]
    fn score_adds_position_angle_and_clipped_gripper_over_seven() {
        let truth = token(0.0, [0.0; 3], 1.0);
        assert_eq!(token_score(&truth, &truth).unwrap(), 0.0);
        let generated = token(0.3, [1.0, 0.0, 2.0], 3.0);
        let want = (5.0 + 0.09 + 0.0) / 7.0;
        assert!((token_score(&generated, &truth).unwrap() - want).abs() < 1e-12);
        // Off-group matrices are projected first: a scaled rotation scores as the rotation.
        let mut scaled = token(0.3, [0.0; 3], 1.0);
        scaled[3..12].iter_mut().for_each(|v| *v *= 1.5);
        assert!((token_score(&scaled, &truth).unwrap() - 0.09 / 7.0).abs() < 1e-12);
    }

    #[test]
    fn only_valid_leading_tokens_count() {
        let good = token(0.0, [0.0; 3], 1.0);
        let far = token(0.0, [7.0, 0.0, 0.0], 1.0);
        let truth = TargetSet {
            dim: 3 * TOKEN_DIM,
            targets: [good.clone(), good.clone(), good.clone()].concat(),
            conditions: Vec::new(),
            cond_dim: 0,
            mask: vec![true, false, true],
        };
        // Token 1 is padding and token 2 lies beyond the two scored actions.
        let plan = [good.clone(), far.clone(), far].concat();
        assert_eq!(integrated_score(&plan, &truth, &[0], 2).unwrap(), 0.0);
        let plan = [token(0.0, [1.0, 0.0, 0.0], 1.0), good.clone(), good].concat();
        assert!((integrated_score(&plan, &truth, &[0], 2).unwrap() - 1.0 / 7.0).abs() < 1e-12);
        let terms = ScoreTerms::of_plans(&plan, &truth, &[0], 2).unwrap();
        assert_eq!(
            terms,
            ScoreTerms { position: 1.0, rotation: 0.0, gripper: 0.0 },
            "token 0 alone is scored, 1 off in x"
        );
    }
}
