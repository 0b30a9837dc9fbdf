//! Learning algorithms on tch.

pub mod adam;
pub mod agent;
pub mod augment;
pub mod expo_ft;
pub mod sac;
pub mod weights;

pub use agent::{optimizer_tensors, Agent, FrozenBase, Metrics, Policy, Published, Sampler};
pub use sac::{Algorithm, SacAgent, SacConfig, SacPolicy};

use thiserror::Error;

#[derive(Debug, Error)]
#[non_exhaustive]
pub enum AgentError {
    #[error("invalid agent config: {0}")]
    Config(String),
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    #[error(transparent)]
    Nets(#[from] expo_nets::NetsError),
    #[error(transparent)]
    Torch(#[from] tch::TchError),
    #[error(transparent)]
    Buffer(#[from] expo_replay::BufferError),
    #[error(transparent)]
    Spec(#[from] expo_core::SpecError),
    /// A collective of data-parallel learning failed (a rank gone, a
    /// timeout).
    #[error(transparent)]
    Dist(#[from] expo_dist::DistError),
    /// The networks produced NaN or infinite values where a robot would
    /// act on them (a diverged run, a damaged checkpoint): nothing is sent.
    #[error("non-finite output: {0}")]
    NonFinite(String),
}

/// Serialises the unit tests that seed or draw from libtorch's one global
/// generator: run in parallel, one test's `manual_seed` can land between
/// another's draws and make two "independent" draws equal.
#[cfg(test)]
pub(crate) fn torch_rng_lock() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}
