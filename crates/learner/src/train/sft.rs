//! The phase before the first online episode: scripted-expert
//! demonstrations, then imitation (SFT) of the base policy on them.

use super::*;

/// Where demonstrations are recorded.
enum DemoEnv {
    Sim(Box<dyn ScriptedTask + Send>),
    Gym(SharedEnv),
}

/// A gym demonstration that has not ended by then is cut off.
const GYM_DEMO_MAX_STEPS: usize = 1000;

impl<A: Agent> Trainer<A> {
    /// Records scripted-expert demonstrations until the buffer holds enough.
    pub(super) fn collect_demos(&mut self) -> Result<(), LearnerError> {
        if let Some(dir) = self.cfg.demos.lerobot.clone() {
            return self.import_lerobot_demos(&dir);
        }
        let want = self.cfg.demos.episodes;
        let mut attempt = 0u64;
        // The demonstrator's own env (seeded resets make the demos the same
        // whichever instance records them).
        let mut demo_env = match (make_sim(&self.cfg)?, &self.shared_env) {
            (Some(sim), _) => DemoEnv::Sim(sim),
            (None, Some(s)) => DemoEnv::Gym(s.clone()),
            (None, None) => return Err(LearnerError::Config("a gym task without its env".into())),
        };
        while self.buffer().num_episodes(SampleFrom::Demonstrations) < want {
            if attempt > 20 * want as u64 {
                return Err(LearnerError::Config(format!(
                    "the expert failed {attempt} attempts at recording {want} demonstrations: \
                     lower demos.noise ({}) or raise the task's time_limit",
                    self.cfg.demos.noise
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
                (DemoEnv::Gym(env), Some(g)) => match &g.demo {
                    Some(demo) => {
                        demo.episode(&mut env.lock(), meta, noise_seed, GYM_DEMO_MAX_STEPS)?
                    }
                    None => {
                        return Err(LearnerError::Config(
                            "this gymnasium task has no [gym.demo] demonstrator: give \
                             demonstrations as a LeRobotDataset (demos.lerobot, or \
                             `--demos lerobot:DIR`), e.g. recorded with LeRobot's \
                             gym_manipulator (docs/real-robots.md)"
                                .into(),
                        ))
                    }
                },
                (DemoEnv::Sim(env), _) => expert_episode(env.as_mut(), &mut expert, meta)?,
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

    /// Demonstrations from a LeRobotDataset (once: a resumed run finds
    /// them in its replay). Cameras are resized to the task's; actions of a
    /// gymnasium task are mapped from the env's bounds to [-1, 1] as the
    /// policy's are.
    fn import_lerobot_demos(&mut self, dir: &Path) -> Result<(), LearnerError> {
        if self.buffer().num_episodes(SampleFrom::Demonstrations) > 0 {
            return Ok(());
        }
        let err = |e: expo_lerobot::LeRobotError| {
            LearnerError::Config(format!("demos.lerobot = {}: {e}", dir.display()))
        };
        let mapping = match &self.cfg.demos.lerobot_map {
            Some(p) => {
                let text = std::fs::read_to_string(p).map_err(|e| LearnerError::Io {
                    what: format!("read {}", p.display()),
                    source: e,
                })?;
                expo_lerobot::Mapping::from_toml_str(&text).map_err(err)?
            }
            None => expo_lerobot::Mapping::default(),
        };
        let obs_spec = self.eval_env.observation_spec().clone();
        // A gymnasium task's actions are stored in the policy's [-1, 1]:
        // mapped from the env's own bounds (the run's one env tells them).
        let (raw_spec, normalize) = match &self.shared_env {
            None => (self.eval_env.action_spec().clone(), None),
            Some(s) => (s.lock().raw_action_spec().clone(), Some(s.clone())),
        };
        let imported = expo_lerobot::read(dir, &mapping, Some((&obs_spec, &raw_spec)), &self.task)
            .map_err(err)?;
        if imported.episodes.is_empty() {
            return Err(LearnerError::Config(format!(
                "demos.lerobot = {}: the dataset has no episodes",
                dir.display()
            )));
        }
        let n = imported.episodes.len();
        for mut episode in imported.episodes {
            episode.meta.id = self.buffer().next_episode_id();
            episode.meta.kind = EpisodeKind::Demonstration;
            if let Some(shared) = &normalize {
                let env = shared.lock();
                for step in &mut episode.steps {
                    step.action = Action::new(env.to_unit(step.action.as_slice()));
                }
            }
            self.buffer_mut().insert(episode)?;
        }
        eprintln!(
            "demos: {n} episodes from the LeRobot dataset {}",
            dir.display()
        );
        Ok(())
    }

    pub(super) fn sft(&mut self) -> Result<(), LearnerError> {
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
        // Data-parallel: each rank draws its own minibatches (the steps
        // average their gradients over the ranks).
        let mut rank_rng = self.dist.as_ref().map(|d| {
            rand::SeedableRng::seed_from_u64(mix(
                self.cfg.seed,
                STREAM_RANK,
                (1 << 32) + d.rank() as u64,
            ))
        });
        let mut loss = 0.0;
        for i in 0..steps {
            let rng: &mut rand_chacha::ChaCha8Rng = match rank_rng.as_mut() {
                Some(r) => r,
                None => agent.rng(),
            };
            let batch = sample_batch(
                &read(&self.buffer),
                &spec,
                Draw::From(SampleFrom::Demonstrations),
                &cameras,
                rng,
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
        if !self.leads() {
            drop(agent);
            self.say(format!(
                "SFT ({steps} steps, final loss {loss:.4}); rank 0 evaluates"
            ));
            self.state.phase = Phase::Online;
            return self.checkpoint();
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
}
