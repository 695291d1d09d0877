//! Confidence of every transition from the noise angle (paper Section III-D): how straight
//! the end effector moves toward the target. Pure math on trajectories; the env spec says
//! which observation slices hold the end effector p and the target o.
//!
//! theta = arccos((o - p_t) . (p_{t+1} - p_t) / (|o - p_t| |p_{t+1} - p_t|)) in [0, pi];
//! w = Sigmoid((0.5 - theta / theta_n) * mu) for theta <= theta_n, 0 beyond (noise);
//! zero motion is noise (w = 0); transitions of the actuator stage (grasping, placing) get a
//! configured weight in [1, 2]; alpha = mean w.
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::sim::registry::EnvSpec;
use crate::trajectory::Trajectory;

/// Motion shorter than this counts as no motion, metres (a robosuite end-effector step at
/// 20 Hz is millimetres; 1e-6 m is numerical rest).
pub const ZERO_MOTION: f64 = 1e-6;

/// Which transitions belong to the actuator stage, where the angle says nothing.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "rule", rename_all = "snake_case")]
pub enum ActuatorRule {
    /// No actuator stage: every transition is scored by its angle.
    None,
    /// By the shaped reward after the transition (the paper's runs on Lift): `weight` while
    /// grasping (reward >= `grasp_reward`, 0.45), `near_weight` within about 1 cm of the
    /// target (`near_reward` <= reward < `grasp_reward`, 0.40).
    Reward { grasp_reward: f64, near_reward: f64, weight: f64, near_weight: f64 },
    /// By distance: `weight` while the end effector is within `radius` metres of the target.
    Distance { radius: f64, weight: f64 },
}

impl ActuatorRule {
    /// The rule of the paper's Lift runs.
    pub const PAPER_LIFT: Self =
        Self::Reward { grasp_reward: 0.45, near_reward: 0.40, weight: 1.5, near_weight: 1.0 };
}

/// Parameters of the scoring. Defaults: the paper's Table I runs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ConfidenceParams {
    /// Noise angle theta_n, degrees, in (0, 180]. Default 60.
    pub theta_n_deg: f64,
    /// Sharpness mu of the sigmoid. Default 10 (w(0) = 0.993, w(theta_n / 2) = 0.5).
    pub mu: f64,
    pub actuator: ActuatorRule,
}

impl Default for ConfidenceParams {
    fn default() -> Self {
        Self { theta_n_deg: 60.0, mu: 10.0, actuator: ActuatorRule::PAPER_LIFT }
    }
}

impl ConfidenceParams {
    /// mu from the paper's epsilon: Sigmoid(0.5 mu) = epsilon, 0.5 < epsilon < 1.
    pub fn mu_from_epsilon(epsilon: f64) -> Result<f64> {
        let epsilon = crate::bounds::confidence::EPSILON.check(epsilon)?;
        Ok(2.0 * (epsilon / (1.0 - epsilon)).ln())
    }

    /// Checks every parameter against its bound in [`crate::bounds::confidence`].
    pub fn validate(&self) -> Result<()> {
        use crate::bounds::confidence as b;
        b::THETA_N_DEG.check(self.theta_n_deg)?;
        b::MU.check(self.mu)?;
        match self.actuator {
            ActuatorRule::None => Ok(()),
            ActuatorRule::Reward { grasp_reward, near_reward, weight, near_weight } => {
                b::ACTUATOR_WEIGHT.check(weight)?;
                b::ACTUATOR_WEIGHT.check_as("actuator_near_weight", near_weight)?;
                if near_reward > grasp_reward {
                    return Err(Error::invalid(
                        "actuator_near_reward",
                        "must not exceed grasp_reward",
                    ));
                }
                Ok(())
            }
            ActuatorRule::Distance { radius, weight } => {
                b::ACTUATOR_WEIGHT.check(weight)?;
                b::ACTUATOR_RADIUS.check(radius).map(|_| ())
            }
        }
    }
}

/// The angle theta between the motion p_t -> p_{t+1} and the direction to the target,
/// radians; `None` for no motion or when the end effector sits on the target.
pub fn noise_angle(p: [f64; 3], p_next: [f64; 3], target: [f64; 3]) -> Option<f64> {
    let to_target: [f64; 3] = std::array::from_fn(|i| target[i] - p[i]);
    let motion: [f64; 3] = std::array::from_fn(|i| p_next[i] - p[i]);
    let norm = |v: &[f64; 3]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
    let (a, b) = (norm(&to_target), norm(&motion));
    if b < ZERO_MOTION || a < ZERO_MOTION {
        return None;
    }
    let cos = (0..3).map(|i| to_target[i] * motion[i]).sum::<f64>() / (a * b);
    Some(cos.clamp(-1.0, 1.0).acos())
}

/// w for an angle: Sigmoid((0.5 - theta/theta_n) mu) up to theta_n, 0 beyond.
pub fn angle_confidence(theta: f64, theta_n: f64, mu: f64) -> f64 {
    if theta > theta_n {
        return 0.0;
    }
    1.0 / (1.0 + (-(0.5 - theta / theta_n) * mu).exp())
}

/// One trajectory as the scorer needs it.
pub struct ScoredInput<'a> {
    /// End-effector position before and after each transition, and the target before it.
    pub eef: &'a [[f64; 3]],
    pub eef_next: &'a [[f64; 3]],
    pub target: &'a [[f64; 3]],
    /// Reward after each transition (for the reward rule).
    pub rewards: &'a [f64],
}

/// Weights of one trajectory's transitions.
pub fn score_trajectory(input: &ScoredInput<'_>, params: &ConfidenceParams) -> Vec<f64> {
    let theta_n = params.theta_n_deg.to_radians();
    (0..input.eef.len())
        .map(|t| {
            let stage = match params.actuator {
                ActuatorRule::None => None,
                ActuatorRule::Reward { grasp_reward, near_reward, weight, near_weight } => {
                    let r = input.rewards.get(t).copied().unwrap_or(0.0);
                    if r >= grasp_reward {
                        Some(weight)
                    } else if r >= near_reward {
                        Some(near_weight)
                    } else {
                        None
                    }
                }
                ActuatorRule::Distance { radius, weight } => {
                    let d = (0..3)
                        .map(|i| (input.eef[t][i] - input.target[t][i]).powi(2))
                        .sum::<f64>()
                        .sqrt();
                    (d <= radius).then_some(weight)
                }
            };
            stage.unwrap_or_else(|| {
                match noise_angle(input.eef[t], input.eef_next[t], input.target[t]) {
                    Some(theta) => angle_confidence(theta, theta_n, params.mu),
                    None => 0.0,
                }
            })
        })
        .collect()
}

/// Scores every transition of a dataset of observation trajectories (robosuite `.obs`
/// layout) with the end-effector and target slices the env spec names.
pub fn score_demos(
    demos: &[Trajectory],
    spec: &EnvSpec,
    params: &ConfidenceParams,
) -> Result<Vec<Vec<f64>>> {
    params.validate()?;
    let eef = spec.slice(&spec.confidence_eef).ok_or_else(|| {
        Error::FailedPrecondition(format!("{} has no slice {}", spec.id, spec.confidence_eef))
    })?;
    let target = spec.slice(&spec.confidence_target).ok_or_else(|| {
        Error::FailedPrecondition(format!("{} has no slice {}", spec.id, spec.confidence_target))
    })?;
    let point = |row: &[f64], r: &std::ops::Range<usize>| {
        [row[r.start], row[r.start + 1], row[r.start + 2]]
    };
    demos
        .iter()
        .map(|d| {
            if d.state_dim() != spec.observation_size {
                return Err(Error::FailedPrecondition(format!(
                    "{}: observations of {} numbers, {} has {}",
                    d.name,
                    d.state_dim(),
                    spec.id,
                    spec.observation_size
                )));
            }
            let rows = |v: &[f64]| -> Vec<[f64; 3]> {
                v.chunks_exact(d.state_dim()).map(|row| point(row, &eef)).collect()
            };
            let p = rows(d.states());
            let p_next = rows(d.next_states());
            let o: Vec<[f64; 3]> =
                d.states().chunks_exact(d.state_dim()).map(|row| point(row, &target)).collect();
            Ok(score_trajectory(
                &ScoredInput { eef: &p, eef_next: &p_next, target: &o, rewards: &d.rewards },
                params,
            ))
        })
        .collect()
}

/// Number of histogram bins over [0, 1]; actuator-stage weights above 1 get a bin of their own.
pub const HISTOGRAM_BINS: usize = 10;

/// What a scoring run reports.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ConfidenceSummary {
    pub transitions: usize,
    /// alpha = mean w over all transitions.
    pub alpha: f64,
    /// Fraction of transitions with w = 0.
    pub noise_fraction: f64,
    /// Counts of w in [0, 0.1), [0.1, 0.2), ..., [0.9, 1.0], then w > 1 (actuator stage).
    pub histogram: Vec<u64>,
    /// ROC AUC of w against ground-truth labels (purposeful = positive), where given.
    pub roc_auc: Option<f64>,
}

/// Summarises the weights of a whole dataset; `labels` (one per transition) when known.
pub fn summarise(weights: &[f64], labels: Option<&[bool]>) -> ConfidenceSummary {
    let n = weights.len();
    let mut histogram = vec![0u64; HISTOGRAM_BINS + 1];
    for &w in weights {
        let bin = if w > 1.0 {
            HISTOGRAM_BINS
        } else {
            ((w * HISTOGRAM_BINS as f64) as usize).min(HISTOGRAM_BINS - 1)
        };
        histogram[bin] += 1;
    }
    ConfidenceSummary {
        transitions: n,
        alpha: if n == 0 { 0.0 } else { weights.iter().sum::<f64>() / n as f64 },
        noise_fraction: if n == 0 {
            0.0
        } else {
            weights.iter().filter(|&&w| w == 0.0).count() as f64 / n as f64
        },
        histogram,
        roc_auc: labels.and_then(|l| roc_auc(weights, l)),
    }
}

/// Area under the ROC curve of `scores` for `positive` labels: the probability that a random
/// positive scores above a random negative, ties counting half (Mann-Whitney U). `None`
/// without both classes.
pub fn roc_auc(scores: &[f64], positive: &[bool]) -> Option<f64> {
    assert_eq!(scores.len(), positive.len(), "one label per score");
    let mut order: Vec<usize> = (0..scores.len()).collect();
    order.sort_by(|&a, &b| scores[a].total_cmp(&scores[b]));
    // Mid-ranks over runs of equal scores.
    let mut rank_sum_pos = 0.0;
    let mut i = 0;
    while i < order.len() {
        let mut j = i;
        while j + 1 < order.len() && scores[order[j + 1]] == scores[order[i]] {
            j += 1;
        }
        let mid_rank = (i + j) as f64 / 2.0 + 1.0;
        rank_sum_pos += order[i..=j].iter().filter(|&&k| positive[k]).count() as f64 * mid_rank;
        i = j + 1;
    }
    let n_pos = positive.iter().filter(|&&p| p).count() as f64;
    let n_neg = positive.len() as f64 - n_pos;
    if n_pos == 0.0 || n_neg == 0.0 {
        return None;
    }
    Some((rank_sum_pos - n_pos * (n_pos + 1.0) / 2.0) / (n_pos * n_neg))
}

#[cfg(test)]
mod tests {
    use super::*;

    const THETA_N: f64 = std::f64::consts::FRAC_PI_3; // 60 degrees

    #[test]
    fn confidence_at_zero_half_and_full_noise_angle_and_beyond() {
        // The paper's figures for mu = 10: w(0) = 0.993, w(theta_n/2) = 0.5, w(theta_n) = 0.0067.
        assert!(
            (angle_confidence(0.0, THETA_N, 10.0) - 1.0 / (1.0 + (-5.0f64).exp())).abs() < 1e-15
        );
        assert!((angle_confidence(0.0, THETA_N, 10.0) - 0.993).abs() < 5e-4);
        assert_eq!(angle_confidence(THETA_N / 2.0, THETA_N, 10.0), 0.5);
        assert!((angle_confidence(THETA_N, THETA_N, 10.0) - 0.0067).abs() < 5e-5);
        assert_eq!(angle_confidence(THETA_N + 1e-9, THETA_N, 10.0), 0.0);
    }

    #[test]
    fn the_angle_is_that_between_motion_and_target_direction() {
        let theta = noise_angle([0.0; 3], [1.0, 1.0, 0.0], [1.0, 0.0, 0.0]).unwrap();
        assert!((theta - std::f64::consts::FRAC_PI_4).abs() < 1e-12);
        let away = noise_angle([0.0; 3], [-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]).unwrap();
        assert!((away - std::f64::consts::PI).abs() < 1e-12);
        assert_eq!(noise_angle([0.0; 3], [0.0; 3], [1.0, 0.0, 0.0]), None);
    }

    #[test]
    fn zero_motion_is_noise_and_the_actuator_stage_takes_its_weight() {
        let eef = [[0.0; 3], [0.0; 3], [0.0; 3]];
        let next = [[0.0; 3], [0.01, 0.0, 0.0], [0.0, 0.01, 0.0]];
        let target = [[1.0, 0.0, 0.0]; 3];
        let input =
            ScoredInput { eef: &eef, eef_next: &next, target: &target, rewards: &[0.1, 0.1, 0.47] };
        let w = score_trajectory(&input, &ConfidenceParams::default());
        assert_eq!(w[0], 0.0, "no motion");
        assert!(
            (w[1] - angle_confidence(0.0, THETA_N, 10.0)).abs() < 1e-15,
            "straight at the target"
        );
        assert_eq!(w[2], 1.5, "grasping: the actuator weight overrides the 90-degree angle");
        let near = ScoredInput { rewards: &[0.1, 0.1, 0.42], ..input };
        assert_eq!(score_trajectory(&near, &ConfidenceParams::default())[2], 1.0);
    }

    #[test]
    fn mu_from_epsilon_inverts_the_sigmoid_at_half_mu() {
        let mu = ConfidenceParams::mu_from_epsilon(0.9933071490757153).unwrap();
        assert!((mu - 10.0).abs() < 1e-9);
        assert!(ConfidenceParams::mu_from_epsilon(0.4).is_err());
    }

    #[test]
    fn theta_n_outside_0_180_is_refused_naming_the_field() {
        for bad in [0.0, -5.0, 180.5, f64::NAN] {
            let err =
                ConfidenceParams { theta_n_deg: bad, ..Default::default() }.validate().unwrap_err();
            assert!(err.to_string().starts_with("theta_n_deg:"), "{err}");
        }
        assert!(ConfidenceParams { theta_n_deg: 180.0, ..Default::default() }.validate().is_ok());
    }

    #[test]
    fn roc_auc_counts_ties_half_and_needs_both_classes() {
        assert_eq!(roc_auc(&[0.9, 0.8, 0.2, 0.1], &[true, true, false, false]), Some(1.0));
        assert_eq!(roc_auc(&[0.1, 0.2, 0.8, 0.9], &[true, true, false, false]), Some(0.0));
        assert_eq!(roc_auc(&[0.5, 0.5], &[true, false]), Some(0.5));
        assert_eq!(roc_auc(&[0.9, 0.5, 0.5, 0.1], &[true, true, false, false]), Some(0.875));
        assert_eq!(roc_auc(&[0.9], &[true]), None);
    }

    #[test]
    fn the_summary_bins_weights_and_reports_alpha_and_noise() {
        let s = summarise(&[0.0, 0.05, 0.5, 1.0, 1.5], None);
        assert_eq!(s.histogram, vec![2, 0, 0, 0, 0, 1, 0, 0, 0, 1, 1]);
        assert!((s.alpha - 3.05 / 5.0).abs() < 1e-15);
        assert_eq!(s.noise_fraction, 0.2);
    }
}
