//! Acting: the policy apart from the learner ([`Policy`]), the observation normalisation
//! ([`ObsNorm`]) and the forward passes both use.
use rand_chacha::ChaCha8Rng;
use tch::{Device, Kind, Tensor};

use super::super::nets::{Actor, Params, standard_normal};

/// Observations as the networks see them: (obs - mean) / std, the expert set's mean and
/// standard deviation per observation number (a std below [`ObsNorm::STD_FLOOR`] counts as
/// the floor, so constant numbers are centred, not blown up).
#[derive(Debug)]
pub struct ObsNorm {
    pub mean: Tensor,
    pub std: Tensor,
}

impl ObsNorm {
    pub const STD_FLOOR: f64 = 1e-3;

    /// From per-number means and standard deviations.
    pub fn new(mean: &[f32], std: &[f32], device: Device) -> Self {
        let row = |v: &[f32]| Tensor::from_slice(v).reshape([1, -1]).to_device(device);
        Self { mean: row(mean), std: row(std).clamp_min(Self::STD_FLOOR) }
    }

    /// The mean and standard deviation of the rows of `obs` [N, O].
    pub fn of(obs: &Tensor) -> Self {
        let mean = obs.mean_dim(0, true, Kind::Float);
        let std = obs.std_dim(0, false, true).clamp_min(Self::STD_FLOOR);
        Self { mean, std }
    }

    pub fn apply(&self, obs: &Tensor) -> Tensor {
        (obs - &self.mean) / &self.std
    }

    pub fn copy(&self) -> Self {
        Self { mean: self.mean.copy(), std: self.std.copy() }
    }

    /// Named tensors (what a checkpoint stores).
    pub fn named(&self) -> Vec<(String, Tensor)> {
        vec![("mean".to_owned(), self.mean.copy()), ("std".to_owned(), self.std.copy())]
    }

    pub fn from_named(saved: &std::collections::HashMap<String, Tensor>) -> Option<Self> {
        Some(Self { mean: saved.get("mean")?.copy(), std: saved.get("std")?.copy() })
    }
}

/// The actor with a float32 copy of its weights, apart from the learner: the environment
/// acts with it on its own thread while the learner updates (and evaluations run with it).
pub struct Policy {
    pub(super) actor: Actor,
    pub(super) params: Params,
    pub(super) norm: Option<ObsNorm>,
    pub(super) obs_dim: i64,
    pub(super) act_dim: i64,
    pub(super) device: Device,
}

impl Policy {
    pub fn act_dim(&self) -> usize {
        self.act_dim as usize
    }

    fn acting(&self) -> Acting<'_> {
        Acting {
            actor: &self.actor,
            params: &self.params,
            norm: self.norm.as_ref(),
            obs_dim: self.obs_dim,
            act_dim: self.act_dim,
            device: self.device,
        }
    }

    /// The mean actions tanh(mu) for a batch of observations (row-major [n, obs]).
    pub fn act_mean(&self, observations: &[f32]) -> Vec<f32> {
        self.acting().mean(observations)
    }

    /// Actions sampled from the policy with noise from `noise`.
    pub fn act_sample(&self, observations: &[f32], noise: &mut ChaCha8Rng) -> Vec<f32> {
        self.acting().sample(observations, noise)
    }
}

/// An actor and the weights it acts with (a learner's own or a [`Policy`]'s copy), float32,
/// no gradients; observations normalised where the learner normalises them.
pub(super) struct Acting<'a> {
    pub(super) actor: &'a Actor,
    pub(super) params: &'a Params,
    pub(super) norm: Option<&'a ObsNorm>,
    pub(super) obs_dim: i64,
    pub(super) act_dim: i64,
    pub(super) device: Device,
}

impl Acting<'_> {
    fn rows(&self, observations: &[f32]) -> Tensor {
        let n = (observations.len() as i64) / self.obs_dim;
        let rows =
            Tensor::from_slice(observations).reshape([n, self.obs_dim]).to_device(self.device);
        match self.norm {
            Some(norm) => norm.apply(&rows),
            None => rows,
        }
    }

    fn to_vec(t: Tensor) -> Vec<f32> {
        Vec::<f32>::try_from(&t.to_device(Device::Cpu).contiguous().view([-1]))
            .expect("float actions")
    }

    pub(super) fn mean(&self, observations: &[f32]) -> Vec<f32> {
        let obs = self.rows(observations);
        Self::to_vec(tch::no_grad(|| {
            self.actor.mean_action(&self.params.weights_detached(Kind::Float), &obs)
        }))
    }

    pub(super) fn sample(&self, observations: &[f32], noise: &mut ChaCha8Rng) -> Vec<f32> {
        let obs = self.rows(observations);
        let eps = standard_normal(noise, obs.size()[0], self.act_dim, self.device);
        Self::to_vec(tch::no_grad(|| {
            self.actor.sample(&self.params.weights_detached(Kind::Float), &obs, &eps).action
        }))
    }
}
