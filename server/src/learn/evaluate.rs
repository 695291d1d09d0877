//! Evaluation: success over episodes with the policy's mean action, many episodes at once
//! (one batched actor forward per step, the environments stepped in parallel), and the 95%
//! Wilson interval every reported rate carries.
use serde::{Deserialize, Serialize};

use super::learner::Policy;
use crate::error::Result;
use crate::sim::env::EnvConfig;
use crate::sim::pool::EnvPool;
use crate::sim::registry::CompiledEnv;

/// Success over evaluation episodes with deterministic actions.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Evaluation {
    pub episodes: usize,
    /// The paper's criterion: a grasp (shaped reward >= 0.45), which ends the episode.
    pub grasp_success_rate: f64,
    /// robosuite's criterion: the cube lifted 4 cm.
    pub lift_success_rate: f64,
    /// Mean actions per episode under the grasp criterion.
    pub mean_episode_length: f64,
    /// Mean robot-table touches per episode.
    pub mean_table_touches: f64,
}

/// The 95% Wilson score interval of `successes` in `n` Bernoulli trials, (low, high):
/// centre (p + z^2/2n) / (1 + z^2/n), half-width z sqrt(p(1-p)/n + z^2/4n^2) / (1 + z^2/n),
/// z = 1.959964 (the 97.5% normal quantile). Unlike the normal approximation it stays in
/// [0, 1] and is not empty at 0 or n successes. (0, 1) for no trials.
pub fn wilson_ci95(successes: usize, n: usize) -> (f64, f64) {
    const Z: f64 = 1.959_963_984_540_054;
    if n == 0 {
        return (0.0, 1.0);
    }
    let (k, n) = (successes.min(n) as f64, n as f64);
    let p = k / n;
    let d = 1.0 + Z * Z / n;
    let centre = (p + Z * Z / (2.0 * n)) / d;
    let half = Z * (p * (1.0 - p) / n + Z * Z / (4.0 * n * n)).sqrt() / d;
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

impl Evaluation {
    /// Episodes that grasped (the rate times the episodes, which it was made from).
    pub fn grasps(&self) -> usize {
        (self.grasp_success_rate * self.episodes as f64).round() as usize
    }

    /// Episodes that lifted.
    pub fn lifts(&self) -> usize {
        (self.lift_success_rate * self.episodes as f64).round() as usize
    }

    /// The grasp success rate's 95% Wilson interval.
    pub fn grasp_ci95(&self) -> (f64, f64) {
        wilson_ci95(self.grasps(), self.episodes)
    }

    /// The lift success rate's 95% Wilson interval.
    pub fn lift_ci95(&self) -> (f64, f64) {
        wilson_ci95(self.lifts(), self.episodes)
    }

    /// Several evaluations of the same policy as one (episodes added, rates and means
    /// weighted by episodes).
    pub fn pooled(parts: &[Evaluation]) -> Evaluation {
        let episodes: usize = parts.iter().map(|e| e.episodes).sum();
        let n = episodes.max(1) as f64;
        let mean = |f: fn(&Evaluation) -> f64| {
            parts.iter().map(|e| f(e) * e.episodes as f64).sum::<f64>() / n
        };
        Evaluation {
            episodes,
            grasp_success_rate: parts.iter().map(|e| e.grasps()).sum::<usize>() as f64 / n,
            lift_success_rate: parts.iter().map(|e| e.lifts()).sum::<usize>() as f64 / n,
            mean_episode_length: mean(|e| e.mean_episode_length),
            mean_table_touches: mean(|e| e.mean_table_touches),
        }
    }

    /// `52% grasp [38, 65] of 50` style text: rate, interval, episodes.
    pub fn describe_grasp(&self) -> String {
        let (low, high) = self.grasp_ci95();
        format!(
            "{:.0}% [{:.0}, {:.0}] of {}",
            100.0 * self.grasp_success_rate,
            100.0 * low,
            100.0 * high,
            self.episodes
        )
    }

    /// The same for lifting.
    pub fn describe_lift(&self) -> String {
        let (low, high) = self.lift_ci95();
        format!(
            "{:.0}% [{:.0}, {:.0}] of {}",
            100.0 * self.lift_success_rate,
            100.0 * low,
            100.0 * high,
            self.episodes
        )
    }
}

/// The paper's grasp criterion: a shaped reward of at least this.
pub const GRASP_REWARD: f64 = 0.45;

/// Whether a step counts as a grasp: the paper's criterion, or success itself.
pub fn is_grasp(step: &crate::sim::env::Step) -> bool {
    step.reward.total() >= GRASP_REWARD || step.success
}

/// An observation as the networks take it.
pub(crate) fn to_f32(obs: &[f64]) -> Vec<f32> {
    obs.iter().map(|&v| v as f32).collect()
}

/// The first (only) action of a policy output, as the environment takes it.
pub(crate) fn to_action(a: &[f32]) -> crate::sim::Action {
    std::array::from_fn(|i| f64::from(a[i]))
}

/// Episodes evaluated at once: one batched actor forward per step for all of them, their
/// environments stepped in parallel. Fixed rather than taken from the thread count, so that an
/// evaluation's result does not depend on the machine (a row's numbers can depend on the
/// batch it is computed in).
pub const EVAL_SLOTS: usize = 16;

/// Evaluates `policy` on `episodes` episodes of seeds `seed_base..` with the mean action,
/// [`EVAL_SLOTS`] episodes at a time over `threads` threads.
pub fn evaluate(
    policy: &Policy,
    compiled: &CompiledEnv,
    episodes: usize,
    horizon: usize,
    seed_base: u64,
    threads: usize,
) -> Result<Evaluation> {
    evaluate_until(policy, compiled, episodes, horizon, seed_base, threads, &|| false)
}

/// One episode under evaluation.
struct Episode {
    seed_offset: usize,
    t: usize,
    obs: Vec<f64>,
    grasped_at: Option<usize>,
    lifted: bool,
    touches: u32,
}

/// [`evaluate`], asking `stop` before every step (one step of [`EVAL_SLOTS`] environments is
/// milliseconds; the question is an atomic load): when it says so the evaluation ends with
/// CANCELLED (a caller that went away must not keep a core busy).
pub fn evaluate_until(
    policy: &Policy,
    compiled: &CompiledEnv,
    episodes: usize,
    horizon: usize,
    seed_base: u64,
    threads: usize,
    stop: &dyn Fn() -> bool,
) -> Result<Evaluation> {
    // Before building the environments too: a caller gone while the policy loaded.
    if stop() {
        return Err(crate::error::Error::Cancelled);
    }
    let slots = episodes.clamp(1, EVAL_SLOTS);
    let mut pool =
        EnvPool::new(compiled, slots, threads, EnvConfig { horizon, ..EnvConfig::default() })?;
    let act = policy.act_dim();
    let mut next = 0;
    let mut start = |pool: &mut EnvPool, slot: usize| -> Option<Episode> {
        (next < episodes).then(|| {
            let seed_offset = next;
            next += 1;
            let obs = pool.reset_one(slot, seed_base.wrapping_add(seed_offset as u64));
            Episode { seed_offset, t: 0, obs, grasped_at: None, lifted: false, touches: 0 }
        })
    };
    let mut running: Vec<Option<Episode>> = (0..slots).map(|slot| start(&mut pool, slot)).collect();
    let mut finished = Vec::with_capacity(episodes);
    loop {
        let active: Vec<usize> = (0..slots).filter(|&i| running[i].is_some()).collect();
        if active.is_empty() {
            break;
        }
        if stop() {
            return Err(crate::error::Error::Cancelled);
        }
        let obs: Vec<f32> = active
            .iter()
            .flat_map(|&i| to_f32(&running[i].as_ref().expect("active").obs))
            .collect();
        let actions = policy.act_mean(&obs);
        let mut wanted = vec![None; slots];
        for (k, &i) in active.iter().enumerate() {
            wanted[i] = Some(to_action(&actions[k * act..]));
        }
        let steps = pool.step_some(&wanted);
        for (i, step) in steps.into_iter().enumerate() {
            let (Some(step), Some(episode)) = (step, running[i].as_mut()) else { continue };
            episode.t += 1;
            if episode.grasped_at.is_none() && is_grasp(&step) {
                episode.grasped_at = Some(episode.t);
            }
            episode.lifted |= step.success;
            episode.touches = step.table_touches;
            episode.obs = step.observation;
            if episode.lifted || episode.t >= horizon {
                finished.push(running[i].take().expect("running"));
                running[i] = start(&mut pool, i);
            }
        }
    }
    finished.sort_by_key(|e| e.seed_offset);
    let grasps = finished.iter().filter(|e| e.grasped_at.is_some()).count();
    let lifts = finished.iter().filter(|e| e.lifted).count();
    let length: usize = finished.iter().map(|e| e.grasped_at.unwrap_or(horizon)).sum();
    let touches: u32 = finished.iter().map(|e| e.touches).sum();
    let n = episodes.max(1) as f64;
    Ok(Evaluation {
        episodes,
        grasp_success_rate: grasps as f64 / n,
        lift_success_rate: lifts as f64 / n,
        mean_episode_length: length as f64 / n,
        mean_table_touches: f64::from(touches) / n,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learn::learner::{Learner, LearnerConfig};
    use crate::learn::objectives::Algorithm;
    use tch::Device;

    #[test]
    fn the_wilson_interval_matches_hand_computed_values() {
        // (p + z^2/2n) / (1 + z^2/n) -+ z sqrt(p(1-p)/n + z^2/4n^2) / (1 + z^2/n), z = 1.959964.
        let cases = [
            (32, 50, 0.501_410_168_761_127, 0.758_612_503_481_532_5),
            (0, 10, 0.0, 0.277_532_799_862_889_2),
            (10, 10, 0.722_467_200_137_110_7, 1.0),
            (7, 10, 0.396_778_147_461_145_37, 0.892_208_732_593_698_9),
            (1, 2, 0.094_531_205_734_230_74, 0.905_468_794_265_769_3),
        ];
        for (k, n, low, high) in cases {
            let (l, h) = wilson_ci95(k, n);
            assert!((l - low).abs() < 1e-12 && (h - high).abs() < 1e-12, "{k}/{n}: ({l}, {h})");
        }
        assert_eq!(wilson_ci95(0, 0), (0.0, 1.0));
        let e = Evaluation {
            episodes: 50,
            grasp_success_rate: 0.64,
            lift_success_rate: 0.36,
            ..Evaluation::default()
        };
        assert_eq!((e.grasps(), e.lifts()), (32, 18));
        assert_eq!(e.describe_grasp(), "64% [50, 76] of 50");
    }

    #[test]
    fn pooled_evaluations_add_their_episodes() {
        let a = Evaluation {
            episodes: 100,
            grasp_success_rate: 0.61,
            lift_success_rate: 0.5,
            mean_episode_length: 200.0,
            mean_table_touches: 2.0,
        };
        let b = Evaluation {
            episodes: 50,
            grasp_success_rate: 0.7,
            lift_success_rate: 0.2,
            mean_episode_length: 100.0,
            mean_table_touches: 5.0,
        };
        let p = Evaluation::pooled(&[a, b]);
        assert_eq!((p.episodes, p.grasps(), p.lifts()), (150, 96, 60));
        assert!(
            (p.mean_episode_length - 500.0 / 3.0).abs() < 1e-9
                && (p.mean_table_touches - 3.0).abs() < 1e-9
        );
        assert_eq!(p.describe_grasp(), "64% [56, 71] of 150");
    }

    fn lift() -> CompiledEnv {
        CompiledEnv::build("iiwa-lift-v1", 0, &crate::sim::scene::assets_dir())
            .expect("the Lift scene compiles (run `make deps` for the assets)")
    }

    #[test]
    fn an_evaluation_does_not_depend_on_its_threads() {
        let compiled = lift();
        tch::manual_seed(11);
        let learner = Learner::new(
            LearnerConfig { hidden: vec![32, 32], ..LearnerConfig::new(Algorithm::CiqlA) },
            50,
            7,
            0.5,
            Device::Cpu,
            0,
        )
        .unwrap();
        let policy = learner.policy();
        // More episodes than EVAL_SLOTS, so that slots start new episodes as others end.
        let one = evaluate(&policy, &compiled, EVAL_SLOTS + 3, 40, 5, 1).unwrap();
        let two = evaluate(&policy, &compiled, EVAL_SLOTS + 3, 40, 5, 2).unwrap();
        assert_eq!(one, two);
        assert_eq!(one.episodes, EVAL_SLOTS + 3);
        assert!(one.mean_episode_length > 0.0 && one.mean_episode_length <= 40.0);
        match evaluate_until(&policy, &compiled, 4, 200, 5, 2, &|| true) {
            Err(crate::error::Error::Cancelled) => {}
            other => panic!("{other:?}"),
        }
    }
}
