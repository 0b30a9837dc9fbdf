//! Built-in simulated tasks. Each task implements [`expo_core::Env`]; physics
//! is rapier3d, images come from a small ray-cast renderer of our own, and a
//! scripted expert with privileged state provides demonstrations (and, later,
//! the simulated human who intervenes).

pub mod config;
pub mod cube_pick;
pub mod expert;
pub mod intervention;
pub mod render;

pub use config::{ConfigError, CubePickConfig};
pub use cube_pick::{is_success, CubePick, CubePickState, SuccessInputs};
pub use expert::{expert_episode, Phase, ScriptedExpert};
pub use intervention::{HandBack, HumanConfig, HumanContext, HumanMode, SimulatedHuman, Watch};

/// Names of the built-in tasks, for the CLI.
pub const TASKS: &[&str] = &["cube-pick"];
