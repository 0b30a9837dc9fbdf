//! An append-only, crash-tolerant episode store.
//!
//! A store is a directory: `store.json` (format, version, task and the specs
//! every step must match) and `episodes/NNNNNNNN.ep`, one file per episode.
//! An episode file is a sequence of framed records,
//! `[u32 LE payload length][u32 LE CRC-32 of payload][payload]`, where each
//! payload is a MessagePack `Record`: one `Begin`, then `Step`s as they
//! happen, then `End` with the final observation. `finish` fsyncs the file
//! and the directory. A file without `End` (a crash, a killed actor) reads
//! back as [`EpisodeFile::Incomplete`] with every intact step.
//!
//! Only a *torn write* is tolerated: a tail shorter than one whole record,
//! with no intact record after it (a crashed writer's last write). Damage
//! anywhere else (a bad checksum, even in the last record; a length field
//! that points past the end while whole records follow; a tail longer than
//! any record of the file) is [`StoreError::Corrupt`], naming the offset:
//! the file is never cut back to its intact prefix on a guess. Reopening an
//! episode cuts a torn tail only after copying it to a `.torn` sidecar, and
//! says so on stderr; [`EpisodeStore::quarantine`] moves a damaged file
//! aside, keeping every byte.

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
const QUARANTINE_DIR: &str = "quarantine";
/// The temporary name's extension while an episode file begins.
const BEGIN_EXT: &str = "begin";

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

/// A damaged episode file moved aside by [`EpisodeStore::quarantine`].
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Quarantined {
    pub id: u64,
    /// Where the file now is.
    pub to: PathBuf,
    pub bytes: u64,
    /// Steps readable before the damage: what the run no longer holds.
    pub intact_steps: usize,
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

    /// Starts a new episode file; fails if that id already exists. The file
    /// appears under its name only with its Begin record durable in it: the
    /// record is written and synced under a temporary name
    /// (`NNNNNNNN.ep.begin`), then linked into place (which, unlike a
    /// rename, refuses an existing name), so a process killed at any moment
    /// leaves either no episode file or one that reads as an episode with
    /// its steps so far, never an empty file.
    pub fn begin(&self, meta: EpisodeMeta) -> Result<EpisodeWriter, StoreError> {
        let path = self.episode_path(meta.id);
        let dir = self.dir.join(EPISODE_DIR);
        let exists = || StoreError::Exists {
            id: meta.id,
            path: path.clone(),
        };
        if path.exists() {
            return Err(exists());
        }
        let tmp = path.with_extension(format!("{EPISODE_EXT}.{BEGIN_EXT}"));
        // Left by a process killed while beginning this id: never an episode.
        match fs::remove_file(&tmp) {
            Err(e) if e.kind() != io::ErrorKind::NotFound => {
                return Err(io_err("delete", &tmp)(e));
            }
            _ => {}
        }
        let file = OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&tmp)
            .map_err(io_err("create", &tmp))?;
        let mut writer = EpisodeWriter {
            file: BufWriter::new(file),
            path: tmp.clone(),
            dir: dir.clone(),
            observation_spec: self.header.observation_spec.clone(),
            action_spec: self.header.action_spec.clone(),
            id: meta.id,
            steps: 0,
        };
        writer.write_record(&Record::Begin(meta.clone()))?;
        writer.sync()?;
        match fs::hard_link(&tmp, &path) {
            Ok(()) => {}
            Err(e) if e.kind() == io::ErrorKind::AlreadyExists => return Err(exists()),
            // A filesystem without hard links: one writer owns a store, so a
            // rename after the check above is as good.
            Err(_) => fs::rename(&tmp, &path).map_err(io_err("rename into", &path))?,
        }
        if tmp.exists() {
            fs::remove_file(&tmp).map_err(io_err("delete", &tmp))?;
        }
        // The file's directory entry is durable before any of its steps is
        // acknowledged (a sync of the file alone does not make the name so).
        sync_dir(&dir)?;
        writer.path = path;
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
            .read(true)
            .write(true)
            .open(&path)
            .map_err(io_err("open", &path))?;
        let len = file.metadata().map_err(io_err("stat", &path))?.len();
        if len > valid_len {
            let sidecar = keep_torn_tail(&path, &file, valid_len, len)?;
            eprintln!(
                "warning: {} ended in a torn write ({} bytes after the last intact record, \
                 byte {valid_len}); those bytes are kept in {} and the episode goes on from \
                 its {} intact steps",
                path.display(),
                len - valid_len,
                sidecar.display(),
                steps.len()
            );
            file.set_len(valid_len)
                .and_then(|_| file.sync_data())
                .map_err(io_err("truncate", &path))?;
        }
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

    /// Moves every damaged episode file aside (see [`Self::quarantine`]);
    /// files that read back, complete or torn, stay.
    pub fn quarantine_damaged(&self) -> Result<Vec<Quarantined>, StoreError> {
        let mut moved = Vec::new();
        for id in self.episode_ids()? {
            match self.read(id) {
                Ok(_) => {}
                Err(StoreError::Corrupt { .. }) => moved.push(self.quarantine(id)?),
                Err(e) => return Err(e),
            }
        }
        Ok(moved)
    }

    /// Moves a damaged episode file out of the way, into `quarantine/` of
    /// the store, every byte kept; returns where it went and how many steps
    /// it held before the damage (what leaving it out of the run loses).
    pub fn quarantine(&self, id: u64) -> Result<Quarantined, StoreError> {
        let path = self.episode_path(id);
        let bytes = fs::read(&path).map_err(io_err("read", &path))?;
        let intact_steps = intact_steps(&bytes);
        let dir = self.dir.join(QUARANTINE_DIR);
        fs::create_dir_all(&dir).map_err(io_err("create directory", &dir))?;
        let name = path
            .file_name()
            .map(|n| n.to_os_string())
            .unwrap_or_default();
        let to = free_name(&dir.join(name));
        fs::rename(&path, &to).map_err(io_err("move aside", &path))?;
        sync_dir(&dir)?;
        sync_dir(&self.dir.join(EPISODE_DIR))?;
        Ok(Quarantined {
            id,
            to,
            bytes: bytes.len() as u64,
            intact_steps,
        })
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

/// `path` with `.1`, `.2`, ... appended until no such file exists.
fn free_name(path: &Path) -> PathBuf {
    let mut to = path.to_path_buf();
    let mut k = 0u32;
    while to.exists() {
        k += 1;
        to = PathBuf::from(format!("{}.{k}", path.display()));
    }
    to
}

/// Copies `file[from..len]` to a `.torn` sidecar beside `path` (durably)
/// before the caller cuts it off.
fn keep_torn_tail(path: &Path, file: &File, from: u64, len: u64) -> Result<PathBuf, StoreError> {
    let mut tail = Vec::with_capacity((len - from) as usize);
    let mut reader = file;
    reader
        .seek(SeekFrom::Start(from))
        .and_then(|_| reader.read_to_end(&mut tail))
        .map_err(io_err("read the torn tail of", path))?;
    let sidecar = free_name(&PathBuf::from(format!("{}.torn", path.display())));
    let mut f = File::create(&sidecar).map_err(io_err("create", &sidecar))?;
    f.write_all(&tail)
        .and_then(|_| f.sync_all())
        .map_err(io_err("write", &sidecar))?;
    if let Some(dir) = sidecar.parent() {
        sync_dir(dir)?;
    }
    Ok(sidecar)
}

/// A record's payload starts with its variant's name (MessagePack map of one
/// entry: `{"Step": ...}`, `{"End": ...}`): what a whole record after a
/// damaged one is recognised by.
const STEP_MARK: &[u8] = b"\x81\xa4Step";
const END_MARK: &[u8] = b"\x81\xa3End";

/// The first whole, checksummed Step or End record that starts after
/// `from`, as its frame's offset.
fn next_intact_record(bytes: &[u8], from: usize) -> Option<usize> {
    let mut at = from;
    while at < bytes.len() {
        let rest = &bytes[at..];
        let hit = [STEP_MARK, END_MARK]
            .iter()
            .filter_map(|m| rest.windows(m.len()).position(|w| w == *m))
            .min()?;
        let payload_start = at + hit;
        at = payload_start + 1;
        let Some(frame) = payload_start.checked_sub(8).filter(|&f| f >= from) else {
            continue;
        };
        let len = u32::from_le_bytes([
            bytes[frame],
            bytes[frame + 1],
            bytes[frame + 2],
            bytes[frame + 3],
        ]) as usize;
        let crc = u32::from_le_bytes([
            bytes[frame + 4],
            bytes[frame + 5],
            bytes[frame + 6],
            bytes[frame + 7],
        ]);
        if let Some(payload) = bytes.get(payload_start..payload_start + len) {
            if crc32fast::hash(payload) == crc {
                return Some(frame);
            }
        }
    }
    None
}

/// Steps readable at the start of a file, before any damage.
fn intact_steps(bytes: &[u8]) -> usize {
    let mut steps = 0;
    let _ = walk_records(bytes, |_, record| {
        steps += usize::from(matches!(record, Record::Step(_)));
    });
    steps
}

/// Where the walk over a file's records stopped.
enum Walk {
    /// Every byte read, ending on a whole record.
    End,
    /// A torn write at this offset: the tail after it is shorter than one
    /// record and holds no whole record.
    Torn(usize),
}

/// Calls `each` with every whole record in order; stops at a torn tail or
/// at damage (an error naming the offset and the reason).
fn walk_records(
    bytes: &[u8],
    mut each: impl FnMut(usize, Record),
) -> Result<Walk, (usize, String)> {
    let mut offset = 0usize;
    // The largest step or end record read so far, frame included: a torn
    // write is shorter than one record.
    let mut largest: Option<usize> = None;
    while offset < bytes.len() {
        let tail = bytes.len() - offset;
        let torn_or_damaged = |what: &str| -> Result<Walk, (usize, String)> {
            if let Some(next) = next_intact_record(bytes, offset + 1) {
                return Err((
                    offset,
                    format!("{what}, but a whole record follows at byte {next}"),
                ));
            }
            if let Some(frame) = bytes.get(offset..offset + 8) {
                let crc = u32::from_le_bytes([frame[4], frame[5], frame[6], frame[7]]);
                if crc32fast::hash(&bytes[offset + 8..]) == crc {
                    return Err((
                        offset,
                        format!(
                            "{what}, but the {} bytes after it are the whole record",
                            tail - 8
                        ),
                    ));
                }
            }
            match largest {
                // Step records differ in size by a few bytes at most.
                Some(l) if tail > l + 64 => Err((
                    offset,
                    format!(
                        "{what}, and the {tail} bytes left are more than one record \
                         (the largest is {l} bytes): not a torn write"
                    ),
                )),
                _ => Ok(Walk::Torn(offset)),
            }
        };
        let Some(frame) = bytes.get(offset..offset + 8) else {
            return torn_or_damaged("a frame header is cut short");
        };
        let len = u32::from_le_bytes([frame[0], frame[1], frame[2], frame[3]]);
        let crc = u32::from_le_bytes([frame[4], frame[5], frame[6], frame[7]]);
        if len > MAX_RECORD_BYTES {
            return Err((offset, format!("record length {len} exceeds the limit")));
        }
        let start = offset + 8;
        let end = start + len as usize;
        let Some(payload) = bytes.get(start..end) else {
            return torn_or_damaged(&format!(
                "record length {len} points past the end of the file"
            ));
        };
        if crc32fast::hash(payload) != crc {
            return Err((offset, "checksum mismatch".into()));
        }
        let record: Record = rmp_serde::from_slice(payload)
            .map_err(|e| (offset, format!("undecodable record: {e}")))?;
        if !matches!(record, Record::Begin(_)) {
            largest = Some(largest.map_or(end - offset, |l| l.max(end - offset)));
        }
        each(offset, record);
        offset = end;
    }
    Ok(Walk::End)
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
    let mut meta: Option<EpisodeMeta> = None;
    let mut steps = Vec::new();
    let mut end: Option<Observation> = None;
    // The first record out of the order Begin, Step..., End, with its
    // offset (the walk reads on; the first violation is what is reported).
    let mut order: Option<(usize, &str)> = None;
    let walk = walk_records(&bytes, |offset, record| {
        if order.is_some() {
            return;
        }
        let bad = match (record, meta.is_some(), end.is_some()) {
            (_, _, true) => "data after the end record",
            (Record::Begin(m), false, _) => {
                meta = Some(m);
                return;
            }
            (Record::Step(s), true, _) => {
                steps.push(*s);
                return;
            }
            (Record::End { final_observation }, true, _) => {
                end = Some(final_observation);
                return;
            }
            (_, false, _) => "first record is not Begin",
            (Record::Begin(_), true, _) => "second Begin record",
        };
        order = Some((offset, bad));
    });
    let walk = walk.map_err(|(offset, reason)| corrupt(offset, reason))?;
    if let Some((offset, reason)) = order {
        return Err(corrupt(offset, reason.into()));
    }
    let Some(meta) = meta else {
        return Err(corrupt(0, "no Begin record".into()));
    };
    match (end, walk) {
        (Some(final_observation), Walk::End) => Ok(EpisodeFile::Complete(Episode {
            meta,
            steps,
            final_observation,
        })),
        (Some(_), Walk::Torn(offset)) => Err(corrupt(offset, "data after the end record".into())),
        (None, walk) => Ok(EpisodeFile::Incomplete {
            meta,
            steps,
            valid_len: match walk {
                Walk::End => bytes.len() as u64,
                Walk::Torn(offset) => offset as u64,
            },
        }),
    }
}
