//! The bridge against a real Python child running the fixture env
//! `python/tests/tiny_env.py` (`ExpoTiny-v0`; its docstring defines the
//! numbers asserted here). They need python3 and gymnasium in .deps/gym
//! (scripts/setup.sh installs it); without them each test says so and passes.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use expo_core::{Action, CameraSpec, Env, EnvError, Image, SpecError};
use expo_gym::protocol::{self, Reply};
use expo_gym::{GymConfig, GymEnv, GymError};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// The fixture's config with `kwargs` (TOML) for its failure modes, or `None`
/// (after saying why) when python3 or .deps/gym is missing.
fn tiny(kwargs: &str) -> Option<GymConfig> {
    let deps = root().join(".deps/gym");
    let mut cfg = GymConfig::from_toml_str(&format!(
        r#"
        env_id = "ExpoTiny-v0"
        imports = ["tiny_env"]
        state_keys = ["state"]
        forward_stderr = false
        cameras = {{ "pixels/top" = "top" }}
        kwargs = {{ {kwargs} }}
        "#
    ))
    .expect("the test config parses");
    cfg.pythonpath = vec![deps.clone(), root().join("python/tests")];
    let python = cfg.python_executable();
    let runs = Command::new(&python)
        .arg("--version")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !runs {
        eprintln!("SKIPPED: `{python}` does not run (set EXPO_FT_PYTHON); the gym bridge tests need Python 3");
        return None;
    }
    if !deps.join("gymnasium").is_dir() || !deps.join("numpy").is_dir() {
        eprintln!(
            "SKIPPED: gymnasium/numpy not installed in {}; run scripts/setup.sh",
            deps.display()
        );
        return None;
    }
    Some(cfg)
}

/// The fixture's image at step `t` (see tiny_env.pattern).
fn pattern(t: u32) -> Image {
    let mut data = Vec::with_capacity(16 * 16 * 3);
    for r in 0..16u32 {
        for c in 0..16u32 {
            let v = 16 * r + c;
            data.extend([v as u8, (255 - v) as u8, ((17 * t + r + c) % 256) as u8]);
        }
    }
    Image::new(16, 16, data).unwrap()
}

fn act(values: &[f32]) -> Action {
    Action::new(values.to_vec())
}

#[cfg(target_os = "linux")]
fn process_exists(pid: u32) -> bool {
    Path::new(&format!("/proc/{pid}")).exists()
}

#[test]
fn spec_round_trips_from_the_python_spaces() {
    let Some(cfg) = tiny("") else { return };
    let env = GymEnv::spawn(&cfg).unwrap();
    let obs = env.observation_spec();
    assert_eq!(obs.cameras, vec![CameraSpec::new("top", 16, 16).unwrap()]);
    assert_eq!(obs.proprio_dim, 3);
    assert_eq!(obs.proprio_names, ["state[0]", "state[1]", "state[2]"]);
    let action = env.action_spec();
    assert_eq!(action.names, ["action[0]", "action[1]"]);
    assert_eq!(
        (action.low.clone(), action.high.clone()),
        (vec![-1.0; 2], vec![1.0; 2])
    );
    // From the fixture's metadata["render_fps"] and its registration.
    assert_eq!(env.control_hz(), 20.0);
    assert_eq!(env.max_episode_steps(), Some(10));
    let keys: Vec<String> = env
        .observation_keys()
        .iter()
        .map(|k| k.to_string())
        .collect();
    assert_eq!(
        keys,
        ["pixels/top (uint8 [16, 16, 3])", "state (float32 [3])"]
    );
}

#[test]
fn a_seeded_reset_repeats_exactly() {
    let Some(cfg) = tiny("") else { return };
    let mut env = GymEnv::spawn(&cfg).unwrap();
    let run = |env: &mut GymEnv, seed| {
        let first = env.reset(seed).unwrap();
        let steps: Vec<_> = [[0.3, -0.2], [0.9, 0.1]]
            .iter()
            .map(|a| env.step(&act(a)).unwrap())
            .collect();
        (first, steps)
    };
    let a = run(&mut env, 7);
    let b = run(&mut env, 7);
    assert_eq!(a, b);
    let c = run(&mut env, 8);
    assert_ne!(a.0.proprio, c.0.proprio, "another seed, another start");
    // x, y drawn from U(-1, 1), t = 0.
    assert!(a.0.proprio[..2].iter().all(|v| v.abs() <= 1.0) && a.0.proprio[2] == 0.0);
    // The step moved the point by 0.1 * action.
    let moved = a.1[0].observation.proprio[0] - a.0.proprio[0];
    assert!((moved - 0.03).abs() < 1e-6, "{moved}");
}

#[test]
fn step_returns_the_fixtures_reward_termination_and_success() {
    let Some(cfg) = tiny("") else { return };
    let mut env = GymEnv::spawn(&cfg).unwrap();
    env.reset(0).unwrap();
    let rewards: Vec<f32> = [[0.5, 0.5], [0.5, -0.1], [0.5, 0.5], [0.2, 0.2]]
        .iter()
        .map(|a| {
            let t = env.step(&act(a)).unwrap();
            assert!(!t.terminated && !t.truncated && !t.success);
            t.reward
        })
        .collect();
    assert_eq!(rewards, [0.1, 0.0, 0.1, 0.2]);
    let t = env.step(&act(&[1.0, 1.0])).unwrap();
    assert_eq!(
        (t.reward, t.terminated, t.truncated, t.success),
        (1.0, true, false, true)
    );
    assert_eq!(env.last_info()["is_success"], true);
    assert_eq!(env.last_info()["progress"], 3);
    assert_eq!(env.last_info()["note"], "a string");
    assert!(
        !env.last_info().contains_key("array"),
        "arrays are not scalars"
    );
    let err = env.step(&act(&[0.0, 0.0])).unwrap_err();
    assert!(matches!(err, EnvError::NotReset), "{err}");

    // The 10-step time limit: truncated, not terminated, no success.
    env.reset(1).unwrap();
    let ends: Vec<(bool, bool)> = (0..10)
        .map(|_| {
            let t = env.step(&act(&[0.0, 0.0])).unwrap();
            (t.terminated, t.truncated)
        })
        .collect();
    assert!(ends[..9].iter().all(|&e| e == (false, false)), "{ends:?}");
    assert_eq!(ends[9], (false, true));
}

#[test]
fn image_bytes_arrive_unchanged() {
    let Some(cfg) = tiny("") else { return };
    let mut env = GymEnv::spawn(&cfg).unwrap();
    let obs = env.reset(3).unwrap();
    assert_eq!(obs.camera("top"), Some(&pattern(0)));
    env.step(&act(&[0.1, 0.1])).unwrap();
    let t = env.step(&act(&[0.1, 0.1])).unwrap();
    assert_eq!(t.observation.camera("top"), Some(&pattern(2)));
    assert_eq!(t.observation.proprio[2], 0.2f32);
}

#[test]
fn wrong_length_and_non_finite_actions_are_refused_and_big_ones_clamped() {
    let Some(cfg) = tiny("") else { return };
    let mut env = GymEnv::spawn(&cfg).unwrap();
    env.reset(0).unwrap();
    let err = env.step(&act(&[0.5])).unwrap_err();
    assert!(
        matches!(
            err,
            EnvError::Spec(SpecError::ActionDim {
                expected: 2,
                got: 1
            })
        ),
        "{err}"
    );
    assert!(err.to_string().contains("expected 2"), "{err}");
    let err = env.step(&act(&[0.5, f32::NAN])).unwrap_err();
    assert!(
        err.to_string()
            .contains("action[1] is NaN, expected a finite number"),
        "{err}"
    );
    let err = env.step(&act(&[f32::NEG_INFINITY, 0.0])).unwrap_err();
    assert!(
        matches!(err, EnvError::Spec(SpecError::NonFinite { index: 0, .. })),
        "{err}"
    );
    // Refused before sending: the episode goes on, and out-of-range values are clamped.
    let t = env.step(&act(&[5.0, -7.0])).unwrap();
    assert_eq!(
        t.observation.proprio[2], 0.1,
        "the first step to reach Python"
    );
    assert_eq!(env.last_info()["action0"], 1.0);
    assert_eq!(env.last_info()["action1"], -1.0);
}

#[test]
fn a_crash_mid_episode_is_reported_with_its_exit_status() {
    let Some(cfg) = tiny("crash_at_step = 2, crash_code = 3") else {
        return;
    };
    let mut env = GymEnv::spawn(&cfg).unwrap();
    env.reset(0).unwrap();
    env.try_step(&act(&[0.1, 0.1])).unwrap();
    let err = env.try_step(&act(&[0.1, 0.1])).unwrap_err();
    let msg = err.to_string();
    assert!(
        matches!(
            &err,
            GymError::Crashed {
                request: "step",
                code: Some(3),
                ..
            }
        ),
        "{msg}"
    );
    assert!(msg.contains("exit status: 3"), "{msg}");
    assert!(
        msg.contains("tiny_env: crashing on purpose"),
        "the stderr tail: {msg}"
    );
    // Later calls say it is gone, and why, instead of hanging on a dead pipe.
    let err = env.try_reset(0).unwrap_err();
    assert!(
        matches!(err, GymError::Gone(ref why) if why.contains("exit status: 3")),
        "{err}"
    );
}

#[test]
fn a_hung_python_side_is_killed_after_the_timeout() {
    let Some(mut cfg) = tiny("hang_at_step = 1, hang_seconds = 120.0") else {
        return;
    };
    cfg.step_timeout_s = 0.5;
    let mut env = GymEnv::spawn(&cfg).unwrap();
    let pid = env.pid();
    env.reset(0).unwrap();
    let start = Instant::now();
    let err = env.try_step(&act(&[0.1, 0.1])).unwrap_err();
    let waited = start.elapsed();
    assert!(
        matches!(err, GymError::Timeout { request: "step", timeout, .. } if timeout == Duration::from_millis(500)),
        "{err}"
    );
    assert!(err.to_string().contains("within 0.5 s"), "{err}");
    assert!(
        waited >= Duration::from_millis(500) && waited < Duration::from_secs(5),
        "{waited:?}"
    );
    #[cfg(target_os = "linux")]
    assert!(
        !process_exists(pid),
        "the hung child {pid} was killed and reaped"
    );
    assert!(matches!(env.try_reset(0), Err(GymError::Gone(_))));
}

#[test]
fn an_exception_in_the_env_is_an_error_reply_and_the_bridge_lives_on() {
    let Some(cfg) = tiny("raise_at_step = 1") else {
        return;
    };
    let mut env = GymEnv::spawn(&cfg).unwrap();
    env.reset(0).unwrap();
    let err = env.try_step(&act(&[0.1, 0.1])).unwrap_err();
    let GymError::Remote {
        request,
        message,
        traceback,
    } = &err
    else {
        panic!("expected an error reply, got {err}");
    };
    assert_eq!(*request, "step");
    assert!(
        message.contains("ValueError: tiny_env: raising on purpose at step 1"),
        "{message}"
    );
    assert!(traceback.contains("tiny_env.py"), "{traceback}");
    // The failed step ended the episode; a reset starts a new one.
    assert!(matches!(
        env.try_step(&act(&[0.1, 0.1])),
        Err(GymError::NotReset)
    ));
    env.try_reset(0).unwrap();
    // raise_at_step counts steps of the episode: step 1 raises again, by design.
    assert!(env.try_step(&act(&[0.1, 0.1])).is_err());
}

#[test]
fn an_unknown_env_id_is_named_in_the_error() {
    let Some(mut cfg) = tiny("") else { return };
    cfg.env_id = "ExpoNope-v0".into();
    let err = GymEnv::spawn(&cfg).err().expect("no such env");
    assert!(
        matches!(
            err,
            GymError::Remote {
                request: "make",
                ..
            }
        ),
        "{err}"
    );
    assert!(
        err.to_string().contains("gym.make('ExpoNope-v0') failed"),
        "{err}"
    );
}

#[test]
fn keys_that_the_env_lacks_or_cannot_fill_are_refused_at_spawn() {
    let Some(mut cfg) = tiny("") else { return };
    cfg.cameras = [("pixels/side".to_string(), "side".to_string())].into();
    let err = GymEnv::spawn(&cfg).err().expect("no such key");
    let msg = err.to_string();
    assert!(
        msg.contains("camera key 'pixels/side' is not in the observation")
            && msg.contains("pixels/top (uint8 [16, 16, 3])"),
        "{msg}"
    );

    cfg.cameras = [("state".to_string(), "top".to_string())].into();
    let err = GymEnv::spawn(&cfg).err().expect("state is not an image");
    assert!(
        err.to_string()
            .contains("expected uint8 [height, width, 3]"),
        "{err}"
    );

    let Some(mut cfg) = tiny("") else { return };
    cfg.state_keys = vec!["pixels/top".into()];
    let err = GymEnv::spawn(&cfg).err().expect("an image is not state");
    assert!(err.to_string().contains("is not float32"), "{err}");

    let Some(mut cfg) = tiny("") else { return };
    cfg.action_names = vec!["x".into()];
    let err = GymEnv::spawn(&cfg).err().expect("two dims, one name");
    assert!(
        err.to_string().contains("action_names has 1 names"),
        "{err}"
    );
}

#[test]
fn a_missing_interpreter_is_a_spawn_error_naming_it() {
    let mut cfg = GymConfig::new("ExpoTiny-v0");
    cfg.python = Some("/nonexistent/python3.99".into());
    let err = GymEnv::spawn(&cfg).err().expect("no interpreter");
    assert!(matches!(err, GymError::Spawn { .. }), "{err}");
    assert!(err.to_string().contains("/nonexistent/python3.99"), "{err}");
}

#[test]
fn drop_ends_and_reaps_the_child() {
    let Some(cfg) = tiny("") else { return };
    let mut env = GymEnv::spawn(&cfg).unwrap();
    env.reset(0).unwrap();
    let pid = env.pid();
    drop(env);
    #[cfg(target_os = "linux")]
    assert!(!process_exists(pid), "child {pid} still exists after drop");
    let _ = pid;
}

#[test]
fn close_closes_the_env_and_the_child_exits() {
    let Some(cfg) = tiny("") else { return };
    let env = GymEnv::spawn(&cfg).unwrap();
    env.close().unwrap();
}

/// Bad requests at the byte level, as the Rust side never sends them: each
/// gets an error reply and the bridge keeps serving; only a stream it can no
/// longer frame ends it (with a reply saying why, and exit code 2).
#[test]
fn the_python_side_answers_bad_requests_with_errors() {
    let Some(cfg) = tiny("") else { return };
    let paths = std::env::join_paths(&cfg.pythonpath).unwrap();
    let mut child = Command::new(cfg.python_executable())
        .arg(cfg.bridge_script_path())
        .env("PYTHONPATH", paths)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut stdin = child.stdin.take().unwrap();
    let mut stdout = std::io::BufReader::new(child.stdout.take().unwrap());
    let mut send = |json: &str, blobs: &[protocol::Blob]| {
        protocol::write_frame(&mut stdin, &protocol::frame_header(json.as_bytes()), blobs).unwrap();
        protocol::read_reply(&mut stdout).unwrap().unwrap()
    };
    let error = |frame: protocol::ReplyFrame| match frame.reply {
        Reply::Error { message, .. } => message,
        other => panic!("expected an error reply, got {other:?}"),
    };
    assert!(error(send(r#"{"id":1,"type":"teleport"}"#, &[]))
        .contains("unknown request type 'teleport'"));
    assert!(error(send(r#"{"id":2,"type":"step"}"#, &[])).contains("step before make"));
    assert!(error(send(
        r#"{"id":3,"type":"make","protocol":99,"env_id":"ExpoTiny-v0"}"#,
        &[]
    ))
    .contains("protocol 99"));
    let frame = send(
        r#"{"id":4,"type":"make","protocol":1,"env_id":"ExpoTiny-v0","imports":["tiny_env"]}"#,
        &[],
    );
    assert_eq!((frame.id, frame.reply.kind()), (Some(4), "spec"));
    assert!(
        error(send(r#"{"id":5,"type":"reset","seed":-1}"#, &[])).contains("non-negative integer")
    );
    assert!(error(send(r#"{"id":6,"type":"step","blobs":[]}"#, &[]))
        .contains("float32 blob named 'action'"));
    // A three-value action for a two-value space.
    let blob = protocol::Blob::from_f32("action", &[0.0, 0.0, 0.0]);
    let header =
        r#"{"id":7,"type":"step","blobs":[{"name":"action","dtype":"float32","shape":[3]}]}"#;
    let message = error(send(header, &[blob]));
    assert!(message.contains("action has 3 values"), "{message}");
    assert_eq!(
        send(r#"{"id":8,"type":"reset","seed":0}"#, &[])
            .reply
            .kind(),
        "observation"
    );

    let frame = send("{not json", &[]);
    assert_eq!(frame.id, None);
    assert!(error(frame).contains("broken request stream"));
    assert_eq!(child.wait().unwrap().code(), Some(2));
}

#[test]
fn bridge_overhead_reports_both_rates() {
    let Some(cfg) = tiny("") else { return };
    let report = expo_gym::bridge_overhead(&cfg, 200).unwrap();
    assert_eq!((report.env_id.as_str(), report.steps), ("ExpoTiny-v0", 200));
    assert!(
        report.bridge_steps_per_s > 0.0 && report.direct_steps_per_s > 0.0,
        "{report}"
    );
    let implied = 1e6 / report.bridge_steps_per_s - 1e6 / report.direct_steps_per_s;
    assert!(
        (implied - report.overhead_us_per_step).abs() < 1.0,
        "{report}"
    );
    println!("{report}");
}
