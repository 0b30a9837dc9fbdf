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
use expo_algos::{Agent, Metrics, Policy, Published};
use expo_core::{
    Action, ActorEpisode, Env, Episode, EpisodeKind, EpisodeMeta, Observation, Source, StepRecord,
};
use expo_replay::{
    EpisodeFile, EpisodeStore, EpisodeWriter, Quarantined, ReplayBuffer, SampleFrom, StoreHeader,
};
use expo_sim::{expert_episode, CubePick, ScriptedExpert};

use crate::task::{make_env, task_name, BoxEnv, Normalized};
use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};

use crate::actor::{
    build_device, ActingStats, Actor, EpisodeEnd, EpisodeOutcome, EpisodeTicket, Link,
};
use crate::config::Schedule;
use crate::metrics::MetricsLog;
use crate::plot::{self, Panel, Series};
use crate::sampling::sample_batch;
pub use crate::state::{EvalRecord, Phase, TrainerState};
use crate::streams::{mix, STREAM_ACTING, STREAM_DEMO, STREAM_EVAL, STREAM_EXPERT};
use crate::updater::{lock, read, write, Plan, Sampling, Updater};
use crate::{checkpoint, LearnerError, TrainConfig};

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

/// What an evaluation measured.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalOutcome {
    pub successes: usize,
    /// The trials that failed, as (index, best task progress): trial `i`
    /// uses evaluation seed `EVAL_SEED_BASE + i`, so a failure can be
    /// replayed and looked at.
    pub failed: Vec<(usize, f32)>,
    pub mean_length: f64,
    /// Mean over trials of the best task progress reached (0 far from the
    /// cube, 1 above it, 2 down at grasp height, 3 holding, 4 lifted): how
    /// far the failures got.
    pub mean_progress: f64,
}

/// Runs `trials` evaluation episodes without interventions, on the fixed
/// evaluation seeds.
pub fn evaluate(
    agent: &mut dyn Policy,
    env: &mut dyn Env,
    trials: usize,
    base_only: bool,
) -> Result<EvalOutcome, LearnerError> {
    let c = agent.replan();
    let a = env.action_spec().dim();
    let (mut successes, mut steps, mut progress) = (0, 0usize, 0.0f64);
    let mut failed = Vec::new();
    for i in 0..trials {
        let mut obs = env.reset(EVAL_SEED_BASE + i as u64)?;
        let mut best = 0.0f32;
        'episode: loop {
            let chunk = if base_only {
                agent.act_base(&obs)?
            } else {
                agent.act(&obs)?.chunk
            };
            for k in 0..c {
                let t = env.step(&Action::new(chunk[k * a..(k + 1) * a].to_vec()))?;
                steps += 1;
                obs = t.observation;
                // Task progress where the env is the built-in sim (0 elsewhere).
                if let Some(sim) = env.sim().and_then(|s| s.downcast_ref::<CubePick>()) {
                    best = best.max(expo_sim::intervention::progress(sim.state(), sim.config()));
                }
                if t.terminated || t.truncated {
                    successes += usize::from(t.success);
                    if !t.success {
                        failed.push((i, best));
                    }
                    progress += f64::from(best);
                    break 'episode;
                }
            }
        }
    }
    let n = trials.max(1) as f64;
    Ok(EvalOutcome {
        successes,
        failed,
        mean_length: steps as f64 / n,
        mean_progress: progress / n,
    })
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
    /// `<run>/LOCK`, held while this trainer lives: one writer per run
    /// directory (the kernel releases it if the process dies).
    _run_lock: std::fs::File,
}

impl Trainer<ExpoFt> {
    /// Opens a run directory: fresh (refusing one that already holds a
    /// checkpoint) or, with `resume`, from its checkpoint when it has one
    /// (and fresh when it has none, so `--resume` is always safe to pass).
    /// A directory this call created is removed again if opening fails.
    pub fn open(
        cfg: TrainConfig,
        out: &Path,
        resume: bool,
        progress: bool,
    ) -> Result<Self, LearnerError> {
        let created = !out.exists();
        let opened = Self::open_in(cfg, out, resume, progress);
        if opened.is_err() && created {
            let _ = std::fs::remove_dir_all(out);
        }
        opened
    }

    fn open_in(
        cfg: TrainConfig,
        out: &Path,
        resume: bool,
        progress: bool,
    ) -> Result<Self, LearnerError> {
        let ckpt_dir = out.join("checkpoint");
        let existing = checkpoint::locate(&ckpt_dir);
        if existing.is_some() && !resume {
            return Err(LearnerError::Config(format!(
                "{} already holds a run; pass --resume to continue it, or choose another --out",
                out.display()
            )));
        }
        let cfg = match &existing {
            Some(dir) if resume => checkpoint::load_config(dir)?,
            _ => cfg,
        };
        cfg.validate()?;
        if existing.is_none() {
            if cfg.sft.steps == 0 {
                eprintln!(
                    "note: sft.steps = 0: the base policy starts untrained on the demonstrations"
                );
            }
            if cfg.online.steps == 0 {
                eprintln!("note: online.steps = 0: the run ends after SFT and its evaluation");
            }
        }
        std::fs::create_dir_all(out).map_err(|e| LearnerError::Io {
            what: format!("create {}", out.display()),
            source: e,
        })?;
        let run_lock = lock_run_dir(out)?;
        std::fs::write(out.join("config.toml"), cfg.to_toml()?).map_err(|e| LearnerError::Io {
            what: format!("write {}/config.toml", out.display()),
            source: e,
        })?;
        let eval_env = make_env(&cfg)?;
        let task = task_name(&cfg);
        let layout = Layout::new(eval_env.observation_spec(), eval_env.action_spec());
        let mut agent = ExpoFt::new(cfg.agent.clone(), layout, cfg.seed, cfg.device.tch()?)?;
        let header = StoreHeader::new(
            &task,
            eval_env.observation_spec().clone(),
            eval_env.action_spec().clone(),
        );
        let store = EpisodeStore::create_or_open(&out.join("replay"), header)?;
        let buffer = ReplayBuffer::open(store)?;
        if existing.is_none() {
            refuse_orphaned_run(out, &ckpt_dir, &buffer)?;
        }
        let state = match &existing {
            Some(dir) if resume => checkpoint::load(dir, &mut agent)?,
            _ => TrainerState {
                phase: Phase::Sft,
                online_steps: 0,
                online_episodes: 0,
                next_eval_at: cfg.eval.every,
                evals: Vec::new(),
                wall_s: 0.0,
                buffer_episodes: 0,
                open_steps: BTreeMap::new(),
                discarded_episodes: 0,
                updates_from_step: None,
            },
        };
        if resume && buffer.episodes().len() > state.buffer_episodes && state.phase != Phase::Sft {
            eprintln!(
                "note: the replay holds {} episodes newer than the checkpoint; they are kept \
                 (nothing recorded is dropped) and the run continues from the checkpoint",
                buffer.episodes().len() - state.buffer_episodes
            );
        }
        let mut state = state;
        let open = reopen_remote_episodes(&buffer)?;
        if resume {
            count_remote_steps_since(&mut state, &buffer, &open);
        }
        let metrics =
            MetricsLog::append(&out.join("metrics.jsonl")).map_err(|e| LearnerError::Io {
                what: "open metrics.jsonl".into(),
                source: e,
            })?;
        let evals = MetricsLog::append(&out.join("evals.jsonl")).map_err(|e| LearnerError::Io {
            what: "open evals.jsonl".into(),
            source: e,
        })?;
        let bar = progress.then(|| {
            let bar = ProgressBar::new(cfg.online.steps);
            bar.set_style(
                ProgressStyle::with_template(
                    "{prefix:>6} [{bar:28}] {pos}/{len} steps {elapsed} (eta {eta}) {msg}",
                )
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
            );
            bar
        });
        Ok(Self {
            cfg,
            out: out.to_path_buf(),
            actor: None,
            eval_env,
            task,
            agent: Arc::new(Mutex::new(agent)),
            buffer: Arc::new(RwLock::new(buffer)),
            updater: None,
            eval_policy: None,
            state,
            metrics,
            evals,
            started: Instant::now(),
            bar,
            last_update: None,
            open,
            sessions: BTreeMap::new(),
            limits: Limits::default(),
            episodes_here: 0,
            _run_lock: run_lock,
        })
    }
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

    /// Records scripted-expert demonstrations until the buffer holds enough.
    fn collect_demos(&mut self) -> Result<(), LearnerError> {
        let want = self.cfg.demos.episodes;
        let mut attempt = 0u64;
        // The demonstrator's own env (seeded resets make the demos the same
        // whichever instance records them).
        let mut demo_env = match &self.cfg.gym {
            None => DemoEnv::Sim(Box::new(CubePick::new(self.cfg.task.clone())?)),
            Some(g) => DemoEnv::Gym(Normalized::new(Box::new(
                expo_gym::GymEnv::spawn(&g.bridge)
                    .map_err(|e| LearnerError::Config(format!("gym.bridge: {e}")))?,
            ))),
        };
        while self.buffer().num_episodes(SampleFrom::Demonstrations) < want {
            if attempt > 20 * want as u64 {
                return Err(LearnerError::Config(format!(
                    "the expert failed {attempt} attempts at recording {want} demonstrations: \
                     lower demos.noise ({}) or raise task.time_limit ({} ticks)",
                    self.cfg.demos.noise, self.cfg.task.time_limit
                )));
            }
            let seed = mix(self.cfg.seed, STREAM_DEMO, attempt);
            let mut expert = ScriptedExpert::new(
                self.cfg.demos.noise,
                mix(self.cfg.seed, STREAM_EXPERT, attempt),
            )?;
            attempt += 1;
            let meta = EpisodeMeta {
                id: self.buffer().next_episode_id(),
                task: self.task.clone(),
                kind: EpisodeKind::Demonstration,
                seed,
                actor: None,
            };
            let noise_seed = mix(self.cfg.seed, STREAM_EXPERT, attempt);
            let episode = match (&mut demo_env, &self.cfg.gym) {
                (DemoEnv::Gym(env), Some(g)) => {
                    g.demo.episode(env, meta, noise_seed, GYM_DEMO_MAX_STEPS)?
                }
                (DemoEnv::Sim(env), _) => expert_episode(env, &mut expert, meta)?,
                (DemoEnv::Gym(_), None) => {
                    return Err(LearnerError::Config("a gym demo env without [gym]".into()))
                }
            };
            if episode.success() {
                self.buffer_mut().insert(episode)?;
            }
        }
        Ok(())
    }

    fn sft(&mut self) -> Result<(), LearnerError> {
        let steps = self.cfg.sft.steps;
        let bar = self.bar.as_ref().map(|_| {
            let b = ProgressBar::new(steps as u64);
            b.set_style(
                ProgressStyle::with_template("   sft [{bar:28}] {pos}/{len} steps {elapsed} {msg}")
                    .unwrap_or_else(|_| ProgressStyle::default_bar()),
            );
            b
        });
        let spec = self.cfg.agent.chunk_spec();
        let mut agent = lock(&self.agent);
        let cameras = agent.layout().cameras.clone();
        let n = self.cfg.agent.batch_size;
        let mut loss = 0.0;
        for i in 0..steps {
            let batch = sample_batch(
                &read(&self.buffer),
                &spec,
                SampleFrom::Demonstrations,
                None,
                &cameras,
                agent.rng(),
                n,
            )?;
            loss = agent.imitation_step(&batch)?;
            if let Some(b) = &bar {
                b.set_position(i as u64 + 1);
                if i % 50 == 0 {
                    b.set_message(format!("loss {loss:.4}"));
                }
            }
        }
        if let Some(b) = bar {
            b.finish_and_clear();
        }
        let out = evaluate(&mut *agent, &mut self.eval_env, self.cfg.eval.trials, true)?;
        drop(agent);
        let successes = out.successes;
        let rec = EvalRecord {
            online_steps: 0,
            successes,
            trials: self.cfg.eval.trials,
            mean_length: out.mean_length,
            mean_progress: out.mean_progress,
            policy: "sft".into(),
            wall_s: self.wall(),
            failed: out.failed.iter().map(|(i, _)| *i).collect(),
        };
        self.say(format!(
            "SFT ({steps} steps, final loss {loss:.4}): {successes}/{} on evaluation",
            self.cfg.eval.trials
        ));
        self.record_eval(rec)?;
        self.state.phase = Phase::Online;
        self.checkpoint()
    }

    fn record_eval(&mut self, rec: EvalRecord) -> Result<(), LearnerError> {
        self.evals.write(&rec).map_err(|e| LearnerError::Io {
            what: "write evals.jsonl".into(),
            source: e,
        })?;
        self.state.evals.push(rec);
        Ok(())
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
        let mut actor = match self.actor.take() {
            Some(a) => a,
            None => {
                let env = make_env(&self.cfg)?;
                let device = build_device(&self.cfg.actor.device, &self.cfg.human, self.cfg.seed)?;
                Actor::new(env, &self.cfg.actor, device, self.cfg.seed)?
            }
        };
        let result = self.online_loop(&mut actor);
        self.actor = Some(actor);
        result?;
        self.finish()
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
            self.stop_updater()?;
            self.evaluate_now()?;
            self.state.phase = Phase::Done;
            self.checkpoint()?;
        }
        Ok(self.state.phase == Phase::Done)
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

    /// Evaluates the current policy; true when every trial succeeded.
    fn evaluate_now(&mut self) -> Result<bool, LearnerError> {
        if self
            .state
            .evals
            .last()
            .is_some_and(|e| e.online_steps == self.state.online_steps && e.policy == "expo-ft")
        {
            return Ok(false);
        }
        let trials = self.cfg.eval.trials;
        if self.updater.is_some() && self.eval_policy.is_none() {
            let seed = mix(self.cfg.seed, STREAM_EVAL, self.state.online_steps);
            let p = self.agent().acting_copy(seed)?;
            self.eval_policy = Some(p);
        }
        let out = match (&self.updater, self.eval_policy.as_mut()) {
            // Asynchronous: the published weights as they are now.
            (Some(u), Some(p)) => {
                p.copy_from(&lock(&u.shared.policy))?;
                evaluate(p, &mut self.eval_env, trials, false)?
            }
            _ => evaluate(&mut *lock(&self.agent), &mut self.eval_env, trials, false)?,
        };
        let successes = out.successes;
        self.say(format!(
            "eval at {} online steps ({:.1} robot minutes): {successes}/{trials}",
            self.state.online_steps,
            self.state.online_steps as f64 / f64::from(self.eval_env.control_hz()) / 60.0
        ));
        if let Some(bar) = &self.bar {
            bar.set_message(format!("last eval {successes}/{trials}"));
        }
        let rec = EvalRecord {
            online_steps: self.state.online_steps,
            successes,
            trials,
            mean_length: out.mean_length,
            mean_progress: out.mean_progress,
            policy: "expo-ft".into(),
            wall_s: self.wall(),
            failed: out.failed.iter().map(|(i, _)| *i).collect(),
        };
        self.record_eval(rec)?;
        Ok(successes == trials)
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

    fn write_curves(&self) -> Result<(), LearnerError> {
        write_curves(&self.out)
    }
}

/// Takes `<run>/LOCK` (an advisory lock): two trainers writing one replay
/// and one checkpoint would interleave their files.
fn lock_run_dir(out: &Path) -> Result<std::fs::File, LearnerError> {
    let path = out.join("LOCK");
    let file = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&path)
        .map_err(|e| LearnerError::Io {
            what: format!("open {}", path.display()),
            source: e,
        })?;
    match file.try_lock() {
        Ok(()) => Ok(file),
        Err(std::fs::TryLockError::WouldBlock) => Err(LearnerError::Config(format!(
            "{} is in use by another expo-ft process (train or serve); stop it first, or \
             choose another --out",
            out.display()
        ))),
        Err(std::fs::TryLockError::Error(e)) => Err(LearnerError::Io {
            what: format!("lock {}", path.display()),
            source: e,
        }),
    }
}

/// Where demonstrations are recorded.
enum DemoEnv {
    Sim(Box<CubePick>),
    Gym(Normalized),
}

/// A gym demonstration that has not ended by then is cut off.
const GYM_DEMO_MAX_STEPS: usize = 1000;

/// The actor name of episodes recorded in-process.
pub const LOCAL_ACTOR: &str = "local";

/// An online episode being recorded: written to the store step by step
/// (the file is created with the first step), held in memory for the
/// replay buffer once it ends.
struct OpenEpisode {
    task: String,
    actor_episode: Option<u64>,
    /// The actor session that began it (remote actors).
    session: Option<u64>,
    seed: u64,
    id: Option<u64>,
    writer: Option<EpisodeWriter>,
    steps: Vec<StepRecord>,
}

impl OpenEpisode {
    fn meta(&self, actor: &str, id: u64) -> EpisodeMeta {
        EpisodeMeta {
            id,
            task: self.task.clone(),
            kind: EpisodeKind::Online,
            seed: self.seed,
            actor: self.actor_episode.map(|episode| ActorEpisode {
                actor: actor.to_string(),
                episode,
                session: self.session,
            }),
        }
    }
}

/// A run directory whose checkpoint state is gone but whose online data is
/// not (`checkpoint/` without `state.json`, or online episodes in the
/// replay): starting over would re-run SFT and overwrite what is there.
fn refuse_orphaned_run(
    out: &Path,
    ckpt_dir: &Path,
    buffer: &ReplayBuffer,
) -> Result<(), LearnerError> {
    let online = buffer.num_episodes(SampleFrom::Online)
        + buffer
            .skipped_incomplete()
            .iter()
            .filter(|&&id| {
                matches!(buffer.read_stored(id), Ok(EpisodeFile::Incomplete { meta, .. })
                    if meta.kind == EpisodeKind::Online)
            })
            .count();
    let ckpt_files = std::fs::read_dir(ckpt_dir).map_or(0, |d| d.count());
    if online == 0 && ckpt_files == 0 {
        return Ok(());
    }
    Err(LearnerError::Config(format!(
        "{} holds {online} online episodes and a checkpoint directory of {ckpt_files} files, \
         but no checkpoint state ({}/state.json is missing): starting over would re-run SFT \
         and overwrite them. Restore state.json (a backup, or checkpoint.old/), or start a new \
         run with another --out",
        out.display(),
        ckpt_dir.display()
    )))
}

/// Moves damaged episode files of the run in `out` to `replay/quarantine/`
/// (every byte kept), so that the run can resume without them; returns what
/// was moved. A run directory without a replay has nothing to move.
pub fn quarantine_damaged(out: &Path) -> Result<Vec<Quarantined>, LearnerError> {
    let dir = out.join("replay");
    if !dir.exists() {
        return Ok(Vec::new());
    }
    Ok(EpisodeStore::open(&dir)?.quarantine_damaged()?)
}

/// Incomplete online episodes of remote actors, reopened so the actors can
/// go on with them (or have them closed as truncated).
fn reopen_remote_episodes(
    buffer: &ReplayBuffer,
) -> Result<BTreeMap<String, OpenEpisode>, LearnerError> {
    let mut open = BTreeMap::new();
    for &id in buffer.skipped_incomplete() {
        // An in-process episode cut by a crash stays as it is: the run redoes it.
        let remote = match buffer.read_stored(id)? {
            EpisodeFile::Incomplete { meta, .. } => {
                meta.actor.is_some() && meta.kind == EpisodeKind::Online
            }
            EpisodeFile::Complete(_) => false,
        };
        if !remote {
            continue;
        }
        let (writer, meta, steps) = buffer.reopen(id)?;
        let Some(actor) = meta.actor.clone() else {
            continue;
        };
        open.insert(
            actor.actor,
            OpenEpisode {
                task: meta.task.clone(),
                actor_episode: Some(actor.episode),
                session: actor.session,
                seed: meta.seed,
                id: Some(id),
                writer: Some(writer),
                steps,
            },
        );
    }
    Ok(open)
}

/// What [`Trainer::begin_session`] did.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SessionStart {
    /// The store id of an episode another session left open, now stored
    /// as cut short.
    pub closed: Option<u64>,
    pub next_episode: u64,
}

/// After a crash: remote actors' steps acknowledged since the checkpoint
/// (in episodes stored after it, and in episodes still open) are training
/// data the checkpoint's counters have not seen; count them. (An
/// in-process episode after the checkpoint is redone instead.)
fn count_remote_steps_since(
    state: &mut TrainerState,
    buffer: &ReplayBuffer,
    open: &BTreeMap<String, OpenEpisode>,
) {
    let mut counted = std::mem::take(&mut state.open_steps);
    for e in buffer.episodes().iter().skip(state.buffer_episodes) {
        let Some(a) = &e.meta.actor else { continue };
        let k = counted.remove(&a.actor).unwrap_or(0);
        state.online_steps += (e.len() as u64).saturating_sub(k);
        state.online_episodes += 1;
    }
    for (actor, ep) in open {
        let k = counted.remove(actor).unwrap_or(0);
        state.online_steps += (ep.steps.len() as u64).saturating_sub(k);
    }
    state.buffer_episodes = buffer.episodes().len();
}

/// The learner's side of the actor route, by actor name: what the server
/// calls for remote actors and [`Link`] for the in-process one.
impl<A: Agent> Trainer<A> {
    /// Starts `actor`'s next episode; an episode it left open is closed as
    /// truncated first. `actor_episode` is the actor's own number for it
    /// (remote actors; stored with the episode).
    pub fn begin_episode_for(
        &mut self,
        actor: &str,
        actor_episode: Option<u64>,
        seed_of: &dyn Fn(u64) -> u64,
    ) -> Result<EpisodeTicket, LearnerError> {
        let index = actor_episode.unwrap_or(self.state.online_episodes);
        let seed = seed_of(index);
        if self.open.contains_key(actor) {
            self.close_truncated(actor)?;
        }
        let session = actor_episode.and(self.sessions.get(actor).copied());
        self.open.insert(
            actor.to_string(),
            OpenEpisode {
                task: self.task.clone(),
                actor_episode,
                session,
                seed,
                id: None,
                writer: None,
                steps: Vec::new(),
            },
        );
        let recent = self.recent_outcomes();
        Ok(EpisodeTicket {
            index,
            seed,
            online_steps: self.state.online_steps,
            replan: self.cfg.agent.replan,
            recent_episodes: recent.episodes,
            recent_failures: recent.failures,
            human_steps: recent.human_steps,
        })
    }

    /// The last `human.window` online episodes in the replay, how many of
    /// them the policy failed (no success, or a person stepped in), and the
    /// human steps of every online episode: what the simulated human
    /// follows. Read from the replay, so a resumed run sees the same.
    pub fn recent_outcomes(&self) -> RecentOutcomes {
        let buffer = read(&self.buffer);
        let online: Vec<&Episode> = buffer
            .episodes()
            .iter()
            .filter(|e| e.meta.kind == EpisodeKind::Online)
            .collect();
        let window = self.cfg.human.window as usize;
        let recent = &online[online.len().saturating_sub(window)..];
        let human = |e: &Episode| e.steps.iter().filter(|s| s.source == Source::Human).count();
        RecentOutcomes {
            episodes: recent.len() as u32,
            failures: recent
                .iter()
                .filter(|e| !e.success() || human(e) > 0)
                .count() as u32,
            human_steps: online.iter().map(|e| human(e) as u64).sum(),
        }
    }

    /// A remote actor said hello from `session`. Its open episode, if
    /// another session began it, is closed as cut short (a new process
    /// never continues an old one's rollout). Returns that episode's store
    /// id, if one was stored, and the number the actor goes on from.
    pub fn begin_session(
        &mut self,
        actor: &str,
        session: Option<u64>,
    ) -> Result<SessionStart, LearnerError> {
        match session {
            Some(s) => self.sessions.insert(actor.to_string(), s),
            None => self.sessions.remove(actor),
        };
        let other_session = self
            .open
            .get(actor)
            .is_some_and(|ep| matches!((ep.session, session), (Some(a), Some(b)) if a != b));
        let closed = if other_session {
            self.close_truncated(actor)?
        } else {
            None
        };
        Ok(SessionStart {
            closed,
            next_episode: self.next_actor_episode(actor),
        })
    }

    /// Remote actors with an episode open (reopened at start-up or live).
    pub fn open_remote_actors(&self) -> Vec<String> {
        self.open
            .iter()
            .filter(|(a, e)| a.as_str() != LOCAL_ACTOR && e.actor_episode.is_some())
            .map(|(a, _)| a.clone())
            .collect()
    }

    /// One past the largest episode number of `actor` the run knows of
    /// (stored or open); 0 for a new actor.
    pub fn next_actor_episode(&self, actor: &str) -> u64 {
        let stored = self
            .buffer()
            .episodes()
            .iter()
            .filter_map(|e| e.meta.actor.as_ref())
            .filter(|a| a.actor == actor)
            .map(|a| a.episode + 1)
            .max();
        let open = self
            .open
            .get(actor)
            .and_then(|e| e.actor_episode)
            .map(|n| n + 1);
        stored.max(open).unwrap_or(0)
    }

    /// `actor`'s open episode: its own number and the steps held.
    pub fn open_episode(&self, actor: &str) -> Option<(Option<u64>, u64)> {
        self.open
            .get(actor)
            .map(|e| (e.actor_episode, e.steps.len() as u64))
    }

    /// Appends one executed step to `actor`'s open episode (checked against
    /// the task's specs, written to the store), then the per-step schedule.
    pub fn record_for(&mut self, actor: &str, step: StepRecord) -> Result<(), LearnerError> {
        let ep = self.open.get_mut(actor).ok_or_else(|| {
            LearnerError::Link(format!("actor {actor} sent a step outside an episode"))
        })?;
        if ep.id.is_none() {
            let mut buffer = write(&self.buffer);
            let id = buffer.reserve_id();
            ep.writer = buffer.begin(ep.meta(actor, id))?;
            ep.id = Some(id);
        }
        if let Some(w) = ep.writer.as_mut() {
            w.append(&step)?;
        }
        ep.steps.push(step);
        self.state.online_steps += 1;
        match (&mut self.updater, &self.cfg.online.schedule) {
            (Some(u), _) => {
                u.shared
                    .online_steps
                    .store(self.state.online_steps, std::sync::atomic::Ordering::SeqCst);
                u.check()?;
            }
            (None, Schedule::PerStep { every })
                if self.state.updates_from_step.is_some_and(|from| {
                    (self.state.online_steps - from).is_multiple_of(*every as u64)
                }) =>
            {
                self.update_rounds(1)?;
            }
            _ => {}
        }
        Ok(())
    }

    /// Makes every step of `actor`'s open episode durable; returns how many
    /// it holds.
    pub fn sync_for(&mut self, actor: &str) -> Result<u64, LearnerError> {
        let ep = self.open.get_mut(actor).ok_or_else(|| {
            LearnerError::Link(format!("actor {actor} has no open episode to sync"))
        })?;
        if let Some(w) = ep.writer.as_mut() {
            w.sync()?;
        }
        Ok(ep.steps.len() as u64)
    }

    /// Ends `actor`'s open episode: the store's end record, the replay
    /// buffer, metrics, then [`Self::after_episode`]. Returns its store id.
    pub fn end_episode_for(&mut self, actor: &str, end: EpisodeEnd) -> Result<u64, LearnerError> {
        let ep = self.open.remove(actor).ok_or_else(|| {
            LearnerError::Link(format!("actor {actor} ended an episode it never began"))
        })?;
        let id = ep.id.ok_or_else(|| {
            LearnerError::Link(format!("actor {actor} ended an episode without steps"))
        })?;
        let meta = ep.meta(actor, id);
        if let Some(w) = ep.writer {
            w.finish(&end.final_observation)?;
        }
        let episode = Episode {
            meta,
            steps: ep.steps,
            final_observation: end.final_observation,
        };
        let s = end.stats;
        let metrics = EpisodeMetrics {
            episode: self.state.online_episodes,
            actor: (actor != LOCAL_ACTOR).then(|| actor.to_string()),
            online_steps: self.state.online_steps,
            robot_minutes: self.state.online_steps as f64
                / f64::from(self.eval_env.control_hz())
                / 60.0,
            success: episode.success(),
            length: episode.len(),
            intervention_rate: episode.intervention_rate(),
            intervened: episode.intervention_rate() > 0.0,
            watched: s.watched,
            clamps: s.clamps,
            estop: s.estop,
            labelled: s.labelled,
            edited_share_acting: s.edited as f64 / s.decisions.max(1) as f64,
            q_acting: s.q_sum / s.decisions.max(1) as f64,
            updates: 0,
            acting_version: 0,
            update: Metrics::new(),
            wall_s: 0.0,
        };
        // The writer made it durable (a buffer without a store has none).
        self.buffer_mut().insert_written(episode)?;
        self.state.online_episodes += 1;
        self.after_episode(metrics)?;
        Ok(id)
    }

    /// Throws `actor`'s open episode away (a person discarded it): its
    /// file is deleted and its steps no longer count as online steps.
    pub fn discard_for(&mut self, actor: &str) -> Result<u64, LearnerError> {
        let ep = self.open.remove(actor).ok_or_else(|| {
            LearnerError::Link(format!("actor {actor} has no open episode to discard"))
        })?;
        if let Some(w) = ep.writer {
            w.discard()?;
        }
        let steps = ep.steps.len() as u64;
        self.state.online_steps = self.state.online_steps.saturating_sub(steps);
        self.state.discarded_episodes += 1;
        if let Some(u) = &self.updater {
            u.shared
                .online_steps
                .store(self.state.online_steps, std::sync::atomic::Ordering::SeqCst);
        }
        self.say(format!(
            "{actor}: episode discarded ({steps} steps thrown away)"
        ));
        Ok(steps)
    }

    /// Closes `actor`'s open episode as cut short (the actor died or began
    /// another): every step it holds is kept, and the last step's
    /// observation stands in for the one after it. An episode without steps
    /// is dropped.
    pub fn close_truncated(&mut self, actor: &str) -> Result<Option<u64>, LearnerError> {
        let Some(ep) = self.open.get(actor) else {
            return Ok(None);
        };
        let Some(last) = ep.steps.last() else {
            self.open.remove(actor);
            return Ok(None);
        };
        let end = EpisodeEnd {
            final_observation: last.observation.clone(),
            stats: ActingStats::default(),
        };
        self.end_episode_for(actor, end).map(Some)
    }
}

impl<A: Agent> Link for Trainer<A> {
    fn begin_episode(
        &mut self,
        seed_of: &dyn Fn(u64) -> u64,
    ) -> Result<EpisodeTicket, LearnerError> {
        self.begin_episode_for(LOCAL_ACTOR, None, seed_of)
    }

    fn decide(&mut self, obs: &Observation) -> Result<Decision, LearnerError> {
        match &self.updater {
            Some(u) => Ok(lock(&u.shared.policy).act(obs)?),
            None => Ok(self.agent().act(obs)?),
        }
    }

    fn record(&mut self, step: StepRecord) -> Result<(), LearnerError> {
        self.record_for(LOCAL_ACTOR, step)
    }

    fn end_episode(&mut self, end: EpisodeEnd) -> Result<(), LearnerError> {
        self.end_episode_for(LOCAL_ACTOR, end).map(|_| ())
    }

    fn discard_episode(&mut self) -> Result<(), LearnerError> {
        self.discard_for(LOCAL_ACTOR).map(|_| ())
    }
}

/// Draws `<run>/curves.png` from `<run>/metrics.jsonl` and `<run>/evals.jsonl`.
pub fn write_curves(run: &Path) -> Result<(), LearnerError> {
    let rows = crate::metrics::read_lines(&run.join("metrics.jsonl")).unwrap_or_default();
    let window = 10usize;
    let get = |r: &serde_json::Value, k: &str| r[k].as_f64().unwrap_or(0.0);
    let xs: Vec<f64> = rows.iter().map(|r| get(r, "online_steps")).collect();
    let rolling = |key: &str| -> Vec<(f64, f64)> {
        let vals: Vec<f64> = rows
            .iter()
            .map(|r| match &r[key] {
                serde_json::Value::Bool(b) => f64::from(u8::from(*b)),
                v => v.as_f64().unwrap_or(0.0),
            })
            .collect();
        (0..vals.len())
            .map(|i| {
                let lo = i.saturating_sub(window - 1);
                let mean = vals[lo..=i].iter().sum::<f64>() / (i - lo + 1) as f64;
                (xs[i], mean)
            })
            .collect()
    };
    let eval_rows = crate::metrics::read_lines(&run.join("evals.jsonl")).unwrap_or_default();
    let evals: Vec<(f64, f64)> = eval_rows
        .iter()
        .map(|e| {
            (
                get(e, "online_steps"),
                get(e, "successes") / get(e, "trials").max(1.0),
            )
        })
        .collect();
    let panels = [
        Panel {
            title: "success".into(),
            x_label: "online steps".into(),
            y_range: Some((0.0, 1.0)),
            series: vec![
                Series {
                    name: "train (10 ep)".into(),
                    color: [60, 120, 230],
                    points: rolling("success"),
                },
                Series {
                    name: "eval x/30".into(),
                    color: [220, 50, 50],
                    points: evals,
                },
            ],
        },
        Panel {
            title: "intervention rate".into(),
            x_label: "online steps".into(),
            y_range: Some((0.0, 1.0)),
            series: vec![Series {
                name: "human steps (10 ep)".into(),
                color: [240, 120, 30],
                points: rolling("intervention_rate"),
            }],
        },
    ];
    plot::write_png(&run.join("curves.png"), &panels).map_err(|e| LearnerError::Io {
        what: "write curves.png".into(),
        source: e,
    })
}
