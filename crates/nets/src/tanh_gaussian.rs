//! The tanh-squashed diagonal Gaussian policy head (SAC's actor; EXPO-FT's
//! edit policy `pi_edit`).
//!
//! An [`Mlp`] (weights under `mlp.*`) maps input features to `2 * D` numbers,
//! split into `mean [B, D]` and a raw log-std; the log-std is **clamped** to
//! `[log_std_min, log_std_max]` (default `[-20, 2]`, as in rlpd/jaxrl). The
//! clamp passes no gradient outside its range; inside it is the identity.
//!
//! Sampling is reparameterised, `z = mean + exp(log_std) * eps` with
//! `eps ~ N(0, I)` from libtorch's generator, so gradients flow into mean and
//! log-std; the action is `tanh(z)`.

use std::borrow::Borrow;

use serde::{Deserialize, Serialize};
use tch::{nn, Tensor};

use crate::error::{NetsError, Result};
use crate::mlp::{Activation, Mlp, MlpConfig};
use crate::{check, mlp};

/// Hyperparameters of a [`TanhGaussian`] head.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TanhGaussianConfig {
    /// Hidden widths of the MLP.
    pub hidden: Vec<i64>,
    /// LayerNorm after each hidden Linear.
    pub layer_norm: bool,
    pub activation: Activation,
    /// Lower clamp of the log standard deviation.
    pub log_std_min: f64,
    /// Upper clamp of the log standard deviation.
    pub log_std_max: f64,
}

impl Default for TanhGaussianConfig {
    /// 3x256 with LayerNorm, ReLU; log-std clamped to `[-20, 2]`.
    fn default() -> Self {
        Self {
            hidden: vec![256, 256, 256],
            layer_norm: true,
            activation: Activation::Relu,
            log_std_min: -20.0,
            log_std_max: 2.0,
        }
    }
}

/// A squashed sample and its log-probability.
#[derive(Debug)]
pub struct TanhSample {
    /// `tanh(z)`, in `(-1, 1)`: `[B, D]`.
    pub action: Tensor,
    /// Log-density of `action` under the tanh-squashed Gaussian: `[B]`.
    pub log_prob: Tensor,
}

/// The Gaussian before squashing.
#[derive(Debug)]
pub struct GaussianParams {
    /// `[B, D]`
    pub mean: Tensor,
    /// `[B, D]`, already clamped.
    pub log_std: Tensor,
}

/// `ln(2π) / 2`.
const HALF_LN_2PI: f64 = 0.918_938_533_204_672_7;

/// Log-density of `tanh(z)` when `z ~ N(mean, exp(log_std)^2)` (diagonal),
/// summed over the last dimension: `[..., D] -> [...]`.
///
/// `sum_d [log N(z_d; mean_d, std_d) - log(1 - tanh(z_d)^2)]`, with the
/// change-of-variables term in its numerically stable form
/// `log(1 - tanh(z)^2) = 2 (ln 2 - z - softplus(-2 z))`. All three tensors
/// must have the same shape, with at least one dimension.
pub fn tanh_gaussian_log_prob(z: &Tensor, mean: &Tensor, log_std: &Tensor) -> Result<Tensor> {
    let size = z.size();
    let same = mean.size() == size && log_std.size() == size;
    if size.is_empty() || !same {
        return Err(NetsError::Shape {
            what: "tanh_gaussian_log_prob (mean, log_std)".into(),
            expected: format!("the shape of z, {size:?}, with at least one dimension"),
            got: if mean.size() != size {
                mean.size()
            } else {
                log_std.size()
            },
        });
    }
    check::kind_device("tanh_gaussian_log_prob mean", mean, z)?;
    check::kind_device("tanh_gaussian_log_prob log_std", log_std, z)?;
    let normalised = (z - mean) * (-log_std).exp();
    let gaussian = normalised.square() * -0.5 - log_std - HALF_LN_2PI;
    let log_det = (-z - (z * -2.0).softplus() + std::f64::consts::LN_2) * 2.0;
    Ok((gaussian - log_det).sum_dim_intlist(-1, false, None))
}

/// Tanh-Gaussian policy head: features `[B, F]` to actions `[B, D]` in `(-1, 1)`.
#[derive(Debug)]
pub struct TanhGaussian {
    mlp: Mlp,
    action_dim: i64,
    log_std_min: f64,
    log_std_max: f64,
}

impl TanhGaussian {
    pub fn new<'a, P: Borrow<nn::Path<'a>>>(
        path: P,
        in_dim: i64,
        action_dim: i64,
        config: &TanhGaussianConfig,
    ) -> Result<Self> {
        const C: &str = "TanhGaussian";
        check::at_least(C, "action_dim", action_dim, 1)?;
        let (lo, hi) = (config.log_std_min, config.log_std_max);
        if !(lo.is_finite() && hi.is_finite() && lo < hi) {
            return Err(NetsError::Config {
                component: C,
                field: "log_std_min",
                reason: format!("need finite log_std_min < log_std_max, got [{lo}, {hi}]"),
            });
        }
        let mlp_config = MlpConfig {
            hidden: config.hidden.clone(),
            layer_norm: config.layer_norm,
            activation: config.activation,
            final_activation: None,
        };
        let mlp =
            mlp::Mlp::from_config(path.borrow() / "mlp", in_dim, 2 * action_dim, &mlp_config)?;
        Ok(Self {
            mlp,
            action_dim,
            log_std_min: lo,
            log_std_max: hi,
        })
    }

    pub fn in_dim(&self) -> i64 {
        self.mlp.in_dim()
    }

    pub fn action_dim(&self) -> i64 {
        self.action_dim
    }

    /// `x: [B, F]` -> the Gaussian over pre-tanh actions, each `[B, D]`.
    pub fn params(&self, x: &Tensor) -> Result<GaussianParams> {
        check::shape(
            "TanhGaussian input",
            x,
            &[None, Some(self.in_dim())],
            &format!("[B, {}]", self.in_dim()),
        )?;
        let out = self.mlp.forward(x)?;
        let mean = out.narrow(1, 0, self.action_dim);
        let log_std = out
            .narrow(1, self.action_dim, self.action_dim)
            .clamp(self.log_std_min, self.log_std_max);
        Ok(GaussianParams { mean, log_std })
    }

    /// `x: [B, F]`. With `deterministic`, `z = mean` (the log-prob is then
    /// the density at the mode of the pre-tanh Gaussian); else a
    /// reparameterised draw. Actions `[B, D]`, log-probs `[B]`.
    pub fn sample(&self, x: &Tensor, deterministic: bool) -> Result<TanhSample> {
        let GaussianParams { mean, log_std } = self.params(x)?;
        let z = pre_tanh(&mean, &log_std, deterministic);
        let log_prob = tanh_gaussian_log_prob(&z, &mean, &log_std)?;
        Ok(TanhSample {
            action: z.tanh(),
            log_prob,
        })
    }

    /// The action of [`TanhGaussian::sample`] alone (the same draw from
    /// libtorch's generator), without its log-prob: what acting needs.
    pub fn sample_action(&self, x: &Tensor, deterministic: bool) -> Result<Tensor> {
        let GaussianParams { mean, log_std } = self.params(x)?;
        Ok(pre_tanh(&mean, &log_std, deterministic).tanh())
    }
}

/// The pre-tanh draw: the mean where `deterministic`, else reparameterised.
fn pre_tanh(mean: &Tensor, log_std: &Tensor, deterministic: bool) -> Tensor {
    if deterministic {
        mean.shallow_clone()
    } else {
        mean + log_std.exp() * mean.randn_like()
    }
}
