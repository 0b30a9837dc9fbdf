//! Built-in simulated tasks. Each task implements [`expo_core::Env`]; physics
//! is rapier3d, images come from a small ray-cast renderer of our own, and a
//! scripted expert with privileged state provides demonstrations (and, later,
//! the simulated human who intervenes).

pub mod config;
pub mod cube_pick;
pub mod expert;
pub mod insert;
pub mod intervention;
pub mod pool_shot;
pub mod render;
pub mod task;

pub use config::{ConfigError, CubePickConfig, SideCamera};
pub use cube_pick::{is_success, CubePick, CubePickState, SuccessInputs};
pub use expert::{CubePickExpert, Phase};
pub use insert::{Insert, InsertConfig, InsertState};
pub use intervention::{
    HandBack, HumanConfig, HumanContext, HumanMode, SimulatedHuman, Trigger, Watch,
};
pub use pool_shot::{pool_success, PoolShot, PoolShotConfig, PoolState};
pub use task::{expert_episode, scripted, ExpertPlan, ScriptedExpert, ScriptedTask};

/// Names of the built-in tasks, for the CLI.
pub const TASKS: &[&str] = &["cube-pick", "insert", "pool-shot"];
