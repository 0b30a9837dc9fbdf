//! The pi0.5 model: SigLIP -> projector -> PaliGemma's Gemma for the prefix
//! (images + prompt), a Gemma action expert for the suffix (noisy actions),
//! one attention over both per layer, adaRMSNorm time conditioning in the
//! expert, a flow-matching loss and an Euler sampler.
//!
//! Read top to bottom: the blocks (linear with optional LoRA, norms, SigLIP,
//! a Gemma layer), the shared attention, then [`Pi05`] with `embed_prefix`,
//! `embed_suffix`, `loss`, `prefix_cache`, `velocity_cached` and `sample`.
//! The math follows openpi's PyTorch port (`pi0_pytorch.py`,
//! `gemma_pytorch.py` and its patched transformers files), which the golden
//! tests in `tests/` pin at fp32.
//!
//! Shapes: `B` batch, `P` prefix tokens (images x patches + prompt tokens),
//! `H` action horizon, `A` action dim, `W` a model width, `h` heads, `d`
//! head dim.
//!
//! **Weights are named by struct path**, exactly as in the PyTorch
//! checkpoints (`paligemma_with_expert.paligemma.model.language_model.
//! layers.0.self_attn.q_proj.weight`, ...), so a checkpoint loads by name
//! ([`crate::load`]). LoRA adapters live in a second var store under the
//! same module path (`....q_proj.lora_a`, `....q_proj.lora_b`).

// `x = x + y` on purpose: tch's `+=` adds in place, which breaks autograd
// for a tensor an earlier op saved for its backward.
#![allow(clippy::assign_op_pattern)]

use tch::nn::{self, Path};
use tch::{Device, Kind, Tensor};

use crate::config::{GemmaConfig, LoraConfig, Pi05Config, SiglipConfig};
use crate::{Pi05Error, Result};

/// The additive mask value of masked attention entries (openpi's).
const MASKED: f64 = -2.381_976_3e38;
const RMS_EPS: f64 = 1e-6;
const LAYER_NORM_EPS: f64 = 1e-6;
const ROPE_BASE: f64 = 10_000.0;
/// Standard deviation of freshly drawn weights (HF's initializer_range).
const INIT_STD: f64 = 0.02;

/// A module path in the weights' store and the same path in the adapters'.
#[derive(Clone, Copy)]
struct Paths<'a, 'b> {
    base: &'b Path<'a>,
    lora: &'b Path<'a>,
}

/// Creates a weight under `p` drawn from N(0, std^2) (or zeros / ones).
fn param(p: &Path, name: &str, dims: &[i64], fill: Fill, trainable: bool) -> Tensor {
    let opts = (Kind::Float, p.device());
    let t = match fill {
        Fill::Normal(std) => Tensor::randn(dims, opts) * std,
        Fill::Zeros => Tensor::zeros(dims, opts),
        Fill::Ones => Tensor::ones(dims, opts),
    };
    p.add(name, t, trainable)
}

#[derive(Clone, Copy)]
enum Fill {
    Normal(f64),
    Zeros,
    Ones,
}

/// `y = x W^T + b`, plus `(alpha / r) * B A x` with a LoRA adapter.
struct Linear {
    w: Tensor,
    b: Option<Tensor>,
    lora: Option<Lora>,
}

struct Lora {
    /// `[r, in]`
    a: Tensor,
    /// `[out, r]`
    b: Tensor,
    scale: f64,
}

impl Linear {
    fn new(p: &Path, dims: (usize, usize), bias: bool, trainable: bool) -> Self {
        let (i, o) = (dims.0 as i64, dims.1 as i64);
        let w = param(p, "weight", &[o, i], Fill::Normal(INIT_STD), trainable);
        let b = bias.then(|| param(p, "bias", &[o], Fill::Zeros, trainable));
        Self { w, b, lora: None }
    }

    /// A linear map whose weights stay fixed when `lora` is given (the
    /// adapter trains instead).
    fn adapted(p: Paths, dims: (usize, usize), lora: Option<&LoraConfig>) -> Self {
        let mut lin = Self::new(p.base, dims, false, lora.is_none());
        if let Some(cfg) = lora {
            let (i, o, r) = (dims.0 as i64, dims.1 as i64, cfg.rank as i64);
            let a = param(p.lora, "lora_a", &[r, i], Fill::Normal(0.01), true);
            let b_fill = if cfg.zero_init_b {
                Fill::Zeros
            } else {
                Fill::Normal(0.01)
            };
            let b = param(p.lora, "lora_b", &[o, r], b_fill, true);
            lin.lora = Some(Lora {
                a,
                b,
                scale: cfg.scale(),
            });
        }
        lin
    }

    /// Computes in the weight's kind (a float32 norm's dense map on a bf16
    /// condition, for example).
    fn forward(&self, x: &Tensor) -> Tensor {
        let x = &x.to_kind(self.w.kind());
        let y = x.linear(&self.w, self.b.as_ref());
        match &self.lora {
            None => y,
            Some(l) => {
                let delta = x
                    .to_kind(l.a.kind())
                    .linear::<&Tensor>(&l.a, None)
                    .linear::<&Tensor>(&l.b, None)
                    * l.scale;
                y + delta.to_kind(x.kind())
            }
        }
    }
}

/// SigLIP's LayerNorm (with bias).
struct LayerNorm {
    w: Tensor,
    b: Tensor,
}

impl LayerNorm {
    fn new(p: &Path, dim: usize, trainable: bool) -> Self {
        let d = [dim as i64];
        Self {
            w: param(p, "weight", &d, Fill::Ones, trainable),
            b: param(p, "bias", &d, Fill::Zeros, trainable),
        }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        let d = *self.w.size().first().unwrap_or(&0);
        x.layer_norm([d], Some(&self.w), Some(&self.b), LAYER_NORM_EPS, true)
    }
}

/// Gemma's RMSNorm, `x / rms(x) * (1 + w)` in float32; in the action
/// expert the adaptive form: a dense map of the time condition gives
/// `(scale, shift, gate)`, `y = x / rms(x) * (1 + scale) + shift`, and the
/// gate multiplies the branch that the residual adds back.
enum Norm {
    Plain { w: Tensor },
    Adaptive { dense: Linear },
}

impl Norm {
    fn new(p: &Path, dim: usize, adaptive: bool, trainable: bool) -> Self {
        if adaptive {
            // Zero-initialised, as in the reference: scale = shift = gate = 0.
            let d = p / "dense";
            let (i, o) = (dim as i64, 3 * dim as i64);
            let dense = Linear {
                w: param(&d, "weight", &[o, i], Fill::Zeros, trainable),
                b: Some(param(&d, "bias", &[o], Fill::Zeros, trainable)),
                lora: None,
            };
            Norm::Adaptive { dense }
        } else {
            Norm::Plain {
                w: param(p, "weight", &[dim as i64], Fill::Zeros, trainable),
            }
        }
    }

    /// `x: [B, L, W]`, `cond: [B, W_cond]` (the adaptive form needs it) ->
    /// (normed, gate).
    fn forward(&self, x: &Tensor, cond: Option<&Tensor>) -> Result<(Tensor, Option<Tensor>)> {
        let kind = x.kind();
        let var = x
            .to_kind(Kind::Float)
            .square()
            .mean_dim(-1, true, Kind::Float);
        let normed = x * (var + RMS_EPS).rsqrt();
        match self {
            Norm::Plain { w } => Ok((
                (normed * (w.to_kind(Kind::Float) + 1.0)).to_kind(kind),
                None,
            )),
            Norm::Adaptive { dense } => {
                let cond = cond.ok_or_else(|| {
                    Pi05Error::Config("an adaptive RMSNorm needs the time condition".into())
                })?;
                let mut m = dense.forward(cond);
                if x.dim() == 3 {
                    m = m.unsqueeze(1);
                }
                let parts = m.chunk(3, -1);
                let (scale, shift, gate) = (&parts[0], &parts[1], &parts[2]);
                let y = normed * (scale.to_kind(Kind::Float) + 1.0) + shift.to_kind(Kind::Float);
                Ok((y.to_kind(kind), Some(gate.to_kind(kind))))
            }
        }
    }
}

/// `x + y * gate` (plain `x + y` without a gate).
fn gated_residual(x: &Tensor, y: &Tensor, gate: Option<&Tensor>) -> Tensor {
    match gate {
        None => x + y,
        Some(g) => x + y * g,
    }
}

/// Softmax attention: `q: [B, h, Lq, d]`, `k, v: [B, h_kv, Lk, d]`, an
/// additive `mask: [B, 1, Lq, Lk]` -> `[B, Lq, h * d]`.
fn attend(q: &Tensor, k: &Tensor, v: &Tensor, mask: Option<&Tensor>) -> Tensor {
    let (b, h, lq, d) = q.size4().unwrap_or_default();
    let h_kv = k.size()[1];
    let (k, v) = if h_kv == h {
        (k.shallow_clone(), v.shallow_clone())
    } else {
        let rep = h / h_kv;
        (
            k.repeat_interleave_self_int(rep, Some(1), None),
            v.repeat_interleave_self_int(rep, Some(1), None),
        )
    };
    let mut w = q.matmul(&k.transpose(2, 3)) * (d as f64).powf(-0.5);
    if let Some(m) = mask {
        w = w + m;
    }
    let w = w.softmax(-1, Kind::Float).to_kind(q.kind());
    w.matmul(&v)
        .transpose(1, 2)
        .contiguous()
        .reshape([b, lq, h * d])
}

// ---------------------------------------------------------------------------
// SigLIP

struct SiglipLayer {
    ln1: LayerNorm,
    q: Linear,
    k: Linear,
    v: Linear,
    out: Linear,
    ln2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
}

struct Siglip {
    cfg: SiglipConfig,
    patch_w: Tensor,
    patch_b: Tensor,
    pos: Tensor,
    layers: Vec<SiglipLayer>,
    post_ln: LayerNorm,
}

impl Siglip {
    fn new(p: &Path, cfg: &SiglipConfig, trainable: bool) -> Self {
        let (w, ps) = (cfg.width as i64, cfg.patch_size as i64);
        let emb = p / "embeddings";
        let pe = &emb / "patch_embedding";
        let patch_w = param(
            &pe,
            "weight",
            &[w, 3, ps, ps],
            Fill::Normal(INIT_STD),
            trainable,
        );
        let patch_b = param(&pe, "bias", &[w], Fill::Zeros, trainable);
        let pos = param(
            &(&emb / "position_embedding"),
            "weight",
            &[cfg.num_patches() as i64, w],
            Fill::Normal(INIT_STD),
            trainable,
        );
        let enc = p / "encoder" / "layers";
        let layers = (0..cfg.depth)
            .map(|i| {
                let l = &enc / i;
                let a = &l / "self_attn";
                let wd = (cfg.width, cfg.width);
                SiglipLayer {
                    ln1: LayerNorm::new(&(&l / "layer_norm1"), cfg.width, trainable),
                    q: Linear::new(&(&a / "q_proj"), wd, true, trainable),
                    k: Linear::new(&(&a / "k_proj"), wd, true, trainable),
                    v: Linear::new(&(&a / "v_proj"), wd, true, trainable),
                    out: Linear::new(&(&a / "out_proj"), wd, true, trainable),
                    ln2: LayerNorm::new(&(&l / "layer_norm2"), cfg.width, trainable),
                    fc1: Linear::new(
                        &(&l / "mlp" / "fc1"),
                        (cfg.width, cfg.mlp_dim),
                        true,
                        trainable,
                    ),
                    fc2: Linear::new(
                        &(&l / "mlp" / "fc2"),
                        (cfg.mlp_dim, cfg.width),
                        true,
                        trainable,
                    ),
                }
            })
            .collect();
        let post_ln = LayerNorm::new(&(p / "post_layernorm"), cfg.width, trainable);
        Self {
            cfg: cfg.clone(),
            patch_w,
            patch_b,
            pos,
            layers,
            post_ln,
        }
    }

    /// `images: [B, 3, S, S]` in [-1, 1] -> `[B, patches, W_vision]`.
    fn forward(&self, images: &Tensor) -> Tensor {
        let ps = self.cfg.patch_size as i64;
        let x = images.to_kind(self.patch_w.kind()).conv2d(
            &self.patch_w,
            Some(&self.patch_b),
            [ps, ps],
            [0, 0],
            [1, 1],
            1,
        );
        // Float32 embeddings, then the encoder's kind (bf16 when cast).
        let kind = self.layers.first().map_or(Kind::Float, |l| l.q.w.kind());
        let mut x = (x.flatten(2, -1).transpose(1, 2) + &self.pos).to_kind(kind);
        let (b, n, w) = x.size3().unwrap_or_default();
        let (h, d) = (self.cfg.num_heads as i64, w / self.cfg.num_heads as i64);
        for l in &self.layers {
            let y = l.ln1.forward(&x);
            let heads = |lin: &Linear| lin.forward(&y).view([b, n, h, d]).transpose(1, 2);
            let att = attend(&heads(&l.q), &heads(&l.k), &heads(&l.v), None);
            x = x + l.out.forward(&att);
            let y = l.ln2.forward(&x);
            x = x + l.fc2.forward(&l.fc1.forward(&y).gelu("tanh"));
        }
        self.post_ln.forward(&x)
    }
}

// ---------------------------------------------------------------------------
// Gemma

struct GemmaLayer {
    ln_in: Norm,
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    ln_post: Norm,
    gate: Linear,
    up: Linear,
    down: Linear,
}

impl GemmaLayer {
    fn new(p: Paths, cfg: &GemmaConfig, adaptive: bool, lora: Option<&LoraConfig>) -> Self {
        let sub = |a: &str, b: &str| (p.base / a / b, p.lora / a / b);
        let lin = |a: &str, b: &str, dims| {
            let (base, adapters) = sub(a, b);
            Linear::adapted(
                Paths {
                    base: &base,
                    lora: &adapters,
                },
                dims,
                lora,
            )
        };
        let (w, hd) = (cfg.width, cfg.head_dim);
        let trainable = lora.is_none();
        Self {
            ln_in: Norm::new(&(p.base / "input_layernorm"), w, adaptive, trainable),
            q: lin("self_attn", "q_proj", (w, cfg.num_heads * hd)),
            k: lin("self_attn", "k_proj", (w, cfg.num_kv_heads * hd)),
            v: lin("self_attn", "v_proj", (w, cfg.num_kv_heads * hd)),
            o: lin("self_attn", "o_proj", (cfg.num_heads * hd, w)),
            ln_post: Norm::new(
                &(p.base / "post_attention_layernorm"),
                w,
                adaptive,
                trainable,
            ),
            gate: lin("mlp", "gate_proj", (w, cfg.mlp_dim)),
            up: lin("mlp", "up_proj", (w, cfg.mlp_dim)),
            down: lin("mlp", "down_proj", (cfg.mlp_dim, w)),
        }
    }

    /// The rest of the layer after the output projection: gated residual, norm,
    /// GeGLU (`down(gelu_tanh(gate(x)) * up(x))`), gated residual.
    fn finish(
        &self,
        x: &Tensor,
        projected: &Tensor,
        gate: Option<&Tensor>,
        cond: Option<&Tensor>,
    ) -> Result<Tensor> {
        let x = gated_residual(x, projected, gate);
        let (y, gate) = self.ln_post.forward(&x, cond)?;
        let y = self
            .down
            .forward(&(self.gate.forward(&y).gelu("tanh") * self.up.forward(&y)));
        Ok(gated_residual(&x, &y, gate.as_ref()))
    }
}

/// One Gemma stack: its layers and final norm.
struct Gemma {
    cfg: GemmaConfig,
    layers: Vec<GemmaLayer>,
    norm: Norm,
}

impl Gemma {
    fn new(p: Paths, cfg: &GemmaConfig, adaptive: bool, lora: Option<&LoraConfig>) -> Self {
        let (lb, ll) = (p.base / "layers", p.lora / "layers");
        let layers = (0..cfg.depth)
            .map(|i| {
                let (b, l) = (&lb / i, &ll / i);
                GemmaLayer::new(Paths { base: &b, lora: &l }, cfg, adaptive, lora)
            })
            .collect();
        let norm = Norm::new(&(p.base / "norm"), cfg.width, adaptive, lora.is_none());
        Self {
            cfg: cfg.clone(),
            layers,
            norm,
        }
    }
}

/// Rotary position tables for `positions: [B, L]` -> `(cos, sin)`, each
/// `[B, 1, L, d]`, in `kind`.
fn rope(positions: &Tensor, head_dim: i64, kind: Kind) -> (Tensor, Tensor) {
    let dev = positions.device();
    let exponent = Tensor::arange_start_step(0, head_dim, 2, (Kind::Int64, dev))
        .to_kind(Kind::Float)
        / head_dim as f64;
    let inv_freq = Tensor::from(ROPE_BASE as f32)
        .to_device(dev)
        .pow(&exponent)
        .reciprocal();
    let freqs = positions.to_kind(Kind::Float).unsqueeze(-1) * inv_freq.view([1, 1, -1]);
    let emb = Tensor::cat(&[&freqs, &freqs], -1);
    (
        emb.cos().to_kind(kind).unsqueeze(1),
        emb.sin().to_kind(kind).unsqueeze(1),
    )
}

fn apply_rope(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Tensor {
    let half = x.size()[3] / 2;
    let (x1, x2) = (x.narrow(3, 0, half), x.narrow(3, half, half));
    let rotated = Tensor::cat(&[&(-x2), &x1], 3);
    x * cos + rotated * sin
}

/// Keys (after rotary positions) and values of one layer: `[B, h_kv, L, d]`.
pub struct LayerKv {
    pub k: Tensor,
    pub v: Tensor,
}

/// One Gemma stack's tokens entering a shared layer: its hidden states
/// `[B, L_i, W_i]` and its time condition (the expert's).
struct Stream<'t> {
    gemma: &'t Gemma,
    hidden: Tensor,
    cond: Option<&'t Tensor>,
}

/// One shared decoder layer over the streams' tokens (concatenated in
/// order): each stream's own norm and projections, one attention over all
/// of them (after the `past` keys and values when given), each stream's
/// own output projection and feed-forward. Returns the new hidden states
/// and the layer's keys and values (past included).
fn shared_layer(
    li: usize,
    streams: &[Stream],
    mask: &Tensor,
    rot: &(Tensor, Tensor),
    past: Option<&LayerKv>,
) -> Result<LayerOut> {
    let mut qs = Vec::new();
    let mut ks = Vec::new();
    let mut vs = Vec::new();
    let mut gates = Vec::new();
    for s in streams {
        let layer = &s.gemma.layers[li];
        let (y, gate) = layer.ln_in.forward(&s.hidden, s.cond)?;
        let (b, l, _) = y.size3()?;
        let d = s.gemma.cfg.head_dim as i64;
        let heads = |lin: &Linear| lin.forward(&y).view([b, l, -1, d]).transpose(1, 2);
        qs.push(heads(&layer.q));
        ks.push(heads(&layer.k));
        vs.push(heads(&layer.v));
        gates.push(gate);
    }
    let q = apply_rope(&Tensor::cat(&qs, 2), &rot.0, &rot.1);
    let mut k = apply_rope(&Tensor::cat(&ks, 2), &rot.0, &rot.1);
    let mut v = Tensor::cat(&vs, 2);
    if let Some(p) = past {
        k = Tensor::cat(&[&p.k, &k], 2);
        v = Tensor::cat(&[&p.v, &v], 2);
    }
    let att = attend(&q, &k, &v, Some(mask));
    let mut out = Vec::with_capacity(streams.len());
    let mut traces = Vec::with_capacity(streams.len());
    let mut start = 0;
    for (s, gate) in streams.iter().zip(&gates) {
        let len = s.hidden.size()[1];
        let layer = &s.gemma.layers[li];
        let a = att.narrow(1, start, len).to_kind(layer.o.w.kind());
        let projected = layer.o.forward(&a);
        out.push(layer.finish(&s.hidden, &projected, gate.as_ref(), s.cond)?);
        traces.push(AttentionTrace {
            attention: a,
            projected,
        });
        start += len;
    }
    Ok(LayerOut {
        hidden: out,
        kv: LayerKv { k, v },
        traces,
    })
}

struct LayerOut {
    hidden: Vec<Tensor>,
    kv: LayerKv,
    traces: Vec<AttentionTrace>,
}

/// One stream's attention in one layer: the attention output over its
/// tokens (`[B, L_i, h * d]`, the output projection's input) and its
/// output projection (`[B, L_i, W_i]`).
pub struct AttentionTrace {
    pub attention: Tensor,
    pub projected: Tensor,
}

/// What a pass through the shared layers gives: per stream its
/// final-normed output, per layer the keys and values and per layer and
/// stream the attention.
struct StackOut {
    outputs: Vec<Tensor>,
    kvs: Vec<LayerKv>,
    traces: Vec<Vec<AttentionTrace>>,
}

/// Runs the streams through every layer.
fn run_stack(
    streams: Vec<Stream>,
    mask: &Tensor,
    positions: &Tensor,
    past: Option<&[LayerKv]>,
) -> Result<StackOut> {
    let first = streams
        .first()
        .ok_or_else(|| Pi05Error::Config("no tokens to run".into()))?;
    let kind = first.hidden.kind();
    let depth = first.gemma.layers.len();
    let rot = rope(positions, first.gemma.cfg.head_dim as i64, kind);
    let mask = mask.to_kind(kind);
    let mut streams = streams;
    let mut kvs = Vec::with_capacity(depth);
    let mut traces = Vec::with_capacity(depth);
    for li in 0..depth {
        let out = shared_layer(li, &streams, &mask, &rot, past.map(|p| &p[li]))?;
        for (s, h) in streams.iter_mut().zip(out.hidden) {
            s.hidden = h;
        }
        kvs.push(out.kv);
        traces.push(out.traces);
    }
    let outputs = streams
        .iter()
        .map(|s| Ok(s.gemma.norm.forward(&s.hidden, s.cond)?.0))
        .collect::<Result<Vec<_>>>()?;
    Ok(StackOut {
        outputs,
        kvs,
        traces,
    })
}

/// The training forward's results.
pub struct JointOutput {
    /// The VLM's final-normed prefix outputs `[B, P, W_vlm]`.
    pub prefix: Tensor,
    /// The expert's final-normed suffix outputs `[B, H, W_expert]`.
    pub suffix: Tensor,
    /// Every layer's keys and values over prefix + suffix.
    pub kvs: Vec<LayerKv>,
    /// Per layer: the prefix's and the suffix's attention.
    pub attention: Vec<Vec<AttentionTrace>>,
}

/// Boolean `[B, Lq, Lk]` attention: token `i` sees token `j` when both are
/// real (pad masks) and `j`'s cumulative autoregressive mark is at most
/// `i`'s (big_vision's `make_attn_mask`).
fn attention_2d(pad: &Tensor, ar: &Tensor) -> Tensor {
    let cum = ar.to_kind(Kind::Int64).cumsum(1, Kind::Int64);
    let att = cum.unsqueeze(1).le_tensor(&cum.unsqueeze(2));
    let pad2 = pad.unsqueeze(1).logical_and(&pad.unsqueeze(2));
    att.logical_and(&pad2)
}

/// The noisy actions `x_t = t * noise + (1 - t) * actions` and the velocity
/// target `noise - actions` (`time: [B]`).
fn flow_pair(actions: &Tensor, noise: &Tensor, time: &Tensor) -> Result<(Tensor, Tensor)> {
    if noise.size() != actions.size() {
        return Err(Pi05Error::Input {
            what: "noise".into(),
            expected: format!("the actions' shape {:?}", actions.size()),
            got: format!("{:?}", noise.size()),
        });
    }
    let t = time.view([-1, 1, 1]);
    Ok((&t * noise + (1.0 - &t) * actions, noise - actions))
}

/// Boolean `[B, Lq, Lk]` -> additive `[B, 1, Lq, Lk]` float mask.
fn additive(mask: &Tensor) -> Tensor {
    let zeros = Tensor::zeros_like(&mask.to_kind(Kind::Float));
    zeros.masked_fill(&mask.logical_not(), MASKED).unsqueeze(1)
}

/// Sine-cosine embedding of the flow time `t: [B]` with periods from
/// `min_period` to `max_period`, computed in float64 -> `[B, dim]` float32.
fn time_embedding(t: &Tensor, dim: i64, min_period: f64, max_period: f64) -> Tensor {
    let dev = t.device();
    let fraction = Tensor::linspace(0.0, 1.0, dim / 2, (Kind::Double, dev));
    let period = (fraction * (max_period / min_period).ln()).exp() * min_period;
    let scale = period.reciprocal() * (2.0 * std::f64::consts::PI);
    let x = scale.unsqueeze(0) * t.to_kind(Kind::Double).unsqueeze(1);
    Tensor::cat(&[x.sin(), x.cos()], 1).to_kind(Kind::Float)
}

// ---------------------------------------------------------------------------
// The model

/// One batch of model inputs, already preprocessed.
pub struct Pi05Observation {
    /// Each camera's images, `[B, 3, S, S]` float in [-1, 1].
    pub images: Vec<Tensor>,
    /// Per camera, `[B]` bool: whether that image is real (a missing
    /// camera's tokens are masked out).
    pub image_masks: Vec<Tensor>,
    /// Prompt tokens `[B, L]` int64 (pi0.5: the state is in the prompt).
    pub tokens: Tensor,
    /// `[B, L]` bool, false on padding.
    pub token_mask: Tensor,
}

/// The prefix tokens' embeddings and masks.
pub struct Prefix {
    /// `[B, P, W_vlm]`
    pub embs: Tensor,
    /// `[B, P]` bool
    pub pad_masks: Tensor,
    /// `[B, P]` bool autoregressive marks (all false: the prefix attends
    /// bidirectionally).
    pub att_masks: Tensor,
}

/// The suffix tokens' embeddings and the time condition of adaRMSNorm.
pub struct Suffix {
    /// `[B, H, W_expert]`
    pub embs: Tensor,
    /// `[B, W_expert]`
    pub cond: Tensor,
}

/// The VLM's keys and values for one batch of observations: computed once,
/// then shared by every denoising step and every sample drawn for them.
pub struct PrefixCache {
    pub layers: Vec<LayerKv>,
    /// `[B, P]` bool
    pub pad_masks: Tensor,
}

impl PrefixCache {
    /// The cache with each observation repeated `n` times in a row
    /// (`[B * n, ...]`), for `n` samples per observation.
    pub fn repeat(&self, n: i64) -> PrefixCache {
        let rep = |t: &Tensor| t.repeat_interleave_self_int(n, Some(0), None);
        PrefixCache {
            layers: self
                .layers
                .iter()
                .map(|kv| LayerKv {
                    k: rep(&kv.k),
                    v: rep(&kv.v),
                })
                .collect(),
            pad_masks: rep(&self.pad_masks),
        }
    }

    pub fn batch(&self) -> i64 {
        self.pad_masks.size()[0]
    }
}

/// pi0.5's networks, built under two var-store paths: the weights (named
/// as in the PyTorch checkpoints) and the LoRA adapters. [`Pi05`] owns its
/// two stores; a learner that keeps its base policy's variables in a store
/// of its own builds a `Pi05Net` there ([`Pi05Net::new_in`]).
pub struct Pi05Net {
    cfg: Pi05Config,
    vision: Siglip,
    projector: Linear,
    embed_tokens: Tensor,
    vlm: Gemma,
    expert: Gemma,
    action_in: Linear,
    action_out: Linear,
    time_in: Linear,
    time_out: Linear,
}

/// pi0.5 with its weights (`weights()`: the checkpoint's var store) and its
/// LoRA adapters (`adapters()`; empty without LoRA); the model's methods
/// are [`Pi05Net`]'s.
pub struct Pi05 {
    net: Pi05Net,
    weights: nn::VarStore,
    adapters: nn::VarStore,
}

impl std::ops::Deref for Pi05 {
    type Target = Pi05Net;

    fn deref(&self) -> &Pi05Net {
        &self.net
    }
}

impl Pi05 {
    /// A model with freshly drawn weights (load a checkpoint with
    /// [`crate::load::load_checkpoint`]).
    pub fn new(cfg: Pi05Config, device: Device) -> Result<Self> {
        let weights = nn::VarStore::new(device);
        let adapters = nn::VarStore::new(device);
        let net = Pi05Net::new_in(cfg, &weights.root(), &adapters.root())?;
        Ok(Self {
            net,
            weights,
            adapters,
        })
    }

    /// The checkpoint's weights, named as in the PyTorch checkpoints.
    pub fn weights(&self) -> &nn::VarStore {
        &self.weights
    }

    pub fn weights_mut(&mut self) -> &mut nn::VarStore {
        &mut self.weights
    }

    /// The LoRA adapters (`lora_a`, `lora_b` under each adapted module).
    pub fn adapters(&self) -> &nn::VarStore {
        &self.adapters
    }

    pub fn adapters_mut(&mut self) -> &mut nn::VarStore {
        &mut self.adapters
    }

    /// Everything a finetuning step updates: the adapters and the weights
    /// that are not frozen (with LoRA on both Gemmas and a frozen vision
    /// tower: the adapters plus the action and time projections).
    pub fn trainable_variables(&self) -> Vec<Tensor> {
        let mut v = self.weights.trainable_variables();
        v.extend(self.adapters.trainable_variables());
        v
    }

    /// See [`to_bfloat16`].
    pub fn to_bfloat16(&mut self) {
        to_bfloat16(&self.weights.variables());
    }
}

/// Casts pi0.5 weights (named as in the checkpoints) to bfloat16 except
/// those openpi keeps in float32 (the patch and position embeddings and
/// every RMSNorm); norms, softmax and the time embedding compute in float32
/// either way.
pub fn to_bfloat16(weights: &std::collections::HashMap<String, Tensor>) {
    const KEEP_F32: [&str; 5] = [
        "patch_embedding",
        "position_embedding",
        "input_layernorm",
        "post_attention_layernorm",
        "model.norm",
    ];
    for (name, t) in weights {
        if !KEEP_F32.iter().any(|k| name.contains(k)) {
            tch::no_grad(|| {
                let mut t = t.shallow_clone();
                t.set_data(&t.to_kind(Kind::BFloat16));
            });
        }
    }
}

impl Pi05Net {
    /// Builds the networks with freshly drawn weights under `weights` (the
    /// checkpoint's names below it) and adapters under `adapters`.
    pub fn new_in(cfg: Pi05Config, weights: &Path, adapters: &Path) -> Result<Self> {
        cfg.validate()?;
        let (root, lroot) = (weights, adapters);
        let pwe = root / "paligemma_with_expert";
        let lpwe = lroot / "paligemma_with_expert";
        let pg = &pwe / "paligemma" / "model";
        let vision_trainable = !cfg.freeze_vision;
        let vision = Siglip::new(
            &(&pg / "vision_tower" / "vision_model"),
            &cfg.vision,
            vision_trainable,
        );
        let projector = Linear::new(
            &(&pg / "multi_modal_projector" / "linear"),
            (cfg.vision.width, cfg.vlm.width),
            true,
            vision_trainable,
        );
        let lm = &pg / "language_model";
        let llm = &lpwe / "paligemma" / "model" / "language_model";
        let embed_tokens = param(
            &(&lm / "embed_tokens"),
            "weight",
            &[cfg.vocab_size as i64, cfg.vlm.width as i64],
            Fill::Normal(INIT_STD),
            cfg.vlm_lora.is_none(),
        );
        let vlm = Gemma::new(
            Paths {
                base: &lm,
                lora: &llm,
            },
            &cfg.vlm,
            false,
            cfg.vlm_lora.as_ref(),
        );
        let ex = &pwe / "gemma_expert" / "model";
        let lex = &lpwe / "gemma_expert" / "model";
        let expert = Gemma::new(
            Paths {
                base: &ex,
                lora: &lex,
            },
            &cfg.expert,
            true,
            cfg.expert_lora.as_ref(),
        );
        let (a, we) = (cfg.action_dim, cfg.expert.width);
        let action_in = Linear::new(&(root / "action_in_proj"), (a, we), true, true);
        let action_out = Linear::new(&(root / "action_out_proj"), (we, a), true, true);
        let time_in = Linear::new(&(root / "time_mlp_in"), (we, we), true, true);
        let time_out = Linear::new(&(root / "time_mlp_out"), (we, we), true, true);
        Ok(Self {
            cfg,
            vision,
            projector,
            embed_tokens,
            vlm,
            expert,
            action_in,
            action_out,
            time_in,
            time_out,
        })
    }

    pub fn config(&self) -> &Pi05Config {
        &self.cfg
    }

    fn compute_kind(&self) -> Kind {
        self.vlm.layers[0].q.w.kind()
    }

    fn check(&self, obs: &Pi05Observation) -> Result<i64> {
        let bad = |what: &str, expected: String, got: String| {
            Err(Pi05Error::Input {
                what: what.into(),
                expected,
                got,
            })
        };
        let s = self.cfg.vision.image_size as i64;
        if obs.images.is_empty() || obs.images.len() != obs.image_masks.len() {
            return bad(
                "images",
                "at least one camera, with one mask per camera".into(),
                format!(
                    "{} images, {} masks",
                    obs.images.len(),
                    obs.image_masks.len()
                ),
            );
        }
        let tsize = obs.tokens.size();
        if tsize.len() != 2 || obs.tokens.kind() != Kind::Int64 {
            return bad(
                "tokens",
                "[B, L] int64".into(),
                format!("{tsize:?} {:?}", obs.tokens.kind()),
            );
        }
        let b = tsize[0];
        if obs.token_mask.size() != tsize || obs.token_mask.kind() != Kind::Bool {
            return bad(
                "token_mask",
                format!("{tsize:?} bool"),
                format!("{:?} {:?}", obs.token_mask.size(), obs.token_mask.kind()),
            );
        }
        for (i, (img, m)) in obs.images.iter().zip(&obs.image_masks).enumerate() {
            if img.size() != [b, 3, s, s] {
                return bad(
                    &format!("images[{i}]"),
                    format!("[{b}, 3, {s}, {s}] (preprocessed to the tower's size)"),
                    format!("{:?}", img.size()),
                );
            }
            if m.size() != [b] || m.kind() != Kind::Bool {
                return bad(
                    &format!("image_masks[{i}]"),
                    format!("[{b}] bool"),
                    format!("{:?} {:?}", m.size(), m.kind()),
                );
            }
        }
        let max = self.cfg.vocab_size as i64;
        let (lo, hi) = (
            obs.tokens.min().int64_value(&[]),
            obs.tokens.max().int64_value(&[]),
        );
        if lo < 0 || hi >= max {
            return bad(
                "tokens",
                format!("ids in [0, {max})"),
                format!("ids in [{lo}, {hi}]"),
            );
        }
        Ok(b)
    }

    /// SigLIP alone (after its final LayerNorm): `[B, 3, S, S]` ->
    /// `[B, patches, W_vision]`.
    pub fn vision_features(&self, images: &Tensor) -> Tensor {
        self.vision.forward(images)
    }

    /// SigLIP + projector: `[B, 3, S, S]` -> `[B, patches, W_vlm]`.
    pub fn embed_image(&self, images: &Tensor) -> Tensor {
        self.projector.forward(&self.vision.forward(images))
    }

    /// The prefix: every camera's image tokens, then the prompt's token
    /// embeddings scaled by `sqrt(W_vlm)`; all attend to each other.
    pub fn embed_prefix(&self, obs: &Pi05Observation) -> Result<Prefix> {
        let b = self.check(obs)?;
        let mut embs = Vec::new();
        let mut pads = Vec::new();
        for (img, m) in obs.images.iter().zip(&obs.image_masks) {
            let e = self.embed_image(img);
            let n = e.size()[1];
            pads.push(m.unsqueeze(1).expand([b, n], false));
            embs.push(e);
        }
        let lang = Tensor::embedding(&self.embed_tokens, &obs.tokens, -1, false, false)
            * (self.cfg.vlm.width as f64).sqrt();
        embs.push(lang.to_kind(embs[0].kind()));
        pads.push(obs.token_mask.shallow_clone());
        let embs = Tensor::cat(&embs, 1);
        let pad_masks = Tensor::cat(&pads, 1);
        let att_masks = pad_masks.zeros_like().to_kind(Kind::Bool);
        Ok(Prefix {
            embs,
            pad_masks,
            att_masks,
        })
    }

    /// The suffix: the noisy actions `x_t: [B, H, A]` projected to the
    /// expert's width, and the time condition
    /// `silu(mlp_out(silu(mlp_in(sincos(t)))))` that modulates every
    /// adaRMSNorm of the expert.
    pub fn embed_suffix(&self, x_t: &Tensor, time: &Tensor) -> Result<Suffix> {
        let (h, a) = (self.cfg.action_horizon as i64, self.cfg.action_dim as i64);
        let size = x_t.size();
        if size.len() != 3 || size[1] != h || size[2] != a {
            return Err(Pi05Error::Input {
                what: "noisy actions".into(),
                expected: format!("[B, {h}, {a}]"),
                got: format!("{size:?}"),
            });
        }
        if time.size() != [size[0]] {
            return Err(Pi05Error::Input {
                what: "flow time".into(),
                expected: format!("[{}]", size[0]),
                got: format!("{:?}", time.size()),
            });
        }
        let kind = self.action_in.w.kind();
        let we = self.cfg.expert.width as i64;
        let t = time_embedding(time, we, 4e-3, 4.0).to_kind(kind);
        let cond = self
            .time_out
            .forward(&self.time_in.forward(&t).silu())
            .silu();
        let embs = self.action_in.forward(&x_t.to_kind(kind));
        Ok(Suffix { embs, cond })
    }

    /// The suffix's autoregressive marks `[B, H]`: the first action token
    /// starts a block (so the prefix never sees the suffix), the rest share
    /// it (the actions see each other).
    fn suffix_marks(&self, b: i64, dev: Device) -> Tensor {
        let h = self.cfg.action_horizon as i64;
        let marks = Tensor::zeros([b, h], (Kind::Bool, dev));
        let _ = marks.narrow(1, 0, 1).fill_(1);
        marks
    }

    /// The additive mask `[B, 1, P + H, P + H]` and the positions
    /// `[B, P + H]` of prefix and suffix together.
    fn joint_mask(&self, prefix: &Prefix) -> (Tensor, Tensor) {
        let (b, h) = (prefix.embs.size()[0], self.cfg.action_horizon as i64);
        let dev = prefix.embs.device();
        let pad = Tensor::cat(
            &[
                prefix.pad_masks.shallow_clone(),
                Tensor::ones([b, h], (Kind::Bool, dev)),
            ],
            1,
        );
        let marks = Tensor::cat(
            &[prefix.att_masks.shallow_clone(), self.suffix_marks(b, dev)],
            1,
        );
        let mask = additive(&attention_2d(&pad, &marks));
        let positions = pad.to_kind(Kind::Int64).cumsum(1, Kind::Int64) - 1;
        (mask, positions)
    }

    /// The uncached forward of training: prefix and suffix through every
    /// shared layer together.
    pub fn forward_joint(&self, prefix: &Prefix, suffix: &Suffix) -> Result<JointOutput> {
        let kind = self.compute_kind();
        let (mask, positions) = self.joint_mask(prefix);
        let streams = vec![
            Stream {
                gemma: &self.vlm,
                hidden: prefix.embs.to_kind(kind),
                cond: None,
            },
            Stream {
                gemma: &self.expert,
                hidden: suffix.embs.to_kind(kind),
                cond: Some(&suffix.cond),
            },
        ];
        let mut out = run_stack(streams, &mask, &positions, None)?;
        let suffix_out = out.outputs.pop().unwrap_or_default();
        let prefix_out = out.outputs.pop().unwrap_or_default();
        Ok(JointOutput {
            prefix: prefix_out,
            suffix: suffix_out,
            kvs: out.kvs,
            attention: out.traces,
        })
    }

    fn velocity_from(&self, suffix_out: &Tensor) -> Tensor {
        let h = self.cfg.action_horizon as i64;
        let n = suffix_out.size()[1];
        let out = suffix_out.narrow(1, n - h, h).to_kind(Kind::Float);
        self.action_out
            .forward(&out.to_kind(self.action_out.w.kind()))
            .to_kind(Kind::Float)
    }

    /// The velocity `v(x_t, t)` by the uncached forward: `[B, H, A]`.
    pub fn velocity(&self, prefix: &Prefix, x_t: &Tensor, time: &Tensor) -> Result<Tensor> {
        let suffix = self.embed_suffix(x_t, time)?;
        let out = self.forward_joint(prefix, &suffix)?;
        Ok(self.velocity_from(&out.suffix))
    }

    /// The flow-matching loss per element, `[B, H, A]`: with
    /// `x_t = t * noise + (1 - t) * actions`, the squared error of the
    /// predicted velocity against `noise - actions`. `actions` and `noise`
    /// are `[B, H, A]` (normalised, zero-padded to A), `time: [B]`.
    pub fn loss(
        &self,
        obs: &Pi05Observation,
        actions: &Tensor,
        noise: &Tensor,
        time: &Tensor,
    ) -> Result<Tensor> {
        let (x_t, target) = flow_pair(actions, noise, time)?;
        let prefix = self.embed_prefix(obs)?;
        let v = self.velocity(&prefix, &x_t, time)?;
        Ok((target - v).square())
    }

    /// The mean of [`Pi05Net::loss`], back-propagated into every variable
    /// that needs a gradient (the gradients accumulate, as after
    /// `loss.backward()`); returns the loss. With `gradient_checkpointing`
    /// the forward keeps only each layer's input, and the backward
    /// recomputes one layer at a time from it: the same gradients with the
    /// activation memory of one layer.
    pub fn loss_backward(
        &self,
        obs: &Pi05Observation,
        actions: &Tensor,
        noise: &Tensor,
        time: &Tensor,
    ) -> Result<f64> {
        if !self.cfg.gradient_checkpointing {
            let loss = self.loss(obs, actions, noise, time)?.mean(Kind::Float);
            loss.backward();
            return Ok(loss.double_value(&[]));
        }
        let (x_t, target) = flow_pair(actions, noise, time)?;
        let kind = self.compute_kind();
        // Forward without a graph, keeping each layer's input.
        let (prefix, suffix) = tch::no_grad(|| -> Result<(Prefix, Suffix)> {
            Ok((self.embed_prefix(obs)?, self.embed_suffix(&x_t, time)?))
        })?;
        let (mask, positions) = self.joint_mask(&prefix);
        let mask = mask.to_kind(kind);
        let rot = rope(&positions, self.cfg.vlm.head_dim as i64, kind);
        // The time condition is one leaf for every layer; its gradient
        // sums over them and flows into the time MLP at the end.
        let cond = suffix.cond.detach().set_requires_grad(true);
        let layer = |li: usize, h0: &Tensor, h1: &Tensor| {
            let streams = [
                Stream {
                    gemma: &self.vlm,
                    hidden: h0.shallow_clone(),
                    cond: None,
                },
                Stream {
                    gemma: &self.expert,
                    hidden: h1.shallow_clone(),
                    cond: Some(&cond),
                },
            ];
            shared_layer(li, &streams, &mask, &rot, None).map(|o| o.hidden)
        };
        let depth = self.vlm.layers.len();
        let mut inputs = Vec::with_capacity(depth);
        let (mut h0, mut h1) = (prefix.embs.to_kind(kind), suffix.embs.to_kind(kind));
        for li in 0..depth {
            let out = tch::no_grad(|| layer(li, &h0, &h1))?;
            inputs.push((h0, h1));
            let mut it = out.into_iter();
            h0 = it.next().unwrap_or_default();
            h1 = it.next().unwrap_or_default();
        }
        // The head: final norm, velocity, loss.
        let last = h1.detach().set_requires_grad(true);
        let out = self.expert.norm.forward(&last, Some(&cond))?.0;
        let loss = (target - self.velocity_from(&out))
            .square()
            .mean(Kind::Float);
        loss.backward();
        let mut g0: Option<Tensor> = None;
        let mut g1 = last.grad();
        // Each layer again, with a graph, from its kept input.
        for li in (0..depth).rev() {
            let (i0, i1) = &inputs[li];
            let x0 = i0.detach().set_requires_grad(true);
            let x1 = i1.detach().set_requires_grad(true);
            let out = layer(li, &x0, &x1)?;
            let mut surrogate = (&out[1] * &g1).sum(Kind::Float);
            if let Some(g) = &g0 {
                surrogate = surrogate + (&out[0] * g).sum(Kind::Float);
            }
            surrogate.backward();
            g0 = Some(x0.grad()).filter(Tensor::defined);
            g1 = x1.grad();
        }
        // The embeddings and the time MLP.
        let prefix = self.embed_prefix(obs)?;
        let suffix = self.embed_suffix(&x_t, time)?;
        let mut surrogate = (suffix.embs.to_kind(kind) * &g1).sum(Kind::Float);
        if let Some(g) = &g0 {
            surrogate = surrogate + (prefix.embs.to_kind(kind) * g).sum(Kind::Float);
        }
        let g_cond = cond.grad();
        if g_cond.defined() {
            surrogate = surrogate + (&suffix.cond * g_cond).sum(Kind::Float);
        }
        if surrogate.requires_grad() {
            surrogate.backward();
        }
        Ok(loss.double_value(&[]))
    }

    /// Draws flow times for training, `t = Beta(1.5, 1) * 0.999 + 0.001`
    /// (`[B]`, from libtorch's generator: seed it with `tch::manual_seed`).
    pub fn sample_time(b: i64, device: Device) -> Tensor {
        // Beta(a, 1) by inversion: U^(1 / a).
        let u = Tensor::rand([b], (Kind::Float, device));
        u.pow_tensor_scalar(1.0 / 1.5) * 0.999 + 0.001
    }

    /// Runs the prefix through the VLM alone and keeps every layer's keys
    /// and values.
    pub fn prefix_cache(&self, obs: &Pi05Observation) -> Result<PrefixCache> {
        let prefix = self.embed_prefix(obs)?;
        let mask = additive(&attention_2d(&prefix.pad_masks, &prefix.att_masks));
        let positions = prefix.pad_masks.to_kind(Kind::Int64).cumsum(1, Kind::Int64) - 1;
        let streams = vec![Stream {
            gemma: &self.vlm,
            hidden: prefix.embs.to_kind(self.compute_kind()),
            cond: None,
        }];
        let out = run_stack(streams, &mask, &positions, None)?;
        Ok(PrefixCache {
            layers: out.kvs,
            pad_masks: prefix.pad_masks,
        })
    }

    /// The velocity with the prefix from `cache` (one denoising step: the
    /// expert alone, attending to the cached prefix and to the suffix).
    pub fn velocity_cached(
        &self,
        cache: &PrefixCache,
        x_t: &Tensor,
        time: &Tensor,
    ) -> Result<Tensor> {
        let b = cache.batch();
        if x_t.size().first() != Some(&b) {
            return Err(Pi05Error::Input {
                what: "noisy actions".into(),
                expected: format!("a batch of {b}, the cache's"),
                got: format!("{:?}", x_t.size()),
            });
        }
        let suffix = self.embed_suffix(x_t, time)?;
        let h = self.cfg.action_horizon as i64;
        let dev = x_t.device();
        let p = cache.pad_masks.size()[1];
        let prefix_2d = cache.pad_masks.unsqueeze(1).expand([b, h, p], false);
        let ones = Tensor::ones([b, h], (Kind::Bool, dev));
        let suffix_2d = attention_2d(&ones, &self.suffix_marks(b, dev));
        let mask = additive(&Tensor::cat(&[prefix_2d, suffix_2d], 2));
        let offsets = cache
            .pad_masks
            .to_kind(Kind::Int64)
            .sum_dim_intlist(-1, true, Kind::Int64);
        let positions = offsets + ones.to_kind(Kind::Int64).cumsum(1, Kind::Int64) - 1;
        let streams = vec![Stream {
            gemma: &self.expert,
            hidden: suffix.embs.to_kind(self.compute_kind()),
            cond: Some(&suffix.cond),
        }];
        let out = run_stack(streams, &mask, &positions, Some(&cache.layers))?;
        Ok(self.velocity_from(&out.outputs[0]))
    }

    /// Euler integration of the velocity from `noise` (t = 1) to actions
    /// (t = 0) in `num_steps` steps, with one prefix cache: `[B, H, A]`.
    pub fn sample_with_cache(&self, cache: &PrefixCache, noise: &Tensor) -> Result<Tensor> {
        let b = cache.batch();
        let dev = noise.device();
        // The reference's float32 arithmetic: dt = -1/n, t += dt while t >= -dt/2.
        let dt = -1.0f32 / self.cfg.num_steps as f32;
        let mut t = 1.0f32;
        let mut x = noise.to_kind(Kind::Float);
        while t >= -dt / 2.0 {
            let time = Tensor::full([b], t as f64, (Kind::Float, dev));
            let v = self.velocity_cached(cache, &x, &time)?;
            x = x + v * dt as f64;
            t += dt;
        }
        Ok(x)
    }

    /// Actions for a batch of observations from the given noise `[B, H, A]`.
    pub fn sample(&self, obs: &Pi05Observation, noise: &Tensor) -> Result<Tensor> {
        let cache = self.prefix_cache(obs)?;
        self.sample_with_cache(&cache, noise)
    }

    /// `n` chunks per observation with one prefix forward: `noise` is
    /// `[B * n, H, A]` (observation-major); returns `[B * n, H, A]`.
    pub fn sample_n(&self, obs: &Pi05Observation, n: i64, noise: &Tensor) -> Result<Tensor> {
        let cache = self.prefix_cache(obs)?.repeat(n);
        self.sample_with_cache(&cache, noise)
    }
}
