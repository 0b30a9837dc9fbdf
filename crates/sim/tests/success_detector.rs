//! The success rule, case by case, on the detector and in the physics.

use expo_core::{Action, Env};
use expo_sim::{is_success, CubePick, CubePickConfig, CubePickState, SuccessInputs};

fn cfg() -> CubePickConfig {
    CubePickConfig {
        render: false,
        ..CubePickConfig::default()
    }
}

#[test]
fn lifted_and_grasped_is_success() {
    let s = SuccessInputs {
        tcp_height: 0.09,
        opening: 0.036,
        cube_height: 0.10,
        cube_between_fingers: true,
    };
    assert!(is_success(&s, &cfg()));
}

#[test]
fn lifted_but_open_is_not_success() {
    // The gripper rose with its fingers open; the cube stayed on the table.
    let s = SuccessInputs {
        tcp_height: 0.09,
        opening: 0.08,
        cube_height: 0.02,
        cube_between_fingers: false,
    };
    assert!(!is_success(&s, &cfg()));
    // Even a cube that is somehow up does not count with open fingers.
    let s = SuccessInputs {
        cube_height: 0.10,
        cube_between_fingers: true,
        ..s
    };
    assert!(!is_success(&s, &cfg()));
}

#[test]
fn grasped_but_on_the_table_is_not_success() {
    let s = SuccessInputs {
        tcp_height: 0.008,
        opening: 0.036,
        cube_height: 0.02,
        cube_between_fingers: true,
    };
    assert!(!is_success(&s, &cfg()));
}

#[test]
fn shut_on_nothing_is_not_success() {
    let s = SuccessInputs {
        tcp_height: 0.09,
        opening: 0.0,
        cube_height: 0.02,
        cube_between_fingers: false,
    };
    assert!(!is_success(&s, &cfg()));
}

/// A gripper placed open around the cube at the table.
fn around_cube(env: &mut CubePick) -> CubePickState {
    env.reset(0).unwrap();
    let mut s = *env.state();
    s.tcp = s.cube_pos;
    s.tcp.z = 0.008;
    s.yaw = s.cube_yaw();
    s.opening = env.config().max_opening;
    env.set_state(s);
    s
}

#[test]
fn physics_lifting_open_fingers_leaves_the_cube() {
    let mut env = CubePick::new(cfg()).unwrap();
    let start = around_cube(&mut env);
    let up = Action::new(vec![0.0, 0.0, 1.0, 0.0, 0.0]);
    let mut success = false;
    for _ in 0..8 {
        success |= env.step(&up).unwrap().success;
    }
    assert!(!success);
    assert!(env.state().tcp.z > env.config().lift_height);
    assert!((env.state().cube_pos.z - start.cube_pos.z).abs() < 1e-3);
}

#[test]
fn physics_closing_on_the_table_is_not_success_until_lifted() {
    let mut env = CubePick::new(cfg()).unwrap();
    around_cube(&mut env);
    let close = Action::new(vec![0.0, 0.0, 0.0, 0.0, -1.0]);
    for _ in 0..4 {
        let t = env.step(&close).unwrap();
        assert!(!t.success, "success while still on the table");
    }
    assert!(
        env.state().grasped,
        "closing around a centred cube should hold it"
    );
    let lift = Action::new(vec![0.0, 0.0, 1.0, 0.0, -1.0]);
    let mut success = false;
    for _ in 0..8 {
        let t = env.step(&lift).unwrap();
        if t.success {
            success = true;
            break;
        }
    }
    assert!(success, "lifting a held cube should succeed");
}
