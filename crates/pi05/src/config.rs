//! Sizes of pi0.5's three transformers, LoRA settings, and the presets.
//!
//! pi0.5 = a SigLIP vision tower whose patch tokens a linear projector maps
//! into PaliGemma's Gemma ("the VLM", the prefix: images + prompt), and a
//! smaller Gemma ("the action expert", the suffix: noisy action tokens)
//! that shares every attention layer with the VLM: one attention over both
//! experts' tokens, each expert with its own weights. The two Gemmas
//! therefore need the same depth, head count, KV-head count and head size.

use serde::{Deserialize, Serialize};

use crate::Pi05Error;

/// One Gemma decoder stack (openpi's `gemma.Config`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GemmaConfig {
    pub width: usize,
    pub depth: usize,
    pub mlp_dim: usize,
    pub num_heads: usize,
    pub num_kv_heads: usize,
    pub head_dim: usize,
}

impl GemmaConfig {
    /// PaliGemma's Gemma 2B (`gemma_2b`).
    pub fn gemma_2b() -> Self {
        Self {
            width: 2048,
            depth: 18,
            mlp_dim: 16_384,
            num_heads: 8,
            num_kv_heads: 1,
            head_dim: 256,
        }
    }

    /// The action expert, Gemma 300M (`gemma_300m`).
    pub fn gemma_300m() -> Self {
        Self {
            width: 1024,
            depth: 18,
            mlp_dim: 4096,
            num_heads: 8,
            num_kv_heads: 1,
            head_dim: 256,
        }
    }
}

/// The SigLIP vision tower (no pooling head, as in PaliGemma).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SiglipConfig {
    /// Square input side in pixels.
    pub image_size: usize,
    pub patch_size: usize,
    pub width: usize,
    pub depth: usize,
    pub mlp_dim: usize,
    pub num_heads: usize,
}

impl SiglipConfig {
    /// So400m/14 at 224 x 224 (256 tokens per image), as PaliGemma uses it.
    pub fn so400m() -> Self {
        Self {
            image_size: 224,
            patch_size: 14,
            width: 1152,
            depth: 27,
            mlp_dim: 4304,
            num_heads: 16,
        }
    }

    /// Tokens per image.
    pub fn num_patches(&self) -> usize {
        (self.image_size / self.patch_size).pow(2)
    }
}

/// Low-rank adapters on one Gemma's attention (q, k, v, o) and feed-forward
/// (gate, up, down) weights: `W x + (alpha / rank) * B A x`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoraConfig {
    pub rank: usize,
    pub alpha: f64,
    /// `B = 0` at the start (the adapted model starts as the loaded one);
    /// `false` draws B like A, N(0, 0.01^2), as openpi's JAX LoRA does.
    #[serde(default = "yes")]
    pub zero_init_b: bool,
}

fn yes() -> bool {
    true
}

impl LoraConfig {
    /// `alpha / rank`.
    pub fn scale(&self) -> f64 {
        self.alpha / self.rank as f64
    }
}

/// The whole model. In TOML, fields left out keep [`Pi05Config::pi05`]'s
/// values (a nested `vision`, `vlm` or `expert` table is given whole),
/// except the two LoRA tables: one left out means no LoRA on that Gemma
/// (TOML has no "none" to write).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Pi05Config {
    pub vision: SiglipConfig,
    /// PaliGemma's language model (the prefix).
    pub vlm: GemmaConfig,
    /// The action expert (the suffix).
    pub expert: GemmaConfig,
    /// Vocabulary of the VLM's token embedding.
    pub vocab_size: usize,
    /// Action dimension the model works in (robot actions are zero-padded
    /// up to it; 32 in the public checkpoints).
    pub action_dim: usize,
    /// Actions per chunk, `H` (50 in the public checkpoints).
    pub action_horizon: usize,
    /// Prompt tokens (pi0.5: 200; the state is in the prompt).
    pub max_token_len: usize,
    /// Euler steps from noise (t = 1) to actions (t = 0).
    pub num_steps: usize,
    /// LoRA on the VLM (openpi: rank 16, alpha 16); `None` trains it fully.
    #[serde(default)]
    pub vlm_lora: Option<LoraConfig>,
    /// LoRA on the expert (openpi: rank 32, alpha 32).
    #[serde(default)]
    pub expert_lora: Option<LoraConfig>,
    /// Keep the vision tower and projector fixed during finetuning.
    pub freeze_vision: bool,
    /// Training keeps one hidden state per layer and recomputes each layer
    /// during the backward pass (about a third more compute, activation
    /// memory of one layer instead of all).
    pub gradient_checkpointing: bool,
}

impl Default for Pi05Config {
    fn default() -> Self {
        Self::pi05()
    }
}

impl Pi05Config {
    /// The public pi0.5 checkpoints (`pi05_base` and its finetunes), with
    /// openpi's LoRA variants (`gemma_2b_lora`, `gemma_300m_lora`) and a
    /// frozen vision tower.
    pub fn pi05() -> Self {
        Self {
            vision: SiglipConfig::so400m(),
            vlm: GemmaConfig::gemma_2b(),
            expert: GemmaConfig::gemma_300m(),
            vocab_size: 257_152,
            action_dim: 32,
            action_horizon: 50,
            max_token_len: 200,
            num_steps: 10,
            vlm_lora: Some(LoraConfig {
                rank: 16,
                alpha: 16.0,
                zero_init_b: true,
            }),
            expert_lora: Some(LoraConfig {
                rank: 32,
                alpha: 32.0,
                zero_init_b: true,
            }),
            freeze_vision: true,
            gradient_checkpointing: true,
        }
    }

    /// The tiny configuration of the tests and of the golden data in
    /// `tests/data/` (random weights; see its README): every code path of
    /// the full model at a few hundred kilobytes.
    pub fn tiny() -> Self {
        Self {
            vision: SiglipConfig {
                image_size: 56,
                patch_size: 14,
                width: 32,
                depth: 2,
                mlp_dim: 64,
                num_heads: 4,
            },
            vlm: GemmaConfig {
                width: 64,
                depth: 2,
                mlp_dim: 128,
                num_heads: 8,
                num_kv_heads: 1,
                head_dim: 16,
            },
            expert: GemmaConfig {
                width: 32,
                depth: 2,
                mlp_dim: 64,
                num_heads: 8,
                num_kv_heads: 1,
                head_dim: 16,
            },
            vocab_size: 300,
            action_dim: 8,
            action_horizon: 5,
            max_token_len: 12,
            num_steps: 10,
            vlm_lora: None,
            expert_lora: None,
            freeze_vision: false,
            gradient_checkpointing: false,
        }
    }

    pub fn validate(&self) -> Result<(), Pi05Error> {
        let bad = |m: String| Err(Pi05Error::Config(m));
        let (v, e) = (&self.vlm, &self.expert);
        for (name, g) in [("vlm", v), ("expert", e)] {
            if g.width == 0 || g.depth == 0 || g.mlp_dim == 0 || g.num_heads == 0 {
                return bad(format!(
                    "{name}: width, depth, mlp_dim and num_heads must be >= 1"
                ));
            }
            if g.num_kv_heads == 0 || !g.num_heads.is_multiple_of(g.num_kv_heads) {
                return bad(format!(
                    "{name}: num_heads ({}) must be a multiple of num_kv_heads ({})",
                    g.num_heads, g.num_kv_heads
                ));
            }
            if g.head_dim == 0 || !g.head_dim.is_multiple_of(2) {
                return bad(format!(
                    "{name}: head_dim must be even for rotary positions, got {}",
                    g.head_dim
                ));
            }
        }
        if v.depth != e.depth
            || v.num_heads != e.num_heads
            || v.num_kv_heads != e.num_kv_heads
            || v.head_dim != e.head_dim
        {
            return bad(format!(
                "the VLM and the action expert share every attention layer, so they need the same \
                 depth, num_heads, num_kv_heads and head_dim: vlm {}/{}/{}/{}, expert {}/{}/{}/{}",
                v.depth,
                v.num_heads,
                v.num_kv_heads,
                v.head_dim,
                e.depth,
                e.num_heads,
                e.num_kv_heads,
                e.head_dim
            ));
        }
        if !e.width.is_multiple_of(2) {
            return bad(format!(
                "expert.width must be even (sine-cosine time embedding), got {}",
                e.width
            ));
        }
        let s = &self.vision;
        if s.patch_size == 0 || !s.image_size.is_multiple_of(s.patch_size) || s.image_size == 0 {
            return bad(format!(
                "vision.image_size ({}) must be a positive multiple of vision.patch_size ({})",
                s.image_size, s.patch_size
            ));
        }
        if s.num_heads == 0 || !s.width.is_multiple_of(s.num_heads) {
            return bad(format!(
                "vision.width ({}) must be a multiple of vision.num_heads ({})",
                s.width, s.num_heads
            ));
        }
        if self.vocab_size == 0 || self.action_dim == 0 || self.action_horizon == 0 {
            return bad("vocab_size, action_dim and action_horizon must be >= 1".into());
        }
        if self.num_steps == 0 {
            return bad("num_steps must be >= 1".into());
        }
        for (name, lora) in [
            ("vlm_lora", &self.vlm_lora),
            ("expert_lora", &self.expert_lora),
        ] {
            if let Some(l) = lora {
                if l.rank == 0 || !(l.alpha.is_finite() && l.alpha > 0.0) {
                    return bad(format!(
                        "{name}: rank must be >= 1 and alpha finite and > 0, got rank {} alpha {}",
                        l.rank, l.alpha
                    ));
                }
            }
        }
        Ok(())
    }
}
