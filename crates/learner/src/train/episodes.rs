//! Episode ingestion: one path for the in-process actor and remote ones
//! (begin, record, sync, end, discard, close as cut short), and the
//! sessions of remote actors.

use super::*;

/// The actor name of episodes recorded in-process.
pub const LOCAL_ACTOR: &str = "local";

/// An online episode being recorded: written to the store step by step
/// (the file is created with the first step), held in memory for the
/// replay buffer once it ends.
pub(super) struct OpenEpisode {
    pub(super) task: String,
    pub(super) actor_episode: Option<u64>,
    /// The actor session that began it (remote actors).
    pub(super) session: Option<u64>,
    pub(super) seed: u64,
    pub(super) id: Option<u64>,
    pub(super) writer: Option<EpisodeWriter>,
    pub(super) steps: Vec<StepRecord>,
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

/// What [`Trainer::begin_session`] did.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SessionStart {
    /// The store id of an episode another session left open, now stored
    /// as cut short.
    pub closed: Option<u64>,
    pub next_episode: u64,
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
        if let Some(d) = &self.dist {
            // Data-parallel: a gate at every `every`-th step of this rank's
            // own; the round runs on every rank or on none.
            if let Schedule::PerStep { every } = self.cfg.online.schedule {
                if self.state.online_steps.is_multiple_of(every as u64) {
                    let g = d.gate(self.state.updates_from_step.is_some(), false, false)?;
                    if g.any_stopped {
                        self.peer_stopped = Some(self.peer_stopped == Some(true) || g.any_done);
                    }
                    if g.round {
                        self.update_rounds(1)?;
                    }
                }
            }
            return Ok(());
        }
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
