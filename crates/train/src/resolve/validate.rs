//! Every value of a config checked, the task's section through its `TaskSection`; the error
//! names the key, the value and the rule.

use crate::config::*;
use crate::error::TrainError;

impl ExperimentConfig {
    /// Checks every value; the error names the key, the value and the rule.
    pub fn validate(&self) -> Result<(), TrainError> {
        // A leading '.' would allow `..`, a directory outside `runs/`, or a hidden one.
        let name = &self.experiment.name;
        if name.is_empty()
            || name.starts_with('.')
            || !name.chars().all(|c| c.is_ascii_alphanumeric() || "_-.".contains(c))
        {
            return Err(invalid(
                "experiment.name",
                name,
                "use letters, digits, '_', '-' or '.', not starting with '.'",
            ));
        }
        // Before anything multiplies them: a product of absurd sizes would wrap around.
        at_most("data.horizon", self.data.section().horizon(), SHAPE_LIMIT)?;
        let dim = self.data.state_dim();
        match &self.prior {
            PriorSection::Uniform(u) => {
                if u.low.len() != dim {
                    return Err(invalid(
                        "prior.low",
                        format!("{:?}", u.low),
                        "needs one value per state dimension",
                    ));
                }
                if u.high.len() != dim {
                    return Err(invalid(
                        "prior.high",
                        format!("{:?}", u.high),
                        "needs one value per state dimension",
                    ));
                }
                for (l, h) in u.low.iter().zip(&u.high) {
                    if h <= l || !l.is_finite() || !h.is_finite() {
                        return Err(invalid(
                            "prior.high",
                            format!("{:?}", u.high),
                            "must exceed prior.low in every coordinate",
                        ));
                    }
                }
            }
            PriorSection::Gaussian(g) => positive("prior.std", g.std)?,
        }
        self.data.section().validate(self)?;
        let rotations = matches!(self.geometry, GeometrySection::RotationBlocks(_));
        if rotations != matches!(self.data, DataSection::Square(_)) {
            return Err(invalid(
                "geometry.kind",
                if rotations { "rotation_blocks" } else { "affine_proxies" },
                "rotation_blocks is the known manifold of data.kind = \"square\"; other data use affine_proxies",
            ));
        }
        match (self.path.kind, rotations) {
            (TrainingPath::So3Tubular, false) => {
                return Err(invalid(
                    "path.kind",
                    "so3_tubular",
                    "needs geometry.kind = rotation_blocks",
                ));
            }
            (TrainingPath::AffineProxy, true) => {
                return Err(invalid(
                    "path.kind",
                    "affine_proxy",
                    "needs geometry.kind = affine_proxies",
                ));
            }
            _ => {}
        }
        let scored = self.train.select == Selection::IntegratedScore;
        if scored && self.train.track_score {
            return Err(invalid(
                "train.track_score",
                true,
                "train.select = \"integrated_score\" already keeps the score's best as checkpoints/best",
            ));
        }
        if scored || self.train.track_score {
            if !self.data.section().has_integrated_score() {
                let (key, value) = if scored {
                    ("train.select", "integrated_score")
                } else {
                    ("train.track_score", "true")
                };
                let reason = format!(
                    "data.kind = \"{}\" defines no integrated score (Push-T and Square do)",
                    self.data.kind()
                );
                return Err(invalid(key, value, &reason));
            }
            nonzero("train.score_examples", self.train.score_examples)?;
            nonzero("train.score_draws", self.train.score_draws)?;
            at_most("train.score_draws", self.train.score_draws, DRAWS_LIMIT)?;
            nonzero("train.score_actions", self.train.score_actions)?;
            if self.train.score_actions > self.data.section().horizon() {
                return Err(invalid(
                    "train.score_actions",
                    self.train.score_actions,
                    "must not exceed data.horizon",
                ));
            }
        }
        if let GeometrySection::AffineProxies(proxies) = &self.geometry {
            self.validate_proxies(proxies, dim)?;
        }
        nonneg("schedule.alpha0", self.schedule.alpha0)?;
        positive("schedule.beta", self.schedule.beta)?;
        match &self.model {
            ModelSection::Mlp(m) => {
                if m.hidden.is_empty() || m.hidden.contains(&0) {
                    return Err(invalid(
                        "model.hidden",
                        format!("{:?}", m.hidden),
                        "needs at least one layer, all widths >= 1",
                    ));
                }
                m.hidden.iter().try_for_each(|&h| at_most("model.hidden", h, SHAPE_LIMIT))?;
            }
            ModelSection::Unet(u) => {
                let unet = u.unet_config(dim, self.data.cond_dim())?;
                unet.widths.iter().try_for_each(|&w| at_most("model.widths", w, SHAPE_LIMIT))?;
                at_most("model.time_dim", unet.time_dim, SHAPE_LIMIT)?;
                at_most("model.time_hidden", unet.time_hidden, SHAPE_LIMIT)?;
                at_most("model.cond_embed", unet.cond_embed.unwrap_or(0), SHAPE_LIMIT)?;
            }
        }
        positive("optimizer.lr", self.optimizer.lr)?;
        for (key, v) in
            [("optimizer.beta1", self.optimizer.beta1), ("optimizer.beta2", self.optimizer.beta2)]
        {
            if !(0.0..1.0).contains(&v) {
                return Err(invalid(key, v, "must be in [0, 1)"));
            }
        }
        positive("optimizer.eps", self.optimizer.eps)?;
        nonneg("optimizer.weight_decay", self.optimizer.weight_decay)?;
        let t = &self.train;
        nonzero("train.steps", t.steps)?;
        nonzero("train.batch_size", t.batch_size)?;
        if t.warmup_steps >= t.steps && t.warmup_steps > 0 {
            return Err(invalid(
                "train.warmup_steps",
                t.warmup_steps,
                "must be smaller than train.steps",
            ));
        }
        nonneg("train.min_lr", t.min_lr)?;
        if t.min_lr > self.optimizer.lr {
            return Err(invalid("train.min_lr", t.min_lr, "must not exceed optimizer.lr"));
        }
        nonneg("train.grad_clip", t.grad_clip)?;
        if !(0.0..1.0).contains(&t.ema_decay) {
            return Err(invalid("train.ema_decay", t.ema_decay, "must be in [0, 1)"));
        }
        nonzero("train.val_every", t.val_every)?;
        nonzero("train.val_size", t.val_size)?;
        nonzero("train.log_every", t.log_every)?;
        if !(t.t_gap > 0.0 && t.t_gap < 1.0) {
            return Err(invalid("train.t_gap", t.t_gap, "must be in (0, 1)"));
        }
        let s = &self.sample;
        nonzero("sample.count", s.count)?;
        nonzero("sample.steps", s.steps)?;
        at_most("sample.steps", s.steps, STEPS_LIMIT)?;
        let delta_ok = match self.experiment.method {
            Method::Msfm => s.delta > 0.0 && s.delta < 1.0,
            Method::Fm => (0.0..1.0).contains(&s.delta),
        };
        if !delta_ok {
            return Err(invalid(
                "sample.delta",
                s.delta,
                "must be in (0, 1) for msfm and [0, 1) for fm",
            ));
        }
        Ok(())
    }

    fn validate_proxies(&self, g: &ProxySection, dim: usize) -> Result<(), TrainError> {
        if let DataSection::Ellipse(ellipse) = &self.data
            && g.neighbours >= ellipse.count
        {
            return Err(invalid(
                "geometry.neighbours",
                g.neighbours,
                "must be smaller than the number of data points",
            ));
        }
        nonzero("geometry.neighbours", g.neighbours)?;
        match (g.rank, g.energy) {
            (Some(r), None) => {
                if r == 0 || r > dim {
                    return Err(invalid(
                        "geometry.rank",
                        r,
                        "must be between 1 and the state dimension",
                    ));
                }
                // Centred on their mean, k points span at most k − 1 directions.
                if g.neighbours <= r {
                    return Err(invalid(
                        "geometry.neighbours",
                        g.neighbours,
                        &format!("a rank-{r} proxy needs at least {} neighbours", r + 1),
                    ));
                }
            }
            (None, Some(e)) => {
                if !(e > 0.0 && e <= 1.0) {
                    return Err(invalid("geometry.energy", e, "must be in (0, 1]"));
                }
            }
            _ => {
                return Err(invalid(
                    "geometry.rank",
                    format!("{:?}", g.rank),
                    "set exactly one of geometry.rank and geometry.energy",
                ));
            }
        }
        positive("geometry.action_weight", g.action_weight)?;
        if g.selector == Selector::Joint && self.data.cond_dim() == 0 {
            return Err(invalid(
                "geometry.selector",
                "joint",
                "needs a conditioned dataset; the ellipse has no condition",
            ));
        }
        Ok(())
    }
}
