//! The learner's behaviour pinned: a seeded short per-step run gives the
//! same metrics, evaluations and byte-identical episode files as when the
//! digests in `tests/data/golden-tiny-run.json` were recorded. Refactors of
//! the learner must keep this test passing unchanged.
//!
//! Float results depend on the CPU's kernels (libtorch picks them by
//! instruction set), so the recorded digests are compared on the CPU that
//! recorded them; on any CPU, two runs in this process must agree exactly.
//! Re-record (after a deliberate change of behaviour, said in the commit)
//! with `EXPO_FT_WRITE_GOLDEN=1 cargo test -p expo-learner --test golden`.

use std::path::Path;

use expo_learner::metrics::read_lines;
use expo_learner::{Limits, Schedule, TrainConfig, Trainer};

fn config() -> TrainConfig {
    let mut cfg = TrainConfig {
        seed: 11,
        ..TrainConfig::tiny()
    };
    cfg.online.steps = 160;
    cfg.online.schedule = Schedule::PerStep { every: 10 };
    cfg.online.updates_after_episodes = 1;
    cfg.eval.trials = 2;
    cfg.eval.every = 60;
    cfg.agent.base_steps = 2;
    cfg
}

/// CRC-32 of a run's metrics and evaluations (wall times left out) and of
/// its episode files in id order.
fn digests(dir: &Path) -> serde_json::Value {
    let lines = |f: &str| -> u32 {
        let text: String = read_lines(&dir.join(f))
            .unwrap()
            .into_iter()
            .map(|mut v| {
                v.as_object_mut().unwrap().remove("wall_s");
                format!("{v}\n")
            })
            .collect();
        crc32fast::hash(text.as_bytes())
    };
    let mut files: Vec<_> = std::fs::read_dir(dir.join("replay/episodes"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    files.sort();
    let mut h = crc32fast::Hasher::new();
    for f in &files {
        h.update(&std::fs::read(f).unwrap());
    }
    serde_json::json!({
        "metrics": lines("metrics.jsonl"),
        "evals": lines("evals.jsonl"),
        "episode_files": files.len(),
        "episodes": h.finalize(),
    })
}

fn cpu() -> String {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let model = info
        .lines()
        .find(|l| l.starts_with("model name"))
        .unwrap_or("")
        .to_string();
    let flags = info
        .lines()
        .find(|l| l.starts_with("flags"))
        .unwrap_or("")
        .to_string();
    format!(
        "{model}; flags crc {:08x}",
        crc32fast::hash(flags.as_bytes())
    )
}

fn run() -> serde_json::Value {
    let dir = tempfile::tempdir().unwrap();
    let mut t = Trainer::open(config(), dir.path(), false, false).unwrap();
    t.run(Limits::default()).unwrap();
    drop(t);
    digests(dir.path())
}

#[test]
fn a_seeded_per_step_run_repeats_the_recorded_metrics_evaluations_and_episode_bytes() {
    tch::set_num_threads(1);
    let first = run();
    assert_eq!(run(), first, "two runs of one seed differ");
    assert!(first["episode_files"].as_u64().unwrap() >= 8, "{first}");
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/golden-tiny-run.json");
    let here = serde_json::json!({ "cpu": cpu(), "threads": 1, "digests": first });
    if std::env::var_os("EXPO_FT_WRITE_GOLDEN").is_some() {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(&path, serde_json::to_string_pretty(&here).unwrap()).unwrap();
        return;
    }
    let golden: serde_json::Value = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    if golden["cpu"] == here["cpu"] {
        assert_eq!(
            here["digests"], golden["digests"],
            "the learner's behaviour changed: metrics, evaluations or episode bytes differ \
             from the recorded run"
        );
    } else {
        eprintln!(
            "recorded on {}, this is {}: compared two runs here only",
            golden["cpu"], here["cpu"]
        );
    }
}
