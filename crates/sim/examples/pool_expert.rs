//! How the pool-shot expert fares under action noise, and how its
//! failures end: `cargo run -p expo-sim --example pool_expert -- 0.05 0.1`
//! (`POOL_CONFIG=file.toml` changes the task's fields).

use expo_core::{EpisodeKind, EpisodeMeta};
use expo_sim::{expert_episode, PoolShot, ScriptedExpert};

mod common;

fn main() {
    let noises: Vec<f32> = std::env::args()
        .skip(1)
        .filter_map(|a| a.parse().ok())
        .collect();
    let mut env = common::pool_env();
    if std::env::var("TRACE").is_ok() {
        trace(&mut env, 0, noises[0]);
        return;
    }
    for noise in noises {
        let (mut wins, mut foul, mut white, mut timeout, mut missed) = (0, 0, 0, 0, Vec::new());
        for seed in 0..50u64 {
            let mut expert = ScriptedExpert::new(noise, seed).expect("noise >= 0");
            let meta = EpisodeMeta {
                id: seed,
                task: "pool-shot".into(),
                kind: EpisodeKind::Demonstration,
                seed,
                actor: None,
            };
            let ep = expert_episode(&mut env, &mut expert, meta).expect("the episode runs");
            let s = *env.state();
            let last = ep.steps.last().expect("at least one step");
            if ep.success() {
                wins += 1;
            } else if s.foul {
                foul += 1;
            } else if s.white_pocketed {
                white += 1;
            } else if last.truncated {
                timeout += 1;
            } else {
                let p = env.config().pocket;
                missed.push(((s.black.x - p[0]).hypot(s.black.y - p[1]) * 100.0).round());
            }
        }
        println!(
            "noise {noise}: {wins}/50 pocketed; fouls {foul}, white pocketed {white}, \
             timed out {timeout}, black missed {} (cm from the pocket: {missed:?})",
            missed.len()
        );
    }
}

#[allow(dead_code)]
fn trace(env: &mut PoolShot, seed: u64, noise: f32) {
    use expo_core::Env;
    use expo_sim::ScriptedTask;
    let mut expert = ScriptedExpert::new(noise, seed).expect("noise >= 0");
    env.reset(seed).expect("reset");
    for tick in 0..80 {
        let plan = env.expert_plan();
        let a = expert.act(&*env);
        let t = env.step(&a).expect("step");
        let s = env.state();
        println!(
            "{tick:2} {:?} on_track {} grip ({:.3},{:.3}) yaw {:.3} white ({:.3},{:.3}) black ({:.3},{:.3}) struck {} shot {} foul {}",
            a.as_slice(), plan.on_track, s.grip.x, s.grip.y, s.yaw, s.white.x, s.white.y, s.black.x, s.black.y, s.struck, s.shot, s.foul
        );
        if t.terminated || t.truncated {
            break;
        }
    }
}
