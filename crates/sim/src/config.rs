//! Typed configuration of the cube-pick task. Every field has a default; a
//! TOML file overrides any subset, and unknown fields are errors.

use std::path::Path;

use expo_core::{CameraSpec, SpecError};
use serde::{Deserialize, Serialize};
use thiserror::Error;

#[derive(Debug, Error)]
pub enum ConfigError {
    #[error("cannot read config {path}: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("invalid config {path}: {message}")]
    Parse { path: String, message: String },
    #[error("invalid config: {0}")]
    Invalid(String),
    #[error(transparent)]
    Spec(#[from] SpecError),
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CubePickConfig {
    /// Side of both square camera images, in pixels (16..=224).
    pub image_size: u32,
    /// Render the two cameras. Off only for benchmarks and state-only runs;
    /// observations then carry no cameras.
    pub render: bool,
    /// Physics steps per second (rapier integration rate).
    pub physics_hz: u32,
    /// Control ticks per second; each action is held for one tick.
    pub control_hz: u32,
    /// Episode length limit in control ticks (then `truncated`).
    pub time_limit: u32,
    /// Edge length of the cube, metres.
    pub cube_size: f32,
    /// Cube mass, kg.
    pub cube_mass: f32,
    /// Half-extent of the square area (around the origin) where the cube and
    /// the gripper are placed at reset, metres: the paper's "whole workspace".
    pub workspace_half: f32,
    /// Widest finger opening, metres.
    pub max_opening: f32,
    /// End-effector speed at action 1.0, m/s.
    pub max_speed: f32,
    /// Yaw rate at action 1.0, rad/s.
    pub max_yaw_rate: f32,
    /// Finger opening speed at action 1.0, m/s.
    pub max_grip_speed: f32,
    /// Success: the fingertips must rise above this height, metres.
    pub lift_height: f32,
    /// Where the fixed side camera stands and looks.
    pub side_camera: SideCamera,
}

/// The fixed side camera: a pinhole at `eye` looking at `target` (z up),
/// `fov_deg` vertical field of view. Both images are square.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SideCamera {
    /// Camera position, metres (table frame: plate centre at the origin).
    pub eye: [f32; 3],
    /// The point it looks at, metres.
    pub target: [f32; 3],
    /// Vertical field of view, degrees (5..=120).
    pub fov_deg: f32,
}

impl Default for SideCamera {
    fn default() -> Self {
        Self {
            eye: [0.36, -0.48, 0.42],
            target: [0.0, 0.0, 0.05],
            fov_deg: 44.0,
        }
    }
}

impl Default for CubePickConfig {
    fn default() -> Self {
        Self {
            image_size: 64,
            render: true,
            physics_hz: 200,
            control_hz: 10,
            time_limit: 100,
            cube_size: 0.04,
            cube_mass: 0.1,
            workspace_half: 0.14,
            max_opening: 0.08,
            max_speed: 0.15,
            max_yaw_rate: 1.5,
            max_grip_speed: 0.2,
            lift_height: 0.06,
            side_camera: SideCamera::default(),
        }
    }
}

impl CubePickConfig {
    /// Reads a TOML file; fields not given keep their defaults.
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let cfg: Self = read_toml(path)?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn from_toml(text: &str) -> Result<Self, ConfigError> {
        let cfg: Self = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: "<string>".into(),
            message: e.to_string(),
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// The two camera specs (side, wrist) at the configured size.
    pub fn camera_specs(&self) -> Result<Vec<CameraSpec>, SpecError> {
        side_and_wrist(self.image_size)
    }

    pub fn substeps(&self) -> u32 {
        self.physics_hz / self.control_hz
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        self.camera_specs()?;
        let bad = |m: String| Err(ConfigError::Invalid(m));
        if self.control_hz == 0 || self.physics_hz < self.control_hz {
            return bad(format!(
                "physics_hz ({}) must be >= control_hz ({}) > 0",
                self.physics_hz, self.control_hz
            ));
        }
        if !self.physics_hz.is_multiple_of(self.control_hz) {
            return bad(format!(
                "physics_hz ({}) must be a multiple of control_hz ({})",
                self.physics_hz, self.control_hz
            ));
        }
        if self.time_limit == 0 {
            return bad("time_limit must be at least 1 tick".into());
        }
        let positive = [
            ("cube_size", self.cube_size),
            ("cube_mass", self.cube_mass),
            ("workspace_half", self.workspace_half),
            ("max_opening", self.max_opening),
            ("max_speed", self.max_speed),
            ("max_yaw_rate", self.max_yaw_rate),
            ("max_grip_speed", self.max_grip_speed),
            ("lift_height", self.lift_height),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return bad(format!("{name} must be a positive number, got {v}"));
            }
        }
        if self.max_opening <= self.cube_size * 1.5 {
            return bad(format!(
                "max_opening ({}) must exceed 1.5 x cube_size ({}) or no grasp fits",
                self.max_opening, self.cube_size
            ));
        }
        validate_side_camera(&self.side_camera)?;
        if self.workspace_half > 0.2 {
            return bad(format!(
                "workspace_half ({}) must be <= 0.2 m (the table's plate)",
                self.workspace_half
            ));
        }
        Ok(())
    }
}

/// A task config from a TOML file (fields not given keep their defaults;
/// unknown fields are errors); the caller validates it.
pub fn read_toml<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, ConfigError> {
    let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
        path: path.display().to_string(),
        source,
    })?;
    toml::from_str(&text).map_err(|e| ConfigError::Parse {
        path: path.display().to_string(),
        message: e.to_string(),
    })
}

/// The built-in tasks' two square cameras, `side` and `wrist`.
pub fn side_and_wrist(size: u32) -> Result<Vec<CameraSpec>, SpecError> {
    Ok(vec![
        CameraSpec::new("side", size, size)?,
        CameraSpec::new("wrist", size, size)?,
    ])
}

/// The proprio names of a task, with `clock` appended where the task's
/// config asks for the episode clock (insert, pool-shot: `clock = true`).
pub fn proprio_names(names: &[&str], clock: bool) -> Vec<String> {
    let mut out: Vec<String> = names.iter().map(|n| n.to_string()).collect();
    if clock {
        out.push("clock".to_string());
    }
    out
}

/// The episode clock as a proprio entry: `ticks / time_limit`, 0 at reset
/// and 1 at the step that reaches the limit.
pub fn clock(ticks: u32, time_limit: u32) -> f32 {
    ticks as f32 / time_limit.max(1) as f32
}

/// A side camera must be finite, look somewhere other than straight down
/// or up (z is its up), and have a field of view in 5..=120 degrees.
pub fn validate_side_camera(cam: &SideCamera) -> Result<(), ConfigError> {
    let finite = cam.eye.iter().chain(&cam.target).all(|v| v.is_finite());
    let dir: Vec<f32> = (0..3).map(|i| cam.target[i] - cam.eye[i]).collect();
    let horizontal = dir[0].hypot(dir[1]);
    if !(finite && (5.0..=120.0).contains(&cam.fov_deg) && horizontal > 1e-3) {
        return Err(ConfigError::Invalid(format!(
            "side_camera needs finite eye and target, not straight above or below each \
             other, and fov_deg in 5..=120; got {cam:?}"
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_side_camera_that_looks_straight_down_or_has_no_view_is_refused() {
        for cam in [
            "[side_camera]\neye = [0.0, 0.0, 0.5]\ntarget = [0.0, 0.0, 0.0]",
            "[side_camera]\nfov_deg = 0.0",
            "[side_camera]\nfov_deg = nan",
        ] {
            let err = CubePickConfig::from_toml(cam).unwrap_err().to_string();
            assert!(err.contains("side_camera"), "{cam}: {err}");
        }
        let moved = CubePickConfig::from_toml("[side_camera]\nfov_deg = 30.0").unwrap();
        assert_eq!(moved.side_camera.fov_deg, 30.0);
        assert_eq!(moved.side_camera.eye, SideCamera::default().eye);
    }

    #[test]
    fn defaults_are_valid_and_partial_toml_overrides() {
        CubePickConfig::default().validate().unwrap();
        let cfg = CubePickConfig::from_toml("image_size = 96\ntime_limit = 50").unwrap();
        assert_eq!(cfg.image_size, 96);
        assert_eq!(cfg.time_limit, 50);
        assert_eq!(cfg.physics_hz, 200);
    }

    #[test]
    fn shipped_preset_equals_the_defaults() {
        let text = include_str!("../../../configs/cube-pick.toml");
        assert_eq!(
            CubePickConfig::from_toml(text).unwrap(),
            CubePickConfig::default()
        );
    }

    #[test]
    fn unknown_field_is_named() {
        let err = CubePickConfig::from_toml("imagesize = 64").unwrap_err();
        assert!(err.to_string().contains("imagesize"), "{err}");
    }

    #[test]
    fn out_of_range_image_size_is_an_error() {
        let err = CubePickConfig::from_toml("image_size = 256").unwrap_err();
        assert!(err.to_string().contains("256x256"), "{err}");
        assert!(err.to_string().contains("[16, 224]"), "{err}");
    }

    #[test]
    fn inconsistent_rates_are_errors() {
        let err = CubePickConfig::from_toml("physics_hz = 205").unwrap_err();
        assert!(err.to_string().contains("multiple"), "{err}");
    }
}
