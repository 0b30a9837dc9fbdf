//! LeRobotDataset **v3.0** in and out.
//!
//! A LeRobot dataset (the format LeRobot 0.4 writes; `meta/info.json`
//! says `"codebase_version": "v3.0"`) is
//!
//! ```text
//! meta/info.json                          fps, features {name: {dtype, shape, names}}, paths
//! meta/tasks.parquet                      task_index, with the task string as the pandas index
//! meta/episodes/chunk-000/file-000.parquet  per episode: length, tasks, its rows in the data files
//! meta/stats.json                         per feature min, max, mean, std, count, q01..q99
//! data/chunk-000/file-000.parquet         one row per frame: every feature, plus timestamp,
//!                                         frame_index, episode_index, index, task_index
//! videos/<feature>/chunk-000/file-000.mp4 the frames of `video` features
//! ```
//!
//! [`read`] turns such a dataset into [`expo_core::Episode`]s (cameras,
//! state and action chosen by a [`Mapping`]); [`write`] writes episodes as
//! one. Cameras are written as `image` features (PNG inside the parquet
//! files, lossless); `video` features (MP4, AV1 or H.264 as LeRobot writes
//! them) are read through FFmpeg's libraries ([`video`], the `video`
//! feature, on by default). Any other version is refused with one that
//! names it (v2.x: how to convert).

pub mod image;
pub mod info;
pub mod read;
pub mod video;
pub mod write;

pub use info::{Feature, Info};
pub use read::{read, Dataset, Mapping};
pub use write::{write, WriteReport};

use thiserror::Error;

/// The only version read and written.
pub const CODEBASE_VERSION: &str = "v3.0";

#[derive(Debug, Error)]
#[non_exhaustive]
pub enum LeRobotError {
    #[error("{what}: {source}")]
    Io {
        what: String,
        source: std::io::Error,
    },
    #[error("{path}: {source}")]
    Parquet {
        path: String,
        source: parquet::errors::ParquetError,
    },
    #[error("{path}: {source}")]
    Arrow {
        path: String,
        source: arrow_schema::ArrowError,
    },
    #[error("{path}: {reason}")]
    Format { path: String, reason: String },
    #[error(
        "{path} is a LeRobotDataset {found}; expo-ft reads and writes {CODEBASE_VERSION} only{hint}"
    )]
    Version {
        path: String,
        found: String,
        hint: String,
    },
    #[error("mapping: {0}")]
    Mapping(String),
    #[error("{0}")]
    Unsupported(String),
}

pub type Result<T> = std::result::Result<T, LeRobotError>;

pub(crate) fn io_err(what: impl Into<String>) -> impl FnOnce(std::io::Error) -> LeRobotError {
    let what = what.into();
    move |source| LeRobotError::Io { what, source }
}

pub(crate) fn format_err(path: &std::path::Path, reason: impl Into<String>) -> LeRobotError {
    LeRobotError::Format {
        path: path.display().to_string(),
        reason: reason.into(),
    }
}
