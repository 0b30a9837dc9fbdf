//! A training run as one rank of a data-parallel group (`expo-ft train`
//! under torchrun's variables): every rank has its own env, actor, replay
//! and run directory, and one set of networks learns from all of them.
//!
//! - **Joining** ([`join`]): the ranks check that they run the same config
//!   and that all or none are still in SFT, then every rank takes rank 0's learner
//!   state (weights, optimiser moments and steps, counters); from then on
//!   each optimiser step averages its gradients over the ranks
//!   ([`Agent::join_group`]).
//! - **In step**: only the per-step schedule is allowed. At every
//!   `every`-th online step of its own, each rank calls one [`Rank::gate`];
//!   the round runs on every rank or on none (none until every rank is
//!   past `online.updates_after_episodes`). Steps are counted one by one,
//!   so every rank calls its gates in the same order, and a round's
//!   collectives pair up whatever the episodes' lengths.
//! - **Stopping**: a rank that stops (its budget spent, an e-stop,
//!   `--stop-after-episodes`) keeps answering gates until every rank has
//!   stopped; the others see it at their next gate and stop after their
//!   episode in progress (done, if it was done). A rank that dies makes the
//!   others' next collective fail after `dist.timeout_s` with libtorch's
//!   error, never hang.
//! - **Rank 0 leads**: it evaluates and draws the progress bar; every rank
//!   checkpoints its own directory (its replay and counters; the networks
//!   are the same everywhere).

use std::sync::Arc;

use expo_algos::Agent;
use expo_dist::ProcessGroup;
use serde::{Deserialize, Serialize};
use tch::Tensor;

use crate::LearnerError;

/// `[dist]`: how long a rank waits for the others.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DistConfig {
    /// Seconds every collective waits for the other ranks before failing
    /// (a rank gone, or one evaluating: keep it above an evaluation's
    /// length).
    pub timeout_s: f64,
}

impl Default for DistConfig {
    fn default() -> Self {
        Self { timeout_s: 600.0 }
    }
}

impl DistConfig {
    pub fn validate(&self) -> Result<(), LearnerError> {
        if !(self.timeout_s > 0.0 && self.timeout_s.is_finite()) {
            return Err(LearnerError::Config(format!(
                "dist.timeout_s = {}: expected a positive number of seconds",
                self.timeout_s
            )));
        }
        Ok(())
    }
}

/// What one gate told every rank.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Gate {
    /// Every rank wanted the round: run it.
    pub round: bool,
    /// Some rank has stopped.
    pub any_stopped: bool,
    /// Some rank has finished its budget.
    pub any_done: bool,
    /// Every rank has stopped.
    pub all_stopped: bool,
}

/// This process's place in the group.
pub struct Rank {
    group: Arc<ProcessGroup>,
}

impl Rank {
    pub fn rank(&self) -> usize {
        self.group.rank()
    }

    pub fn world(&self) -> usize {
        self.group.world()
    }

    /// Rank 0: evaluates and reports.
    pub fn leads(&self) -> bool {
        self.rank() == 0
    }

    /// One gate (a collective every rank calls at the same point of its
    /// count): `want_round` where this rank is ready for an update round,
    /// `stopped` once it has stopped, `done` once its budget is spent.
    pub fn gate(&self, want_round: bool, stopped: bool, done: bool) -> Result<Gate, LearnerError> {
        let flag = |b: bool| if b { 1.0 } else { 0.0 };
        let t = Tensor::from_slice(&[flag(want_round), flag(stopped), flag(done)]);
        self.group.all_reduce_mean(std::slice::from_ref(&t))?;
        let mean = Vec::<f64>::try_from(&t).map_err(torch)?;
        // Means of 0/1 flags are multiples of 1/world: half a step from 0
        // or 1 tells "any" and "all" apart whatever the rounding.
        let half = 0.5 / self.world() as f64;
        Ok(Gate {
            round: mean[0] > 1.0 - half,
            any_stopped: mean[1] > half,
            any_done: mean[2] > half,
            all_stopped: mean[1] > 1.0 - half,
        })
    }
}

fn torch(e: tch::TchError) -> LearnerError {
    LearnerError::Agent(e.into())
}

/// FNV-1a, 64 bits: a fingerprint of the config every rank must share.
fn fingerprint(text: &str) -> u64 {
    text.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
    })
}

/// Rank 0's `values`, on every rank (every rank passes as many).
fn from_root(group: &ProcessGroup, values: &[i64]) -> Result<Vec<i64>, LearnerError> {
    let t = Tensor::from_slice(values);
    group.broadcast(std::slice::from_ref(&t), 0)?;
    Vec::<i64>::try_from(&t).map_err(torch)
}

/// Rank 0's `values`, and whether any rank's own differed from them (on
/// every rank).
fn agree(group: &ProcessGroup, values: &[i64]) -> Result<(Vec<i64>, bool), LearnerError> {
    let root = from_root(group, values)?;
    let differs = Tensor::from_slice(&[if root == values { 0.0f64 } else { 1.0 }]);
    group.all_reduce_mean(std::slice::from_ref(&differs))?;
    Ok((root, f64::try_from(&differs).map_err(torch)? > 0.0))
}

/// Joins `agent` to `group` as one rank of a run: checks that every rank
/// has the same config (`config_toml`) and that all or none are `in_sft`, then gives every rank
/// rank 0's learner state and keeps the optimisers averaging gradients.
pub fn join<A: Agent>(
    agent: &mut A,
    group: Arc<ProcessGroup>,
    config_toml: &str,
    in_sft: bool,
    seed: u64,
) -> Result<Rank, LearnerError> {
    let rank = group.rank();
    let fp = fingerprint(config_toml);
    let (root, differs) = agree(&group, &[fp as i64])?;
    if differs {
        return Err(LearnerError::Config(if root[0] == fp as i64 {
            format!("rank {rank}: another rank's config differs from rank 0's: give every rank the same --config and --seed")
        } else {
            format!("rank {rank}: this rank's config differs from rank 0's: give every rank the same --config and --seed")
        }));
    }
    // SFT's steps are collectives too: every rank or none still in it (a
    // rank done with the online phase beside ones in it just stops them).
    let (root, differs) = agree(&group, &[i64::from(in_sft)])?;
    if differs {
        let stage = |sft: bool| if sft { "still in SFT" } else { "past SFT" };
        let whose = if root[0] == i64::from(in_sft) {
            format!("another rank is {}", stage(!in_sft))
        } else {
            format!("this rank is {}", stage(in_sft))
        };
        return Err(LearnerError::Config(format!(
            "rank {rank}: rank 0 is {} and {whose}: resume every rank from checkpoints of the \
             same run, or start them all afresh",
            stage(root[0] == 1)
        )));
    }
    // The counters first (the updates they hold seed each rank's batches).
    let counters = serde_json::to_vec(&agent.counters())
        .map_err(|e| LearnerError::Checkpoint(format!("the agent's counters as JSON: {e}")))?;
    let len = from_root(&group, &[counters.len() as i64])?[0] as usize;
    let mut bytes = counters;
    bytes.resize(len, 0);
    let t = Tensor::from_slice(&bytes);
    group.broadcast(std::slice::from_ref(&t), 0)?;
    let bytes = Vec::<u8>::try_from(&t).map_err(torch)?;
    let value: serde_json::Value = serde_json::from_slice(&bytes)
        .map_err(|e| LearnerError::Checkpoint(format!("rank 0's counters: {e}")))?;
    agent.restore_counters(value)?;
    // The optimisers' moments and steps, by name (their maps have their
    // own order in every process).
    let mut opts: Vec<_> = agent.optimizers_mut();
    opts.sort_by(|a, b| a.0.cmp(b.0));
    // The moment buffers are shared with the optimisers: broadcast in place.
    let states: Vec<_> = opts.iter().map(|(_, opt)| opt.state()).collect();
    for (state, _) in &states {
        let tensors: Vec<Tensor> = state.values().map(|t| t.shallow_clone()).collect();
        group.broadcast(&tensors, 0)?;
    }
    let steps: Vec<i64> = states.iter().map(|(_, step)| *step as i64).collect();
    let steps = from_root(&group, &steps)?;
    for (((_, opt), (state, _)), step) in opts.iter_mut().zip(&states).zip(steps) {
        opt.load_state(state, step as u64)?;
    }
    // The weights (frozen base weights stay each rank's own, from the same
    // file), then gradient averaging from here on.
    agent.join_group(group.clone(), seed ^ agent.updates())?;
    Ok(Rank { group })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_fingerprint_tells_configs_apart() {
        assert_eq!(fingerprint("seed = 0"), fingerprint("seed = 0"));
        assert_ne!(fingerprint("seed = 0"), fingerprint("seed = 1"));
    }

    #[test]
    fn a_timeout_must_be_a_positive_number_of_seconds() {
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            let err = DistConfig { timeout_s: bad }.validate().unwrap_err();
            assert!(err.to_string().contains("dist.timeout_s"), "{err}");
        }
        DistConfig::default().validate().unwrap();
    }
}
