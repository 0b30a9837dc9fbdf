//! Adam, written out so its state can be checkpointed: tch's optimiser hides
//! its moment buffers, and a resume without them is not a resume. The update
//! is PyTorch's `torch.optim.Adam` (no weight decay, no amsgrad), which a test
//! checks against libtorch's own.

use std::collections::BTreeMap;
use std::sync::Arc;

use expo_dist::ProcessGroup;
use tch::{nn::VarStore, Tensor};

use crate::AgentError;

pub struct Adam {
    pub lr: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
    step: u64,
    /// Trainable variables by name (sorted: a fixed update order).
    params: Vec<(String, Tensor)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    /// Data-parallel learning: every step first replaces the gradients by
    /// their mean over the group's ranks.
    sync: Option<Arc<ProcessGroup>>,
}

impl Adam {
    /// An optimiser over every trainable variable of `vs`.
    pub fn new(vs: &VarStore, lr: f64) -> Self {
        let trainable: Vec<Tensor> = vs.trainable_variables();
        let mut params: Vec<(String, Tensor)> = vs
            .variables()
            .into_iter()
            .filter(|(_, t)| trainable.iter().any(|p| p.data_ptr() == t.data_ptr()))
            .collect();
        params.sort_by(|a, b| a.0.cmp(&b.0));
        let m = params.iter().map(|(_, p)| p.zeros_like()).collect();
        let v = params.iter().map(|(_, p)| p.zeros_like()).collect();
        Self {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            step: 0,
            params,
            m,
            v,
            sync: None,
        }
    }

    /// Makes every later step average the gradients over `group`'s ranks
    /// first (data-parallel learning), or not (`None`).
    pub fn set_sync(&mut self, group: Option<Arc<ProcessGroup>>) {
        self.sync = group;
    }

    pub fn steps(&self) -> u64 {
        self.step
    }

    /// Zeroes gradients, back-propagates `loss`, applies one update.
    pub fn backward_step(&mut self, loss: &Tensor) -> Result<(), AgentError> {
        self.zero_grad();
        loss.backward();
        self.step()
    }

    /// Zeroes the variables' gradients (before a back-propagation that
    /// [`Self::step`] then applies).
    pub fn zero_grad(&mut self) {
        for (_, p) in &self.params {
            let mut g = p.grad();
            if g.defined() {
                let _ = g.zero_();
            }
        }
    }

    /// One update from the gradients the variables hold (averaged over the
    /// ranks first where [`Self::set_sync`] gave a group).
    pub fn step(&mut self) -> Result<(), AgentError> {
        if let Some(group) = &self.sync {
            let grads: Vec<Tensor> = self
                .params
                .iter()
                .map(|(_, p)| p.grad())
                .filter(|g| g.defined())
                .collect();
            group.all_reduce_mean(&grads)?;
        }
        self.step += 1;
        let t = self.step as i32;
        let bc1 = 1.0 - self.beta1.powi(t);
        let bc2 = 1.0 - self.beta2.powi(t);
        // p -= lr/bc1 * m / (sqrt(v)/sqrt(bc2) + eps), in seven passes over
        // each tensor: m and v move by `lerp_` (b m + (1-b) g is a lerp of
        // m towards g), and the step is one `addcdiv_` by a denominator that
        // carries the step size and sign: d = -(bc1/lr) (sqrt(v)/sqrt(bc2) + eps).
        let scale = -bc1 / self.lr;
        tch::no_grad(|| {
            for (k, (_, p)) in self.params.iter().enumerate() {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                let _ = self.m[k].lerp_(&g, 1.0 - self.beta1);
                let _ = self.v[k].lerp_(&g.square(), 1.0 - self.beta2);
                let mut d = self.v[k].sqrt();
                let _ = d
                    .g_mul_scalar_(scale / bc2.sqrt())
                    .g_add_scalar_(scale * self.eps);
                let mut p = p.shallow_clone();
                let _ = p.addcdiv_(&self.m[k], &d);
            }
        });
        Ok(())
    }

    /// Moment buffers by name (`m.<var>`, `v.<var>`) plus the step count.
    pub fn state(&self) -> (BTreeMap<String, Tensor>, u64) {
        let mut out = BTreeMap::new();
        for (k, (name, _)) in self.params.iter().enumerate() {
            out.insert(format!("m.{name}"), self.m[k].shallow_clone());
            out.insert(format!("v.{name}"), self.v[k].shallow_clone());
        }
        (out, self.step)
    }

    /// Restores what [`Self::state`] returned; every buffer must be present
    /// with its variable's shape.
    pub fn load_state(
        &mut self,
        tensors: &BTreeMap<String, Tensor>,
        step: u64,
    ) -> Result<(), AgentError> {
        for (k, (name, p)) in self.params.iter().enumerate() {
            for (prefix, buf) in [("m", &mut self.m[k]), ("v", &mut self.v[k])] {
                let key = format!("{prefix}.{name}");
                let t = tensors.get(&key).ok_or_else(|| {
                    AgentError::Checkpoint(format!("optimiser state lacks {key}"))
                })?;
                if t.size() != p.size() {
                    return Err(AgentError::Checkpoint(format!(
                        "optimiser state {key} has shape {:?}, expected {:?}",
                        t.size(),
                        p.size()
                    )));
                }
                tch::no_grad(|| buf.copy_(t));
            }
        }
        self.step = step;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use tch::nn::{self, OptimizerConfig};
    use tch::{Device, Kind};

    use super::*;

    #[test]
    fn first_step_moves_each_weight_by_lr_against_the_gradient_sign() {
        // With bias correction, Adam's first step is lr * g / (|g| + eps).
        let vs = VarStore::new(Device::Cpu);
        let p = vs.root().var("p", &[2], nn::Init::Const(1.0));
        let mut adam = Adam::new(&vs, 0.1);
        let w = Tensor::from_slice(&[1.0f32, -3.0]);
        adam.backward_step(&(&p * &w).sum(Kind::Float)).unwrap();
        let got: Vec<f32> = Vec::try_from(&p.detach()).unwrap();
        assert!((got[0] - 0.9).abs() < 1e-6, "{got:?}");
        assert!((got[1] - 1.1).abs() < 1e-6, "{got:?}");
        assert_eq!(adam.steps(), 1);
    }

    #[test]
    fn matches_libtorch_adam_over_several_steps() {
        // Fixed numbers, not torch's global generator: other tests draw
        // from it on other threads.
        let fixed = |n: i64, shape: &[i64], phase: f64| {
            (Tensor::arange(n, (Kind::Float, Device::Cpu)) * 0.37 + phase)
                .sin()
                .view(shape)
        };
        let run = |ours: bool| -> Vec<f32> {
            let vs = VarStore::new(Device::Cpu);
            let mut lin = nn::linear(vs.root() / "l", 4, 2, Default::default());
            tch::no_grad(|| {
                lin.ws.copy_(&fixed(8, &[2, 4], 0.1));
                if let Some(bs) = lin.bs.as_mut() {
                    bs.copy_(&fixed(2, &[2], 0.7));
                }
            });
            let x = fixed(32, &[8, 4], 0.3);
            let y = fixed(16, &[8, 2], 1.1);
            let loss = |l: &nn::Linear| (x.apply(l) - &y).square().mean(Kind::Float);
            if ours {
                let mut opt = Adam::new(&vs, 1e-2);
                for _ in 0..5 {
                    opt.backward_step(&loss(&lin)).unwrap();
                }
            } else {
                let mut opt = nn::Adam::default().build(&vs, 1e-2).unwrap();
                for _ in 0..5 {
                    opt.backward_step(&loss(&lin));
                }
            }
            Vec::try_from(&lin.ws.flatten(0, -1)).unwrap()
        };
        let (a, b) = (run(true), run(false));
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 1e-6, "{a:?} vs {b:?}");
        }
    }

    #[test]
    fn state_round_trips_and_rejects_a_wrong_shape() {
        let vs = VarStore::new(Device::Cpu);
        let p = vs.root().var("p", &[3], nn::Init::Const(1.0));
        let mut adam = Adam::new(&vs, 0.1);
        adam.backward_step(&p.square().sum(Kind::Float)).unwrap();
        let (state, step) = adam.state();
        let copy: BTreeMap<String, Tensor> =
            state.iter().map(|(k, t)| (k.clone(), t.copy())).collect();
        let mut fresh = Adam::new(&vs, 0.1);
        fresh.load_state(&copy, step).unwrap();
        let (back, s2) = fresh.state();
        assert_eq!(s2, 1);
        for (k, t) in &back {
            assert!(t.equal(&copy[k]), "{k} differs");
        }
        let mut bad: BTreeMap<String, Tensor> =
            copy.iter().map(|(k, t)| (k.clone(), t.copy())).collect();
        bad.insert("m.p".into(), Tensor::zeros([4], (Kind::Float, Device::Cpu)));
        let err = fresh.load_state(&bad, 1).unwrap_err();
        assert!(err.to_string().contains("m.p"), "{err}");
    }
}
