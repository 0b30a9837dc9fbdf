//! Any gymnasium environment as an [`expo_core::Env`].
//!
//! The env runs in a Python child (`python/expo_gym_bridge.py`) that speaks
//! a small framed binary protocol over its stdin/stdout ([`protocol`]; the
//! full description is in docs/gym-bridge.md). Rust never embeds Python:
//! a crash, a hang or a stray print on the Python side becomes an error that
//! names the request, the exit status and the child's last stderr lines,
//! instead of taking the learner down with it.
//!
//! ```no_run
//! use expo_core::{Action, Env};
//! use expo_gym::{GymConfig, GymEnv};
//!
//! let cfg = GymConfig::from_toml_str(r#"
//!     env_id = "gym_hil/PandaPickCube-v0"
//!     imports = ["gym_hil"]
//!     pythonpath = [".deps/gym-hil"]
//!     success_key = "succeed"
//!     state_keys = ["agent_pos"]
//!     cameras = { "pixels/front" = "front", "pixels/wrist" = "wrist" }
//!     kwargs = { image_obs = true, reset_delay_seconds = 0.0 }
//!     env_vars = { MUJOCO_GL = "egl" }
//! "#)?;
//! let mut env = GymEnv::spawn(&cfg)?;
//! let obs = env.reset(0)?;
//! let step = env.step(&Action::zeros(env.action_spec().dim()))?;
//!
//! // What the bridge costs per step, against the env stepped in Python alone:
//! let report = expo_gym::bridge_overhead(&cfg, 200)?;
//! println!("{report}");
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

mod bench;
mod child;
mod config;
mod env;
mod error;
pub mod protocol;

pub use bench::{bridge_overhead, Report};
pub use config::{GymConfig, DEFAULT_BRIDGE_SCRIPT, PYTHON_ENV_VAR};
pub use env::GymEnv;
pub use error::GymError;
