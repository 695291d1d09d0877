//! Replay memory: the expert set with a confidence per transition, and the agent's own
//! experience, a ring buffer filled online. Sampling is uniform with the caller's RNG, so a
//! run is reproducible from its seed.
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use tch::{Device, Kind, Tensor};

use super::learner::Batch;
use crate::error::{Error, Result};
use crate::trajectory::Trajectory;

fn rows(values: &[f32], n: usize, width: usize, device: Device) -> Tensor {
    Tensor::from_slice(values).reshape([n as i64, width as i64]).to_device(device)
}

fn indices(rng: &mut ChaCha8Rng, len: usize, b: usize, device: Device) -> Tensor {
    let idx: Vec<i64> = (0..b).map(|_| rng.random_range(0..len as i64)).collect();
    Tensor::from_slice(&idx).to_device(device)
}

/// Every expert transition, on the learner's device.
pub struct ExpertBuffer {
    obs: Tensor,
    act: Tensor,
    next_obs: Tensor,
    done: Tensor,
    w: Tensor,
    len: usize,
    /// Mean confidence over the whole set (the prior alpha of the paper).
    pub mean_confidence: f64,
}

impl ExpertBuffer {
    /// The mean and standard deviation of the set's observations, per number.
    pub fn obs_norm(&self) -> super::learner::ObsNorm {
        super::learner::ObsNorm::of(&self.obs)
    }

    /// From observation trajectories and their weights (one per transition).
    pub fn new(demos: &[Trajectory], weights: &[Vec<f64>], device: Device) -> Result<Self> {
        let obs_dim = demos
            .first()
            .map(|d| d.state_dim())
            .ok_or_else(|| Error::invalid("datasets", "no demonstrations"))?;
        let (mut obs, mut next, mut act, mut w) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for (d, dw) in demos.iter().zip(weights) {
            if d.state_dim() != obs_dim || dw.len() != d.len() {
                return Err(Error::invalid("datasets", format!("{}: ragged trajectory", d.name)));
            }
            obs.extend(d.states().iter().map(|&v| v as f32));
            next.extend(d.next_states().iter().map(|&v| v as f32));
            act.extend(d.actions().iter().flatten().map(|&v| v as f32));
            w.extend(dw.iter().map(|&v| v as f32));
        }
        let len = w.len();
        if len == 0 {
            return Err(Error::invalid("datasets", "no transitions"));
        }
        let mean_confidence = w.iter().map(|&v| f64::from(v)).sum::<f64>() / len as f64;
        Ok(Self {
            obs: rows(&obs, len, obs_dim, device),
            act: rows(&act, len, 7, device),
            next_obs: rows(&next, len, obs_dim, device),
            // robosuite's demonstrations never terminate: the horizon truncates them.
            done: Tensor::zeros([len as i64, 1], (Kind::Float, device)),
            w: rows(&w, len, 1, device),
            len,
            mean_confidence,
        })
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn sample(&self, rng: &mut ChaCha8Rng, b: usize) -> Batch {
        let i = indices(rng, self.len, b, self.obs.device());
        Batch {
            obs: self.obs.index_select(0, &i),
            act: self.act.index_select(0, &i),
            next_obs: self.next_obs.index_select(0, &i),
            done: self.done.index_select(0, &i),
            w: self.w.index_select(0, &i),
        }
    }
}

/// The agent's experience: the newest `capacity` transitions.
pub struct ReplayBuffer {
    capacity: usize,
    obs_dim: usize,
    obs: Vec<f32>,
    act: Vec<f32>,
    next_obs: Vec<f32>,
    done: Vec<f32>,
    len: usize,
    head: usize,
}

impl ReplayBuffer {
    pub fn new(capacity: usize, obs_dim: usize) -> Self {
        Self {
            capacity,
            obs_dim,
            obs: vec![0.0; capacity * obs_dim],
            act: vec![0.0; capacity * 7],
            next_obs: vec![0.0; capacity * obs_dim],
            done: vec![0.0; capacity],
            len: 0,
            head: 0,
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn push(&mut self, obs: &[f64], act: &crate::sim::Action, next_obs: &[f64], done: bool) {
        let (o, h) = (self.obs_dim, self.head);
        for (dst, src) in self.obs[h * o..(h + 1) * o].iter_mut().zip(obs) {
            *dst = *src as f32;
        }
        for (dst, src) in self.next_obs[h * o..(h + 1) * o].iter_mut().zip(next_obs) {
            *dst = *src as f32;
        }
        for (dst, src) in self.act[h * 7..(h + 1) * 7].iter_mut().zip(act) {
            *dst = *src as f32;
        }
        self.done[h] = f32::from(u8::from(done));
        self.head = (h + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
    }

    /// The whole buffer as named tensors (for saving a run).
    pub fn to_tensors(&self) -> Vec<(String, Tensor)> {
        let meta = [self.capacity, self.obs_dim, self.len, self.head].map(|v| v as i64);
        vec![
            ("replay.meta".to_owned(), Tensor::from_slice(&meta)),
            ("replay.obs".to_owned(), Tensor::from_slice(&self.obs)),
            ("replay.act".to_owned(), Tensor::from_slice(&self.act)),
            ("replay.next_obs".to_owned(), Tensor::from_slice(&self.next_obs)),
            ("replay.done".to_owned(), Tensor::from_slice(&self.done)),
        ]
    }

    /// A buffer as [`ReplayBuffer::to_tensors`] saved it.
    pub fn from_tensors(saved: &std::collections::HashMap<String, Tensor>) -> Result<Self> {
        let get = |name: &str| {
            saved
                .get(name)
                .ok_or_else(|| Error::FailedPrecondition(format!("the saved run has no {name}")))
        };
        let floats = |name: &str| -> Result<Vec<f32>> {
            Vec::<f32>::try_from(get(name)?).map_err(|e| Error::Internal(e.into()))
        };
        let meta =
            Vec::<i64>::try_from(get("replay.meta")?).map_err(|e| Error::Internal(e.into()))?;
        let [capacity, obs_dim, len, head] = <[i64; 4]>::try_from(meta)
            .map_err(|_| Error::FailedPrecondition("replay.meta has the wrong size".into()))?;
        Ok(Self {
            capacity: capacity as usize,
            obs_dim: obs_dim as usize,
            obs: floats("replay.obs")?,
            act: floats("replay.act")?,
            next_obs: floats("replay.next_obs")?,
            done: floats("replay.done")?,
            len: len as usize,
            head: head as usize,
        })
    }

    /// `b` transitions drawn uniformly; `distinct`: without replacement (the authors' runs),
    /// where the buffer holds at least `b` (else with replacement, as a smaller buffer must).
    pub fn sample(&self, rng: &mut ChaCha8Rng, b: usize, distinct: bool, device: Device) -> Batch {
        let o = self.obs_dim;
        let picks: Vec<usize> = if distinct && self.len >= b {
            rand::seq::index::sample(rng, self.len, b).into_vec()
        } else {
            (0..b).map(|_| rng.random_range(0..self.len)).collect()
        };
        let gather = |src: &[f32], width: usize| -> Vec<f32> {
            picks.iter().flat_map(|&i| src[i * width..(i + 1) * width].iter().copied()).collect()
        };
        Batch {
            obs: rows(&gather(&self.obs, o), b, o, device),
            act: rows(&gather(&self.act, 7), b, 7, device),
            next_obs: rows(&gather(&self.next_obs, o), b, o, device),
            done: rows(&gather(&self.done, 1), b, 1, device),
            w: Tensor::ones([b as i64, 1], (Kind::Float, device)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn the_ring_keeps_the_newest_transitions() {
        let mut buffer = ReplayBuffer::new(3, 2);
        for i in 0..5 {
            let v = i as f64;
            buffer.push(&[v, v], &[v; 7], &[v + 1.0, v + 1.0], false);
        }
        assert_eq!(buffer.len(), 3);
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        // 64 from 3: with replacement even when distinct draws are asked for.
        let batch = buffer.sample(&mut rng, 64, true, Device::Cpu);
        let seen: Vec<f32> = Vec::<f32>::try_from(batch.obs.select(1, 0)).unwrap();
        assert!(seen.iter().all(|&v| (2.0..=4.0).contains(&v)), "{seen:?}");
        let next: Vec<f32> = Vec::<f32>::try_from(batch.next_obs.select(1, 0)).unwrap();
        assert!(seen.iter().zip(&next).all(|(a, b)| b - a == 1.0));
    }

    #[test]
    fn distinct_batches_hold_no_transition_twice() {
        let mut buffer = ReplayBuffer::new(100, 1);
        for i in 0..100 {
            buffer.push(&[i as f64], &[0.0; 7], &[0.0], false);
        }
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let drawn = |rng: &mut ChaCha8Rng, distinct: bool| {
            let mut v: Vec<f32> = Vec::<f32>::try_from(
                buffer.sample(rng, 90, distinct, Device::Cpu).obs.select(1, 0),
            )
            .unwrap();
            v.sort_by(f32::total_cmp);
            v.dedup();
            v.len()
        };
        assert_eq!(drawn(&mut rng, true), 90);
        // 90 draws from 100 with replacement repeat some (all distinct has odds ~1e-19).
        assert!(drawn(&mut rng, false) < 90);
    }
}
