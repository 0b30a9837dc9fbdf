//! The insert task: its expert, its success detector and its contacts.

use expo_core::{Action, Env, EpisodeKind, EpisodeMeta};
use expo_sim::{expert_episode, Insert, InsertConfig, InsertState, ScriptedExpert, ScriptedTask};
use rapier3d::glamx::Vec3;

fn env() -> Insert {
    Insert::new(InsertConfig {
        render: false,
        ..InsertConfig::default()
    })
    .unwrap()
}

#[test]
fn the_hole_moves_within_its_range_and_the_expert_finds_it() {
    let mut env = env();
    let range = env.config().hole_range;
    let holes: Vec<[f32; 2]> = (0..20)
        .map(|seed| {
            env.reset(seed).unwrap();
            env.state().hole
        })
        .collect();
    assert!(holes.iter().all(|h| h.iter().all(|v| v.abs() <= range)));
    let spread = holes.iter().map(|h| h[0]).fold(f32::MIN, f32::max)
        - holes.iter().map(|h| h[0]).fold(f32::MAX, f32::min);
    assert!(spread > range, "holes barely move: {holes:?}");
}

fn meta(seed: u64) -> EpisodeMeta {
    EpisodeMeta {
        id: seed,
        task: "insert".into(),
        kind: EpisodeKind::Demonstration,
        seed,
        actor: None,
    }
}

fn push(env: &mut Insert, action: [f32; 4], ticks: usize) {
    for _ in 0..ticks {
        env.step(&Action::new(action.to_vec())).unwrap();
    }
}

#[test]
fn the_expert_inserts_the_peg_from_at_least_95_of_50_starts() {
    for noise in [0.0, 0.1] {
        let mut env = env();
        let mut wins = 0;
        let mut lengths = Vec::new();
        for seed in 0..50 {
            let mut expert = ScriptedExpert::new(noise, seed).unwrap();
            let ep = expert_episode(&mut env, &mut expert, meta(seed)).unwrap();
            wins += usize::from(ep.success());
            lengths.push(ep.steps.len());
        }
        let mean = lengths.iter().sum::<usize>() as f32 / 50.0;
        eprintln!("noise {noise}: {wins}/50 inserted, {mean:.1} ticks on average");
        assert!(wins >= 48, "noise {noise}: the expert inserted {wins}/50");
        assert!(
            mean < 45.0,
            "noise {noise}: episodes take {mean} ticks on average"
        );
    }
}

#[test]
fn a_peg_off_the_hole_rests_on_the_block_and_does_not_succeed() {
    let mut env = env();
    let top = env.config().block_height;
    let c = env.config().clearance;
    // Beyond the clearance sideways, square to the hole.
    env.set_state(InsertState {
        tip: Vec3::new(2.0 * c, 0.0, top + 0.02),
        yaw: 0.0,
        hole: [0.0, 0.0],
    })
    .unwrap();
    push(&mut env, [0.0, 0.0, -1.0, 0.0], 10);
    let s = *env.state();
    assert!(
        (s.tip.z - top).abs() < 2e-3,
        "tip at {} on a top at {top}",
        s.tip.z
    );
    assert!(!env.inserted());
    // Centred but turned 20 degrees: the square peg does not fit either.
    env.set_state(InsertState {
        tip: Vec3::new(0.0, 0.0, top + 0.02),
        yaw: 20f32.to_radians(),
        hole: [0.0, 0.0],
    })
    .unwrap();
    let t = (0..10)
        .map(|_| env.step(&Action::new(vec![0.0, 0.0, -1.0, 0.0])).unwrap())
        .last()
        .unwrap();
    assert!(!t.success && !env.inserted());
    assert!(env.state().tip.z >= top - 1e-6);
}

#[test]
fn an_aligned_peg_goes_in_and_succeeds_only_at_depth() {
    let mut env = env();
    let cfg = env.config().clone();
    let top = cfg.block_height;
    env.set_state(InsertState {
        tip: Vec3::new(0.5 * cfg.clearance, 0.0, top + 0.02),
        yaw: 0.02,
        hole: [0.0, 0.0],
    })
    .unwrap();
    let mut first_success = None;
    for t in 0..20 {
        let tr = env.step(&Action::new(vec![0.0, 0.0, -0.5, 0.0])).unwrap();
        let z = env.state().tip.z;
        if tr.success {
            first_success = Some(t);
            assert!(
                z <= top - cfg.insert_depth + 1e-6,
                "success at depth {}",
                top - z
            );
            break;
        }
        assert!(
            z > top - cfg.insert_depth,
            "no success at depth {}",
            top - z
        );
    }
    assert!(first_success.is_some(), "the aligned peg never went in");
}

#[test]
fn the_walls_hold_a_peg_in_the_hole() {
    let mut env = env();
    let cfg = env.config().clone();
    env.set_state(InsertState {
        tip: Vec3::new(0.0, 0.0, cfg.block_height - 0.01),
        yaw: 0.0,
        hole: [0.0, 0.0],
    })
    .unwrap();
    assert!(env.in_hole_footprint(env.state().tip, 0.0));
    // Pushing sideways and turning: the peg stops at a wall, still inside.
    push(&mut env, [1.0, 0.6, 0.0, 1.0], 5);
    let s = *env.state();
    assert!(env.in_hole_footprint(s.tip, s.yaw), "{s:?} left the hole");
    assert!(s.tip.x <= cfg.clearance + 1e-6 && s.tip.x > 0.5 * cfg.clearance);
    assert!(s.yaw.abs() < 0.3, "turned {} inside a tight hole", s.yaw);
}

#[test]
fn a_peg_beside_the_block_reaches_the_table_but_is_not_inserted() {
    let mut env = env();
    let cfg = env.config().clone();
    env.set_state(InsertState {
        tip: Vec3::new(cfg.block_half + cfg.peg_half + 0.01, 0.0, 0.08),
        yaw: 0.0,
        hole: [0.0, 0.0],
    })
    .unwrap();
    push(&mut env, [0.0, 0.0, -1.0, 0.0], 10);
    assert!(env.state().tip.z < 1e-3, "tip at {}", env.state().tip.z);
    assert!(!env.inserted());
    // Sliding into the block's side is blocked.
    push(&mut env, [-1.0, 0.0, 0.0, 0.0], 3);
    let x = env.state().tip.x;
    assert!(
        x >= cfg.block_half + cfg.peg_half - 1e-3,
        "the peg went into the block (x {x})"
    );
    assert!(env
        .set_state(InsertState {
            tip: Vec3::new(0.03, 0.0, 0.02),
            yaw: 0.0,
            hole: [0.0, 0.0]
        })
        .is_err());
}

#[test]
fn progress_rises_through_the_stages_and_hand_back_follows_the_plan() {
    let mut env = env();
    let cfg = env.config().clone();
    let mut at = |x: f32, z: f32| {
        env.set_state(InsertState {
            tip: Vec3::new(x, 0.0, z),
            yaw: 0.0,
            hole: [0.0, 0.0],
        })
        .unwrap();
        (env.progress(), env.expert_plan().on_track, env.secured(0.5))
    };
    let far = at(0.12, 0.15);
    let above = at(0.0, cfg.block_height + 0.03);
    let half_in = at(0.0, cfg.block_height - 0.5 * cfg.insert_depth - 0.001);
    assert!(
        far.0 < above.0 && above.0 < half_in.0,
        "{far:?} {above:?} {half_in:?}"
    );
    assert!(!far.1 && above.1 && half_in.1);
    assert!(!far.2 && !above.2 && half_in.2);
}

#[test]
fn seeded_resets_repeat_and_vary() {
    let mut a = Insert::new(InsertConfig::default()).unwrap();
    let mut b = Insert::new(InsertConfig::default()).unwrap();
    let oa = a.reset(7).unwrap();
    let ob = b.reset(7).unwrap();
    assert_eq!(oa.proprio, ob.proprio);
    assert_eq!(oa.cameras["side"].data, ob.cameras["side"].data);
    assert_eq!(oa.cameras["wrist"].data, ob.cameras["wrist"].data);
    assert_ne!(a.reset(8).unwrap().proprio, oa.proprio);
    let err = a.step(&Action::new(vec![0.0; 5])).unwrap_err().to_string();
    assert!(err.contains("action has 5 values, expected 4"), "{err}");
    assert!(a.step(&Action::new(vec![f32::NAN, 0.0, 0.0, 0.0])).is_err());
}

#[test]
fn bad_configs_are_refused_with_the_field_named() {
    let bad = [
        (
            "clearance",
            InsertConfig {
                clearance: 0.0,
                ..InsertConfig::default()
            },
        ),
        (
            "insert_depth",
            InsertConfig {
                insert_depth: 0.06,
                ..InsertConfig::default()
            },
        ),
        (
            "start_height",
            InsertConfig {
                start_height: [0.02, 0.1],
                ..InsertConfig::default()
            },
        ),
        (
            "block_half",
            InsertConfig {
                block_half: 0.016,
                ..InsertConfig::default()
            },
        ),
    ];
    for (field, cfg) in bad {
        let err = Insert::new(cfg).err().expect(field).to_string();
        assert!(err.contains(field), "{field}: {err}");
    }
}

/// `clock = true` adds `ticks / time_limit` as a fifth proprio entry (0 at
/// reset, 1 at the truncating step); without it the proprio is the tip's
/// four entries.
#[test]
fn the_clock_counts_ticks_up_to_the_time_limit() {
    assert_eq!(env().observation_spec().proprio_dim, 4);
    let mut env = Insert::new(InsertConfig {
        render: false,
        clock: true,
        time_limit: 4,
        ..InsertConfig::default()
    })
    .unwrap();
    assert_eq!(env.observation_spec().proprio_dim, 5);
    assert_eq!(
        env.observation_spec()
            .proprio_names
            .last()
            .map(String::as_str),
        Some("clock")
    );
    assert_eq!(env.reset(2).unwrap().proprio[4], 0.0);
    for tick in 1..=4u32 {
        // Holding still above the block never inserts, so only the limit ends it.
        let tr = env.step(&Action::new(vec![0.0; 4])).unwrap();
        assert!((tr.observation.proprio[4] - tick as f32 / 4.0).abs() < 1e-6);
        assert_eq!(tr.truncated, tick == 4, "tick {tick}");
    }
    env.reset(2).unwrap();
    assert_eq!(env.observe().proprio[4], 0.0, "a reset restarts the clock");
}
