//! A small flow-matching base policy over action chunks (EXPO-FT's `pi_base`
//! in tests and sims).
//!
//! A chunk is `H` actions of dimension `A`, flattened row-major to `[B, H*A]`
//! (action `h` in columns `h*A .. (h+1)*A`).
//!
//! **Convention (openpi / pi0).** Time runs from `t = 1` (pure noise) to
//! `t = 0` (data): `x_t = t * noise + (1 - t) * a`, and the network regresses
//! the constant velocity `u = dx_t/dt = noise - a`. Training times are
//! `t = 0.999 * s + 0.001` with `s ~ Beta(1.5, 1)`, drawn exactly by inverse
//! CDF: Beta(1.5, 1) has CDF `s^1.5`, so `s = U^(1/1.5)` for `U ~ U(0, 1)`.
//! Sampling integrates `dx/dt = v(x, t)` with Euler from `t = 1` to `t = 0`,
//! `dt = -1/steps`, and clamps the result to `[-1, 1]`.
//!
//! **Network.** Its own [`ObsEncoder`] (path `encoder`) gives features
//! `[B, F]`; the velocity [`Mlp`] (path `velocity`) reads
//! `[features, x_t, time_embedding(t)]` and outputs `[B, H*A]`. The time
//! embedding is openpi's sinusoidal one: `[sin(2π t / p_k), cos(2π t / p_k)]`
//! with periods `p_k` log-spaced from 4e-3 to 4.
//!
//! Encoding is separate from `loss` and `sample` so one encoding serves many
//! samples. Sampling builds a graph when gradients are on; wrap acting in
//! `tch::no_grad`.

use std::borrow::Borrow;

use serde::{Deserialize, Serialize};
use tch::{nn, Device, Kind, Tensor};

use crate::check;
use crate::encoder::{ObsEncoder, ObsEncoderConfig};
use crate::error::{NetsError, Result};
use crate::mlp::{Activation, Mlp, MlpConfig};

/// Hyperparameters of a [`FlowPolicy`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FlowConfig {
    /// Actions per chunk, `H`.
    pub horizon: i64,
    /// The policy's own observation encoder.
    pub encoder: ObsEncoderConfig,
    /// Hidden widths of the velocity MLP.
    pub hidden: Vec<i64>,
    /// LayerNorm after each hidden Linear of the velocity MLP.
    pub layer_norm: bool,
    pub activation: Activation,
    /// Width of the sinusoidal time embedding (even).
    pub time_embed_dim: i64,
}

impl Default for FlowConfig {
    /// Chunks of 8, the small CPU encoder, a 3x256 LayerNorm velocity MLP,
    /// 32-d time embedding.
    fn default() -> Self {
        Self {
            horizon: 8,
            encoder: ObsEncoderConfig::default(),
            hidden: vec![256, 256, 256],
            layer_norm: true,
            activation: Activation::Relu,
            time_embed_dim: 32,
        }
    }
}

/// Smallest and largest period of the time embedding (openpi's values).
const MIN_PERIOD: f64 = 4e-3;
const MAX_PERIOD: f64 = 4.0;

/// Sinusoidal embedding of times `t: [B]` -> `[B, dim]` (`dim` even, >= 2):
/// the first `dim/2` columns `sin(2π t / p_k)`, the rest `cos(2π t / p_k)`,
/// `p_k = 4e-3 * 1000^(k / (dim/2 - 1))` (a single period of 4e-3 if `dim = 2`).
pub fn time_embedding(t: &Tensor, dim: i64) -> Result<Tensor> {
    if dim < 2 || dim % 2 != 0 {
        return Err(NetsError::Config {
            component: "time_embedding",
            field: "dim",
            reason: format!("must be even and >= 2, got {dim}"),
        });
    }
    check::shape("time_embedding t", t, &[None], "[B]")?;
    Ok(sinusoid(t, dim))
}

/// [`time_embedding`] on a validated `t: [B]` and even `dim >= 2`.
fn sinusoid(t: &Tensor, dim: i64) -> Tensor {
    let half = dim / 2;
    let fraction = Tensor::linspace(0.0, 1.0, half, (t.kind(), t.device()));
    let period = (fraction * (MAX_PERIOD / MIN_PERIOD).ln()).exp() * MIN_PERIOD;
    let arg = t.unsqueeze(1) * (period.reciprocal() * (2.0 * std::f64::consts::PI)).unsqueeze(0);
    Tensor::cat(&[arg.sin(), arg.cos()], 1)
}

/// Training times `[batch]`: `0.999 * s + 0.001`, `s = U^(1/1.5) ~ Beta(1.5, 1)`.
pub fn sample_flow_time(batch: i64, device: Device) -> Tensor {
    let u = Tensor::rand([batch.max(0)], (Kind::Float, device));
    u.pow_tensor_scalar(1.0 / 1.5) * 0.999 + 0.001
}

/// Each row repeated `n` times in place: `[B, ...] -> [B*n, ...]`, row `b*n + i`
/// is the `i`-th copy of row `b`.
pub fn repeat_rows(x: &Tensor, n: i64) -> Result<Tensor> {
    check::at_least("repeat_rows", "n", n, 1)?;
    if x.dim() == 0 {
        return Err(NetsError::Shape {
            what: "repeat_rows input".into(),
            expected: "[B, ...]".into(),
            got: vec![],
        });
    }
    Ok(x.repeat_interleave_self_int(n, 0, None))
}

/// Flow-matching policy over chunks `[B, H*A]`. See the module docs.
#[derive(Debug)]
pub struct FlowPolicy {
    encoder: ObsEncoder,
    velocity: Mlp,
    horizon: i64,
    action_dim: i64,
    time_embed_dim: i64,
}

impl FlowPolicy {
    /// `cameras` and `proprio_dim` as for [`ObsEncoder::new`]; `action_dim`
    /// is `A`, the horizon `H` comes from the config.
    pub fn new<'a, P: Borrow<nn::Path<'a>>, S: AsRef<str>>(
        path: P,
        cameras: &[S],
        proprio_dim: i64,
        action_dim: i64,
        config: &FlowConfig,
    ) -> Result<Self> {
        const C: &str = "FlowPolicy";
        let path = path.borrow();
        check::at_least(C, "horizon", config.horizon, 1)?;
        check::at_least(C, "action_dim", action_dim, 1)?;
        if config.time_embed_dim < 2 || config.time_embed_dim % 2 != 0 {
            return Err(NetsError::Config {
                component: C,
                field: "time_embed_dim",
                reason: format!("must be even and >= 2, got {}", config.time_embed_dim),
            });
        }
        let encoder = ObsEncoder::new(path / "encoder", cameras, proprio_dim, &config.encoder)?;
        let chunk = config.horizon * action_dim;
        let mlp_config = MlpConfig {
            hidden: config.hidden.clone(),
            layer_norm: config.layer_norm,
            activation: config.activation,
            final_activation: None,
        };
        let velocity = Mlp::from_config(
            path / "velocity",
            encoder.out_dim() + chunk + config.time_embed_dim,
            chunk,
            &mlp_config,
        )?;
        Ok(Self {
            encoder,
            velocity,
            horizon: config.horizon,
            action_dim,
            time_embed_dim: config.time_embed_dim,
        })
    }

    pub fn horizon(&self) -> i64 {
        self.horizon
    }

    pub fn action_dim(&self) -> i64 {
        self.action_dim
    }

    /// `H * A`, the width of a flattened chunk.
    pub fn chunk_dim(&self) -> i64 {
        self.horizon * self.action_dim
    }

    /// `F`, the width of [`FlowPolicy::encode`]'s features.
    pub fn feature_dim(&self) -> i64 {
        self.encoder.out_dim()
    }

    pub fn encoder(&self) -> &ObsEncoder {
        &self.encoder
    }

    /// Images (one `[B, 3, H, W]` per camera) and proprio `[B, P]` -> `[B, F]`.
    pub fn encode(&self, images: &[Tensor], proprio: &Tensor) -> Result<Tensor> {
        self.encoder.forward(images, proprio)
    }

    fn check_rows(&self, what: &str, x: &Tensor, rows: i64, cols: i64) -> Result<()> {
        check::shape(
            what,
            x,
            &[Some(rows), Some(cols)],
            &format!("[{rows}, {cols}]"),
        )?;
        check::kind_device(what, x, self.like())
    }

    /// A weight whose kind and device every input must share.
    fn like(&self) -> &Tensor {
        self.velocity.out_weight()
    }

    fn features_batch(&self, features: &Tensor) -> Result<i64> {
        let f = self.feature_dim();
        let b = check::shape(
            "FlowPolicy features",
            features,
            &[None, Some(f)],
            &format!("[B, {f}]"),
        )?[0];
        check::kind_device("FlowPolicy features", features, self.like())?;
        Ok(b)
    }

    /// The velocity field: `features [B, F]`, `x_t [B, H*A]`, `t [B]` -> `[B, H*A]`.
    pub fn velocity(&self, features: &Tensor, x_t: &Tensor, t: &Tensor) -> Result<Tensor> {
        let b = self.features_batch(features)?;
        self.check_rows("FlowPolicy x_t", x_t, b, self.chunk_dim())?;
        check::shape("FlowPolicy t", t, &[Some(b)], &format!("[{b}]"))?;
        check::kind_device("FlowPolicy t", t, self.like())?;
        Ok(self.velocity_unchecked(features, x_t, t))
    }

    fn velocity_unchecked(&self, features: &Tensor, x_t: &Tensor, t: &Tensor) -> Tensor {
        let emb = sinusoid(t, self.time_embed_dim);
        self.velocity
            .forward_unchecked(&Tensor::cat(&[features, x_t, &emb], 1))
    }

    /// Flow-matching loss with the noise and times given:
    /// `features [B, F]`, `actions [B, H*A]`, `noise [B, H*A]`, `t [B]` ->
    /// scalar `mean((v(x_t, t) - (noise - actions))^2)` over all elements,
    /// `x_t = t * noise + (1 - t) * actions`.
    pub fn loss(
        &self,
        features: &Tensor,
        actions: &Tensor,
        noise: &Tensor,
        t: &Tensor,
    ) -> Result<Tensor> {
        let b = self.features_batch(features)?;
        let d = self.chunk_dim();
        self.check_rows("FlowPolicy actions", actions, b, d)?;
        self.check_rows("FlowPolicy noise", noise, b, d)?;
        check::shape("FlowPolicy t", t, &[Some(b)], &format!("[{b}]"))?;
        check::kind_device("FlowPolicy t", t, self.like())?;
        let tt = t.unsqueeze(1);
        let x_t = &tt * noise + (1.0 - &tt) * actions;
        let target = noise - actions;
        let v = self.velocity_unchecked(features, &x_t, t);
        Ok((v - target).square().mean(None))
    }

    /// [`FlowPolicy::loss`] with `noise ~ N(0, I)` and `t` from [`sample_flow_time`].
    pub fn loss_sampled(&self, features: &Tensor, actions: &Tensor) -> Result<Tensor> {
        let b = self.features_batch(features)?;
        let noise = Tensor::randn([b, self.chunk_dim()], (features.kind(), features.device()));
        let t = sample_flow_time(b, features.device()).to_kind(features.kind());
        self.loss(features, actions, &noise, &t)
    }

    /// Euler integration from `x = noise` at `t = 1` to `t = 0` in `steps`
    /// steps of `dt = -1/steps` (`x <- x + dt * v(x, t)`, `t_k = 1 - k/steps`),
    /// then clamped to `[-1, 1]`: `features [B, F]`, `noise [B, H*A]` -> `[B, H*A]`.
    pub fn sample(&self, features: &Tensor, noise: &Tensor, steps: usize) -> Result<Tensor> {
        if steps == 0 {
            return Err(NetsError::Config {
                component: "FlowPolicy::sample",
                field: "steps",
                reason: "must be at least 1, got 0".into(),
            });
        }
        let b = self.features_batch(features)?;
        self.check_rows("FlowPolicy noise", noise, b, self.chunk_dim())?;
        let dt = -1.0 / steps as f64;
        let mut x = noise.shallow_clone();
        // The velocity net's first layer sees [features, x_t, emb(t)]: the
        // features' part is the same at every step and the time's part the
        // same for every row, so each is computed once (per call, per step).
        let f = self.feature_dim();
        let fixed =
            self.velocity
                .first_part(features, 0)
                .map(|p| match self.velocity.first_bias() {
                    Some(bias) => p + bias,
                    None => p,
                });
        // The times' parts of all steps come from one embedding and one
        // matmul, added to the features' part at once: `[steps, B, W]`.
        let d = self.chunk_dim();
        let opts = (features.kind(), features.device());
        let times: Vec<f64> = (0..steps).map(|k| 1.0 - k as f64 / steps as f64).collect();
        let fixed_at = fixed.and_then(|fixed| {
            let t = Tensor::from_slice(&times).to_kind(opts.0).to_device(opts.1);
            let pt = self
                .velocity
                .first_part(&sinusoid(&t, self.time_embed_dim), f + d)?;
            Some(fixed.unsqueeze(0) + pt.unsqueeze(1))
        });
        for (k, &t_k) in times.iter().enumerate() {
            let split = fixed_at.as_ref().and_then(|fixed_at| {
                let px = self.velocity.first_part(&x, f)?;
                Some(
                    self.velocity
                        .forward_after_first(px + fixed_at.get(k as i64)),
                )
            });
            let v = split.unwrap_or_else(|| {
                let t = Tensor::full([b], t_k, opts);
                self.velocity_unchecked(features, &x, &t)
            });
            x = &x + v * dt;
        }
        Ok(x.clamp(-1.0, 1.0))
    }

    /// `n` chunks per observation with fresh noise: `features [B, F]` ->
    /// `[B*n, H*A]`, where row `b*n + i` is sample `i` of observation `b`
    /// (view it as `[B, n, H*A]`). The features are repeated with
    /// [`repeat_rows`], so the whole draw is one batched integration.
    pub fn sample_n(&self, features: &Tensor, n: i64, steps: usize) -> Result<Tensor> {
        let b = self.features_batch(features)?;
        check::at_least("FlowPolicy::sample_n", "n", n, 1)?;
        let repeated = repeat_rows(features, n)?;
        let noise = Tensor::randn(
            [b * n, self.chunk_dim()],
            (features.kind(), features.device()),
        );
        self.sample(&repeated, &noise, steps)
    }
}
