//! Which env a run trains on: the built-in cube-pick (default), or any
//! gymnasium env through the bridge (`[gym]` in the config), with its
//! actions normalised to [-1, 1] for the policy and a scripted pick for the
//! demonstrations.

use std::sync::{Arc, Mutex, MutexGuard};

use expo_core::{
    Action, ActionSpec, Env, EnvError, Episode, EpisodeMeta, Observation, ObservationSpec, Source,
    StepRecord, Transition,
};
use expo_gym::{GymConfig, GymEnv};
use expo_sim::{CubePick, Insert, PoolShot, ScriptedTask};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use crate::{LearnerError, TrainConfig};

/// An env the learner and its actor can own on any thread.
pub type BoxEnv = Box<dyn Env + Send>;

/// A gymnasium task: the bridge and the demonstrator.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GymTask {
    /// The bridge (crates/gym; docs/gym-bridge.md).
    pub bridge: GymConfig,
    /// Records the demonstrations; absent on a real robot, whose
    /// demonstrations come from a LeRobotDataset (`demos.lerobot`).
    #[serde(default)]
    pub demo: Option<ScriptedPick>,
}

/// Reach a known object position with the gripper open, close, lift: a
/// demonstrator for pick tasks whose object starts at a known place (gym-
/// hil's PandaPickCube: the cube at (0.5, 0, 0.02)). Actions in the env's
/// own units: `[dx, dy, dz, gripper]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScriptedPick {
    pub target: [f32; 3],
    /// Proprio indices of the tool-centre point's x, y, z.
    pub tcp: [usize; 3],
    /// Metres the tool moves per unit of translation command per tick.
    pub step_m: f32,
    pub gripper_open: f32,
    pub gripper_close: f32,
    /// Ticks to close before lifting.
    #[serde(default = "six")]
    pub close_ticks: u32,
    /// Close when the tool is this near the target (metres).
    #[serde(default = "one_cm")]
    pub reach_tol: f32,
    /// Gaussian noise on the translation command (varied demonstrations).
    #[serde(default)]
    pub noise: f32,
}

fn six() -> u32 {
    6
}

fn one_cm() -> f32 {
    0.01
}

impl ScriptedPick {
    /// One demonstration on `env` (normalised actions), reset with
    /// `meta.seed`; at most `max_steps` steps.
    pub fn episode(
        &self,
        env: &mut Normalized,
        meta: EpisodeMeta,
        noise_seed: u64,
        max_steps: usize,
    ) -> Result<Episode, LearnerError> {
        let noise = Normal::new(0.0f32, self.noise.max(0.0))
            .map_err(|e| LearnerError::Config(format!("gym.demo.noise: {e}")))?;
        let mut rng = ChaCha8Rng::seed_from_u64(noise_seed);
        let mut obs = env.reset(meta.seed)?;
        let mut steps = Vec::new();
        let mut closing = 0u32;
        for _ in 0..max_steps {
            let tcp: Vec<f32> = self
                .tcp
                .iter()
                .map(|&i| obs.proprio.get(i).copied())
                .collect::<Option<_>>()
                .ok_or_else(|| {
                    LearnerError::Config(format!(
                        "gym.demo.tcp {:?} is past the proprio's {} values",
                        self.tcp,
                        obs.proprio.len()
                    ))
                })?;
            let to: Vec<f32> = self.target.iter().zip(&tcp).map(|(t, p)| t - p).collect();
            let distance = to.iter().map(|d| d * d).sum::<f32>().sqrt();
            let mut a: Vec<f32> = if closing == 0 && distance > self.reach_tol {
                to.iter()
                    .map(|d| (d / self.step_m).clamp(-1.0, 1.0) + noise.sample(&mut rng))
                    .chain([self.gripper_open])
                    .collect()
            } else if closing < self.close_ticks {
                closing += 1;
                vec![0.0, 0.0, 0.0, self.gripper_close]
            } else {
                vec![0.0, 0.0, 1.0, self.gripper_close]
            };
            a.truncate(env.action_spec().dim());
            let action = Action::new(env.to_unit(&a));
            let t = env.step(&action)?;
            let done = t.terminated || t.truncated;
            steps.push(StepRecord {
                observation: std::mem::replace(&mut obs, t.observation),
                action,
                source: Source::Demonstration,
                reward: t.reward,
                terminated: t.terminated,
                truncated: t.truncated,
                success: t.success,
            });
            if done {
                break;
            }
        }
        Ok(Episode {
            meta,
            steps,
            final_observation: obs,
        })
    }
}

/// An env whose actions are `[-1, 1]` per dimension, mapped linearly onto
/// the wrapped env's bounds (the policy's outputs are in `[-1, 1]`).
pub struct Normalized {
    env: BoxEnv,
    unit: ActionSpec,
}

impl Normalized {
    pub fn new(env: BoxEnv) -> Self {
        let names: Vec<&str> = env.action_spec().names.iter().map(String::as_str).collect();
        let unit = ActionSpec::symmetric_unit(&names);
        Self { env, unit }
    }

    /// An action in the env's units -> the unit box.
    /// The wrapped env's own action bounds.
    pub fn raw_action_spec(&self) -> &ActionSpec {
        self.env.action_spec()
    }

    pub fn to_unit(&self, a: &[f32]) -> Vec<f32> {
        let s = self.env.action_spec();
        a.iter()
            .enumerate()
            .map(|(i, v)| (2.0 * (v - s.low[i]) / (s.high[i] - s.low[i]) - 1.0).clamp(-1.0, 1.0))
            .collect()
    }

    fn to_env(&self, a: &[f32]) -> Vec<f32> {
        let s = self.env.action_spec();
        a.iter()
            .enumerate()
            .map(|(i, v)| s.low[i] + (v.clamp(-1.0, 1.0) + 1.0) / 2.0 * (s.high[i] - s.low[i]))
            .collect()
    }
}

impl Env for Normalized {
    fn observation_spec(&self) -> &ObservationSpec {
        self.env.observation_spec()
    }
    fn action_spec(&self) -> &ActionSpec {
        &self.unit
    }
    fn control_hz(&self) -> f32 {
        self.env.control_hz()
    }
    fn reset(&mut self, seed: u64) -> Result<Observation, EnvError> {
        self.env.reset(seed)
    }
    fn step(&mut self, action: &Action) -> Result<Transition, EnvError> {
        self.unit.validate(action)?;
        let a = Action::new(self.to_env(action.as_slice()));
        self.env.step(&a)
    }
    fn sim(&self) -> Option<&dyn std::any::Any> {
        self.env.sim()
    }
}

/// One gymnasium env behind several handles: the trainer's evaluations,
/// the demonstrator and the in-process actor use it in turn, never at once
/// (evaluations and demonstrations run between episodes). A robot that
/// takes one connection at a time (a Franka's FCI, a LeRobot arm's serial
/// bus) is so opened once per run, and a simulated one costs one child
/// process, not three.
#[derive(Clone)]
pub struct SharedEnv {
    inner: Arc<Mutex<Normalized>>,
    observation: ObservationSpec,
    action: ActionSpec,
    control_hz: f32,
}

impl SharedEnv {
    pub fn new(env: Normalized) -> Self {
        Self {
            observation: env.observation_spec().clone(),
            action: env.action_spec().clone(),
            control_hz: env.control_hz(),
            inner: Arc::new(Mutex::new(env)),
        }
    }

    /// The env itself, for one use at a time.
    pub fn lock(&self) -> MutexGuard<'_, Normalized> {
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }
}

impl Env for SharedEnv {
    fn observation_spec(&self) -> &ObservationSpec {
        &self.observation
    }
    fn action_spec(&self) -> &ActionSpec {
        &self.action
    }
    fn control_hz(&self) -> f32 {
        self.control_hz
    }
    fn reset(&mut self, seed: u64) -> Result<Observation, EnvError> {
        self.lock().reset(seed)
    }
    fn step(&mut self, action: &Action) -> Result<Transition, EnvError> {
        self.lock().step(action)
    }
}

/// A gymnasium task's env, opened once for the whole run (see
/// [`SharedEnv`]); `None` for the built-in sim.
pub fn shared_gym_env(cfg: &TrainConfig) -> Result<Option<SharedEnv>, LearnerError> {
    let Some(g) = &cfg.gym else { return Ok(None) };
    let env =
        GymEnv::spawn(&g.bridge).map_err(|e| LearnerError::Config(format!("gym.bridge: {e}")))?;
    Ok(Some(SharedEnv::new(Normalized::new(Box::new(env)))))
}

/// The run's built-in simulated task (cube-pick, insert or pool-shot);
/// `None` for a gymnasium task.
pub fn make_sim(cfg: &TrainConfig) -> Result<Option<Box<dyn ScriptedTask + Send>>, LearnerError> {
    Ok(match (&cfg.gym, &cfg.insert, &cfg.pool_shot) {
        (Some(_), _, _) => None,
        (None, Some(insert), _) => Some(Box::new(Insert::new(insert.clone())?)),
        (None, None, Some(pool)) => Some(Box::new(PoolShot::new(pool.clone())?)),
        (None, None, None) => Some(Box::new(CubePick::new(cfg.task.clone())?)),
    })
}

/// The run's env: a built-in task, or the bridged gymnasium env (normalised).
pub fn make_env(cfg: &TrainConfig) -> Result<BoxEnv, LearnerError> {
    match (make_sim(cfg)?, &cfg.gym) {
        (Some(sim), _) => Ok(sim),
        (None, Some(g)) => {
            let env = GymEnv::spawn(&g.bridge)
                .map_err(|e| LearnerError::Config(format!("gym.bridge: {e}")))?;
            Ok(Box::new(Normalized::new(Box::new(env))))
        }
        (None, None) => Err(LearnerError::Config(
            "no task: neither a built-in sim nor [gym]".into(),
        )),
    }
}

/// The task's name in the replay's header and episode metadata.
pub fn task_name(cfg: &TrainConfig) -> String {
    match (&cfg.gym, &cfg.insert, &cfg.pool_shot) {
        (Some(g), _, _) => g.bridge.env_id.clone(),
        (None, Some(_), _) => "insert".into(),
        (None, None, Some(_)) => "pool-shot".into(),
        (None, None, None) => "cube-pick".into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::{Arc, Mutex};

    /// Records the actions it receives; bounds `[0, 2]` and `[-1, 3]`.
    struct Fake {
        obs: ObservationSpec,
        act: ActionSpec,
        got: Arc<Mutex<Vec<Vec<f32>>>>,
    }

    impl Env for Fake {
        fn observation_spec(&self) -> &ObservationSpec {
            &self.obs
        }
        fn action_spec(&self) -> &ActionSpec {
            &self.act
        }
        fn control_hz(&self) -> f32 {
            10.0
        }
        fn reset(&mut self, _seed: u64) -> Result<Observation, EnvError> {
            Ok(Observation {
                cameras: Default::default(),
                proprio: vec![],
            })
        }
        fn step(&mut self, a: &Action) -> Result<Transition, EnvError> {
            self.got.lock().unwrap().push(a.as_slice().to_vec());
            Ok(Transition {
                observation: self.reset(0)?,
                reward: 0.0,
                terminated: false,
                truncated: false,
                success: false,
            })
        }
    }

    #[test]
    fn normalised_actions_map_linearly_onto_the_env_bounds() {
        let got = Arc::new(Mutex::new(Vec::new()));
        let fake = Fake {
            obs: ObservationSpec {
                cameras: vec![],
                proprio_dim: 0,
                proprio_names: vec![],
            },
            act: ActionSpec::new(
                vec!["g".into(), "h".into()],
                vec![0.0, -1.0],
                vec![2.0, 3.0],
            )
            .unwrap(),
            got: got.clone(),
        };
        let mut env = Normalized::new(Box::new(fake));
        assert_eq!(env.action_spec().low, vec![-1.0, -1.0]);
        for a in [[-1.0, -1.0], [1.0, 1.0], [0.0, 0.5]] {
            env.step(&Action::new(a.to_vec())).unwrap();
        }
        assert_eq!(
            *got.lock().unwrap(),
            vec![vec![0.0, -1.0], vec![2.0, 3.0], vec![1.0, 2.0]]
        );
        assert_eq!(env.to_unit(&[2.0, -1.0]), vec![1.0, -1.0]);
        assert_eq!(env.to_unit(&[1.0, 1.0]), vec![0.0, 0.0]);
        assert!(env.step(&Action::new(vec![f32::NAN, 0.0])).is_err());
    }
}
