//! No out-of-bounds command ever reaches the env, whatever the policy or a
//! device produces.

use expo_core::{
    Action, ActionSpec, Env, EnvError, Image, Observation, ObservationSpec, Transition,
};
use expo_hil::safety::Workspace;
use expo_hil::{SafeEnv, Safety, SafetyConfig};
use proptest::prelude::*;

fn spec() -> ActionSpec {
    ActionSpec::symmetric_unit(&["vx", "vy", "vz", "yaw_rate", "grip"])
}

fn cfg() -> SafetyConfig {
    SafetyConfig {
        bounds: vec![
            [-0.8, 0.8],
            [-1.0, 1.0],
            [-0.5, 1.0],
            [-1.0, 1.0],
            [-1.0, 1.0],
        ],
        translation: vec![0, 1, 2],
        max_speed: Some(0.9),
        workspace: Some(Workspace {
            position: [0, 1, 2],
            low: [-0.1, -0.1, 0.0],
            high: [0.1, 0.1, 0.2],
            step_per_unit: 0.015,
        }),
    }
}

const EPS: f32 = 1e-5;

/// Asserts every limit on a command `a` issued at position `pos`.
fn check(a: &[f32], pos: [f32; 3], c: &SafetyConfig) {
    for (i, [l, h]) in c.bounds.iter().enumerate() {
        assert!(
            *l - EPS <= a[i] && a[i] <= *h + EPS,
            "dim {i}: {} not in [{l}, {h}]",
            a[i]
        );
    }
    let norm = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
    assert!(norm <= 0.9 + EPS, "speed {norm}");
    let w = c.workspace.as_ref().unwrap();
    for k in 0..3 {
        let next = pos[k] + a[k] * w.step_per_unit;
        let inside = w.low[k] <= pos[k] && pos[k] <= w.high[k];
        if inside {
            assert!(
                w.low[k] - EPS <= next && next <= w.high[k] + EPS,
                "axis {k}: {} -> {next}",
                pos[k]
            );
        } else {
            // Outside: it may only move back toward the box.
            let before = (pos[k] - pos[k].clamp(w.low[k], w.high[k])).abs();
            let after = (next - next.clamp(w.low[k], w.high[k])).abs();
            assert!(after <= before + EPS, "axis {k} moves further out");
        }
    }
}

fn wild() -> impl Strategy<Value = f32> {
    prop_oneof![
        -2.0f32..2.0,
        Just(f32::NAN),
        Just(f32::INFINITY),
        Just(f32::NEG_INFINITY),
        Just(f32::MAX),
        Just(-1e30f32),
        any::<f32>(),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2000))]

    #[test]
    fn every_command_that_passes_is_within_every_limit(
        action in proptest::collection::vec(wild(), 5),
        pos in proptest::array::uniform3(-0.15f32..0.25),
    ) {
        let c = cfg();
        let mut s = Safety::new(c.clone(), &spec()).unwrap();
        let proprio = [pos[0], pos[1], pos[2], 0.0, 0.0];
        match s.filter(&Action::new(action.clone()), &proprio) {
            Ok(a) => {
                prop_assert!(action.iter().all(|v| v.is_finite()));
                check(a.as_slice(), pos, &c);
            }
            Err(e) => {
                prop_assert!(action.iter().any(|v| !v.is_finite()), "refused finite: {e}");
            }
        }
    }
}

/// Records every action it receives; the tcp follows the commands.
struct Recorder {
    obs_spec: ObservationSpec,
    act_spec: ActionSpec,
    pos: [f32; 3],
    got: Vec<Vec<f32>>,
}

impl Recorder {
    fn obs(&self) -> Observation {
        let mut cameras = std::collections::BTreeMap::new();
        cameras.insert("side".to_string(), Image::black(4, 4));
        Observation {
            cameras,
            proprio: vec![self.pos[0], self.pos[1], self.pos[2], 0.0, 0.0],
        }
    }
}

impl Env for Recorder {
    fn observation_spec(&self) -> &ObservationSpec {
        &self.obs_spec
    }
    fn action_spec(&self) -> &ActionSpec {
        &self.act_spec
    }
    fn control_hz(&self) -> f32 {
        10.0
    }
    fn reset(&mut self, _seed: u64) -> Result<Observation, EnvError> {
        self.pos = [0.0, 0.0, 0.1];
        Ok(self.obs())
    }
    fn step(&mut self, action: &Action) -> Result<Transition, EnvError> {
        let a = action.as_slice();
        self.got.push(a.to_vec());
        for (p, v) in self.pos.iter_mut().zip(a) {
            *p += v * 0.015;
        }
        Ok(Transition {
            observation: self.obs(),
            reward: 0.0,
            terminated: false,
            truncated: false,
            success: false,
        })
    }
}

fn recorder() -> Recorder {
    let obs_spec = ObservationSpec {
        cameras: vec![expo_core::CameraSpec {
            name: "side".into(),
            height: 4,
            width: 4,
        }],
        proprio_dim: 5,
        proprio_names: vec!["x".into(), "y".into(), "z".into(), "yaw".into(), "o".into()],
    };
    Recorder {
        obs_spec,
        act_spec: spec(),
        pos: [0.0; 3],
        got: Vec::new(),
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    #[test]
    fn a_wrapped_env_stays_in_its_box_over_whole_episodes(
        actions in proptest::collection::vec(proptest::collection::vec(wild(), 5), 1..60),
    ) {
        let c = cfg();
        let mut env = SafeEnv::new(recorder(), c.clone()).unwrap();
        env.reset(0).unwrap();
        for a in &actions {
            let pos = {
                let p = &env.inner().pos;
                [p[0], p[1], p[2]]
            };
            let r = env.step(&Action::new(a.clone()));
            prop_assert_eq!(r.is_ok(), a.iter().all(|v| v.is_finite()));
            if r.is_ok() {
                let got = env.inner().got.last().unwrap().clone();
                check(&got, pos, &c);
            }
        }
        let p = env.inner().pos;
        let w = c.workspace.as_ref().unwrap();
        for ((l, h), p) in w.low.iter().zip(&w.high).zip(p) {
            prop_assert!(l - EPS <= p && p <= h + EPS);
        }
    }
}

#[test]
fn clamps_are_counted_and_the_estop_lets_nothing_through() {
    let mut env = SafeEnv::new(recorder(), cfg()).unwrap();
    env.reset(0).unwrap();
    env.step(&Action::new(vec![0.1, 0.0, 0.0, 0.0, 0.0]))
        .unwrap();
    assert_eq!(env.counts().total(), 0);
    env.step(&Action::new(vec![5.0, 0.0, 0.0, 0.0, 0.0]))
        .unwrap();
    let c = env.counts();
    assert_eq!(
        (c.bounds, c.speed),
        (1, 0),
        "0.8 is under the 0.9 speed limit"
    );
    env.step(&Action::new(vec![0.8, 0.8, 0.0, 0.0, 0.0]))
        .unwrap();
    assert_eq!(env.counts().speed, 1);
    env.halt();
    let n = env.inner().got.len();
    let err = env.step(&Action::new(vec![0.0; 5])).unwrap_err();
    assert!(err.to_string().contains("e-stop"), "{err}");
    assert_eq!(env.inner().got.len(), n, "nothing reached the env");
    env.reset(1).unwrap();
    env.step(&Action::new(vec![0.0; 5])).unwrap();
}

#[test]
fn inconsistent_limits_are_refused_with_the_reason() {
    let mut c = cfg();
    c.bounds[0] = [0.2, 0.5];
    let e = Safety::new(c, &spec()).unwrap_err().to_string();
    assert!(e.contains("must allow 0"), "{e}");
    let mut c = cfg();
    c.bounds.pop();
    assert!(Safety::new(c, &spec())
        .unwrap_err()
        .to_string()
        .contains("4 entries"));
    let mut c = cfg();
    c.translation = vec![0, 1];
    assert!(Safety::new(c, &spec()).is_err());
}
