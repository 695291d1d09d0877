//! Reward recovery (the inverse soft Bellman operator): r_t = Q(s_t, a_t) - gamma V(s_{t+1}),
//! V(s) = E_{a ~ pi}[Q(s, a) - alpha_ent log pi(a|s)]; per trajectory the discounted
//! return G = sum_t gamma^t r_t; over a dataset, the paper's alignment report: the Pearson
//! correlation of G with trajectory length (paper: -0.92 for CIQL-A, +0.46 for CIQL-E).
use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

use super::learner::Learner;
use crate::trajectory::Trajectory;

/// Policy samples averaged to estimate V(s).
pub const VALUE_SAMPLES: i64 = 16;

/// r_t for rows of one trajectory, given Q at (s_t, a_t) and V at s_{t+1}.
pub fn recover(q: &[f64], v_next: &[f64], gamma: f64) -> Vec<f64> {
    q.iter().zip(v_next).map(|(q, v)| q - gamma * v).collect()
}

/// G = sum_t gamma^t r_t.
pub fn discounted_return(rewards: &[f64], gamma: f64) -> f64 {
    rewards.iter().rev().fold(0.0, |g, r| r + gamma * g)
}

/// Pearson's r; `None` for fewer than two points or no spread.
pub fn pearson(x: &[f64], y: &[f64]) -> Option<f64> {
    let n = x.len();
    if n < 2 || n != y.len() {
        return None;
    }
    let (mx, my) = (x.iter().sum::<f64>() / n as f64, y.iter().sum::<f64>() / n as f64);
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    for (a, b) in x.iter().zip(y) {
        sxy += (a - mx) * (b - my);
        sxx += (a - mx).powi(2);
        syy += (b - my).powi(2);
    }
    if sxx == 0.0 || syy == 0.0 { None } else { Some(sxy / (sxx * syy).sqrt()) }
}

/// One trajectory's recovered rewards.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrajectoryReward {
    pub name: String,
    pub length: usize,
    pub discounted_return: f64,
    pub rewards: Vec<f64>,
}

/// The alignment report over a dataset.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Alignment {
    pub trajectories: Vec<TrajectoryReward>,
    /// Pearson r of discounted return with length.
    pub pearson_return_length: Option<f64>,
}

/// Recovered rewards of N transitions given as row-major float32 arrays: observations and
/// next observations N x obs_dim, actions N x act_dim. V(s') is averaged over
/// [`VALUE_SAMPLES`] policy samples drawn from a fixed stream, so the same learner recovers
/// the same rewards every time.
pub fn recover_transitions(
    learner: &Learner,
    obs: &[f32],
    actions: &[f32],
    next_obs: &[f32],
) -> Vec<f64> {
    let (o, a) = (learner.obs_dim() as i64, learner.act_dim() as i64);
    let n = obs.len() as i64 / o;
    let rows = |v: &[f32], w: i64| Tensor::from_slice(v).reshape([n, w]).to_device(learner.device);
    let (obs, act, next) = (rows(obs, o), rows(actions, a), rows(next_obs, o));
    let (q, v_next) = tch::no_grad(|| {
        let q = learner.q_values(&obs, &act);
        let repeated = next.repeat([VALUE_SAMPLES, 1]);
        let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(0);
        let eps = super::nets::standard_normal(&mut rng, VALUE_SAMPLES * n, a, learner.device);
        let s = learner.policy_sample(&repeated, &eps);
        let v = (learner.q_values(&repeated, &s.action) - s.log_prob * learner.alpha_ent())
            .view([VALUE_SAMPLES, n])
            .mean_dim(0, false, Kind::Float);
        (q.view([-1]), v)
    });
    let to_vec = |x: Tensor| {
        Vec::<f32>::try_from(x.to_device(tch::Device::Cpu))
            .expect("floats")
            .into_iter()
            .map(f64::from)
            .collect::<Vec<_>>()
    };
    recover(&to_vec(q), &to_vec(v_next), learner.config.gamma)
}

/// Recovers the rewards of every transition of `demos` with `learner`'s critic and policy.
pub fn alignment(learner: &Learner, demos: &[Trajectory]) -> Alignment {
    let gamma = learner.config.gamma;
    let f32s = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<_>>();
    let trajectories: Vec<TrajectoryReward> = demos
        .iter()
        .map(|d| {
            let actions: Vec<f64> = d.actions().iter().flatten().copied().collect();
            let rewards = recover_transitions(
                learner,
                &f32s(d.states()),
                &f32s(&actions),
                &f32s(d.next_states()),
            );
            TrajectoryReward {
                name: d.name.clone(),
                length: d.len(),
                discounted_return: discounted_return(&rewards, gamma),
                rewards,
            }
        })
        .collect();
    let lengths: Vec<f64> = trajectories.iter().map(|t| t.length as f64).collect();
    let returns: Vec<f64> = trajectories.iter().map(|t| t.discounted_return).collect();
    Alignment { pearson_return_length: pearson(&returns, &lengths), trajectories }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rewards_from_a_known_q_and_value() {
        // Q(s_t, a_t) = [1, 2, 3], V(s_{t+1}) = [0.5, 1, 0], gamma 0.9: r = [0.55, 1.1, 3].
        let r = recover(&[1.0, 2.0, 3.0], &[0.5, 1.0, 0.0], 0.9);
        for (got, want) in r.iter().zip([0.55, 1.1, 3.0]) {
            assert!((got - want).abs() < 1e-12);
        }
        // G = 0.55 + 0.9 * 1.1 + 0.81 * 3.
        assert!((discounted_return(&r, 0.9) - (0.55 + 0.99 + 2.43)).abs() < 1e-12);
    }

    #[test]
    fn pearson_of_perfect_and_opposite_lines() {
        assert!((pearson(&[1.0, 2.0, 3.0], &[2.0, 4.0, 6.0]).unwrap() - 1.0).abs() < 1e-12);
        assert!((pearson(&[1.0, 2.0, 3.0], &[3.0, 2.0, 1.0]).unwrap() + 1.0).abs() < 1e-12);
        assert_eq!(pearson(&[1.0, 1.0], &[1.0, 2.0]), None);
        assert_eq!(pearson(&[1.0], &[1.0]), None);
    }
}
