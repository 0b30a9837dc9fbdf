//! The actor's intervention semantics, driven by a scripted device against
//! a recording link: override inside and across chunks, hand-back that
//! finishes or replans, labels, discard, e-stop, clamps.

use expo_algos::expo_ft::Decision;
use expo_core::{Observation, Source, StepRecord};
use expo_hil::{Device, DeviceInput, HilError, Label, SafetyConfig, World};
use expo_learner::actor::{
    ActorConfig, EpisodeEnd, EpisodeOutcome, EpisodeTicket, Link, Release, SimActor,
};
use expo_learner::LearnerError;
use expo_sim::{CubePick, CubePickConfig};

const C: usize = 4;

/// Plays a fixed input per tick (then nothing).
struct Scripted {
    ticks: Vec<DeviceInput>,
    at: usize,
}

impl Device for Scripted {
    fn name(&self) -> &str {
        "scripted"
    }
    fn tick(&mut self, _w: &World<'_>) -> Result<DeviceInput, HilError> {
        let i = self.ticks.get(self.at).cloned().unwrap_or_default();
        self.at += 1;
        Ok(i)
    }
}

#[derive(Default)]
struct Recorder {
    /// Steps recorded before each decision.
    decided_at: Vec<usize>,
    steps: Vec<StepRecord>,
    end: Option<EpisodeEnd>,
    discarded: bool,
}

impl Link for Recorder {
    fn begin_episode(
        &mut self,
        seed_of: &dyn Fn(u64) -> u64,
    ) -> Result<EpisodeTicket, LearnerError> {
        Ok(EpisodeTicket {
            index: 0,
            seed: seed_of(0),
            online_steps: 0,
            replan: C,
            recent_episodes: 0,
            recent_failures: 0,
            human_steps: 0,
        })
    }
    fn decide(&mut self, _obs: &Observation) -> Result<Decision, LearnerError> {
        self.decided_at.push(self.steps.len());
        Ok(Decision {
            chunk: vec![0.5; C * 5],
            edited: false,
            q: 0.0,
        })
    }
    fn record(&mut self, step: StepRecord) -> Result<(), LearnerError> {
        self.steps.push(step);
        Ok(())
    }
    fn end_episode(&mut self, end: EpisodeEnd) -> Result<(), LearnerError> {
        self.end = Some(end);
        Ok(())
    }
    fn discard_episode(&mut self) -> Result<(), LearnerError> {
        self.discarded = true;
        Ok(())
    }
}

fn env() -> CubePick {
    CubePick::new(CubePickConfig {
        image_size: 16,
        time_limit: 24,
        ..CubePickConfig::default()
    })
    .unwrap()
}

fn human(x: f32) -> DeviceInput {
    DeviceInput {
        engaged: true,
        twist: [x, 0.0, 0.0, 0.0, 0.0, 0.0],
        gripper: -1.0,
        ..DeviceInput::default()
    }
}

/// Runs one episode with `inputs` (one per tick).
fn episode(inputs: Vec<DeviceInput>, cfg: ActorConfig) -> (Recorder, EpisodeOutcome) {
    let device = Box::new(Scripted {
        ticks: inputs,
        at: 0,
    });
    let mut actor = SimActor::new(env(), &cfg, device, 3).unwrap();
    let mut link = Recorder::default();
    let out = actor.run_episode(&mut link).unwrap();
    (link, out)
}

fn sources(r: &Recorder) -> Vec<Source> {
    r.steps.iter().map(|s| s.source).collect()
}

#[test]
fn an_engaged_device_overrides_steps_inside_a_chunk() {
    let idle = DeviceInput::default;
    let finish = ActorConfig {
        release: Release::Finish,
        ..ActorConfig::default()
    };
    let (r, out) = episode(vec![idle(), human(0.2), human(-0.3), idle()], finish);
    assert_eq!(out, EpisodeOutcome::Stored);
    assert_eq!(
        &sources(&r)[..4],
        &[Source::Policy, Source::Human, Source::Human, Source::Policy]
    );
    // The device's twist mapped to cube-pick's [vx, vy, vz, yaw, grip].
    assert_eq!(r.steps[1].action.as_slice(), &[0.2, 0.0, 0.0, 0.0, -1.0]);
    assert_eq!(r.steps[2].action.as_slice(), &[-0.3, 0.0, 0.0, 0.0, -1.0]);
    assert_eq!(r.steps[3].action.as_slice(), &[0.5; 5]);
    // Finishing the chunk at hand-back: a decision every C steps.
    assert!(
        r.decided_at.iter().all(|k| k % C == 0),
        "{:?}",
        r.decided_at
    );
}

#[test]
fn hand_back_across_chunks_finishes_or_replans_as_configured() {
    let idle = DeviceInput::default;
    // Engaged from tick 3 to tick 5, handed back at tick 6 (inside chunk 2).
    let inputs = vec![
        idle(),
        idle(),
        idle(),
        human(0.1),
        human(0.1),
        human(0.1),
        idle(),
    ];
    assert_eq!(
        ActorConfig::default().release,
        Release::Replan,
        "the authors' hand-back is the default"
    );
    let finish = ActorConfig {
        release: Release::Finish,
        ..ActorConfig::default()
    };
    let (finish, _) = episode(inputs.clone(), finish);
    assert_eq!(
        &sources(&finish)[2..7],
        &[
            Source::Policy,
            Source::Human,
            Source::Human,
            Source::Human,
            Source::Policy
        ]
    );
    assert_eq!(&finish.decided_at[..3], &[0, 4, 8]);
    let replan = ActorConfig {
        release: Release::Replan,
        ..ActorConfig::default()
    };
    let (r, _) = episode(inputs, replan);
    assert_eq!(&sources(&r)[2..7], &sources(&finish)[2..7]);
    // The hand-back at tick 6 asks for a new chunk at once.
    assert_eq!(&r.decided_at[..3], &[0, 4, 6], "{:?}", r.decided_at);
    assert_eq!(r.steps[6].action.as_slice(), &[0.5; 5]);
}

#[test]
fn labels_end_the_episode_on_their_tick_overriding_the_env() {
    let idle = DeviceInput::default;
    let success = DeviceInput {
        label: Some(Label::Success),
        ..DeviceInput::default()
    };
    let (r, out) = episode(vec![idle(), idle(), success], ActorConfig::default());
    assert_eq!(out, EpisodeOutcome::Stored);
    assert_eq!(r.steps.len(), 3);
    let last = r.steps.last().unwrap();
    assert!(last.terminated && last.success && last.reward == 1.0);
    assert!(r.end.as_ref().unwrap().stats.labelled);
    let failure = DeviceInput {
        label: Some(Label::Failure),
        ..DeviceInput::default()
    };
    let (r, _) = episode(vec![idle(), failure], ActorConfig::default());
    let last = r.steps.last().unwrap();
    assert_eq!(r.steps.len(), 2);
    assert!(last.terminated && !last.success && last.reward == 0.0);
}

#[test]
fn discard_and_estop_stop_the_episode_at_once() {
    let idle = DeviceInput::default;
    let discard = DeviceInput {
        label: Some(Label::Discard),
        ..DeviceInput::default()
    };
    let (r, out) = episode(vec![idle(), idle(), discard], ActorConfig::default());
    assert_eq!(out, EpisodeOutcome::Discarded);
    assert!(r.discarded && r.end.is_none());
    let estop = DeviceInput {
        estop: true,
        ..DeviceInput::default()
    };
    let (r, out) = episode(
        vec![idle(), idle(), idle(), estop.clone()],
        ActorConfig::default(),
    );
    assert_eq!(out, EpisodeOutcome::EStopped);
    assert_eq!(r.steps.len(), 3, "nothing executed from the e-stop tick on");
    let end = r.end.unwrap();
    assert!(end.stats.estop);
    assert!(
        !r.steps.last().unwrap().terminated,
        "stored as cut short, not as an outcome"
    );
    // An e-stop before any step: nothing to keep.
    let (r, out) = episode(vec![estop], ActorConfig::default());
    assert_eq!(out, EpisodeOutcome::EStopped);
    assert!(r.discarded && r.steps.is_empty());
}

#[test]
fn clamped_actions_are_what_is_recorded_and_counted() {
    let cfg = ActorConfig {
        safety: SafetyConfig {
            bounds: vec![[-0.3, 0.3]; 5],
            ..SafetyConfig::default()
        },
        ..ActorConfig::default()
    };
    let (r, _) = episode(vec![human(0.9)], cfg);
    assert_eq!(r.steps[0].action.as_slice(), &[0.3, 0.0, 0.0, 0.0, -0.3]);
    assert!(r
        .steps
        .iter()
        .all(|s| s.action.as_slice().iter().all(|v| v.abs() <= 0.3)));
    let end = r.end.unwrap();
    assert_eq!(
        end.stats.clamps,
        r.steps.len() as u64,
        "every step was clamped"
    );
}
