//! Storage of executed steps: the on-disk episode store (format in
//! `docs/episode-store.md`) and the replay buffer built on it, which samples
//! chunk starts and assembles chunk transitions from executed steps.

pub mod buffer;
pub mod store;

pub use buffer::{
    BufferError, ChunkSpec, ChunkStart, ChunkTransition, EpisodeProblem, ReplayBuffer, SampleFrom,
    Takeover, Timeout,
};
pub use store::{
    EpisodeFile, EpisodeStore, EpisodeWriter, Quarantined, StoreError, StoreHeader, FORMAT_NAME,
    FORMAT_VERSION,
};
