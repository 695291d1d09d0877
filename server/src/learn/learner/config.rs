//! A learner's settings ([`LearnerConfig`]), the named presets and the forms a few of the
//! paper's details take.
use serde::{Deserialize, Serialize};

use super::super::objectives::{Algorithm, Chi2Weighting};
use crate::error::{Error, Result};

/// Learner settings. Defaults: the paper's objectives and temperature with a smaller batch
/// and faster learning rates, measured to reach the paper's success on the human Lift data
/// sooner (see [`LearnerConfig::new`]); [`LearnerConfig::paper`] holds the paper's runs and
/// [`LearnerConfig::iq_learn`] IQ-Learn's own MuJoCo settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LearnerConfig {
    pub algorithm: Algorithm,
    /// Hidden layer widths of the actor and the critic. Default [256, 256].
    pub hidden: Vec<i64>,
    /// Transitions per batch, expert and agent each. Default 256.
    pub batch: usize,
    /// Critic learning rate (Adam). Default 3e-5.
    pub critic_lr: f64,
    /// Actor learning rate (Adam). Default 3e-5.
    pub actor_lr: f64,
    /// Discount. Default 0.99.
    pub gamma: f64,
    /// Soft target update rate per update. Default 0.005.
    pub tau: f64,
    /// Entropy temperature alpha_ent (initial value when learned). Default 1e-3.
    pub alpha_ent: f64,
    /// Learn the temperature toward entropy -|A| (SAC); default false (fixed, as the paper).
    pub learn_temperature: bool,
    /// Two Q networks, minimum of both; default false (one, as the paper).
    pub twin_critic: bool,
    /// Bounds of the actor's log standard deviation. Default [-5, 2].
    pub log_std_bounds: [f64; 2],
    /// CIQL-A's floor on lambda = mean confidence. Default 0.1.
    pub lambda_min: f64,
    /// How the networks' weights start. Default orthogonal with zero biases (the authors'
    /// runs); absent from settings stored before it existed, which ran libtorch's default.
    #[serde(default = "Init::legacy")]
    pub init: Init,
    /// CIQL-E's chi-square term (and IQ-Learn(filter)'s, the same code path). Default
    /// squared (the authors' runs); absent from older settings, which ran linear.
    #[serde(default = "Chi2Weighting::legacy")]
    pub ciqle_chi2: Chi2Weighting,
    /// IQ-Learn(filter)'s weights and lambda. Default authors; absent from older settings,
    /// which ran binary.
    #[serde(default = "FilterForm::legacy")]
    pub filter: FilterForm,
    /// The levers against the late collapse (docs/study.md); each off by default, and absent
    /// from settings stored before they existed, which ran without them.
    /// Rate of a Polyak-averaged copy of the actor per actor step; 0: none. With it, the
    /// policy that is evaluated and served is the average ([`Learner::policy`]).
    #[serde(default)]
    pub actor_polyak: f64,
    /// The actor (and a learned temperature) steps once every `actor_every` updates.
    #[serde(default = "one_update")]
    pub actor_every: usize,
    /// beta of the confidence-weighted behaviour-cloning term on the actor (TD3+BC's form,
    /// [`bc_term`]); 0: none.
    #[serde(default)]
    pub bc_weight: f64,
    /// lambda of the gradient penalty on the critic ([`gradient_penalty`]); 0: none.
    #[serde(default)]
    pub grad_penalty: f64,
    /// Weight of the chi-square term at the current policy's actions
    /// ([`super::objectives::policy_chi2_term`]); 0: none.
    #[serde(default)]
    pub policy_chi2: f64,
    /// Q = B tanh(q / B), B = 1 / (1 - gamma) ([`Critic::bounded`]).
    #[serde(default)]
    pub bounded_q: bool,
    /// Observations normalised by the expert set's mean and standard deviation ([`ObsNorm`]).
    #[serde(default)]
    pub obs_norm: bool,
}

fn one_update() -> usize {
    1
}

/// Initial weights of every linear layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Init {
    /// Orthogonal weights (gain 1), zero biases: the authors' runs. The critic's first layer,
    /// split into state and action columns, is one orthogonal matrix over both.
    Orthogonal,
    /// libtorch's `nn::linear` default: Kaiming-uniform weights, uniform biases in
    /// +-1/sqrt(fan_in).
    TorchDefault,
}

/// IQ-Learn(filter)'s weights and prior.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FilterForm {
    /// The authors' runs: lambda = 1; w = 0 beyond theta_n, 1 within, and the actuator
    /// stage's weight kept (1.5 while grasping, not clipped to 1).
    Authors,
    /// w = 1 wherever the confidence is above 0, else 0; lambda = mean w (ciql before the
    /// authors' runs were read).
    Binary,
}

impl Init {
    pub(crate) fn legacy() -> Self {
        Self::TorchDefault
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Orthogonal => "orthogonal",
            Self::TorchDefault => "torch-default",
        }
    }

    pub fn parse(s: &str) -> Result<Self> {
        match s {
            "orthogonal" => Ok(Self::Orthogonal),
            "torch-default" => Ok(Self::TorchDefault),
            other => Err(Error::invalid(
                "init",
                format!("{} is not one of orthogonal, torch-default", crate::error::quote(other)),
            )),
        }
    }
}

impl FilterForm {
    fn legacy() -> Self {
        Self::Binary
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Authors => "authors",
            Self::Binary => "binary",
        }
    }

    pub fn parse(s: &str) -> Result<Self> {
        match s {
            "authors" => Ok(Self::Authors),
            "binary" => Ok(Self::Binary),
            other => Err(Error::invalid(
                "filter",
                format!("{} is not one of authors, binary", crate::error::quote(other)),
            )),
        }
    }

    /// The hard weight of a transition whose confidence is `w`.
    pub fn hard_weight(self, w: f64) -> f64 {
        match self {
            Self::Authors if w > 1.0 => w,
            _ if w > 0.0 => 1.0,
            _ => 0.0,
        }
    }
}

/// The named presets, as [`LearnerConfig::preset`] takes them.
pub const PRESETS: [&str; 3] = ["default", "paper", "iq-learn"];

impl LearnerConfig {
    /// The default preset: batch 256 + 256, critic and actor lr 3e-5, alpha_ent 1e-3. On
    /// the shared human Better(30) data (CIQL-A, seed 0) it grasped in 7 of 10 evaluation
    /// episodes after 30 000 updates, where IQ-Learn's MuJoCo settings ([`Self::iq_learn`])
    /// grasped in none after 60 000 and their critic's Bellman residual grew (chi-square
    /// term 15); the paper's runs ([`Self::paper`]) take 500 000 updates at lr 5e-6.
    pub fn new(algorithm: Algorithm) -> Self {
        Self {
            algorithm,
            hidden: vec![256, 256],
            batch: 256,
            critic_lr: 3e-5,
            actor_lr: 3e-5,
            gamma: 0.99,
            tau: 0.005,
            alpha_ent: 1e-3,
            learn_temperature: false,
            twin_critic: false,
            log_std_bounds: [-5.0, 2.0],
            lambda_min: 0.1,
            init: Init::Orthogonal,
            ciqle_chi2: Chi2Weighting::Squared,
            filter: FilterForm::Authors,
            actor_polyak: 0.0,
            actor_every: 1,
            bc_weight: 0.0,
            grad_penalty: 0.0,
            policy_chi2: 0.0,
            bounded_q: false,
            obs_norm: false,
        }
    }

    /// The paper's runs: batch 1024 + 1024, both learning rates 5e-6, alpha_ent 1e-3, one Q
    /// network, orthogonal initialisation, the squared CIQL-E term, the authors' filter.
    pub fn paper(algorithm: Algorithm) -> Self {
        Self {
            batch: 1024,
            critic_lr: 5e-6,
            actor_lr: 5e-6,
            alpha_ent: 1e-3,
            ..Self::new(algorithm)
        }
    }

    /// IQ-Learn's own MuJoCo settings: batch 256, critic lr 3e-4, actor lr 3e-5, alpha_ent 1e-2.
    pub fn iq_learn(algorithm: Algorithm) -> Self {
        Self {
            batch: 256,
            critic_lr: 3e-4,
            actor_lr: 3e-5,
            alpha_ent: 1e-2,
            ..Self::new(algorithm)
        }
    }

    /// A preset by name (one of [`PRESETS`]; empty means `default`).
    pub fn preset(name: &str, algorithm: Algorithm) -> Result<Self> {
        match name {
            "" | "default" => Ok(Self::new(algorithm)),
            "paper" => Ok(Self::paper(algorithm)),
            "iq-learn" => Ok(Self::iq_learn(algorithm)),
            other => Err(Error::invalid(
                "preset",
                format!("{} is not one of {}", crate::error::quote(other), PRESETS.join(", ")),
            )),
        }
    }

    /// Checks every setting against its bound in [`crate::bounds::train`].
    pub fn validate(&self) -> Result<()> {
        use crate::bounds::train as b;
        b::BATCH.check(self.batch)?;
        b::HIDDEN_LAYERS.check(self.hidden.len())?;
        for (i, &h) in self.hidden.iter().enumerate() {
            b::HIDDEN_WIDTH.check_as(&format!("hidden[{i}]"), h)?;
        }
        b::CRITIC_LR.check(self.critic_lr)?;
        b::ACTOR_LR.check(self.actor_lr)?;
        b::ALPHA_ENT.check(self.alpha_ent)?;
        b::GAMMA.check(self.gamma)?;
        b::TAU.check(self.tau)?;
        b::LAMBDA_MIN.check(self.lambda_min)?;
        b::ACTOR_POLYAK.check(self.actor_polyak)?;
        b::ACTOR_EVERY.check(self.actor_every)?;
        b::BC_WEIGHT.check(self.bc_weight)?;
        b::GRAD_PENALTY.check(self.grad_penalty)?;
        b::POLICY_CHI2.check(self.policy_chi2)?;
        let [low, high] = self.log_std_bounds;
        b::LOG_STD.check_as("log_std_bounds[0]", low)?;
        b::LOG_STD.check_as("log_std_bounds[1]", high)?;
        if low >= high {
            return Err(Error::invalid(
                "log_std_bounds",
                format!("[{low}, {high}]: the lower end must be below the upper"),
            ));
        }
        Ok(())
    }

    /// Weights of the actor and the critic (and the critic's twin), float32 numbers.
    pub fn parameter_count(&self, obs: usize, act: usize) -> u64 {
        let mlp = |input: usize, output: usize| {
            let mut widths = vec![input as u64];
            widths.extend(self.hidden.iter().map(|&h| h.max(0) as u64));
            widths.push(output as u64);
            widths.windows(2).map(|w| w[0] * w[1] + w[1]).sum::<u64>()
        };
        let critics = if self.twin_critic { 2 } else { 1 };
        mlp(obs, 2 * act) + critics * mlp(obs + act, 1)
    }
}
