//! Storage of executed steps. This crate holds the on-disk episode store
//! (format in `docs/episode-store.md`); the replay buffer that assembles chunk
//! transitions from it builds on the same files.

pub mod store;

pub use store::{
    EpisodeFile, EpisodeStore, EpisodeWriter, StoreError, StoreHeader, FORMAT_NAME, FORMAT_VERSION,
};
