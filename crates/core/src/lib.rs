//! Core types of expo-ft: what a simulator, a robot, the replay buffer and the
//! learner all speak. Few dependencies on purpose; everything else builds on it.

mod env;
mod error;
mod spec;
mod step;
mod types;

pub use env::{Env, EnvError, Transition};
pub use error::SpecError;
pub use spec::{ActionSpec, CameraSpec, ObservationSpec, MAX_IMAGE_SIDE, MIN_IMAGE_SIDE};
pub use step::{ActorEpisode, Episode, EpisodeKind, EpisodeMeta, Source, StepRecord};
pub use types::{Action, Image, Observation};
