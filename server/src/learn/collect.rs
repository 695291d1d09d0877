//! The agent's side of the online loop: one environment, the replay buffer its transitions
//! fill, and the behaviour policy that acts in it.
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::buffer::ReplayBuffer;
use super::evaluate::{to_action, to_f32};
use super::learner::Policy;

/// The agent's side of the loop: one environment, the buffer its transitions fill, and the
/// policy it acts with (a copy of the learner's actor with a noise stream of its own, so
/// that it can step on its own thread while the learner updates).
pub(crate) struct Collector {
    pub(crate) env: crate::sim::env::Env,
    pub(crate) agent: ReplayBuffer,
    pub(crate) obs: Vec<f64>,
    pub(crate) episode_seed: u64,
    pub(crate) policy: Policy,
    pub(crate) noise: ChaCha8Rng,
}

impl Collector {
    /// One environment step with the policy's sampled action.
    pub(crate) fn step(&mut self) {
        let action = to_action(&self.policy.act_sample(&to_f32(&self.obs), &mut self.noise));
        self.push(action);
    }

    /// One environment step with a uniform-random action (warm-up).
    pub(crate) fn step_random(&mut self, rng: &mut ChaCha8Rng) {
        self.push(std::array::from_fn(|_| rng.random_range(-1.0..=1.0)));
    }

    fn push(&mut self, action: crate::sim::Action) {
        let step = self.env.step(&action);
        // Episodes end by truncation only: the stored transition is not terminal.
        self.agent.push(&self.obs, &action, &step.observation, false);
        if step.truncated {
            self.episode_seed += 1;
            self.obs = self.env.reset(self.episode_seed);
        } else {
            self.obs = step.observation;
        }
    }
}

/// The seed of the acting policy's noise stream, apart from the learner's.
pub(crate) fn act_noise_seed(seed: u64) -> u64 {
    seed ^ 0x5eed_ac75
}
