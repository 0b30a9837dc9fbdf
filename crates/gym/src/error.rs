use std::path::PathBuf;
use std::time::Duration;

use expo_core::{EnvError, SpecError};
use thiserror::Error;

/// What can go wrong between Rust and the Python side. Each message says
/// which request was in flight and, where the child died or hung, ends with
/// the last lines it wrote to stderr (where its traceback usually is).
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum GymError {
    #[error("invalid gym config: {0}")]
    Config(String),
    #[error("could not start `{python} {}`: {source} (set `python` in the config or EXPO_FT_PYTHON)", .script.display())]
    Spawn {
        python: String,
        script: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("the python side exited ({status}) during `{request}`{}", stderr_tail(.stderr))]
    Crashed {
        request: &'static str,
        /// The exit status as the OS reports it (`exit status: 3`, `signal: 9 (SIGKILL)`).
        status: String,
        /// The exit code, when it exited rather than being killed by a signal.
        code: Option<i32>,
        stderr: String,
    },
    #[error("the python side did not answer `{request}` within {:.1} s, so it was killed{}", .timeout.as_secs_f64(), stderr_tail(.stderr))]
    Timeout {
        request: &'static str,
        timeout: Duration,
        stderr: String,
    },
    /// The env (or the bridge) raised; the child is alive and can take the next request.
    #[error("the python side failed on `{request}`: {message}{}", traceback_tail(.traceback))]
    Remote {
        request: &'static str,
        message: String,
        traceback: String,
    },
    #[error("bad reply from the python side to `{request}`: {detail}; it was killed{}", stderr_tail(.stderr))]
    Protocol {
        request: &'static str,
        detail: String,
        stderr: String,
    },
    /// The env's observation or action space does not fit the config (or expo's types).
    #[error("the env does not fit the config: {0}")]
    Mapping(String),
    #[error(transparent)]
    Spec(#[from] SpecError),
    #[error("step called before reset (or after the episode ended); call reset(seed) first")]
    NotReset,
    #[error("the python side is gone (earlier: {0}); spawn a new GymEnv")]
    Gone(String),
}

fn stderr_tail(stderr: &str) -> String {
    if stderr.trim().is_empty() {
        "; it wrote nothing to stderr".to_string()
    } else {
        format!("; last lines of its stderr:\n{}", stderr.trim_end())
    }
}

fn traceback_tail(traceback: &str) -> String {
    if traceback.trim().is_empty() {
        String::new()
    } else {
        format!("\n{}", traceback.trim_end())
    }
}

impl From<GymError> for EnvError {
    fn from(err: GymError) -> Self {
        match err {
            GymError::Spec(e) => EnvError::Spec(e),
            GymError::NotReset => EnvError::NotReset,
            other => EnvError::Backend(other.to_string()),
        }
    }
}
