//! A LeRobotDataset v3.0 as expo-ft episodes.

use std::collections::{BTreeMap, BTreeSet};
use std::fs::File;
use std::path::{Path, PathBuf};

use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, Int32Type, Int64Type};
use arrow_array::{Array, ArrayRef, RecordBatch};
use arrow_schema::DataType;
use expo_core::{
    Action, ActionSpec, CameraSpec, Episode, EpisodeKind, EpisodeMeta, Image, Observation,
    ObservationSpec, Source, StepRecord,
};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use serde::{Deserialize, Serialize};

use crate::image::{decode_png, resize};
use crate::info::{fill_path, Feature, Info};
use crate::video::Frames;
use crate::{format_err, io_err, LeRobotError, Result};

/// Which features become what (a TOML table, every field optional).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Mapping {
    /// Feature -> camera name. Empty: every `observation.images.<name>`
    /// feature becomes camera `<name>`.
    pub cameras: BTreeMap<String, String>,
    /// The float feature that becomes proprio.
    pub state: String,
    /// The float feature that becomes the action.
    pub action: String,
    /// The reward feature, used when the dataset has it (else rewards are 0).
    pub reward: String,
    /// The episode-end feature, used when the dataset has it (else the
    /// episode ends at its last frame).
    pub done: String,
    /// The success feature, used when the dataset has it; without it a
    /// frame with a positive reward is a success, and with neither every
    /// episode counts as successful at its last frame (demonstrations).
    pub success: String,
}

impl Default for Mapping {
    fn default() -> Self {
        Self {
            cameras: BTreeMap::new(),
            state: "observation.state".into(),
            action: "action".into(),
            reward: "next.reward".into(),
            done: "next.done".into(),
            success: "next.success".into(),
        }
    }
}

impl Mapping {
    pub fn from_toml_str(s: &str) -> Result<Self> {
        toml::from_str(s).map_err(|e| LeRobotError::Mapping(e.to_string()))
    }
}

/// One episode's row in `meta/episodes/`.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeInfo {
    pub episode_index: i64,
    pub length: i64,
    pub tasks: Vec<String>,
    pub data_chunk: i64,
    pub data_file: i64,
    pub from_index: i64,
    pub to_index: i64,
    /// Where the episode's frames are, per `video` feature.
    pub videos: BTreeMap<String, VideoSpan>,
}

/// One episode's place in a `video` feature's files
/// (`meta/episodes/`: `videos/<feature>/chunk_index`, `file_index`,
/// `from_timestamp`).
#[derive(Clone, Debug, PartialEq)]
pub struct VideoSpan {
    pub chunk: i64,
    pub file: i64,
    /// Seconds into the file where the episode's frame 0 is.
    pub from_timestamp: f64,
}

/// A dataset's metadata, opened.
#[derive(Clone, Debug)]
pub struct Dataset {
    pub root: PathBuf,
    pub info: Info,
    pub episodes: Vec<EpisodeInfo>,
    /// Task strings by task index.
    pub tasks: BTreeMap<i64, String>,
}

/// What [`read`] returns: episodes and the specs they match.
#[derive(Clone, Debug)]
pub struct Imported {
    pub episodes: Vec<Episode>,
    pub observation_spec: ObservationSpec,
    pub action_spec: ActionSpec,
    /// The dataset's task strings (language instructions), by episode.
    pub episode_tasks: Vec<String>,
    /// Features of the dataset that no part of the mapping used.
    pub unused_features: Vec<String>,
}

fn read_batches(path: &Path) -> Result<Vec<RecordBatch>> {
    let pq = |source| LeRobotError::Parquet {
        path: path.display().to_string(),
        source,
    };
    let file = File::open(path).map_err(io_err(format!("open {}", path.display())))?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .map_err(pq)?
        .build()
        .map_err(pq)?;
    reader
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(|source| LeRobotError::Arrow {
            path: path.display().to_string(),
            source,
        })
}

fn column<'a>(batch: &'a RecordBatch, name: &str, path: &Path) -> Result<&'a ArrayRef> {
    batch
        .column_by_name(name)
        .ok_or_else(|| format_err(path, format!("no column {name:?}")))
}

/// Row `i` of an integer column.
fn int_at(col: &ArrayRef, i: usize, what: &str, path: &Path) -> Result<i64> {
    if col.is_null(i) {
        return Err(format_err(path, format!("{what}: null at row {i}")));
    }
    match col.data_type() {
        DataType::Int64 => Ok(col.as_primitive::<Int64Type>().value(i)),
        DataType::Int32 => Ok(i64::from(col.as_primitive::<Int32Type>().value(i))),
        t => Err(format_err(
            path,
            format!("{what}: expected integers, got {t}"),
        )),
    }
}

/// Row `i` of a float column: a scalar, or a (fixed-size) list of floats.
fn floats_at(col: &ArrayRef, i: usize, what: &str, path: &Path) -> Result<Vec<f32>> {
    if col.is_null(i) {
        return Err(format_err(path, format!("{what}: null at row {i}")));
    }
    let values = |a: ArrayRef| -> Result<Vec<f32>> {
        match a.data_type() {
            DataType::Float32 => Ok(a.as_primitive::<Float32Type>().values().to_vec()),
            DataType::Float64 => Ok(a
                .as_primitive::<Float64Type>()
                .values()
                .iter()
                .map(|&v| v as f32)
                .collect()),
            t => Err(format_err(
                path,
                format!("{what}: expected floats, got {t}"),
            )),
        }
    };
    match col.data_type() {
        DataType::Float32 => Ok(vec![col.as_primitive::<Float32Type>().value(i)]),
        DataType::Float64 => Ok(vec![col.as_primitive::<Float64Type>().value(i) as f32]),
        DataType::FixedSizeList(_, _) => values(col.as_fixed_size_list().value(i)),
        DataType::List(_) => values(col.as_list::<i32>().value(i)),
        DataType::LargeList(_) => values(col.as_list::<i64>().value(i)),
        t => Err(format_err(
            path,
            format!("{what}: expected floats or a list of floats, got {t}"),
        )),
    }
}

/// Row `i` of a float scalar column, as f64 (timestamps).
fn f64_at(col: &ArrayRef, i: usize, what: &str, path: &Path) -> Result<f64> {
    if col.is_null(i) {
        return Err(format_err(path, format!("{what}: null at row {i}")));
    }
    match col.data_type() {
        DataType::Float64 => Ok(col.as_primitive::<Float64Type>().value(i)),
        DataType::Float32 => Ok(f64::from(col.as_primitive::<Float32Type>().value(i))),
        _ => Ok(f64::from(floats_at(col, i, what, path)?[0])),
    }
}

/// Row `i` of a boolean column (a scalar or a one-element list).
fn bool_at(col: &ArrayRef, i: usize, what: &str, path: &Path) -> Result<bool> {
    if col.is_null(i) {
        return Err(format_err(path, format!("{what}: null at row {i}")));
    }
    match col.data_type() {
        DataType::Boolean => Ok(col.as_boolean().value(i)),
        DataType::FixedSizeList(_, _) | DataType::List(_) => {
            let inner = match col.data_type() {
                DataType::List(_) => col.as_list::<i32>().value(i),
                _ => col.as_fixed_size_list().value(i),
            };
            match inner.data_type() {
                DataType::Boolean if inner.len() == 1 => Ok(inner.as_boolean().value(0)),
                _ => Err(format_err(
                    path,
                    format!("{what}: expected one bool per row"),
                )),
            }
        }
        _ => Ok(floats_at(col, i, what, path)?
            .first()
            .copied()
            .unwrap_or(0.0)
            != 0.0),
    }
}

/// Row `i` of an `image` column: `struct<bytes, path>` holding PNG (or
/// any PNG-decodable) bytes.
fn image_at(col: &ArrayRef, i: usize, what: &str, path: &Path) -> Result<Image> {
    let DataType::Struct(_) = col.data_type() else {
        return Err(format_err(
            path,
            format!(
                "{what}: expected an image struct<bytes, path>, got {}",
                col.data_type()
            ),
        ));
    };
    let s = col.as_struct();
    let bytes = s
        .column_by_name("bytes")
        .ok_or_else(|| format_err(path, format!("{what}: image struct without `bytes`")))?;
    if bytes.is_null(i) {
        return Err(format_err(
            path,
            format!(
                "{what}: row {i} has no image bytes (images kept as separate files are not read)"
            ),
        ));
    }
    let data: &[u8] = match bytes.data_type() {
        DataType::Binary => bytes.as_binary::<i32>().value(i),
        DataType::LargeBinary => bytes.as_binary::<i64>().value(i),
        t => return Err(format_err(path, format!("{what}: image bytes of type {t}"))),
    };
    decode_png(data).map_err(|e| format_err(path, format!("{what} row {i}: {e}")))
}

impl Dataset {
    /// Reads `meta/`: info, episodes and tasks.
    pub fn open(root: &Path) -> Result<Self> {
        let info = Info::read(root)?;
        let mut files = Vec::new();
        collect_parquet(&root.join("meta/episodes"), &mut files)?;
        files.sort();
        if files.is_empty() {
            return Err(format_err(root, "no meta/episodes/**/*.parquet"));
        }
        let video_keys: Vec<&String> = info
            .features
            .iter()
            .filter(|(_, f)| f.dtype == "video")
            .map(|(k, _)| k)
            .collect();
        let mut episodes = Vec::new();
        for path in &files {
            for batch in read_batches(path)? {
                let get = |name: &str| column(&batch, name, path);
                let video_cols = video_keys
                    .iter()
                    .map(|k| {
                        let c = |what: &str| get(&format!("videos/{k}/{what}"));
                        Ok((
                            (*k).clone(),
                            c("chunk_index")?,
                            c("file_index")?,
                            c("from_timestamp")?,
                        ))
                    })
                    .collect::<Result<Vec<_>>>()?;
                let (ep, len) = (get("episode_index")?, get("length")?);
                let (chunk, file) = (get("data/chunk_index")?, get("data/file_index")?);
                let (from, to) = (get("dataset_from_index")?, get("dataset_to_index")?);
                let tasks = batch.column_by_name("tasks");
                for i in 0..batch.num_rows() {
                    let tasks = match tasks {
                        Some(t) if matches!(t.data_type(), DataType::List(_)) => {
                            let list = t.as_list::<i32>().value(i);
                            match list.data_type() {
                                DataType::Utf8 => list
                                    .as_string::<i32>()
                                    .iter()
                                    .map(|s| s.unwrap_or_default().to_string())
                                    .collect(),
                                DataType::LargeUtf8 => list
                                    .as_string::<i64>()
                                    .iter()
                                    .map(|s| s.unwrap_or_default().to_string())
                                    .collect(),
                                _ => Vec::new(),
                            }
                        }
                        _ => Vec::new(),
                    };
                    let mut videos = BTreeMap::new();
                    for (key, chunk, file, from) in &video_cols {
                        let what = format!("videos/{key}/from_timestamp");
                        videos.insert(
                            key.clone(),
                            VideoSpan {
                                chunk: int_at(chunk, i, "videos/*/chunk_index", path)?,
                                file: int_at(file, i, "videos/*/file_index", path)?,
                                from_timestamp: f64_at(from, i, &what, path)?,
                            },
                        );
                    }
                    episodes.push(EpisodeInfo {
                        episode_index: int_at(ep, i, "episode_index", path)?,
                        length: int_at(len, i, "length", path)?,
                        tasks,
                        data_chunk: int_at(chunk, i, "data/chunk_index", path)?,
                        data_file: int_at(file, i, "data/file_index", path)?,
                        from_index: int_at(from, i, "dataset_from_index", path)?,
                        to_index: int_at(to, i, "dataset_to_index", path)?,
                        videos,
                    });
                }
            }
        }
        episodes.sort_by_key(|e| e.episode_index);
        let tasks = read_tasks(&root.join("meta/tasks.parquet"))?;
        Ok(Self {
            root: root.to_path_buf(),
            info,
            episodes,
            tasks,
        })
    }

    fn feature(&self, name: &str) -> Option<&Feature> {
        self.info.features.get(name)
    }

    /// The cameras the mapping reads: (feature, camera name).
    fn cameras(&self, mapping: &Mapping) -> Result<Vec<(String, String)>> {
        if mapping.cameras.is_empty() {
            return Ok(self
                .info
                .features
                .iter()
                .filter(|(_, f)| f.is_visual())
                .filter_map(|(k, _)| {
                    k.strip_prefix("observation.images.")
                        .map(|cam| (k.clone(), cam.to_string()))
                })
                .collect());
        }
        mapping
            .cameras
            .iter()
            .map(|(feature, cam)| match self.feature(feature) {
                Some(f) if f.is_visual() => Ok((feature.clone(), cam.clone())),
                Some(f) => Err(LeRobotError::Mapping(format!(
                    "cameras: {feature:?} is a {} feature, not an image or video",
                    f.dtype
                ))),
                None => Err(LeRobotError::Mapping(format!(
                    "cameras: no feature {feature:?}; the dataset has {}",
                    self.feature_list()
                ))),
            })
            .collect()
    }

    fn feature_list(&self) -> String {
        self.info
            .features
            .keys()
            .map(String::as_str)
            .collect::<Vec<_>>()
            .join(", ")
    }

    fn vector_feature(&self, name: &str, role: &str) -> Result<&Feature> {
        match self.feature(name) {
            Some(f) if matches!(f.dtype.as_str(), "float32" | "float64") && f.shape.len() == 1 => {
                Ok(f)
            }
            Some(f) => Err(LeRobotError::Mapping(format!(
                "{role} = {name:?} is {} {:?}: expected a float vector",
                f.dtype, f.shape
            ))),
            None => Err(LeRobotError::Mapping(format!(
                "{role} = {name:?}: no such feature; the dataset has {}",
                self.feature_list()
            ))),
        }
    }
}

fn collect_parquet(dir: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
    if !dir.is_dir() {
        return Ok(());
    }
    for entry in std::fs::read_dir(dir).map_err(io_err(format!("list {}", dir.display())))? {
        let path = entry
            .map_err(io_err(format!("list {}", dir.display())))?
            .path();
        if path.is_dir() {
            collect_parquet(&path, out)?;
        } else if path.extension().is_some_and(|e| e == "parquet") {
            out.push(path);
        }
    }
    Ok(())
}

/// `meta/tasks.parquet`: `task_index` and the task string (pandas' index
/// column `__index_level_0__`, or a `task` column).
fn read_tasks(path: &Path) -> Result<BTreeMap<i64, String>> {
    let mut out = BTreeMap::new();
    if !path.exists() {
        return Ok(out);
    }
    for batch in read_batches(path)? {
        let idx = column(&batch, "task_index", path)?;
        let names = batch
            .column_by_name("__index_level_0__")
            .or_else(|| batch.column_by_name("task"))
            .ok_or_else(|| format_err(path, "no task strings (`__index_level_0__` or `task`)"))?;
        for i in 0..batch.num_rows() {
            let name = match names.data_type() {
                DataType::Utf8 => names.as_string::<i32>().value(i).to_string(),
                DataType::LargeUtf8 => names.as_string::<i64>().value(i).to_string(),
                t => return Err(format_err(path, format!("task strings of type {t}"))),
            };
            out.insert(int_at(idx, i, "task_index", path)?, name);
        }
    }
    Ok(out)
}

/// `(min, max)` of a feature from `meta/stats.json`, when there.
fn stats_bounds(root: &Path, name: &str) -> Option<(Vec<f32>, Vec<f32>)> {
    let text = std::fs::read_to_string(root.join("meta/stats.json")).ok()?;
    let v: serde_json::Value = serde_json::from_str(&text).ok()?;
    let get = |k: &str| -> Option<Vec<f32>> {
        v.get(name)?
            .get(k)?
            .as_array()?
            .iter()
            .map(|x| x.as_f64().map(|f| f as f32))
            .collect()
    };
    Some((get("min")?, get("max")?))
}

/// The dataset's episodes under `mapping`. With `target` (a task's specs)
/// images are resized to its camera sizes and the camera names, state and
/// action widths must match it; without, the specs follow the dataset
/// (action bounds from `meta/stats.json`'s min and max, or -1..1, widened
/// to hold every action). `task` names the episodes' task in the store.
pub fn read(
    root: &Path,
    mapping: &Mapping,
    target: Option<(&ObservationSpec, &ActionSpec)>,
    task: &str,
) -> Result<Imported> {
    let ds = Dataset::open(root)?;
    let cameras = ds.cameras(mapping)?;
    let state_f = ds.vector_feature(&mapping.state, "state")?;
    let action_f = ds.vector_feature(&mapping.action, "action")?;
    let (p, a) = (state_f.shape[0], action_f.shape[0]);
    let has = |k: &str| ds.feature(k).is_some();

    // The specs the episodes must match.
    let observation_spec = match target {
        Some((spec, _)) => {
            let names: BTreeSet<&str> = cameras.iter().map(|(_, c)| c.as_str()).collect();
            let want: BTreeSet<&str> = spec.cameras.iter().map(|c| c.name.as_str()).collect();
            if names != want {
                return Err(LeRobotError::Mapping(format!(
                    "cameras {names:?} from the dataset, but the task has {want:?}: map them with \
                     [cameras] \"observation.images.<x>\" = \"<camera>\""
                )));
            }
            if p != spec.proprio_dim {
                return Err(LeRobotError::Mapping(format!(
                    "state {:?} has {p} values, the task's proprio {}",
                    mapping.state, spec.proprio_dim
                )));
            }
            spec.clone()
        }
        None => {
            let cams = cameras
                .iter()
                .map(|(f, name)| {
                    let shape = &ds.info.features[f].shape;
                    let (h, w) = match shape.as_slice() {
                        [h, w, 3] => (*h as u32, *w as u32),
                        _ => {
                            return Err(format_err(
                                root,
                                format!("{f}: image shape {shape:?}, expected [H, W, 3]"),
                            ))
                        }
                    };
                    CameraSpec::new(name.clone(), h, w)
                        .map_err(|e| LeRobotError::Mapping(format!("camera {name:?}: {e}")))
                })
                .collect::<Result<Vec<_>>>()?;
            ObservationSpec {
                cameras: cams,
                proprio_dim: p,
                proprio_names: state_f
                    .name_list()
                    .filter(|n| n.len() == p)
                    .unwrap_or_else(|| (0..p).map(|i| format!("state[{i}]")).collect()),
            }
        }
    };
    if let Some((_, act)) = target {
        if a != act.dim() {
            return Err(LeRobotError::Mapping(format!(
                "action {:?} has {a} values, the task's actions {}",
                mapping.action,
                act.dim()
            )));
        }
    }

    // Video cameras: every file they need, decoded once (frames resized
    // to the camera's size as they come out of the decoder).
    let videos = decode_videos(&ds, &cameras, &observation_spec)?;
    let by_index: BTreeMap<i64, &EpisodeInfo> =
        ds.episodes.iter().map(|e| (e.episode_index, e)).collect();
    let tolerance = 0.5 / ds.info.fps;

    // Every frame, grouped by episode.
    let mut frames: BTreeMap<i64, Vec<(i64, StepRecord)>> = BTreeMap::new();
    let files: BTreeSet<(i64, i64)> = ds
        .episodes
        .iter()
        .map(|e| (e.data_chunk, e.data_file))
        .collect();
    for (chunk, file) in files {
        let path = ds
            .root
            .join(fill_path(&ds.info.data_path, chunk, file, None)?);
        for batch in read_batches(&path)? {
            let col = |name: &str| column(&batch, name, &path);
            let (ep_col, fi_col) = (col("episode_index")?, col("frame_index")?);
            let (state_col, action_col) = (col(&mapping.state)?, col(&mapping.action)?);
            let opt = |name: &str| has(name).then(|| batch.column_by_name(name)).flatten();
            let (reward_col, done_col, success_col) = (
                opt(&mapping.reward),
                opt(&mapping.done),
                opt(&mapping.success),
            );
            let source_col = opt("expo.source");
            let image_cols = cameras
                .iter()
                .filter(|(f, _)| !videos.is_video(f))
                .map(|(f, name)| Ok((name.clone(), col(f)?)))
                .collect::<Result<Vec<_>>>()?;
            let video_cams: Vec<&(String, String)> =
                cameras.iter().filter(|(f, _)| videos.is_video(f)).collect();
            let ts_col = if video_cams.is_empty() {
                None
            } else {
                Some(col("timestamp")?)
            };
            for i in 0..batch.num_rows() {
                let episode_index = int_at(ep_col, i, "episode_index", &path)?;
                let mut obs = Observation {
                    cameras: BTreeMap::new(),
                    proprio: floats_at(state_col, i, &mapping.state, &path)?,
                };
                for (name, c) in &image_cols {
                    let img = image_at(c, i, name, &path)?;
                    let spec = camera_spec(&observation_spec, name)?;
                    obs.cameras
                        .insert(name.clone(), resize(&img, spec.height, spec.width));
                }
                if let Some(ts_col) = ts_col {
                    let t = f64_at(ts_col, i, "timestamp", &path)?;
                    let info = by_index.get(&episode_index).ok_or_else(|| {
                        format_err(
                            &path,
                            format!("row {i}: episode {episode_index} is not in meta/episodes"),
                        )
                    })?;
                    for (feature, name) in &video_cams {
                        let img = videos.frame(feature, info, t, tolerance)?;
                        obs.cameras.insert(name.clone(), img.clone());
                    }
                }
                let action = floats_at(action_col, i, &mapping.action, &path)?;
                if obs.proprio.len() != p || action.len() != a {
                    return Err(format_err(
                        &path,
                        format!(
                            "row {i}: state has {} values and action {}, the features say {p} and {a}",
                            obs.proprio.len(),
                            action.len()
                        ),
                    ));
                }
                let reward = match reward_col {
                    Some(c) => floats_at(c, i, &mapping.reward, &path)?[0],
                    None => 0.0,
                };
                let done = match done_col {
                    Some(c) => bool_at(c, i, &mapping.done, &path)?,
                    None => false,
                };
                let success = match success_col {
                    Some(c) => bool_at(c, i, &mapping.success, &path)?,
                    None => reward > 0.0,
                };
                let source = match source_col {
                    Some(c) => match int_at(c, i, "expo.source", &path)? {
                        0 => Source::Policy,
                        1 => Source::Human,
                        _ => Source::Demonstration,
                    },
                    None => Source::Demonstration,
                };
                let step = StepRecord {
                    observation: obs,
                    action: Action::new(action),
                    source,
                    reward,
                    terminated: done && success,
                    truncated: done && !success,
                    success,
                };
                frames
                    .entry(episode_index)
                    .or_default()
                    .push((int_at(fi_col, i, "frame_index", &path)?, step));
            }
        }
    }

    let any_outcome = has(&mapping.success) || has(&mapping.reward);
    let kinds = episode_kinds(root)?;
    let mut episodes = Vec::new();
    let mut episode_tasks = Vec::new();
    for (n, info) in ds.episodes.iter().enumerate() {
        let mut rows = frames.remove(&info.episode_index).unwrap_or_default();
        rows.sort_by_key(|r| r.0);
        if rows.len() as i64 != info.length {
            return Err(format_err(
                root,
                format!(
                    "episode {}: meta/episodes says {} frames, the data files hold {}",
                    info.episode_index,
                    info.length,
                    rows.len()
                ),
            ));
        }
        let kind = match &kinds {
            None => EpisodeKind::Demonstration,
            Some(k) => usize::try_from(info.episode_index)
                .ok()
                .and_then(|i| k.get(i).copied())
                .ok_or_else(|| {
                    format_err(
                        &root.join("meta/expo-ft.json"),
                        format!("no kind for episode {}", info.episode_index),
                    )
                })?,
        };
        let mut steps: Vec<StepRecord> = rows.into_iter().map(|r| r.1).collect();
        let Some(last) = steps.last_mut() else {
            continue;
        };
        if !any_outcome {
            // A demonstration without outcome features: it succeeded.
            last.success = true;
        }
        last.terminated = last.success;
        last.truncated = !last.success;
        // LeRobot keeps no observation after the last action: the last
        // frame's stands in for it.
        let final_observation = last.observation.clone();
        episode_tasks.push(
            info.tasks
                .first()
                .cloned()
                .unwrap_or_else(|| ds.tasks.values().next().cloned().unwrap_or_default()),
        );
        episodes.push(Episode {
            meta: EpisodeMeta {
                id: n as u64,
                task: task.to_string(),
                kind,
                seed: info.episode_index as u64,
                actor: None,
            },
            steps,
            final_observation,
        });
    }

    let action_spec = match target {
        Some((_, act)) => act.clone(),
        None => {
            let names = action_f
                .name_list()
                .filter(|n| n.len() == a)
                .unwrap_or_else(|| (0..a).map(|i| format!("action[{i}]")).collect());
            let (mut low, mut high) =
                stats_bounds(root, &mapping.action).unwrap_or((vec![-1.0; a], vec![1.0; a]));
            if low.len() != a || high.len() != a {
                (low, high) = (vec![-1.0; a], vec![1.0; a]);
            }
            for s in episodes.iter().flat_map(|e| &e.steps) {
                for (k, &v) in s.action.as_slice().iter().enumerate() {
                    low[k] = low[k].min(v);
                    high[k] = high[k].max(v);
                }
            }
            for k in 0..a {
                if high[k] <= low[k] {
                    (low[k], high[k]) = (low[k] - 1.0, high[k] + 1.0);
                }
            }
            ActionSpec::new(names, low, high).map_err(|e| LeRobotError::Mapping(e.to_string()))?
        }
    };
    let mut used: BTreeSet<&str> = cameras.iter().map(|(f, _)| f.as_str()).collect();
    used.extend([
        mapping.state.as_str(),
        mapping.action.as_str(),
        mapping.reward.as_str(),
        mapping.done.as_str(),
        mapping.success.as_str(),
        "expo.source",
    ]);
    used.extend(crate::info::INDEX_FEATURES);
    let unused_features = ds
        .info
        .features
        .keys()
        .filter(|k| !used.contains(k.as_str()))
        .cloned()
        .collect();
    Ok(Imported {
        episodes,
        observation_spec,
        action_spec,
        episode_tasks,
        unused_features,
    })
}

fn camera_spec<'a>(spec: &'a ObservationSpec, name: &str) -> Result<&'a CameraSpec> {
    spec.cameras
        .iter()
        .find(|s| s.name == name)
        .ok_or_else(|| LeRobotError::Mapping(format!("camera {name:?}")))
}

/// The decoded files of the mapped `video` features, by (feature, chunk,
/// file).
struct Videos {
    root: PathBuf,
    features: BTreeSet<String>,
    files: BTreeMap<(String, i64, i64), (PathBuf, Frames)>,
}

impl Videos {
    fn is_video(&self, feature: &str) -> bool {
        self.features.contains(feature)
    }

    /// The frame of `feature` at the episode's frame timestamp `t`.
    fn frame(&self, feature: &str, info: &EpisodeInfo, t: f64, tolerance: f64) -> Result<&Image> {
        let span = info.videos.get(feature).ok_or_else(|| {
            format_err(
                &self.root.join("meta/episodes"),
                format!(
                    "episode {}: no videos/{feature}/ columns",
                    info.episode_index
                ),
            )
        })?;
        let (path, frames) = self
            .files
            .get(&(feature.to_string(), span.chunk, span.file))
            .ok_or_else(|| {
                format_err(
                    &self.root,
                    format!(
                        "{feature}: file {}/{} was not decoded",
                        span.chunk, span.file
                    ),
                )
            })?;
        frames.at(span.from_timestamp + t, tolerance).map_err(|e| {
            format_err(
                path,
                format!(
                    "episode {} at {t:.4} s (from {:.4} s): {e}",
                    info.episode_index, span.from_timestamp
                ),
            )
        })
    }
}

fn decode_videos(
    ds: &Dataset,
    cameras: &[(String, String)],
    spec: &ObservationSpec,
) -> Result<Videos> {
    let mut files = BTreeMap::new();
    let mut features = BTreeSet::new();
    for (feature, name) in cameras {
        if ds.info.features[feature].dtype != "video" {
            continue;
        }
        features.insert(feature.clone());
        let template = ds.info.video_path.as_deref().ok_or_else(|| {
            format_err(
                &ds.root.join("meta/info.json"),
                format!("{feature} is a video feature but `video_path` is not set"),
            )
        })?;
        let cam = camera_spec(spec, name)?;
        let (h, w) = (cam.height, cam.width);
        let wanted: BTreeSet<(i64, i64)> = ds
            .episodes
            .iter()
            .filter_map(|e| e.videos.get(feature))
            .map(|v| (v.chunk, v.file))
            .collect();
        for (chunk, file) in wanted {
            let path = ds
                .root
                .join(fill_path(template, chunk, file, Some(feature))?);
            let frames = crate::video::decode(&path, &mut |img| resize(&img, h, w))?;
            files.insert((feature.clone(), chunk, file), (path, frames));
        }
    }
    Ok(Videos {
        root: ds.root.clone(),
        features,
        files,
    })
}

/// Imported episodes are demonstrations; an expo-ft export says otherwise
/// in `meta/expo-ft.json` (`{"episode_kinds": ["Demonstration", ...]}`).
fn episode_kinds(root: &Path) -> Result<Option<Vec<EpisodeKind>>> {
    let path = root.join("meta/expo-ft.json");
    if !path.exists() {
        return Ok(None);
    }
    let text =
        std::fs::read_to_string(&path).map_err(io_err(format!("read {}", path.display())))?;
    #[derive(Deserialize)]
    struct Kinds {
        episode_kinds: Vec<EpisodeKind>,
    }
    let kinds: Kinds = serde_json::from_str(&text).map_err(|e| format_err(&path, e.to_string()))?;
    Ok(Some(kinds.episode_kinds))
}
