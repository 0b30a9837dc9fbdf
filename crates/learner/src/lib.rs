//! The learner: the training loop, evaluation, checkpoints and metrics.

pub mod actor;
pub mod checkpoint;
pub mod config;
pub mod dist;
pub mod metrics;
pub mod plot;
pub mod sampling;
pub mod state;
pub mod streams;
pub mod suite;
pub mod task;
pub mod tensorboard;
pub mod train;
mod updater;

pub use config::{Schedule, TrainConfig};
pub use train::{
    evaluate, quarantine_damaged, write_curves, write_tensorboard, EvalOutcome, Limits,
    TrainSummary, Trainer,
};

use thiserror::Error;

#[derive(Debug, Error)]
#[non_exhaustive]
pub enum LearnerError {
    #[error("config: {0}")]
    Config(String),
    #[error("{what}: {source}")]
    Io {
        what: String,
        source: std::io::Error,
    },
    #[error("link to the learner: {0}")]
    Link(String),
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    #[error(transparent)]
    Agent(#[from] expo_algos::AgentError),
    #[error(transparent)]
    Env(#[from] expo_core::EnvError),
    #[error(transparent)]
    Sim(#[from] expo_sim::ConfigError),
    #[error(transparent)]
    Store(#[from] expo_replay::StoreError),
    #[error(transparent)]
    Buffer(#[from] expo_replay::BufferError),
    #[error(transparent)]
    Hil(#[from] expo_hil::HilError),
}

/// A collective of a data-parallel run failed (through the agent's error,
/// where the optimisers' own collectives report theirs too).
impl From<expo_dist::DistError> for LearnerError {
    fn from(e: expo_dist::DistError) -> Self {
        Self::Agent(e.into())
    }
}

impl LearnerError {
    /// The replay holds an episode file damaged past a torn write (see
    /// [`train::quarantine_damaged`] for the way forward).
    pub fn is_damaged_episode(&self) -> bool {
        matches!(
            self,
            Self::Store(expo_replay::StoreError::Corrupt { .. })
                | Self::Buffer(expo_replay::BufferError::Store(
                    expo_replay::StoreError::Corrupt { .. }
                ))
        )
    }
}
