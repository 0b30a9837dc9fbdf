//! What every built-in task exposes beyond [`Env`]: its scripted expert (which
//! records the demonstrations and plays the simulated human), how far an
//! attempt got, and where a human may let go. The learner reaches a task
//! through [`scripted`], from the env's [`Env::sim`].

use expo_core::{Action, Env, EnvError, Episode, EpisodeMeta, Source, StepRecord};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use crate::config::ConfigError;

/// The scripted expert's decision at one tick, from privileged state alone
/// (no memory), so it can take over at any tick.
#[derive(Clone, Debug, PartialEq)]
pub struct ExpertPlan {
    /// Noise-free action, each value in [-1, 1].
    pub action: Vec<f32>,
    /// The expert is past its approach: on track for the task's hard part
    /// (above the cube and descending; above the hole and aligned; ...).
    /// Where the `on-track` human hands back.
    pub on_track: bool,
}

/// A built-in simulated task.
pub trait ScriptedTask: Env {
    /// The expert's decision now.
    fn expert_plan(&self) -> ExpertPlan;
    /// How far along the task is, from privileged state: 0 at the start,
    /// rising by about one per stage (see each task's `progress`).
    fn progress(&self) -> f32;
    /// The progress of a finished task.
    fn progress_max(&self) -> f32;
    /// The task's hard part is done and `share` (in [0, 1]) of its last
    /// stage is too: where the `lifted` human hands back.
    fn secured(&self, share: f32) -> bool;
    /// The robot is somewhere it spoils the attempt (for cube pick: low beside
    /// the cube, where it shoves it): where a human watching with
    /// `trigger = "stall-or-off-course"` steps in at once. No such place by
    /// default.
    fn off_course(&self) -> bool {
        false
    }
}

/// The built-in task behind an env's [`Env::sim`], if it is one.
pub fn scripted(sim: &dyn std::any::Any) -> Option<&dyn ScriptedTask> {
    if let Some(t) = sim.downcast_ref::<crate::CubePick>() {
        return Some(t);
    }
    if let Some(t) = sim.downcast_ref::<crate::Insert>() {
        return Some(t);
    }
    if let Some(t) = sim.downcast_ref::<crate::PoolShot>() {
        return Some(t);
    }
    None
}

/// The expert with Gaussian noise on every action dimension (in action
/// units; actions are clamped to [-1, 1] afterwards).
pub struct ScriptedExpert {
    noise: Normal<f32>,
    rng: ChaCha8Rng,
}

impl ScriptedExpert {
    /// An expert whose actions carry Gaussian noise of `noise_std` (>= 0).
    pub fn new(noise_std: f32, seed: u64) -> Result<Self, ConfigError> {
        let noise = Normal::new(0.0, noise_std).map_err(|_| {
            ConfigError::Invalid(format!(
                "expert noise_std must be a finite number >= 0, got {noise_std}"
            ))
        })?;
        Ok(Self {
            noise,
            rng: ChaCha8Rng::seed_from_u64(seed),
        })
    }

    /// A noisy action for the task's current state.
    pub fn act(&mut self, task: &dyn ScriptedTask) -> Action {
        let values = task
            .expert_plan()
            .action
            .iter()
            .map(|v| (v + self.noise.sample(&mut self.rng)).clamp(-1.0, 1.0))
            .collect();
        Action::new(values)
    }
}

/// Runs one episode of the expert from `env.reset(meta.seed)`, recording
/// every step with [`Source::Demonstration`].
pub fn expert_episode(
    env: &mut dyn ScriptedTask,
    expert: &mut ScriptedExpert,
    meta: EpisodeMeta,
) -> Result<Episode, EnvError> {
    let mut observation = env.reset(meta.seed)?;
    let mut steps = Vec::new();
    loop {
        let action = expert.act(&*env);
        let t = env.step(&action)?;
        let done = t.terminated || t.truncated;
        steps.push(StepRecord {
            observation,
            action,
            source: Source::Demonstration,
            reward: t.reward,
            terminated: t.terminated,
            truncated: t.truncated,
            success: t.success,
        });
        observation = t.observation;
        if done {
            return Ok(Episode {
                meta,
                steps,
                final_observation: observation,
            });
        }
    }
}
