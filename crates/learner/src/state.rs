//! What a run has done so far: its phase, counters and evaluations,
//! checkpointed beside the agent (the trainer, the updater thread and
//! checkpoints all read it).

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// Where the run is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Phase {
    Sft,
    Online,
    Done,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalRecord {
    pub online_steps: u64,
    pub successes: usize,
    pub trials: usize,
    pub mean_length: f64,
    /// Mean best task progress (see [`crate::train::EvalOutcome::mean_progress`]).
    pub mean_progress: f64,
    /// `sft` (base policy alone) or `expo-ft` (OTF with edits).
    pub policy: String,
    pub wall_s: f64,
    /// Indices of the failed trials (see [`crate::train::EvalOutcome::failed`]); absent
    /// in runs from before it was recorded.
    #[serde(default)]
    pub failed: Vec<usize>,
}

/// The trainer's counters; checkpointed with the agent.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainerState {
    pub phase: Phase,
    pub online_steps: u64,
    pub online_episodes: u64,
    pub next_eval_at: u64,
    pub evals: Vec<EvalRecord>,
    /// Wall time spent before this process started (resumes add up).
    pub wall_s: f64,
    /// Episodes in the replay buffer when the checkpoint was written.
    pub buffer_episodes: usize,
    /// Steps of each remote actor's open episode, already counted in
    /// `online_steps` when the checkpoint was written.
    #[serde(default)]
    pub open_steps: BTreeMap<String, u64>,
    /// Online episodes a person discarded (not in the replay).
    #[serde(default)]
    pub discarded_episodes: u64,
    /// Online steps when update rounds began (after
    /// `online.updates_after_episodes` episodes); none before.
    #[serde(default)]
    pub updates_from_step: Option<u64>,
}
