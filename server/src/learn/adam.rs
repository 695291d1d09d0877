//! Adam (Kingma & Ba 2015) in the form PyTorch computes it, with its moments held as
//! tensors we own, so that a run's optimiser state is saved and resumed exactly (libtorch's
//! own optimisers do not expose theirs through tch). It steps a network's flat parameter
//! tensor ([`Params`]) in one go: a handful of libtorch calls per step, whatever the layers.
use tch::Tensor;

use super::nets::Params;

/// Adam over one network's parameters.
pub struct Adam {
    params: Params,
    /// First and second moment estimates, laid out as the parameters.
    m: Tensor,
    v: Tensor,
    /// Steps taken.
    pub step: i64,
    pub lr: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
}

impl Adam {
    /// PyTorch's defaults: betas (0.9, 0.999), eps 1e-8, no weight decay.
    pub fn new(params: &Params, lr: f64) -> Self {
        let zeros = || tch::no_grad(|| params.flat().zeros_like());
        Self {
            params: params.shallow_clone(),
            m: zeros(),
            v: zeros(),
            step: 0,
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }

    /// Clears the gradient, back-propagates `loss`, and takes one step.
    /// Returns the gradient's L2 norm; a gradient that is not finite (NaN or infinite
    /// somewhere) is not applied, so the parameters keep their last finite values.
    pub fn backward_step(&mut self, loss: &Tensor) -> f64 {
        let mut g = self.params.flat().grad();
        if g.defined() {
            let _ = g.zero_();
        }
        loss.backward();
        let g = self.params.flat().grad();
        if !g.defined() {
            return 0.0;
        }
        let norm = g.norm().double_value(&[]);
        if !norm.is_finite() {
            return norm;
        }
        self.step += 1;
        let bias1 = 1.0 - self.beta1.powi(self.step as i32);
        let bias2_sqrt = (1.0 - self.beta2.powi(self.step as i32)).sqrt();
        let step_size = self.lr / bias1;
        tch::no_grad(|| {
            // m <- b1 m + (1 - b1) g;  v <- b2 v + (1 - b2) g^2
            let _ = self.m.lerp_(&g, 1.0 - self.beta1);
            let _ = self.v.g_mul_scalar_(self.beta2);
            let _ = self.v.addcmul_(&(&g * (1.0 - self.beta2)), &g);
            // p <- p - lr / (1 - b1^t) * m / (sqrt(v) / sqrt(1 - b2^t) + eps)
            let mut denom = self.v.sqrt();
            let _ = denom.g_div_scalar_(bias2_sqrt).g_add_scalar_(self.eps);
            let mut p = self.params.flat().shallow_clone();
            let _ = p.addcdiv_(&(&self.m * -step_size), &denom);
        });
        norm
    }

    /// The moments and the step count, named for a safetensors file (one entry per
    /// parameter: `{prefix}.m.{name}`, `{prefix}.v.{name}`).
    pub fn state(&self, prefix: &str) -> Vec<(String, Tensor)> {
        let mut out = vec![(format!("{prefix}.step"), Tensor::from_slice(&[self.step]))];
        for ((name, m), (_, v)) in
            self.params.named_in(&self.m).into_iter().zip(self.params.named_in(&self.v))
        {
            out.push((format!("{prefix}.m.{name}"), m));
            out.push((format!("{prefix}.v.{name}"), v));
        }
        out
    }

    /// Restores what [`Adam::state`] saved; false when an entry is missing.
    pub fn restore(
        &mut self,
        prefix: &str,
        saved: &std::collections::HashMap<String, Tensor>,
    ) -> bool {
        let Some(step) = saved.get(&format!("{prefix}.step")) else { return false };
        self.step = step.int64_value(&[0]);
        self.params.load_into(&self.m, &format!("{prefix}.m."), saved).is_ok()
            && self.params.load_into(&self.v, &format!("{prefix}.v."), saved).is_ok()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::nn::{self, OptimizerConfig};

    #[test]
    fn steps_match_libtorchs_adam() {
        tch::manual_seed(4);
        let make = || {
            let vs = nn::VarStore::new(tch::Device::Cpu);
            let lin = nn::linear(vs.root() / "l", 5, 3, Default::default());
            (vs, lin)
        };
        let vs_a = nn::VarStore::new(tch::Device::Cpu);
        let mut reg = super::super::nets::Registry::new(&vs_a);
        let layer = reg.linear(&["l"], 5, 3, Default::default());
        let (mut vs_b, lin_b) = make();
        vs_b.copy(&vs_a).unwrap();
        let params = reg.into_params(true);
        let lin_a = |x: &Tensor| {
            let w = params.weights(tch::Kind::Float);
            x.linear(w.get(layer.weight), Some(w.get(layer.bias)))
        };
        let mut ours = Adam::new(&params, 1e-2);
        let mut theirs = nn::Adam::default().build(&vs_b, 1e-2).unwrap();
        for i in 0..25 {
            let x = Tensor::randn([8, 5], (tch::Kind::Float, tch::Device::Cpu))
                * (1.0 + i as f64 / 10.0);
            ours.backward_step(&lin_a(&x).square().mean(tch::Kind::Float));
            theirs.backward_step(
                &tch::nn::Module::forward(&lin_b, &x).square().mean(tch::Kind::Float),
            );
        }
        for (name, a) in params.named() {
            let b = &vs_b.variables()[&name];
            let diff = (&a - b).abs().max().double_value(&[]);
            assert!(diff < 1e-6, "{name}: {diff}");
        }
    }
}
