//! `E` independent MLPs evaluated as one batched computation over a leading
//! ensemble dimension: the REDQ critic (10 members, 3x256, LayerNorm, out 1).
//!
//! Each layer holds all members' weights in one tensor and runs as a single
//! `baddbmm`: `y[e] = b[e] + x[e] @ W[e]`. Weights, under the path given to
//! [`EnsembleMlp::new`]:
//!
//! - `hidden{i}.weight [E, in_i, h_i]`, `hidden{i}.bias [E, 1, h_i]`
//! - `norm{i}.weight [E, 1, h_i]`, `norm{i}.bias [E, 1, h_i]` (with LayerNorm)
//! - `out.weight [E, h_last, out]`, `out.bias [E, 1, out]`
//!
//! Note the weight layout is `[in, out]` per member (what `matmul` wants),
//! the transpose of `nn::Linear`'s `[out, in]`.
//!
//! Initialisation, per member and layer, is PyTorch's `nn.Linear`: weight and
//! bias uniform in `±1/sqrt(fan_in)`; LayerNorm affine starts at weight 1,
//! bias 0. Members are drawn one after another from libtorch's generator, so
//! they differ from each other.

use std::borrow::Borrow;

use serde::{Deserialize, Serialize};
use tch::{nn, Tensor};

use crate::check;
use crate::error::{NetsError, Result};
use crate::mlp::{Activation, LAYER_NORM_EPS};

/// Hyperparameters of an [`EnsembleMlp`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnsembleConfig {
    /// Number of members `E`.
    pub members: i64,
    /// Hidden widths of every member.
    pub hidden: Vec<i64>,
    /// Per-member LayerNorm after each hidden layer (before the activation).
    pub layer_norm: bool,
    /// Activation after each hidden layer.
    pub activation: Activation,
}

impl Default for EnsembleConfig {
    /// The paper's REDQ critic: 10 members of 3x256 with LayerNorm, ReLU.
    fn default() -> Self {
        Self {
            members: 10,
            hidden: vec![256, 256, 256],
            layer_norm: true,
            activation: Activation::Relu,
        }
    }
}

#[derive(Debug)]
struct Layer {
    /// `[E, in, out]`
    weight: Tensor,
    /// `[E, 1, out]`
    bias: Tensor,
    /// LayerNorm affine, both `[E, 1, out]`.
    norm: Option<(Tensor, Tensor)>,
}

/// `E` MLPs `[B, in] -> [B, out]` run as one `[E, B, in] -> [E, B, out]`.
#[derive(Debug)]
pub struct EnsembleMlp {
    hidden: Vec<Layer>,
    out: Layer,
    activation: Activation,
    members: i64,
    in_dim: i64,
    out_dim: i64,
}

fn member_linear(path: &nn::Path, members: i64, in_dim: i64, out_dim: i64) -> Layer {
    let bound = 1.0 / (in_dim as f64).sqrt();
    let init = nn::Init::Uniform {
        lo: -bound,
        up: bound,
    };
    Layer {
        weight: path.var("weight", &[members, in_dim, out_dim], init),
        bias: path.var("bias", &[members, 1, out_dim], init),
        norm: None,
    }
}

impl EnsembleMlp {
    pub fn new<'a, P: Borrow<nn::Path<'a>>>(
        path: P,
        in_dim: i64,
        out_dim: i64,
        config: &EnsembleConfig,
    ) -> Result<Self> {
        let path = path.borrow();
        check::at_least("EnsembleMlp", "members", config.members, 1)?;
        check::at_least("EnsembleMlp", "in_dim", in_dim, 1)?;
        check::at_least("EnsembleMlp", "out_dim", out_dim, 1)?;
        check::widths("EnsembleMlp", "hidden", &config.hidden)?;
        let e = config.members;
        let mut hidden = Vec::with_capacity(config.hidden.len());
        let mut width = in_dim;
        for (i, &h) in config.hidden.iter().enumerate() {
            let mut layer = member_linear(&(path / format!("hidden{i}")), e, width, h);
            if config.layer_norm {
                let norm = path / format!("norm{i}");
                layer.norm = Some((
                    norm.var("weight", &[e, 1, h], nn::Init::Const(1.0)),
                    norm.var("bias", &[e, 1, h], nn::Init::Const(0.0)),
                ));
            }
            hidden.push(layer);
            width = h;
        }
        let out = member_linear(&(path / "out"), e, width, out_dim);
        Ok(Self {
            hidden,
            out,
            activation: config.activation,
            members: e,
            in_dim,
            out_dim,
        })
    }

    pub fn members(&self) -> i64 {
        self.members
    }

    pub fn in_dim(&self) -> i64 {
        self.in_dim
    }

    pub fn out_dim(&self) -> i64 {
        self.out_dim
    }

    /// `x: [B, in]` (the same input for every member) or `[E, B, in]` (one
    /// input per member) `-> [E, B, out]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (e, d) = (self.members, self.in_dim);
        let x = match x.size().as_slice() {
            [b, dd] if *dd == d => x.unsqueeze(0).expand([e, *b, d], false),
            [ee, _, dd] if *ee == e && *dd == d => x.shallow_clone(),
            _ => {
                return Err(NetsError::Shape {
                    what: "EnsembleMlp input".into(),
                    expected: format!("[B, {d}] or [{e}, B, {d}]"),
                    got: x.size(),
                })
            }
        };
        check::kind_device("EnsembleMlp input", &x, &self.out.weight)?;
        Ok(self.run(x, |t| t.shallow_clone()))
    }

    /// Only the members listed in `members` (`[J]` int64 indices), on a
    /// shared input `x: [B, in]` -> `[J, B, out]`, row `j` being member
    /// `members[j]`: what scoring with a random subset of the ensemble needs,
    /// at `J/E` of the cost of [`EnsembleMlp::forward`].
    pub fn forward_members(&self, x: &Tensor, members: &Tensor) -> Result<Tensor> {
        let d = self.in_dim;
        let [_, dd] = x.size()[..] else {
            return Err(NetsError::Shape {
                what: "EnsembleMlp::forward_members input".into(),
                expected: format!("[B, {d}]"),
                got: x.size(),
            });
        };
        if dd != d {
            return Err(NetsError::Shape {
                what: "EnsembleMlp::forward_members input".into(),
                expected: format!("[B, {d}]"),
                got: x.size(),
            });
        }
        check::kind_device("EnsembleMlp::forward_members input", x, &self.out.weight)?;
        let [_] = members.size()[..] else {
            return Err(NetsError::Shape {
                what: "EnsembleMlp::forward_members members".into(),
                expected: "[J]".into(),
                got: members.size(),
            });
        };
        let indices = match members.kind() {
            tch::Kind::Int64 => Vec::<i64>::try_from(&members.to_device(tch::Device::Cpu))?,
            _ => Vec::new(),
        };
        if indices.is_empty() || indices.iter().any(|m| !(0..self.members).contains(m)) {
            return Err(NetsError::Config {
                component: "EnsembleMlp::forward_members",
                field: "members",
                reason: format!("must be int64 indices in 0..{}", self.members),
            });
        }
        // Member by member on views of their weights: gathering the chosen
        // members' weights (`index_select`) copied ~0.7 MB per member of
        // the default critic at every call, more than a batch-1 decision's
        // whole scoring computes.
        let x = x.unsqueeze(0);
        let rows: Vec<Tensor> = indices
            .iter()
            .map(|&m| self.run(x.shallow_clone(), |t| t.narrow(0, m, 1)))
            .collect();
        Ok(Tensor::cat(&rows, 0))
    }

    /// The layers on `x: [E', B, in]`, each parameter passed through `sel`
    /// (identity, or a view of one member's slice).
    fn run(&self, x: Tensor, sel: impl Fn(&Tensor) -> Tensor) -> Tensor {
        let mut h = x;
        for layer in &self.hidden {
            h = sel(&layer.bias).baddbmm(&h, &sel(&layer.weight), 1.0, 1.0);
            if let Some((w, b)) = &layer.norm {
                let width = h.size()[2];
                let normed = h.layer_norm([width], None::<Tensor>, None, LAYER_NORM_EPS, true);
                h = normed * sel(w) + sel(b);
            }
            h = self.activation.apply(&h);
        }
        sel(&self.out.bias).baddbmm(&h, &sel(&self.out.weight), 1.0, 1.0)
    }
}
