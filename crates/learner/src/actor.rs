//! The actor's side of training: the control loop that drives an env,
//! executes the learner's chunks, lets a person (or the scripted expert
//! playing one) override steps through an intervention device, and reports
//! every executed step back.
//!
//! The actor talks to the learner only through [`Link`]. In `expo-ft train`
//! the learner itself is the link (a direct call in one process); `expo-ft
//! act` joins the same loop to a remote learner over the network.
//!
//! Per control tick, in this order: the device is read; the e-stop halts
//! the env at once (nothing more reaches it) and the episode is stored as
//! cut short; a discard label throws the episode away; an engaged device's
//! command replaces the policy's action for this tick; on hand-back the
//! actor either finishes the chunk's remaining policy actions or replans at
//! once (`actor.release`); the action passes the safety clamps
//! ([`expo_hil::SafeEnv`]) and what was executed is recorded, with who
//! chose it; a success or failure label ends the episode on this tick,
//! overriding the env's detector.

use std::path::PathBuf;

use expo_algos::expo_ft::Decision;
use expo_core::{Action, Env, Observation, Source, StepRecord};
use expo_hil::gamepad::Gamepad;
use expo_hil::keyboard::{Keyboard, Terminal};
use expo_hil::source::Replay;
use expo_hil::spacemouse::SpaceMouse;
use expo_hil::{
    ActionMap, Device, DeviceInput, EpisodeStart, HilError, Label, MappingConfig, SafeEnv,
    SafetyConfig, World,
};
use expo_sim::{CubePick, HumanConfig, HumanContext, SimulatedHuman};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::streams::{mix, STREAM_HUMAN, STREAM_ONLINE, STREAM_WATCH};
use crate::LearnerError;

/// What the learner hands an actor at the start of an episode.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct EpisodeTicket {
    /// The episode's number: its index among the run's online episodes
    /// in-process, the actor's own count for a remote actor. It seeds the
    /// simulated human.
    pub index: u64,
    /// The seed to reset the env with (`seed_of(index)`).
    pub seed: u64,
    /// Online steps taken so far, over all actors (the human's budget fades
    /// with it).
    pub online_steps: u64,
    /// Actions per decision, `C`.
    pub replan: usize,
    /// The run's last online episodes (at most `human.window`) and how many
    /// of them the policy failed, and the human steps so far: what the
    /// simulated human's watch probability and budget follow.
    pub recent_episodes: u32,
    pub recent_failures: u32,
    pub human_steps: u64,
}

impl EpisodeTicket {
    /// What the intervention device is told at the episode's start.
    pub fn device_start(&self) -> EpisodeStart {
        EpisodeStart {
            index: self.index,
            online_steps: self.online_steps,
            recent_episodes: self.recent_episodes,
            recent_failures: self.recent_failures,
            human_steps: self.human_steps,
        }
    }
}

/// How the actor acted in one episode, for the learner's metrics.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ActingStats {
    pub decisions: usize,
    /// Decisions whose winner was an edited chunk.
    pub edited: usize,
    /// Sum of the winners' values.
    pub q_sum: f64,
    /// Whether the human watched this episode (and could intervene).
    pub watched: bool,
    /// Actions the safety clamps changed.
    pub clamps: u64,
    /// The e-stop ended the episode.
    pub estop: bool,
    /// A person's label ended it (success or failure, overriding the env).
    pub labelled: bool,
}

/// The end of an episode, as the actor reports it.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeEnd {
    pub final_observation: Observation,
    pub stats: ActingStats,
}

/// The learner as an actor sees it.
pub trait Link {
    /// Starts an episode; `seed_of` maps the episode's number to the env's
    /// reset seed.
    fn begin_episode(
        &mut self,
        seed_of: &dyn Fn(u64) -> u64,
    ) -> Result<EpisodeTicket, LearnerError>;
    /// A chunk for `obs`.
    fn decide(&mut self, obs: &Observation) -> Result<Decision, LearnerError>;
    /// One executed step, in order.
    fn record(&mut self, step: StepRecord) -> Result<(), LearnerError>;
    fn end_episode(&mut self, end: EpisodeEnd) -> Result<(), LearnerError>;
    /// Throws the open episode away: nothing of it reaches the replay.
    fn discard_episode(&mut self) -> Result<(), LearnerError>;
}

/// What a hand-back does to the rest of the chunk.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Release {
    /// The policy's remaining actions of the current chunk run (planned
    /// before the human moved the robot).
    Finish,
    /// A new decision at once, from the current observation: the
    /// default, as the authors do it (the plan is cleared at hand-back).
    #[default]
    Replan,
}

/// Which device intervenes.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DeviceKind {
    /// The scripted expert playing the human (built-in sim only; see `[human]`).
    #[default]
    Expert,
    /// The keyboard in the actor's terminal.
    Keyboard,
    /// A 3Dconnexion SpaceMouse (Linux hidraw).
    Spacemouse,
    /// A gamepad (Linux joystick API).
    Gamepad,
    /// Nobody: the policy always acts.
    None,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DeviceConfig {
    pub kind: DeviceKind,
    /// The device node (`/dev/hidrawN`, `/dev/input/jsN`); found or
    /// defaulted when absent.
    pub path: Option<PathBuf>,
    /// Replays a recorded input stream instead of reading the device (one
    /// line per tick, hex reads; see `expo_hil::source::Replay`).
    pub replay: Option<PathBuf>,
    /// Overrides the kind's default mapping (axes, scales, dead zone,
    /// engage mode and buttons).
    pub mapping: Option<MappingConfig>,
    /// Keyboard: control ticks a movement key acts after its last press.
    pub hold_ticks: u32,
}

impl Default for DeviceConfig {
    fn default() -> Self {
        Self {
            kind: DeviceKind::Expert,
            path: None,
            replay: None,
            mapping: None,
            hold_ticks: 6,
        }
    }
}

/// The actor's side of a run: device, hand-back, safety, command mapping.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ActorConfig {
    pub release: Release,
    pub device: DeviceConfig,
    /// Empty: the env's own action bounds only.
    pub safety: SafetyConfig,
    /// A device's twist and gripper -> the env's action vector.
    pub action_map: ActionMap,
}

/// How an episode ended, for the caller.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EpisodeOutcome {
    Stored,
    /// A person discarded it; nothing was stored.
    Discarded,
    /// The e-stop halted the actor; the episode was stored as cut short.
    EStopped,
}

/// The scripted expert playing the human, as a device: it reads the
/// simulator's state through [`World::sim`].
pub struct ScriptedHuman {
    cfg: HumanConfig,
    seed: u64,
    human: SimulatedHuman,
}

impl ScriptedHuman {
    pub fn new(cfg: HumanConfig, seed: u64) -> Result<Self, LearnerError> {
        let human = SimulatedHuman::new(cfg.clone(), seed)?;
        Ok(Self { cfg, seed, human })
    }
}

impl Device for ScriptedHuman {
    fn name(&self) -> &str {
        "expert"
    }

    fn begin_episode(&mut self, start: &EpisodeStart) -> Result<(), HilError> {
        let index = start.index;
        self.human = SimulatedHuman::new(self.cfg.clone(), mix(self.seed, STREAM_HUMAN, index))
            .map_err(|e| HilError::Config(e.to_string()))?;
        let mut watch_rng = ChaCha8Rng::seed_from_u64(mix(self.seed, STREAM_WATCH, index));
        let ctx = HumanContext {
            online_steps: start.online_steps,
            recent_episodes: start.recent_episodes,
            recent_failures: start.recent_failures,
            human_steps: start.human_steps,
        };
        self.human.begin_episode(&ctx, &mut watch_rng);
        Ok(())
    }

    fn tick(&mut self, world: &World<'_>) -> Result<DeviceInput, HilError> {
        let task = world.sim.and_then(expo_sim::scripted).ok_or_else(|| {
            HilError::Config(
                "the scripted expert reads a built-in sim's state (cube-pick, insert); \
                 pick another [actor.device] kind for this env"
                    .into(),
            )
        })?;
        Ok(match self.human.tick(task) {
            Some(a) => DeviceInput {
                engaged: true,
                action: Some(a.0),
                ..DeviceInput::default()
            },
            None => DeviceInput::default(),
        })
    }

    fn watching(&self) -> bool {
        self.human.watching()
    }
}

/// Nobody at the controls.
pub struct NoDevice;

impl Device for NoDevice {
    fn name(&self) -> &str {
        "none"
    }
    fn tick(&mut self, _world: &World<'_>) -> Result<DeviceInput, HilError> {
        Ok(DeviceInput::default())
    }
    fn watching(&self) -> bool {
        false
    }
}

/// The device `cfg` names (`human` configures the scripted expert).
pub fn build_device(
    cfg: &DeviceConfig,
    human: &HumanConfig,
    seed: u64,
) -> Result<Box<dyn Device>, LearnerError> {
    let replay = || -> Result<Option<Replay>, LearnerError> {
        let Some(path) = &cfg.replay else {
            return Ok(None);
        };
        let text = std::fs::read_to_string(path).map_err(|e| LearnerError::Io {
            what: format!("read the device recording {}", path.display()),
            source: e,
        })?;
        Ok(Some(Replay::parse(&text)?))
    };
    let mapping = |default: MappingConfig| cfg.mapping.clone().unwrap_or(default);
    Ok(match cfg.kind {
        DeviceKind::Expert => Box::new(ScriptedHuman::new(human.clone(), seed)?),
        DeviceKind::None => Box::new(NoDevice),
        DeviceKind::Keyboard => {
            let m = mapping(expo_hil::keyboard::default_mapping());
            match replay()? {
                Some(r) => Box::new(Keyboard::new(r, m, cfg.hold_ticks)?),
                None => Box::new(Keyboard::new(Terminal::open()?, m, cfg.hold_ticks)?),
            }
        }
        DeviceKind::Spacemouse => {
            let m = mapping(expo_hil::spacemouse::default_mapping());
            match replay()? {
                Some(r) => Box::new(SpaceMouse::new(r, m)?),
                None => Box::new(SpaceMouse::open(cfg.path.as_deref(), m)?),
            }
        }
        DeviceKind::Gamepad => {
            let m = mapping(expo_hil::gamepad::default_mapping());
            match replay()? {
                Some(r) => Box::new(Gamepad::new(r, m)?),
                None => Box::new(Gamepad::open(cfg.path.as_deref(), m)?),
            }
        }
    })
}

/// The control loop over any env: decisions from the link, interventions
/// from the device, every action through the safety clamps.
pub struct Actor<E: Env + 'static> {
    env: SafeEnv<E>,
    device: Box<dyn Device>,
    map: ActionMap,
    release: Release,
    seed: u64,
}

/// The built-in sim's actor (the scripted expert plays the human by default).
pub type SimActor = Actor<CubePick>;

impl Actor<CubePick> {
    /// The built-in sim with the scripted expert playing the human.
    pub fn sim(env: CubePick, human: HumanConfig, seed: u64) -> Result<Self, LearnerError> {
        let device = Box::new(ScriptedHuman::new(human, seed)?);
        Self::new(env, &ActorConfig::default(), device, seed)
    }
}

impl<E: Env + 'static> Actor<E> {
    pub fn new(
        env: E,
        cfg: &ActorConfig,
        device: Box<dyn Device>,
        seed: u64,
    ) -> Result<Self, LearnerError> {
        if matches!(
            cfg.device.kind,
            DeviceKind::Keyboard | DeviceKind::Spacemouse | DeviceKind::Gamepad
        ) {
            cfg.action_map.validate(env.action_spec().dim())?;
        }
        Ok(Self {
            env: SafeEnv::new(env, cfg.safety.clone())?,
            device,
            map: cfg.action_map.clone(),
            release: cfg.release,
            seed,
        })
    }

    /// One online episode: a decision every `C` steps, the device
    /// overriding steps while engaged, every executed step reported.
    pub fn run_episode(&mut self, link: &mut dyn Link) -> Result<EpisodeOutcome, LearnerError> {
        let base = self.seed;
        let ticket = link.begin_episode(&|k| mix(base, STREAM_ONLINE, k))?;
        self.device.begin_episode(&ticket.device_start())?;
        let a = self.env.action_spec().dim();
        let mut obs = self.env.reset(ticket.seed)?;
        let clamps_before = self.env.counts().total();
        let mut stats = ActingStats::default();
        // A tick's input read at a hand-back, carried into the new chunk.
        let mut carried: Option<DeviceInput> = None;
        let mut engaged_before = false;
        let mut recorded = 0usize;
        let outcome = 'episode: loop {
            let d = link.decide(&obs)?;
            stats.decisions += 1;
            stats.edited += usize::from(d.edited);
            stats.q_sum += d.q as f64;
            if d.chunk.len() != ticket.replan * a {
                return Err(LearnerError::Link(format!(
                    "a chunk of {} values came, expected {} actions of {a}",
                    d.chunk.len(),
                    ticket.replan
                )));
            }
            for i in 0..ticket.replan {
                let input = match carried.take() {
                    Some(input) => input,
                    None => self.device.tick(&World {
                        observation: &obs,
                        sim: self.env.sim(),
                    })?,
                };
                if input.estop {
                    self.env.halt();
                    stats.estop = true;
                    if recorded == 0 {
                        // Nothing executed: nothing to keep.
                        link.discard_episode()?;
                        return Ok(EpisodeOutcome::EStopped);
                    }
                    break 'episode EpisodeOutcome::EStopped;
                }
                if input.label == Some(Label::Discard) {
                    link.discard_episode()?;
                    return Ok(EpisodeOutcome::Discarded);
                }
                let handed_back = engaged_before && !input.engaged;
                engaged_before = input.engaged;
                if handed_back && i > 0 && self.release == Release::Replan {
                    carried = Some(input);
                    continue 'episode;
                }
                let (action, source) = if input.engaged {
                    (Action::new(self.map.action(&input)), Source::Human)
                } else {
                    (
                        Action::new(d.chunk[i * a..(i + 1) * a].to_vec()),
                        Source::Policy,
                    )
                };
                let (executed, t) = self.env.step_safe(&action)?;
                let (mut terminated, mut success, mut reward) = (t.terminated, t.success, t.reward);
                if let Some(label @ (Label::Success | Label::Failure)) = input.label {
                    stats.labelled = true;
                    terminated = true;
                    success = label == Label::Success;
                    reward = f32::from(u8::from(success));
                }
                link.record(StepRecord {
                    observation: std::mem::replace(&mut obs, t.observation),
                    action: executed,
                    source,
                    reward,
                    terminated,
                    truncated: t.truncated && !terminated,
                    success,
                })?;
                recorded += 1;
                if terminated || t.truncated {
                    break 'episode EpisodeOutcome::Stored;
                }
            }
        };
        stats.watched = self.device.watching();
        stats.clamps = self.env.counts().total() - clamps_before;
        link.end_episode(EpisodeEnd {
            final_observation: obs,
            stats,
        })?;
        Ok(outcome)
    }
}
