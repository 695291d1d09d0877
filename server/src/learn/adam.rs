//! Adam (Kingma & Ba 2015) in the form PyTorch computes it, with its moments held as
//! tensors we own, so that a run's optimiser state is saved and resumed exactly (libtorch's
//! own optimisers do not expose theirs through tch).
use tch::Tensor;

/// Adam over a fixed list of parameters.
pub struct Adam {
    params: Vec<(String, Tensor)>,
    /// First and second moment estimates, one pair per parameter.
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    /// Steps taken.
    pub step: i64,
    pub lr: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
}

impl Adam {
    /// PyTorch's defaults: betas (0.9, 0.999), eps 1e-8, no weight decay. Parameters are
    /// taken in name order so that saved states line up.
    pub fn new(vs: &tch::nn::VarStore, lr: f64) -> Self {
        let mut params: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
        params.sort_by(|a, b| a.0.cmp(&b.0));
        let zeros = |p: &Tensor| tch::no_grad(|| p.zeros_like());
        let m = params.iter().map(|(_, p)| zeros(p)).collect();
        let v = params.iter().map(|(_, p)| zeros(p)).collect();
        Self { params, m, v, step: 0, lr, beta1: 0.9, beta2: 0.999, eps: 1e-8 }
    }

    /// Clears the gradients, back-propagates `loss`, and takes one step.
    pub fn backward_step(&mut self, loss: &Tensor) {
        for (_, p) in &mut self.params {
            let mut g = p.grad();
            if g.defined() {
                let _ = g.zero_();
            }
        }
        loss.backward();
        self.step += 1;
        let bias1 = 1.0 - self.beta1.powi(self.step as i32);
        let bias2_sqrt = (1.0 - self.beta2.powi(self.step as i32)).sqrt();
        let step_size = self.lr / bias1;
        tch::no_grad(|| {
            for ((_, p), (m, v)) in self.params.iter_mut().zip(self.m.iter_mut().zip(self.v.iter_mut())) {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                // m <- b1 m + (1 - b1) g;  v <- b2 v + (1 - b2) g^2
                let _ = m.lerp_(&g, 1.0 - self.beta1);
                let _ = v.g_mul_scalar_(self.beta2);
                let _ = v.addcmul_(&(&g * (1.0 - self.beta2)), &g);
                // p <- p - lr / (1 - b1^t) * m / (sqrt(v) / sqrt(1 - b2^t) + eps)
                let denom = (v.sqrt() / bias2_sqrt) + self.eps;
                let _ = p.addcdiv_(&(m.shallow_clone() * -step_size), &denom);
            }
        });
    }

    /// The moments and the step count, named for a safetensors file.
    pub fn state(&self, prefix: &str) -> Vec<(String, Tensor)> {
        let mut out = vec![(format!("{prefix}.step"), Tensor::from_slice(&[self.step]))];
        for ((name, _), (m, v)) in self.params.iter().zip(self.m.iter().zip(&self.v)) {
            out.push((format!("{prefix}.m.{name}"), m.shallow_clone()));
            out.push((format!("{prefix}.v.{name}"), v.shallow_clone()));
        }
        out
    }

    /// Restores what [`Adam::state`] saved; false when an entry is missing.
    pub fn restore(&mut self, prefix: &str, saved: &std::collections::HashMap<String, Tensor>) -> bool {
        let Some(step) = saved.get(&format!("{prefix}.step")) else { return false };
        self.step = step.int64_value(&[0]);
        for ((name, _), (m, v)) in self.params.iter().zip(self.m.iter_mut().zip(self.v.iter_mut())) {
            match (saved.get(&format!("{prefix}.m.{name}")), saved.get(&format!("{prefix}.v.{name}"))) {
                (Some(sm), Some(sv)) => tch::no_grad(|| {
                    m.copy_(sm);
                    v.copy_(sv);
                }),
                _ => return false,
            }
        }
        true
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
        let (vs_a, lin_a) = make();
        let (mut vs_b, lin_b) = make();
        vs_b.copy(&vs_a).unwrap();
        let mut ours = Adam::new(&vs_a, 1e-2);
        let mut theirs = nn::Adam::default().build(&vs_b, 1e-2).unwrap();
        for i in 0..25 {
            let x = Tensor::randn([8, 5], (tch::Kind::Float, tch::Device::Cpu)) * (1.0 + i as f64 / 10.0);
            let loss = |lin: &nn::Linear| tch::nn::Module::forward(lin, &x).square().mean(tch::Kind::Float);
            ours.backward_step(&loss(&lin_a));
            theirs.backward_step(&loss(&lin_b));
        }
        for (name, a) in vs_a.variables() {
            let b = &vs_b.variables()[&name];
            let diff = (&a - b).abs().max().double_value(&[]);
            assert!(diff < 1e-6, "{name}: {diff}");
        }
    }
}
