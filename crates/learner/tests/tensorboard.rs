//! A run's TensorBoard events, read back by TensorBoard's own reader (the
//! `tensorboard` package that scripts/setup.sh installs into
//! .deps/tensorboard); skipped, saying why, when it is not installed.

use std::path::{Path, PathBuf};
use std::process::Command;

use expo_learner::metrics::read_lines;
use expo_learner::tensorboard::events_file;
use expo_learner::{Limits, TrainConfig, Trainer};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// `(step, tag, value)` as TensorBoard's scalars dashboard reads it.
type Scalar = (i64, String, f64);

/// TensorBoard's reading of `events`: (file_version, scalars), or the exit
/// code and stderr of the reader when it refuses the file.
fn tensorboard_reads(events: &Path) -> Result<(String, Vec<Scalar>), (i32, String)> {
    let root = root();
    let path = std::env::join_paths([root.join(".deps/tensorboard"), root.join(".deps/gym")])
        .expect("paths without ':'");
    let out = Command::new(std::env::var("PYTHON").unwrap_or_else(|_| "python3".into()))
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/tb_read.py"))
        .arg(events)
        .env("PYTHONPATH", path)
        .output()
        .expect("python3 runs");
    if !out.status.success() {
        return Err((
            out.status.code().unwrap_or(-1),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        ));
    }
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("the reader's JSON");
    let scalars = v["scalars"]
        .as_array()
        .expect("scalars")
        .iter()
        .map(|s| {
            (
                s[0].as_i64().expect("step"),
                s[1].as_str().expect("tag").to_string(),
                s[2].as_f64().expect("value"),
            )
        })
        .collect();
    Ok((
        v["file_version"].as_str().unwrap_or("").to_string(),
        scalars,
    ))
}

#[test]
fn tensorboard_reads_every_metric_of_a_run_and_refuses_a_damaged_file() {
    let deps = root().join(".deps/tensorboard");
    if !deps.join("tensorboard").is_dir() {
        eprintln!(
            "SKIPPED: tensorboard is not installed in {} (scripts/setup.sh installs it)",
            deps.display()
        );
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let mut t = Trainer::open(TrainConfig::tiny(), dir.path(), false, false).unwrap();
    t.run(Limits { episodes: Some(2) }).unwrap();
    drop(t);
    let events = events_file(dir.path()).unwrap().expect("an events file");
    let (version, scalars) = tensorboard_reads(&events).unwrap();
    assert_eq!(version, "brain.Event:2");
    let at = |step: i64, tag: &str| -> Vec<f64> {
        scalars
            .iter()
            .filter(|(s, t, _)| *s == step && t == tag)
            .map(|(_, _, v)| *v)
            .collect()
    };
    let metrics = read_lines(&dir.path().join("metrics.jsonl")).unwrap();
    assert_eq!(metrics.len(), 2);
    for row in &metrics {
        let step = row["online_steps"].as_i64().unwrap();
        for key in ["intervention_rate", "length", "wall_s", "q_acting"] {
            let want = row[key]
                .as_f64()
                .unwrap_or_else(|| panic!("{key} in {row}"));
            assert_eq!(
                at(step, &format!("train/{key}")),
                vec![want as f32 as f64],
                "{key}"
            );
        }
        let success = f64::from(u8::from(row["success"].as_bool().unwrap()));
        assert_eq!(at(step, "train/success"), vec![success]);
    }
    let evals = read_lines(&dir.path().join("evals.jsonl")).unwrap();
    assert!(!evals.is_empty(), "the tiny run evaluates after SFT");
    for row in &evals {
        let step = row["online_steps"].as_i64().unwrap();
        let (s, n) = (
            row["successes"].as_f64().unwrap(),
            row["trials"].as_f64().unwrap(),
        );
        assert_eq!(at(step, "eval/successes"), vec![s]);
        assert_eq!(at(step, "eval/success_rate"), vec![(s / n) as f32 as f64]);
    }
    // Every numeric leaf of a metrics row is there, nested ones under `/`.
    let tags_at_first: Vec<&str> = scalars
        .iter()
        .filter(|(s, t, _)| {
            *s == metrics[0]["online_steps"].as_i64().unwrap() && t.starts_with("train/")
        })
        .map(|(_, t, _)| t.as_str())
        .collect();
    let numeric = metrics[0]
        .as_object()
        .unwrap()
        .iter()
        .filter(|(k, v)| (v.is_number() || v.is_boolean()) && *k != "online_steps")
        .count();
    assert!(tags_at_first.len() >= numeric, "{tags_at_first:?}");

    // One flipped bit in a value: TensorBoard's own reader refuses the file.
    let mut bytes = std::fs::read(&events).unwrap();
    let n = bytes.len();
    bytes[n - 6] ^= 0x10;
    let damaged = dir.path().join("damaged.tfevents");
    std::fs::write(&damaged, &bytes).unwrap();
    let (code, stderr) = tensorboard_reads(&damaged).unwrap_err();
    assert_eq!(code, 3, "{stderr}");
    assert!(stderr.contains("data loss"), "{stderr}");
}
