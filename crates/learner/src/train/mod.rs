//! The whole run in one process: demonstrations -> SFT of the base policy ->
//! online episodes with OTF acting, simulated interventions and update
//! rounds -> periodic 30-trial evaluations. Everything durable lives in the
//! run directory:
//!
//! ```text
//! <run>/LOCK             held by the one trainer using the directory
//! <run>/config.toml      the config this run uses
//! <run>/replay/          the episode store (demos + online episodes)
//! <run>/checkpoint/      networks, optimisers, counters (see checkpoint.rs)
//! <run>/metrics.jsonl    one line per online episode
//! <run>/evals.jsonl      one line per evaluation
//! <run>/curves.png       success and intervention rate against online steps
//! ```

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, MutexGuard, RwLock, RwLockReadGuard, RwLockWriteGuard};
use std::time::Instant;

use expo_algos::expo_ft::{Decision, ExpoFt, Layout};
use expo_algos::{Agent, Algorithm, Metrics, Policy, Published, SacAgent};
use expo_core::{
    Action, ActorEpisode, Env, Episode, EpisodeKind, EpisodeMeta, Observation, Source, StepRecord,
};
use expo_replay::{
    EpisodeFile, EpisodeStore, EpisodeWriter, Quarantined, ReplayBuffer, SampleFrom, StoreHeader,
};
use expo_sim::{expert_episode, ScriptedExpert, ScriptedTask};

use crate::task::{make_env, make_sim, task_name, BoxEnv, SharedEnv};
use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};

use crate::actor::{
    build_device, ActingStats, Actor, EpisodeEnd, EpisodeOutcome, EpisodeTicket, Link,
};
use crate::config::Schedule;
use crate::metrics::MetricsLog;
use crate::plot::{self, Panel, Series};
use crate::sampling::Sampling;
use crate::sampling::{sample_batch, Draw};
pub use crate::state::{EvalRecord, Phase, TrainerState};
use crate::streams::{mix, STREAM_ACTING, STREAM_DEMO, STREAM_EVAL, STREAM_EXPERT, STREAM_RANK};
use crate::updater::{lock, read, write, Plan, Updater};
use crate::{checkpoint, LearnerError, TrainConfig};

mod curves;
mod episodes;
mod eval;
mod open;
mod sft;

pub use curves::{write_curves, write_tensorboard};
use episodes::OpenEpisode;
pub use episodes::{SessionStart, LOCAL_ACTOR};
pub use eval::{evaluate, evaluate_observed, EvalEvent, EvalOutcome};
pub use open::{load_policy, lock_run_dir, make_expo_ft, make_sac, quarantine_damaged, MakeAgent};

/// Evaluation trials use fixed seeds, the same for every run, so scores of
/// different runs and seeds are comparable.
pub const EVAL_SEED_BASE: u64 = 10_000_000;

/// The recent online episodes as the simulated human sees them
/// ([`Trainer::recent_outcomes`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RecentOutcomes {
    pub episodes: u32,
    pub failures: u32,
    pub human_steps: u64,
}

/// What `train` reports at the end.
#[derive(Clone, Debug, Serialize)]
pub struct TrainSummary {
    pub sft: Option<EvalRecord>,
    pub last: Option<EvalRecord>,
    /// The first online evaluation with the most successes.
    pub best: Option<EvalRecord>,
    /// Online steps at the first evaluation with every trial a success.
    pub first_perfect_at: Option<u64>,
    pub online_steps: u64,
    pub online_episodes: u64,
    /// Online steps a person (or the simulated human) controlled.
    pub human_steps: u64,
    pub wall_s: f64,
}

/// One line of `metrics.jsonl`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EpisodeMetrics {
    pub episode: u64,
    /// The remote actor that recorded it (absent in-process).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub actor: Option<String>,
    pub online_steps: u64,
    /// Online steps as minutes of robot time at the control rate.
    pub robot_minutes: f64,
    pub success: bool,
    pub length: usize,
    pub intervention_rate: f32,
    /// A human chose at least one of its steps.
    #[serde(default)]
    pub intervened: bool,
    pub watched: bool,
    /// Actions the safety clamps changed.
    #[serde(default)]
    pub clamps: u64,
    /// The e-stop ended it (stored as cut short).
    #[serde(default)]
    pub estop: bool,
    /// A person's success/failure label ended it.
    #[serde(default)]
    pub labelled: bool,
    /// Share of this episode's decisions whose winner was an edited chunk.
    pub edited_share_acting: f64,
    pub q_acting: f64,
    pub updates: u64,
    /// Update rounds behind the weights acting used at the episode's end:
    /// equal to `updates` in the synchronous schedules, at most a round or
    /// two behind under the asynchronous one.
    #[serde(default)]
    pub acting_version: u64,
    /// The method's figures of the last update round, by name (none
    /// before the first round).
    #[serde(flatten)]
    pub update: Metrics,
    pub wall_s: f64,
}

/// Caller-side limits, for pausing a run (tests, `--stop-after-episodes`).
#[derive(Clone, Copy, Debug, Default)]
pub struct Limits {
    /// Stop (with a checkpoint) after this many online episodes in this process.
    pub episodes: Option<u64>,
}

/// The learner of one run: models, replay, schedule, evaluation,
/// checkpoints and metrics. It is the [`Link`] its actors talk to; `run`
/// joins it to a simulated actor in the same process.
pub struct Trainer<A: Agent = ExpoFt> {
    cfg: TrainConfig,
    out: PathBuf,
    /// The in-process actor, built by the first `run` (a server never
    /// needs one) and absent while an episode runs (it borrows the trainer
    /// as its link).
    actor: Option<Actor<BoxEnv>>,
    eval_env: BoxEnv,
    /// A gymnasium task's one env, which `eval_env` is a handle to too.
    shared_env: Option<SharedEnv>,
    /// The task's name (episode metadata, the replay's header).
    task: String,
    /// Locked by the update thread for one round at a time under the
    /// asynchronous schedule; uncontended otherwise.
    agent: Arc<Mutex<A>>,
    /// Read-locked per minibatch by update rounds.
    buffer: Arc<RwLock<ReplayBuffer>>,
    /// The update thread of the asynchronous schedule, while it runs.
    updater: Option<Updater<A>>,
    /// What evaluations act with under the asynchronous schedule: a copy of
    /// the published policy taken when the evaluation starts.
    eval_policy: Option<A::Published>,
    state: TrainerState,
    metrics: MetricsLog,
    evals: MetricsLog,
    /// `<run>/tb/`: the same rows as TensorBoard scalars.
    tb: crate::tensorboard::EventWriter,
    started: Instant,
    bar: Option<ProgressBar>,
    last_update: Option<Metrics>,
    /// Online episodes being recorded, by actor name.
    open: BTreeMap<String, OpenEpisode>,
    /// The live session of each remote actor that said hello.
    sessions: BTreeMap<String, u64>,
    /// Limits of this process's `run`.
    limits: Limits,
    episodes_here: u64,
    /// This run's place in a data-parallel group ([`Trainer::join`]).
    dist: Option<crate::dist::Rank>,
    /// Another rank has stopped (`Some(true)`: its budget spent): this one
    /// stops after its episode in progress.
    peer_stopped: Option<bool>,
    /// `<run>/LOCK`, held while this trainer lives: one writer per run
    /// directory (the kernel releases it if the process dies).
    _run_lock: std::fs::File,
}

impl<A: Agent> Trainer<A> {
    /// The agent (under the asynchronous schedule this waits for the
    /// update round in progress).
    pub fn agent(&self) -> MutexGuard<'_, A> {
        lock(&self.agent)
    }

    /// Update rounds done so far, without waiting for a round.
    pub fn updates(&self) -> u64 {
        match &self.updater {
            Some(u) => u.shared.updates.load(std::sync::atomic::Ordering::SeqCst),
            None => self.agent().updates(),
        }
    }

    /// Update rounds behind the weights decisions use now.
    pub fn acting_version(&self) -> u64 {
        match &self.updater {
            Some(u) => lock(&u.shared.policy).version(),
            None => self.agent().updates(),
        }
    }

    /// The acting weights that train (frozen base weights left out) as one
    /// safetensors buffer, and the update rounds behind them: what an
    /// inference replica receives. Under the asynchronous schedule they are
    /// the published policy's, read whole under its lock.
    pub fn acting_weights(&self) -> Result<(u64, Vec<u8>), LearnerError> {
        match &self.updater {
            Some(u) => {
                let p = lock(&u.shared.policy);
                let bytes = expo_algos::weights::encode(&p.trainable_weights())?;
                Ok((p.version(), bytes))
            }
            None => {
                let agent = self.agent();
                let copy = agent.acting_copy(0)?;
                let bytes = expo_algos::weights::encode(&copy.trainable_weights())?;
                Ok((agent.updates(), bytes))
            }
        }
    }

    pub fn state(&self) -> &TrainerState {
        &self.state
    }

    /// The run's env's control rate (ticks per second).
    pub fn control_hz(&self) -> f32 {
        self.eval_env.control_hz()
    }

    /// What the run's env observes and takes.
    pub fn specs(&self) -> (&expo_core::ObservationSpec, &expo_core::ActionSpec) {
        (
            self.eval_env.observation_spec(),
            self.eval_env.action_spec(),
        )
    }

    pub fn buffer(&self) -> RwLockReadGuard<'_, ReplayBuffer> {
        read(&self.buffer)
    }

    fn buffer_mut(&self) -> RwLockWriteGuard<'_, ReplayBuffer> {
        write(&self.buffer)
    }

    /// Writes `row` (a metrics or evaluation row) to `<run>/tb/` too.
    fn mirror_to_tensorboard<T: serde::Serialize>(
        &mut self,
        prefix: &str,
        row: &T,
    ) -> Result<(), LearnerError> {
        let path = self.tb.path().display().to_string();
        let io = |source| LearnerError::Io {
            what: format!("write {path}"),
            source,
        };
        let value = serde_json::to_value(row).map_err(|e| io(std::io::Error::other(e)))?;
        self.tb.row_now(prefix, &value).map_err(io)?;
        Ok(())
    }

    fn wall(&self) -> f64 {
        self.state.wall_s + self.started.elapsed().as_secs_f64()
    }

    /// A line for the person running this: above the progress bar, or on
    /// stderr where there is no bar or it is hidden (output to a file or a
    /// pipe, where indicatif drops `println`).
    fn say(&self, msg: String) {
        match &self.bar {
            Some(bar) if !bar.is_hidden() => bar.println(msg),
            _ => eprintln!("{msg}"),
        }
    }

    /// Writes a checkpoint; while the update thread runs it is handed the
    /// state and writes it with the agent between rounds.
    fn checkpoint(&mut self) -> Result<(), LearnerError> {
        let episodes = self.buffer().episodes().len();
        self.state.buffer_episodes = episodes;
        self.state.open_steps = self
            .open
            .iter()
            .filter(|(a, _)| a.as_str() != LOCAL_ACTOR)
            .map(|(a, e)| (a.clone(), e.steps.len() as u64))
            .collect();
        let mut state = self.state.clone();
        state.wall_s = self.wall();
        if let Some(u) = &self.updater {
            *lock(&u.shared.pending) = Some(state);
            return Ok(());
        }
        checkpoint::save(
            &self.out.join("checkpoint"),
            &*self.agent(),
            &state,
            &self.cfg,
        )
    }

    /// Runs update rounds on the whole buffer (the synchronous schedules).
    fn update_rounds(&mut self, rounds: usize) -> Result<(), LearnerError> {
        let sampling = Sampling::new(&self.cfg, self.agent().layout().cameras.clone());
        for _ in 0..rounds {
            let info = sampling.round(&mut *lock(&self.agent), &self.buffer)?;
            self.last_update = Some(info);
        }
        Ok(())
    }

    /// Marks where update rounds begin once `online.updates_after_episodes`
    /// online episodes are in (and starts the update thread of the
    /// asynchronous schedule).
    fn start_updates_when_due(&mut self) -> Result<(), LearnerError> {
        if self.state.updates_from_step.is_none()
            && self.state.phase == Phase::Online
            && self.state.online_episodes >= self.cfg.online.updates_after_episodes
        {
            self.state.updates_from_step = Some(self.state.online_steps);
        }
        self.start_updater()
    }

    /// Under the asynchronous schedule: publishes the agent's weights and
    /// starts the update thread (once update rounds are due).
    fn start_updater(&mut self) -> Result<(), LearnerError> {
        let Schedule::Async { every } = self.cfg.online.schedule else {
            return Ok(());
        };
        let Some(from_step) = self.state.updates_from_step else {
            return Ok(());
        };
        if self.updater.is_some() || self.state.phase != Phase::Online {
            return Ok(());
        }
        let plan = Plan {
            sampling: Sampling::new(&self.cfg, self.agent().layout().cameras.clone()),
            every: every as u64,
            from_step,
            checkpoint_dir: self.out.join("checkpoint"),
            config: self.cfg.clone(),
        };
        let seed = mix(self.cfg.seed, STREAM_ACTING, self.state.online_steps);
        self.updater = Some(Updater::start(
            self.agent.clone(),
            self.buffer.clone(),
            self.state.online_steps,
            seed,
            plan,
        )?);
        Ok(())
    }

    /// Stops the update thread (after its round in progress) and writes a
    /// checkpoint of where the run stands.
    fn stop_updater(&mut self) -> Result<(), LearnerError> {
        let Some(mut u) = self.updater.take() else {
            return Ok(());
        };
        let stopped = u.stop();
        if let Some(info) = lock(&u.shared.last_update).take() {
            self.last_update = Some(info);
        }
        stopped?;
        self.checkpoint()
    }

    /// The update thread's error, if it stopped on one.
    fn check_updater(&mut self) -> Result<(), LearnerError> {
        match self.updater.as_mut() {
            Some(u) => u.check(),
            None => Ok(()),
        }
    }

    /// Runs (or continues) the whole training; returns the summary.
    pub fn run(&mut self, limits: Limits) -> Result<TrainSummary, LearnerError> {
        self.prepare()?;
        self.limits = limits;
        self.episodes_here = 0;
        self.peer_stopped = None;
        let mut actor = match self.actor.take() {
            Some(a) => a,
            None => {
                let env: BoxEnv = match &self.shared_env {
                    Some(s) => Box::new(s.clone()),
                    None => make_env(&self.cfg)?,
                };
                let seed = self.acting_seed();
                let device = build_device(&self.cfg.actor.device, &self.cfg.human, seed)?;
                Actor::new(env, &self.cfg.actor, device, seed)?
            }
        };
        let result = self.online_loop(&mut actor);
        self.actor = Some(actor);
        result?;
        if self.peer_stopped == Some(true) && self.state.phase == Phase::Online {
            self.finish_online()?;
        }
        self.leave_group()?;
        self.finish()
    }

    /// Makes this run one rank of a data-parallel group (see
    /// [`crate::dist`]): every rank must open the same config; each has its
    /// own run directory. Call before [`Self::run`].
    pub fn join(&mut self, group: Arc<expo_dist::ProcessGroup>) -> Result<(), LearnerError> {
        if self.dist.is_some() {
            return Err(LearnerError::Config(
                "this run has joined a process group already".into(),
            ));
        }
        if !matches!(self.cfg.online.schedule, Schedule::PerStep { .. }) {
            return Err(LearnerError::Config(format!(
                "data-parallel training keeps its ranks in step with the per-step schedule; \
                 online.schedule is {:?}: use {{ kind = \"per-step\", every = N }}",
                self.cfg.online.schedule
            )));
        }
        if self.cfg.device != crate::config::ComputeDevice::Cpu {
            return Err(LearnerError::Config(format!(
                "data-parallel training runs on the CPU over Gloo; device = {:?} would need an \
                 NCCL group, which is not built",
                self.cfg.device
            )));
        }
        let in_sft = self.state.phase == Phase::Sft;
        let toml = self.cfg.to_toml()?;
        let rank = crate::dist::join(&mut *lock(&self.agent), group, &toml, in_sft, self.cfg.seed)?;
        if !rank.leads() {
            // One progress bar per terminal: rank 0's.
            if let Some(bar) = self.bar.take() {
                bar.finish_and_clear();
            }
        }
        self.dist = Some(rank);
        Ok(())
    }

    /// This run's rank and the group's size, when it has joined one.
    pub fn rank(&self) -> Option<(usize, usize)> {
        self.dist.as_ref().map(|d| (d.rank(), d.world()))
    }

    /// Whether this process evaluates (always, but on data-parallel ranks
    /// other than rank 0).
    fn leads(&self) -> bool {
        self.dist.as_ref().is_none_or(|d| d.leads())
    }

    /// The seed of this run's env episodes and simulated human: the
    /// config's, but on data-parallel ranks other than rank 0 (each its
    /// own, so the ranks practise on different starts).
    fn acting_seed(&self) -> u64 {
        match &self.dist {
            Some(d) if !d.leads() => mix(self.cfg.seed, STREAM_RANK, d.rank() as u64),
            _ => self.cfg.seed,
        }
    }

    /// Data-parallel: answers the other ranks' gates until every rank has
    /// stopped (see [`crate::dist`]).
    fn leave_group(&mut self) -> Result<(), LearnerError> {
        let Some(d) = &self.dist else {
            return Ok(());
        };
        let done = self.state.phase == Phase::Done;
        while !d.gate(false, true, done)?.all_stopped {}
        Ok(())
    }

    /// Demonstrations and SFT, unless the run is past them: what comes
    /// before the first online episode.
    pub fn prepare(&mut self) -> Result<(), LearnerError> {
        self.collect_demos()?;
        if self.state.phase == Phase::Sft {
            self.sft()?;
        }
        self.start_updates_when_due()?;
        if let Some(bar) = &self.bar {
            bar.set_prefix("online");
            bar.set_position(self.state.online_steps.min(self.cfg.online.steps));
        }
        Ok(())
    }

    /// Ends the run once the online budget is spent (with a last
    /// evaluation and checkpoint); true when the run is done.
    pub fn done_or_finish(&mut self) -> Result<bool, LearnerError> {
        self.check_updater()?;
        if self.state.phase == Phase::Online && self.state.online_steps >= self.cfg.online.steps {
            self.finish_online()?;
        }
        Ok(self.state.phase == Phase::Done)
    }

    /// The online phase's end: a last evaluation and checkpoint.
    fn finish_online(&mut self) -> Result<(), LearnerError> {
        self.stop_updater()?;
        self.evaluate_now()?;
        self.state.phase = Phase::Done;
        self.checkpoint()
    }

    /// Clears the progress bar, draws the curves, and sums the run up.
    pub fn finish(&mut self) -> Result<TrainSummary, LearnerError> {
        self.stop_updater()?;
        if let Some(bar) = &self.bar {
            bar.finish_and_clear();
        }
        self.write_curves()?;
        Ok(self.summary())
    }

    pub fn config(&self) -> &TrainConfig {
        &self.cfg
    }

    /// The store id of `actor`'s episode number `episode`, once stored.
    pub fn stored_episode(&self, actor: &str, episode: u64) -> Option<u64> {
        self.buffer().episodes().iter().rev().find_map(|e| {
            e.meta
                .actor
                .as_ref()
                .filter(|a| a.actor == actor && a.episode == episode)
                .map(|_| e.meta.id)
        })
    }

    fn online_loop(&mut self, actor: &mut Actor<BoxEnv>) -> Result<(), LearnerError> {
        while self.state.phase == Phase::Online {
            if self.done_or_finish()? {
                break;
            }
            if actor.run_episode(self)? == EpisodeOutcome::EStopped {
                self.say(
                    "e-stop: the actor halted; the run stops here (resume with --resume)".into(),
                );
                break;
            }
            if self
                .limits
                .episodes
                .is_some_and(|n| self.episodes_here >= n)
            {
                break;
            }
            if self.peer_stopped.is_some() {
                self.say("another rank has stopped: this one stops too".into());
                break;
            }
        }
        Ok(())
    }

    /// After an episode is stored: the per-episode schedule, metrics,
    /// evaluation when due, checkpoint and curves.
    fn after_episode(&mut self, mut m: EpisodeMetrics) -> Result<(), LearnerError> {
        let k = self.state.online_episodes;
        let was_updating = self.state.updates_from_step.is_some();
        self.start_updates_when_due()?;
        match self.cfg.online.schedule {
            Schedule::PerEpisode { rounds } if was_updating => self.update_rounds(rounds)?,
            Schedule::EveryEpisodes { episodes, rounds }
                if was_updating && k.is_multiple_of(episodes as u64) =>
            {
                self.update_rounds(rounds)?
            }
            _ => {}
        }
        if let Some(u) = &self.updater {
            self.last_update = lock(&u.shared.last_update).clone();
        }
        m.updates = self.updates();
        m.acting_version = self.acting_version();
        m.update = self.last_update.clone().unwrap_or_default();
        m.wall_s = self.wall();
        self.metrics.write(&m).map_err(|e| LearnerError::Io {
            what: "write metrics.jsonl".into(),
            source: e,
        })?;
        self.mirror_to_tensorboard("train", &m)?;
        if let Some(bar) = &self.bar {
            bar.set_position(self.state.online_steps.min(self.cfg.online.steps));
        }
        if self.state.online_steps >= self.state.next_eval_at {
            while self.state.next_eval_at <= self.state.online_steps {
                self.state.next_eval_at += self.cfg.eval.every;
            }
            let perfect = self.evaluate_now()?;
            if perfect && self.cfg.online.stop_when_perfect {
                self.state.phase = Phase::Done;
            }
        }
        self.checkpoint()?;
        self.write_curves()?;
        self.episodes_here += 1;
        Ok(())
    }

    fn summary(&self) -> TrainSummary {
        let evals = &self.state.evals;
        TrainSummary {
            sft: evals.iter().find(|e| e.policy == "sft").cloned(),
            last: evals.iter().rev().find(|e| e.policy == "expo-ft").cloned(),
            best: evals
                .iter()
                .filter(|e| e.policy == "expo-ft")
                .fold(None, |best: Option<&EvalRecord>, e| match best {
                    Some(b) if b.successes >= e.successes => Some(b),
                    _ => Some(e),
                })
                .cloned(),
            first_perfect_at: evals
                .iter()
                .find(|e| e.policy == "expo-ft" && e.successes == e.trials)
                .map(|e| e.online_steps),
            online_steps: self.state.online_steps,
            online_episodes: self.state.online_episodes,
            human_steps: self.recent_outcomes().human_steps,
            wall_s: self.wall(),
        }
    }
}
