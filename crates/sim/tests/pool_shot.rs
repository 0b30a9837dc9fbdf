//! The pool-shot task: its expert, its success rule and its physics.

use expo_core::{Action, Env, EpisodeKind, EpisodeMeta};
use expo_sim::{expert_episode, pool_success, PoolShot, PoolShotConfig, PoolState, ScriptedExpert};
use rapier3d::glamx::Vec3;

fn env() -> PoolShot {
    PoolShot::new(PoolShotConfig {
        render: false,
        ..PoolShotConfig::default()
    })
    .unwrap()
}

fn meta(seed: u64) -> EpisodeMeta {
    EpisodeMeta {
        id: seed,
        task: "pool-shot".into(),
        kind: EpisodeKind::Demonstration,
        seed,
        actor: None,
    }
}

/// With the demonstrations' noise (0.1), the human's (0.05) and none. (With
/// balls allowed to sleep, as rapier's default is, the cue passed through
/// the resting white ball and this scored 0 of 50: every shot a foul.)
#[test]
fn the_expert_pockets_the_black_ball_from_at_least_95_of_50_starts() {
    for noise in [0.0, 0.05, 0.1] {
        let mut env = env();
        let mut wins = 0;
        let mut lengths = Vec::new();
        let mut fails = Vec::new();
        for seed in 0..50 {
            let mut expert = ScriptedExpert::new(noise, seed).unwrap();
            let ep = expert_episode(&mut env, &mut expert, meta(seed)).unwrap();
            if ep.success() {
                wins += 1;
            } else {
                fails.push((seed, *env.state()));
            }
            lengths.push(ep.steps.len());
        }
        let mean = lengths.iter().sum::<usize>() as f32 / 50.0;
        eprintln!("noise {noise}: {wins}/50 pocketed, {mean:.1} ticks on average");
        for f in fails.iter().take(5) {
            eprintln!("  failed {f:?}");
        }
        assert!(wins >= 48, "noise {noise}: the expert pocketed {wins}/50");
    }
}

/// Within 4 cm of the white ball the expert's cue moves at no less than
/// half the stroke speed, towards the ball: it strokes from its run-up
/// rather than stopping at the set-up point and starting again. (The expert
/// before 2026-12-21 crept the last 2 cm to the set-up point at a few
/// mm/s, then stepped up to the stroke; the policies imitating it blurred
/// that into a slow push that nudged the ball off the line. It fails this.)
#[test]
fn the_expert_strokes_through_without_stopping_near_the_ball() {
    use expo_sim::ScriptedTask;
    let mut env = env();
    let (r, max_speed) = (env.config().ball_radius, env.config().max_speed);
    let mut near_ticks = 0;
    for seed in 0..20 {
        env.reset(seed).unwrap();
        for tick in 0..env.config().time_limit {
            let s = *env.state();
            if s.shot {
                break;
            }
            let action = env.expert_plan().action;
            let gap = (s.cue_tip() - s.white).length() - r;
            if gap < 0.04 {
                near_ticks += 1;
                let toward = (Vec3::new(action[0], action[1], 0.0) * max_speed).dot(s.cue_dir());
                assert!(
                    toward >= 0.5 * env.stroke_speed(),
                    "seed {seed} tick {tick}: the cue {:.1} cm from the ball moves at {toward:.3} m/s, \
                     the stroke's speed is {:.3}",
                    gap * 100.0,
                    env.stroke_speed()
                );
            }
            env.step(&Action::new(action)).unwrap();
        }
        assert!(env.state().shot, "seed {seed}: the expert took no shot");
    }
    assert!(near_ticks >= 20, "only {near_ticks} ticks near the ball");
}

fn act(vx: f32, vy: f32, yaw: f32) -> Action {
    Action::new(vec![vx, vy, yaw])
}

/// Strokes the cue along its own heading at `speed` (action units) for
/// `ticks`, then waits until the episode ends; returns the last transition.
fn stroke(env: &mut PoolShot, speed: f32, ticks: u32) -> expo_core::Transition {
    let d = env.state().cue_dir();
    let mut last = None;
    for tick in 0..200 {
        let a = if tick < ticks {
            act(d.x * speed, d.y * speed, 0.0)
        } else {
            act(0.0, 0.0, 0.0)
        };
        let t = env.step(&a).unwrap();
        let done = t.terminated || t.truncated;
        last = Some(t);
        if done {
            break;
        }
    }
    last.unwrap()
}

/// The cue square behind the white ball on the expert's aiming line.
fn set_up(env: &mut PoolShot, seed: u64) {
    env.reset(seed).unwrap();
    let (setup, dir) = env.aim();
    let s = *env.state();
    env.set_state(PoolState {
        grip: setup,
        yaw: dir.y.atan2(dir.x),
        ..s
    });
}

/// The expert's strokes (with the human's noise, 0.05) are never off
/// course; a cue set up square behind the ball but turned 0.1 rad, or moved
/// 1 cm across the line, is off course there, not where the cue is still
/// well back from the ball, and a stroke from it misses: where the person
/// watching steps in is where the shot would fail.
#[test]
fn the_cue_closing_on_the_ball_off_the_aiming_line_is_off_course() {
    use expo_sim::ScriptedTask;
    let mut env = env();
    let mut near = 0;
    for seed in 0..20 {
        env.reset(seed).unwrap();
        let mut expert = ScriptedExpert::new(0.05, seed).unwrap();
        for tick in 0..env.config().time_limit {
            assert!(
                !env.off_course(),
                "seed {seed} tick {tick}: the expert's own stroke is off course"
            );
            let s = *env.state();
            near += ((s.cue_tip() - s.white).length() < 0.06) as u32;
            let t = env.step(&expert.act(&env)).unwrap();
            if t.terminated || t.truncated {
                break;
            }
        }
    }
    assert!(
        near >= 20,
        "the expert's cue came near the ball only {near} times"
    );
    for (yaw, across) in [(0.1, 0.0), (-0.1, 0.0), (0.0, 0.01), (0.0, -0.01)] {
        set_up(&mut env, 3);
        let (_, dir) = env.aim();
        let side = Vec3::new(-dir.y, dir.x, 0.0);
        let s = *env.state();
        let aimed = PoolState {
            grip: s.grip + side * across,
            yaw: s.yaw + yaw,
            ..s
        };
        env.set_state(PoolState {
            grip: aimed.grip - aimed.cue_dir() * 0.05,
            ..aimed
        });
        assert!(
            !env.off_course(),
            "yaw {yaw} across {across}: off course 5 cm further back"
        );
        env.set_state(aimed);
        assert!(
            env.off_course(),
            "yaw {yaw} across {across}: not off course"
        );
        let t = stroke(&mut env, 0.7, 4);
        assert!(
            !t.success,
            "yaw {yaw} across {across}: the stroke pocketed the black ball"
        );
    }
    set_up(&mut env, 3);
    assert!(!env.off_course(), "square on the line, yet off course");
}

#[test]
fn the_success_rule_fails_a_foul_a_pocketed_white_and_a_short_shot() {
    let base = PoolState {
        grip: Vec3::ZERO,
        yaw: 0.0,
        white: Vec3::ZERO,
        black: Vec3::ZERO,
        white_pocketed: false,
        black_pocketed: true,
        struck: true,
        shot: true,
        foul: false,
    };
    assert!(pool_success(&base));
    assert!(!pool_success(&PoolState { foul: true, ..base }));
    assert!(!pool_success(&PoolState {
        white_pocketed: true,
        ..base
    }));
    assert!(!pool_success(&PoolState {
        black_pocketed: false,
        ..base
    }));
    // In the physics: a stroke far too soft (a fifth of the expert's speed)
    // leaves the black ball short.
    let mut env = env();
    set_up(&mut env, 5);
    let v = env.stroke_speed() / env.config().max_speed;
    let t = stroke(&mut env, 0.2 * v, 12);
    let s = *env.state();
    assert!(t.terminated && !t.success, "{s:?}");
    assert!(s.shot && !s.black_pocketed, "{s:?}");
    // The expert's speed from the same set-up pockets it.
    set_up(&mut env, 5);
    let t = stroke(&mut env, v, 3);
    assert!(t.success, "{:?}", env.state());
}

#[test]
fn the_cue_on_the_black_ball_is_a_foul_that_ends_the_episode() {
    let mut env = env();
    env.reset(2).unwrap();
    let s = *env.state();
    // The cue's tip 3 cm from the black ball, square to the line from the
    // white ball (so the white ball is not in its way), pointing at it.
    let line = (s.black - s.white).normalize();
    let dir = Vec3::new(-line.y, line.x, 0.0);
    let tip_at = s.black - dir * (env.config().ball_radius + 0.03);
    env.set_state(PoolState {
        grip: tip_at - dir * 0.08,
        yaw: dir.y.atan2(dir.x),
        ..s
    });
    let t = stroke(&mut env, 0.6, 3);
    assert!(env.state().foul, "{:?}", env.state());
    assert!(t.terminated && !t.success);
}

#[test]
fn a_ball_faster_than_pocket_speed_rattles_out() {
    // The expert's stroke sends the black ball in at about half of
    // pocket_speed; with pocket_speed a quarter as high, it runs on.
    for (pocket_speed, pockets) in [(0.6, true), (0.15, false)] {
        let mut env = PoolShot::new(PoolShotConfig {
            render: false,
            pocket_speed,
            ..PoolShotConfig::default()
        })
        .unwrap();
        set_up(&mut env, 7);
        // The default's stroke (its speed is worked out for pocket_speed 0.6).
        let speed = {
            let mut default = PoolShot::new(PoolShotConfig {
                render: false,
                ..PoolShotConfig::default()
            })
            .unwrap();
            set_up(&mut default, 7);
            default.stroke_speed() / default.config().max_speed
        };
        let t = stroke(&mut env, speed, 3);
        let s = *env.state();
        assert_eq!(
            s.black_pocketed, pockets,
            "pocket_speed {pocket_speed}: {s:?}"
        );
        assert_eq!(t.success, pockets);
    }
}

#[test]
fn seeded_resets_repeat_and_put_the_black_ball_on_its_line() {
    let mut env = env();
    let c = env.config().clone();
    let mut seen = Vec::new();
    for seed in 0..20 {
        env.reset(seed).unwrap();
        let b = env.state().black;
        let (dx, dy) = (b.x - c.black_line_mid[0], b.y - c.black_line_mid[1]);
        let along = dx * c.black_line_dir[0] + dy * c.black_line_dir[1];
        let off = (dx - along * c.black_line_dir[0]).hypot(dy - along * c.black_line_dir[1]);
        assert!(off < 1e-5 && along.abs() <= c.black_line_half, "{b:?}");
        seen.push(along);
    }
    env.reset(4).unwrap();
    let again = env.state().black;
    env.reset(4).unwrap();
    assert_eq!(env.state().black, again);
    let spread = seen.iter().cloned().fold(f32::MIN, f32::max)
        - seen.iter().cloned().fold(f32::MAX, f32::min);
    assert!(spread > c.black_line_half, "starts vary: {seen:?}");
}

/// `clock = true` adds `ticks / time_limit` as a fourth proprio entry: 0 at
/// reset, one step of 1/limit per tick, 1 at the truncating step. Without
/// it the proprio stays the three grip entries.
#[test]
fn the_clock_counts_ticks_up_to_the_time_limit() {
    let plain = env();
    assert_eq!(plain.observation_spec().proprio_dim, 3);
    let mut env = PoolShot::new(PoolShotConfig {
        render: false,
        clock: true,
        time_limit: 5,
        ..PoolShotConfig::default()
    })
    .unwrap();
    let spec = env.observation_spec().clone();
    assert_eq!(spec.proprio_dim, 4);
    assert_eq!(spec.proprio_names.last().map(String::as_str), Some("clock"));
    let obs = env.reset(3).unwrap();
    assert_eq!(obs.proprio.len(), 4);
    assert_eq!(obs.proprio[3], 0.0);
    for tick in 1..=5u32 {
        // Standing still never takes the shot, so only the limit ends it.
        let tr = env.step(&act(0.0, 0.0, 0.0)).unwrap();
        assert!((tr.observation.proprio[3] - tick as f32 / 5.0).abs() < 1e-6);
        assert_eq!(tr.truncated, tick == 5, "tick {tick}");
    }
    env.reset(3).unwrap();
    assert_eq!(env.observe().proprio[3], 0.0, "a reset restarts the clock");
}
