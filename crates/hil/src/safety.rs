//! The clamps every action passes before it reaches an [`Env`]: per-
//! dimension bounds, a maximum translational speed, and an end-effector
//! workspace box. [`SafeEnv`] wraps an env so that there is no other way to
//! it: the actor only ever holds the wrapper. Clamp events are counted; an
//! e-stop halts the wrapper, after which no action reaches the env at all.

use expo_core::{Action, ActionSpec, Env, EnvError, Observation, ObservationSpec, Transition};
use serde::{Deserialize, Serialize};

use crate::HilError;

/// The end-effector box.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Workspace {
    /// Indices of the end effector's x, y, z in the proprio vector.
    pub position: [usize; 3],
    pub low: [f32; 3],
    pub high: [f32; 3],
    /// Metres one control tick moves per unit of translation command
    /// (cube-pick: 0.15 m/s at 10 Hz = 0.015).
    pub step_per_unit: f32,
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SafetyConfig {
    /// Per action dimension `[low, high]`, intersected with the env's own
    /// bounds; empty: the env's bounds.
    pub bounds: Vec<[f32; 2]>,
    /// The action dimensions that command x, y, z velocity (needed by
    /// `max_speed` and `workspace`; cube-pick: `[0, 1, 2]`).
    pub translation: Vec<usize>,
    /// Largest norm of the translation command, in action units.
    pub max_speed: Option<f32>,
    pub workspace: Option<Workspace>,
}

impl SafetyConfig {
    /// cube-pick's limits: the task's workspace (+-0.14 m, 0..0.2 m up) and
    /// the env's action bounds; no extra speed limit.
    pub fn cube_pick(workspace_half: f32, step_per_unit: f32) -> Self {
        Self {
            bounds: Vec::new(),
            translation: vec![0, 1, 2],
            max_speed: None,
            workspace: Some(Workspace {
                position: [0, 1, 2],
                low: [-workspace_half, -workspace_half, 0.0],
                high: [workspace_half, workspace_half, 0.2],
                step_per_unit,
            }),
        }
    }
}

/// How often each clamp changed an action.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ClampCounts {
    pub bounds: u64,
    pub speed: u64,
    pub workspace: u64,
}

impl ClampCounts {
    pub fn total(&self) -> u64 {
        self.bounds + self.speed + self.workspace
    }
}

/// The clamps, configured for one env's action space.
#[derive(Clone, Debug)]
pub struct Safety {
    cfg: SafetyConfig,
    low: Vec<f32>,
    high: Vec<f32>,
    counts: ClampCounts,
}

impl Safety {
    pub fn new(cfg: SafetyConfig, spec: &ActionSpec) -> Result<Self, HilError> {
        let n = spec.dim();
        let bad = |m: String| Err(HilError::Config(format!("safety: {m}")));
        if !cfg.bounds.is_empty() && cfg.bounds.len() != n {
            return bad(format!(
                "bounds has {} entries, the env's action has {n} dimensions",
                cfg.bounds.len()
            ));
        }
        let mut low = spec.low.clone();
        let mut high = spec.high.clone();
        for (i, [l, h]) in cfg.bounds.iter().enumerate() {
            if !(l.is_finite() && h.is_finite() && l <= h) {
                return bad(format!(
                    "bounds[{i}] needs finite low <= high, got [{l}, {h}]"
                ));
            }
            low[i] = low[i].max(*l);
            high[i] = high[i].min(*h);
            if low[i] > high[i] {
                return bad(format!(
                    "bounds[{i}] [{l}, {h}] does not overlap the env's [{}, {}]",
                    spec.low[i], spec.high[i]
                ));
            }
        }
        let needs_translation = cfg.max_speed.is_some() || cfg.workspace.is_some();
        if needs_translation && cfg.translation.len() != 3 {
            return bad("max_speed and workspace need translation = [ix, iy, iz]".into());
        }
        for &i in &cfg.translation {
            if i >= n {
                return bad(format!(
                    "translation index {i} is past the action's {n} dims"
                ));
            }
            if !(low[i] <= 0.0 && 0.0 <= high[i]) {
                return bad(format!(
                    "translation dimension {i} must allow 0 (standing still), bounds are [{}, {}]",
                    low[i], high[i]
                ));
            }
        }
        if let Some(s) = cfg.max_speed {
            if !(s.is_finite() && s > 0.0) {
                return bad(format!("max_speed must be > 0, got {s}"));
            }
        }
        if let Some(w) = &cfg.workspace {
            let ok = (0..3)
                .all(|k| w.low[k].is_finite() && w.high[k].is_finite() && w.low[k] < w.high[k]);
            if !(ok && w.step_per_unit.is_finite() && w.step_per_unit > 0.0) {
                return bad("workspace needs finite low < high and step_per_unit > 0".into());
            }
        }
        Ok(Self {
            cfg,
            low,
            high,
            counts: ClampCounts::default(),
        })
    }

    pub fn counts(&self) -> ClampCounts {
        self.counts
    }

    /// The command that may go to the env for `action`, given the current
    /// proprio. A non-finite value is refused (there is no safe guess for
    /// what was meant).
    pub fn filter(&mut self, action: &Action, proprio: &[f32]) -> Result<Action, HilError> {
        let mut a = action.as_slice().to_vec();
        if a.len() != self.low.len() {
            return Err(HilError::Unsafe(format!(
                "action has {} values, expected {}",
                a.len(),
                self.low.len()
            )));
        }
        if let Some((i, v)) = a.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(HilError::Unsafe(format!(
                "action[{i}] is {v}; expected a finite number"
            )));
        }
        let mut hit = false;
        for (i, v) in a.iter_mut().enumerate() {
            let c = v.clamp(self.low[i], self.high[i]);
            hit |= c != *v;
            *v = c;
        }
        self.counts.bounds += u64::from(hit);
        let t = self.cfg.translation.clone();
        if let (Some(max), [ix, iy, iz]) = (self.cfg.max_speed, t.as_slice()) {
            let norm = (a[*ix].powi(2) + a[*iy].powi(2) + a[*iz].powi(2)).sqrt();
            if norm > max {
                let k = max / norm;
                for &i in &t {
                    a[i] *= k;
                }
                self.counts.speed += 1;
            }
        }
        if let Some(w) = &self.cfg.workspace {
            let mut hit = false;
            for (k, &i) in t.iter().enumerate() {
                let Some(&pos) = proprio.get(w.position[k]) else {
                    return Err(HilError::Unsafe(format!(
                        "proprio has {} values; the workspace reads index {}",
                        proprio.len(),
                        w.position[k]
                    )));
                };
                let step = w.step_per_unit;
                // The largest command that keeps the next position in the box
                // (from outside the box: only moves back toward it).
                let up = ((w.high[k] - pos) / step).max(0.0);
                let down = ((w.low[k] - pos) / step).min(0.0);
                let c = a[i].clamp(down, up);
                hit |= c != a[i];
                a[i] = c;
            }
            self.counts.workspace += u64::from(hit);
        }
        Ok(Action::new(a))
    }
}

/// An env behind the clamps. After [`SafeEnv::halt`] (the e-stop) every
/// `step` is refused until the next `reset`.
pub struct SafeEnv<E: Env> {
    env: E,
    safety: Safety,
    proprio: Vec<f32>,
    halted: bool,
}

impl<E: Env> SafeEnv<E> {
    pub fn new(env: E, cfg: SafetyConfig) -> Result<Self, HilError> {
        let safety = Safety::new(cfg, env.action_spec())?;
        Ok(Self {
            env,
            safety,
            proprio: Vec::new(),
            halted: false,
        })
    }

    /// The wrapped env, read-only (a simulator's privileged state).
    pub fn inner(&self) -> &E {
        &self.env
    }

    pub fn counts(&self) -> ClampCounts {
        self.safety.counts()
    }

    /// The e-stop: nothing more reaches the env until the next reset.
    pub fn halt(&mut self) {
        self.halted = true;
    }

    pub fn halted(&self) -> bool {
        self.halted
    }
}

impl<E: Env> Env for SafeEnv<E> {
    fn observation_spec(&self) -> &ObservationSpec {
        self.env.observation_spec()
    }

    fn action_spec(&self) -> &ActionSpec {
        self.env.action_spec()
    }

    fn control_hz(&self) -> f32 {
        self.env.control_hz()
    }

    fn sim(&self) -> Option<&dyn std::any::Any> {
        self.env.sim()
    }

    fn reset(&mut self, seed: u64) -> Result<Observation, EnvError> {
        let obs = self.env.reset(seed)?;
        self.proprio = obs.proprio.clone();
        self.halted = false;
        Ok(obs)
    }

    fn step(&mut self, action: &Action) -> Result<Transition, EnvError> {
        self.step_safe(action).map(|(_, t)| t)
    }
}

impl<E: Env> SafeEnv<E> {
    /// Steps with the clamped action; returns it with the transition (what
    /// was executed is what gets recorded).
    pub fn step_safe(&mut self, action: &Action) -> Result<(Action, Transition), EnvError> {
        if self.halted {
            return Err(EnvError::Unsafe(
                "the e-stop is engaged: no action reaches the env until the next reset".into(),
            ));
        }
        let safe = self
            .safety
            .filter(action, &self.proprio)
            .map_err(|e| EnvError::Unsafe(e.to_string()))?;
        let t = self.env.step(&safe)?;
        self.proprio = t.observation.proprio.clone();
        Ok((safe, t))
    }
}
