//! Behaviour of the cube-pick task: determinism, the expert, success, validation.

use expo_core::{Action, Env, EnvError, SpecError};
use expo_sim::{CubePick, CubePickConfig, ScriptedExpert};

fn env(render: bool) -> CubePick {
    CubePick::new(CubePickConfig {
        render,
        ..CubePickConfig::default()
    })
    .unwrap()
}

/// Runs the expert on `seed`; returns (success, steps).
fn expert_run(env: &mut CubePick, seed: u64, noise: f32) -> (bool, usize) {
    env.reset(seed).unwrap();
    let mut expert = ScriptedExpert::new(noise, seed + 17).unwrap();
    let mut steps = 0;
    loop {
        let a = expert.act(&*env);
        let t = env.step(&a).unwrap();
        steps += 1;
        if t.terminated || t.truncated {
            return (t.success, steps);
        }
    }
}

#[test]
fn same_seed_gives_identical_bytes_and_rewards() {
    let trace = |seed: u64| {
        let mut env = env(true);
        let mut expert = ScriptedExpert::new(0.1, 3).unwrap();
        let mut out = vec![env.reset(seed).unwrap()];
        let mut rewards = Vec::new();
        for _ in 0..40 {
            let a = expert.act(&env);
            let t = env.step(&a).unwrap();
            out.push(t.observation);
            rewards.push(t.reward);
            if t.terminated || t.truncated {
                break;
            }
        }
        (out, rewards)
    };
    let (a, ra) = trace(11);
    let (b, rb) = trace(11);
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(&b) {
        for (name, img) in &x.cameras {
            assert_eq!(img.data, y.cameras[name].data, "camera {name} bytes differ");
        }
        let bits = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&x.proprio), bits(&y.proprio));
    }
    assert_eq!(ra, rb);
    // A different seed is a different episode.
    let (c, _) = trace(12);
    assert_ne!(a[0].proprio, c[0].proprio);
    assert_ne!(a[0].cameras["side"].data, c[0].cameras["side"].data);
}

#[test]
fn reset_is_independent_of_history() {
    let mut fresh = env(false);
    let first = fresh.reset(5).unwrap();
    let mut used = env(false);
    expert_run(&mut used, 99, 0.1);
    assert_eq!(used.reset(5).unwrap(), first);
}

#[test]
fn expert_succeeds_on_at_least_95_percent_of_50_seeds() {
    let mut env = env(false);
    let successes = (0..50).filter(|&s| expert_run(&mut env, s, 0.1).0).count();
    assert!(successes >= 48, "expert succeeded on {successes}/50 seeds");
}

#[test]
fn expert_with_noise_turned_up_fails_sometimes() {
    let mut env = env(false);
    let successes = (0..50).filter(|&s| expert_run(&mut env, s, 0.3).0).count();
    assert!(successes < 50, "noisy expert never failed");
    assert!(successes > 0, "noisy expert never succeeded");
}

#[test]
fn successful_episode_ends_lifted_and_partly_closed() {
    let mut env = env(false);
    let (success, steps) = expert_run(&mut env, 3, 0.0);
    assert!(success);
    assert!(steps < env.config().time_limit as usize);
    let s = env.state();
    let cfg = env.config();
    assert!(s.tcp.z > cfg.lift_height);
    assert!(s.opening > cfg.cube_size * 0.5 && s.opening < cfg.max_opening * 0.9);
    assert!(s.cube_pos.z > cfg.cube_size, "cube at {}", s.cube_pos.z);
    // After the end, stepping needs a reset.
    let err = env.step(&Action::zeros(5)).unwrap_err();
    assert!(matches!(err, EnvError::NotReset), "{err}");
}

#[test]
fn time_limit_truncates() {
    let mut env = CubePick::new(CubePickConfig {
        render: false,
        time_limit: 5,
        ..CubePickConfig::default()
    })
    .unwrap();
    env.reset(0).unwrap();
    let mut last = None;
    for _ in 0..5 {
        last = Some(env.step(&Action::zeros(5)).unwrap());
    }
    let t = last.unwrap();
    assert!(t.truncated && !t.terminated && !t.success);
    assert_eq!(t.reward, 0.0);
}

#[test]
fn bad_actions_are_errors_that_name_the_problem() {
    let mut env = env(false);
    let err = env.step(&Action::zeros(5)).unwrap_err();
    assert!(matches!(err, EnvError::NotReset));
    env.reset(0).unwrap();
    let err = env.step(&Action::new(vec![0.0; 3])).unwrap_err();
    assert!(
        matches!(
            err,
            EnvError::Spec(SpecError::ActionDim {
                expected: 5,
                got: 3
            })
        ),
        "{err}"
    );
    let err = env
        .step(&Action::new(vec![0.0, 0.0, f32::NAN, 0.0, 0.0]))
        .unwrap_err();
    assert!(err.to_string().contains("action[2] is NaN"), "{err}");
    // The env is still usable after rejected input.
    assert!(env.step(&Action::zeros(5)).is_ok());
}

#[test]
fn out_of_range_actions_are_clamped_not_amplified() {
    let mut a = env(false);
    let mut b = env(false);
    a.reset(4).unwrap();
    b.reset(4).unwrap();
    let ta = a.step(&Action::new(vec![5.0, 0.0, 0.0, 0.0, 0.0])).unwrap();
    let tb = b.step(&Action::new(vec![1.0, 0.0, 0.0, 0.0, 0.0])).unwrap();
    assert_eq!(ta.observation.proprio, tb.observation.proprio);
}

#[test]
fn image_size_is_configurable_and_bounded() {
    let env = CubePick::new(CubePickConfig {
        image_size: 96,
        ..CubePickConfig::default()
    })
    .unwrap();
    let obs = env.observe();
    assert_eq!(obs.cameras["side"].height, 96);
    assert_eq!(obs.cameras["wrist"].width, 96);
    env.observation_spec().validate(&obs).unwrap();
    let err = CubePick::new(CubePickConfig {
        image_size: 300,
        ..CubePickConfig::default()
    })
    .err()
    .unwrap();
    assert!(err.to_string().contains("300x300"), "{err}");
}
