//! The real-robot envs of `python/expo_robots` through the bridge, against
//! the stand-ins of `python/tests/standins` (franky, OpenCV, LeRobot: no
//! hardware here; their README says what each simulates). They check the
//! plumbing (spaces, cameras, state), the action mapping and the
//! robot-side safety box and speed limit. They need python3 and gymnasium
//! in .deps/gym (scripts/setup.sh); without them each test says so and
//! passes.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Instant;

use expo_core::{Action, Env};
use expo_gym::{GymConfig, GymEnv};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// A bridge config for `expo_robots` env `env_id` with the stand-ins first
/// on the path, or `None` (after saying why) without Python and gymnasium.
fn robot(env_id: &str, extra: &str) -> Option<GymConfig> {
    let deps = root().join(".deps/gym");
    let mut cfg = GymConfig::from_toml_str(&format!(
        r#"
        env_id = "{env_id}"
        imports = ["expo_robots"]
        state_keys = ["agent_pos"]
        forward_stderr = false
        {extra}
        "#
    ))
    .expect("the test config parses");
    cfg.pythonpath = vec![
        root().join("python/tests/standins"),
        deps.clone(),
        root().join("python"),
    ];
    let python = cfg.python_executable();
    let runs = Command::new(&python)
        .arg("--version")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !runs || !deps.join("gymnasium").is_dir() {
        eprintln!("SKIPPED: `{python}` or gymnasium in .deps/gym missing; run scripts/setup.sh");
        return None;
    }
    Some(cfg)
}

/// The Franka env on the stand-ins at 50 Hz, with `limits` (kwargs TOML:
/// `max_speed`, `workspace_low`, `workspace_high`).
fn franka(limits: &str) -> Option<GymConfig> {
    robot(
        "expo_robots/Franka-v0",
        &format!(
            r#"
            cameras = {{ "pixels/front" = "front", "pixels/wrist" = "wrist" }}
            [kwargs]
            host = "stand-in"
            image_size = 32
            control_hz = 50
            reset_wait_s = 0.0
            cameras = {{ front = {{ kind = "opencv", device = 0 }}, wrist = {{ device = 1 }} }}
            {limits}
            "#
        ),
    )
}

#[test]
fn the_franka_env_moves_at_the_control_rate_within_its_box_and_speed() {
    let Some(cfg) = franka("max_speed = 0.1\nworkspace_high = [0.55, 0.25, 0.4]") else {
        return;
    };
    let mut env = GymEnv::spawn(&cfg).unwrap();
    let spec = env.observation_spec().clone();
    let names: Vec<_> = spec.cameras.iter().map(|c| c.name.as_str()).collect();
    assert_eq!(names, ["front", "wrist"]);
    assert!(spec.cameras.iter().all(|c| (c.height, c.width) == (32, 32)));
    assert_eq!(spec.proprio_dim, 6);
    assert_eq!(env.action_spec().dim(), 5);
    assert_eq!(env.control_hz(), 50.0);
    let obs = env.reset(0).unwrap();
    // OpenCV's BGR frames arrive as RGB: the stand-in's red is 200, its
    // blue the device index times 10.
    let wrist = obs.camera("wrist").unwrap();
    assert_eq!(&wrist.data[..3], &[200, 0, 10]);
    assert_eq!(&obs.proprio[..3], &[0.5, 0.0, 0.2]);
    // Full speed +x for 40 ticks at 50 Hz: 2 mm a tick (0.1 m/s), then
    // held at the box's wall; the ticks keep the rate.
    let start = Instant::now();
    let mut last = obs;
    for _ in 0..40 {
        last = env
            .step(&Action::new(vec![1.0, 0.0, 0.0, 0.0, 0.0]))
            .unwrap()
            .observation;
    }
    assert!(start.elapsed().as_secs_f64() >= 39.0 / 50.0);
    assert!((last.proprio[0] - 0.55).abs() < 1e-4, "{:?}", last.proprio);
    let clamps = env.last_info()["safety_clamps"].as_u64().unwrap();
    assert!((10..=20).contains(&clamps), "{clamps} clamped ticks");
    // One tick of a diagonal at full command moves at most max_speed.
    let before = last.proprio.clone();
    let after = env
        .step(&Action::new(vec![-1.0, 1.0, 1.0, 0.0, 0.0]))
        .unwrap()
        .observation
        .proprio;
    let moved: f32 = (0..3)
        .map(|i| (after[i] - before[i]).powi(2))
        .sum::<f32>()
        .sqrt();
    assert!(
        moved <= 0.1 / 50.0 + 1e-5 && moved > 0.0019,
        "{moved} m in one tick"
    );
    // Closing (cube-pick's -1: the fingers' speed) grasps: width and the
    // grasped flag in the state; +1 opens again.
    let close = Action::new(vec![0.0, 0.0, 0.0, 0.0, -1.0]);
    env.step(&close).unwrap();
    let held = env.step(&close).unwrap().observation.proprio;
    assert_eq!((held[4], held[5]), (0.04, 1.0));
    let open = Action::new(vec![0.0, 0.0, 0.0, 0.0, 1.0]);
    let released = env.step(&open).unwrap().observation.proprio;
    assert_eq!((released[4], released[5]), (0.08, 0.0));
    // A reset goes home.
    assert_eq!(&env.reset(1).unwrap().proprio[..3], &[0.5, 0.0, 0.2]);
}

#[test]
fn a_franka_box_that_is_not_a_box_is_refused_at_make() {
    let Some(cfg) = franka("workspace_high = [0.2, 0.25, 0.4]") else {
        return;
    };
    let err = GymEnv::spawn(&cfg)
        .err()
        .expect("a box with low x above high x");
    assert!(err.to_string().contains("must be below high"), "{err}");
}

#[test]
fn a_franka_reflex_cuts_the_episode_short_and_the_reset_recovers() {
    // A box that reaches below the table: the stand-in's arm touches it.
    let Some(cfg) = franka("max_speed = 1.0\nworkspace_low = [0.3, -0.25, -0.2]") else {
        return;
    };
    let mut env = GymEnv::spawn(&cfg).unwrap();
    env.reset(0).unwrap();
    let down = Action::new(vec![0.0, 0.0, -1.0, 0.0, 0.0]);
    let mut ticks = 0;
    let tr = loop {
        let tr = env.step(&down).unwrap();
        ticks += 1;
        if tr.truncated || ticks == 30 {
            break tr;
        }
    };
    // 2 cm a tick from 20 cm up: refused on the tick that would pass z = 0.
    assert!(tr.truncated && !tr.terminated, "{ticks} ticks");
    assert_eq!(ticks, 10);
    let why = env.last_info()["robot_error"].as_str().unwrap().to_string();
    assert!(why.contains("reflex"), "{why}");
    assert!(env.step(&down).is_err(), "stepped past the episode's end");
    assert_eq!(&env.reset(1).unwrap().proprio[..3], &[0.5, 0.0, 0.2]);
}

fn lerobot() -> Option<GymConfig> {
    robot(
        "expo_robots/LeRobot-v0",
        &format!(
            r#"
            cameras = {{ "pixels/front" = "front" }}
            [kwargs]
            config_path = "{}"
            image_size = 32
            max_speed = 0.1
            workspace_low = [0.0, -0.2, 0.0]
            workspace_high = [0.4, 0.2, 0.3]
            "#,
            root()
                .join("python/tests/lerobot_standin_env.json")
                .display()
        ),
    )
}

#[test]
fn lerobots_env_speaks_its_end_effector_actions_and_reports_success() {
    let Some(cfg) = lerobot() else { return };
    let mut env = GymEnv::spawn(&cfg).unwrap();
    assert_eq!(env.control_hz(), 10.0);
    assert_eq!(env.action_spec().dim(), 4);
    assert_eq!(env.observation_spec().proprio_dim, 4);
    let obs = env.reset(0).unwrap();
    let front = obs.camera("front").unwrap();
    assert_eq!((front.height, front.width), (32, 32));
    // The stand-in's red channel is x (0.20 m -> 51).
    assert_eq!(front.data[0], 51);
    // LeRobot's +1 is a 2 cm step; the speed limit (0.1 m/s at 10 Hz)
    // makes it 1 cm; the target 4 cm away is reached on the 4th step.
    let mut steps = 0;
    let tr = loop {
        let tr = env.step(&Action::new(vec![1.0, 0.0, 0.0, 1.0])).unwrap();
        steps += 1;
        if tr.terminated || steps == 10 {
            break tr;
        }
    };
    assert_eq!(steps, 4);
    assert!(tr.terminated && tr.success && tr.reward == 1.0);
    assert!((tr.observation.proprio[0] - 0.24).abs() < 1e-5);
    assert_eq!(env.last_info()["safety_clamps"], 4);
}

#[test]
fn a_lerobot_teleop_intervention_is_refused_not_recorded_as_the_policys() {
    let Some(cfg) = lerobot() else { return };
    let mut env = GymEnv::spawn(&cfg).unwrap();
    env.reset(0).unwrap();
    // The stand-in's teleop intervenes on step 6.
    for _ in 0..5 {
        env.step(&Action::new(vec![0.0, 0.0, 0.0, 1.0])).unwrap();
    }
    let err = env
        .step(&Action::new(vec![0.0, 0.0, 0.0, 1.0]))
        .expect_err("an intervention step");
    assert!(
        err.to_string()
            .contains("does not carry LeRobot-side interventions"),
        "{err}"
    );
}
