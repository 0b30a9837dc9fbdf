//! `meta/info.json`: the dataset's version, rate, features and file layout.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::{format_err, io_err, LeRobotError, Result, CODEBASE_VERSION};

/// One feature: its type, shape and per-dimension names.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Feature {
    /// `float32`, `float64`, `int64`, `bool`, `string`, `image` or `video`.
    pub dtype: String,
    /// `[H, W, 3]` for images and videos, `[n]` otherwise (`[1]`: a scalar).
    pub shape: Vec<usize>,
    /// Names of the dimensions (a list, or for some datasets a map of lists).
    #[serde(default)]
    pub names: Option<serde_json::Value>,
    /// Video features: codec, pixel format, ... as LeRobot found them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub info: Option<serde_json::Value>,
}

impl Feature {
    pub fn is_visual(&self) -> bool {
        self.dtype == "image" || self.dtype == "video"
    }

    /// The dimension names when they are a plain list of strings.
    pub fn name_list(&self) -> Option<Vec<String>> {
        self.names.as_ref()?.as_array().map(|a| {
            a.iter()
                .map(|v| v.as_str().unwrap_or_default().to_string())
                .collect()
        })
    }
}

/// `meta/info.json`. Fields LeRobot adds that are not listed here are kept
/// in `extra` and written back unchanged.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Info {
    pub codebase_version: String,
    #[serde(default)]
    pub robot_type: Option<String>,
    pub total_episodes: usize,
    pub total_frames: usize,
    pub total_tasks: usize,
    pub chunks_size: usize,
    #[serde(default = "default_data_mb")]
    pub data_files_size_in_mb: u64,
    #[serde(default = "default_video_mb")]
    pub video_files_size_in_mb: u64,
    /// Frames per second; written as an integer when it is one, as LeRobot
    /// writes it (its video encoder takes no float rate).
    #[serde(serialize_with = "integral_as_int")]
    pub fps: f64,
    pub splits: BTreeMap<String, String>,
    pub data_path: String,
    #[serde(default)]
    pub video_path: Option<String>,
    /// By name (so written in name order; readers look features up by name).
    pub features: BTreeMap<String, Feature>,
    #[serde(flatten)]
    pub extra: BTreeMap<String, serde_json::Value>,
}

fn integral_as_int<S: serde::Serializer>(v: &f64, s: S) -> std::result::Result<S::Ok, S::Error> {
    if v.fract() == 0.0 && v.abs() < 1e15 {
        s.serialize_i64(*v as i64)
    } else {
        s.serialize_f64(*v)
    }
}

fn default_data_mb() -> u64 {
    100
}

fn default_video_mb() -> u64 {
    200
}

/// The features every LeRobot dataset has, besides its own.
pub const INDEX_FEATURES: [&str; 5] = [
    "timestamp",
    "frame_index",
    "episode_index",
    "index",
    "task_index",
];

impl Info {
    /// Reads `<dir>/meta/info.json`, refusing any version but v3.0.
    pub fn read(dir: &Path) -> Result<Self> {
        let path = dir.join("meta/info.json");
        if !path.exists() {
            // LeRobot v1.x/v2.x also keep meta/info.json; without it this is
            // not a LeRobot dataset at all.
            return Err(format_err(
                dir,
                "no meta/info.json: expected a LeRobotDataset v3.0 directory \
                 (meta/, data/, and videos/ for video features)",
            ));
        }
        let text =
            std::fs::read_to_string(&path).map_err(io_err(format!("read {}", path.display())))?;
        let value: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| format_err(&path, format!("not JSON: {e}")))?;
        let version = value
            .get("codebase_version")
            .and_then(|v| v.as_str())
            .unwrap_or("(no codebase_version)")
            .to_string();
        if version != CODEBASE_VERSION {
            let hint = if version.starts_with("v2") {
                " (convert it with LeRobot: `python -m lerobot.datasets.v30.convert_dataset_v21_to_v30 \
                 --repo-id=<repo> --root=<dir>`; a v2.0 dataset first goes to v2.1 with \
                 `lerobot.datasets.v21.convert_dataset_v20_to_v21`)"
                    .to_string()
            } else {
                String::new()
            };
            return Err(LeRobotError::Version {
                path: path.display().to_string(),
                found: version,
                hint,
            });
        }
        serde_json::from_value(value).map_err(|e| format_err(&path, e.to_string()))
    }

    /// The path of data file (`chunk`, `file`) under the dataset root.
    pub fn data_file(&self, chunk: i64, file: i64) -> Result<String> {
        fill_path(&self.data_path, chunk, file, None)
    }
}

/// Fills LeRobot's `{chunk_index:03d}`, `{file_index:03d}` and
/// `{video_key}` placeholders.
pub fn fill_path(template: &str, chunk: i64, file: i64, video_key: Option<&str>) -> Result<String> {
    let mut out = template
        .replace("{chunk_index:03d}", &format!("{chunk:03}"))
        .replace("{file_index:03d}", &format!("{file:03}"));
    if let Some(k) = video_key {
        out = out.replace("{video_key}", k);
    }
    if out.contains('{') {
        return Err(LeRobotError::Unsupported(format!(
            "path template {template:?}: only {{chunk_index:03d}}, {{file_index:03d}} and \
             {{video_key}} are understood"
        )));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn info_json(version: &str) -> String {
        format!(
            r#"{{"codebase_version": "{version}", "robot_type": null, "total_episodes": 1,
            "total_frames": 2, "total_tasks": 1, "chunks_size": 1000, "fps": 10,
            "splits": {{"train": "0:1"}},
            "data_path": "data/chunk-{{chunk_index:03d}}/file-{{file_index:03d}}.parquet",
            "video_path": null, "new_field": 7,
            "features": {{"action": {{"dtype": "float32", "shape": [2], "names": ["a", "b"]}}}}}}"#
        )
    }

    #[test]
    fn a_v3_info_reads_and_keeps_fields_it_does_not_know() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(dir.path().join("meta")).unwrap();
        std::fs::write(dir.path().join("meta/info.json"), info_json("v3.0")).unwrap();
        let info = Info::read(dir.path()).unwrap();
        assert_eq!(info.fps, 10.0);
        assert_eq!(info.features["action"].name_list().unwrap(), vec!["a", "b"]);
        assert_eq!(info.extra["new_field"], 7);
        assert_eq!(
            info.data_file(0, 12).unwrap(),
            "data/chunk-000/file-012.parquet"
        );
        // Written back as LeRobot writes it: an integral rate as an integer.
        let back = serde_json::to_value(&info).unwrap();
        assert!(back["fps"].is_i64(), "{}", back["fps"]);
        let mut odd = info.clone();
        odd.fps = 29.97;
        assert_eq!(serde_json::to_value(&odd).unwrap()["fps"], 29.97);
    }

    #[test]
    fn other_versions_are_refused_by_name_and_v2_says_how_to_convert() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(dir.path().join("meta")).unwrap();
        for (v, hint) in [
            ("v2.1", true),
            ("v2.0", true),
            ("v1.6", false),
            ("v3.1", false),
        ] {
            std::fs::write(dir.path().join("meta/info.json"), info_json(v)).unwrap();
            let err = Info::read(dir.path()).unwrap_err().to_string();
            assert!(err.contains(v) && err.contains("v3.0 only"), "{err}");
            assert_eq!(err.contains("convert_dataset_v21_to_v30"), hint, "{err}");
        }
        let empty = tempfile::tempdir().unwrap();
        let err = Info::read(empty.path()).unwrap_err().to_string();
        assert!(err.contains("no meta/info.json"), "{err}");
    }

    #[test]
    fn unknown_placeholders_in_a_path_are_refused() {
        assert!(fill_path("videos/{video_key}/x.mp4", 0, 0, Some("cam")).is_ok());
        assert!(fill_path("data/{episode_chunk:03d}.parquet", 0, 0, None).is_err());
    }
}
