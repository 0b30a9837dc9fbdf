//! Human-in-the-loop edges: what a person at the robot touches.
//!
//! - [`device`]: the [`Device`] trait (per control tick: engaged or not, a
//!   Cartesian twist and gripper command, label and e-stop buttons), the
//!   config-driven mapping from raw axes and buttons, and the map from a
//!   device command to the env's action vector;
//! - [`spacemouse`], [`gamepad`], [`keyboard`]: the hardware devices (Linux
//!   hidraw, the joystick API, the terminal), each readable from a recorded
//!   stream as well ([`source::Replay`]);
//! - [`safety`]: the clamps every action passes, and [`safety::SafeEnv`].

pub mod device;
pub mod gamepad;
pub mod keyboard;
pub mod safety;
pub mod source;
pub mod spacemouse;

pub use device::{
    ActionMap, Device, DeviceInput, EngageMode, EpisodeStart, Label, MappingConfig, World,
};
pub use safety::{ClampCounts, SafeEnv, Safety, SafetyConfig};

use thiserror::Error;

#[derive(Debug, Error)]
#[non_exhaustive]
pub enum HilError {
    #[error("config: {0}")]
    Config(String),
    #[error("{what}: {source}")]
    Io {
        what: String,
        source: std::io::Error,
    },
    #[error("device not found: {0}")]
    NotFound(String),
    #[error("device {0} disconnected")]
    Disconnected(String),
    #[error("unsafe action: {0}")]
    Unsafe(String),
}
