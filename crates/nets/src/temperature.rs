//! The learned entropy temperature `alpha` of SAC-style policies.
//!
//! One trainable scalar, `log_alpha` (0-dimensional, weight `log_alpha` under
//! the given path), initialised to `ln(initial_alpha)`.
//!
//! **Sign convention.** [`Temperature::loss`] is
//! `mean(alpha * (entropy - target))` with the entropy estimate detached, so
//! `d loss / d log_alpha = alpha * mean(entropy - target)`. Minimising it
//! *raises* alpha when the policy's entropy is below the target (the
//! gradient is negative) and lowers it when the entropy is above. The
//! entropy estimate is `-log_prob` of the policy's own samples; the paper's
//! target is `-dim(action) / 2`.

use std::borrow::Borrow;

use serde::{Deserialize, Serialize};
use tch::{nn, Tensor};

use crate::error::{NetsError, Result};

/// Hyperparameters of a [`Temperature`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TemperatureConfig {
    /// `alpha_0`, the starting temperature (> 0).
    pub initial_alpha: f64,
}

impl Default for TemperatureConfig {
    /// `alpha_0 = 1`, the paper's value for EXPO-FT.
    fn default() -> Self {
        Self { initial_alpha: 1.0 }
    }
}

#[derive(Debug)]
pub struct Temperature {
    log_alpha: Tensor,
}

impl Temperature {
    pub fn new<'a, P: Borrow<nn::Path<'a>>>(path: P, config: &TemperatureConfig) -> Result<Self> {
        let a0 = config.initial_alpha;
        if !(a0.is_finite() && a0 > 0.0) {
            return Err(NetsError::Config {
                component: "Temperature",
                field: "initial_alpha",
                reason: format!("must be finite and > 0, got {a0}"),
            });
        }
        let log_alpha = path
            .borrow()
            .var("log_alpha", &[], nn::Init::Const(a0.ln()));
        Ok(Self { log_alpha })
    }

    /// The trainable variable (0-dimensional; shares storage with the var store).
    pub fn log_alpha(&self) -> &Tensor {
        &self.log_alpha
    }

    /// `exp(log_alpha)`, detached (for the actor loss): a 0-dimensional tensor.
    pub fn alpha(&self) -> Tensor {
        self.log_alpha.detach().exp()
    }

    /// `exp(log_alpha)` as a number, for logging.
    pub fn value(&self) -> f64 {
        self.alpha().double_value(&[])
    }

    /// `entropy: [B]` (`-log_prob` of sampled actions; detached here), a
    /// scalar `target` -> the scalar loss `mean(alpha * (entropy - target))`.
    pub fn loss(&self, entropy: &Tensor, target_entropy: f64) -> Result<Tensor> {
        let size = entropy.size();
        if size.len() != 1 || size[0] < 1 {
            return Err(NetsError::Shape {
                what: "Temperature entropy estimate".into(),
                expected: "[B] with B >= 1".into(),
                got: size,
            });
        }
        crate::check::kind_device("Temperature entropy estimate", entropy, &self.log_alpha)?;
        let gap = entropy.detach() - target_entropy;
        Ok((self.log_alpha.exp() * gap).mean(None))
    }
}
