//! What was executed: step records and episodes, as the replay buffer stores them.

use serde::{Deserialize, Serialize};

use crate::{Action, Observation};

/// Who chose an executed action.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Source {
    /// The learner's policy (base or edited chunk).
    Policy,
    /// A person (or the scripted expert playing one) intervening online.
    Human,
    /// An offline demonstration.
    Demonstration,
}

/// One control tick: the observation the action was chosen from, the action
/// actually executed, who chose it, and what the env said back.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StepRecord {
    pub observation: Observation,
    pub action: Action,
    pub source: Source,
    pub reward: f32,
    pub terminated: bool,
    pub truncated: bool,
    pub success: bool,
}

/// Why an episode exists; the replay buffer samples by it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum EpisodeKind {
    Demonstration,
    Online,
    Evaluation,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMeta {
    pub id: u64,
    pub task: String,
    pub kind: EpisodeKind,
    /// The seed passed to `Env::reset`.
    pub seed: u64,
    /// For an episode a remote actor recorded: which actor, and its own
    /// number for the episode (how a reconnecting actor finds it again).
    /// Absent from files of episodes recorded in-process.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub actor: Option<ActorEpisode>,
}

#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ActorEpisode {
    pub actor: String,
    pub episode: u64,
    /// The actor process's session (drawn at its start): only the session
    /// that began an episode may continue it. Absent from files written
    /// before sessions were kept.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub session: Option<u64>,
}

/// A finished episode: its steps plus the observation after the last step
/// (needed to bootstrap a truncated episode's last chunk).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Episode {
    pub meta: EpisodeMeta,
    pub steps: Vec<StepRecord>,
    pub final_observation: Observation,
}

impl Episode {
    pub fn len(&self) -> usize {
        self.steps.len()
    }

    pub fn is_empty(&self) -> bool {
        self.steps.is_empty()
    }

    pub fn success(&self) -> bool {
        self.steps.last().is_some_and(|s| s.success)
    }

    /// Share of steps chosen by a human.
    pub fn intervention_rate(&self) -> f32 {
        if self.steps.is_empty() {
            return 0.0;
        }
        let human = self
            .steps
            .iter()
            .filter(|s| s.source == crate::Source::Human)
            .count();
        human as f32 / self.steps.len() as f32
    }
}
