//! The simulated human: the scripted expert, watching the policy, takes over
//! when it is clearly failing and hands back once the gripper is on track.
//! Its budget fades over training, as a person intervenes less and less.

use expo_core::Action;
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::config::{ConfigError, CubePickConfig};
use crate::cube_pick::CubePickState;
use crate::expert::{Phase, ScriptedExpert};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HumanConfig {
    /// Off: the policy always acts.
    pub enabled: bool,
    /// Ticks without progress after which the human takes over.
    pub patience: u32,
    /// A takeover lasts at least this many ticks.
    pub min_takeover: u32,
    /// Takeovers allowed per episode.
    pub max_takeovers: u32,
    /// Probability that the human watches an episode at the start of training.
    pub initial_budget: f32,
    /// Online steps over which that probability fades linearly to zero.
    pub fade_steps: u64,
    /// Action noise of the human (the expert's noise, in action units).
    pub noise_std: f32,
}

impl Default for HumanConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            patience: 15,
            min_takeover: 6,
            max_takeovers: 2,
            initial_budget: 1.0,
            fade_steps: 6000,
            noise_std: 0.05,
        }
    }
}

impl HumanConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        if !(0.0..=1.0).contains(&self.initial_budget) {
            return Err(ConfigError::Invalid(format!(
                "human.initial_budget must be in [0, 1], got {}",
                self.initial_budget
            )));
        }
        if self.patience == 0 {
            return Err(ConfigError::Invalid(
                "human.patience must be >= 1 tick".into(),
            ));
        }
        Ok(())
    }

    /// Probability that the human watches an episode that starts after
    /// `online_steps` steps of online data.
    pub fn budget(&self, online_steps: u64) -> f32 {
        if !self.enabled || self.fade_steps == 0 {
            return 0.0;
        }
        let left = 1.0 - (online_steps as f32 / self.fade_steps as f32).min(1.0);
        self.initial_budget * left
    }
}

/// How far along the task is, from the privileged state: 0 far away, 1 above
/// the cube, 2 down at grasp height, 3 holding, 4 lifted.
pub fn progress(s: &CubePickState, cfg: &CubePickConfig) -> f32 {
    if s.grasped {
        return 3.0 + (s.tcp.z / cfg.lift_height).clamp(0.0, 1.0);
    }
    let dist = (s.cube_pos.x - s.tcp.x).hypot(s.cube_pos.y - s.tcp.y);
    let mut p = 1.0 - (dist / 0.2).clamp(0.0, 1.0);
    if dist < 0.012 {
        p += 1.0 - ((s.tcp.z - 0.008) / 0.08).clamp(0.0, 1.0);
    }
    p
}

/// Progress must rise by this much to count.
const PROGRESS_EPS: f32 = 0.02;

pub struct SimulatedHuman {
    cfg: HumanConfig,
    expert: ScriptedExpert,
    watching: bool,
    engaged: bool,
    engaged_ticks: u32,
    takeovers: u32,
    best: f32,
    stale: u32,
}

impl SimulatedHuman {
    pub fn new(cfg: HumanConfig, seed: u64) -> Result<Self, ConfigError> {
        cfg.validate()?;
        let expert = ScriptedExpert::new(cfg.noise_std, seed)?;
        Ok(Self {
            cfg,
            expert,
            watching: false,
            engaged: false,
            engaged_ticks: 0,
            takeovers: 0,
            best: f32::NEG_INFINITY,
            stale: 0,
        })
    }

    pub fn config(&self) -> &HumanConfig {
        &self.cfg
    }

    /// Starts an episode; draws whether the human watches it.
    pub fn begin_episode<R: Rng>(&mut self, online_steps: u64, rng: &mut R) {
        let p = self.cfg.budget(online_steps);
        self.watching = p > 0.0 && rng.random::<f32>() < p;
        self.engaged = false;
        self.engaged_ticks = 0;
        self.takeovers = 0;
        self.best = f32::NEG_INFINITY;
        self.stale = 0;
    }

    pub fn watching(&self) -> bool {
        self.watching
    }

    pub fn engaged(&self) -> bool {
        self.engaged
    }

    /// Called every tick before the policy's action is executed: `Some` is the
    /// human's action, which overrides the policy's for this tick.
    pub fn tick(&mut self, s: &CubePickState, cfg: &CubePickConfig) -> Option<Action> {
        if !self.watching {
            return None;
        }
        let p = progress(s, cfg);
        if p > self.best + PROGRESS_EPS {
            self.best = p;
            self.stale = 0;
        } else {
            self.stale += 1;
        }
        if self.engaged {
            let (phase, _) = ScriptedExpert::plan(s, cfg);
            let on_track = matches!(phase, Phase::Descend | Phase::Close | Phase::Lift);
            if self.engaged_ticks >= self.cfg.min_takeover && on_track {
                self.engaged = false;
                self.stale = 0;
                self.best = p;
                return None;
            }
        } else if self.stale >= self.cfg.patience && self.takeovers < self.cfg.max_takeovers {
            self.engaged = true;
            self.engaged_ticks = 0;
            self.takeovers += 1;
        }
        if !self.engaged {
            return None;
        }
        self.engaged_ticks += 1;
        Some(self.expert.act(s, cfg))
    }
}

#[cfg(test)]
mod tests {
    use expo_core::Env;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use crate::cube_pick::CubePick;

    fn cfg() -> CubePickConfig {
        CubePickConfig {
            render: false,
            ..CubePickConfig::default()
        }
    }

    #[test]
    fn budget_fades_linearly_to_zero() {
        let c = HumanConfig::default();
        assert_eq!(c.budget(0), 1.0);
        assert!((c.budget(3000) - 0.5).abs() < 1e-6);
        assert_eq!(c.budget(6000), 0.0);
        assert_eq!(c.budget(60_000), 0.0);
        let off = HumanConfig {
            enabled: false,
            ..c
        };
        assert_eq!(off.budget(0), 0.0);
    }

    #[test]
    fn a_stuck_policy_is_taken_over_until_on_track_within_the_takeover_cap() {
        let mut env = CubePick::new(cfg()).unwrap();
        env.reset(2).unwrap();
        let hc = HumanConfig::default();
        let mut human = SimulatedHuman::new(hc.clone(), 1).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        human.begin_episode(0, &mut rng);
        assert!(human.watching());
        let idle = Action::zeros(5);
        // (tick, progress) at each change of who acts.
        let mut switches = Vec::new();
        let mut was_human = false;
        for t in 0..100 {
            let p = progress(env.state(), env.config());
            let action = human.tick(env.state(), env.config());
            if action.is_some() != was_human {
                switches.push((t, p));
                was_human = action.is_some();
            }
            let tr = env.step(&action.unwrap_or_else(|| idle.clone())).unwrap();
            if tr.terminated || tr.truncated {
                break;
            }
        }
        // The idle policy makes no progress: the human steps in after
        // `patience` ticks, brings the gripper down over the cube, hands back;
        // the same again once, then the cap holds.
        assert_eq!(switches.len(), 4, "{switches:?}");
        assert_eq!(switches[0].0, hc.patience as usize);
        let (take, back) = (switches[0], switches[1]);
        assert!(back.0 - take.0 >= hc.min_takeover as usize);
        assert!(
            back.1 > take.1 + 0.5,
            "no progress during the takeover: {switches:?}"
        );
        assert_eq!(switches[2].0 - switches[1].0, hc.patience as usize);
    }

    #[test]
    fn an_unwatched_episode_is_never_taken_over() {
        let mut env = CubePick::new(cfg()).unwrap();
        env.reset(2).unwrap();
        let mut human = SimulatedHuman::new(HumanConfig::default(), 1).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        human.begin_episode(10_000, &mut rng);
        assert!(!human.watching());
        for _ in 0..40 {
            assert!(human.tick(env.state(), env.config()).is_none());
            env.step(&Action::zeros(5)).unwrap();
        }
    }
}
