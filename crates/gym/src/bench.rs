//! What the bridge costs per step: the same env stepped through the bridge
//! from Rust, and stepped by the Python side in its own loop.

use std::time::Instant;

use expo_core::Action;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::{GymConfig, GymEnv, GymError};

/// Steps each loop takes before timing starts (imports, caches, first renders).
const WARMUP_STEPS: usize = 10;

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Report {
    pub env_id: String,
    /// Steps in each timed loop (resets at episode ends included in the time).
    pub steps: usize,
    /// Rust -> bridge -> env.step -> observation back in Rust.
    pub bridge_steps_per_s: f64,
    /// env.step in a Python loop, nothing crossing a pipe.
    pub direct_steps_per_s: f64,
    /// 1/bridge - 1/direct: what the pipes, the encoding and the checks add.
    pub overhead_us_per_step: f64,
}

impl std::fmt::Display for Report {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{}: {} steps; through the bridge {:.1} steps/s ({:.0} us/step), in Python directly {:.1} steps/s ({:.0} us/step); overhead {:.0} us/step",
            self.env_id,
            self.steps,
            self.bridge_steps_per_s,
            1e6 / self.bridge_steps_per_s,
            self.direct_steps_per_s,
            1e6 / self.direct_steps_per_s,
            self.overhead_us_per_step
        )
    }
}

/// Measures steps/s through the bridge against the same env stepped in
/// Python directly (timed by the Python side, via a `bench` request). Both
/// loops use uniform random actions within the bounds and reset at episode
/// ends. On a loaded machine run it more than once: the two loops do not
/// run at the same moment.
pub fn bridge_overhead(cfg: &GymConfig, steps: usize) -> Result<Report, GymError> {
    if steps == 0 {
        return Err(GymError::Config(
            "bridge_overhead needs at least one step".into(),
        ));
    }
    let mut env = GymEnv::spawn(cfg)?;
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    bridge_loop(&mut env, &mut rng, WARMUP_STEPS)?;
    let direct_s = env.bench_in_python(steps, 0)?;
    let start = Instant::now();
    bridge_loop(&mut env, &mut rng, steps)?;
    let bridge_s = start.elapsed().as_secs_f64();
    let report = Report {
        env_id: cfg.env_id.clone(),
        steps,
        bridge_steps_per_s: steps as f64 / bridge_s,
        direct_steps_per_s: steps as f64 / direct_s.max(f64::MIN_POSITIVE),
        overhead_us_per_step: (bridge_s - direct_s) / steps as f64 * 1e6,
    };
    env.close()?;
    Ok(report)
}

fn bridge_loop(env: &mut GymEnv, rng: &mut ChaCha8Rng, steps: usize) -> Result<(), GymError> {
    let spec = expo_core::Env::action_spec(env).clone();
    env.try_reset(0)?;
    for _ in 0..steps {
        let action = Action::new(
            spec.low
                .iter()
                .zip(&spec.high)
                .map(|(&lo, &hi)| rng.random_range(lo..=hi))
                .collect(),
        );
        let t = env.try_step(&action)?;
        if t.terminated || t.truncated {
            env.try_reset(0)?;
        }
    }
    Ok(())
}
