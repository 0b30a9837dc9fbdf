//! Opening a run directory: fresh or resumed from its checkpoint, with its
//! lock, the refusals that keep data safe, and the episodes remote actors
//! left open.

use super::*;

/// Builds a method's agent for a run from the run's config (seed, device,
/// the method's settings) and the task's layout.
pub type MakeAgent<A> = dyn Fn(&TrainConfig, Layout) -> Result<A, LearnerError>;

impl Trainer<ExpoFt> {
    /// Opens a run directory for EXPO-FT (see [`Trainer::open_with`]); a
    /// run of another `algorithm` is refused by name.
    pub fn open(
        cfg: TrainConfig,
        out: &Path,
        resume: bool,
        progress: bool,
    ) -> Result<Self, LearnerError> {
        Self::open_with(cfg, out, resume, progress, &make_expo_ft)
    }
}

impl Trainer<SacAgent> {
    /// Opens a run directory for HIL-SERL or DSRL (`algorithm`).
    pub fn open_sac(
        cfg: TrainConfig,
        out: &Path,
        resume: bool,
        progress: bool,
    ) -> Result<Self, LearnerError> {
        Self::open_with(cfg, out, resume, progress, &make_sac)
    }
}

/// EXPO-FT's agent for a run whose `algorithm` is `expo-ft`.
pub fn make_expo_ft(cfg: &TrainConfig, layout: Layout) -> Result<ExpoFt, LearnerError> {
    if cfg.algorithm != Algorithm::ExpoFt {
        return Err(LearnerError::Config(format!(
            "this run's algorithm is {}: only `expo-ft train` and `expo-ft eval` run the \
             baselines; `serve`, `act` and the Q-bias report are EXPO-FT's",
            cfg.algorithm
        )));
    }
    let mut agent = ExpoFt::new(cfg.agent.clone(), layout, cfg.seed, cfg.device.tch()?)?;
    if let Some(d) = cfg.acting_device {
        agent.set_acting_device(d.tch()?)?;
    }
    Ok(agent)
}

/// HIL-SERL's or DSRL's agent for a run of that `algorithm`.
pub fn make_sac(cfg: &TrainConfig, layout: Layout) -> Result<SacAgent, LearnerError> {
    if cfg.acting_device.is_some() {
        return Err(LearnerError::Config(format!(
            "acting_device is EXPO-FT's; {} acts on its learning device",
            cfg.algorithm
        )));
    }
    Ok(SacAgent::new(
        cfg.algorithm,
        cfg.agent.clone(),
        cfg.sac.clone(),
        layout,
        cfg.seed,
        cfg.device.tch()?,
    )?)
}

/// The policy of a checkpoint, whichever method trained it, with the
/// trainer state it was saved with (`expo-ft eval`).
pub fn load_policy(
    dir: &Path,
    cfg: &TrainConfig,
    layout: Layout,
) -> Result<(Box<dyn Policy>, TrainerState), LearnerError> {
    fn boxed<A: Agent>(
        mut agent: A,
        dir: &Path,
    ) -> Result<(Box<dyn Policy>, TrainerState), LearnerError> {
        let state = checkpoint::load(dir, &mut agent)?;
        Ok((Box::new(agent), state))
    }
    match cfg.algorithm {
        Algorithm::ExpoFt => boxed(make_expo_ft(cfg, layout)?, dir),
        Algorithm::HilSerl | Algorithm::Dsrl => boxed(make_sac(cfg, layout)?, dir),
    }
}

impl<A: Agent> Trainer<A> {
    /// Opens a run directory: fresh (refusing one that already holds a
    /// checkpoint) or, with `resume`, from its checkpoint when it has one
    /// (and fresh when it has none, so `--resume` is always safe to pass).
    /// `make` builds the method's agent; the learner knows nothing else of
    /// it. A directory this call created is removed again if opening fails.
    pub fn open_with(
        cfg: TrainConfig,
        out: &Path,
        resume: bool,
        progress: bool,
        make: &MakeAgent<A>,
    ) -> Result<Self, LearnerError> {
        let created = !out.exists();
        let opened = Self::open_in(cfg, out, resume, progress, make);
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
        make: &MakeAgent<A>,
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
            note_empty_phases(&cfg);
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
        // A gymnasium task's env is opened once and shared by evaluations,
        // the demonstrator and the in-process actor (a robot takes one
        // connection); the built-in sim gets one per use.
        let shared_env = crate::task::shared_gym_env(&cfg)?;
        let eval_env: BoxEnv = match &shared_env {
            Some(s) => Box::new(s.clone()),
            None => make_env(&cfg)?,
        };
        let task = task_name(&cfg);
        let layout = Layout::new(eval_env.observation_spec(), eval_env.action_spec());
        let mut agent = make(&cfg, layout)?;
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
            _ => fresh_state(&cfg),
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
        let metrics = open_log(out, "metrics.jsonl")?;
        let evals = open_log(out, "evals.jsonl")?;
        let tb = crate::tensorboard::rewrite(out).map_err(|e| LearnerError::Io {
            what: format!("write {}", out.join(crate::tensorboard::TB_DIR).display()),
            source: e,
        })?;
        let bar = progress.then(|| steps_bar(cfg.online.steps));
        Ok(Self {
            cfg,
            out: out.to_path_buf(),
            actor: None,
            eval_env,
            shared_env,
            task,
            agent: Arc::new(Mutex::new(agent)),
            buffer: Arc::new(RwLock::new(buffer)),
            updater: None,
            eval_policy: None,
            state,
            metrics,
            evals,
            tb,
            started: Instant::now(),
            bar,
            last_update: None,
            open,
            sessions: BTreeMap::new(),
            limits: Limits::default(),
            episodes_here: 0,
            dist: None,
            peer_stopped: None,
            _run_lock: run_lock,
        })
    }
}

/// Takes `<run>/LOCK` (an advisory lock): two trainers writing one replay
/// and one checkpoint would interleave their files.
pub fn lock_run_dir(out: &Path) -> Result<std::fs::File, LearnerError> {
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

/// Says so when a phase is configured away.
fn note_empty_phases(cfg: &TrainConfig) {
    if cfg.sft.steps == 0 {
        eprintln!("note: sft.steps = 0: the base policy starts untrained on the demonstrations");
    }
    if cfg.online.steps == 0 {
        eprintln!("note: online.steps = 0: the run ends after SFT and its evaluation");
    }
}

/// The state of a run that has done nothing yet.
fn fresh_state(cfg: &TrainConfig) -> TrainerState {
    TrainerState {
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
    }
}

/// `<run>/<name>`, appended to.
fn open_log(out: &Path, name: &str) -> Result<MetricsLog, LearnerError> {
    MetricsLog::append(&out.join(name)).map_err(|e| LearnerError::Io {
        what: format!("open {name}"),
        source: e,
    })
}

/// The online phase's progress bar.
fn steps_bar(steps: u64) -> ProgressBar {
    let bar = ProgressBar::new(steps);
    bar.set_style(
        ProgressStyle::with_template(
            "{prefix:>6} [{bar:28}] {pos}/{len} steps {elapsed} (eta {eta}) {msg}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar
}
