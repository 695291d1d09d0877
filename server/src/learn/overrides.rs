//! Settings over a preset: what a job's `TrainSettings` and `ciqld train`'s flags each
//! convert to, and the one place that applies them to a [`TrainConfig`]. A field left `None`
//! keeps the preset's value, so `--preset paper` keeps the paper's budget and test seeds
//! unless a flag names another.
use super::confidence::ConfidenceParams;
use super::learner::{FilterForm, Init};
use super::objectives::{Algorithm, Chi2Weighting};
use super::precision::PrecisionSetting;
use super::train::{TrainConfig, WarmupPolicy};
use crate::error::Result;

/// A preset by name and the settings that replace its values.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Overrides {
    /// One of [`super::learner::PRESETS`]; empty: `default`.
    pub preset: String,
    pub updates: Option<usize>,
    pub batch: Option<usize>,
    pub hidden: Option<Vec<i64>>,
    pub critic_lr: Option<f64>,
    pub actor_lr: Option<f64>,
    pub alpha_ent: Option<f64>,
    pub gamma: Option<f64>,
    pub tau: Option<f64>,
    pub learn_temperature: Option<bool>,
    pub twin_critic: Option<bool>,
    pub lambda_min: Option<f64>,
    pub init: Option<Init>,
    pub ciqle_chi2: Option<Chi2Weighting>,
    pub filter: Option<FilterForm>,
    pub warmup_steps: Option<usize>,
    pub warmup_policy: Option<WarmupPolicy>,
    pub env_steps_per_update: Option<usize>,
    pub agent_buffer: Option<usize>,
    pub distinct_agent_batches: Option<bool>,
    pub train_horizon: Option<usize>,
    pub screen_every: Option<usize>,
    pub screen_episodes: Option<usize>,
    pub screen_horizon: Option<usize>,
    pub keep_top: Option<usize>,
    pub patience: Option<usize>,
    pub test_episodes: Option<usize>,
    pub test_seeds: Option<usize>,
    pub test_horizon: Option<usize>,
    pub checkpoint_every: Option<usize>,
    pub lr_end_factor: Option<f64>,
    pub lr_decay_updates: Option<usize>,
    pub precision: Option<PrecisionSetting>,
    pub overlap: Option<bool>,
    pub actor_polyak: Option<f64>,
    pub actor_every: Option<usize>,
    pub bc_weight: Option<f64>,
    pub grad_penalty: Option<f64>,
    pub policy_chi2: Option<f64>,
    pub bounded_q: Option<bool>,
    pub obs_norm: Option<bool>,
}

impl Overrides {
    /// The preset for `algorithm` with these values in place of its own, the confidence
    /// parameters and the seed set, checked against every bound (an error names the field).
    pub fn apply(
        &self,
        algorithm: Algorithm,
        confidence: ConfidenceParams,
        seed: u64,
    ) -> Result<TrainConfig> {
        fn set<T: Clone>(target: &mut T, value: &Option<T>) {
            if let Some(v) = value {
                *target = v.clone();
            }
        }
        let mut c = TrainConfig::preset(&self.preset, algorithm)?;
        let l = &mut c.learner;
        set(&mut l.batch, &self.batch);
        set(&mut l.hidden, &self.hidden);
        set(&mut l.critic_lr, &self.critic_lr);
        set(&mut l.actor_lr, &self.actor_lr);
        set(&mut l.alpha_ent, &self.alpha_ent);
        set(&mut l.gamma, &self.gamma);
        set(&mut l.tau, &self.tau);
        set(&mut l.learn_temperature, &self.learn_temperature);
        set(&mut l.twin_critic, &self.twin_critic);
        set(&mut l.lambda_min, &self.lambda_min);
        set(&mut l.init, &self.init);
        set(&mut l.ciqle_chi2, &self.ciqle_chi2);
        set(&mut l.filter, &self.filter);
        set(&mut l.actor_polyak, &self.actor_polyak);
        set(&mut l.actor_every, &self.actor_every);
        set(&mut l.bc_weight, &self.bc_weight);
        set(&mut l.grad_penalty, &self.grad_penalty);
        set(&mut l.policy_chi2, &self.policy_chi2);
        set(&mut l.bounded_q, &self.bounded_q);
        set(&mut l.obs_norm, &self.obs_norm);
        set(&mut c.updates, &self.updates);
        set(&mut c.warmup_steps, &self.warmup_steps);
        set(&mut c.warmup_policy, &self.warmup_policy);
        set(&mut c.env_steps_per_update, &self.env_steps_per_update);
        set(&mut c.agent_buffer, &self.agent_buffer);
        set(&mut c.distinct_agent_batches, &self.distinct_agent_batches);
        set(&mut c.train_horizon, &self.train_horizon);
        set(&mut c.screen_every, &self.screen_every);
        set(&mut c.screen_episodes, &self.screen_episodes);
        set(&mut c.screen_horizon, &self.screen_horizon);
        set(&mut c.keep_top, &self.keep_top);
        set(&mut c.patience, &self.patience);
        set(&mut c.test_episodes, &self.test_episodes);
        set(&mut c.test_seeds, &self.test_seeds);
        set(&mut c.test_horizon, &self.test_horizon);
        set(&mut c.checkpoint_every, &self.checkpoint_every);
        set(&mut c.lr_end_factor, &self.lr_end_factor);
        set(&mut c.lr_decay_updates, &self.lr_decay_updates);
        set(&mut c.precision, &self.precision);
        set(&mut c.overlap, &self.overlap);
        c.confidence = confidence;
        c.seed = seed;
        c.validate()?;
        Ok(c)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unset_fields_keep_the_presets_values() {
        let paper = Overrides { preset: "paper".into(), ..Overrides::default() };
        let c = paper.apply(Algorithm::CiqlA, ConfidenceParams::default(), 3).unwrap();
        assert_eq!(
            c,
            TrainConfig { seed: 3, ..TrainConfig::preset("paper", Algorithm::CiqlA).unwrap() }
        );
        assert_eq!((c.updates, c.test_seeds, c.learner.batch), (500_000, 10, 1024));
    }

    #[test]
    fn set_fields_replace_them_and_are_checked() {
        let o = Overrides {
            preset: "paper".into(),
            updates: Some(1000),
            batch: Some(64),
            overlap: Some(false),
            warmup_policy: Some(WarmupPolicy::Random),
            ..Overrides::default()
        };
        let c = o.apply(Algorithm::IqLearn, ConfidenceParams::default(), 0).unwrap();
        assert_eq!((c.updates, c.learner.batch, c.overlap), (1000, 64, false));
        assert_eq!(
            (c.warmup_policy, c.test_seeds, c.learner.critic_lr),
            (WarmupPolicy::Random, 10, 5e-6)
        );
        let bad = Overrides { batch: Some(0), ..Overrides::default() };
        let e = bad.apply(Algorithm::IqLearn, ConfidenceParams::default(), 0).unwrap_err();
        assert!(e.to_string().contains("batch"), "{e}");
        let unknown = Overrides { preset: "fast".into(), ..Overrides::default() };
        let e = unknown.apply(Algorithm::IqLearn, ConfidenceParams::default(), 0).unwrap_err();
        assert!(e.to_string().contains("preset"), "{e}");
    }
}
