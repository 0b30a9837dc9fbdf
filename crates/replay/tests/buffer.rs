//! The replay buffer: chunk assembly (hand-computed returns, padding,
//! interventions), sampling, refusals and persistence through the store.
//!
//! Episodes here have one 16x16 camera, proprio_dim 2 and action_dim 2. Step
//! `t` observes `obs(t)` and executes `[t/10, -t/10]`; every final
//! observation is `obs(200)`. Exact float comparisons only touch values that
//! are exactly representable or computed the same way (`t as f32 / 10.0` is
//! the correctly rounded `0.t`); returns are compared to 1e-6.

use std::collections::BTreeMap;

use expo_core::{
    Action, ActionSpec, CameraSpec, Episode, EpisodeKind, EpisodeMeta, Image, Observation,
    ObservationSpec, Source, StepRecord,
};
use expo_replay::{
    BufferError, ChunkSpec, ChunkStart, EpisodeProblem, EpisodeStore, ReplayBuffer, SampleFrom,
    StoreError, StoreHeader, Takeover, Timeout,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn header() -> StoreHeader {
    StoreHeader::new(
        "test",
        ObservationSpec {
            cameras: vec![CameraSpec::new("side", 16, 16).unwrap()],
            proprio_dim: 2,
            proprio_names: vec!["a".into(), "b".into()],
        },
        ActionSpec::symmetric_unit(&["x", "y"]),
    )
}

fn obs(k: u8) -> Observation {
    let mut cameras = BTreeMap::new();
    let data = (0..16 * 16 * 3)
        .map(|i| (i as u8).wrapping_add(k))
        .collect();
    cameras.insert("side".into(), Image::new(16, 16, data).unwrap());
    Observation {
        cameras,
        proprio: vec![k as f32, -(k as f32) * 0.5],
    }
}

fn action(t: usize) -> Action {
    Action::new(vec![t as f32 / 10.0, -(t as f32) / 10.0])
}

/// How an episode's last step ends it.
#[derive(Clone, Copy)]
enum Ending {
    /// Task success: reward 1, terminated, success.
    Success,
    /// Time limit: truncated, no reward.
    TimeLimit,
}

/// `len` policy steps (demonstration steps for a demonstration), reward 0
/// except as `ending` says.
fn episode(id: u64, kind: EpisodeKind, len: usize, ending: Ending) -> Episode {
    let source = match kind {
        EpisodeKind::Demonstration => Source::Demonstration,
        _ => Source::Policy,
    };
    let steps = (0..len)
        .map(|t| {
            let last = t + 1 == len;
            let success = last && matches!(ending, Ending::Success);
            StepRecord {
                observation: obs(t as u8),
                action: action(t),
                source,
                reward: if success { 1.0 } else { 0.0 },
                terminated: success,
                truncated: last && matches!(ending, Ending::TimeLimit),
                success,
            }
        })
        .collect();
    Episode {
        meta: EpisodeMeta {
            id,
            task: "test".into(),
            kind,
            seed: 40 + id,
            actor: None,
        },
        steps,
        final_observation: obs(200),
    }
}

fn online(id: u64, len: usize, ending: Ending) -> Episode {
    episode(id, EpisodeKind::Online, len, ending)
}

fn spec(chunk_len: usize, horizon: usize, n_step: usize) -> ChunkSpec {
    ChunkSpec {
        chunk_len,
        horizon,
        gamma: 0.9,
        n_step,
        timeout: Timeout::Bootstrap,
        takeover: Takeover::Bootstrap,
    }
}

fn buffer_of(episodes: Vec<Episode>) -> ReplayBuffer {
    let mut buffer = ReplayBuffer::in_memory();
    for e in episodes {
        buffer.insert(e).unwrap();
    }
    buffer
}

fn start(episode: usize, t: usize) -> ChunkStart {
    ChunkStart { episode, t }
}

fn assert_close(got: f32, expected: f32, what: &str) {
    assert!(
        (got - expected).abs() < 1e-6,
        "{what}: got {got}, expected {expected}"
    );
}

// ---- chunk assembly -------------------------------------------------------

#[test]
fn a_chunk_inside_the_episode_holds_four_actions_and_bootstraps_from_step_t_plus_4() {
    let buffer = buffer_of(vec![online(0, 10, Ending::Success)]);
    let c = buffer.chunk(start(0, 2), &spec(4, 4, 1)).unwrap();
    assert_eq!(c.observation, &obs(2));
    assert_eq!(c.actions, vec![0.2, -0.2, 0.3, -0.3, 0.4, -0.4, 0.5, -0.5]);
    assert_eq!(c.valid, 4);
    assert_eq!(c.reward, 0.0);
    assert_close(c.discount, 0.6561, "discount 0.9^4");
    assert!(!c.done);
    assert_eq!(c.next_observation, &obs(6));
    assert_eq!(c.kind, EpisodeKind::Online);
}

#[test]
fn a_chunk_at_the_terminal_end_pads_with_the_last_action_and_is_done() {
    // 10 steps, reward 1 at the terminated step 9; start 7 covers 7, 8, 9.
    let buffer = buffer_of(vec![online(0, 10, Ending::Success)]);
    let c = buffer.chunk(start(0, 7), &spec(4, 4, 1)).unwrap();
    assert_eq!(c.observation, &obs(7));
    assert_eq!(c.actions, vec![0.7, -0.7, 0.8, -0.8, 0.9, -0.9, 0.9, -0.9]);
    assert_eq!(c.valid, 3);
    assert_close(c.reward, 0.81, "reward 0.9^2 * 1");
    assert_close(c.discount, 0.729, "discount 0.9^3");
    assert!(c.done);
    assert_eq!(c.next_observation, &obs(200), "the final observation");

    // Start 6 ends exactly at the episode's end: no padding, reward at k = 3.
    let c = buffer.chunk(start(0, 6), &spec(4, 4, 1)).unwrap();
    assert_eq!(c.valid, 4);
    assert_eq!(c.actions, vec![0.6, -0.6, 0.7, -0.7, 0.8, -0.8, 0.9, -0.9]);
    assert_close(c.reward, 0.729, "reward 0.9^3 * 1");
    assert_close(c.discount, 0.6561, "discount 0.9^4");
    assert!(c.done);
    assert_eq!(c.next_observation, &obs(200));
}

#[test]
fn a_truncated_episode_is_not_done_and_bootstraps_from_its_final_observation() {
    let mut e = online(0, 10, Ending::TimeLimit);
    for step in &mut e.steps {
        step.reward = 1.0; // so the sum over several steps shows
    }
    let buffer = buffer_of(vec![e]);
    let c = buffer.chunk(start(0, 7), &spec(4, 4, 1)).unwrap();
    assert!(!c.done);
    assert_eq!(c.valid, 3);
    assert_close(c.reward, 2.71, "1 + 0.9 + 0.81");
    assert_close(c.discount, 0.729, "discount 0.9^3");
    assert_eq!(c.next_observation, &obs(200));
}

#[test]
fn with_terminal_timeouts_a_time_limit_ends_the_return_and_nothing_else_changes() {
    let mut e = online(0, 10, Ending::TimeLimit);
    for step in &mut e.steps {
        step.reward = 1.0;
    }
    let buffer = buffer_of(vec![e]);
    let terminal = ChunkSpec {
        timeout: Timeout::Terminal,
        ..spec(4, 4, 1)
    };
    let c = buffer.chunk(start(0, 7), &terminal).unwrap();
    assert!(c.done, "the time-limit step is summed: no bootstrap");
    assert_eq!(c.valid, 3);
    assert_close(c.reward, 2.71, "1 + 0.9 + 0.81");
    assert_eq!(c.next_observation, &obs(200));
    // A chunk that does not reach the time limit still bootstraps, as does
    // an episode that stopped without the flag (an actor that vanished).
    let early = buffer.chunk(start(0, 2), &terminal).unwrap();
    assert!(!early.done);
    assert_eq!(early.next_observation, &obs(6));
    let mut cut = online(1, 5, Ending::TimeLimit);
    cut.steps[4].truncated = false;
    let buffer = buffer_of(vec![cut]);
    assert!(!buffer.chunk(start(0, 3), &terminal).unwrap().done);
    // The spec's old serialised form (no `timeout`) reads as bootstrap.
    let old: ChunkSpec =
        serde_json::from_str(r#"{"chunk_len":4,"horizon":8,"gamma":0.99,"n_step":1}"#).unwrap();
    assert_eq!(old.timeout, Timeout::Bootstrap);
}

#[test]
fn an_episode_that_just_stops_is_treated_like_a_truncated_one() {
    let mut e = online(0, 5, Ending::TimeLimit);
    e.steps[4].truncated = false; // the recorder stopped without a flag
    let buffer = buffer_of(vec![e]);
    let c = buffer.chunk(start(0, 3), &spec(4, 4, 1)).unwrap();
    assert!(!c.done);
    assert_close(c.discount, 0.81, "discount 0.9^2");
    assert_eq!(c.next_observation, &obs(200));
}

#[test]
fn a_chunk_across_an_intervention_holds_the_executed_human_actions() {
    let mut e = online(0, 10, Ending::Success);
    e.steps[2].action = Action::new(vec![-1.0, 1.0]);
    e.steps[2].source = Source::Human;
    e.steps[3].action = Action::new(vec![-0.5, 0.5]);
    e.steps[3].source = Source::Human;
    let buffer = buffer_of(vec![e]);
    let s = spec(4, 4, 1);

    let c = buffer.chunk(start(0, 1), &s).unwrap();
    assert_eq!(c.actions, vec![0.1, -0.1, -1.0, 1.0, -0.5, 0.5, 0.4, -0.4]);
    assert!(c.any_human);
    // The human's last step is the chunk's first.
    assert!(buffer.chunk(start(0, 3), &s).unwrap().any_human);
    // Only policy steps: 4..8, and 5..9 at the end (padding included).
    assert!(!buffer.chunk(start(0, 4), &s).unwrap().any_human);
    assert!(!buffer.chunk(start(0, 7), &s).unwrap().any_human);
    // A human step inside the base horizon but outside the executed chunk.
    assert!(!buffer.chunk(start(0, 0), &spec(2, 6, 1)).unwrap().any_human);
}

#[test]
fn with_terminal_takeovers_a_policy_chunk_ends_before_the_humans_first_step() {
    let mut e = online(0, 10, Ending::Success);
    for step in &mut e.steps {
        step.reward = 1.0;
    }
    for t in [3, 4] {
        e.steps[t].action = Action::new(vec![-1.0, 1.0]);
        e.steps[t].source = Source::Human;
    }
    let buffer = buffer_of(vec![e]);
    let terminal = ChunkSpec {
        takeover: Takeover::Terminal,
        ..spec(4, 6, 1)
    };
    // Policy steps 1 and 2, then the human: done after the policy's two,
    // with its own actions (the last one repeated), never the human's.
    let c = buffer.chunk(start(0, 1), &terminal).unwrap();
    assert!(c.done && !c.any_human);
    assert_eq!(c.valid, 2);
    assert_eq!(c.actions, vec![0.1, -0.1, 0.2, -0.2, 0.2, -0.2, 0.2, -0.2]);
    assert_close(c.reward, 1.9, "1 + 0.9");
    assert_eq!(c.next_observation, &obs(3));
    // The base policy's target is still what was executed.
    assert_eq!(&c.base_actions[4..8], &[-1.0, 1.0, -1.0, 1.0]);
    // The same chunk bootstraps through the takeover by default.
    let b = buffer.chunk(start(0, 1), &spec(4, 6, 1)).unwrap();
    assert!(!b.done && b.any_human && b.valid == 4);
    assert_close(b.reward, 3.439, "four steps");
    // Chunks that start at the human's step, or after the takeover, are
    // the same either way.
    for t in [3, 5] {
        let (a, b) = (
            buffer.chunk(start(0, t), &terminal).unwrap(),
            buffer.chunk(start(0, t), &spec(4, 6, 1)).unwrap(),
        );
        assert_eq!(a, b, "start {t}");
        assert!(!a.done, "start {t}");
    }
    // The spec's old serialised form (no `takeover`) reads as bootstrap.
    let old: ChunkSpec =
        serde_json::from_str(r#"{"chunk_len":4,"horizon":8,"gamma":0.99,"n_step":1}"#).unwrap();
    assert_eq!(old.takeover, Takeover::Bootstrap);
}

#[test]
fn unrescued_successes_drop_the_policys_steps_before_the_last_takeover() {
    let mut rescued = online(0, 10, Ending::Success);
    for t in [1, 4, 5] {
        rescued.steps[t].source = Source::Human;
    }
    let f = SampleFrom::SuccessfulUnrescued;
    // The first human step alone, then the last segment to the end; the
    // policy's steps 0, 2 and 3 (before a takeover) are left out.
    assert_eq!(f.segments(&rescued), vec![(1, 1), (4, 6)]);
    assert_eq!(SampleFrom::SuccessfulOnly.segments(&rescued), vec![(0, 10)]);
    let own = online(1, 6, Ending::Success);
    assert_eq!(f.segments(&own), vec![(0, 6)]);
    let demo = episode(2, EpisodeKind::Demonstration, 5, Ending::Success);
    assert_eq!(f.segments(&demo), vec![(0, 5)]);
    let mut failed = online(3, 8, Ending::TimeLimit);
    failed.steps[2].source = Source::Human;
    assert!(f.segments(&failed).is_empty());
    // The buffer samples from exactly those steps.
    let buffer = buffer_of(vec![rescued, own, failed, demo]);
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    for start in buffer.sample_starts(200, f, &mut rng).unwrap() {
        assert!(
            !(start.episode == 0 && [0, 2, 3].contains(&start.t)) && start.episode != 2,
            "{start:?}"
        );
    }
}

#[test]
fn two_step_returns_cover_two_chunks() {
    let mut ones = online(0, 10, Ending::TimeLimit);
    for step in &mut ones.steps {
        step.reward = 1.0;
    }
    let buffer = buffer_of(vec![ones, online(1, 10, Ending::Success)]);
    let two = spec(2, 2, 2); // L = 4

    let c = buffer.chunk(start(0, 1), &two).unwrap();
    assert_eq!(c.actions, vec![0.1, -0.1, 0.2, -0.2], "only C actions");
    assert_eq!(c.valid, 2);
    assert_close(c.reward, 3.439, "1 + 0.9 + 0.81 + 0.729");
    assert_close(c.discount, 0.6561, "discount 0.9^4");
    assert!(!c.done);
    assert_eq!(c.next_observation, &obs(5), "s_{{t + 2C}}");

    // One-step for contrast: s_{t + C} and two rewards.
    let c = buffer.chunk(start(0, 1), &spec(2, 2, 1)).unwrap();
    assert_close(c.reward, 1.9, "1 + 0.9");
    assert_eq!(c.next_observation, &obs(3));

    // Near the terminal end the return is cut at the terminated step 9.
    let c = buffer.chunk(start(1, 7), &two).unwrap();
    assert_close(c.reward, 0.81, "reward 0.9^2 * 1");
    assert_close(c.discount, 0.729, "discount 0.9^3");
    assert!(c.done);
    assert_eq!(c.next_observation, &obs(200));
    assert_eq!(c.actions, vec![0.7, -0.7, 0.8, -0.8]);
}

#[test]
fn base_actions_cover_the_horizon_and_pad_near_the_end() {
    let buffer = buffer_of(vec![online(0, 10, Ending::Success)]);
    let s = spec(4, 6, 1);

    let c = buffer.chunk(start(0, 2), &s).unwrap();
    assert_eq!(
        c.base_actions,
        vec![0.2, -0.2, 0.3, -0.3, 0.4, -0.4, 0.5, -0.5, 0.6, -0.6, 0.7, -0.7]
    );
    assert_eq!(c.base_valid, 6);

    let c = buffer.chunk(start(0, 6), &s).unwrap();
    assert_eq!(
        c.base_actions,
        vec![0.6, -0.6, 0.7, -0.7, 0.8, -0.8, 0.9, -0.9, 0.9, -0.9, 0.9, -0.9]
    );
    assert_eq!(c.base_valid, 4);
    assert_eq!(c.actions, vec![0.6, -0.6, 0.7, -0.7, 0.8, -0.8, 0.9, -0.9]);
    assert_eq!(c.valid, 4);

    let c = buffer.chunk(start(0, 9), &s).unwrap();
    assert_eq!(c.base_actions, [0.9, -0.9].repeat(6));
    assert_eq!(c.base_valid, 1);
    assert_eq!(c.valid, 1);
}

#[test]
fn invalid_chunk_specs_and_starts_are_refused_with_the_reason() {
    let buffer = buffer_of(vec![online(0, 10, Ending::Success)]);
    let at = start(0, 0);
    let err = |s: ChunkSpec| buffer.chunk(at, &s).unwrap_err();

    let e = err(spec(0, 4, 1));
    assert!(matches!(e, BufferError::ZeroChunkLen), "{e}");
    let e = err(spec(4, 3, 1));
    assert!(matches!(e, BufferError::HorizonTooShort { .. }), "{e}");
    assert!(e.to_string().contains("horizon 3 < chunk_len 4"), "{e}");
    let e = err(spec(4, 4, 0));
    assert!(matches!(e, BufferError::ZeroNStep), "{e}");
    for gamma in [0.0, -0.5, 1.5, f32::NAN] {
        let e = err(ChunkSpec {
            gamma,
            ..spec(4, 4, 1)
        });
        assert!(matches!(e, BufferError::BadGamma { .. }), "{gamma}: {e}");
        assert!(e.to_string().contains("(0, 1]"), "{e}");
    }
    let undiscounted = ChunkSpec {
        gamma: 1.0,
        ..spec(4, 4, 1)
    };
    let c = buffer.chunk(start(0, 7), &undiscounted).unwrap();
    assert_eq!((c.reward, c.discount), (1.0, 1.0));

    let e = buffer.chunk(start(0, 10), &spec(4, 4, 1)).unwrap_err();
    assert!(
        matches!(e, BufferError::StepOutOfRange { t: 10, len: 10, .. }),
        "{e}"
    );
    let e = buffer.chunk(start(1, 0), &spec(4, 4, 1)).unwrap_err();
    assert!(
        matches!(
            e,
            BufferError::NoSuchEpisode {
                episode: 1,
                held: 1
            }
        ),
        "{e}"
    );
}

// ---- sampling -------------------------------------------------------------

/// Demos 0 (success, 6 steps) and 1 (time limit, 4); online 2 (success, 10),
/// 3 (time limit, 5) and 4 (success, 3).
fn mixed_buffer() -> ReplayBuffer {
    buffer_of(vec![
        episode(0, EpisodeKind::Demonstration, 6, Ending::Success),
        episode(1, EpisodeKind::Demonstration, 4, Ending::TimeLimit),
        online(2, 10, Ending::Success),
        online(3, 5, Ending::TimeLimit),
        online(4, 3, Ending::Success),
    ])
}

#[test]
fn step_and_episode_counts_follow_the_filters() {
    let buffer = mixed_buffer();
    let counts = |f| (buffer.num_episodes(f), buffer.len_steps(f));
    assert_eq!(counts(SampleFrom::All), (5, 28));
    assert_eq!(counts(SampleFrom::Demonstrations), (2, 10));
    assert_eq!(counts(SampleFrom::Online), (3, 18));
    assert_eq!(counts(SampleFrom::SuccessfulOnly), (3, 19));
    assert_eq!(buffer.next_episode_id(), 5);
    assert_eq!(buffer.action_dim(), Some(2));
}

#[test]
fn seeded_sampling_repeats_exactly() {
    let buffer = mixed_buffer();
    let draw = |seed| {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        buffer.sample_starts(64, SampleFrom::All, &mut rng).unwrap()
    };
    assert_eq!(draw(7), draw(7));
    assert_ne!(draw(7), draw(8));
    let mixed = |seed| {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        buffer.sample_mixed(64, 0.5, &mut rng).unwrap()
    };
    assert_eq!(mixed(3), mixed(3));
}

#[test]
fn filters_return_only_matching_episodes_and_valid_starts() {
    let buffer = mixed_buffer();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for filter in SampleFrom::ALL {
        let starts = buffer.sample_starts(500, filter, &mut rng).unwrap();
        assert_eq!(starts.len(), 500);
        let mut seen = std::collections::BTreeSet::new();
        for s in starts {
            let e = &buffer.episodes()[s.episode];
            assert!(filter.matches(e), "{filter}: episode {}", e.meta.id);
            assert!(s.t < e.len(), "{filter}: {s:?} past {} steps", e.len());
            buffer.chunk(s, &spec(4, 6, 2)).unwrap();
            seen.insert(s);
        }
        // 500 draws over at most 28 starts reach every one of them.
        assert_eq!(seen.len(), buffer.len_steps(filter), "{filter}");
    }
}

#[test]
fn starts_are_uniform_over_steps_not_episodes() {
    let buffer = buffer_of(vec![
        online(0, 1, Ending::Success),
        online(1, 9, Ending::Success),
    ]);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let starts = buffer
        .sample_starts(10_000, SampleFrom::All, &mut rng)
        .unwrap();
    let short = starts.iter().filter(|s| s.episode == 0).count();
    // Expected 1000 (1 step in 10); uniform over episodes would give 5000.
    assert!(
        (850..1150).contains(&short),
        "{short} of 10000 from episode 0"
    );
}

#[test]
fn mixed_batches_take_the_demo_share_from_demonstrations() {
    let buffer = mixed_buffer();
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let kinds = |starts: &[ChunkStart]| -> Vec<EpisodeKind> {
        starts
            .iter()
            .map(|s| buffer.episodes()[s.episode].meta.kind)
            .collect()
    };
    let demos = |starts: &[ChunkStart]| {
        kinds(starts)
            .iter()
            .filter(|&&k| k == EpisodeKind::Demonstration)
            .count()
    };

    let half = buffer.sample_mixed(10, 0.5, &mut rng).unwrap();
    assert_eq!(half.len(), 10);
    assert_eq!(demos(&half), 5);
    let quarter = buffer.sample_mixed(8, 0.25, &mut rng).unwrap();
    assert_eq!(demos(&quarter), 2);
    assert_eq!(demos(&buffer.sample_mixed(8, 0.0, &mut rng).unwrap()), 0);
    assert_eq!(demos(&buffer.sample_mixed(8, 1.0, &mut rng).unwrap()), 8);

    for fraction in [-0.1, 1.5, f32::NAN] {
        let e = buffer.sample_mixed(8, fraction, &mut rng).unwrap_err();
        assert!(matches!(e, BufferError::BadDemoFraction { .. }), "{e}");
    }
}

#[test]
fn mixed_batches_fall_back_to_the_side_that_exists() {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let only_online = buffer_of(vec![online(0, 5, Ending::Success)]);
    let starts = only_online.sample_mixed(10, 0.5, &mut rng).unwrap();
    assert_eq!(starts.len(), 10);
    assert!(starts.iter().all(|s| s.episode == 0));

    let only_demos = buffer_of(vec![episode(
        0,
        EpisodeKind::Demonstration,
        5,
        Ending::Success,
    )]);
    let starts = only_demos.sample_mixed(10, 0.5, &mut rng).unwrap();
    assert_eq!(starts.len(), 10);

    let e = ReplayBuffer::in_memory()
        .sample_mixed(10, 0.5, &mut rng)
        .unwrap_err();
    assert!(matches!(e, BufferError::NothingToSample { .. }), "{e}");
}

#[test]
fn sampling_nothing_is_an_error_that_names_the_filter() {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let e = ReplayBuffer::in_memory()
        .sample_starts(4, SampleFrom::All, &mut rng)
        .unwrap_err();
    assert!(
        matches!(
            e,
            BufferError::NothingToSample {
                filter: SampleFrom::All,
                held: 0
            }
        ),
        "{e}"
    );
    assert!(e.to_string().contains("all episodes"), "{e}");

    let buffer = buffer_of(vec![online(0, 5, Ending::TimeLimit)]);
    let e = buffer
        .sample_starts(4, SampleFrom::Demonstrations, &mut rng)
        .unwrap_err();
    assert!(e.to_string().contains("demonstrations"), "{e}");
    assert!(e.to_string().contains("1 episodes"), "{e}");
    let e = buffer
        .sample_starts(4, SampleFrom::SuccessfulOnly, &mut rng)
        .unwrap_err();
    assert!(e.to_string().contains("successful episodes"), "{e}");
}

// ---- refusals -------------------------------------------------------------

fn refusal(buffer: &mut ReplayBuffer, e: Episode) -> EpisodeProblem {
    match buffer.insert(e) {
        Err(BufferError::InvalidEpisode { problem, .. }) => problem,
        other => panic!("expected a refusal, got {other:?}"),
    }
}

#[test]
fn episodes_the_buffer_cannot_hold_are_refused() {
    let mut buffer = buffer_of(vec![online(0, 4, Ending::Success)]);

    let eval = episode(1, EpisodeKind::Evaluation, 4, Ending::Success);
    assert_eq!(refusal(&mut buffer, eval), EpisodeProblem::Evaluation);
    assert_eq!(
        refusal(&mut buffer, online(1, 0, Ending::Success)),
        EpisodeProblem::NoSteps
    );
    assert_eq!(
        refusal(&mut buffer, online(0, 4, Ending::Success)),
        EpisodeProblem::DuplicateId
    );
    let mut wide = online(1, 4, Ending::Success);
    wide.steps[2].action = Action::new(vec![0.0, 0.0, 0.0]);
    assert_eq!(
        refusal(&mut buffer, wide),
        EpisodeProblem::ActionDim {
            index: 2,
            expected: 2,
            got: 3
        }
    );
    let mut early = online(1, 4, Ending::Success);
    early.steps[1].terminated = true;
    assert_eq!(
        refusal(&mut buffer, early),
        EpisodeProblem::StepsAfterTermination { index: 1, len: 4 }
    );
    assert_eq!(buffer.num_episodes(SampleFrom::All), 1, "nothing was added");

    let e = buffer
        .insert(episode(9, EpisodeKind::Evaluation, 4, Ending::Success))
        .unwrap_err();
    assert!(e.to_string().contains("episode 9"), "{e}");
    assert!(e.to_string().contains("Evaluation"), "{e}");
}

// ---- persistence ----------------------------------------------------------

#[test]
fn inserted_episodes_survive_reopening() {
    let dir = tempfile::tempdir().unwrap();
    let store = EpisodeStore::create_or_open(dir.path(), header()).unwrap();
    let mut buffer = ReplayBuffer::open(store).unwrap();
    assert_eq!(buffer.next_episode_id(), 0);
    let demo = episode(0, EpisodeKind::Demonstration, 6, Ending::Success);
    let run = online(1, 5, Ending::TimeLimit);
    buffer.insert(demo.clone()).unwrap();
    buffer.insert(run.clone()).unwrap();
    assert_eq!(buffer.next_episode_id(), 2);
    drop(buffer);

    let store = EpisodeStore::create_or_open(dir.path(), header()).unwrap();
    let buffer = ReplayBuffer::open(store).unwrap();
    assert_eq!(buffer.episodes(), &[demo, run]);
    assert_eq!(buffer.next_episode_id(), 2);
    assert_eq!(buffer.num_episodes(SampleFrom::Demonstrations), 1);
    assert_eq!(buffer.len_steps(SampleFrom::Online), 5);
    assert!(buffer.skipped_incomplete().is_empty());
}

#[test]
fn an_evaluation_episode_is_refused_and_nothing_is_written() {
    let dir = tempfile::tempdir().unwrap();
    let store = EpisodeStore::create_or_open(dir.path(), header()).unwrap();
    let mut buffer = ReplayBuffer::open(store).unwrap();
    let e = buffer
        .insert(episode(0, EpisodeKind::Evaluation, 4, Ending::Success))
        .unwrap_err();
    assert!(
        matches!(
            e,
            BufferError::InvalidEpisode {
                problem: EpisodeProblem::Evaluation,
                ..
            }
        ),
        "{e}"
    );
    let store = EpisodeStore::open(dir.path()).unwrap();
    assert!(store.episode_ids().unwrap().is_empty());
}

#[test]
fn a_step_that_breaks_the_store_spec_leaves_no_partial_file() {
    let dir = tempfile::tempdir().unwrap();
    let store = EpisodeStore::create_or_open(dir.path(), header()).unwrap();
    let mut buffer = ReplayBuffer::open(store).unwrap();
    let mut e = online(0, 4, Ending::Success);
    e.steps[2]
        .observation
        .cameras
        .insert("side".into(), Image::black(8, 8));
    let err = buffer.insert(e).unwrap_err();
    assert!(
        matches!(
            err,
            BufferError::Store(StoreError::BadStep { index: 2, .. })
        ),
        "{err}"
    );
    assert!(err.to_string().contains("8x8, expected 16x16"), "{err}");
    let store = EpisodeStore::open(dir.path()).unwrap();
    assert!(store.episode_ids().unwrap().is_empty(), "a file was left");
    // The id is still free.
    buffer.insert(online(0, 4, Ending::Success)).unwrap();
}

#[test]
fn incomplete_and_evaluation_files_are_not_loaded_but_keep_their_ids() {
    let dir = tempfile::tempdir().unwrap();
    let store = EpisodeStore::create_or_open(dir.path(), header()).unwrap();
    store
        .write_episode(&episode(0, EpisodeKind::Demonstration, 5, Ending::Success))
        .unwrap();
    let cut = online(1, 6, Ending::Success);
    let mut w = store.begin(cut.meta.clone()).unwrap();
    for s in &cut.steps[..3] {
        w.append(s).unwrap();
    }
    w.sync().unwrap();
    drop(w); // killed mid-episode: no End record
    store
        .write_episode(&online(2, 4, Ending::TimeLimit))
        .unwrap();
    store
        .write_episode(&episode(3, EpisodeKind::Evaluation, 4, Ending::Success))
        .unwrap();

    let mut buffer = ReplayBuffer::open(store).unwrap();
    let ids: Vec<u64> = buffer.episodes().iter().map(|e| e.meta.id).collect();
    assert_eq!(ids, vec![0, 2]);
    assert_eq!(buffer.skipped_incomplete(), &[1]);
    assert_eq!(buffer.next_episode_id(), 4, "past the evaluation file too");

    // Ids the store holds but the buffer does not are still refused.
    let err = buffer.insert(online(1, 4, Ending::Success)).unwrap_err();
    assert!(
        matches!(err, BufferError::Store(StoreError::Exists { id: 1, .. })),
        "{err}"
    );
    buffer.insert(online(4, 4, Ending::Success)).unwrap();
    assert_eq!(buffer.next_episode_id(), 5);
}

#[test]
fn next_episode_id_of_an_in_memory_buffer_is_one_past_the_largest_id() {
    let mut buffer = ReplayBuffer::in_memory();
    assert_eq!(buffer.next_episode_id(), 0);
    buffer.insert(online(4, 3, Ending::Success)).unwrap();
    assert_eq!(buffer.next_episode_id(), 5);
    buffer.insert(online(2, 3, Ending::Success)).unwrap();
    assert_eq!(buffer.next_episode_id(), 5);
}

#[test]
fn demos_and_human_segments_draw_only_demo_steps_and_human_runs() {
    let mut a = online(1, 10, Ending::TimeLimit);
    for t in [2, 3, 4, 8, 9] {
        a.steps[t].source = Source::Human;
    }
    let b = online(2, 6, Ending::Success); // no human step
    let demo = episode(3, EpisodeKind::Demonstration, 4, Ending::Success);
    let buffer = buffer_of(vec![a, b, demo]);
    let f = SampleFrom::DemosAndHuman;
    // Runs 2..5 and 8..10 of episode 0, all of the demonstration.
    assert_eq!(buffer.len_steps(f), 3 + 2 + 4);
    assert_eq!(buffer.num_episodes(f), 2);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let starts = buffer.sample_starts(2000, f, &mut rng).unwrap();
    let mut seen = std::collections::BTreeSet::new();
    for s in &starts {
        let step = &buffer.episodes()[s.episode].steps[s.t];
        assert!(
            matches!(step.source, Source::Human | Source::Demonstration),
            "{s:?} is a policy step"
        );
        seen.insert((s.episode, s.t));
    }
    assert_eq!(seen.len(), 9, "every selected step is drawn: {seen:?}");
}
