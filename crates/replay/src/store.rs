//! An append-only, crash-tolerant episode store.
//!
//! A store is a directory: `store.json` (format, version, task and the specs
//! every step must match) and `episodes/NNNNNNNN.ep`, one file per episode.
//! An episode file is a sequence of framed records,
//! `[u32 LE payload length][u32 LE CRC-32 of payload][payload]`, where each
//! payload is a MessagePack `Record`: one `Begin`, then `Step`s as they
//! happen, then `End` with the final observation. `finish` fsyncs the file
//! and the directory. A file without `End` (a crash, a killed actor) reads
//! back as [`EpisodeFile::Incomplete`] with every intact step; a torn last
//! record is dropped, a bad checksum before the end is an error that names
//! the offset.

use std::fs::{self, File, OpenOptions};
use std::io::{self, BufWriter, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use expo_core::{
    ActionSpec, Episode, EpisodeMeta, Observation, ObservationSpec, SpecError, StepRecord,
};
use serde::{Deserialize, Serialize};
use thiserror::Error;

pub const FORMAT_NAME: &str = "expo-ft-episodes";
pub const FORMAT_VERSION: u32 = 1;
/// Refuse records larger than this (a corrupt length field, not a real step).
const MAX_RECORD_BYTES: u32 = 256 << 20;
const HEADER_FILE: &str = "store.json";
const EPISODE_DIR: &str = "episodes";
const EPISODE_EXT: &str = "ep";

#[derive(Debug, Error)]
#[non_exhaustive]
pub enum StoreError {
    #[error("{op} {path}: {source}")]
    Io {
        op: &'static str,
        path: PathBuf,
        source: io::Error,
    },
    #[error("{path} is corrupt at byte {offset}: {reason}")]
    Corrupt {
        path: PathBuf,
        offset: u64,
        reason: String,
    },
    #[error("{path} is not an expo-ft episode store: {reason}")]
    Format { path: PathBuf, reason: String },
    #[error("store {path} holds {what} that differ from this run's: stored {stored}, now {now}")]
    SpecMismatch {
        path: PathBuf,
        what: &'static str,
        stored: String,
        now: String,
    },
    #[error("episode {id} already exists in {path}; refusing to overwrite it")]
    Exists { id: u64, path: PathBuf },
    #[error("step {index} of episode {id} does not match the store's spec: {source}")]
    BadStep {
        id: u64,
        index: usize,
        source: SpecError,
    },
}

fn io_err<'a>(op: &'static str, path: &'a Path) -> impl FnOnce(io::Error) -> StoreError + 'a {
    move |source| StoreError::Io {
        op,
        path: path.to_path_buf(),
        source,
    }
}

/// What `store.json` holds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StoreHeader {
    pub format: String,
    pub version: u32,
    pub task: String,
    pub observation_spec: ObservationSpec,
    pub action_spec: ActionSpec,
}

impl StoreHeader {
    pub fn new(task: &str, observation_spec: ObservationSpec, action_spec: ActionSpec) -> Self {
        Self {
            format: FORMAT_NAME.into(),
            version: FORMAT_VERSION,
            task: task.into(),
            observation_spec,
            action_spec,
        }
    }
}

/// One framed record of an episode file.
#[derive(Debug, Serialize, Deserialize)]
enum Record {
    Begin(EpisodeMeta),
    Step(Box<StepRecord>),
    End { final_observation: Observation },
}

/// An episode file as read back.
#[derive(Debug)]
pub enum EpisodeFile {
    Complete(Episode),
    /// No `End` record: the writer stopped mid-episode. `steps` holds every
    /// intact step.
    Incomplete {
        meta: EpisodeMeta,
        steps: Vec<StepRecord>,
        /// Bytes of the intact prefix (a torn tail lies beyond it).
        valid_len: u64,
    },
}

pub struct EpisodeStore {
    dir: PathBuf,
    header: StoreHeader,
}

impl EpisodeStore {
    /// Opens the store at `dir`, creating it if absent. An existing store must
    /// hold the same task and specs.
    pub fn create_or_open(dir: &Path, header: StoreHeader) -> Result<Self, StoreError> {
        if dir.join(HEADER_FILE).exists() {
            let store = Self::open(dir)?;
            store.check_matches(&header)?;
            return Ok(store);
        }
        let episodes = dir.join(EPISODE_DIR);
        fs::create_dir_all(&episodes).map_err(io_err("create directory", &episodes))?;
        let path = dir.join(HEADER_FILE);
        let tmp = dir.join(format!("{HEADER_FILE}.tmp"));
        let json = serde_json::to_vec_pretty(&header).map_err(|e| StoreError::Format {
            path: path.clone(),
            reason: e.to_string(),
        })?;
        let mut f = File::create(&tmp).map_err(io_err("create", &tmp))?;
        f.write_all(&json).map_err(io_err("write", &tmp))?;
        f.sync_all().map_err(io_err("fsync", &tmp))?;
        fs::rename(&tmp, &path).map_err(io_err("rename into", &path))?;
        sync_dir(dir)?;
        Ok(Self {
            dir: dir.to_path_buf(),
            header,
        })
    }

    /// Opens an existing store.
    pub fn open(dir: &Path) -> Result<Self, StoreError> {
        let path = dir.join(HEADER_FILE);
        let text = fs::read(&path).map_err(io_err("read", &path))?;
        let header: StoreHeader =
            serde_json::from_slice(&text).map_err(|e| StoreError::Format {
                path: path.clone(),
                reason: e.to_string(),
            })?;
        if header.format != FORMAT_NAME || header.version != FORMAT_VERSION {
            return Err(StoreError::Format {
                path,
                reason: format!(
                    "format '{}' version {}, expected '{FORMAT_NAME}' version {FORMAT_VERSION}",
                    header.format, header.version
                ),
            });
        }
        Ok(Self {
            dir: dir.to_path_buf(),
            header,
        })
    }

    fn check_matches(&self, now: &StoreHeader) -> Result<(), StoreError> {
        let h = &self.header;
        let mismatch = |what, stored: String, now: String| StoreError::SpecMismatch {
            path: self.dir.clone(),
            what,
            stored,
            now,
        };
        if h.task != now.task {
            return Err(mismatch("task", h.task.clone(), now.task.clone()));
        }
        if h.observation_spec != now.observation_spec {
            return Err(mismatch(
                "observation specs",
                format!("{:?}", h.observation_spec),
                format!("{:?}", now.observation_spec),
            ));
        }
        if h.action_spec != now.action_spec {
            return Err(mismatch(
                "action specs",
                format!("{:?}", h.action_spec),
                format!("{:?}", now.action_spec),
            ));
        }
        Ok(())
    }

    pub fn header(&self) -> &StoreHeader {
        &self.header
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn episode_path(&self, id: u64) -> PathBuf {
        self.dir
            .join(EPISODE_DIR)
            .join(format!("{id:08}.{EPISODE_EXT}"))
    }

    /// Ids of all episode files, ascending.
    pub fn episode_ids(&self) -> Result<Vec<u64>, StoreError> {
        let dir = self.dir.join(EPISODE_DIR);
        let mut ids = Vec::new();
        for entry in fs::read_dir(&dir).map_err(io_err("list", &dir))? {
            let entry = entry.map_err(io_err("list", &dir))?;
            let path = entry.path();
            if path.extension().and_then(|e| e.to_str()) != Some(EPISODE_EXT) {
                continue;
            }
            if let Some(id) = path
                .file_stem()
                .and_then(|s| s.to_str())
                .and_then(|s| s.parse().ok())
            {
                ids.push(id);
            }
        }
        ids.sort_unstable();
        Ok(ids)
    }

    /// One past the largest id in the store.
    pub fn next_id(&self) -> Result<u64, StoreError> {
        Ok(self.episode_ids()?.last().map_or(0, |id| id + 1))
    }

    /// Starts a new episode file; fails if that id already exists.
    pub fn begin(&self, meta: EpisodeMeta) -> Result<EpisodeWriter, StoreError> {
        let path = self.episode_path(meta.id);
        let file = OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&path)
            .map_err(|e| match e.kind() {
                io::ErrorKind::AlreadyExists => StoreError::Exists {
                    id: meta.id,
                    path: path.clone(),
                },
                _ => StoreError::Io {
                    op: "create",
                    path: path.clone(),
                    source: e,
                },
            })?;
        let mut writer = EpisodeWriter {
            file: BufWriter::new(file),
            path,
            dir: self.dir.join(EPISODE_DIR),
            observation_spec: self.header.observation_spec.clone(),
            action_spec: self.header.action_spec.clone(),
            id: meta.id,
            steps: 0,
        };
        writer.write_record(&Record::Begin(meta))?;
        Ok(writer)
    }

    /// Writes a whole episode and makes it durable.
    pub fn write_episode(&self, episode: &Episode) -> Result<(), StoreError> {
        let mut w = self.begin(episode.meta.clone())?;
        for step in &episode.steps {
            w.append(step)?;
        }
        w.finish(&episode.final_observation)
    }

    /// Reopens an incomplete episode file to go on appending to it: cuts a
    /// torn tail off, then returns a writer positioned after the last intact
    /// record with the episode's meta and steps so far. A complete file is
    /// refused (it is never written again).
    pub fn reopen(
        &self,
        id: u64,
    ) -> Result<(EpisodeWriter, EpisodeMeta, Vec<StepRecord>), StoreError> {
        let path = self.episode_path(id);
        let (meta, steps, valid_len) = match read_episode_file(&path)? {
            EpisodeFile::Complete(_) => return Err(StoreError::Exists { id, path }),
            EpisodeFile::Incomplete {
                meta,
                steps,
                valid_len,
            } => (meta, steps, valid_len),
        };
        let file = OpenOptions::new()
            .write(true)
            .open(&path)
            .map_err(io_err("open", &path))?;
        file.set_len(valid_len)
            .and_then(|_| file.sync_data())
            .map_err(io_err("truncate", &path))?;
        let mut file = file;
        file.seek(SeekFrom::End(0)).map_err(io_err("seek", &path))?;
        let writer = EpisodeWriter {
            file: BufWriter::new(file),
            path,
            dir: self.dir.join(EPISODE_DIR),
            observation_spec: self.header.observation_spec.clone(),
            action_spec: self.header.action_spec.clone(),
            id,
            steps: steps.len(),
        };
        Ok((writer, meta, steps))
    }

    pub fn read(&self, id: u64) -> Result<EpisodeFile, StoreError> {
        read_episode_file(&self.episode_path(id))
    }

    /// Every complete episode, ascending by id, plus the ids of incomplete ones.
    pub fn load_complete(&self) -> Result<(Vec<Episode>, Vec<u64>), StoreError> {
        let mut complete = Vec::new();
        let mut incomplete = Vec::new();
        for id in self.episode_ids()? {
            match self.read(id)? {
                EpisodeFile::Complete(e) => complete.push(e),
                EpisodeFile::Incomplete { .. } => incomplete.push(id),
            }
        }
        Ok((complete, incomplete))
    }
}

/// Appends one episode's records. Steps are validated against the store's
/// specs before they are written.
pub struct EpisodeWriter {
    file: BufWriter<File>,
    path: PathBuf,
    dir: PathBuf,
    observation_spec: ObservationSpec,
    action_spec: ActionSpec,
    id: u64,
    steps: usize,
}

impl EpisodeWriter {
    fn write_record(&mut self, record: &Record) -> Result<(), StoreError> {
        let payload = rmp_serde::to_vec_named(record).map_err(|e| StoreError::Format {
            path: self.path.clone(),
            reason: format!("cannot encode record: {e}"),
        })?;
        let len = u32::try_from(payload.len())
            .ok()
            .filter(|&l| l <= MAX_RECORD_BYTES)
            .ok_or_else(|| StoreError::Format {
                path: self.path.clone(),
                reason: format!("record of {} bytes exceeds the limit", payload.len()),
            })?;
        let crc = crc32fast::hash(&payload);
        let w = &mut self.file;
        w.write_all(&len.to_le_bytes())
            .and_then(|_| w.write_all(&crc.to_le_bytes()))
            .and_then(|_| w.write_all(&payload))
            .map_err(io_err("write", &self.path))
    }

    pub fn append(&mut self, step: &StepRecord) -> Result<(), StoreError> {
        let bad = |source| StoreError::BadStep {
            id: self.id,
            index: self.steps,
            source,
        };
        self.observation_spec
            .validate(&step.observation)
            .map_err(bad)?;
        self.action_spec.validate(&step.action).map_err(bad)?;
        self.write_record(&Record::Step(Box::new(step.clone())))?;
        self.steps += 1;
        Ok(())
    }

    /// Flushes and fsyncs what was appended so far: after this returns, those
    /// steps survive a crash.
    pub fn sync(&mut self) -> Result<(), StoreError> {
        self.file.flush().map_err(io_err("flush", &self.path))?;
        self.file
            .get_ref()
            .sync_data()
            .map_err(io_err("fsync", &self.path))
    }

    pub fn steps(&self) -> usize {
        self.steps
    }

    pub fn id(&self) -> u64 {
        self.id
    }

    /// Writes the end record and makes the whole episode durable.
    pub fn finish(mut self, final_observation: &Observation) -> Result<(), StoreError> {
        self.observation_spec
            .validate(final_observation)
            .map_err(|source| StoreError::BadStep {
                id: self.id,
                index: self.steps,
                source,
            })?;
        self.write_record(&Record::End {
            final_observation: final_observation.clone(),
        })?;
        self.sync()?;
        sync_dir(&self.dir)
    }
}

impl EpisodeWriter {
    /// Throws the episode away (a person discarded it): its file is deleted
    /// and the deletion made durable, so it never reaches a replay.
    pub fn discard(self) -> Result<(), StoreError> {
        let EpisodeWriter {
            path, dir, file, ..
        } = self;
        drop(file);
        std::fs::remove_file(&path).map_err(io_err("delete", &path))?;
        sync_dir(&dir)
    }
}

fn sync_dir(dir: &Path) -> Result<(), StoreError> {
    File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(io_err("fsync directory", dir))
}

/// Reads one episode file (see the module docs for what is tolerated).
pub fn read_episode_file(path: &Path) -> Result<EpisodeFile, StoreError> {
    let mut bytes = Vec::new();
    File::open(path)
        .and_then(|mut f| f.read_to_end(&mut bytes))
        .map_err(io_err("read", path))?;
    let corrupt = |offset: usize, reason: String| StoreError::Corrupt {
        path: path.to_path_buf(),
        offset: offset as u64,
        reason,
    };
    let mut offset = 0usize;
    let mut meta: Option<EpisodeMeta> = None;
    let mut steps = Vec::new();
    while offset < bytes.len() {
        let Some(frame) = bytes.get(offset..offset + 8) else {
            break; // torn frame header at the tail
        };
        let len = u32::from_le_bytes([frame[0], frame[1], frame[2], frame[3]]);
        let crc = u32::from_le_bytes([frame[4], frame[5], frame[6], frame[7]]);
        if len > MAX_RECORD_BYTES {
            return Err(corrupt(
                offset,
                format!("record length {len} exceeds the limit"),
            ));
        }
        let start = offset + 8;
        let Some(payload) = bytes.get(start..start + len as usize) else {
            break; // torn payload at the tail
        };
        if crc32fast::hash(payload) != crc {
            let at_tail = start + len as usize == bytes.len();
            if at_tail {
                break; // a torn final write
            }
            return Err(corrupt(offset, "checksum mismatch".into()));
        }
        let record: Record = rmp_serde::from_slice(payload)
            .map_err(|e| corrupt(offset, format!("undecodable record: {e}")))?;
        match (record, &meta) {
            (Record::Begin(m), None) => meta = Some(m),
            (Record::Step(s), Some(_)) => steps.push(*s),
            (Record::End { final_observation }, Some(m)) => {
                if start + len as usize != bytes.len() {
                    return Err(corrupt(offset, "data after the end record".into()));
                }
                return Ok(EpisodeFile::Complete(Episode {
                    meta: m.clone(),
                    steps,
                    final_observation,
                }));
            }
            (_, None) => return Err(corrupt(offset, "first record is not Begin".into())),
            (Record::Begin(_), Some(_)) => {
                return Err(corrupt(offset, "second Begin record".into()))
            }
        }
        offset = start + len as usize;
    }
    match meta {
        Some(meta) => Ok(EpisodeFile::Incomplete {
            meta,
            steps,
            valid_len: offset as u64,
        }),
        None => Err(corrupt(0, "no Begin record".into())),
    }
}
