//! The actor route: our own typed, versioned messages between an actor (the
//! control loop beside a robot or sim) and the learner server.
//!
//! Every frame is one msgpack map (`rmp_serde`, fields by name), externally
//! tagged: `{"Hello": {...}}`. The first message on a connection is
//! [`ActorMessage::Hello`]; the server answers [`ServerMessage::Welcome`] or
//! an [`ServerMessage::Error`] and closes. Steps carry `(actor, episode,
//! seq)` ids: `seq` counts steps from 0 within an episode, so a resend after
//! a reconnect is recognised and dropped, and an [`ServerMessage::Ack`] says
//! how many steps of an episode are durable on the server's disk.

use expo_core::{Observation, StepRecord};
use serde::{Deserialize, Serialize};

use crate::error::WireError;

/// Bumped on any change to these messages' fields or meaning.
pub const PROTOCOL_VERSION: u32 = 1;

/// Frames larger than this are refused (a 224x224 two-camera observation is
/// ~300 KB; a batch of 64 such steps ~19 MB).
pub const DEFAULT_MAX_FRAME: usize = 32 << 20;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum ActorMessage {
    /// First message: who is talking and what it was configured with.
    Hello {
        protocol: u32,
        /// Fingerprint of the task and agent config the actor runs with;
        /// the server refuses a mismatch.
        fingerprint: String,
        actor: String,
        /// Drawn once per actor process: the server refuses a second live
        /// connection under `actor` from another session, and only the
        /// session that began an episode may continue it (a new process
        /// has the old one's open episode closed as cut short).
        #[serde(default)]
        session: Option<u64>,
    },
    /// Asks for a chunk for `observation`; answered by a `Chunk` with the same `id`.
    ChunkRequest { id: u64, observation: Observation },
    /// Starts (or, after a reconnect, re-joins) the actor's episode number
    /// `episode`; answered by `Begun` (with what is already durable), by
    /// `EpisodeStored` when it was stored before, or by `Finished`.
    BeginEpisode {
        episode: u64,
        /// The seed the env was reset with (stored with the episode).
        seed: u64,
    },
    /// Executed steps `first_seq .. first_seq + steps.len()` of an episode;
    /// answered by `Ack`.
    Steps {
        episode: u64,
        first_seq: u64,
        steps: Vec<StepRecord>,
    },
    /// The episode is over after `steps` steps; `final_observation` is the
    /// observation after the last one.
    EpisodeEnd {
        episode: u64,
        steps: u64,
        outcome: Outcome,
        final_observation: Observation,
        stats: EpisodeStats,
    },
    /// A person discarded the open episode: nothing of it is kept. Answered
    /// by `Discarded` (also when the server holds nothing of it).
    DiscardEpisode { episode: u64 },
    /// Keepalive; answered by `Pong`.
    Ping { nonce: u64 },
    /// Asks for the run's and every actor's statistics; answered by `Stats`.
    StatsRequest,
    /// On the `/weights` route (after `Hello`), from an inference replica:
    /// the learner's acting weights if they are newer than the version the
    /// replica holds (`None`: it holds none). Answered by `Weights`, or by
    /// `WeightsCurrent` when `have` is the newest.
    WeightsRequest { have: Option<u64> },
}

/// One actor's figures, as the server counts them.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ActorStats {
    pub actor: String,
    /// Steps stored from this actor.
    pub steps: u64,
    /// Steps it sent again that the server already held (dropped).
    pub duplicates: u64,
    pub episodes: u64,
    pub successes: u64,
    pub decisions: u64,
}

/// How the actor acted in an episode (for the learner's metrics).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EpisodeStats {
    pub decisions: u64,
    /// Decisions whose winner was an edited chunk.
    pub edited: u64,
    /// Sum of the winners' values.
    pub q_sum: f64,
    /// Whether a human watched (and could intervene).
    pub watched: bool,
    /// Actions the actor's safety clamps changed.
    #[serde(default)]
    pub clamps: u64,
    /// The e-stop ended the episode.
    #[serde(default)]
    pub estop: bool,
    /// A person's success/failure label ended it.
    #[serde(default)]
    pub labelled: bool,
}

/// How an episode ended, as the actor saw it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Outcome {
    Success,
    Failure,
    /// Cut short (time limit, e-stop, actor shutting down).
    Truncated,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum ServerMessage {
    Welcome {
        protocol: u32,
        server: String,
        /// Steps already durable per unfinished episode of this actor, so a
        /// reconnecting actor resends only the rest: `(episode, steps)`.
        durable: Vec<(u64, u64)>,
        /// The episode number this actor goes on from when it has none in
        /// progress (one past the largest the server knows of it).
        #[serde(default)]
        next_episode: Option<u64>,
    },
    Chunk {
        id: u64,
        /// `C` actions of `action_dim` values, row-major.
        actions: Vec<f32>,
        action_dim: u32,
        edited: bool,
        q: f32,
        infer_ms: f64,
    },
    /// The episode is open; its first `durable` steps are on disk already
    /// (resend from there). `online_steps` counts every actor's steps.
    Begun {
        episode: u64,
        online_steps: u64,
        durable: u64,
        /// What the simulated human follows (absent from older servers):
        /// the run's last online episodes, how many of them the policy
        /// failed, and the human steps so far.
        #[serde(default)]
        recent_episodes: u32,
        #[serde(default)]
        recent_failures: u32,
        #[serde(default)]
        human_steps: u64,
    },
    /// The run's online budget is spent: nothing more to do.
    Finished,
    /// The first `durable` steps of `episode` are on disk (fsynced).
    Ack {
        episode: u64,
        durable: u64,
    },
    /// The server has stored the whole episode and closed it.
    EpisodeStored {
        episode: u64,
        id: u64,
    },
    /// The episode was thrown away; `steps` of it had been held.
    Discarded {
        episode: u64,
        steps: u64,
    },
    Pong {
        nonce: u64,
    },
    Stats {
        online_steps: u64,
        online_episodes: u64,
        updates: u64,
        actors: Vec<ActorStats>,
    },
    Error {
        code: ErrorCode,
        message: String,
        /// The server closes the connection after a fatal error.
        fatal: bool,
    },
    /// The acting weights that train (frozen base weights left out) after
    /// `version` update rounds, as one safetensors buffer (names
    /// `<store>/<variable>`).
    Weights {
        version: u64,
        #[serde(with = "serde_bytes")]
        safetensors: Vec<u8>,
    },
    /// The replica's weights are the newest.
    WeightsCurrent {
        version: u64,
    },
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum ErrorCode {
    Malformed,
    UnknownMessage,
    Version,
    Fingerprint,
    BadObservation,
    BadStep,
    OutOfOrder,
    TooLarge,
    Storage,
    Internal,
    Unauthorized,
    /// Another live session already uses this actor name.
    NameInUse,
}

fn encode<T: Serialize>(m: &T) -> Vec<u8> {
    // Serialising our own message types into a Vec cannot fail.
    rmp_serde::to_vec_named(m).unwrap_or_default()
}

fn decode<'a, T: Deserialize<'a>>(bytes: &'a [u8], limit: usize) -> Result<T, WireError> {
    if bytes.len() > limit {
        return Err(WireError::TooLarge {
            got: bytes.len(),
            limit,
        });
    }
    crate::bound::check(bytes, crate::bound::MAX_ELEMENTS)?;
    rmp_serde::from_slice(bytes).map_err(|e| WireError::Msgpack(e.to_string()))
}

impl ActorMessage {
    pub fn encode(&self) -> Vec<u8> {
        encode(self)
    }

    pub fn decode(bytes: &[u8], limit: usize) -> Result<Self, WireError> {
        decode(bytes, limit)
    }
}

impl ServerMessage {
    pub fn encode(&self) -> Vec<u8> {
        encode(self)
    }

    pub fn decode(bytes: &[u8], limit: usize) -> Result<Self, WireError> {
        decode(bytes, limit)
    }

    pub fn error(code: ErrorCode, err: impl std::fmt::Display, fatal: bool) -> Self {
        Self::Error {
            code,
            message: err.to_string(),
            fatal,
        }
    }
}
