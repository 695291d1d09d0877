//! The critic objectives of the four learners and the shared actor objective, each written
//! once, term by term, in the paper's order (docs/method.md). Inputs are batches of
//! equal size from the expert set E and the agent's own experience P:
//!
//! - `q_*`: Q(s, a) of the batch's own actions (gradient flows to the critic);
//! - `v_*`: V(s) = Q(s, a') - alpha_ent log pi(a'|s), a' ~ pi(.|s) sampled under no-grad;
//! - `y_*`: (1 - done) gamma V_target(s'), from the target critic under no-grad;
//! - `w`: the expert transitions' confidence; `lambda` the confidence prior (see below).
//!
//! Minimising the returned loss maximises the paper's J. chi-square phi, sigma = 0.5.
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use super::learner::Batch;
use super::nets::{Critic, Params};

/// sigma of the chi-square divergence phi(x) = x - x^2 / (4 sigma) (IQ-Learn's choice).
pub const CHI2_SIGMA: f64 = 0.5;

/// The four learners of the paper.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Algorithm {
    /// IQ-Learn (Garg et al. 2021), every demonstration trusted alike.
    #[serde(rename = "iq-learn")]
    IqLearn,
    /// The ablation: IQ-Learn on hard weights, w = 1 where theta <= theta_n, else 0.
    #[serde(rename = "iq-learn-filter")]
    IqLearnFilter,
    /// CIQL-E, filtering noise by confidence (paper Eq. 9).
    #[serde(rename = "ciql-e")]
    CiqlE,
    /// CIQL-A, penalising noise (paper Eq. 11).
    #[serde(rename = "ciql-a")]
    CiqlA,
}

impl Algorithm {
    pub const ALL: [Self; 4] = [Self::IqLearn, Self::IqLearnFilter, Self::CiqlE, Self::CiqlA];

    pub fn name(self) -> &'static str {
        match self {
            Self::IqLearn => "iq-learn",
            Self::IqLearnFilter => "iq-learn-filter",
            Self::CiqlE => "ciql-e",
            Self::CiqlA => "ciql-a",
        }
    }

    pub fn parse(s: &str) -> crate::error::Result<Self> {
        Self::ALL.into_iter().find(|a| a.name() == s).ok_or_else(|| {
            crate::error::Error::invalid(
                "algorithm",
                format!(
                    "{} is not one of iq-learn, iq-learn-filter, ciql-e, ciql-a",
                    crate::error::quote(s)
                ),
            )
        })
    }
}

/// How CIQL-E's chi-square regulariser weights an expert transition by v = w / lambda.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Chi2Weighting {
    /// 1/(4 sigma) mean_E((v (Q - y))^2): the authors' code, which produced the paper's
    /// CIQL-E numbers.
    Squared,
    /// 1/(4 sigma) mean_E(v (Q - y)^2): phi weighted linearly, Eq. 9 as printed.
    Linear,
}

impl Chi2Weighting {
    pub(crate) fn legacy() -> Self {
        Self::Linear
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Squared => "squared",
            Self::Linear => "linear",
        }
    }

    pub fn parse(s: &str) -> crate::error::Result<Self> {
        match s {
            "squared" => Ok(Self::Squared),
            "linear" => Ok(Self::Linear),
            other => Err(crate::error::Error::invalid(
                "ciqle_chi2",
                format!("{} is not one of squared, linear", crate::error::quote(other)),
            )),
        }
    }
}

/// The critic loss and its named terms (metric names equal these variable names).
pub struct CriticLoss {
    pub loss: Tensor,
    /// The expert term: -E_E[(T Q)] (weighted as the algorithm weights it).
    pub expert_term: f64,
    /// The value term: E[(V - y)] over expert and agent states.
    pub value_term: f64,
    /// The chi-square regulariser: 1/(4 sigma) E[(T Q)^2].
    pub chi2_term: f64,
    /// CIQL-A's noise penalty on the expert set (0 for the others).
    pub noise_term: f64,
}

/// Critic inputs, all [B, 1].
pub struct CriticBatch<'a> {
    pub q_expert: &'a Tensor,
    pub q_agent: &'a Tensor,
    pub v_expert: &'a Tensor,
    pub v_agent: &'a Tensor,
    pub y_expert: &'a Tensor,
    pub y_agent: &'a Tensor,
    /// Expert confidence w (hard 0/1 for IQ-Learn(filter); ignored by IQ-Learn).
    pub w: &'a Tensor,
}

fn scalar(t: &Tensor) -> f64 {
    t.double_value(&[])
}

/// The critic loss of `algorithm`. `lambda` is the prior P(y = +1): mean w over the whole
/// expert set, floored at lambda_min for CIQL-A (1 for IQ-Learn and the authors' filter);
/// `chi2` says how CIQL-E's (and the filter's) chi-square term weights the expert half.
pub fn critic_loss(
    algorithm: Algorithm,
    b: &CriticBatch<'_>,
    lambda: f64,
    chi2: Chi2Weighting,
) -> CriticLoss {
    let inv_4_sigma = 1.0 / (4.0 * CHI2_SIGMA);
    // T^pi Q = Q(s, a) - gamma E[V(s')], the reward Q implies, on both batches.
    let reward_expert = b.q_expert - b.y_expert;
    let reward_agent = b.q_agent - b.y_agent;
    let value_expert = b.v_expert - b.y_expert;
    let value_agent = b.v_agent - b.y_agent;
    match algorithm {
        // IQ-Learn: -E_E[T Q] + E_{E u P}[V - y] + 1/(4 sigma) E_{E u P}[(T Q)^2].
        Algorithm::IqLearn => {
            let expert_term = -reward_expert.mean(tch::Kind::Float);
            let value_term = ((&value_expert + &value_agent) / 2.0).mean(tch::Kind::Float);
            let chi2_term =
                Tensor::cat(&[&reward_expert, &reward_agent], 0).square().mean(tch::Kind::Float)
                    * inv_4_sigma;
            finish(expert_term, value_term, chi2_term, None)
        }
        // CIQL-E (paper Eq. 9): every expert term weighted by v = w / lambda, so transitions
        // of zero confidence contribute nothing. IQ-Learn(filter) is the same with hard w.
        // The chi-square term: mean_E((v T Q)^2) (squared, the authors' code) or
        // mean_E(v (T Q)^2) (linear, Eq. 9 as printed).
        Algorithm::CiqlE | Algorithm::IqLearnFilter => {
            let weight = b.w / lambda;
            let expert_term = -(&weight * &reward_expert).mean(tch::Kind::Float);
            let value_term =
                ((&weight * &value_expert + &value_agent) / 2.0).mean(tch::Kind::Float);
            let weighted = match chi2 {
                Chi2Weighting::Squared => (&weight * &reward_expert).square(),
                Chi2Weighting::Linear => &weight * reward_expert.square(),
            };
            let chi2_term = Tensor::cat(&[weighted, reward_agent.square()], 0)
                .mean(tch::Kind::Float)
                * inv_4_sigma;
            finish(expert_term, value_term, chi2_term, None)
        }
        // CIQL-A (paper Eq. 11): E_E[phi(T Q) - (1 - w) T Q] - alpha E_P[T Q]: all expert
        // data count, noise earns a negative reward, the agent term is scaled by lambda.
        Algorithm::CiqlA => {
            let expert_term = -reward_expert.mean(tch::Kind::Float);
            let value_term =
                ((&value_expert * b.w + &value_agent) / 2.0).mean(tch::Kind::Float) * lambda;
            let chi2_term =
                Tensor::cat(&[&reward_expert, &reward_agent], 0).square().mean(tch::Kind::Float)
                    * inv_4_sigma;
            // (1 - lambda) / (1 - mean_batch w) rescales the batch's noise share to the set's.
            let batch_noise = (1.0 - scalar(&b.w.mean(tch::Kind::Float))).max(1e-3);
            let noise_term = ((b.w.ones_like() - b.w) * &reward_expert).mean(tch::Kind::Float)
                * ((1.0 - lambda) / batch_noise);
            finish(expert_term, value_term, chi2_term, Some(noise_term))
        }
    }
}

fn finish(
    expert_term: Tensor,
    value_term: Tensor,
    chi2_term: Tensor,
    noise_term: Option<Tensor>,
) -> CriticLoss {
    let noise =
        noise_term.unwrap_or_else(|| Tensor::zeros([], (tch::Kind::Float, expert_term.device())));
    let loss = &expert_term + &value_term + &chi2_term + &noise;
    CriticLoss {
        expert_term: scalar(&expert_term),
        value_term: scalar(&value_term),
        chi2_term: scalar(&chi2_term),
        noise_term: scalar(&noise),
        loss,
    }
}

/// The chi-square term at the current policy's actions (a lever, off by default):
/// 1/(4 sigma) mean_{E u P}((Q(s, a') - y)^2), a' ~ pi(.|s). The paper's chi-square term
/// holds Q to the data only at the replayed actions; this holds it where the actor reads it.
/// `q_policy` and `y` are [2B, 1], the expert half first.
pub fn policy_chi2_term(q_policy: &Tensor, y: &Tensor) -> Tensor {
    (q_policy - y).square().mean(tch::Kind::Float) * (1.0 / (4.0 * CHI2_SIGMA))
}

/// The SAC actor objective on both batches, E[alpha_ent log pi(a|s) - Q(s, a)], a ~ pi,
/// with the expert half weighted by w / lambda for the confidence-based learners.
pub fn actor_loss(
    algorithm: Algorithm,
    inside_expert: &Tensor,
    inside_agent: &Tensor,
    w: &Tensor,
    lambda: f64,
) -> Tensor {
    match algorithm {
        Algorithm::IqLearn => ((inside_expert + inside_agent) / 2.0).mean(tch::Kind::Float),
        _ => ((inside_expert * (w / lambda) + inside_agent) / 2.0).mean(tch::Kind::Float),
    }
}

/// V(s) = min over the Q networks of Q(s, a') - alpha_ent log pi(a'|s), from each network's
/// [Q(s, a), Q(s, a')] pair (one network: its own Q).
pub fn value_at_policy(qs: &[Vec<Tensor>], log_prob: &Tensor, alpha: f64) -> Tensor {
    let q_at_policy = qs.iter().map(|pair| pair[1].shallow_clone()).reduce(|a, b| a.minimum(&b));
    q_at_policy.expect("at least one Q network") - log_prob * alpha
}

/// The confidence-weighted behaviour-cloning term on the expert half:
/// mean_E(w |tanh(mu(s)) - a|^2), the squared distance summed over the action's numbers.
/// `mean` is mu(s) before tanh [B, A], `act` the demonstrated actions [B, A], `w` [B, 1].
pub fn bc_term(mean: &Tensor, act: &Tensor, w: &Tensor) -> Tensor {
    let distance = (mean.tanh() - act).square().sum_dim_intlist(-1, true, Kind::Float);
    (distance * w).mean(Kind::Float)
}

/// The gradient penalty on the critic, E[(|grad_x Q(x)|_2 - 1)^2] at x = u x_E + (1 - u) x_P,
/// x = (s, a), the expert and agent rows paired and u [B, 1] uniform in [0, 1]; each Q
/// network penalised, summed. Float32 weights (its double backward reaches the critic's
/// parameters); `normalise` maps raw observations to what the critic reads.
pub fn gradient_penalty(
    critic: &Critic,
    params: &Params,
    expert: &Batch,
    agent: &Batch,
    u: &Tensor,
    normalise: impl Fn(&Tensor) -> Tensor,
) -> Tensor {
    let mix = |e: &Tensor, p: &Tensor| (e * u + p * (u.ones_like() - u)).detach();
    let obs = normalise(&mix(&expert.obs, &agent.obs)).detach().set_requires_grad(true);
    let act = mix(&expert.act, &agent.act).set_requires_grad(true);
    let w = params.weights(Kind::Float);
    let per_net = critic.each_at(&w, &obs, &[&act]);
    let mut total: Option<Tensor> = None;
    for q in per_net {
        let q = q[0].sum(Kind::Float);
        let grads = Tensor::run_backward(&[&q], &[&obs, &act], true, true);
        let norm = (grads[0].square().sum_dim_intlist(-1, true, Kind::Float)
            + grads[1].square().sum_dim_intlist(-1, true, Kind::Float))
        .sqrt();
        let term = (norm - 1.0).square().mean(Kind::Float);
        total = Some(match total {
            None => term,
            Some(t) => t + term,
        });
    }
    total.expect("at least one Q network")
}

/// `n` numbers uniform in [0, 1) from `rng`, as a column [n, 1] on `device`.
pub fn uniform(rng: &mut ChaCha8Rng, n: i64, device: Device) -> Tensor {
    use rand::Rng;
    let values: Vec<f32> = (0..n).map(|_| rng.random::<f32>()).collect();
    Tensor::from_slice(&values).reshape([n, 1]).to_device(device)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(v: &[f32]) -> Tensor {
        Tensor::from_slice(v).reshape([v.len() as i64, 1])
    }

    fn batch<'a>(
        q: &'a (Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor),
    ) -> CriticBatch<'a> {
        CriticBatch {
            q_expert: &q.0,
            q_agent: &q.1,
            v_expert: &q.2,
            v_agent: &q.3,
            y_expert: &q.4,
            y_agent: &q.5,
            w: &q.6,
        }
    }

    /// Q_E = [2, 4], Q_P = [1, 3], V_E = [1.5, 2.5], V_P = [0.5, 1], y_E = [1, 1], y_P = [0, 2],
    /// w = [1, 0.5].
    fn data() -> (Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor) {
        (
            t(&[2.0, 4.0]),
            t(&[1.0, 3.0]),
            t(&[1.5, 2.5]),
            t(&[0.5, 1.0]),
            t(&[1.0, 1.0]),
            t(&[0.0, 2.0]),
            t(&[1.0, 0.5]),
        )
    }

    // By hand: T Q_E = [1, 3], T Q_P = [1, 1]; V - y: E [0.5, 1.5], P [0.5, -1].

    #[test]
    fn iq_learn_by_hand() {
        let d = data();
        let l = critic_loss(Algorithm::IqLearn, &batch(&d), 1.0, Chi2Weighting::Squared);
        assert!((l.expert_term - -2.0).abs() < 1e-6); // -(1 + 3)/2
        assert!((l.value_term - 0.375).abs() < 1e-6); // mean([(0.5+0.5)/2, (1.5-1)/2])
        assert!((l.chi2_term - 1.5).abs() < 1e-6); // mean([1, 9, 1, 1]) / (4 sigma) = 3 / 2
        assert!((l.loss.double_value(&[]) - (-2.0 + 0.375 + 1.5)).abs() < 1e-6);
    }

    #[test]
    fn ciql_e_weights_every_expert_term_by_w_over_lambda() {
        let d = data();
        let lambda = 0.75;
        let l = critic_loss(Algorithm::CiqlE, &batch(&d), lambda, Chi2Weighting::Linear);
        let w = [1.0 / lambda, 0.5 / lambda];
        assert!((l.expert_term - -(w[0] * 1.0 + w[1] * 3.0) / 2.0).abs() < 1e-6);
        assert!(
            (l.value_term - ((w[0] * 0.5 + 0.5) / 2.0 + (w[1] * 1.5 - 1.0) / 2.0) / 2.0).abs()
                < 1e-6
        );
        // Linear: mean([v1 * 1, v2 * 9, 1, 1]) / (4 sigma) with v = [4/3, 2/3]: (4/3 + 6 + 2) / 4 / 2.
        assert!((l.chi2_term - (4.0 / 3.0 + 6.0 + 2.0) / 8.0).abs() < 1e-6, "{}", l.chi2_term);
        assert_eq!(l.noise_term, 0.0);
        // Squared: mean([(v1 * 1)^2, (v2 * 3)^2, 1, 1]) / (4 sigma) = (16/9 + 4 + 2) / 8; the
        // other terms do not change.
        let s = critic_loss(Algorithm::CiqlE, &batch(&d), lambda, Chi2Weighting::Squared);
        assert!((s.chi2_term - (16.0 / 9.0 + 4.0 + 2.0) / 8.0).abs() < 1e-6, "{}", s.chi2_term);
        assert_eq!((s.expert_term, s.value_term), (l.expert_term, l.value_term));
        // IQ-Learn(filter) is the same objective on hard weights.
        for chi2 in [Chi2Weighting::Linear, Chi2Weighting::Squared] {
            let f = critic_loss(Algorithm::IqLearnFilter, &batch(&d), lambda, chi2);
            let e = critic_loss(Algorithm::CiqlE, &batch(&d), lambda, chi2);
            assert_eq!(f.loss.double_value(&[]), e.loss.double_value(&[]));
        }
    }

    #[test]
    fn ciql_a_penalises_noise_and_scales_the_agent_term_by_lambda() {
        let d = data();
        let lambda = 0.75;
        let l = critic_loss(Algorithm::CiqlA, &batch(&d), lambda, Chi2Weighting::Squared);
        assert!((l.expert_term - -2.0).abs() < 1e-6);
        assert!(
            (l.value_term - lambda * ((0.5 * 1.0 + 0.5) / 2.0 + (1.5 * 0.5 - 1.0) / 2.0) / 2.0)
                .abs()
                < 1e-6
        );
        assert!((l.chi2_term - 1.5).abs() < 1e-6);
        // mean_batch w = 0.75: (1 - 0.75) / (1 - 0.75) * mean([(0) * 1, 0.5 * 3]) = 0.75.
        assert!((l.noise_term - 0.75).abs() < 1e-6);
        let total = l.expert_term + l.value_term + l.chi2_term + l.noise_term;
        assert!((l.loss.double_value(&[]) - total).abs() < 1e-6);
    }

    #[test]
    fn noise_contributes_nothing_under_ciql_e_and_a_negative_reward_under_ciql_a() {
        // One expert transition of confidence 0: under CIQL-E its Q has no gradient; under
        // CIQL-A the loss rises with its Q (its implied reward is pushed down).
        for (algorithm, grad_sign) in [(Algorithm::CiqlE, 0.0), (Algorithm::CiqlA, 1.0)] {
            let q = t(&[2.0, 4.0]).set_requires_grad(true);
            let d = data();
            let b = CriticBatch {
                q_expert: &q,
                q_agent: &d.1,
                v_expert: &d.2,
                v_agent: &d.3,
                y_expert: &d.4,
                y_agent: &d.5,
                w: &t(&[1.0, 0.0]),
            };
            let l = critic_loss(algorithm, &b, 0.5, Chi2Weighting::Squared);
            l.loss.backward();
            let g = q.grad().double_value(&[1, 0]);
            if grad_sign == 0.0 {
                assert!(g.abs() < 1e-6, "{algorithm:?}: {g}");
            } else {
                assert!(g > 0.0, "{algorithm:?}: {g}");
            }
        }
    }

    #[test]
    fn the_actor_objective_weights_the_expert_half_by_confidence() {
        let (e, p, w) = (t(&[1.0, 3.0]), t(&[2.0, 2.0]), t(&[1.0, 0.0]));
        assert!(
            (actor_loss(Algorithm::IqLearn, &e, &p, &w, 1.0).double_value(&[]) - 2.0).abs() < 1e-6
        );
        // ((1 * 2 + 2) / 2 + (0 + 2) / 2) / 2 = 1.5 with lambda 0.5.
        assert!(
            (actor_loss(Algorithm::CiqlA, &e, &p, &w, 0.5).double_value(&[]) - 1.5).abs() < 1e-6
        );
    }
}
