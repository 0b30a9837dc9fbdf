//! pi0.5 as a base policy of EXPO-FT: from an env's observations (camera
//! images in [0, 1], a proprio vector) and actions (each in [-1, 1]) to
//! the model's inputs and back, as openpi's pi0.5 pipeline does it:
//!
//! - images resized to the tower's side (bilinear; openpi pads non-square
//!   images to keep their aspect, ours are square) and scaled to [-1, 1];
//!   image slots the env lacks (pi0.5 has three: base, left and right
//!   wrist) are black and masked out;
//! - the proprio vector normalised by `norm_stats.json`'s `state`
//!   quantiles (when given) and written into the prompt, discretised
//!   (`"Task: ..., State: 128 131 ...;\nAction: "`);
//! - actions normalised by the `actions` quantiles (when given) and
//!   zero-padded to the model's action dimension for the loss; samples cut
//!   to the env's dimensions, unnormalised and clamped to [-1, 1].
//!
//! Without norm stats the env's own units are the model's (our sims'
//! actions are already in [-1, 1]).

use std::path::PathBuf;

use serde::{Deserialize, Serialize};
use tch::nn::Path;
use tch::{Kind, Tensor};

use crate::config::Pi05Config;
use crate::model::{Pi05Net, Pi05Observation};
use crate::norm::{load_norm_stats, NormStats, Normalization};
use crate::tokenizer::PaligemmaTokenizer;
use crate::{Pi05Error, Result};

/// How pi0.5 serves as the base policy.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pi05PolicyConfig {
    /// The model's sizes (default: the public pi0.5 with LoRA 16/32 and a
    /// frozen vision tower). Its `action_horizon` is set to the agent's `H`.
    #[serde(default = "Pi05Config::pi05")]
    pub model: Pi05Config,
    /// Weights: openpi's PyTorch `model.safetensors` or LeRobot's `pi05`
    /// (e.g. a `pi05_base` conversion); absent: random weights (tests).
    #[serde(default)]
    pub checkpoint: Option<PathBuf>,
    /// The PaliGemma SentencePiece model (`paligemma_tokenizer.model`).
    pub tokenizer: PathBuf,
    /// `norm_stats.json` (or its directory) of the checkpoint's data, or a
    /// LeRobot pi05 policy directory (its `policy_preprocessor.json` and
    /// normaliser safetensors): state and actions are quantile-normalised
    /// with it, by the formula of whichever wrote it.
    #[serde(default)]
    pub norm_stats: Option<PathBuf>,
    /// The task instruction.
    pub prompt: String,
    /// Image slots of the model (pi0.5: 3); the env's cameras fill the
    /// first ones in order.
    #[serde(default = "three")]
    pub image_slots: usize,
    /// bf16 weights (a GPU setting).
    #[serde(default)]
    pub bf16: bool,
}

fn three() -> usize {
    3
}

/// pi0.5 with the env-facing conversions.
pub struct Pi05Policy {
    cfg: Pi05PolicyConfig,
    net: Pi05Net,
    tokenizer: PaligemmaTokenizer,
    state_stats: Option<NormStats>,
    action_stats: Option<NormStats>,
    env_action_dim: i64,
    proprio_dim: usize,
}

impl Pi05Policy {
    /// Builds pi0.5 under `weights` / `adapters` (a learner's var store) for
    /// chunks of `horizon` actions of `env_action_dim` values and proprio
    /// vectors of `proprio_dim`, reading the tokenizer and norm stats. The
    /// checkpoint is not loaded here (see [`crate::load`]).
    pub fn new_in(
        cfg: &Pi05PolicyConfig,
        horizon: usize,
        env_action_dim: usize,
        proprio_dim: usize,
        weights: &Path,
        adapters: &Path,
    ) -> Result<Self> {
        let mut model = cfg.model.clone();
        model.action_horizon = horizon;
        if env_action_dim > model.action_dim {
            return Err(Pi05Error::Config(format!(
                "the env's actions have {env_action_dim} values, more than the model's action_dim ({})",
                model.action_dim
            )));
        }
        if cfg.image_slots == 0 {
            return Err(Pi05Error::Config("image_slots must be >= 1".into()));
        }
        let tokenizer = PaligemmaTokenizer::from_file(&cfg.tokenizer)?;
        if tokenizer.vocab_size() > model.vocab_size {
            return Err(Pi05Error::Config(format!(
                "the tokenizer {} has {} pieces, more than the model's vocab_size ({})",
                cfg.tokenizer.display(),
                tokenizer.vocab_size(),
                model.vocab_size
            )));
        }
        let (state_stats, action_stats) = match &cfg.norm_stats {
            None => (None, None),
            Some(path) => {
                let mut stats = load_norm_stats(path)?;
                let mut take = |key: &str| {
                    stats.remove(key).ok_or_else(|| Pi05Error::Parse {
                        path: path.display().to_string(),
                        reason: format!("no `{key}` statistics"),
                    })
                };
                (Some(take("state")?), Some(take("actions")?))
            }
        };
        for (what, stats, dim) in [
            ("state", &state_stats, proprio_dim),
            ("actions", &action_stats, env_action_dim),
        ] {
            if let Some(s) = stats {
                if s.mean.len() < dim {
                    return Err(Pi05Error::Config(format!(
                        "norm stats `{what}` have {} values, the env's have {dim}",
                        s.mean.len()
                    )));
                }
            }
        }
        let net = Pi05Net::new_in(model, weights, adapters)?;
        Ok(Self {
            cfg: cfg.clone(),
            net,
            tokenizer,
            state_stats,
            action_stats,
            env_action_dim: env_action_dim as i64,
            proprio_dim,
        })
    }

    /// The model's inputs for `images` (per camera `[B, 3, h, w]` in
    /// [0, 1]) and `proprio: [B, P]`.
    pub fn inputs(&self, images: &[Tensor], proprio: &Tensor) -> Result<Pi05Observation> {
        let mcfg = self.net.config();
        let slots = self.cfg.image_slots;
        if images.is_empty() || images.len() > slots {
            return Err(Pi05Error::Input {
                what: "cameras".into(),
                expected: format!("1 to {slots} (the model's image slots)"),
                got: format!("{}", images.len()),
            });
        }
        let psize = proprio.size();
        if psize.len() != 2 || psize[1] != self.proprio_dim as i64 {
            return Err(Pi05Error::Input {
                what: "proprio".into(),
                expected: format!("[B, {}]", self.proprio_dim),
                got: format!("{psize:?}"),
            });
        }
        let b = psize[0];
        let dev = proprio.device();
        let s = mcfg.vision.image_size as i64;
        let mut imgs = Vec::with_capacity(slots);
        let mut masks = Vec::with_capacity(slots);
        for img in images {
            let size = img.size();
            if size.len() != 4 || size[0] != b || size[1] != 3 {
                return Err(Pi05Error::Input {
                    what: "camera images".into(),
                    expected: format!("[{b}, 3, h, w] in [0, 1]"),
                    got: format!("{size:?}"),
                });
            }
            let resized = if size[2] == s && size[3] == s {
                img.to_kind(Kind::Float)
            } else {
                img.to_kind(Kind::Float)
                    .upsample_bilinear2d([s, s], false, None, None)
            };
            imgs.push(resized.clamp(0.0, 1.0) * 2.0 - 1.0);
            masks.push(Tensor::ones([b], (Kind::Bool, dev)));
        }
        while imgs.len() < slots {
            imgs.push(Tensor::full([b, 3, s, s], -1.0, (Kind::Float, dev)));
            masks.push(Tensor::zeros([b], (Kind::Bool, dev)));
        }
        let rows =
            Vec::<Vec<f32>>::try_from(&proprio.to_kind(Kind::Float).to_device(tch::Device::Cpu))?;
        let max_len = mcfg.max_token_len;
        let mut tokens = Vec::with_capacity(b as usize * max_len);
        let mut mask = Vec::with_capacity(b as usize * max_len);
        for row in rows {
            let state: Vec<f32> = match &self.state_stats {
                None => row,
                Some(stats) => {
                    let x: Vec<f64> = row.iter().map(|v| *v as f64).collect();
                    stats
                        .normalize(&x, Normalization::Quantile)?
                        .into_iter()
                        .map(|v| v as f32)
                        .collect()
                }
            };
            let t = self
                .tokenizer
                .tokenize_pi05(&self.cfg.prompt, &state, max_len)?;
            tokens.extend(t.tokens);
            mask.extend(t.mask);
        }
        let l = max_len as i64;
        Ok(Pi05Observation {
            images: imgs,
            image_masks: masks,
            tokens: Tensor::from_slice(&tokens).view([b, l]).to_device(dev),
            token_mask: Tensor::from_slice(&mask).view([b, l]).to_device(dev),
        })
    }

    /// `[B, H * A_env]` env actions -> `[B, H, A_model]` model actions
    /// (normalised, zero-padded).
    fn to_model_actions(&self, chunks: &Tensor) -> Result<Tensor> {
        let mcfg = self.net.config();
        let (h, a, am) = (
            mcfg.action_horizon as i64,
            self.env_action_dim,
            mcfg.action_dim as i64,
        );
        let size = chunks.size();
        if size.len() != 2 || size[1] != h * a {
            return Err(Pi05Error::Input {
                what: "action chunks".into(),
                expected: format!("[B, {}] (H = {h} actions of {a})", h * a),
                got: format!("{size:?}"),
            });
        }
        let x = chunks.to_kind(Kind::Float).view([-1, h, a]);
        let x = match &self.action_stats {
            None => x,
            Some(stats) => {
                let (lo, hi) = stats_tensors(stats, a, x.device())?;
                (x - &lo) / (&hi - &lo + 1e-6) * 2.0 - 1.0
            }
        };
        Ok(x.constant_pad_nd([0, am - a]))
    }

    /// `[N, H, A_model]` model actions -> `[N, H * A_env]` env actions.
    fn to_env_actions(&self, actions: &Tensor) -> Result<Tensor> {
        let a = self.env_action_dim;
        let x = actions.narrow(2, 0, a);
        let x = match &self.action_stats {
            None => x,
            Some(stats) => {
                let (lo, hi) = stats_tensors(stats, a, x.device())?;
                (x + 1.0) / 2.0 * (&hi - &lo + 1e-6) + &lo
            }
        };
        let n = x.size()[0];
        Ok(x.clamp(-1.0, 1.0).reshape([n, -1]))
    }

    /// `n` chunks per observation (one prefix forward each), observation
    /// major: `[B * n, H * A_env]`. Noise from libtorch's generator.
    pub fn propose(&self, images: &[Tensor], proprio: &Tensor, n: i64) -> Result<Tensor> {
        let obs = self.inputs(images, proprio)?;
        let mcfg = self.net.config();
        let b = proprio.size()[0];
        let noise = Tensor::randn(
            [b * n, mcfg.action_horizon as i64, mcfg.action_dim as i64],
            (Kind::Float, proprio.device()),
        );
        let actions = self.net.sample_n(&obs, n, &noise)?;
        self.to_env_actions(&actions)
    }

    /// The flow-matching loss (mean over batch, horizon and every model
    /// action dimension, padding included, as openpi averages it) of env
    /// chunks `[B, H * A_env]`, with fresh noise and times, back-propagated
    /// into the trainable variables (with gradient checkpointing when the
    /// model config asks for it); returns the loss.
    pub fn backward_loss(
        &self,
        images: &[Tensor],
        proprio: &Tensor,
        chunks: &Tensor,
    ) -> Result<f64> {
        let (obs, actions, noise, time) = self.loss_inputs(images, proprio, chunks)?;
        self.net.loss_backward(&obs, &actions, &noise, &time)
    }

    fn loss_inputs(
        &self,
        images: &[Tensor],
        proprio: &Tensor,
        chunks: &Tensor,
    ) -> Result<(Pi05Observation, Tensor, Tensor, Tensor)> {
        let obs = self.inputs(images, proprio)?;
        let actions = self.to_model_actions(chunks)?;
        let b = actions.size()[0];
        let time = Pi05Net::sample_time(b, actions.device());
        let noise = Tensor::randn_like(&actions);
        Ok((obs, actions, noise, time))
    }
}

/// The `q01`, `q99` of the first `a` dimensions as `[a]` tensors.
fn stats_tensors(stats: &NormStats, a: i64, dev: tch::Device) -> Result<(Tensor, Tensor)> {
    let (Some(q01), Some(q99)) = (&stats.q01, &stats.q99) else {
        return Err(Pi05Error::Config(
            "the `actions` norm stats need q01 and q99 (quantile normalisation)".into(),
        ));
    };
    let t = |v: &[f64]| {
        Tensor::from_slice(&v[..a as usize])
            .to_kind(Kind::Float)
            .to_device(dev)
    };
    Ok((t(q01), t(q99)))
}
