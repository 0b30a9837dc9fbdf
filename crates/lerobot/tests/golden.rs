//! A dataset written by LeRobot 0.4.4 itself (tests/data/README.md) reads
//! back with every value it was given.

mod common;

use std::path::{Path, PathBuf};

use common::copy_dir;
use expo_core::{ActionSpec, CameraSpec, ObservationSpec};
use expo_lerobot::{read, LeRobotError, Mapping};
use serde_json::Value;

fn golden() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/golden-images")
}

fn written() -> Value {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/golden-images.json");
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn floats(v: &Value) -> Vec<f32> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect()
}

fn bytes(v: &Value) -> Vec<u8> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap() as u8)
        .collect()
}

#[test]
fn every_value_lerobot_wrote_reads_back_exactly() {
    let imported = read(&golden(), &Mapping::default(), None, "golden").unwrap();
    let want = written();
    let episodes = want["episodes"].as_array().unwrap();
    assert_eq!(imported.episodes.len(), 2);
    assert_eq!(
        imported.episode_tasks,
        vec!["pick the cube", "lift the cube"]
    );
    let spec = &imported.observation_spec;
    let cams: Vec<(&str, u32, u32)> = spec
        .cameras
        .iter()
        .map(|c| (c.name.as_str(), c.height, c.width))
        .collect();
    assert_eq!(cams, vec![("side", 16, 16), ("wrist", 16, 16)]);
    assert_eq!(spec.proprio_names, vec!["x", "y", "z"]);
    assert_eq!(imported.action_spec.names, vec!["vx", "grip"]);
    for (ep, want_ep) in imported.episodes.iter().zip(episodes) {
        let frames = want_ep.as_array().unwrap();
        assert_eq!(ep.steps.len(), frames.len());
        assert_eq!(ep.meta.task, "golden");
        for (t, (step, f)) in ep.steps.iter().zip(frames).enumerate() {
            assert_eq!(step.observation.proprio, floats(&f["state"]), "t {t}");
            assert_eq!(
                step.action.as_slice(),
                floats(&f["action"]).as_slice(),
                "t {t}"
            );
            assert_eq!(
                step.observation.cameras["side"].data,
                bytes(&f["side"]),
                "t {t}"
            );
            assert_eq!(
                step.observation.cameras["wrist"].data,
                bytes(&f["wrist"]),
                "t {t}"
            );
            assert_eq!(step.reward, f["reward"].as_f64().unwrap() as f32);
        }
        // The action bounds hold every action.
        for s in &ep.steps {
            imported.action_spec.check_bounds(&s.action).unwrap();
        }
    }
    // The first episode ends with reward 1: a success; the second does not.
    let last = |e: usize| imported.episodes[e].steps.last().unwrap().clone();
    assert!(last(0).success && last(0).terminated && !last(0).truncated);
    assert!(!last(1).success && last(1).truncated && !last(1).terminated);
    assert!(imported.episodes[0].steps[..4].iter().all(|s| !s.success));
    assert!(
        imported.unused_features.is_empty(),
        "{:?}",
        imported.unused_features
    );
}

#[test]
fn a_target_task_resizes_the_cameras_and_refuses_what_does_not_fit() {
    let obs = ObservationSpec {
        cameras: vec![
            CameraSpec::new("side", 32, 32).unwrap(),
            CameraSpec::new("wrist", 16, 24).unwrap(),
        ],
        proprio_dim: 3,
        proprio_names: vec!["a".into(), "b".into(), "c".into()],
    };
    let act = ActionSpec::symmetric_unit(&["u", "v"]);
    let imported = read(&golden(), &Mapping::default(), Some((&obs, &act)), "t").unwrap();
    let first = &imported.episodes[0].steps[0].observation;
    assert_eq!(
        (first.cameras["side"].height, first.cameras["side"].width),
        (32, 32)
    );
    assert_eq!(first.cameras["wrist"].width, 24);
    assert_eq!(imported.observation_spec, obs);
    // The wrong proprio width, the wrong camera names, the wrong action width.
    let narrow = ObservationSpec {
        proprio_dim: 2,
        proprio_names: vec!["a".into(), "b".into()],
        ..obs.clone()
    };
    let err = read(&golden(), &Mapping::default(), Some((&narrow, &act)), "t").unwrap_err();
    assert!(err.to_string().contains("3 values"), "{err}");
    let renamed = ObservationSpec {
        cameras: vec![CameraSpec::new("front", 16, 16).unwrap()],
        ..obs.clone()
    };
    let err = read(&golden(), &Mapping::default(), Some((&renamed, &act)), "t").unwrap_err();
    assert!(err.to_string().contains("front"), "{err}");
    let mut mapping = Mapping::default();
    mapping
        .cameras
        .insert("observation.images.side".into(), "front".into());
    let one_camera = read(&golden(), &mapping, Some((&renamed, &act)), "t").unwrap();
    assert!(one_camera
        .unused_features
        .contains(&"observation.images.wrist".to_string()));
    let wide = ActionSpec::symmetric_unit(&["u", "v", "w"]);
    let err = read(&golden(), &Mapping::default(), Some((&obs, &wide)), "t").unwrap_err();
    assert!(err.to_string().contains("action"), "{err}");
}

#[test]
fn a_mapping_to_missing_or_wrong_features_names_what_the_dataset_has() {
    let m = Mapping {
        state: "observation.joints".into(),
        ..Mapping::default()
    };
    let err = read(&golden(), &m, None, "t").unwrap_err().to_string();
    assert!(
        err.contains("observation.joints") && err.contains("observation.state"),
        "{err}"
    );
    let mut m = Mapping::default();
    m.cameras.insert("action".into(), "cam".into());
    let err = read(&golden(), &m, None, "t").unwrap_err().to_string();
    assert!(err.contains("not an image"), "{err}");
    assert!(
        Mapping::from_toml_str("stat = \"x\"").is_err(),
        "unknown field accepted"
    );
    let m = Mapping::from_toml_str(
        "state = \"observation.state\"\n[cameras]\n\"observation.images.side\" = \"side\"",
    )
    .unwrap();
    assert_eq!(m.cameras.len(), 1);
}

/// A copy of the golden dataset with `edit` applied to its info.json.
fn edited(edit: impl Fn(&mut Value)) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    copy_dir(&golden(), dir.path());
    let path = dir.path().join("meta/info.json");
    let mut info: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    edit(&mut info);
    std::fs::write(&path, info.to_string()).unwrap();
    dir
}

#[test]
fn a_video_feature_without_its_files_and_other_versions_are_refused_with_what_to_do() {
    // Said to be a video, but meta/episodes has no videos/<feature>/ columns.
    let video = edited(|i| i["features"]["observation.images.side"]["dtype"] = "video".into());
    let err = read(video.path(), &Mapping::default(), None, "t").unwrap_err();
    assert!(matches!(err, LeRobotError::Format { .. }), "{err}");
    assert!(
        err.to_string()
            .contains("videos/observation.images.side/chunk_index"),
        "{err}"
    );
    let v21 = edited(|i| i["codebase_version"] = "v2.1".into());
    let err = read(v21.path(), &Mapping::default(), None, "t")
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("v2.1") && err.contains("convert_dataset_v21_to_v30"),
        "{err}"
    );
}

#[test]
fn a_data_file_that_disagrees_with_the_episode_index_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    copy_dir(&golden(), dir.path());
    // Truncate the data file: not parquet any more.
    let data = dir.path().join("data/chunk-000/file-000.parquet");
    let bytes = std::fs::read(&data).unwrap();
    std::fs::write(&data, &bytes[..bytes.len() / 2]).unwrap();
    let err = read(dir.path(), &Mapping::default(), None, "t").unwrap_err();
    assert!(err.to_string().contains("file-000.parquet"), "{err}");
}
