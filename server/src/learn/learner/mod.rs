//! One learner: the actor, the critic and its target, their optimisers, the temperature,
//! and the update written in the paper's order (critic, actor, target). Every update is one
//! step of each optimiser on one expert batch and one equally large agent batch.
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::nn;
use tch::{Device, Kind, Tensor};

mod config;
mod policy;

pub use config::{FilterForm, Init, LearnerConfig, PRESETS};
use policy::Acting;
pub use policy::{ObsNorm, Policy};

use super::adam::Adam;
use super::nets::{Actor, Critic, Params, Registry, Sample, standard_normal};
use super::objectives::{
    Algorithm, CriticBatch, actor_loss, critic_loss, policy_chi2_term, uniform,
};
pub use super::objectives::{bc_term, gradient_penalty, value_at_policy};
use super::precision::Precision;
use crate::error::{Error, Result};

/// A batch of transitions on the learner's device, float32: obs [B, O], act [B, A],
/// next_obs [B, O], done [B, 1], w [B, 1] (confidence; 1 for agent data).
pub struct Batch {
    pub obs: Tensor,
    pub act: Tensor,
    pub next_obs: Tensor,
    pub done: Tensor,
    pub w: Tensor,
}

/// What one update reports; names equal the loss variables.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct UpdateMetrics {
    pub critic_loss: f64,
    pub expert_term: f64,
    pub value_term: f64,
    pub chi2_term: f64,
    pub noise_term: f64,
    pub actor_loss: f64,
    pub alpha_ent: f64,
    /// L2 norms of the critic's and the actor's gradients in this update (0 in events
    /// stored before they were reported; the actor's is 0 in updates that do not step it).
    #[serde(default)]
    pub critic_grad_norm: f64,
    #[serde(default)]
    pub actor_grad_norm: f64,
    /// Diagnostics (0 in events stored before they were reported): mean Q(s, a) of the
    /// batch's own actions and the reward it implies, r = Q(s, a) - gamma V(s'), on the
    /// expert and the agent half (the first Q network's); the policy's mean log std.
    #[serde(default)]
    pub q_expert: f64,
    #[serde(default)]
    pub q_agent: f64,
    #[serde(default)]
    pub reward_expert: f64,
    #[serde(default)]
    pub reward_agent: f64,
    #[serde(default)]
    pub log_std: f64,
    /// The levers' terms (0 where off): the behaviour-cloning term before beta, the
    /// gradient penalty and the chi-square term at the policy's actions with their weights.
    #[serde(default)]
    pub bc_term: f64,
    #[serde(default)]
    pub penalty_term: f64,
    #[serde(default)]
    pub policy_chi2_term: f64,
}

impl UpdateMetrics {
    /// The first loss or gradient norm that is not a finite number, by name: such an
    /// update has diverged (its gradient was not applied), and the run cannot go on.
    pub fn non_finite(&self) -> Option<(&'static str, f64)> {
        [
            ("critic_loss", self.critic_loss),
            ("actor_loss", self.actor_loss),
            ("critic_grad_norm", self.critic_grad_norm),
            ("actor_grad_norm", self.actor_grad_norm),
            ("alpha_ent", self.alpha_ent),
        ]
        .into_iter()
        .find(|(_, v)| !v.is_finite())
    }
}

pub struct Learner {
    pub config: LearnerConfig,
    pub device: Device,
    /// The format of the update's matmuls (acting and evaluating are always float32).
    pub precision: Precision,
    pub actor: Actor,
    pub critic: Critic,
    pub actor_params: Params,
    pub critic_params: Params,
    /// The critic's target copy (no gradients).
    pub target_params: Params,
    /// The Polyak-averaged actor (no gradients), with `actor_polyak` > 0.
    pub average_params: Option<Params>,
    /// The observation normalisation, with `obs_norm` (set by [`Learner::set_obs_norm`]).
    pub obs_norm: Option<ObsNorm>,
    actor_opt: Adam,
    critic_opt: Adam,
    /// log alpha_ent and its optimiser, when the temperature is learned.
    temperature: Option<(Params, Adam)>,
    /// The policy's sampling noise: a stream of our own, saved with the learner.
    pub noise: ChaCha8Rng,
    /// The confidence prior lambda for the algorithm (1 for IQ-Learn).
    pub lambda: f64,
    /// Updates done (decides which updates step the actor with `actor_every` > 1).
    updates_done: i64,
    obs_dim: i64,
    act_dim: i64,
}

impl Learner {
    /// A fresh learner (float32 updates; see [`Learner::with_precision`]). `mean_confidence`
    /// is mean w over the whole expert set. Weights are drawn from libtorch's generator seeded
    /// with `seed`, sampling noise from a stream seeded with `seed`.
    pub fn new(
        config: LearnerConfig,
        obs_dim: usize,
        act_dim: usize,
        mean_confidence: f64,
        device: Device,
        seed: u64,
    ) -> Result<Self> {
        config.validate()?;
        let (o, a) = (obs_dim as i64, act_dim as i64);
        // libtorch's generator is one per process: held from its seeding to the last draw, so
        // that learners made at once (two jobs starting, a re-test or a policy loading beside
        // a job starting) each draw their own seed's weights.
        static INIT: std::sync::Mutex<()> = std::sync::Mutex::new(());
        let _drawing = INIT.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        tch::manual_seed(seed as i64);
        // The var stores only initialise (libtorch's generator, in a fixed order) and name
        // the variables; the networks' parameters are the flat tensors made from them.
        let (actor_vs, critic_vs, target_vs) =
            (nn::VarStore::new(device), nn::VarStore::new(device), nn::VarStore::new(device));
        let (mut actor_reg, mut critic_reg, mut target_reg) =
            (Registry::new(&actor_vs), Registry::new(&critic_vs), Registry::new(&target_vs));
        let orthogonal = config.init == Init::Orthogonal;
        let bound = config.bounded_q.then(|| 1.0 / (1.0 - config.gamma));
        let actor =
            Actor::new(&mut actor_reg, o, a, &config.hidden, config.log_std_bounds, orthogonal);
        let critic =
            Critic::new(&mut critic_reg, o, a, &config.hidden, config.twin_critic, orthogonal)
                .bounded(bound);
        let _target =
            Critic::new(&mut target_reg, o, a, &config.hidden, config.twin_critic, orthogonal);
        let actor_params = actor_reg.into_params(true);
        let critic_params = critic_reg.into_params(true);
        let mut target_params = target_reg.into_params(false);
        target_params.copy_from(&critic_params);
        let average_params = (config.actor_polyak > 0.0).then(|| actor_params.detached_copy());
        let actor_opt = Adam::new(&actor_params, config.actor_lr);
        let critic_opt = Adam::new(&critic_params, config.critic_lr);
        let temperature = if config.learn_temperature {
            let vs = nn::VarStore::new(device);
            let mut reg = Registry::new(&vs);
            reg.var(&[], "log_alpha", &[1], nn::Init::Const(config.alpha_ent.ln()));
            let log_alpha = reg.into_params(true);
            let opt = Adam::new(&log_alpha, config.actor_lr.max(1e-4));
            Some((log_alpha, opt))
        } else {
            None
        };
        let lambda = match config.algorithm {
            Algorithm::IqLearn => 1.0,
            Algorithm::CiqlA => mean_confidence.max(config.lambda_min),
            Algorithm::IqLearnFilter if config.filter == FilterForm::Authors => 1.0,
            Algorithm::CiqlE | Algorithm::IqLearnFilter => mean_confidence.max(1e-6),
        };
        let noise = ChaCha8Rng::seed_from_u64(seed);
        Ok(Self {
            config,
            device,
            precision: Precision::Fp32,
            actor,
            critic,
            actor_params,
            critic_params,
            target_params,
            average_params,
            obs_norm: None,
            actor_opt,
            critic_opt,
            temperature,
            noise,
            lambda,
            updates_done: 0,
            obs_dim: o,
            act_dim: a,
        })
    }

    /// The same learner, its updates run in `precision`.
    pub fn with_precision(mut self, precision: Precision) -> Self {
        self.precision = precision;
        self
    }

    /// Sets the observation normalisation (with `obs_norm`; ignored without it).
    pub fn set_obs_norm(&mut self, norm: ObsNorm) {
        if self.config.obs_norm {
            self.obs_norm = Some(norm);
        }
    }

    /// `obs` as the networks see it.
    fn normalise(&self, obs: &Tensor) -> Tensor {
        match &self.obs_norm {
            Some(n) => n.apply(obs),
            None => obs.shallow_clone(),
        }
    }

    pub fn obs_dim(&self) -> usize {
        self.obs_dim as usize
    }

    pub fn act_dim(&self) -> usize {
        self.act_dim as usize
    }

    /// The current temperature.
    pub fn alpha_ent(&self) -> f64 {
        match &self.temperature {
            Some((log_alpha, _)) => log_alpha.flat().exp().double_value(&[0]),
            None => self.config.alpha_ent,
        }
    }

    /// Scales both learning rates to `factor` times the configured ones (a schedule).
    pub fn set_lr_scale(&mut self, factor: f64) {
        self.actor_opt.lr = self.config.actor_lr * factor;
        self.critic_opt.lr = self.config.critic_lr * factor;
    }

    /// One update: critic, actor, temperature, target (the actor and the temperature on
    /// every `actor_every`-th update only).
    pub fn update(&mut self, expert: &Batch, agent: &Batch) -> UpdateMetrics {
        let b = expert.obs.size()[0];
        let alpha = self.alpha_ent();
        let kind = self.precision.kind();
        let obs = self.normalise(&Tensor::cat(&[&expert.obs, &agent.obs], 0));
        let act = Tensor::cat(&[&expert.act, &agent.act], 0);
        let next_obs = self.normalise(&Tensor::cat(&[&expert.next_obs, &agent.next_obs], 0));
        let done = Tensor::cat(&[&expert.done, &agent.done], 0);

        // The policy's actions at the current states, with their graph: detached they are
        // the a' ~ pi(.|s) at which V(s) is taken; after the critic step the same sample,
        // reparameterised, drives the actor update (the actor has not moved in between, so
        // this is one forward pass instead of two, with the same distribution).
        let actor_w = self.actor_params.weights(kind);
        let eps = standard_normal(&mut self.noise, 4 * b, self.act_dim, self.device);
        let current = self.actor.sample(&actor_w, &obs, &eps.narrow(0, 0, 2 * b));
        // y = (1 - done) gamma V_target(s'), under no-grad; V from the minimum of the
        // target's Q networks (one network: its own).
        let y = tch::no_grad(|| {
            let next = self.actor.sample(&actor_w, &next_obs, &eps.narrow(0, 2 * b, 2 * b));
            let target_w = self.target_params.weights_detached(kind);
            let next_v = self.critic.q(&target_w, &next_obs, &next.action) - next.log_prob * alpha;
            (done.ones_like() - &done) * next_v * self.config.gamma
        });
        let step = CriticStep { obs: &obs, act: &act, y: &y, current: &current, alpha };
        let mut metrics = self.critic_step(&step, expert, agent);
        let (actor_loss, bc_term, actor_grad_norm) = self.actor_step(&obs, current, expert, alpha);
        metrics.actor_loss = actor_loss;
        metrics.bc_term = bc_term;
        metrics.actor_grad_norm = actor_grad_norm;

        // Soft target update: theta' <- theta' + tau (theta - theta').
        let tau = self.config.tau;
        tch::no_grad(|| {
            let mut target = self.target_params.flat().shallow_clone();
            let _ = target.lerp_(self.critic_params.flat(), tau);
        });
        metrics
    }

    /// The critic's step: its loss on both batches (the levers' terms included), one Adam
    /// step, and the diagnostics read from the same forward pass. The actor's numbers are
    /// filled in by [`Learner::update`].
    fn critic_step(&mut self, c: &CriticStep<'_>, expert: &Batch, agent: &Batch) -> UpdateMetrics {
        let b = expert.obs.size()[0];
        let kind = self.precision.kind();
        let (current_action, current_log_prob) =
            (c.current.action.detach(), c.current.log_prob.detach());
        // The critic at (s, a) and (s, a'), the states projected once per Q network. V(s)
        // is taken from the minimum over the networks, as V(s') is (clipped double Q).
        let critic_w = self.critic_params.weights(kind);
        let qs = self.critic.each_at(&critic_w, c.obs, &[c.act, &current_action]);
        let v = value_at_policy(&qs, &current_log_prob, c.alpha);
        let (y_expert, y_agent) = (c.y.narrow(0, 0, b), c.y.narrow(0, b, b));
        let (v_expert, v_agent) = (v.narrow(0, 0, b), v.narrow(0, b, b));
        let mut total = None;
        let mut terms = None;
        let (mut policy_chi2, mut penalty) = (0.0, 0.0);
        for pair in &qs {
            let q = &pair[0];
            let batch = CriticBatch {
                q_expert: &q.narrow(0, 0, b),
                q_agent: &q.narrow(0, b, b),
                v_expert: &v_expert,
                v_agent: &v_agent,
                y_expert: &y_expert,
                y_agent: &y_agent,
                w: &expert.w,
            };
            let loss =
                critic_loss(self.config.algorithm, &batch, self.lambda, self.config.ciqle_chi2);
            let mut net_loss = loss.loss.shallow_clone();
            if self.config.policy_chi2 > 0.0 {
                let term = policy_chi2_term(&pair[1], c.y) * self.config.policy_chi2;
                policy_chi2 += term.double_value(&[]);
                net_loss += term;
            }
            total = Some(match total {
                None => net_loss,
                Some(t) => t + net_loss,
            });
            terms.get_or_insert(loss);
        }
        let mut critic_total = total.expect("at least one Q network");
        if self.config.grad_penalty > 0.0 {
            let u = uniform(&mut self.noise, b, self.device);
            let term =
                gradient_penalty(&self.critic, &self.critic_params, expert, agent, &u, |o| {
                    self.normalise(o)
                }) * self.config.grad_penalty;
            penalty = term.double_value(&[]);
            critic_total += term;
        }
        let critic_grad_norm = self.critic_opt.backward_step(&critic_total);
        let terms = terms.expect("at least one Q network");
        let d = diagnostics(&qs[0][0], c.y, &c.current.log_std, b);
        UpdateMetrics {
            critic_loss: critic_total.double_value(&[]),
            expert_term: terms.expert_term,
            value_term: terms.value_term,
            chi2_term: terms.chi2_term,
            noise_term: terms.noise_term,
            alpha_ent: c.alpha,
            critic_grad_norm,
            q_expert: d[0],
            q_agent: d[1],
            reward_expert: d[2],
            reward_agent: d[3],
            log_std: d[4],
            penalty_term: penalty,
            policy_chi2_term: policy_chi2,
            ..UpdateMetrics::default()
        }
    }

    /// The actor's step against the updated critic (whose weights it reads detached: the
    /// gradient reaches the actions, not the critic's parameters), on every `actor_every`-th
    /// update, with the temperature's step and the Polyak average's move. Returns the SAC
    /// objective, the behaviour-cloning term (0 without it) and the gradient's norm (0 when
    /// the actor did not step).
    fn actor_step(
        &mut self,
        obs: &Tensor,
        sample: Sample,
        expert: &Batch,
        alpha: f64,
    ) -> (f64, f64, f64) {
        let b = expert.obs.size()[0];
        self.updates_done += 1;
        let actor_turn = (self.updates_done - 1) % self.config.actor_every as i64 == 0;
        let critic_w = self.critic_params.weights_detached(self.precision.kind());
        let q_policy = self.critic.q(&critic_w, obs, &sample.action);
        let inside = &sample.log_prob * alpha - &q_policy;
        let actor_objective = actor_loss(
            self.config.algorithm,
            &inside.narrow(0, 0, b),
            &inside.narrow(0, b, b),
            &expert.w,
            self.lambda,
        );
        let (actor_total, bc) = if self.config.bc_weight > 0.0 {
            let w = match self.config.algorithm {
                Algorithm::IqLearn => expert.w.ones_like(),
                _ => expert.w.shallow_clone(),
            };
            let bc = bc_term(&sample.mean.narrow(0, 0, b), &expert.act, &w);
            // TD3+BC's normalisation: the Q term divided by mean |Q| at the policy's actions.
            let scale = q_policy.detach().abs().mean(Kind::Float).clamp_min(1e-6);
            (&actor_objective / scale + &bc * self.config.bc_weight, bc.double_value(&[]))
        } else {
            (actor_objective.shallow_clone(), 0.0)
        };
        let grad_norm = if actor_turn { self.actor_opt.backward_step(&actor_total) } else { 0.0 };
        if let (true, Some((log_alpha, opt))) = (actor_turn, &mut self.temperature) {
            let target_entropy = -(self.act_dim as f64);
            let alpha_loss = -(log_alpha.flat().shallow_clone()
                * (sample.log_prob.detach() + target_entropy))
                .mean(Kind::Float);
            let _ = opt.backward_step(&alpha_loss);
        }
        // The actor's Polyak average: theta_avg <- theta_avg + rate (theta - theta_avg).
        if let (true, Some(average)) = (actor_turn, &self.average_params) {
            let rate = self.config.actor_polyak;
            tch::no_grad(|| {
                let _ = average.flat().shallow_clone().lerp_(self.actor_params.flat(), rate);
            });
        }
        (actor_objective.double_value(&[]), bc, grad_norm)
    }

    /// The weights the policy is evaluated and served with: the Polyak average where the
    /// learner keeps one, else the actor's.
    fn served_params(&self) -> &Params {
        self.average_params.as_ref().unwrap_or(&self.actor_params)
    }

    /// A copy of the policy that is evaluated and served (the Polyak average where kept), to
    /// act with on another thread (see [`Policy`]).
    pub fn policy(&self) -> Policy {
        self.policy_of(self.served_params())
    }

    /// A copy of the actor itself, which collects the agent's experience while training.
    pub fn behaviour_policy(&self) -> Policy {
        self.policy_of(&self.actor_params)
    }

    fn policy_of(&self, params: &Params) -> Policy {
        Policy {
            actor: self.actor.clone(),
            params: params.detached_copy(),
            norm: self.obs_norm.as_ref().map(ObsNorm::copy),
            obs_dim: self.obs_dim,
            act_dim: self.act_dim,
            device: self.device,
        }
    }

    /// Brings `policy` (made by [`Learner::behaviour_policy`]) up to the actor's weights.
    pub fn update_behaviour_policy(&self, policy: &mut Policy) {
        policy.params.copy_from(&self.actor_params);
    }

    /// Q(s, a) of the critic, float32, no gradients (raw observations).
    pub fn q_values(&self, obs: &Tensor, act: &Tensor) -> Tensor {
        let obs = self.normalise(obs);
        tch::no_grad(|| self.critic.q(&self.critic_params.weights_detached(Kind::Float), &obs, act))
    }

    /// Actions of the served policy sampled for given noise, float32, no gradients (raw
    /// observations).
    pub fn policy_sample(&self, obs: &Tensor, eps: &Tensor) -> Sample {
        let obs = self.normalise(obs);
        tch::no_grad(|| {
            self.actor.sample(&self.served_params().weights_detached(Kind::Float), &obs, eps)
        })
    }

    /// The learner's served actor and weights, to act with.
    fn acting(&self) -> Acting<'_> {
        Acting {
            actor: &self.actor,
            params: self.served_params(),
            norm: self.obs_norm.as_ref(),
            obs_dim: self.obs_dim,
            act_dim: self.act_dim,
            device: self.device,
        }
    }

    /// The mean actions tanh(mu) for a batch of observations (row-major [n, obs]).
    pub fn act_mean(&self, observations: &[f32]) -> Vec<f32> {
        self.acting().mean(observations)
    }

    /// Actions sampled from the policy, with the learner's noise stream.
    pub fn act_sample(&mut self, observations: &[f32]) -> Vec<f32> {
        let acting = Acting {
            actor: &self.actor,
            params: self.average_params.as_ref().unwrap_or(&self.actor_params),
            norm: self.obs_norm.as_ref(),
            obs_dim: self.obs_dim,
            act_dim: self.act_dim,
            device: self.device,
        };
        acting.sample(observations, &mut self.noise)
    }

    /// Every tensor of the learner's state (weights, optimiser moments, temperature, the
    /// actor's average, the update count), named.
    pub fn state_tensors(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::new();
        for (prefix, params) in [
            ("actor", &self.actor_params),
            ("critic", &self.critic_params),
            ("target", &self.target_params),
        ] {
            out.extend(params.named().into_iter().map(|(n, t)| (format!("{prefix}.{n}"), t)));
        }
        if let Some(average) = &self.average_params {
            out.extend(average.named().into_iter().map(|(n, t)| (format!("average.{n}"), t)));
        }
        out.extend(self.actor_opt.state("actor_opt"));
        out.extend(self.critic_opt.state("critic_opt"));
        if let Some((log_alpha, opt)) = &self.temperature {
            out.push(("log_alpha".to_owned(), log_alpha.flat().detach()));
            out.extend(opt.state("alpha_opt"));
        }
        out.push(("updates_done".to_owned(), Tensor::from_slice(&[self.updates_done])));
        out
    }

    /// Restores [`Learner::state_tensors`]; an error names what is missing. A state saved
    /// before the update count was kept counts from the actor optimiser's steps.
    pub fn restore_state(
        &mut self,
        saved: &std::collections::HashMap<String, Tensor>,
    ) -> Result<()> {
        let missing = |what: &str| {
            Error::FailedPrecondition(format!("the saved learner state has no {what}"))
        };
        let mut nets = vec![
            ("actor.", &self.actor_params),
            ("critic.", &self.critic_params),
            ("target.", &self.target_params),
        ];
        if let Some(average) = &self.average_params {
            nets.push(("average.", average));
        }
        for (prefix, params) in nets {
            params.load(prefix, saved).map_err(|e| {
                Error::FailedPrecondition(format!("the saved learner state does not fit: {e}"))
            })?;
        }
        if !self.actor_opt.restore("actor_opt", saved)
            || !self.critic_opt.restore("critic_opt", saved)
        {
            return Err(missing("optimiser state"));
        }
        if let Some((log_alpha, opt)) = &mut self.temperature {
            let src = saved.get("log_alpha").ok_or_else(|| missing("log_alpha"))?;
            tch::no_grad(|| log_alpha.flat().shallow_clone().copy_(&src.reshape([-1])));
            if !opt.restore("alpha_opt", saved) {
                return Err(missing("temperature optimiser state"));
            }
        }
        self.updates_done = match saved.get("updates_done") {
            Some(t) => t.int64_value(&[0]),
            None => self.actor_opt.step,
        };
        Ok(())
    }
}

/// What the critic's step reads from the update: the batches' states and actions (states
/// normalised), the target y, the policy's sample at the states and the temperature.
struct CriticStep<'a> {
    obs: &'a Tensor,
    act: &'a Tensor,
    y: &'a Tensor,
    current: &'a Sample,
    alpha: f64,
}

/// Mean Q and mean r = Q - y on the expert half (the first `b` rows) and the agent half, and
/// the policy's mean log std: the update's diagnostics, read in one go.
fn diagnostics(q: &Tensor, y: &Tensor, log_std: &Tensor, b: i64) -> Vec<f64> {
    let q = q.detach();
    let r = &q - y;
    let halves = [q.narrow(0, 0, b), q.narrow(0, b, b), r.narrow(0, 0, b), r.narrow(0, b, b)];
    let mut means: Vec<Tensor> = halves.iter().map(|t| t.mean(Kind::Float)).collect();
    means.push(log_std.detach().mean(Kind::Float));
    Vec::<f64>::try_from(Tensor::stack(&means, 0).to_kind(Kind::Double)).expect("five numbers")
}

/// Random batches shaped like real ones (for the update benchmark and smoke tests).
pub fn random_batch(b: usize, obs_dim: usize, act_dim: usize, device: Device) -> Batch {
    let opts = (Kind::Float, device);
    let b = b as i64;
    Batch {
        obs: Tensor::randn([b, obs_dim as i64], opts),
        act: Tensor::rand([b, act_dim as i64], opts) * 2.0 - 1.0,
        next_obs: Tensor::randn([b, obs_dim as i64], opts),
        done: Tensor::zeros([b, 1], opts),
        w: Tensor::rand([b, 1], opts),
    }
}

#[cfg(test)]
mod tests {
    use super::super::nets::Registry;
    use super::*;

    fn column(v: &[f32]) -> Tensor {
        Tensor::from_slice(v).reshape([v.len() as i64, 1])
    }

    fn close(a: f64, b: f64, what: &str) {
        assert!((a - b).abs() <= 1e-5 * b.abs().max(1.0), "{what}: {a} against {b}");
    }

    fn small(config: LearnerConfig) -> LearnerConfig {
        LearnerConfig { hidden: vec![16, 16], batch: 8, ..config }
    }

    /// The critic's output layer is float32 in every precision: at |Q| near 500 a bfloat16
    /// output would move in steps of 2 (8 significant bits).
    #[test]
    fn bf16_and_fp32_q_agree_to_1e_3_relative_at_500() {
        let config =
            LearnerConfig { hidden: vec![256, 256], ..LearnerConfig::new(Algorithm::CiqlA) };
        let learner = Learner::new(config, 50, 7, 0.6, Device::Cpu, 4).unwrap();
        let (obs, act) = {
            let b = random_batch(512, 50, 7, Device::Cpu);
            (b.obs, b.act)
        };
        // The output row made positive and scaled so that Q averages 500: a critic that has
        // learnt values of that size sums its last hidden units coherently.
        let named: std::collections::HashMap<String, Tensor> =
            learner.critic_params.named().into_iter().collect();
        let mut out = named["q1.rest.l1.weight"].shallow_clone();
        tch::no_grad(|| {
            let _ = out.abs_();
        });
        let q = |kind: Kind| {
            tch::no_grad(|| {
                learner.critic.q(&learner.critic_params.weights_detached(kind), &obs, &act)
            })
        };
        let scale = 500.0 / q(Kind::Float).abs().mean(Kind::Float).double_value(&[]);
        tch::no_grad(|| {
            let _ = out.g_mul_scalar_(scale);
        });
        let (q32, q16) = (q(Kind::Float), q(Kind::BFloat16));
        assert_eq!(q16.kind(), Kind::Float);
        // Relative, on average over the 512 states: the hidden layers' bfloat16 rounding
        // (about 5e-4) stays inside 1e-3.
        let relative =
            |q: &Tensor| ((q - &q32).abs() / q32.abs()).mean(Kind::Float).double_value(&[]);
        assert!(q32.abs().min().double_value(&[]) > 50.0);
        let off = relative(&q16);
        assert!(off < 1e-3, "bf16 Q off by {off} relative");
        // The test can tell: Q itself rounded to bfloat16 (8 significant bits, steps of 2 in
        // [256, 512)) is off by more.
        let rounding = relative(&q32.to_kind(Kind::BFloat16).to_kind(Kind::Float));
        assert!(rounding > 1e-3, "rounding {rounding}");
    }

    #[test]
    fn v_is_taken_from_the_minimum_of_the_q_networks() {
        // Net 1: Q(s, a') = [1, 5], net 2: [2, 3]; log pi = [0, 1], alpha 0.5.
        let qs = vec![
            vec![column(&[9.0, 9.0]), column(&[1.0, 5.0])],
            vec![column(&[9.0, 9.0]), column(&[2.0, 3.0])],
        ];
        let v = value_at_policy(&qs, &column(&[0.0, 1.0]), 0.5);
        assert_eq!(Vec::<f32>::try_from(v.view([-1])).unwrap(), [1.0, 2.5]);
        let one = value_at_policy(&qs[1..], &column(&[0.0, 1.0]), 0.5);
        assert_eq!(Vec::<f32>::try_from(one.view([-1])).unwrap(), [2.0, 2.5]);
    }

    #[test]
    fn the_behaviour_cloning_term_by_hand() {
        // Row 0: tanh(0) = 0 against (1, 0): distance 1; row 1: tanh(atanh 0.5) = 0.5 against
        // (0.5, 1): distance 1. Weighted by w = (1, 0.5): mean(1, 0.5) = 0.75.
        let mean = Tensor::from_slice(&[0.0f32, 0.0, 0.5f32.atanh(), 0.0]).reshape([2, 2]);
        let act = Tensor::from_slice(&[1.0f32, 0.0, 0.5, 1.0]).reshape([2, 2]);
        close(bc_term(&mean, &act, &column(&[1.0, 0.5])).double_value(&[]), 0.75, "bc");
    }

    #[test]
    fn the_chi_square_term_at_the_policys_actions_by_hand() {
        // Q(s, a') - y = [1, 3]: mean([1, 9]) / (4 sigma) = 5 / 2.
        let term = policy_chi2_term(&column(&[2.0, 4.0]), &column(&[1.0, 1.0]));
        close(term.double_value(&[]), 2.5, "policy chi2");
    }

    /// A one-unit critic Q = relu(3 s + 4 a + 10) (raw), whose gradient in (s, a) is (3, 4).
    fn tiny_critic(bound: Option<f64>) -> (Critic, Params) {
        let vs = nn::VarStore::new(Device::Cpu);
        let mut reg = Registry::new(&vs);
        let critic = Critic::new(&mut reg, 1, 1, &[1], false, false).bounded(bound);
        let params = reg.into_params(true);
        for (name, value) in [
            ("q1.l0.weight", 3.0),
            ("q1.l0.bias", 10.0),
            ("q1.l0_action", 4.0),
            ("q1.rest.l0.weight", 1.0),
            ("q1.rest.l0.bias", 0.0),
        ] {
            let (_, mut t) = params.named().into_iter().find(|(n, _)| n == name).unwrap();
            tch::no_grad(|| {
                let _ = t.fill_(value);
            });
        }
        (critic, params)
    }

    #[test]
    fn the_gradient_penalty_by_hand_and_its_gradient_reaches_the_critic() {
        let (critic, params) = tiny_critic(None);
        let rows = |v: &[f32]| Batch {
            obs: column(v),
            act: column(v),
            next_obs: column(v),
            done: column(&[0.0, 0.0]),
            w: column(&[1.0, 1.0]),
        };
        let (expert, agent) = (rows(&[0.5, 1.0]), rows(&[-0.5, 0.0]));
        // |grad Q| = |(3, 4)| = 5 wherever the unit is active: (5 - 1)^2 = 16.
        let u = column(&[0.25, 0.75]);
        let penalty =
            gradient_penalty(&critic, &params, &expert, &agent, &u, |o| o.shallow_clone());
        close(penalty.double_value(&[]), 16.0, "penalty");
        penalty.backward();
        let grad = params.flat().grad();
        // d/dw_s (sqrt(w_s^2 + w_a^2) - 1)^2 = 2 (5 - 1) 3 / 5 = 4.8, through the double backward.
        let names: Vec<String> = params.named().into_iter().map(|(n, _)| n).collect();
        let at = names.iter().position(|n| n == "q1.l0.weight").unwrap() as i64;
        close(grad.double_value(&[at]), 4.8, "d penalty / d w_s");
    }

    #[test]
    fn a_bounded_q_is_b_tanh_q_over_b() {
        let (critic, params) = tiny_critic(Some(100.0));
        let w = params.weights_detached(Kind::Float);
        let q = critic.q(&w, &column(&[0.0, 100.0]), &column(&[0.0, 0.0]));
        let q = Vec::<f32>::try_from(q.view([-1])).unwrap();
        // Raw Q 10 and 310.
        close(q[0].into(), 100.0 * (0.1f64).tanh(), "Q at 10");
        close(q[1].into(), 100.0 * (3.1f64).tanh(), "Q at 310");
    }

    #[test]
    fn the_actors_average_moves_by_its_rate_and_is_what_the_learner_serves() {
        let config =
            small(LearnerConfig { actor_polyak: 0.25, ..LearnerConfig::new(Algorithm::CiqlA) });
        let mut learner = Learner::new(config, 50, 7, 0.6, Device::Cpu, 0).unwrap();
        let before = learner.actor_params.flat().copy();
        learner.update(&random_batch(8, 50, 7, Device::Cpu), &random_batch(8, 50, 7, Device::Cpu));
        let after = learner.actor_params.flat().copy();
        let expected = &before + (&after - &before) * 0.25;
        let average = learner.average_params.as_ref().unwrap().flat();
        assert!(average.allclose(&expected, 1e-6, 1e-7, false));
        assert!(!average.allclose(&after, 1e-6, 1e-7, false));
        let obs: Vec<f32> = (0..50).map(|i| (i as f32 * 0.3).sin()).collect();
        let served = learner.policy().act_mean(&obs);
        assert_eq!(learner.act_mean(&obs), served);
        assert_ne!(learner.behaviour_policy().act_mean(&obs), served);
        // Saved and loaded, the checkpoint serves the average.
        let dir = tempfile::tempdir().unwrap();
        let manifest = super::super::checkpoint::Manifest {
            learner: learner.config.clone(),
            env: crate::sim::registry::spec("iiwa-lift-v1").unwrap(),
            mean_confidence: 0.6,
            updates: 1,
            success_rate: None,
            tested: None,
        };
        super::super::checkpoint::save(&learner, &manifest, &dir.path().join("c")).unwrap();
        let (loaded, _) =
            super::super::checkpoint::load(&dir.path().join("c"), Device::Cpu).unwrap();
        assert_eq!(loaded.act_mean(&obs), served);
    }

    #[test]
    fn the_actor_steps_every_k_updates() {
        let config =
            small(LearnerConfig { actor_every: 3, ..LearnerConfig::new(Algorithm::CiqlA) });
        let mut learner = Learner::new(config, 4, 2, 0.6, Device::Cpu, 0).unwrap();
        let mut moved = Vec::new();
        for _ in 0..7 {
            let before = learner.actor_params.flat().copy();
            let m = learner
                .update(&random_batch(8, 4, 2, Device::Cpu), &random_batch(8, 4, 2, Device::Cpu));
            let changed = !learner.actor_params.flat().equal(&before);
            assert_eq!(changed, m.actor_grad_norm > 0.0, "{m:?}");
            moved.push(changed);
        }
        assert_eq!(moved, [true, false, false, true, false, false, true]);
    }

    #[test]
    fn observations_are_normalised_by_the_expert_sets_mean_and_std() {
        let obs = Tensor::from_slice(&[1.0f32, 10.0, 3.0, 10.0]).reshape([2, 2]);
        let norm = ObsNorm::of(&obs);
        // Mean (2, 10); std (1, 0 -> the floor).
        let out = norm.apply(&Tensor::from_slice(&[4.0f32, 10.0]).reshape([1, 2]));
        assert_eq!(Vec::<f32>::try_from(out.view([-1])).unwrap(), [2.0, 0.0]);
        // A learner with it acts on (obs - mean) / std, and keeps it through a checkpoint.
        let config =
            small(LearnerConfig { obs_norm: true, ..LearnerConfig::new(Algorithm::CiqlA) });
        let mut normalised = Learner::new(config.clone(), 2, 2, 0.6, Device::Cpu, 0).unwrap();
        normalised.set_obs_norm(ObsNorm::new(&[2.0, 10.0], &[0.5, 4.0], Device::Cpu));
        let plain =
            Learner::new(LearnerConfig { obs_norm: false, ..config }, 2, 2, 0.6, Device::Cpu, 0)
                .unwrap();
        assert_eq!(normalised.act_mean(&[3.0, 14.0]), plain.act_mean(&[2.0, 1.0]));
        let q = |l: &Learner, o: [f32; 2]| {
            l.q_values(
                &Tensor::from_slice(&o).reshape([1, 2]),
                &Tensor::zeros([1, 2], (Kind::Float, Device::Cpu)),
            )
            .double_value(&[0, 0])
        };
        assert_eq!(q(&normalised, [3.0, 14.0]), q(&plain, [2.0, 1.0]));
        // Saved and loaded (at the environment's sizes), the normalisation comes back.
        let config =
            small(LearnerConfig { obs_norm: true, ..LearnerConfig::new(Algorithm::CiqlA) });
        let mut lift = Learner::new(config, 50, 7, 0.6, Device::Cpu, 0).unwrap();
        let mean: Vec<f32> = (0..50).map(|i| i as f32 * 0.01).collect();
        let std: Vec<f32> = (0..50).map(|i| 0.1 + i as f32 * 0.02).collect();
        lift.set_obs_norm(ObsNorm::new(&mean, &std, Device::Cpu));
        let dir = tempfile::tempdir().unwrap();
        let manifest = super::super::checkpoint::Manifest {
            learner: lift.config.clone(),
            env: crate::sim::registry::spec("iiwa-lift-v1").unwrap(),
            mean_confidence: 0.6,
            updates: 0,
            success_rate: None,
            tested: None,
        };
        super::super::checkpoint::save(&lift, &manifest, &dir.path().join("c")).unwrap();
        let (loaded, _) =
            super::super::checkpoint::load(&dir.path().join("c"), Device::Cpu).unwrap();
        let obs: Vec<f32> = (0..50).map(|i| (i as f32 * 0.7).cos()).collect();
        assert!(loaded.obs_norm.is_some());
        assert_eq!(loaded.act_mean(&obs), lift.act_mean(&obs));
        assert_ne!(loaded.act_mean(&obs), plain_at(&lift, &obs), "the normalisation is applied");
    }

    /// The actions of `learner`'s weights without its normalisation.
    fn plain_at(learner: &Learner, obs: &[f32]) -> Vec<f32> {
        let acting = Acting {
            actor: &learner.actor,
            params: &learner.actor_params,
            norm: None,
            obs_dim: learner.obs_dim,
            act_dim: learner.act_dim,
            device: Device::Cpu,
        };
        acting.mean(obs)
    }

    /// Every update reports Q and the reward it implies on both halves, the policy's log std,
    /// and the levers' terms where they are on, as computed from the learner before the step.
    #[test]
    fn updates_report_q_the_implied_reward_the_log_std_and_the_levers_terms() {
        let config = small(LearnerConfig {
            gamma: 0.0,
            bc_weight: 0.5,
            grad_penalty: 1.0,
            policy_chi2: 0.5,
            ..LearnerConfig::new(Algorithm::CiqlA)
        });
        let mut learner = Learner::new(config, 4, 2, 0.6, Device::Cpu, 0).unwrap();
        let (expert, agent) =
            (random_batch(8, 4, 2, Device::Cpu), random_batch(8, 4, 2, Device::Cpu));
        let mean_q =
            |b: &Batch| learner.q_values(&b.obs, &b.act).mean(Kind::Float).double_value(&[]);
        let (q_expert, q_agent) = (mean_q(&expert), mean_q(&agent));
        let eps = Tensor::zeros([8, 2], (Kind::Float, Device::Cpu));
        let at_expert = learner.policy_sample(&expert.obs, &eps);
        let log_std = (at_expert.log_std.mean(Kind::Float).double_value(&[])
            + learner.policy_sample(&agent.obs, &eps).log_std.mean(Kind::Float).double_value(&[]))
            / 2.0;
        let bc = bc_term(&at_expert.mean, &expert.act, &expert.w).double_value(&[]);
        let m = learner.update(&expert, &agent);
        close(m.q_expert, q_expert, "q_expert");
        close(m.q_agent, q_agent, "q_agent");
        // gamma 0: y = 0, so the implied reward is Q itself.
        close(m.reward_expert, q_expert, "reward_expert");
        close(m.reward_agent, q_agent, "reward_agent");
        close(m.log_std, log_std, "log_std");
        close(m.bc_term, bc, "bc_term");
        assert!(m.penalty_term > 0.0 && m.policy_chi2_term > 0.0, "{m:?}");
        // Off, the levers report nothing and cost nothing.
        let mut plain =
            Learner::new(small(LearnerConfig::new(Algorithm::CiqlA)), 4, 2, 0.6, Device::Cpu, 0)
                .unwrap();
        let p = plain.update(&expert, &agent);
        assert_eq!((p.bc_term, p.penalty_term, p.policy_chi2_term), (0.0, 0.0, 0.0));
    }

    #[test]
    fn learners_made_at_once_on_several_threads_draw_their_own_seeds_weights() {
        let config = LearnerConfig::new(Algorithm::CiqlA);
        let weights = |seed: u64| {
            let l = Learner::new(config.clone(), 50, 7, 0.6, Device::Cpu, seed).unwrap();
            let values = |p: &Params| Vec::<f32>::try_from(p.flat().to_kind(Kind::Float)).unwrap();
            (values(&l.actor_params), values(&l.critic_params))
        };
        let alone: Vec<_> = (0..4).map(weights).collect();
        assert_ne!(alone[0].0, alone[1].0, "seeds 0 and 1 drew the same actor");
        std::thread::scope(|s| {
            let threads: Vec<_> = (0..4u64)
                .map(|t| {
                    let (weights, alone) = (&weights, &alone);
                    s.spawn(move || {
                        for k in 0..5 {
                            let seed = (t + k) % 4;
                            let (actor, critic) = weights(seed);
                            let (a, c) = &alone[seed as usize];
                            assert!(actor == *a && critic == *c, "seed {seed} on thread {t}");
                        }
                    })
                })
                .collect();
            threads.into_iter().for_each(|t| t.join().unwrap());
        });
    }

    /// An update on numbers that overflow (or are NaN) reports the first non-finite loss or
    /// gradient by name, and applies no gradient: the parameters keep their finite values.
    #[test]
    fn a_diverging_update_is_reported_and_not_applied() {
        let config = LearnerConfig {
            hidden: vec![16, 16],
            batch: 8,
            ..LearnerConfig::new(Algorithm::CiqlA)
        };
        let mut learner = Learner::new(config, 4, 2, 0.6, Device::Cpu, 0).unwrap();
        let fine = learner
            .update(&random_batch(8, 4, 2, Device::Cpu), &random_batch(8, 4, 2, Device::Cpu));
        assert_eq!(fine.non_finite(), None, "{fine:?}");
        assert!(fine.critic_grad_norm > 0.0 && fine.actor_grad_norm > 0.0, "{fine:?}");
        let (critic, actor) =
            (learner.critic_params.flat().copy(), learner.actor_params.flat().copy());
        let mut bad = random_batch(8, 4, 2, Device::Cpu);
        bad.obs = bad.obs.fill(f64::NAN);
        let m = learner.update(&bad, &random_batch(8, 4, 2, Device::Cpu));
        let (what, value) = m.non_finite().expect("a NaN batch diverges");
        assert_eq!(what, "critic_loss");
        assert!(value.is_nan());
        let same = |a: &Tensor, b: &Tensor| (a - b).abs().max().double_value(&[]) == 0.0;
        assert!(same(&critic, learner.critic_params.flat()), "a NaN gradient moved the critic");
        assert!(same(&actor, learner.actor_params.flat()), "a NaN gradient moved the actor");
        assert!(learner.critic_params.flat().isfinite().all().int64_value(&[]) == 1);
    }

    #[test]
    fn updates_keep_every_loss_finite_and_move_the_target_toward_the_critic() {
        tch::manual_seed(1);
        for algorithm in Algorithm::ALL {
            let config =
                LearnerConfig { hidden: vec![32, 32], batch: 16, ..LearnerConfig::new(algorithm) };
            let mut learner = Learner::new(config, 10, 3, 0.6, Device::Cpu, 0).unwrap();
            let before = learner.target_params.flat().copy();
            for _ in 0..20 {
                let m = learner.update(
                    &random_batch(16, 10, 3, Device::Cpu),
                    &random_batch(16, 10, 3, Device::Cpu),
                );
                for v in [
                    m.critic_loss,
                    m.actor_loss,
                    m.expert_term,
                    m.value_term,
                    m.chi2_term,
                    m.noise_term,
                ] {
                    assert!(v.is_finite(), "{algorithm:?}: {m:?}");
                }
            }
            let moved =
                (learner.target_params.flat() - &before).abs().max().double_value(&[]) > 0.0;
            assert!(moved, "{algorithm:?}: target did not move");
            let actions = learner.act_mean(&[0.1; 20]);
            assert_eq!(actions.len(), 6);
            assert!(actions.iter().all(|a| a.abs() <= 1.0));
        }
    }

    #[test]
    fn presets_are_found_by_name_and_an_unknown_one_names_the_field() {
        let a = Algorithm::CiqlA;
        assert_eq!(LearnerConfig::preset("", a).unwrap(), LearnerConfig::new(a));
        assert_eq!(LearnerConfig::preset("default", a).unwrap(), LearnerConfig::new(a));
        let paper = LearnerConfig::preset("paper", a).unwrap();
        assert_eq!(
            (paper.batch, paper.critic_lr, paper.actor_lr, paper.alpha_ent),
            (1024, 5e-6, 5e-6, 1e-3)
        );
        let iq = LearnerConfig::preset("iq-learn", a).unwrap();
        assert_eq!((iq.batch, iq.critic_lr, iq.actor_lr, iq.alpha_ent), (256, 3e-4, 3e-5, 1e-2));
        match LearnerConfig::preset("fastest", a) {
            Err(Error::InvalidArgument { field, reason }) => {
                assert!(field == "preset" && reason.contains("iq-learn"), "{field}: {reason}")
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn a_learning_rate_scaled_to_zero_leaves_the_actor_and_critic_where_they_are() {
        tch::manual_seed(3);
        let config =
            LearnerConfig { hidden: vec![16], batch: 8, ..LearnerConfig::new(Algorithm::CiqlA) };
        let mut learner = Learner::new(config, 4, 2, 0.5, Device::Cpu, 0).unwrap();
        let weights =
            |l: &Learner| vec![l.actor_params.flat().copy(), l.critic_params.flat().copy()];
        let before = weights(&learner);
        learner.set_lr_scale(0.0);
        learner.update(&random_batch(8, 4, 2, Device::Cpu), &random_batch(8, 4, 2, Device::Cpu));
        assert!(weights(&learner).iter().zip(&before).all(|(a, b)| a.equal(b)));
        learner.set_lr_scale(1.0);
        learner.update(&random_batch(8, 4, 2, Device::Cpu), &random_batch(8, 4, 2, Device::Cpu));
        assert!(!weights(&learner).iter().zip(&before).all(|(a, b)| a.equal(b)));
    }

    #[test]
    fn a_learned_temperature_moves() {
        tch::manual_seed(2);
        let config = LearnerConfig {
            hidden: vec![16],
            batch: 8,
            learn_temperature: true,
            twin_critic: true,
            ..LearnerConfig::new(Algorithm::CiqlA)
        };
        let mut learner = Learner::new(config, 4, 2, 0.5, Device::Cpu, 0).unwrap();
        let start = learner.alpha_ent();
        for _ in 0..50 {
            learner
                .update(&random_batch(8, 4, 2, Device::Cpu), &random_batch(8, 4, 2, Device::Cpu));
        }
        assert_ne!(learner.alpha_ent(), start);
    }

    #[test]
    fn bf16_and_fp32_updates_agree() {
        // The same learner (same weights and noise stream: the second is restored from the
        // first, not re-seeded, since tests share libtorch's generator) updated once in each
        // precision on one batch of the Lift sizes.
        let config = LearnerConfig {
            hidden: vec![256, 256],
            batch: 256,
            ..LearnerConfig::new(Algorithm::CiqlA)
        };
        let mut fp32 = Learner::new(config.clone(), 50, 7, 0.6, Device::Cpu, 0).unwrap();
        let mut bf16 = Learner::new(config, 50, 7, 0.6, Device::Cpu, 0)
            .unwrap()
            .with_precision(Precision::Bf16);
        bf16.restore_state(&fp32.state_tensors().into_iter().map(|(n, t)| (n, t.copy())).collect())
            .unwrap();
        let (expert, agent) =
            (random_batch(256, 50, 7, Device::Cpu), random_batch(256, 50, 7, Device::Cpu));
        // The actor loss, alpha log pi - Q, nearly cancels at the start (orthogonal weights,
        // zero biases: |Q| ~ 0.1): it is held to 1% of |Q|'s scale, not of itself.
        let q_scale =
            fp32.q_values(&expert.obs, &expert.act).abs().mean(Kind::Float).double_value(&[]);
        let (a, b) = (fp32.update(&expert, &agent), bf16.update(&expert, &agent));
        // bfloat16 keeps 8 significant bits (rounding 2^-9 relative per number); the layers
        // sum 50-256 products, so outputs stay within about 1%. The critic's terms partly
        // cancel, so each is held to 1% of their summed magnitudes, not of itself.
        let scale = [a.expert_term, a.value_term, a.chi2_term, a.noise_term]
            .iter()
            .map(|t| t.abs())
            .sum::<f64>();
        for (name, x, y) in [
            ("expert_term", a.expert_term, b.expert_term),
            ("value_term", a.value_term, b.value_term),
            ("chi2_term", a.chi2_term, b.chi2_term),
            ("noise_term", a.noise_term, b.noise_term),
            ("critic_loss", a.critic_loss, b.critic_loss),
        ] {
            assert!((x - y).abs() <= 0.01 * scale, "{name}: fp32 {x} vs bf16 {y} (scale {scale})");
        }
        assert!(
            (a.actor_loss - b.actor_loss).abs() <= 0.01 * a.actor_loss.abs().max(q_scale),
            "actor_loss {} vs {} (|Q| {q_scale})",
            a.actor_loss,
            b.actor_loss
        );
        // The gradients the update stepped with (left in the flat tensors' grad) point the
        // same way: cosine similarity above 0.99 for the critic and the actor.
        let cosine = |x: &Tensor, y: &Tensor| {
            (x * y).sum(Kind::Double).double_value(&[])
                / (x.norm().double_value(&[]) * y.norm().double_value(&[]))
        };
        let critic = cosine(&fp32.critic_params.flat().grad(), &bf16.critic_params.flat().grad());
        let actor = cosine(&fp32.actor_params.flat().grad(), &bf16.actor_params.flat().grad());
        assert!(critic > 0.99 && actor > 0.99, "cosine: critic {critic}, actor {actor}");
        assert_eq!(bf16.critic_params.flat().kind(), Kind::Float, "master weights stay float32");
    }
}
