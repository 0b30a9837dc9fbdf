//! A plain multi-layer perceptron: `Linear -> [LayerNorm] -> activation` per
//! hidden layer, then an output `Linear` with an optional final activation.
//!
//! Weights (under the path given to [`Mlp::new`]):
//! `hidden{i}.weight [h_i, in_i]`, `hidden{i}.bias [h_i]`, with LayerNorm
//! `norm{i}.weight [h_i]`, `norm{i}.bias [h_i]`; `out.weight [out, h_last]`,
//! `out.bias [out]`.

use std::borrow::Borrow;

use serde::{Deserialize, Serialize};
use tch::nn::{self, Module};
use tch::Tensor;

use crate::check;
use crate::error::Result;

/// LayerNorm epsilon of every network here (PyTorch's default).
pub const LAYER_NORM_EPS: f64 = 1e-5;

/// An elementwise non-linearity.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Activation {
    #[default]
    Relu,
    Gelu,
    Silu,
    Tanh,
}

impl Activation {
    pub fn apply(self, x: &Tensor) -> Tensor {
        match self {
            Activation::Relu => x.relu(),
            Activation::Gelu => x.gelu("none"),
            Activation::Silu => x.silu(),
            Activation::Tanh => x.tanh(),
        }
    }
}

/// Hyperparameters of an [`Mlp`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MlpConfig {
    /// Widths of the hidden layers; empty means a single Linear.
    pub hidden: Vec<i64>,
    /// LayerNorm after each hidden Linear (before the activation).
    pub layer_norm: bool,
    /// Activation after each hidden layer.
    pub activation: Activation,
    /// Activation applied to the output, none by default.
    pub final_activation: Option<Activation>,
}

impl Default for MlpConfig {
    /// 3x256, LayerNorm, ReLU, linear output: the paper's critic/actor trunk.
    fn default() -> Self {
        Self {
            hidden: vec![256, 256, 256],
            layer_norm: true,
            activation: Activation::Relu,
            final_activation: None,
        }
    }
}

/// A PyTorch-`nn.Linear`-initialised linear layer: weight and bias uniform in
/// `±1/sqrt(in_dim)` (the distribution `kaiming_uniform(a=sqrt(5))` yields).
pub(crate) fn torch_linear<'a>(path: &nn::Path<'a>, in_dim: i64, out_dim: i64) -> nn::Linear {
    let bound = 1.0 / (in_dim as f64).sqrt();
    let init = nn::Init::Uniform {
        lo: -bound,
        up: bound,
    };
    nn::linear(
        path,
        in_dim,
        out_dim,
        nn::LinearConfig {
            ws_init: init,
            bs_init: Some(init),
            bias: true,
        },
    )
}

pub(crate) fn layer_norm<'a>(path: &nn::Path<'a>, dim: i64) -> nn::LayerNorm {
    nn::layer_norm(
        path,
        vec![dim],
        nn::LayerNormConfig {
            eps: LAYER_NORM_EPS,
            ..Default::default()
        },
    )
}

#[derive(Debug)]
struct Hidden {
    linear: nn::Linear,
    norm: Option<nn::LayerNorm>,
}

/// A multi-layer perceptron on the last dimension: `[..., in] -> [..., out]`.
#[derive(Debug)]
pub struct Mlp {
    hidden: Vec<Hidden>,
    out: nn::Linear,
    activation: Activation,
    final_activation: Option<Activation>,
    in_dim: i64,
    out_dim: i64,
}

impl Mlp {
    /// ReLU hidden layers of widths `hidden`, LayerNorm after each hidden
    /// Linear when `layer_norm`, linear output.
    pub fn new<'a, P: Borrow<nn::Path<'a>>>(
        path: P,
        in_dim: i64,
        hidden: &[i64],
        out_dim: i64,
        layer_norm: bool,
    ) -> Result<Self> {
        let config = MlpConfig {
            hidden: hidden.to_vec(),
            layer_norm,
            ..MlpConfig::default()
        };
        Self::from_config(path, in_dim, out_dim, &config)
    }

    pub fn from_config<'a, P: Borrow<nn::Path<'a>>>(
        path: P,
        in_dim: i64,
        out_dim: i64,
        config: &MlpConfig,
    ) -> Result<Self> {
        let path = path.borrow();
        check::at_least("Mlp", "in_dim", in_dim, 1)?;
        check::at_least("Mlp", "out_dim", out_dim, 1)?;
        check::widths("Mlp", "hidden", &config.hidden)?;
        let mut hidden = Vec::with_capacity(config.hidden.len());
        let mut width = in_dim;
        for (i, &h) in config.hidden.iter().enumerate() {
            hidden.push(Hidden {
                linear: torch_linear(&(path / format!("hidden{i}")), width, h),
                norm: config
                    .layer_norm
                    .then(|| self::layer_norm(&(path / format!("norm{i}")), h)),
            });
            width = h;
        }
        let out = torch_linear(&(path / "out"), width, out_dim);
        Ok(Self {
            hidden,
            out,
            activation: config.activation,
            final_activation: config.final_activation,
            in_dim,
            out_dim,
        })
    }

    pub fn in_dim(&self) -> i64 {
        self.in_dim
    }

    pub fn out_dim(&self) -> i64 {
        self.out_dim
    }

    /// `x: [..., in]` (any number of leading dimensions, at least one
    /// dimension in all) `-> [..., out]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let size = x.size();
        if size.last() != Some(&self.in_dim) {
            return Err(crate::NetsError::Shape {
                what: "Mlp input".into(),
                expected: format!("[..., {}]", self.in_dim),
                got: size,
            });
        }
        check::kind_device("Mlp input", x, &self.out.ws)?;
        Ok(self.forward_unchecked(x))
    }

    /// The output layer's weight (for kind and device checks).
    pub(crate) fn out_weight(&self) -> &Tensor {
        &self.out.ws
    }

    /// The forward pass on an input the caller has already validated.
    pub(crate) fn forward_unchecked(&self, x: &Tensor) -> Tensor {
        match self.hidden.first() {
            Some(first) => self.forward_after_first(first.linear.forward(x)),
            None => self.finish(self.out.forward(x)),
        }
    }

    /// The first hidden Linear's product with the input columns
    /// `from..from + x.size()[-1]` alone, without the bias: the input of the
    /// first layer is a concatenation, so its pre-activation is the sum of
    /// such parts plus [`Self::first_bias`]; a caller that holds one part
    /// fixed over many calls computes it once. `None` without hidden layers.
    pub(crate) fn first_part(&self, x: &Tensor, from: i64) -> Option<Tensor> {
        let first = self.hidden.first()?;
        let w = first.linear.ws.narrow(1, from, x.size()[x.dim() - 1]);
        Some(x.matmul(&w.tr()))
    }

    /// The first hidden Linear's bias, if any.
    pub(crate) fn first_bias(&self) -> Option<&Tensor> {
        self.hidden.first()?.linear.bs.as_ref()
    }

    /// The rest of the forward pass from the first hidden layer's
    /// pre-activation (its Linear's output).
    pub(crate) fn forward_after_first(&self, pre: Tensor) -> Tensor {
        let mut h = pre;
        for (i, layer) in self.hidden.iter().enumerate() {
            if i > 0 {
                h = layer.linear.forward(&h);
            }
            if let Some(norm) = &layer.norm {
                h = norm.forward(&h);
            }
            h = self.activation.apply(&h);
        }
        self.finish(self.out.forward(&h))
    }

    fn finish(&self, y: Tensor) -> Tensor {
        match self.final_activation {
            Some(a) => a.apply(&y),
            None => y,
        }
    }
}
