//! expo-ft episodes as a LeRobotDataset v3.0.
//!
//! Features written: `observation.images.<camera>` (`image`: PNG bytes in
//! the parquet files), `observation.state`, `action` (float32 vectors, the
//! store's values bit for bit), `next.reward` (float32), `next.done` and
//! `next.success` (bool), `expo.source` (int64: 0 policy, 1 human, 2
//! demonstration: who chose the step's action), and LeRobot's own
//! `timestamp`, `frame_index`, `episode_index`, `index`, `task_index`.
//! `meta/expo-ft.json` keeps each episode's kind (demonstration, online,
//! evaluation), which LeRobot has no field for. An episode's final
//! observation (after its last action) has no place in the format and is
//! left out.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::Path;
use std::sync::Arc;

use arrow_array::builder::{ListBuilder, StringBuilder};
use arrow_array::{
    ArrayRef, BinaryArray, BooleanArray, FixedSizeListArray, Float32Array, Int64Array,
    LargeStringArray, RecordBatch, StringArray, StructArray,
};
use arrow_schema::{DataType, Field, Fields, Schema};
use expo_core::{ActionSpec, Episode, EpisodeKind, ObservationSpec, Source};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use serde_json::{json, Value};

use crate::image::encode_png;
use crate::info::{fill_path, Feature, Info};
use crate::read::EpisodeInfo;
use crate::{format_err, io_err, LeRobotError, Result, CODEBASE_VERSION};

/// What [`write`] wrote.
#[derive(Clone, Debug, PartialEq)]
pub struct WriteReport {
    pub episodes: usize,
    pub frames: usize,
    pub data_files: usize,
    /// Bytes on disk under the dataset directory.
    pub bytes: u64,
}

const DATA_PATH: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
const EPISODES_PATH: &str = "meta/episodes/chunk-000/file-000.parquet";
const CHUNKS_SIZE: usize = 1000;
const DATA_FILE_MB: u64 = 100;

fn source_code(s: Source) -> i64 {
    match s {
        Source::Policy => 0,
        Source::Human => 1,
        Source::Demonstration => 2,
    }
}

fn feature(dtype: &str, shape: Vec<usize>, names: Option<Vec<String>>) -> Feature {
    Feature {
        dtype: dtype.into(),
        shape,
        names: names.map(|n| json!(n)),
        info: None,
    }
}

/// The features of a dataset of `obs`/`act` episodes (LeRobot's index
/// features included).
fn features(obs: &ObservationSpec, act: &ActionSpec) -> BTreeMap<String, Feature> {
    let mut f = BTreeMap::new();
    for cam in &obs.cameras {
        f.insert(
            format!("observation.images.{}", cam.name),
            feature(
                "image",
                vec![cam.height as usize, cam.width as usize, 3],
                Some(vec!["height".into(), "width".into(), "channels".into()]),
            ),
        );
    }
    f.insert(
        "observation.state".into(),
        feature(
            "float32",
            vec![obs.proprio_dim],
            Some(obs.proprio_names.clone()),
        ),
    );
    f.insert(
        "action".into(),
        feature("float32", vec![act.dim()], Some(act.names.clone())),
    );
    f.insert("next.reward".into(), feature("float32", vec![1], None));
    f.insert("next.done".into(), feature("bool", vec![1], None));
    f.insert("next.success".into(), feature("bool", vec![1], None));
    f.insert("expo.source".into(), feature("int64", vec![1], None));
    f.insert("timestamp".into(), feature("float32", vec![1], None));
    for k in ["frame_index", "episode_index", "index", "task_index"] {
        f.insert(k.into(), feature("int64", vec![1], None));
    }
    f
}

/// The arrow type of a feature, as LeRobot (through `datasets`) writes it.
fn arrow_type(f: &Feature) -> DataType {
    let scalar = |dtype: &str| match dtype {
        "float32" => DataType::Float32,
        "float64" => DataType::Float64,
        "bool" => DataType::Boolean,
        _ => DataType::Int64,
    };
    match (f.dtype.as_str(), f.shape.as_slice()) {
        ("image", _) => DataType::Struct(image_fields()),
        (d, [1]) => scalar(d),
        (d, [n]) => {
            DataType::FixedSizeList(Arc::new(Field::new("element", scalar(d), true)), *n as i32)
        }
        (d, _) => scalar(d),
    }
}

fn image_fields() -> Fields {
    Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ])
}

/// The `huggingface` schema metadata `datasets` writes beside the columns.
fn hf_metadata(features: &BTreeMap<String, Feature>) -> String {
    let mut out = serde_json::Map::new();
    for (k, f) in features {
        let value = |d: &str| json!({"dtype": d, "_type": "Value"});
        let v = match (f.dtype.as_str(), f.shape.as_slice()) {
            ("image", _) => json!({"_type": "Image"}),
            (d, [1]) => value(d),
            (d, [n]) => json!({"feature": value(d), "length": n, "_type": "List"}),
            (d, _) => value(d),
        };
        out.insert(k.clone(), v);
    }
    json!({"info": {"features": out}}).to_string()
}

fn props() -> WriterProperties {
    WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .build()
}

fn write_parquet(path: &Path, batch: &RecordBatch) -> Result<()> {
    let pq = |source| LeRobotError::Parquet {
        path: path.display().to_string(),
        source,
    };
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(io_err(format!("create {}", dir.display())))?;
    }
    let file = File::create(path).map_err(io_err(format!("create {}", path.display())))?;
    let mut w = ArrowWriter::try_new(file, batch.schema(), Some(props())).map_err(pq)?;
    w.write(batch).map_err(pq)?;
    let file = w.into_inner().map_err(pq)?;
    file.sync_all()
        .map_err(io_err(format!("sync {}", path.display())))
}

/// The rows of one data file.
#[derive(Default)]
struct Rows {
    images: BTreeMap<String, Vec<Vec<u8>>>,
    paths: BTreeMap<String, Vec<String>>,
    state: Vec<f32>,
    action: Vec<f32>,
    reward: Vec<f32>,
    done: Vec<bool>,
    success: Vec<bool>,
    source: Vec<i64>,
    timestamp: Vec<f32>,
    frame_index: Vec<i64>,
    episode_index: Vec<i64>,
    index: Vec<i64>,
    task_index: Vec<i64>,
    png_bytes: u64,
}

impl Rows {
    fn len(&self) -> usize {
        self.index.len()
    }

    fn batch(
        mut self,
        features: &BTreeMap<String, Feature>,
        p: usize,
        a: usize,
    ) -> Result<RecordBatch> {
        let arrow = |source| LeRobotError::Arrow {
            path: "data".into(),
            source,
        };
        let list = |values: Vec<f32>, n: usize| -> Result<ArrayRef> {
            let field = Arc::new(Field::new("element", DataType::Float32, true));
            Ok(Arc::new(
                FixedSizeListArray::try_new(
                    field,
                    n as i32,
                    Arc::new(Float32Array::from(values)),
                    None,
                )
                .map_err(arrow)?,
            ))
        };
        let mut images = std::mem::take(&mut self.images);
        let mut paths = std::mem::take(&mut self.paths);
        let mut columns: Vec<(String, ArrayRef)> = Vec::new();
        for name in features.keys() {
            let col: ArrayRef = match name.as_str() {
                "observation.state" => list(std::mem::take(&mut self.state), p)?,
                "action" => list(std::mem::take(&mut self.action), a)?,
                "next.reward" => Arc::new(Float32Array::from(std::mem::take(&mut self.reward))),
                "next.done" => Arc::new(BooleanArray::from(std::mem::take(&mut self.done))),
                "next.success" => Arc::new(BooleanArray::from(std::mem::take(&mut self.success))),
                "expo.source" => Arc::new(Int64Array::from(std::mem::take(&mut self.source))),
                "timestamp" => Arc::new(Float32Array::from(std::mem::take(&mut self.timestamp))),
                "frame_index" => Arc::new(Int64Array::from(std::mem::take(&mut self.frame_index))),
                "episode_index" => {
                    Arc::new(Int64Array::from(std::mem::take(&mut self.episode_index)))
                }
                "index" => Arc::new(Int64Array::from(std::mem::take(&mut self.index))),
                "task_index" => Arc::new(Int64Array::from(std::mem::take(&mut self.task_index))),
                other => {
                    let cam = other.strip_prefix("observation.images.").ok_or_else(|| {
                        LeRobotError::Unsupported(format!("no writer for feature {other:?}"))
                    })?;
                    let bytes = images.remove(cam).unwrap_or_default();
                    let names = paths.remove(cam).unwrap_or_default();
                    let bytes: Vec<&[u8]> = bytes.iter().map(Vec::as_slice).collect();
                    Arc::new(
                        StructArray::try_new(
                            image_fields(),
                            vec![
                                Arc::new(BinaryArray::from_vec(bytes)) as ArrayRef,
                                Arc::new(StringArray::from(names)) as ArrayRef,
                            ],
                            None,
                        )
                        .map_err(arrow)?,
                    )
                }
            };
            columns.push((name.clone(), col));
        }
        let fields: Vec<Field> = features
            .iter()
            .map(|(k, f)| Field::new(k, arrow_type(f), true))
            .collect();
        let mut meta = std::collections::HashMap::new();
        meta.insert("huggingface".to_string(), hf_metadata(features));
        let schema = Arc::new(Schema::new_with_metadata(fields, meta));
        RecordBatch::try_new(schema, columns.into_iter().map(|c| c.1).collect()).map_err(arrow)
    }
}

/// The nine statistics LeRobot keeps per dimension, in its names.
fn stat_entries(
    min: f64,
    max: f64,
    mean: f64,
    std: f64,
    q: &dyn Fn(f64) -> f64,
) -> [(&'static str, f64); 9] {
    [
        ("min", min),
        ("max", max),
        ("mean", mean),
        ("std", std),
        ("q01", q(0.01)),
        ("q10", q(0.10)),
        ("q50", q(0.50)),
        ("q90", q(0.90)),
        ("q99", q(0.99)),
    ]
}

/// Per-dimension statistics LeRobot keeps in `meta/stats.json` (min, max,
/// mean, population std, count, and the quantiles q01..q99 interpolated
/// linearly between order statistics) of `rows` values of width `dim`.
fn vector_stats(values: &[f32], dim: usize) -> Value {
    let n = values.len() / dim.max(1);
    let mut out: BTreeMap<&str, Vec<f64>> = BTreeMap::new();
    for d in 0..dim {
        let mut col: Vec<f64> = (0..n).map(|i| f64::from(values[i * dim + d])).collect();
        col.sort_by(f64::total_cmp);
        let mean = col.iter().sum::<f64>() / n.max(1) as f64;
        let var = col.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n.max(1) as f64;
        let q = |p: f64| {
            if col.is_empty() {
                return 0.0;
            }
            let x = p * (col.len() - 1) as f64;
            let (lo, hi) = (x.floor() as usize, x.ceil() as usize);
            col[lo] + (col[hi] - col[lo]) * (x - lo as f64)
        };
        let (min, max) = (
            col.first().copied().unwrap_or(0.0),
            col.last().copied().unwrap_or(0.0),
        );
        for (k, v) in stat_entries(min, max, mean, var.sqrt(), &q) {
            out.entry(k).or_default().push(v);
        }
    }
    let mut v = serde_json::to_value(out).unwrap_or(Value::Null);
    v["count"] = json!([n]);
    v
}

/// Image statistics per channel in [0, 1], shaped `[3, 1, 1]` as LeRobot's,
/// from 256-bin histograms of the RGB bytes (exact: pixels are bytes).
fn image_stats(hist: &[[u64; 256]; 3]) -> Value {
    let mut out: BTreeMap<&str, Vec<Value>> = BTreeMap::new();
    let mut count = 0u64;
    for h in hist {
        let n: u64 = h.iter().sum();
        count = n;
        let v = |i: usize| i as f64 / 255.0;
        let mean = h
            .iter()
            .enumerate()
            .map(|(i, &c)| v(i) * c as f64)
            .sum::<f64>()
            / n.max(1) as f64;
        let var = h
            .iter()
            .enumerate()
            .map(|(i, &c)| (v(i) - mean).powi(2) * c as f64)
            .sum::<f64>()
            / n.max(1) as f64;
        // The k-th smallest value (0-based).
        let order = |k: u64| {
            let mut seen = 0u64;
            for (i, &c) in h.iter().enumerate() {
                seen += c;
                if seen > k {
                    return v(i);
                }
            }
            v(255)
        };
        let q = |p: f64| {
            if n == 0 {
                return 0.0;
            }
            let x = p * (n - 1) as f64;
            let (lo, hi) = (order(x.floor() as u64), order(x.ceil() as u64));
            lo + (hi - lo) * (x - x.floor())
        };
        let first = h.iter().position(|&c| c > 0).unwrap_or(0);
        let last = h.iter().rposition(|&c| c > 0).unwrap_or(0);
        for (k, x) in stat_entries(v(first), v(last), mean, var.sqrt(), &q) {
            out.entry(k).or_default().push(json!([[x]]));
        }
    }
    let mut v = serde_json::to_value(out).unwrap_or(Value::Null);
    v["count"] = json!([count]);
    v
}

/// Writes `episodes` (all of `obs`/`act`) to `out` as a LeRobotDataset
/// v3.0 at `fps`. `task_of` gives each episode's task string (LeRobot's
/// language instruction). `out` must not exist or be empty.
pub fn write(
    episodes: &[Episode],
    obs: &ObservationSpec,
    act: &ActionSpec,
    fps: f64,
    robot_type: Option<&str>,
    out: &Path,
    task_of: &dyn Fn(&Episode) -> String,
) -> Result<WriteReport> {
    if out.exists()
        && std::fs::read_dir(out)
            .map_err(io_err(format!("list {}", out.display())))?
            .next()
            .is_some()
    {
        return Err(format_err(
            out,
            "exists and is not empty: choose a new directory for the dataset",
        ));
    }
    let features = features(obs, act);
    let (p, a) = (obs.proprio_dim, act.dim());
    let mut tasks: Vec<String> = Vec::new();
    let mut ep_rows: Vec<EpisodeInfo> = Vec::new();
    let mut rows = Rows::default();
    let (mut chunk, mut file, mut data_files) = (0i64, 0i64, 0usize);
    let mut index = 0i64;
    let mut all_state = Vec::new();
    let mut all_action = Vec::new();
    let mut all_reward = Vec::new();
    let mut all_pixels: BTreeMap<String, [[u64; 256]; 3]> = BTreeMap::new();
    let flush = |rows: Rows, chunk: i64, file: i64| -> Result<()> {
        if rows.len() == 0 {
            return Ok(());
        }
        let path = out.join(fill_path(DATA_PATH, chunk, file, None)?);
        let batch = rows.batch(&features, p, a)?;
        write_parquet(&path, &batch)
    };
    for (e, ep) in episodes.iter().enumerate() {
        let task = task_of(ep);
        let task_index = match tasks.iter().position(|t| t == &task) {
            Some(i) => i as i64,
            None => {
                tasks.push(task.clone());
                tasks.len() as i64 - 1
            }
        };
        let from = index;
        for (t, step) in ep.steps.iter().enumerate() {
            obs.validate(&step.observation)
                .map_err(|err| format_err(out, format!("episode {e} step {t}: {err}")))?;
            act.validate(&step.action)
                .map_err(|err| format_err(out, format!("episode {e} step {t}: {err}")))?;
            for cam in &obs.cameras {
                let img = &step.observation.cameras[&cam.name];
                let png = encode_png(img).map_err(io_err("encode a PNG"))?;
                rows.png_bytes += png.len() as u64;
                rows.images.entry(cam.name.clone()).or_default().push(png);
                rows.paths
                    .entry(cam.name.clone())
                    .or_default()
                    .push(format!("frame-{t:06}.png"));
                let hist = all_pixels
                    .entry(cam.name.clone())
                    .or_insert([[0u64; 256]; 3]);
                for px in img.data.chunks_exact(3) {
                    for c in 0..3 {
                        hist[c][usize::from(px[c])] += 1;
                    }
                }
            }
            rows.state.extend_from_slice(&step.observation.proprio);
            rows.action.extend_from_slice(step.action.as_slice());
            rows.reward.push(step.reward);
            rows.done
                .push(step.terminated || step.truncated || t + 1 == ep.steps.len());
            rows.success.push(step.success);
            rows.source.push(source_code(step.source));
            rows.timestamp.push((t as f64 / fps) as f32);
            rows.frame_index.push(t as i64);
            rows.episode_index.push(e as i64);
            rows.index.push(index);
            rows.task_index.push(task_index);
            all_state.extend_from_slice(&step.observation.proprio);
            all_action.extend_from_slice(step.action.as_slice());
            all_reward.push(step.reward);
            index += 1;
        }
        ep_rows.push(EpisodeInfo {
            episode_index: e as i64,
            length: ep.steps.len() as i64,
            tasks: vec![task],
            data_chunk: chunk,
            data_file: file,
            from_index: from,
            to_index: index,
            // Cameras are written as `image` features, not videos.
            videos: Default::default(),
        });
        if rows.png_bytes > DATA_FILE_MB * 1024 * 1024 {
            flush(std::mem::take(&mut rows), chunk, file)?;
            data_files += 1;
            file += 1;
            if file as usize == CHUNKS_SIZE {
                (chunk, file) = (chunk + 1, 0);
            }
        }
    }
    if rows.len() > 0 {
        flush(rows, chunk, file)?;
        data_files += 1;
    }

    write_episodes_meta(out, &ep_rows)?;
    write_tasks(out, &tasks)?;

    let mut stats = serde_json::Map::new();
    stats.insert("observation.state".into(), vector_stats(&all_state, p));
    stats.insert("action".into(), vector_stats(&all_action, a));
    stats.insert("next.reward".into(), vector_stats(&all_reward, 1));
    for (cam, px) in &all_pixels {
        stats.insert(format!("observation.images.{cam}"), image_stats(px));
    }
    write_json(&out.join("meta/stats.json"), &Value::Object(stats))?;

    let kinds: Vec<EpisodeKind> = episodes.iter().map(|e| e.meta.kind).collect();
    write_json(
        &out.join("meta/expo-ft.json"),
        &json!({
            "written_by": format!("expo-ft {}", env!("CARGO_PKG_VERSION")),
            "episode_kinds": kinds,
            "note": "episode kinds; expo.source per frame: 0 policy, 1 human, 2 demonstration",
        }),
    )?;

    let info = Info {
        codebase_version: CODEBASE_VERSION.into(),
        robot_type: robot_type.map(str::to_string),
        total_episodes: episodes.len(),
        total_frames: index as usize,
        total_tasks: tasks.len(),
        chunks_size: CHUNKS_SIZE,
        data_files_size_in_mb: DATA_FILE_MB,
        video_files_size_in_mb: 200,
        fps,
        splits: BTreeMap::from([("train".to_string(), format!("0:{}", episodes.len()))]),
        data_path: DATA_PATH.into(),
        video_path: None,
        features,
        extra: BTreeMap::new(),
    };
    write_json(
        &out.join("meta/info.json"),
        &serde_json::to_value(&info).map_err(|e| format_err(out, e.to_string()))?,
    )?;
    Ok(WriteReport {
        episodes: episodes.len(),
        frames: index as usize,
        data_files,
        bytes: dir_bytes(out),
    })
}

fn write_json(path: &Path, v: &Value) -> Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(io_err(format!("create {}", dir.display())))?;
    }
    let text = serde_json::to_string_pretty(v).map_err(|e| format_err(path, e.to_string()))?;
    std::fs::write(path, text).map_err(io_err(format!("write {}", path.display())))
}

/// `meta/episodes/`: the rows [`crate::read::Dataset::open`] reads back.
fn write_episodes_meta(out: &Path, rows: &[EpisodeInfo]) -> Result<()> {
    let ints = |f: &dyn Fn(&EpisodeInfo) -> i64| -> ArrayRef {
        Arc::new(Int64Array::from(rows.iter().map(f).collect::<Vec<_>>()))
    };
    let mut tasks = ListBuilder::new(StringBuilder::new()).with_field(Arc::new(Field::new(
        "element",
        DataType::Utf8,
        true,
    )));
    for r in rows {
        for t in &r.tasks {
            tasks.values().append_value(t);
        }
        tasks.append(true);
    }
    let columns: Vec<(&str, ArrayRef)> = vec![
        ("episode_index", ints(&|r| r.episode_index)),
        ("tasks", Arc::new(tasks.finish())),
        ("length", ints(&|r| r.length)),
        ("data/chunk_index", ints(&|r| r.data_chunk)),
        ("data/file_index", ints(&|r| r.data_file)),
        ("dataset_from_index", ints(&|r| r.from_index)),
        ("dataset_to_index", ints(&|r| r.to_index)),
        ("meta/episodes/chunk_index", ints(&|_| 0)),
        ("meta/episodes/file_index", ints(&|_| 0)),
    ];
    let schema = Arc::new(Schema::new(
        columns
            .iter()
            .map(|(n, c)| Field::new(*n, c.data_type().clone(), true))
            .collect::<Vec<_>>(),
    ));
    let batch = RecordBatch::try_new(schema, columns.into_iter().map(|c| c.1).collect()).map_err(
        |source| LeRobotError::Arrow {
            path: EPISODES_PATH.into(),
            source,
        },
    )?;
    write_parquet(&out.join(EPISODES_PATH), &batch)
}

/// `meta/tasks.parquet` as pandas writes a frame indexed by task string.
fn write_tasks(out: &Path, tasks: &[String]) -> Result<()> {
    let pandas = json!({
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode",
                            "numpy_type": "str", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": null},
            {"name": null, "field_name": "__index_level_0__", "pandas_type": "object",
             "numpy_type": "str", "metadata": null}
        ],
        "attributes": {},
        "creator": {"library": "expo-ft", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.2.3"
    });
    let mut meta = std::collections::HashMap::new();
    meta.insert("pandas".to_string(), pandas.to_string());
    let schema = Arc::new(Schema::new_with_metadata(
        vec![
            Field::new("task_index", DataType::Int64, true),
            Field::new("__index_level_0__", DataType::LargeUtf8, true),
        ],
        meta,
    ));
    let batch = RecordBatch::try_new(
        schema,
        vec![
            Arc::new(Int64Array::from(
                (0..tasks.len() as i64).collect::<Vec<_>>(),
            )),
            Arc::new(LargeStringArray::from(
                tasks.iter().map(String::as_str).collect::<Vec<_>>(),
            )),
        ],
    )
    .map_err(|source| LeRobotError::Arrow {
        path: "meta/tasks.parquet".into(),
        source,
    })?;
    write_parquet(&out.join("meta/tasks.parquet"), &batch)
}

fn dir_bytes(dir: &Path) -> u64 {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return 0;
    };
    entries
        .flatten()
        .map(|e| {
            let p = e.path();
            if p.is_dir() {
                dir_bytes(&p)
            } else {
                e.metadata().map(|m| m.len()).unwrap_or(0)
            }
        })
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stats_are_exact_on_a_small_column() {
        let s = vector_stats(&[1.0, 10.0, 3.0, 20.0, 2.0, 30.0], 2);
        assert_eq!(s["min"], json!([1.0, 10.0]));
        assert_eq!(s["max"], json!([3.0, 30.0]));
        assert_eq!(s["mean"], json!([2.0, 20.0]));
        assert_eq!(s["q50"], json!([2.0, 20.0]));
        assert_eq!(s["count"], json!([3]));
        let std = s["std"][0].as_f64().unwrap();
        assert!((std - (2.0f64 / 3.0).sqrt()).abs() < 1e-12);
        // q10 of [1, 2, 3]: 1 + 0.2 * (2 - 1).
        assert!((s["q10"][0].as_f64().unwrap() - 1.2).abs() < 1e-12);
    }

    #[test]
    fn image_stats_from_the_histogram_equal_the_sorted_values() {
        let pixels: Vec<u8> = (0..300u32)
            .map(|i| ((i * 37 + i / 7) % 256) as u8)
            .collect();
        let mut hist = [[0u64; 256]; 3];
        for px in pixels.chunks_exact(3) {
            for c in 0..3 {
                hist[c][usize::from(px[c])] += 1;
            }
        }
        let from_hist = image_stats(&hist);
        let floats: Vec<f32> = pixels.iter().map(|&p| f32::from(p) / 255.0).collect();
        let sorted = vector_stats(&floats, 3);
        for k in [
            "min", "max", "mean", "std", "q01", "q10", "q50", "q90", "q99",
        ] {
            for c in 0..3 {
                let a = from_hist[k][c][0][0].as_f64().unwrap();
                let b = sorted[k][c].as_f64().unwrap();
                assert!((a - b).abs() < 1e-6, "{k}[{c}]: {a} vs {b}");
            }
        }
        assert_eq!(from_hist["count"], json!([100]));
    }

    #[test]
    fn hf_metadata_names_images_lists_and_values() {
        let obs = ObservationSpec {
            cameras: vec![expo_core::CameraSpec::new("side", 16, 16).unwrap()],
            proprio_dim: 3,
            proprio_names: vec!["x".into(), "y".into(), "z".into()],
        };
        let act = ActionSpec::symmetric_unit(&["vx", "grip"]);
        let meta: Value = serde_json::from_str(&hf_metadata(&features(&obs, &act))).unwrap();
        let f = &meta["info"]["features"];
        assert_eq!(f["observation.images.side"], json!({"_type": "Image"}));
        assert_eq!(f["action"]["length"], 2);
        assert_eq!(f["action"]["_type"], "List");
        assert_eq!(f["next.done"], json!({"dtype": "bool", "_type": "Value"}));
    }
}
