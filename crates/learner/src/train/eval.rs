//! Evaluation: fixed-seed trials without interventions, of the base policy
//! alone or of the whole agent, logged to `evals.jsonl`.

use super::*;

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

/// What an evaluation shows its observer ([`evaluate_observed`]): every
/// observation of a trial in order, the reset's first, then how the trial
/// ended.
#[derive(Clone, Copy, Debug)]
pub enum EvalEvent<'a> {
    Observation {
        trial: usize,
        observation: &'a Observation,
    },
    End {
        trial: usize,
        success: bool,
        /// The best task progress the trial reached (0 outside the built-in sims).
        best_progress: f32,
    },
}

/// Runs `trials` evaluation episodes without interventions, on the fixed
/// evaluation seeds.
pub fn evaluate(
    agent: &mut dyn Policy,
    env: &mut dyn Env,
    trials: usize,
    base_only: bool,
) -> Result<EvalOutcome, LearnerError> {
    evaluate_observed(agent, env, trials, base_only, &mut |_| {})
}

/// [`evaluate`], showing `observe` every observation and every trial's end
/// (`expo-ft eval --failure-gifs` draws the failed trials from them).
pub fn evaluate_observed(
    agent: &mut dyn Policy,
    env: &mut dyn Env,
    trials: usize,
    base_only: bool,
    observe: &mut dyn FnMut(EvalEvent<'_>),
) -> Result<EvalOutcome, LearnerError> {
    let c = agent.replan();
    let a = env.action_spec().dim();
    let (mut successes, mut steps, mut progress) = (0, 0usize, 0.0f64);
    let mut failed = Vec::new();
    for trial in 0..trials {
        let mut obs = env.reset(EVAL_SEED_BASE + trial as u64)?;
        observe(EvalEvent::Observation {
            trial,
            observation: &obs,
        });
        let mut best = 0.0f32;
        'episode: loop {
            let chunk = if base_only {
                agent.act_base(&obs)?
            } else {
                agent.act_eval(&obs)?.chunk
            };
            for k in 0..c {
                let t = env.step(&Action::new(chunk[k * a..(k + 1) * a].to_vec()))?;
                steps += 1;
                obs = t.observation;
                observe(EvalEvent::Observation {
                    trial,
                    observation: &obs,
                });
                // Task progress where the env is the built-in sim (0 elsewhere).
                if let Some(task) = env.sim().and_then(expo_sim::scripted) {
                    best = best.max(task.progress());
                }
                if t.terminated || t.truncated {
                    successes += usize::from(t.success);
                    if !t.success {
                        failed.push((trial, best));
                    }
                    progress += f64::from(best);
                    observe(EvalEvent::End {
                        trial,
                        success: t.success,
                        best_progress: best,
                    });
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

impl<A: Agent> Trainer<A> {
    pub(super) fn record_eval(&mut self, rec: EvalRecord) -> Result<(), LearnerError> {
        self.evals.write(&rec).map_err(|e| LearnerError::Io {
            what: "write evals.jsonl".into(),
            source: e,
        })?;
        self.mirror_to_tensorboard("eval", &rec)?;
        self.state.evals.push(rec);
        Ok(())
    }

    /// Evaluates the current policy; true when every trial succeeded.
    pub(super) fn evaluate_now(&mut self) -> Result<bool, LearnerError> {
        if !self.leads() {
            // Data-parallel: rank 0 evaluates the weights every rank shares.
            return Ok(false);
        }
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
}
