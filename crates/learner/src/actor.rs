//! The actor's side of training: the control loop that drives an env,
//! executes the learner's chunks, lets the (simulated) human override steps,
//! and reports every executed step back.
//!
//! The actor talks to the learner only through [`Link`]. In `expo-ft train`
//! the learner itself is the link (a direct call in one process); `expo-ft
//! act` joins the same loop to a remote learner over the network.

use expo_algos::expo_ft::Decision;
use expo_core::{Action, Env, Observation, Source, StepRecord};
use expo_sim::{CubePick, HumanConfig, SimulatedHuman};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::train::{mix, STREAM_HUMAN, STREAM_ONLINE, STREAM_WATCH};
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
}

/// An actor on the built-in simulator, with the scripted expert playing the
/// human.
pub struct SimActor {
    env: CubePick,
    human: HumanConfig,
    seed: u64,
}

impl SimActor {
    pub fn new(env: CubePick, human: HumanConfig, seed: u64) -> Self {
        Self { env, human, seed }
    }

    pub fn env_mut(&mut self) -> &mut CubePick {
        &mut self.env
    }

    /// One online episode: a decision every `C` steps, the simulated human
    /// overriding steps when it intervenes, every step reported as executed.
    pub fn run_episode(&mut self, link: &mut dyn Link) -> Result<(), LearnerError> {
        let base = self.seed;
        let ticket = link.begin_episode(&|k| mix(base, STREAM_ONLINE, k))?;
        let k = ticket.index;
        let mut human = SimulatedHuman::new(self.human.clone(), mix(self.seed, STREAM_HUMAN, k))?;
        let mut watch_rng = ChaCha8Rng::seed_from_u64(mix(self.seed, STREAM_WATCH, k));
        human.begin_episode(ticket.online_steps, &mut watch_rng);
        let a = self.env.action_spec().dim();
        let mut obs = self.env.reset(ticket.seed)?;
        let mut stats = ActingStats::default();
        'episode: loop {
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
                let (action, source) = match human.tick(self.env.state(), self.env.config()) {
                    Some(h) => (h, Source::Human),
                    None => (
                        Action::new(d.chunk[i * a..(i + 1) * a].to_vec()),
                        Source::Policy,
                    ),
                };
                let t = self.env.step(&action)?;
                let done = t.terminated || t.truncated;
                link.record(StepRecord {
                    observation: std::mem::replace(&mut obs, t.observation),
                    action,
                    source,
                    reward: t.reward,
                    terminated: t.terminated,
                    truncated: t.truncated,
                    success: t.success,
                })?;
                if done {
                    break 'episode;
                }
            }
        }
        stats.watched = human.watching();
        link.end_episode(EpisodeEnd {
            final_observation: obs,
            stats,
        })
    }
}
