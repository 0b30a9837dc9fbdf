//! pi0.5 on tch: the vision-language-action model the EXPO-FT paper
//! finetunes, as a base policy for expo-ft.
//!
//! - [`config`]: sizes of the three transformers (SigLIP, the PaliGemma
//!   Gemma, the Gemma action expert), presets, LoRA settings.
//! - [`model`]: the model, its flow-matching loss and its sampler with a
//!   prefix KV cache shared by many samples.
//! - [`load`]: the safetensors layouts of openpi's PyTorch port and of
//!   LeRobot's `pi05` policy, with errors naming every missing, unexpected
//!   or misshapen key.
//! - [`tokenizer`]: the PaliGemma SentencePiece tokenizer and pi0.5's prompt
//!   with the discretised state.
//! - [`norm`]: `norm_stats.json` and quantile normalisation.
//! - [`policy`]: pi0.5 as EXPO-FT's base policy: env observations and
//!   actions to the model's inputs and back.

pub mod config;
pub mod load;
pub mod model;
pub mod norm;
pub mod policy;
pub mod tokenizer;

pub use config::{GemmaConfig, LoraConfig, Pi05Config, SiglipConfig};
pub use model::{JointOutput, Pi05, Pi05Observation, PrefixCache};

/// What can go wrong building, loading or running pi0.5.
#[derive(Debug, thiserror::Error)]
pub enum Pi05Error {
    /// A config field is out of range or inconsistent with another.
    #[error("pi0.5 config: {0}")]
    Config(String),
    /// An input tensor does not have the documented shape or kind.
    #[error("pi0.5 input `{what}`: expected {expected}, got {got}")]
    Input {
        what: String,
        expected: String,
        got: String,
    },
    /// A checkpoint does not fit the model: every missing, unexpected and
    /// misshapen key is listed.
    #[error("checkpoint {path}: {problems}")]
    Checkpoint { path: String, problems: String },
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: {reason}")]
    Parse { path: String, reason: String },
    #[error(transparent)]
    Tokenizer(#[from] tokenizer::TokenizerError),
    /// libtorch refused an operation whose inputs this crate had not validated.
    #[error(transparent)]
    Torch(#[from] tch::TchError),
}

pub type Result<T, E = Pi05Error> = std::result::Result<T, E>;
