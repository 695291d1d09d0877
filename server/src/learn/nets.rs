//! The networks, on libtorch through tch: the SAC actor (a tanh-squashed diagonal Gaussian)
//! and the Q critic (single by default, twin as an option). Shapes: observations [B, obs],
//! actions [B, act], values [B, 1]. All float32.
use tch::nn::{self, Module};
use tch::Tensor;

/// log(2 pi) / 2.
const HALF_LOG_2PI: f64 = 0.918_938_533_204_672_8;

/// A ReLU multilayer perceptron (no activation after the last layer).
#[derive(Debug)]
pub struct Mlp {
    layers: Vec<nn::Linear>,
}

impl Mlp {
    pub fn new(path: &nn::Path, input: i64, hidden: &[i64], output: i64) -> Self {
        let mut sizes = vec![input];
        sizes.extend_from_slice(hidden);
        sizes.push(output);
        let layers = sizes
            .windows(2)
            .enumerate()
            .map(|(i, w)| nn::linear(path / format!("l{i}"), w[0], w[1], Default::default()))
            .collect();
        Self { layers }
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> Tensor {
        let last = self.layers.len().saturating_sub(1);
        self.layers.iter().enumerate().fold(x.shallow_clone(), |h, (i, layer)| {
            let h = layer.forward(&h);
            if i < last { h.relu() } else { h }
        })
    }
}

/// The policy: mean and log standard deviation of a Gaussian, squashed by tanh into [-1, 1].
#[derive(Debug)]
pub struct Actor {
    net: Mlp,
    log_std_min: f64,
    log_std_max: f64,
}

/// A sampled action with its log-probability under the policy.
pub struct Sample {
    pub action: Tensor,
    /// u, the Gaussian sample before tanh.
    pub pre_tanh: Tensor,
    /// log pi(a|s), [B, 1], with the tanh change-of-variables correction.
    pub log_prob: Tensor,
}

impl Actor {
    pub fn new(path: &nn::Path, obs: i64, act: i64, hidden: &[i64], log_std_bounds: [f64; 2]) -> Self {
        Self { net: Mlp::new(path, obs, hidden, 2 * act), log_std_min: log_std_bounds[0], log_std_max: log_std_bounds[1] }
    }

    /// Mean and log std; the log std squashed smoothly into [min, max] (paper: [-5, 2]).
    fn gaussian(&self, obs: &Tensor) -> (Tensor, Tensor) {
        let out = self.net.forward(obs).chunk(2, -1);
        let (mean, raw) = (&out[0], &out[1]);
        let log_std = raw.tanh() * (0.5 * (self.log_std_max - self.log_std_min)) + 0.5 * (self.log_std_max + self.log_std_min);
        (mean.shallow_clone(), log_std)
    }

    /// a = tanh(mu + sigma eps) for given standard normal noise eps [B, act] (drawn by the
    /// caller from its own seeded stream, so runs replay exactly), reparameterised so
    /// gradients reach the actor.
    pub fn sample(&self, obs: &Tensor, eps: &Tensor) -> Sample {
        let (mean, log_std) = self.gaussian(obs);
        let u = &mean + log_std.exp() * eps;
        let log_prob_u = (eps.square() * -0.5 - &log_std - HALF_LOG_2PI).sum_dim_intlist(-1, true, tch::Kind::Float);
        Sample { action: u.tanh(), log_prob: log_prob_u - tanh_log_det(&u), pre_tanh: u }
    }

    /// The deterministic action tanh(mu), for evaluation and serving.
    pub fn mean_action(&self, obs: &Tensor) -> Tensor {
        self.gaussian(obs).0.tanh()
    }
}

/// Standard normal noise [rows, cols] from `rng`, on `device`.
pub fn standard_normal(rng: &mut rand_chacha::ChaCha8Rng, rows: i64, cols: i64, device: tch::Device) -> Tensor {
    use rand_distr::Distribution;
    let values: Vec<f32> = (0..rows * cols).map(|_| rand_distr::StandardNormal.sample(rng)).collect();
    Tensor::from_slice(&values).reshape([rows, cols]).to_device(device)
}

/// log |d tanh(u) / du| summed over action dimensions, in the numerically stable form
/// 2 (log 2 - u - softplus(-2u)); [B, 1].
pub fn tanh_log_det(u: &Tensor) -> Tensor {
    ((-u - (u * -2.0).softplus() + std::f64::consts::LN_2) * 2.0).sum_dim_intlist(-1, true, tch::Kind::Float)
}

/// One Q network. Its first layer is split into the state and the action columns, so that
/// Q at several actions of the same states projects the states once, and the gradient to
/// the actions (the actor's update) skips the state columns.
#[derive(Debug)]
struct QNet {
    state_in: nn::Linear,
    action_in: Tensor,
    rest: Mlp,
}

impl QNet {
    fn new(path: &nn::Path, obs: i64, act: i64, hidden: &[i64]) -> Self {
        let first = hidden[0];
        // The split layer's initialisation is that of one nn::Linear over obs + act inputs.
        let bound = 1.0 / ((obs + act) as f64).sqrt();
        let init = nn::Init::Uniform { lo: -bound, up: bound };
        let state_in = nn::linear(path / "l0", obs, first, nn::LinearConfig { ws_init: init, bs_init: Some(init), bias: true });
        let action_in = path.var("l0_action", &[first, act], init);
        Self { state_in, action_in, rest: Mlp::new(&(path / "rest"), first, &hidden[1..], 1) }
    }

    /// Q for each action set, all at the same states: [B, 1] each.
    fn at(&self, obs: &Tensor, actions: &[&Tensor]) -> Vec<Tensor> {
        let state = self.state_in.forward(obs);
        actions.iter().map(|a| self.rest.forward(&(&state + a.matmul(&self.action_in.tr())).relu())).collect()
    }
}

/// Q(s, a): one network, or two whose minimum is used (twin, as an option).
#[derive(Debug)]
pub struct Critic {
    nets: Vec<QNet>,
}

impl Critic {
    pub fn new(path: &nn::Path, obs: i64, act: i64, hidden: &[i64], twin: bool) -> Self {
        let count = if twin { 2 } else { 1 };
        Self { nets: (0..count).map(|i| QNet::new(&(path / format!("q{}", i + 1)), obs, act, hidden)).collect() }
    }

    /// Per Q network, Q at each of `actions` (all taken at `obs`).
    pub fn each_at(&self, obs: &Tensor, actions: &[&Tensor]) -> Vec<Vec<Tensor>> {
        self.nets.iter().map(|q| q.at(obs, actions)).collect()
    }

    /// Q(s, a): the minimum over the networks.
    pub fn q(&self, obs: &Tensor, act: &Tensor) -> Tensor {
        let mut qs = self.each_at(obs, &[act]).into_iter().map(|mut v| v.remove(0));
        let first = qs.next().expect("one or two Q networks");
        qs.fold(first, |a, b| a.minimum(&b))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_tanh_correction_matches_log_of_one_minus_tanh_squared() {
        let u = Tensor::from_slice(&[-3.0f32, -0.5, 0.0, 0.7, 2.5]).reshape([1, 5]);
        let direct = (u.ones_like() - u.tanh().square()).log().sum(tch::Kind::Float).double_value(&[]);
        let stable = tanh_log_det(&u).double_value(&[0, 0]);
        assert!((direct - stable).abs() < 1e-4, "{direct} vs {stable}");
        // At u = 0 the correction is log 1 = 0 per dimension.
        assert!(tanh_log_det(&Tensor::zeros([1, 3], (tch::Kind::Float, tch::Device::Cpu))).double_value(&[0, 0]).abs() < 1e-6);
    }

    #[test]
    fn the_log_prob_is_the_gaussian_density_minus_the_tanh_correction() {
        tch::manual_seed(0);
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let actor = Actor::new(&vs.root(), 4, 2, &[8], [-5.0, 2.0]);
        let obs = Tensor::randn([3, 4], (tch::Kind::Float, tch::Device::Cpu));
        let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(0);
        let s = actor.sample(&obs, &standard_normal(&mut rng, 3, 2, tch::Device::Cpu));
        let (mean, log_std) = actor.gaussian(&obs);
        let u = &s.pre_tanh;
        let z = (u - &mean) / log_std.exp();
        let gaussian = (z.square() * -0.5 - &log_std - HALF_LOG_2PI).sum_dim_intlist(-1, true, tch::Kind::Float);
        let expected = gaussian - tanh_log_det(u);
        assert!(s.action.allclose(&u.tanh(), 1e-6, 1e-6, false));
        let diff = (s.log_prob - expected).abs().max().double_value(&[]);
        assert!(diff < 1e-3, "{diff}");
        assert!(s.action.abs().max().double_value(&[]) <= 1.0);
        assert!(log_std.min().double_value(&[]) >= -5.0 && log_std.max().double_value(&[]) <= 2.0);
    }
}
