//! Several environments stepping in parallel over one compiled model: each [`Env`] owns its
//! MuJoCo data, the model is shared read-only, and a step of the pool runs the environments
//! on scoped threads (one chunk per core), so a slow environment only holds up its chunk.
use super::env::{Env, EnvConfig, Step};
use super::registry::CompiledEnv;
use crate::error::Result;

pub struct EnvPool {
    envs: Vec<Env>,
    threads: usize,
}

impl EnvPool {
    /// `n` environments of `compiled`, stepped on at most `threads` threads.
    pub fn new(
        compiled: &CompiledEnv,
        n: usize,
        threads: usize,
        config: EnvConfig,
    ) -> Result<Self> {
        let envs = (0..n).map(|_| compiled.instance(config)).collect::<Result<Vec<_>>>()?;
        Ok(Self { envs, threads: threads.max(1) })
    }

    pub fn len(&self) -> usize {
        self.envs.len()
    }

    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    /// Resets environment i with seed `seeds[i]`; returns the observations.
    pub fn reset(&mut self, seeds: &[u64]) -> Vec<Vec<f64>> {
        self.map(|env, i| env.reset(seeds[i]))
    }

    /// Steps environment i with `actions[i]`.
    pub fn step(&mut self, actions: &[super::Action]) -> Vec<Step> {
        assert_eq!(actions.len(), self.envs.len(), "one action per environment");
        self.map(|env, i| env.step(&actions[i]))
    }

    /// Resets environment `i` alone.
    pub fn reset_one(&mut self, i: usize, seed: u64) -> Vec<f64> {
        self.envs[i].reset(seed)
    }

    /// Steps the environments that have an action (`actions[i]`), in parallel; the others
    /// stay where they are and give `None`.
    pub fn step_some(&mut self, actions: &[Option<super::Action>]) -> Vec<Option<Step>> {
        assert_eq!(actions.len(), self.envs.len(), "one entry per environment");
        self.map(|env, i| actions[i].map(|a| env.step(&a)))
    }

    fn map<T: Send>(&mut self, f: impl Fn(&mut Env, usize) -> T + Sync) -> Vec<T> {
        if self.threads == 1 || self.envs.len() <= 1 {
            // No thread to start for one chunk.
            return self.envs.iter_mut().enumerate().map(|(i, env)| f(env, i)).collect();
        }
        let chunk = self.envs.len().div_ceil(self.threads).max(1);
        let f = &f;
        std::thread::scope(|s| {
            let handles: Vec<_> = self
                .envs
                .chunks_mut(chunk)
                .enumerate()
                .map(|(c, envs)| {
                    s.spawn(move || {
                        envs.iter_mut()
                            .enumerate()
                            .map(|(j, env)| f(env, c * chunk + j))
                            .collect::<Vec<T>>()
                    })
                })
                .collect();
            handles
                .into_iter()
                .flat_map(|h| h.join().expect("environment thread panicked"))
                .collect()
        })
    }
}
