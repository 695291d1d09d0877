//! The networks, on libtorch through tch: the SAC actor (a tanh-squashed diagonal Gaussian)
//! and the Q critic (single by default, twin as an option). Shapes: observations [B, obs],
//! actions [B, act], values [B, 1].
//!
//! Each network's parameters live in one flat float32 tensor ([`Params`]); a forward pass
//! takes [`Weights`], views of that tensor in the pass's precision. One flat tensor makes the
//! optimiser step, the soft target update and the bfloat16 cast one libtorch call per network
//! instead of one per layer (an update is small enough that per-call costs show). In bfloat16
//! the matmuls and the activations between layers are bfloat16 (AMX or AVX512-BF16 do them,
//! accumulating in float32); every network output is cast back to float32 before anything
//! else is computed from it, so log-probabilities, Q values, TD targets and the losses stay
//! float32 (see [`crate::learn::precision`]). The network inputs (observations, the
//! critic's actions) are not rounded to bfloat16: the observation is not normalised, and in
//! bfloat16 a position near 1 m moves in steps of 7.8 mm (a cube height near 0.83 m in steps
//! of 3.9 mm), coarser than a grasp, and no later layer could see below that. An input layer
//! splits x into x_hi = bf16(x) and x_lo = bf16(x - x_hi) and multiplies [x_hi | x_lo] by
//! [W | W], x to 16 significant bits, for a bfloat16 matmul with twice the (few) input
//! columns. Its output units are still rounded to bfloat16, but each rounds a different
//! projection of x, so together they keep finer differences than any one of them (a float32
//! input layer did the same at 12% of the whole update's time, the split at 7%).
use tch::nn;
use tch::{Kind, Tensor};

/// log(2 pi) / 2.
const HALF_LOG_2PI: f64 = 0.918_938_533_204_672_8;

/// The variables modules create while they are built, in creation order, under the names a
/// `tch::nn::VarStore` gives them (the names checkpoints store).
pub struct Registry<'a> {
    root: nn::Path<'a>,
    vars: Vec<(String, Tensor)>,
}

/// Where a linear layer's weight and bias are in a network's [`Weights`].
#[derive(Debug, Clone, Copy)]
pub(crate) struct Layer {
    pub(crate) weight: usize,
    pub(crate) bias: usize,
}

impl<'a> Registry<'a> {
    /// Variables are initialised through `vs` (libtorch's generator, in creation order), then
    /// copied into [`Params`] by [`Registry::into_params`].
    pub fn new(vs: &'a nn::VarStore) -> Self {
        Self { root: vs.root(), vars: Vec::new() }
    }

    fn add(&mut self, name: String, t: Tensor) -> usize {
        self.vars.push((name, t));
        self.vars.len() - 1
    }

    /// An `nn::linear` layer (its initialisation) at `path`.
    pub(crate) fn linear(
        &mut self,
        path: &[&str],
        input: i64,
        output: i64,
        config: nn::LinearConfig,
    ) -> Layer {
        let at = path.iter().fold(self.root.clone(), |p, c| p / *c);
        let lin = nn::linear(&at, input, output, config);
        let weight = self.add(at.path("weight"), lin.ws);
        let bias = self.add(at.path("bias"), lin.bs.expect("layers have a bias"));
        Layer { weight, bias }
    }

    /// A variable at `path`/`name` holding `t` (made by the caller).
    fn tensor(&mut self, path: &[&str], name: &str, t: Tensor) -> usize {
        let at = path.iter().fold(self.root.clone(), |p, c| p / *c);
        self.add(at.path(name), t)
    }

    pub(crate) fn var(&mut self, path: &[&str], name: &str, dims: &[i64], init: nn::Init) -> usize {
        let at = path.iter().fold(self.root.clone(), |p, c| p / *c);
        let t = at.var(name, dims, init);
        self.add(at.path(name), t)
    }

    /// One flat float32 tensor holding every variable, with gradients when `trainable`.
    pub fn into_params(self, trainable: bool) -> Params {
        let mut entries = Vec::with_capacity(self.vars.len());
        let mut offset = 0;
        for (name, t) in &self.vars {
            let numel = t.numel() as i64;
            entries.push(Entry { name: name.clone(), shape: t.size(), offset, numel });
            offset += numel;
        }
        let parts: Vec<Tensor> = self.vars.iter().map(|(_, t)| t.detach().reshape([-1])).collect();
        let flat = tch::no_grad(|| Tensor::cat(&parts, 0)).set_requires_grad(trainable);
        Params { flat, entries }
    }
}

#[derive(Debug, Clone)]
struct Entry {
    name: String,
    shape: Vec<i64>,
    offset: i64,
    numel: i64,
}

/// A network's parameters: one flat float32 tensor and where each named variable is in it.
#[derive(Debug)]
pub struct Params {
    flat: Tensor,
    entries: Vec<Entry>,
}

/// The parameters as one forward pass uses them, in its precision, and as float32 views of
/// the same parameters (for the critic's output layer, which is float32 in every precision).
pub struct Weights {
    views: Vec<Tensor>,
    float: Vec<Tensor>,
    kind: Kind,
}

impl Weights {
    pub(crate) fn get(&self, i: usize) -> &Tensor {
        &self.views[i]
    }

    /// The float32 parameter itself (the same tensor as [`Weights::get`] in float32 passes).
    fn get_float(&self, i: usize) -> &Tensor {
        &self.float[i]
    }

    /// An input layer, x W^T (+ b), on float32 inputs `x` that are not rounded to this pass's
    /// precision (see the module doc); the result is in this pass's precision.
    fn input_linear(&self, x: &Tensor, weight: usize, bias: Option<usize>) -> Tensor {
        let (weight, bias) = (self.get(weight), bias.map(|b| self.get(b)));
        if x.kind() == self.kind {
            return x.linear(weight, bias);
        }
        let hi = x.to_kind(self.kind);
        let lo = (x - hi.to_kind(x.kind())).to_kind(self.kind);
        Tensor::cat(&[hi, lo], 1).linear(&Tensor::cat(&[weight, weight], 1), bias)
    }

    /// `x` in this pass's precision.
    fn input(&self, x: &Tensor) -> Tensor {
        if x.kind() == self.kind { x.shallow_clone() } else { x.to_kind(self.kind) }
    }
}

impl Params {
    /// Views in `kind` that stay in the autograd graph: a loss computed from them puts its
    /// gradient (float32, through the cast) in the flat tensor's `grad`.
    pub fn weights(&self, kind: Kind) -> Weights {
        self.split(&self.flat, kind)
    }

    /// Views in `kind` that no gradient reaches (acting, targets, the critic under the actor).
    pub fn weights_detached(&self, kind: Kind) -> Weights {
        tch::no_grad(|| self.split(&self.flat.detach(), kind))
    }

    fn split(&self, flat: &Tensor, kind: Kind) -> Weights {
        let sizes: Vec<i64> = self.entries.iter().map(|e| e.numel).collect();
        let views_of = |t: &Tensor| -> Vec<Tensor> {
            t.split_with_sizes(sizes.as_slice(), 0)
                .into_iter()
                .zip(&self.entries)
                .map(|(p, e)| p.view(e.shape.as_slice()))
                .collect()
        };
        let float = views_of(flat);
        let views = if kind == flat.kind() {
            float.iter().map(Tensor::shallow_clone).collect()
        } else {
            views_of(&flat.to_kind(kind))
        };
        Weights { views, float, kind }
    }

    /// The flat float32 tensor (a leaf when trainable).
    pub fn flat(&self) -> &Tensor {
        &self.flat
    }

    pub fn shallow_clone(&self) -> Self {
        Self { flat: self.flat.shallow_clone(), entries: self.entries.clone() }
    }

    /// Numbers held.
    pub fn numel(&self) -> i64 {
        self.entries.iter().map(|e| e.numel).sum()
    }

    /// Each variable of `flat` (this layout: the parameters themselves, or an optimiser's
    /// moments), named and shaped, sharing its storage.
    pub fn named_in(&self, flat: &Tensor) -> Vec<(String, Tensor)> {
        let flat = flat.detach();
        self.entries
            .iter()
            .map(|e| (e.name.clone(), flat.narrow(0, e.offset, e.numel).view(e.shape.as_slice())))
            .collect()
    }

    /// The parameters, named as a `tch::nn::VarStore` names them (what checkpoints store).
    pub fn named(&self) -> Vec<(String, Tensor)> {
        self.named_in(&self.flat)
    }

    /// Copies every variable of `flat`'s layout from `saved[prefix + name]`; the error names
    /// the first variable missing or of another shape.
    pub fn load_into(
        &self,
        flat: &Tensor,
        prefix: &str,
        saved: &std::collections::HashMap<String, Tensor>,
    ) -> std::result::Result<(), String> {
        for (name, mut view) in self.named_in(flat) {
            let key = format!("{prefix}{name}");
            let src = saved.get(&key).ok_or_else(|| format!("no {key}"))?;
            if src.size() != view.size() {
                return Err(format!(
                    "{key} has shape {:?}, expected {:?}",
                    src.size(),
                    view.size()
                ));
            }
            tch::no_grad(|| view.copy_(src));
        }
        Ok(())
    }

    /// [`Params::load_into`] for the parameters themselves.
    pub fn load(
        &self,
        prefix: &str,
        saved: &std::collections::HashMap<String, Tensor>,
    ) -> std::result::Result<(), String> {
        self.load_into(&self.flat, prefix, saved)
    }

    /// A copy with its own storage and no gradients.
    pub fn detached_copy(&self) -> Self {
        Self { flat: tch::no_grad(|| self.flat.detach().copy()), entries: self.entries.clone() }
    }

    /// Copies `other`'s values (same layout).
    pub fn copy_from(&mut self, other: &Params) {
        tch::no_grad(|| self.flat.copy_(&other.flat));
    }
}

/// A ReLU multilayer perceptron (no activation after the last layer).
#[derive(Debug, Clone)]
pub struct Mlp {
    layers: Vec<Layer>,
    /// Whether the first layer reads the network's input (then it runs in float32).
    reads_input: bool,
}

/// The layer settings of [`crate::learn::learner::Init`]: orthogonal weights and zero biases,
/// or libtorch's default.
fn layer_init(orthogonal: bool) -> nn::LinearConfig {
    if orthogonal {
        nn::LinearConfig {
            ws_init: nn::Init::Orthogonal { gain: 1.0 },
            bs_init: Some(nn::Init::Const(0.0)),
            bias: true,
        }
    } else {
        nn::LinearConfig::default()
    }
}

impl Mlp {
    fn new(
        reg: &mut Registry<'_>,
        path: &[&str],
        input: i64,
        hidden: &[i64],
        output: i64,
        reads_input: bool,
        orthogonal: bool,
    ) -> Self {
        let mut sizes = vec![input];
        sizes.extend_from_slice(hidden);
        sizes.push(output);
        let layers = sizes
            .windows(2)
            .enumerate()
            .map(|(i, w)| {
                let name = format!("l{i}");
                let mut at: Vec<&str> = path.to_vec();
                at.push(&name);
                reg.linear(&at, w[0], w[1], layer_init(orthogonal))
            })
            .collect();
        Self { layers, reads_input }
    }

    /// The output in float32, whatever the precision of `w`.
    fn forward(&self, w: &Weights, x: &Tensor) -> Tensor {
        let last = self.layers.len().saturating_sub(1);
        let start = if self.reads_input { x.shallow_clone() } else { w.input(x) };
        let out = self.layers.iter().enumerate().fold(start, |h, (i, layer)| {
            let weight = w.get(layer.weight);
            if i == 0 && self.reads_input {
                let mut h = w.input_linear(&h, layer.weight, Some(layer.bias));
                return if i < last { h.relu_() } else { h };
            }
            if i == last && weight.size()[0] == 1 {
                // One output (Q): in float32 whatever the pass's precision, with the float32
                // weights. A bfloat16 Q keeps 8 significant bits (steps of 2 at |Q| = 500),
                // coarser than the rewards it is the discounted sum of; the layer is one
                // matrix-vector product, a small share of the update.
                let (weight, bias) = (w.get_float(layer.weight), w.get_float(layer.bias));
                return h.to_kind(Kind::Float).mv(&weight.squeeze_dim(0)).unsqueeze(-1) + bias;
            }
            let mut h = h.linear(weight, Some(w.get(layer.bias)));
            // In place: the layer's backward keeps its input, not its output.
            if i < last { h.relu_() } else { h }
        });
        out.to_kind(Kind::Float)
    }
}

/// The policy: mean and log standard deviation of a Gaussian, squashed by tanh into [-1, 1].
#[derive(Debug, Clone)]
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
    /// mu(s), the Gaussian's mean before tanh, [B, act] (tanh(mu) is the served action).
    pub mean: Tensor,
    /// The Gaussian's log standard deviation, [B, act].
    pub log_std: Tensor,
}

impl Actor {
    pub fn new(
        reg: &mut Registry<'_>,
        obs: i64,
        act: i64,
        hidden: &[i64],
        log_std_bounds: [f64; 2],
        orthogonal: bool,
    ) -> Self {
        Self {
            net: Mlp::new(reg, &[], obs, hidden, 2 * act, true, orthogonal),
            log_std_min: log_std_bounds[0],
            log_std_max: log_std_bounds[1],
        }
    }

    /// Mean and log std (float32); the log std squashed smoothly into [min, max] (paper: [-5, 2]).
    fn gaussian(&self, w: &Weights, obs: &Tensor) -> (Tensor, Tensor) {
        let out = self.net.forward(w, obs).chunk(2, -1);
        let (mean, raw) = (&out[0], &out[1]);
        let log_std = raw.tanh() * (0.5 * (self.log_std_max - self.log_std_min))
            + 0.5 * (self.log_std_max + self.log_std_min);
        (mean.shallow_clone(), log_std)
    }

    /// a = tanh(mu + sigma eps) for given standard normal noise eps [B, act] (drawn by the
    /// caller from its own seeded stream, so runs replay exactly), reparameterised so
    /// gradients reach the actor.
    pub fn sample(&self, w: &Weights, obs: &Tensor, eps: &Tensor) -> Sample {
        let (mean, log_std) = self.gaussian(w, obs);
        let u = &mean + log_std.exp() * eps;
        let log_prob_u =
            (eps.square() * -0.5 - &log_std - HALF_LOG_2PI).sum_dim_intlist(-1, true, Kind::Float);
        Sample {
            action: u.tanh(),
            log_prob: log_prob_u - tanh_log_det(&u),
            pre_tanh: u,
            mean,
            log_std,
        }
    }

    /// The deterministic action tanh(mu), for evaluation and serving.
    pub fn mean_action(&self, w: &Weights, obs: &Tensor) -> Tensor {
        self.gaussian(w, obs).0.tanh()
    }
}

/// Standard normal noise [rows, cols] from `rng`, on `device`.
pub fn standard_normal(
    rng: &mut rand_chacha::ChaCha8Rng,
    rows: i64,
    cols: i64,
    device: tch::Device,
) -> Tensor {
    use rand_distr::Distribution;
    let values: Vec<f32> =
        (0..rows * cols).map(|_| rand_distr::StandardNormal.sample(rng)).collect();
    Tensor::from_slice(&values).reshape([rows, cols]).to_device(device)
}

/// log |d tanh(u) / du| summed over action dimensions, in the numerically stable form
/// 2 (log 2 - u - softplus(-2u)); [B, 1].
pub fn tanh_log_det(u: &Tensor) -> Tensor {
    ((-u - (u * -2.0).softplus() + std::f64::consts::LN_2) * 2.0).sum_dim_intlist(
        -1,
        true,
        Kind::Float,
    )
}

/// One Q network. Its first layer is split into the state and the action columns, so that
/// Q at several actions of the same states projects the states once, and the gradient to
/// the actions (the actor's update) skips the state columns.
#[derive(Debug)]
struct QNet {
    state_in: Layer,
    action_in: usize,
    rest: Mlp,
}

impl QNet {
    fn new(
        reg: &mut Registry<'_>,
        name: &str,
        obs: i64,
        act: i64,
        hidden: &[i64],
        orthogonal: bool,
    ) -> Self {
        let first = hidden[0];
        // The split layer's initialisation is that of one nn::Linear over obs + act inputs.
        let (state_in, action_in) = if orthogonal {
            let device = reg.root.device();
            let w = nn::init(nn::Init::Orthogonal { gain: 1.0 }, &[first, obs + act], device);
            let weight = reg.tensor(&[name, "l0"], "weight", w.narrow(1, 0, obs).copy());
            let bias =
                reg.tensor(&[name, "l0"], "bias", Tensor::zeros([first], (Kind::Float, device)));
            (Layer { weight, bias }, reg.tensor(&[name], "l0_action", w.narrow(1, obs, act).copy()))
        } else {
            let bound = 1.0 / ((obs + act) as f64).sqrt();
            let init = nn::Init::Uniform { lo: -bound, up: bound };
            let state_in = reg.linear(
                &[name, "l0"],
                obs,
                first,
                nn::LinearConfig { ws_init: init, bs_init: Some(init), bias: true },
            );
            (state_in, reg.var(&[name], "l0_action", &[first, act], init))
        };
        Self {
            state_in,
            action_in,
            rest: Mlp::new(reg, &[name, "rest"], first, &hidden[1..], 1, false, orthogonal),
        }
    }

    /// Q for each action set, all at the same states: [B, 1] each, float32. The action sets
    /// go through the layers after the first as one batch (fewer, larger matmuls).
    fn at(&self, w: &Weights, obs: &Tensor, actions: &[&Tensor]) -> Vec<Tensor> {
        let state = w.input_linear(obs, self.state_in.weight, Some(self.state_in.bias));
        let (n, rows, width) = (actions.len() as i64, state.size()[0], state.size()[1]);
        let all =
            if actions.len() == 1 { actions[0].shallow_clone() } else { Tensor::cat(actions, 0) };
        // [n, B, H] + [B, H]: each action set's projection added to the same state projection.
        let mut hidden = w.input_linear(&all, self.action_in, None).view([n, rows, width]) + &state;
        let q = self.rest.forward(w, &hidden.relu_().view([n * rows, width]));
        q.chunk(n, 0)
    }
}

/// Q(s, a): one network, or two whose minimum is used (twin, as an option), optionally
/// bounded.
#[derive(Debug)]
pub struct Critic {
    nets: Vec<QNet>,
    /// With a bound B, Q = B tanh(q / B) for each network's raw output q: the identity for
    /// |q| much below B, never past +-B.
    bound: Option<f64>,
}

impl Critic {
    pub fn new(
        reg: &mut Registry<'_>,
        obs: i64,
        act: i64,
        hidden: &[i64],
        twin: bool,
        orthogonal: bool,
    ) -> Self {
        let count = if twin { 2 } else { 1 };
        Self {
            nets: (0..count)
                .map(|i| QNet::new(reg, &format!("q{}", i + 1), obs, act, hidden, orthogonal))
                .collect(),
            bound: None,
        }
    }

    /// The same critic with Q = bound tanh(q / bound).
    pub fn bounded(self, bound: Option<f64>) -> Self {
        Self { bound, ..self }
    }

    /// Per Q network, Q at each of `actions` (all taken at `obs`).
    pub fn each_at(&self, w: &Weights, obs: &Tensor, actions: &[&Tensor]) -> Vec<Vec<Tensor>> {
        let squash = |q: Tensor| match self.bound {
            Some(b) => (q / b).tanh() * b,
            None => q,
        };
        self.nets
            .iter()
            .map(|net| net.at(w, obs, actions).into_iter().map(squash).collect())
            .collect()
    }

    /// Q at each of `actions`: the minimum over the networks.
    pub fn min_at(&self, w: &Weights, obs: &Tensor, actions: &[&Tensor]) -> Vec<Tensor> {
        let mut per_net = self.each_at(w, obs, actions).into_iter();
        let first = per_net.next().expect("one or two Q networks");
        per_net
            .fold(first, |low, other| low.iter().zip(&other).map(|(a, b)| a.minimum(b)).collect())
    }

    /// Q(s, a): the minimum over the networks.
    pub fn q(&self, w: &Weights, obs: &Tensor, act: &Tensor) -> Tensor {
        self.min_at(w, obs, &[act]).remove(0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_tanh_correction_matches_log_of_one_minus_tanh_squared() {
        let u = Tensor::from_slice(&[-3.0f32, -0.5, 0.0, 0.7, 2.5]).reshape([1, 5]);
        let direct =
            (u.ones_like() - u.tanh().square()).log().sum(tch::Kind::Float).double_value(&[]);
        let stable = tanh_log_det(&u).double_value(&[0, 0]);
        assert!((direct - stable).abs() < 1e-4, "{direct} vs {stable}");
        // At u = 0 the correction is log 1 = 0 per dimension.
        assert!(
            tanh_log_det(&Tensor::zeros([1, 3], (tch::Kind::Float, tch::Device::Cpu)))
                .double_value(&[0, 0])
                .abs()
                < 1e-6
        );
    }

    #[test]
    fn the_log_prob_is_the_gaussian_density_minus_the_tanh_correction() {
        tch::manual_seed(0);
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let mut reg = Registry::new(&vs);
        let actor = Actor::new(&mut reg, 4, 2, &[8], [-5.0, 2.0], false);
        let w = reg.into_params(true).weights(Kind::Float);
        let obs = Tensor::randn([3, 4], (tch::Kind::Float, tch::Device::Cpu));
        let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(0);
        let s = actor.sample(&w, &obs, &standard_normal(&mut rng, 3, 2, tch::Device::Cpu));
        let (mean, log_std) = actor.gaussian(&w, &obs);
        let u = &s.pre_tanh;
        let z = (u - &mean) / log_std.exp();
        let gaussian = (z.square() * -0.5 - &log_std - HALF_LOG_2PI).sum_dim_intlist(
            -1,
            true,
            tch::Kind::Float,
        );
        let expected = gaussian - tanh_log_det(u);
        assert!(s.action.allclose(&u.tanh(), 1e-6, 1e-6, false));
        let diff = (s.log_prob - expected).abs().max().double_value(&[]);
        assert!(diff < 1e-3, "{diff}");
        assert!(s.action.abs().max().double_value(&[]) <= 1.0);
        assert!(log_std.min().double_value(&[]) >= -5.0 && log_std.max().double_value(&[]) <= 2.0);
    }

    #[test]
    fn parameters_keep_the_var_store_names_and_share_the_flat_storage() {
        tch::manual_seed(5);
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let mut reg = Registry::new(&vs);
        let _critic = Critic::new(&mut reg, 4, 2, &[8, 8], false, false);
        let params = reg.into_params(true);
        let names: Vec<String> = params.named().into_iter().map(|(n, _)| n).collect();
        assert_eq!(
            names,
            [
                "q1.l0.weight",
                "q1.l0.bias",
                "q1.l0_action",
                "q1.rest.l0.weight",
                "q1.rest.l0.bias",
                "q1.rest.l1.weight",
                "q1.rest.l1.bias"
            ]
        );
        // The flat tensor holds what the var store initialised, variable after variable.
        let vars = vs.variables();
        let flat = params.flat();
        assert!(flat.narrow(0, 0, 32).view([8, 4]).equal(&vars["q1.l0.weight"]));
        assert_eq!(params.numel(), 8 * 4 + 8 + 8 * 2 + 8 * 8 + 8 + 8 + 1);
        // Named views alias the flat tensor: writing through one shows in the other.
        let (_, mut bias) = params.named().remove(1);
        let _ = tch::no_grad(|| bias.fill_(0.25));
        assert_eq!(flat.double_value(&[32]), 0.25);
    }

    #[test]
    fn orthogonal_initialisation_gives_orthonormal_rows_and_zero_biases() {
        tch::manual_seed(8);
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let mut reg = Registry::new(&vs);
        let _critic = Critic::new(&mut reg, 6, 3, &[16, 16], false, true);
        let named: std::collections::HashMap<String, Tensor> =
            reg.into_params(false).named().into_iter().collect();
        let eye = |n: i64| Tensor::eye(n, (Kind::Float, tch::Device::Cpu));
        // The split first layer is one orthogonal 16 x 9 matrix: its columns are orthonormal.
        let first = Tensor::cat(&[&named["q1.l0.weight"], &named["q1.l0_action"]], 1);
        assert!(first.tr().matmul(&first).allclose(&eye(9), 1e-5, 1e-5, false));
        let hidden = &named["q1.rest.l0.weight"];
        assert!(hidden.matmul(&hidden.tr()).allclose(&eye(16), 1e-5, 1e-5, false));
        // The 1 x 16 output layer: a unit row.
        assert!((named["q1.rest.l1.weight"].norm().double_value(&[]) - 1.0).abs() < 1e-5);
        for bias in ["q1.l0.bias", "q1.rest.l0.bias", "q1.rest.l1.bias"] {
            assert_eq!(named[bias].abs().sum(Kind::Float).double_value(&[]), 0.0, "{bias}");
        }
    }

    #[test]
    fn bfloat16_input_layers_see_millimetres_at_a_metre() {
        tch::manual_seed(7);
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let mut reg = Registry::new(&vs);
        let layer = reg.linear(&["l0"], 3, 256, Default::default());
        let params = reg.into_params(false);
        // A position near the cube's height and one 1 mm above it: the same number in bfloat16.
        let x = Tensor::from_slice(&[0.828f32, -0.1, 1.01, 0.829, -0.1, 1.01]).reshape([2, 3]);
        let rounded = x.to_kind(Kind::BFloat16);
        assert!(
            rounded.get(0).equal(&rounded.get(1)),
            "the test's inputs must collide when rounded"
        );
        let out = |kind: Kind| {
            params
                .weights_detached(kind)
                .input_linear(&x, layer.weight, Some(layer.bias))
                .to_kind(Kind::Float)
        };
        let (exact, bf16) = (out(Kind::Float), out(Kind::BFloat16));
        let moved = |o: &Tensor| o.get(1).ne_tensor(&o.get(0)).sum(Kind::Int64).int64_value(&[]);
        // Many of the 256 units change with the millimetre, as they do in float32.
        assert!(moved(&bf16) > 32, "{} of 256 units moved", moved(&bf16));
        let rel = (&bf16 - &exact).norm().double_value(&[]) / exact.norm().double_value(&[]);
        assert!(rel < 0.005, "{rel}");
    }

    #[test]
    fn gradients_through_bfloat16_weights_reach_the_float32_parameters() {
        tch::manual_seed(6);
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let mut reg = Registry::new(&vs);
        let critic = Critic::new(&mut reg, 6, 3, &[32, 32], false, false);
        let params = reg.into_params(true);
        let obs = Tensor::randn([16, 6], (Kind::Float, tch::Device::Cpu));
        let act = Tensor::rand([16, 3], (Kind::Float, tch::Device::Cpu)) * 2.0 - 1.0;
        let grad_in = |kind: Kind| {
            let q = critic.q(&params.weights(kind), &obs, &act);
            assert_eq!(q.kind(), Kind::Float);
            let mut g = params.flat().grad();
            if g.defined() {
                let _ = g.zero_();
            }
            q.square().mean(Kind::Float).backward();
            (q.detach(), params.flat().grad().copy())
        };
        let (q32, g32) = grad_in(Kind::Float);
        let (q16, g16) = grad_in(Kind::BFloat16);
        assert_eq!(g16.kind(), Kind::Float);
        // bfloat16 keeps 8 significant bits: relative errors of about 1%.
        let rel = |a: &Tensor, b: &Tensor| {
            (a - b).norm().double_value(&[]) / b.norm().double_value(&[]).max(1e-12)
        };
        assert!(rel(&q16, &q32) < 0.02, "{}", rel(&q16, &q32));
        assert!(rel(&g16, &g32) < 0.05, "{}", rel(&g16, &g32));
    }
}
