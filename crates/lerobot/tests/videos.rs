//! Datasets whose cameras are `video` features, written by LeRobot 0.4.4
//! itself (AV1 through libsvtav1, its default, and H.264), read back
//! through FFmpeg's libraries: the frames LeRobot's own loader decodes, the
//! right frame for every row, state and action exactly
//! (tests/data/README.md says how the data was made).

mod common;

use std::path::{Path, PathBuf};

use common::copy_dir;
use expo_core::{ActionSpec, CameraSpec, Image, ObservationSpec};
use expo_lerobot::image::{decode_png, resize};
use expo_lerobot::{read, LeRobotError, Mapping};
use serde_json::Value;

fn data() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data")
}

fn png(path: &Path) -> Image {
    decode_png(&std::fs::read(path).unwrap()).unwrap()
}

fn expected(set: &str, episode: usize, t: usize, cam: &str) -> Image {
    png(&data().join(format!(
        "golden-videos-expect/{set}/ep{episode}-t{t}-{cam}.png"
    )))
}

fn values() -> Value {
    let text = std::fs::read_to_string(data().join("golden-videos-expect/values.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

fn floats(v: &Value) -> Vec<f32> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect()
}

/// Largest and mean absolute difference of two images of one size.
fn diff(a: &Image, b: &Image) -> (u8, f64) {
    assert_eq!((a.height, a.width), (b.height, b.width));
    let d: Vec<u8> = a
        .data
        .iter()
        .zip(&b.data)
        .map(|(x, y)| x.abs_diff(*y))
        .collect();
    let max = d.iter().copied().max().unwrap_or(0);
    let mean = d.iter().map(|&x| f64::from(x)).sum::<f64>() / d.len() as f64;
    (max, mean)
}

const CODECS: [&str; 2] = ["av1", "h264"];

#[test]
fn every_frame_decodes_as_lerobot_decodes_it_and_state_and_action_read_exactly() {
    let want = values();
    for codec in CODECS {
        let root = data().join(format!("golden-videos-{codec}"));
        let imported = read(&root, &Mapping::default(), None, "golden").unwrap();
        let cams: Vec<(&str, u32, u32)> = imported
            .observation_spec
            .cameras
            .iter()
            .map(|c| (c.name.as_str(), c.height, c.width))
            .collect();
        assert_eq!(cams, vec![("side", 64, 64), ("wrist", 64, 64)], "{codec}");
        let episodes = want["episodes"].as_array().unwrap();
        assert_eq!(imported.episodes.len(), episodes.len(), "{codec}");
        assert_eq!(
            imported.episode_tasks,
            vec!["pick the cube", "lift the cube"]
        );
        for (e, (ep, frames)) in imported.episodes.iter().zip(episodes).enumerate() {
            let frames = frames.as_array().unwrap();
            assert_eq!(ep.steps.len(), frames.len(), "{codec} episode {e}");
            for (t, (step, f)) in ep.steps.iter().zip(frames).enumerate() {
                assert_eq!(step.observation.proprio, floats(&f["state"]));
                assert_eq!(step.action.as_slice(), floats(&f["action"]).as_slice());
                for cam in ["side", "wrist"] {
                    let got = &step.observation.cameras[cam];
                    // LeRobot's loader (PyAV: FFmpeg's decoder, swscale's
                    // bilinear YUV -> RGB) and ours agree to the bit.
                    let (max, mean) = diff(got, &expected(codec, e, t, cam));
                    assert!(
                        max == 0,
                        "{codec} episode {e} frame {t} {cam}: against LeRobot's decode, \
                         max {max}, mean {mean:.2}"
                    );
                    // Against what was given to the writer: lossy, but it is
                    // this frame and no neighbour.
                    let (_, own) = diff(got, &expected("given", e, t, cam));
                    assert!(own <= 6.0, "{codec} {e} {t} {cam}: mean error {own:.2}");
                    for (e2, other) in episodes.iter().enumerate() {
                        for t2 in 0..other.as_array().unwrap().len() {
                            if (e2, t2) != (e, t) {
                                let (_, d) = diff(got, &expected("given", e2, t2, cam));
                                assert!(d > own, "{codec} {e} {t} {cam} is closer to {e2} {t2}");
                            }
                        }
                    }
                }
            }
        }
        let last = imported.episodes[0].steps.last().unwrap();
        assert!(
            last.success && last.terminated,
            "{codec}: reward 1 at the end"
        );
    }
}

#[test]
fn a_target_task_gets_the_video_frames_at_its_camera_size() {
    let root = data().join("golden-videos-h264");
    let full = read(&root, &Mapping::default(), None, "t").unwrap();
    let spec = ObservationSpec {
        cameras: vec![
            CameraSpec::new("side", 24, 32).unwrap(),
            CameraSpec::new("wrist", 24, 32).unwrap(),
        ],
        proprio_dim: 3,
        proprio_names: vec!["a".into(), "b".into(), "c".into()],
    };
    let act = ActionSpec::new(vec!["a".into(), "b".into()], vec![-1.0; 2], vec![1.0; 2]).unwrap();
    let small = read(&root, &Mapping::default(), Some((&spec, &act)), "t").unwrap();
    for (a, b) in full.episodes.iter().zip(&small.episodes) {
        for (sa, sb) in a.steps.iter().zip(&b.steps) {
            for cam in ["side", "wrist"] {
                let img = &sb.observation.cameras[cam];
                assert_eq!((img.height, img.width), (24, 32));
                assert_eq!(img, &resize(&sa.observation.cameras[cam], 24, 32));
            }
        }
    }
}

fn copy(codec: &str) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    copy_dir(&data().join(format!("golden-videos-{codec}")), dir.path());
    dir
}

const SIDE: &str = "videos/observation.images.side/chunk-000/file-000.mp4";

#[test]
fn a_missing_or_damaged_video_file_is_an_error_that_names_it() {
    let dir = copy("av1");
    std::fs::remove_file(dir.path().join(SIDE)).unwrap();
    let err = read(dir.path(), &Mapping::default(), None, "t").unwrap_err();
    assert!(matches!(err, LeRobotError::Format { .. }), "{err}");
    assert!(err.to_string().contains("file-000.mp4"), "{err}");

    for codec in CODECS {
        let dir = copy(codec);
        let path = dir.path().join(SIDE);
        let bytes = std::fs::read(&path).unwrap();
        // Cut in half: the container's index points past the end.
        std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
        let err = read(dir.path(), &Mapping::default(), None, "t");
        match err {
            Err(e) => assert!(e.to_string().contains("file-000.mp4"), "{codec}: {e}"),
            Ok(_) => panic!("{codec}: half a video file read as a whole one"),
        }
        // Garbage where the file was.
        std::fs::write(&path, vec![0x5a; bytes.len()]).unwrap();
        let err = read(dir.path(), &Mapping::default(), None, "t").unwrap_err();
        assert!(err.to_string().contains("file-000.mp4"), "{codec}: {err}");
    }
}

#[test]
fn a_frame_timestamp_past_the_video_is_an_error_not_a_neighbouring_frame() {
    // The second episode said to start 10 s into a 1.1 s file.
    let dir = copy("h264");
    let meta = dir.path().join("meta/episodes/chunk-000/file-000.parquet");
    edit_from_timestamp(
        &meta,
        "videos/observation.images.side/from_timestamp",
        1,
        10.0,
    );
    let err = read(dir.path(), &Mapping::default(), None, "t").unwrap_err();
    let msg = err.to_string();
    assert!(
        msg.contains("file-000.mp4") && msg.contains("episode 1"),
        "{msg}"
    );
    assert!(msg.contains("no frame within"), "{msg}");
}

/// Rewrites one float64 cell of a parquet file, keeping its schema.
fn edit_from_timestamp(path: &Path, column: &str, row: usize, value: f64) {
    use std::sync::Arc;

    use arrow_array::{Array, Float64Array, RecordBatch};
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
    use parquet::arrow::ArrowWriter;

    let file = std::fs::File::open(path).unwrap();
    let batches: Vec<RecordBatch> = ParquetRecordBatchReaderBuilder::try_new(file)
        .unwrap()
        .build()
        .unwrap()
        .map(|b| b.unwrap())
        .collect();
    let schema = batches[0].schema();
    let out = std::fs::File::create(path).unwrap();
    let mut w = ArrowWriter::try_new(out, schema.clone(), None).unwrap();
    for b in batches {
        let i = schema.index_of(column).unwrap();
        let col = b.column(i).as_any().downcast_ref::<Float64Array>().unwrap();
        let edited: Float64Array = (0..col.len())
            .map(|k| Some(if k == row { value } else { col.value(k) }))
            .collect();
        let mut cols = b.columns().to_vec();
        cols[i] = Arc::new(edited);
        w.write(&RecordBatch::try_new(schema.clone(), cols).unwrap())
            .unwrap();
    }
    w.close().unwrap();
}
