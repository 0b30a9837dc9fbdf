//! The simulated human: the scripted expert, watching the policy, takes over
//! when it is failing and hands the robot back.
//!
//! Two behaviours (`human.mode`):
//! - `adaptive` (the default), as a person watching a robot does: it
//!   watches an episode with the probability that the policy failed
//!   recently (`watch = "recent-failures"`: the share of the last `window`
//!   online episodes that failed or needed a person), takes over when
//!   progress stalls for `patience` ticks (a missed grasp, a wrong
//!   heading); it stops once `budget_steps` human steps are spent. With
//!   `watch = "always"` it watches every episode, so it also sees a good
//!   policy's rare failures (measured: no better, docs/results.md).
//! - `fading`, the earlier behaviour, for comparison: the watch
//!   probability fades linearly to zero over `fade_steps` online steps.
//!
//! What makes it take over is `trigger`: progress stalling (the default), or
//! also the robot going off course (`stall-or-off-course`: for cube pick, the
//! gripper low beside the cube, where it shoves the cube away, which is how
//! most of a trained policy's failures start; docs/results.md), within
//! `off_course_ticks` (3) ticks of it rather than `patience` (15) ticks of
//! no progress.
//!
//! Either way it hands back where `hand_back` says: on track above the cube
//! (the default: the policy does the grasp itself) or once the grasp is
//! secure (holding the cube, lifted `hand_back_lift` of the lift height).

use expo_core::Action;
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::config::ConfigError;
use crate::task::{ScriptedExpert, ScriptedTask};

/// Where the simulated human lets go of the robot.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum HandBack {
    /// As soon as the gripper is on track above the cube (descending,
    /// closing or lifting in the expert's plan): the policy does the grasp
    /// itself, the skill it fails most.
    #[default]
    OnTrack,
    /// Once the cube is held and lifted `hand_back_lift` of the way: the
    /// human does the grasp.
    Lifted,
}

/// Which episodes the `adaptive` human watches (it can step in only on
/// those).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Watch {
    /// An episode with the probability that the policy failed recently (the
    /// share of the last `window` online episodes).
    #[default]
    RecentFailures,
    /// Every episode, while the budget lasts: the human steps in on every
    /// stall it sees.
    Always,
}

/// What makes a watching human take over.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Trigger {
    /// Progress stalls for `patience` ticks.
    #[default]
    Stall,
    /// Progress stalls, or the robot is off course (the task's
    /// [`ScriptedTask::off_course`]) for `off_course_ticks` ticks in a row.
    StallOrOffCourse,
}

/// How the simulated human decides when to watch and when to hand back.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum HumanMode {
    /// Watches as `watch` says, within a budget of human steps, and takes
    /// over when progress stalls.
    #[default]
    Adaptive,
    /// Watches with a probability that fades on a fixed schedule; hands
    /// back once the gripper is on track above the cube.
    Fading,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HumanConfig {
    /// Off: the policy always acts.
    pub enabled: bool,
    pub mode: HumanMode,
    /// `adaptive`: which episodes the human watches.
    pub watch: Watch,
    /// What makes the human take over (both modes).
    pub trigger: Trigger,
    /// Ticks without progress after which the human takes over.
    pub patience: u32,
    /// With `trigger = "stall-or-off-course"`: ticks in a row off course
    /// after which the human takes over.
    pub off_course_ticks: u32,
    /// A takeover lasts at least this many ticks.
    pub min_takeover: u32,
    /// Takeovers allowed per episode.
    pub max_takeovers: u32,
    /// Probability that the human watches an episode before any online
    /// episode is in (`adaptive` with `watch = "recent-failures"`), or at
    /// the start of training (`fading`).
    pub initial_budget: f32,
    /// `adaptive` with `watch = "recent-failures"`: recent online episodes
    /// whose failures set the watch probability.
    pub window: u32,
    /// `adaptive`: human steps allowed over the whole run.
    pub budget_steps: u64,
    /// Where the human hands back (both modes).
    pub hand_back: HandBack,
    /// With `hand_back = "lifted"`: the human hands back once holding the
    /// cube this far up, as a share of the lift height (0: once held).
    pub hand_back_lift: f32,
    /// `fading`: online steps over which the watch probability fades
    /// linearly to zero.
    pub fade_steps: u64,
    /// Action noise of the human (the expert's noise, in action units).
    pub noise_std: f32,
}

impl Default for HumanConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            mode: HumanMode::Adaptive,
            watch: Watch::RecentFailures,
            trigger: Trigger::Stall,
            patience: 15,
            off_course_ticks: 3,
            min_takeover: 6,
            max_takeovers: 2,
            initial_budget: 1.0,
            window: 10,
            budget_steps: 1200,
            hand_back: HandBack::OnTrack,
            hand_back_lift: 0.25,
            fade_steps: 6000,
            noise_std: 0.05,
        }
    }
}

/// What the run tells the human when an episode starts.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct HumanContext {
    /// Online steps so far.
    pub online_steps: u64,
    /// The run's last online episodes (at most `window`) ...
    pub recent_episodes: u32,
    /// ... and how many of them the policy failed (no success, or a person
    /// had to step in).
    pub recent_failures: u32,
    /// Steps a person controlled over the run so far.
    pub human_steps: u64,
}

impl HumanConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |m: String| Err(ConfigError::Invalid(m));
        if !(0.0..=1.0).contains(&self.initial_budget) {
            return bad(format!(
                "human.initial_budget must be in [0, 1], got {}",
                self.initial_budget
            ));
        }
        if self.patience == 0 {
            return bad("human.patience must be >= 1 tick".into());
        }
        if self.off_course_ticks == 0 {
            return bad("human.off_course_ticks must be >= 1 tick".into());
        }
        if self.window == 0 {
            return bad("human.window must be >= 1 episode".into());
        }
        if !(0.0..=1.0).contains(&self.hand_back_lift) {
            return bad(format!(
                "human.hand_back_lift must be in [0, 1] (a share of the lift height), got {}",
                self.hand_back_lift
            ));
        }
        Ok(())
    }

    /// Probability that the human watches an episode that starts after
    /// `online_steps` steps of online data (the `fading` schedule).
    pub fn budget(&self, online_steps: u64) -> f32 {
        if !self.enabled || self.fade_steps == 0 {
            return 0.0;
        }
        let left = 1.0 - (online_steps as f32 / self.fade_steps as f32).min(1.0);
        self.initial_budget * left
    }

    /// Probability that the human watches the episode starting in `ctx`.
    pub fn watch_probability(&self, ctx: &HumanContext) -> f32 {
        if !self.enabled {
            return 0.0;
        }
        match self.mode {
            HumanMode::Fading => self.budget(ctx.online_steps),
            HumanMode::Adaptive if ctx.human_steps >= self.budget_steps => 0.0,
            HumanMode::Adaptive => match self.watch {
                Watch::Always => 1.0,
                Watch::RecentFailures if ctx.recent_episodes == 0 => self.initial_budget,
                Watch::RecentFailures => ctx.recent_failures as f32 / ctx.recent_episodes as f32,
            },
        }
    }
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
    off_course: u32,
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
            off_course: 0,
        })
    }

    pub fn config(&self) -> &HumanConfig {
        &self.cfg
    }

    /// Starts an episode; draws whether the human watches it.
    pub fn begin_episode<R: Rng>(&mut self, ctx: &HumanContext, rng: &mut R) {
        let p = self.cfg.watch_probability(ctx);
        self.watching = p > 0.0 && rng.random::<f32>() < p;
        self.engaged = false;
        self.engaged_ticks = 0;
        self.takeovers = 0;
        self.best = f32::NEG_INFINITY;
        self.stale = 0;
        self.off_course = 0;
    }

    pub fn watching(&self) -> bool {
        self.watching
    }

    pub fn engaged(&self) -> bool {
        self.engaged
    }

    /// Called every tick before the policy's action is executed: `Some` is the
    /// human's action, which overrides the policy's for this tick.
    pub fn tick(&mut self, task: &dyn ScriptedTask) -> Option<Action> {
        if !self.watching {
            return None;
        }
        let p = task.progress();
        if p > self.best + PROGRESS_EPS {
            self.best = p;
            self.stale = 0;
        } else {
            self.stale += 1;
        }
        if self.cfg.trigger == Trigger::StallOrOffCourse && task.off_course() {
            self.off_course += 1;
        } else {
            self.off_course = 0;
        }
        let stalled = self.stale >= self.cfg.patience;
        let off_course = self.off_course >= self.cfg.off_course_ticks;
        if self.engaged {
            if self.engaged_ticks >= self.cfg.min_takeover && self.can_hand_back(task) {
                self.engaged = false;
                self.stale = 0;
                self.best = p;
                return None;
            }
        } else if (stalled || off_course) && self.takeovers < self.cfg.max_takeovers {
            self.engaged = true;
            self.engaged_ticks = 0;
            self.takeovers += 1;
        }
        if !self.engaged {
            return None;
        }
        self.engaged_ticks += 1;
        Some(self.expert.act(task))
    }

    /// Where the human lets go (see [`HandBack`]).
    pub fn hand_back(&self) -> HandBack {
        self.cfg.hand_back
    }

    /// Whether the robot is where the human lets go: on track (above the
    /// cube, descending), or past the hard part (holding the cube lifted
    /// `hand_back_lift` of the way).
    fn can_hand_back(&self, task: &dyn ScriptedTask) -> bool {
        match self.hand_back() {
            HandBack::OnTrack => task.expert_plan().on_track,
            HandBack::Lifted => task.secured(self.cfg.hand_back_lift),
        }
    }
}

#[cfg(test)]
mod tests {
    use expo_core::Env;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use crate::cube_pick::{progress, CubePick, CubePickState};
    use crate::CubePickConfig;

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

    /// An idle policy watched from the start of `env`'s episode: (tick,
    /// progress, grasped) at each change of who acts.
    fn switches_over_an_idle_policy(
        hc: &HumanConfig,
        env: &mut CubePick,
    ) -> Vec<(usize, f32, bool)> {
        let mut human = SimulatedHuman::new(hc.clone(), 1).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        human.begin_episode(&HumanContext::default(), &mut rng);
        assert!(human.watching());
        let idle = Action::zeros(5);
        let mut switches = Vec::new();
        let mut was_human = false;
        for t in 0..100 {
            let p = progress(env.state(), env.config());
            let action = human.tick(&*env);
            if action.is_some() != was_human {
                switches.push((t, p, env.state().grasped));
                was_human = action.is_some();
            }
            let tr = env.step(&action.unwrap_or_else(|| idle.clone())).unwrap();
            if tr.terminated || tr.truncated {
                break;
            }
        }
        switches
    }

    #[test]
    fn fading_a_stuck_policy_is_taken_over_until_on_track_within_the_takeover_cap() {
        let mut env = CubePick::new(cfg()).unwrap();
        env.reset(2).unwrap();
        let hc = HumanConfig {
            mode: HumanMode::Fading,
            ..HumanConfig::default()
        };
        let switches = switches_over_an_idle_policy(&hc, &mut env);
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
        assert!(!back.2, "fading hands back before the grasp");
        assert_eq!(switches[2].0 - switches[1].0, hc.patience as usize);
    }

    #[test]
    fn lifted_hands_back_only_once_the_grasp_is_secure() {
        let mut env = CubePick::new(cfg()).unwrap();
        env.reset(2).unwrap();
        let hc = HumanConfig {
            hand_back: HandBack::Lifted,
            ..HumanConfig::default()
        };
        assert_eq!(hc.mode, HumanMode::Adaptive);
        let switches = switches_over_an_idle_policy(&hc, &mut env);
        assert!(switches.len() >= 2, "{switches:?}");
        let (take, back) = (switches[0], switches[1]);
        assert_eq!(take.0, hc.patience as usize);
        // At the hand-back the cube is held and lifted a quarter of the way.
        assert!(back.2, "handed back without a grasp: {switches:?}");
        assert!(back.1 >= 3.0 + hc.hand_back_lift, "{switches:?}");
    }

    #[test]
    fn the_default_hands_back_on_track_before_the_grasp() {
        let mut env = CubePick::new(cfg()).unwrap();
        env.reset(2).unwrap();
        let hc = HumanConfig::default();
        assert_eq!(hc.hand_back, HandBack::OnTrack);
        let switches = switches_over_an_idle_policy(&hc, &mut env);
        assert!(switches.len() >= 2, "{switches:?}");
        // Handed back on track above the cube, before any grasp: the policy
        // closes the gripper itself.
        let back = switches[1];
        assert!(!back.2, "handed back holding the cube: {switches:?}");
        assert!((1.0..3.0).contains(&back.1), "{switches:?}");
        let lifted = HumanConfig {
            hand_back: HandBack::Lifted,
            ..HumanConfig::default()
        };
        assert_eq!(
            SimulatedHuman::new(lifted, 0).unwrap().hand_back(),
            HandBack::Lifted
        );
    }

    #[test]
    fn adaptive_watches_always_or_as_often_as_the_policy_failed_within_the_budget() {
        let always = HumanConfig {
            watch: Watch::Always,
            ..HumanConfig::default()
        };
        let ctx = |episodes, failures, human_steps| HumanContext {
            online_steps: 5_000,
            recent_episodes: episodes,
            recent_failures: failures,
            human_steps,
        };
        // `always` watches whatever the policy's record, until the budget
        // is spent.
        assert_eq!(always.watch_probability(&ctx(10, 0, 0)), 1.0);
        assert_eq!(always.watch_probability(&ctx(0, 0, 0)), 1.0);
        assert_eq!(
            always.watch_probability(&ctx(10, 0, always.budget_steps - 1)),
            1.0
        );
        assert_eq!(
            always.watch_probability(&ctx(10, 10, always.budget_steps)),
            0.0
        );
        let hc = HumanConfig::default();
        assert_eq!(hc.watch, Watch::RecentFailures);
        let ctx = |episodes, failures, human_steps| HumanContext {
            online_steps: 5_000,
            recent_episodes: episodes,
            recent_failures: failures,
            human_steps,
        };
        assert_eq!(hc.watch_probability(&ctx(0, 0, 0)), hc.initial_budget);
        assert!((hc.watch_probability(&ctx(10, 3, 0)) - 0.3).abs() < 1e-6);
        assert_eq!(hc.watch_probability(&ctx(10, 0, 0)), 0.0);
        // The clock does not matter, the spent budget does.
        assert_eq!(hc.watch_probability(&ctx(10, 10, hc.budget_steps)), 0.0);
        let fading = HumanConfig {
            mode: HumanMode::Fading,
            ..HumanConfig::default()
        };
        assert!((fading.watch_probability(&ctx(10, 0, 0)) - 1.0 / 6.0).abs() < 1e-6);
        let off = HumanConfig {
            enabled: false,
            ..HumanConfig::default()
        };
        assert_eq!(off.watch_probability(&ctx(10, 10, 0)), 0.0);
        // Watching is drawn with that probability.
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let mut human = SimulatedHuman::new(hc.clone(), 1).unwrap();
        let watched = (0..2000)
            .filter(|_| {
                human.begin_episode(&ctx(10, 3, 0), &mut rng);
                human.watching()
            })
            .count();
        assert!(
            (500..700).contains(&watched),
            "{watched} of 2000 at p = 0.3"
        );
    }

    #[test]
    fn an_unwatched_episode_is_never_taken_over() {
        let mut env = CubePick::new(cfg()).unwrap();
        env.reset(2).unwrap();
        let mut human = SimulatedHuman::new(HumanConfig::default(), 1).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let ctx = HumanContext {
            online_steps: 100,
            recent_episodes: 10,
            recent_failures: 0,
            human_steps: 0,
        };
        human.begin_episode(&ctx, &mut rng);
        assert!(!human.watching());
        for _ in 0..40 {
            assert!(human.tick(&env).is_none());
            env.step(&Action::zeros(5)).unwrap();
        }
    }

    /// A watched episode of a policy that plunges straight down wherever it
    /// is (open gripper): the tick of the first takeover, with the gripper's
    /// height and how far the cube had moved by then.
    fn first_takeover_over_a_plunging_policy(trigger: Trigger) -> (usize, f32, f32) {
        let mut env = CubePick::new(cfg()).unwrap();
        env.reset(2).unwrap();
        let start = env.state().cube_pos;
        let far = env.state().cube_distance();
        assert!(far > 0.05, "seed 2 starts {far} m from the cube");
        let hc = HumanConfig {
            trigger,
            ..HumanConfig::default()
        };
        let mut human = SimulatedHuman::new(hc, 1).unwrap();
        human.begin_episode(&HumanContext::default(), &mut ChaCha8Rng::seed_from_u64(0));
        assert!(human.watching());
        let plunge = Action::new(vec![0.0, 0.0, -1.0, 0.0, 1.0]);
        for t in 0..100 {
            if human.tick(&env).is_some() {
                let s = env.state();
                return (t, s.tcp.z, (s.cube_pos - start).length());
            }
            env.step(&plunge).unwrap();
        }
        panic!("no takeover in 100 ticks")
    }

    #[test]
    fn the_off_course_trigger_takes_over_a_low_approach_at_once_the_stall_trigger_later() {
        let patience = HumanConfig::default().patience as usize;
        let (stall_tick, _, _) = first_takeover_over_a_plunging_policy(Trigger::Stall);
        assert_eq!(stall_tick, patience);
        let (tick, z, moved) = first_takeover_over_a_plunging_policy(Trigger::StallOrOffCourse);
        // It steps in `off_course_ticks` ticks after the fingertips drop below
        // the clearance height (5 cm) beside the cube, before the stall
        // trigger, the cube untouched (it only settles on the table, by well
        // under a millimetre).
        assert!(
            tick < stall_tick,
            "off course at {tick}, stalled at {stall_tick}"
        );
        let ticks = HumanConfig::default().off_course_ticks as f32;
        let fall = ticks * cfg().max_speed / cfg().control_hz as f32;
        assert!(
            (0.05 - fall..0.05 - fall + 0.016).contains(&z),
            "taken over at {z} m"
        );
        assert!(moved < 1e-3, "the cube moved {moved} m");
    }

    #[test]
    fn off_course_is_low_and_beside_the_cube() {
        let mut env = CubePick::new(cfg()).unwrap();
        env.reset(2).unwrap();
        let base = *env.state();
        let cube = base.cube_pos;
        let at = |dx: f32, z: f32, yaw: f32| CubePickState {
            tcp: rapier3d::glamx::Vec3::new(cube.x + dx, cube.y, z),
            yaw,
            ..base
        };
        for (state, want, what) in [
            (at(0.08, 0.15, 0.0), false, "high and 8 cm beside it"),
            (at(0.08, 0.03, 0.0), true, "low and 8 cm beside it"),
            (at(0.03, 0.03, 0.0), true, "low and 3 cm beside it"),
            (at(0.015, 0.03, 0.0), false, "low, 1.5 cm off its centre"),
            (at(0.0, 0.03, 0.3), false, "low over it, turned wrong"),
            (
                at(0.03, 0.06, 0.0),
                false,
                "3 cm beside it, above the clearance",
            ),
        ] {
            env.set_state(state);
            assert_eq!(env.off_course(), want, "{what}");
        }
    }
}
