//! Training runs as ranks of a data-parallel group: two trainers, one
//! thread each, over a Gloo group on loopback (tiny configurations).

use std::path::{Path, PathBuf};
use std::sync::{mpsc, Arc};
use std::time::Duration;

use expo_core::EpisodeKind;
use expo_dist::{ProcessGroup, Rendezvous};
use expo_learner::state::Phase;
use expo_learner::{Limits, Schedule, TrainConfig, Trainer};

/// A port nobody listens on now.
fn free_port() -> u16 {
    let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    l.local_addr().unwrap().port()
}

fn group(port: u16, rank: usize, world: usize) -> Arc<ProcessGroup> {
    let r = Rendezvous {
        addr: "127.0.0.1".into(),
        port,
        rank,
        world,
    };
    Arc::new(ProcessGroup::new(&r, Duration::from_secs(20)).unwrap())
}

/// The tiny run with the per-step schedule (one round per 6 steps of each
/// rank, after each rank's first episode), 60 online steps per rank.
fn dp_config() -> TrainConfig {
    let mut cfg = TrainConfig::tiny();
    cfg.online.steps = 60;
    cfg.online.schedule = Schedule::PerStep { every: 6 };
    cfg.online.updates_after_episodes = 1;
    cfg.eval.every = 30;
    cfg.dist.timeout_s = 5.0;
    cfg
}

/// What a rank's run ended with.
struct RankEnd {
    weights: Vec<(String, Vec<f32>)>,
    updates: u64,
    phase: Phase,
    online_steps: u64,
    evals: usize,
    online_seeds: Vec<u64>,
}

fn end_of(t: &Trainer) -> RankEnd {
    let agent = t.agent();
    let mut weights = Vec::new();
    for (store, vs) in agent.var_stores() {
        let mut vars: Vec<_> = vs.variables().into_iter().collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        for (name, v) in vars {
            let v = Vec::<f32>::try_from(v.detach().flatten(0, -1)).unwrap();
            weights.push((format!("{store}/{name}"), v));
        }
    }
    RankEnd {
        weights,
        updates: agent.updates(),
        phase: t.state().phase,
        online_steps: t.state().online_steps,
        evals: t.state().evals.len(),
        online_seeds: t
            .buffer()
            .episodes()
            .iter()
            .filter(|e| e.meta.kind == EpisodeKind::Online)
            .map(|e| e.meta.seed)
            .collect(),
    }
}

/// Runs rank `rank` of `world` in `dir` (resuming when asked) to `limits`.
fn rank_run(
    cfg: TrainConfig,
    dir: &Path,
    resume: bool,
    port: u16,
    rank: usize,
    world: usize,
    limits: Limits,
) -> Result<RankEnd, String> {
    let mut t = Trainer::open(cfg, dir, resume, false).map_err(|e| e.to_string())?;
    t.join(group(port, rank, world))
        .map_err(|e| e.to_string())?;
    assert_eq!(t.rank(), Some((rank, world)));
    t.run(limits).map_err(|e| e.to_string())?;
    Ok(end_of(&t))
}

/// Both ranks in threads; their results by rank.
fn two_ranks(
    cfgs: [TrainConfig; 2],
    dirs: &[PathBuf; 2],
    resume: bool,
    limits: [Limits; 2],
) -> Vec<Result<RankEnd, String>> {
    let port = free_port();
    std::thread::scope(|s| {
        let handles: Vec<_> = (0..2)
            .map(|rank| {
                let cfg = cfgs[rank].clone();
                let dir = &dirs[rank];
                let limits = limits[rank];
                s.spawn(move || rank_run(cfg, dir, resume, port, rank, 2, limits))
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    })
}

fn assert_one_set_of_weights(a: &RankEnd, b: &RankEnd) {
    assert_eq!(a.weights.len(), b.weights.len());
    for ((name, x), (_, y)) in a.weights.iter().zip(&b.weights) {
        assert_eq!(x, y, "{name} differs between the ranks");
    }
    assert_eq!(a.updates, b.updates);
}

#[test]
fn two_ranks_learn_one_set_of_weights_from_episodes_of_their_own() {
    assert!(expo_dist::has_gloo(), "built without Gloo's headers");
    let root = tempfile::tempdir().unwrap();
    let dirs = [root.path().join("r0"), root.path().join("r1")];
    let ends = two_ranks(
        [dp_config(), dp_config()],
        &dirs,
        false,
        [Limits::default(); 2],
    );
    let ends: Vec<RankEnd> = ends.into_iter().map(|e| e.unwrap()).collect();
    let (r0, r1) = (&ends[0], &ends[1]);
    assert_one_set_of_weights(r0, r1);
    for e in &ends {
        assert_eq!(e.phase, Phase::Done);
        assert!(e.online_steps >= 60, "{} online steps", e.online_steps);
        // A round at every 6th step of each rank once both were past their
        // first episode (24 steps): at most one per 6 steps of the shorter.
        assert!(e.updates > 0);
        assert!(e.updates <= r0.online_steps.min(r1.online_steps) / 6);
    }
    // Rank 0 evaluated (SFT, every 30 steps, the end); rank 1 never did.
    assert!(r0.evals >= 3, "{} evaluations on rank 0", r0.evals);
    assert_eq!(r1.evals, 0);
    // Each rank practised on starts of its own.
    assert!(!r0.online_seeds.is_empty() && !r1.online_seeds.is_empty());
    assert!(r0.online_seeds.iter().all(|s| !r1.online_seeds.contains(s)));
}

#[test]
fn a_rank_that_stops_stops_the_other_and_both_resume_in_step() {
    assert!(expo_dist::has_gloo(), "built without Gloo's headers");
    let root = tempfile::tempdir().unwrap();
    let dirs = [root.path().join("r0"), root.path().join("r1")];
    // Rank 1 pauses after its first online episode (24 steps at most);
    // rank 0 stops after its episode in progress, short of its budget.
    let paused = [Limits::default(), Limits { episodes: Some(1) }];
    let ends = two_ranks([dp_config(), dp_config()], &dirs, false, paused);
    let ends: Vec<RankEnd> = ends.into_iter().map(|e| e.unwrap()).collect();
    assert_one_set_of_weights(&ends[0], &ends[1]);
    for e in &ends {
        assert_eq!(e.phase, Phase::Online);
        assert!(e.online_steps < 60, "{} online steps", e.online_steps);
    }
    // Both resume (each from its own checkpoint: rank 0's learner state
    // wins) and finish in step.
    resume_both_to_the_end(&dirs);
}

/// Resumes both ranks from their directories to the end of the run; they
/// finish with one set of weights.
fn resume_both_to_the_end(dirs: &[PathBuf; 2]) -> Vec<RankEnd> {
    let ends = two_ranks(
        [TrainConfig::default(), TrainConfig::default()],
        dirs,
        true,
        [Limits::default(); 2],
    );
    let ends: Vec<RankEnd> = ends.into_iter().map(|e| e.unwrap()).collect();
    assert_one_set_of_weights(&ends[0], &ends[1]);
    for e in &ends {
        assert_eq!(e.phase, Phase::Done);
        assert!(e.online_steps >= 60);
    }
    ends
}

#[test]
fn ranks_resumed_from_checkpoints_of_different_rounds_take_rank_0s_learner_state() {
    assert!(expo_dist::has_gloo(), "built without Gloo's headers");
    let root = tempfile::tempdir().unwrap();
    let dirs = [root.path().join("r0"), root.path().join("r1")];
    // Each directory trained alone first: rank 0 one episode (no round
    // yet), rank 1 two (rounds, optimiser moments, other counters).
    for (dir, episodes) in dirs.iter().zip([1, 2]) {
        let mut t = Trainer::open(dp_config(), dir, false, false).unwrap();
        t.run(Limits {
            episodes: Some(episodes),
        })
        .unwrap();
    }
    let alone = |dir: &Path| {
        let t = Trainer::open(TrainConfig::default(), dir, true, false).unwrap();
        end_of(&t).updates
    };
    assert_eq!(alone(&dirs[0]), 0);
    assert!(alone(&dirs[1]) > 0);
    // Had rank 1 kept its own moments or counters, the weights or the
    // round counts would differ at the end.
    let ends = resume_both_to_the_end(&dirs);
    assert!(ends[0].updates > 0);
}

#[test]
fn ranks_in_sft_and_past_it_refuse_to_train_together() {
    assert!(expo_dist::has_gloo(), "built without Gloo's headers");
    let root = tempfile::tempdir().unwrap();
    let dirs = [root.path().join("r0"), root.path().join("r1")];
    // Rank 1's directory is past SFT (one episode alone); rank 0's is new.
    let mut t = Trainer::open(dp_config(), &dirs[1], false, false).unwrap();
    t.run(Limits { episodes: Some(1) }).unwrap();
    drop(t);
    let ends = two_ranks(
        [dp_config(), dp_config()],
        &dirs,
        true,
        [Limits::default(); 2],
    );
    let errs: Vec<String> = ends.into_iter().map(|e| e.err().unwrap()).collect();
    assert!(
        errs[0].contains("rank 0 is still in SFT and another rank is past SFT"),
        "{}",
        errs[0]
    );
    assert!(errs[1].contains("this rank is past SFT"), "{}", errs[1]);
}

#[test]
fn ranks_with_different_configs_refuse_to_train_together() {
    assert!(expo_dist::has_gloo(), "built without Gloo's headers");
    let root = tempfile::tempdir().unwrap();
    let dirs = [root.path().join("r0"), root.path().join("r1")];
    let mut other = dp_config();
    other.seed = 7;
    let ends = two_ranks([dp_config(), other], &dirs, false, [Limits::default(); 2]);
    let errs: Vec<String> = ends.into_iter().map(|e| e.err().unwrap()).collect();
    assert!(
        errs[0].contains("another rank's config differs"),
        "{}",
        errs[0]
    );
    assert!(
        errs[1].contains("this rank's config differs"),
        "{}",
        errs[1]
    );
}

#[test]
fn a_rank_that_dies_makes_the_other_fail_with_the_collective_named_not_hang() {
    assert!(expo_dist::has_gloo(), "built without Gloo's headers");
    let root = tempfile::tempdir().unwrap();
    let (dir0, dir1) = (root.path().join("r0"), root.path().join("r1"));
    let port = free_port();
    let (tx, rx) = mpsc::channel();
    // Rank 0 trains; rank 1 joins, then its process is gone (its trainer
    // and group dropped) before any round.
    std::thread::spawn(move || {
        let _ = tx.send(rank_run(
            dp_config(),
            &dir0,
            false,
            port,
            0,
            2,
            Limits::default(),
        ));
    });
    {
        let mut t = Trainer::open(dp_config(), &dir1, false, false).unwrap();
        t.join(group(port, 1, 2)).unwrap();
    }
    let got = rx
        .recv_timeout(Duration::from_secs(120))
        .expect("rank 0 hung after rank 1 died");
    let err = got.err().expect("rank 0 trained on without rank 1");
    assert!(err.contains("all-reduce on rank 0 of 2"), "{err}");
}

#[test]
fn only_the_per_step_schedule_runs_data_parallel() {
    assert!(expo_dist::has_gloo(), "built without Gloo's headers");
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = dp_config();
    cfg.online.schedule = Schedule::PerEpisode { rounds: 1 };
    let mut t = Trainer::open(cfg, dir.path(), false, false).unwrap();
    let err = t.join(group(free_port(), 0, 1)).unwrap_err().to_string();
    assert!(err.contains("per-step schedule"), "{err}");
    assert_eq!(t.rank(), None);
}
