//! Episodes written as a LeRobotDataset and read back: state and action
//! bit for bit, images exactly (PNG is lossless), sources and kinds kept.
//! With `EXPO_FT_LEROBOT_PYTHON` naming a Python with LeRobot installed
//! (tests/data/README.md), LeRobot's own `LeRobotDataset` loads the export
//! too and every value is compared there.

use std::collections::BTreeMap;
use std::path::Path;

use expo_core::{
    Action, ActionSpec, CameraSpec, Episode, EpisodeKind, EpisodeMeta, Image, Observation,
    ObservationSpec, Source, StepRecord,
};
use expo_lerobot::{read, write, Mapping};

fn specs() -> (ObservationSpec, ActionSpec) {
    (
        ObservationSpec {
            cameras: vec![
                CameraSpec::new("side", 16, 16).unwrap(),
                CameraSpec::new("wrist", 16, 24).unwrap(),
            ],
            proprio_dim: 5,
            proprio_names: ["tcp_x", "tcp_y", "tcp_z", "yaw", "opening"]
                .map(String::from)
                .to_vec(),
        },
        ActionSpec::symmetric_unit(&["vx", "vy", "vz", "yaw_rate", "grip"]),
    )
}

/// Values that exercise every bit pattern class of a float: negative
/// zero, subnormals, tiny and large magnitudes.
fn episode(id: u64, kind: EpisodeKind, len: usize, obs: &ObservationSpec) -> Episode {
    let specials = [-0.0f32, 1e-40, -3.4e-38, 0.1, 123_456.79, -1.0];
    let image = |h: u32, w: u32, k: usize| Image {
        height: h,
        width: w,
        data: (0..(h * w * 3) as usize)
            .map(|i| ((i * 31 + k * 7) % 256) as u8)
            .collect(),
    };
    let steps = (0..len)
        .map(|t| {
            let mut cameras = BTreeMap::new();
            for (c, cam) in obs.cameras.iter().enumerate() {
                cameras.insert(cam.name.clone(), image(cam.height, cam.width, t + 3 * c));
            }
            let proprio = (0..5).map(|i| specials[(t + i) % 6] + id as f32).collect();
            let action = (0..5)
                .map(|i| (specials[(t * 2 + i) % 6] / 200_000.0).clamp(-1.0, 1.0))
                .collect();
            let last = t + 1 == len;
            StepRecord {
                observation: Observation { cameras, proprio },
                action: Action::new(action),
                source: [Source::Policy, Source::Human, Source::Demonstration]
                    [(t + id as usize) % 3],
                reward: if last && id == 0 { 1.0 } else { 0.0 },
                terminated: last && id == 0,
                truncated: last && id != 0,
                success: last && id == 0,
            }
        })
        .collect::<Vec<_>>();
    let final_observation = steps.last().unwrap().observation.clone();
    Episode {
        meta: EpisodeMeta {
            id,
            task: "cube-pick".into(),
            kind,
            seed: 100 + id,
            actor: None,
        },
        steps,
        final_observation,
    }
}

fn episodes(obs: &ObservationSpec) -> Vec<Episode> {
    vec![
        episode(0, EpisodeKind::Demonstration, 7, obs),
        episode(1, EpisodeKind::Online, 5, obs),
        episode(2, EpisodeKind::Online, 1, obs),
    ]
}

#[test]
fn state_action_and_images_round_trip_exactly() {
    let (obs, act) = specs();
    let eps = episodes(&obs);
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ds");
    let report = write(&eps, &obs, &act, 10.0, Some("sim"), &out, &|e| {
        format!("task {}", e.meta.id % 2)
    })
    .unwrap();
    assert_eq!(
        (report.episodes, report.frames, report.data_files),
        (3, 13, 1)
    );
    let back = read(&out, &Mapping::default(), None, "cube-pick").unwrap();
    assert_eq!(back.observation_spec, obs);
    assert_eq!(back.action_spec.names, act.names);
    assert_eq!(back.episode_tasks, vec!["task 0", "task 1", "task 0"]);
    assert_eq!(back.episodes.len(), eps.len());
    for (a, b) in eps.iter().zip(&back.episodes) {
        assert_eq!(a.meta.kind, b.meta.kind);
        assert_eq!(a.steps.len(), b.steps.len());
        for (x, y) in a.steps.iter().zip(&b.steps) {
            let bits = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&x.observation.proprio), bits(&y.observation.proprio));
            assert_eq!(bits(x.action.as_slice()), bits(y.action.as_slice()));
            assert_eq!(x.observation.cameras, y.observation.cameras);
            assert_eq!(x.source, y.source);
            assert_eq!(x.reward.to_bits(), y.reward.to_bits());
            assert_eq!(
                (x.success, x.terminated, x.truncated),
                (y.success, y.terminated, y.truncated)
            );
        }
    }
    // A second export into the same directory is refused, nothing touched.
    let before = std::fs::read(out.join("meta/info.json")).unwrap();
    let err = write(&eps, &obs, &act, 10.0, None, &out, &|_| String::new()).unwrap_err();
    assert!(err.to_string().contains("not empty"), "{err}");
    assert_eq!(std::fs::read(out.join("meta/info.json")).unwrap(), before);
}

#[test]
fn a_step_that_does_not_match_the_specs_is_refused() {
    let (obs, act) = specs();
    let mut eps = episodes(&obs);
    eps[1].steps[2].action = Action::new(vec![0.0; 4]);
    let dir = tempfile::tempdir().unwrap();
    let err = write(
        &eps,
        &obs,
        &act,
        10.0,
        None,
        &dir.path().join("ds"),
        &|_| String::new(),
    )
    .unwrap_err();
    assert!(err.to_string().contains("episode 1 step 2"), "{err}");
}

#[test]
fn lerobot_reads_our_export() {
    let Ok(python) = std::env::var("EXPO_FT_LEROBOT_PYTHON") else {
        eprintln!(
            "SKIPPED: set EXPO_FT_LEROBOT_PYTHON to a Python with lerobot installed \
             (crates/lerobot/tests/data/README.md)"
        );
        return;
    };
    let (obs, act) = specs();
    let eps = episodes(&obs);
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ds");
    write(&eps, &obs, &act, 10.0, Some("sim"), &out, &|e| {
        format!("task {}", e.meta.id % 2)
    })
    .unwrap();
    let expect = serde_json::json!({
        "episodes": eps.iter().map(|e| serde_json::json!({
            "task": format!("task {}", e.meta.id % 2),
            "frames": e.steps.iter().map(|s| serde_json::json!({
                "state": s.observation.proprio,
                "action": s.action.as_slice(),
                "images": s.observation.cameras.iter()
                    .map(|(k, v)| (k.clone(), serde_json::json!(v.data)))
                    .collect::<serde_json::Map<_, _>>(),
            })).collect::<Vec<_>>(),
        })).collect::<Vec<_>>(),
    });
    let expect_path = dir.path().join("expect.json");
    std::fs::write(&expect_path, expect.to_string()).unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scripts/lerobot_golden.py");
    let run = std::process::Command::new(python)
        .arg(script)
        .arg("check")
        .arg(&out)
        .arg(&expect_path)
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "LeRobot refused the export:\n{}\n{}",
        String::from_utf8_lossy(&run.stdout),
        String::from_utf8_lossy(&run.stderr)
    );
    let report: serde_json::Value = serde_json::from_slice(
        run.stdout
            .rsplit(|&b| b == b'\n')
            .find(|l| !l.is_empty())
            .unwrap(),
    )
    .unwrap();
    assert_eq!(report["frames"], 13);
    assert_eq!(report["episodes"], 3);
}
