//! The asynchronous schedule: update rounds on their own thread while the
//! learner thread keeps acting, recording and answering actors.
//!
//! The update thread shares the agent (locked for one round at a time) and
//! the replay buffer (read-locked for one minibatch at a time, so episodes
//! are inserted between minibatches). After every round it copies the acting
//! networks into a spare [`OtfPolicy`] and swaps the spare with the
//! published one under a lock, so every decision runs on one whole set of
//! weights: the newest published, never a half-copied mix.
//!
//! Rounds are rate-capped: at most one per `every` online env steps in
//! total, the budget of the per-step schedule, taken without making the
//! actor wait. Checkpoints of the agent are written by this thread (it
//! holds the agent between rounds) from the newest trainer state the
//! learner thread handed over.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, PoisonError, RwLock, RwLockReadGuard, RwLockWriteGuard};
use std::thread::JoinHandle;
use std::time::Duration;

use expo_algos::{Agent, Metrics};
use expo_replay::ReplayBuffer;

use crate::sampling::Sampling;
use crate::state::TrainerState;
use crate::{checkpoint, LearnerError, TrainConfig};

/// Locks, taking over a lock whose holder panicked (the panic itself is
/// reported where it happened; the data stay usable for a checkpoint).
pub(crate) fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

pub(crate) fn read<T>(m: &RwLock<T>) -> RwLockReadGuard<'_, T> {
    m.read().unwrap_or_else(PoisonError::into_inner)
}

pub(crate) fn write<T>(m: &RwLock<T>) -> RwLockWriteGuard<'_, T> {
    m.write().unwrap_or_else(PoisonError::into_inner)
}

/// What the learner thread and the update thread share.
pub(crate) struct Shared<A: Agent> {
    stop: AtomicBool,
    /// Online env steps recorded so far (written by the learner thread).
    pub(crate) online_steps: AtomicU64,
    /// Update rounds done so far.
    pub(crate) updates: AtomicU64,
    pub(crate) last_update: Mutex<Option<Metrics>>,
    /// A trainer state to checkpoint with the agent, newest wins.
    pub(crate) pending: Mutex<Option<TrainerState>>,
    /// The published acting policy.
    pub(crate) policy: Mutex<A::Published>,
}

/// The running update thread.
pub(crate) struct Updater<A: Agent> {
    pub(crate) shared: Arc<Shared<A>>,
    handle: Option<JoinHandle<Result<(), LearnerError>>>,
}

pub(crate) struct Plan {
    pub(crate) sampling: Sampling,
    /// At most one round per this many online env steps.
    pub(crate) every: u64,
    /// Online steps when rounds began: the budget counts from there.
    pub(crate) from_step: u64,
    pub(crate) checkpoint_dir: PathBuf,
    pub(crate) config: TrainConfig,
}

impl<A: Agent> Updater<A> {
    /// Publishes the agent's current weights and starts the thread.
    pub(crate) fn start(
        agent: Arc<Mutex<A>>,
        buffer: Arc<RwLock<ReplayBuffer>>,
        online_steps: u64,
        seed: u64,
        plan: Plan,
    ) -> Result<Self, LearnerError> {
        let (policy, updates) = {
            let a = lock(&agent);
            (a.acting_copy(seed)?, a.updates())
        };
        let shared = Arc::new(Shared {
            stop: AtomicBool::new(false),
            online_steps: AtomicU64::new(online_steps),
            updates: AtomicU64::new(updates),
            last_update: Mutex::new(None),
            pending: Mutex::new(None),
            policy: Mutex::new(policy),
        });
        let s = shared.clone();
        let handle = std::thread::Builder::new()
            .name("updates".into())
            .spawn(move || update_loop(&agent, &buffer, &s, &plan, seed))
            .map_err(|e| LearnerError::Io {
                what: "spawn the update thread".into(),
                source: e,
            })?;
        Ok(Self {
            shared,
            handle: Some(handle),
        })
    }

    /// The thread's error, once it has stopped on one.
    pub(crate) fn check(&mut self) -> Result<(), LearnerError> {
        if self.handle.as_ref().is_some_and(JoinHandle::is_finished) {
            return self.join();
        }
        Ok(())
    }

    /// Stops the thread after its current round and waits for it.
    pub(crate) fn stop(&mut self) -> Result<(), LearnerError> {
        self.shared.stop.store(true, Ordering::SeqCst);
        self.join()
    }

    fn join(&mut self) -> Result<(), LearnerError> {
        match self.handle.take().map(JoinHandle::join) {
            None | Some(Ok(Ok(()))) => Ok(()),
            Some(Ok(Err(e))) => Err(e),
            Some(Err(_)) => Err(LearnerError::Link("the update thread panicked".into())),
        }
    }
}

impl<A: Agent> Drop for Updater<A> {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

fn update_loop<A: Agent>(
    agent: &Mutex<A>,
    buffer: &RwLock<ReplayBuffer>,
    shared: &Shared<A>,
    plan: &Plan,
    seed: u64,
) -> Result<(), LearnerError> {
    let mut spare = lock(agent).acting_copy(seed ^ 0x5a5a)?;
    let every = plan.every.max(1);
    while !shared.stop.load(Ordering::SeqCst) {
        let steps = shared.online_steps.load(Ordering::SeqCst);
        let (mut updated, mut saved) = (false, false);
        {
            let mut a = lock(agent);
            if a.updates() < steps.saturating_sub(plan.from_step) / every {
                let info = plan.sampling.round(&mut *a, buffer)?;
                a.publish_into(&mut spare)?;
                shared.updates.store(a.updates(), Ordering::SeqCst);
                *lock(&shared.last_update) = Some(info);
                updated = true;
            }
            let pending = lock(&shared.pending).take();
            if let Some(state) = pending {
                checkpoint::save(&plan.checkpoint_dir, &*a, &state, &plan.config)?;
                saved = true;
            }
        }
        if updated {
            // The atomic swap: a decision holds this lock while it runs.
            std::mem::swap(&mut *lock(&shared.policy), &mut spare);
        }
        if !updated && !saved {
            std::thread::sleep(Duration::from_millis(10));
        }
    }
    Ok(())
}
