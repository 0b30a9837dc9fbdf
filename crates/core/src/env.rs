//! The one trait simulators and real robots both implement.

use thiserror::Error;

use crate::{Action, ActionSpec, Observation, ObservationSpec, SpecError};

/// What one step returns.
#[derive(Clone, Debug, PartialEq)]
pub struct Transition {
    pub observation: Observation,
    pub reward: f32,
    /// The episode ended by the task (success or irrecoverable failure).
    pub terminated: bool,
    /// The episode ended by the time limit.
    pub truncated: bool,
    pub success: bool,
}

#[derive(Debug, Error)]
#[non_exhaustive]
pub enum EnvError {
    #[error(transparent)]
    Spec(#[from] SpecError),
    #[error("step called before reset (or after the episode ended); call reset(seed) first")]
    NotReset,
    #[error("env backend failed: {0}")]
    Backend(String),
    /// The safety layer refused the action (or the e-stop is engaged).
    #[error("unsafe action refused: {0}")]
    Unsafe(String),
}

/// A seeded, steppable environment. The control loop never knows whether it
/// drives a simulator or a robot.
pub trait Env {
    fn observation_spec(&self) -> &ObservationSpec;
    fn action_spec(&self) -> &ActionSpec;
    /// Control ticks per second.
    fn control_hz(&self) -> f32;
    /// Starts an episode. The same seed gives the same episode, bit for bit (for sims).
    fn reset(&mut self, seed: u64) -> Result<Observation, EnvError>;
    /// Executes one action. Wrong-length and non-finite actions are errors;
    /// finite values outside the bounds are clamped.
    fn step(&mut self, action: &Action) -> Result<Transition, EnvError>;
    /// The simulator itself, for code that reads its privileged state (the
    /// scripted expert, task progress); `None` for robots and bridges.
    fn sim(&self) -> Option<&dyn std::any::Any> {
        None
    }
}

impl<E: Env + ?Sized> Env for Box<E> {
    fn observation_spec(&self) -> &ObservationSpec {
        (**self).observation_spec()
    }
    fn action_spec(&self) -> &ActionSpec {
        (**self).action_spec()
    }
    fn control_hz(&self) -> f32 {
        (**self).control_hz()
    }
    fn reset(&mut self, seed: u64) -> Result<Observation, EnvError> {
        (**self).reset(seed)
    }
    fn step(&mut self, action: &Action) -> Result<Transition, EnvError> {
        (**self).step(action)
    }
    fn sim(&self) -> Option<&dyn std::any::Any> {
        (**self).sim()
    }
}
