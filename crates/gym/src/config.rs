use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::GymError;

/// Where the bridge script lives in this checkout; `bridge_script` overrides it.
pub const DEFAULT_BRIDGE_SCRIPT: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../../python/expo_gym_bridge.py"
);
/// Overrides the default interpreter (`python3`) when the config names none.
pub const PYTHON_ENV_VAR: &str = "EXPO_FT_PYTHON";

/// One gymnasium env behind the bridge. Relative paths are taken from the
/// working directory of the process that spawns it (the repo root for the
/// `expo-ft` binary). docs/gym-bridge.md has a full example.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GymConfig {
    /// The gymnasium id passed to `gym.make`, e.g. `gym_hil/PandaPickCube-v0`.
    pub env_id: String,
    /// Keyword arguments for `gym.make`, sent as JSON. A table with a
    /// `_target_ = "module:callable"` entry is built in Python by calling it
    /// with the table's other entries (for kwargs that are Python objects).
    #[serde(default)]
    pub kwargs: toml::Table,
    /// Python modules to import before `gym.make`, for the ids they register.
    #[serde(default)]
    pub imports: Vec<String>,
    /// `module:callable`s applied to the made env in order (`env = f(env)`).
    #[serde(default)]
    pub wrappers: Vec<String>,
    /// Control ticks per second; absent, the env's `metadata["render_fps"]`.
    #[serde(default)]
    pub control_hz: Option<f32>,
    /// Observation key path (nested dict keys joined with `/`, e.g.
    /// `pixels/front`) -> camera name. Each must be uint8 HxWx3.
    #[serde(default)]
    pub cameras: BTreeMap<String, String>,
    /// Observation key paths whose float values are concatenated, in this
    /// order and flattened, into proprio. Keys in neither list are dropped.
    #[serde(default)]
    pub state_keys: Vec<String>,
    /// Names of the action dimensions; empty means `action[0]`, `action[1]`, ...
    #[serde(default)]
    pub action_names: Vec<String>,
    /// The info key read as the success flag (`is_success` by gymnasium's
    /// convention; gym-hil says `succeed`). An absent key reads as false.
    #[serde(default = "default_success_key")]
    pub success_key: String,
    /// The Python interpreter; absent, `$EXPO_FT_PYTHON`, else `python3`.
    #[serde(default)]
    pub python: Option<String>,
    /// Put in front of PYTHONPATH (with the bridge script's own folder), e.g. `.deps/gym`.
    #[serde(default)]
    pub pythonpath: Vec<PathBuf>,
    /// Extra environment variables for the child, e.g. `MUJOCO_GL = "egl"`.
    #[serde(default)]
    pub env_vars: BTreeMap<String, String>,
    /// Seconds `make` may take (imports, assets, a GL context).
    #[serde(default = "default_make_timeout")]
    pub make_timeout_s: f64,
    /// Seconds one `reset` may take.
    #[serde(default = "default_step_timeout")]
    pub reset_timeout_s: f64,
    /// Seconds one `step` may take.
    #[serde(default = "default_step_timeout")]
    pub step_timeout_s: f64,
    /// Copy the child's stderr (its logs and warnings) to ours, `[gym] `-prefixed.
    #[serde(default = "default_true")]
    pub forward_stderr: bool,
    /// The bridge script; absent, [`DEFAULT_BRIDGE_SCRIPT`].
    #[serde(default)]
    pub bridge_script: Option<PathBuf>,
}

fn default_success_key() -> String {
    "is_success".to_string()
}

fn default_make_timeout() -> f64 {
    30.0
}

fn default_step_timeout() -> f64 {
    10.0
}

fn default_true() -> bool {
    true
}

/// The request deadlines, checked once.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Timeouts {
    pub make: Duration,
    pub reset: Duration,
    pub step: Duration,
}

impl GymConfig {
    /// A config with every default, for `env_id`.
    pub fn new(env_id: impl Into<String>) -> Self {
        Self {
            env_id: env_id.into(),
            kwargs: toml::Table::new(),
            imports: Vec::new(),
            wrappers: Vec::new(),
            control_hz: None,
            cameras: BTreeMap::new(),
            state_keys: Vec::new(),
            action_names: Vec::new(),
            success_key: default_success_key(),
            python: None,
            pythonpath: Vec::new(),
            env_vars: BTreeMap::new(),
            make_timeout_s: default_make_timeout(),
            reset_timeout_s: default_step_timeout(),
            step_timeout_s: default_step_timeout(),
            forward_stderr: true,
            bridge_script: None,
        }
    }

    pub fn from_toml_str(text: &str) -> Result<Self, GymError> {
        let cfg: Self = toml::from_str(text).map_err(|e| GymError::Config(e.to_string()))?;
        cfg.timeouts()?;
        Ok(cfg)
    }

    /// The interpreter to run: the config's, else `$EXPO_FT_PYTHON`, else `python3`.
    pub fn python_executable(&self) -> String {
        self.python
            .clone()
            .or_else(|| std::env::var(PYTHON_ENV_VAR).ok().filter(|p| !p.is_empty()))
            .unwrap_or_else(|| "python3".to_string())
    }

    pub fn bridge_script_path(&self) -> PathBuf {
        self.bridge_script.clone().unwrap_or_else(|| {
            // Canonical, so tracebacks show python/expo_gym_bridge.py, not crates/gym/../../.
            std::fs::canonicalize(DEFAULT_BRIDGE_SCRIPT)
                .unwrap_or_else(|_| PathBuf::from(DEFAULT_BRIDGE_SCRIPT))
        })
    }

    pub(crate) fn timeouts(&self) -> Result<Timeouts, GymError> {
        let seconds = |name: &str, s: f64| {
            Duration::try_from_secs_f64(s)
                .ok()
                .filter(|d| !d.is_zero() && *d <= Duration::from_secs(86_400))
                .ok_or_else(|| {
                    GymError::Config(format!("{name} = {s}, expected seconds in (0, 86400]"))
                })
        };
        Ok(Timeouts {
            make: seconds("make_timeout_s", self.make_timeout_s)?,
            reset: seconds("reset_timeout_s", self.reset_timeout_s)?,
            step: seconds("step_timeout_s", self.step_timeout_s)?,
        })
    }

    /// Checks what can be checked before Python runs.
    pub(crate) fn validate(&self) -> Result<Timeouts, GymError> {
        if self.env_id.trim().is_empty() {
            return Err(GymError::Config("env_id is empty".into()));
        }
        if let Some(hz) = self.control_hz {
            if !(hz.is_finite() && hz > 0.0) {
                return Err(GymError::Config(format!(
                    "control_hz = {hz}, expected a positive number"
                )));
            }
        }
        let mut names: Vec<&String> = self.cameras.values().collect();
        names.sort();
        if let Some(pair) = names.windows(2).find(|w| w[0] == w[1]) {
            return Err(GymError::Config(format!(
                "camera name '{}' is mapped from two observation keys",
                pair[0]
            )));
        }
        self.timeouts()
    }

    /// The kwargs as the JSON the `make` request carries.
    pub(crate) fn kwargs_json(&self) -> Result<serde_json::Value, GymError> {
        serde_json::to_value(&self.kwargs)
            .map_err(|e| GymError::Config(format!("kwargs cannot be sent as JSON: {e}")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_toml_config_parses_with_defaults_and_nested_kwargs() {
        let cfg = GymConfig::from_toml_str(
            r#"
            env_id = "gym_hil/PandaPickCube-v0"
            imports = ["gym_hil"]
            success_key = "succeed"
            state_keys = ["agent_pos"]
            [cameras]
            "pixels/front" = "front"
            "pixels/wrist" = "wrist"
            [kwargs]
            image_obs = true
            render_spec = { _target_ = "gym_hil:GymRenderingSpec", height = 64, width = 64 }
            "#,
        )
        .unwrap();
        assert_eq!(cfg.cameras["pixels/wrist"], "wrist");
        assert_eq!(cfg.step_timeout_s, 10.0);
        assert_eq!(cfg.make_timeout_s, 30.0);
        assert!(cfg.forward_stderr);
        let kwargs = cfg.kwargs_json().unwrap();
        assert_eq!(kwargs["render_spec"]["height"], 64);
        assert_eq!(kwargs["image_obs"], true);
    }

    #[test]
    fn unknown_fields_and_bad_timeouts_are_refused() {
        let err = GymConfig::from_toml_str("env_id = \"X-v0\"\ncamera = {}\n").unwrap_err();
        assert!(err.to_string().contains("unknown field `camera`"), "{err}");
        let err =
            GymConfig::from_toml_str("env_id = \"X-v0\"\nstep_timeout_s = -1.0\n").unwrap_err();
        assert!(err.to_string().contains("step_timeout_s = -1"), "{err}");
    }

    #[test]
    fn two_keys_for_one_camera_are_refused() {
        let mut cfg = GymConfig::new("X-v0");
        cfg.cameras.insert("a".into(), "front".into());
        cfg.cameras.insert("b".into(), "front".into());
        let err = cfg.validate().unwrap_err();
        assert!(err.to_string().contains("'front'"), "{err}");
    }
}
