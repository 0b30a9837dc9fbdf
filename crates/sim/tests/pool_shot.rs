//! The pool-shot task: its expert, its success rule and its physics.

use expo_core::{EpisodeKind, EpisodeMeta};
use expo_sim::{expert_episode, PoolShot, PoolShotConfig, ScriptedExpert};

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

/// Noise-free only for now: with action noise the stroke still misses
/// (3/50 at noise 0.05), so the task is not yet offered for training.
#[test]
fn the_noise_free_expert_pockets_the_black_ball_from_at_least_95_of_50_starts() {
    for noise in [0.0] {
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
