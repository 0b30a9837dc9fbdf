//! How precise the pool-shot stroke must be: the expert's episode with its
//! stroke speed scaled by each factor, over seeds (the black ball's start),
//! printed as a row of pocketed (`#`) and missed (`.`) shots per factor:
//! `cargo run -p expo-sim --example pool_window -- 0.5 1.6 0.05 [seeds]`
//! (`POOL_CONFIG=file.toml` changes the task's fields).

use expo_core::{Action, Env};
use expo_sim::ScriptedTask;

mod common;

fn main() {
    let args: Vec<f32> = std::env::args()
        .skip(1)
        .filter_map(|a| a.parse().ok())
        .collect();
    let (lo, hi, step) = match args[..] {
        [lo, hi, step, ..] if step > 0.0 && hi >= lo => (lo, hi, step),
        _ => (0.5, 1.6, 0.05),
    };
    let seeds = args.get(3).map_or(20, |&n| n as u64);
    let mut env = common::pool_env();
    let mut k = lo;
    while k <= hi + 1e-6 {
        let (mut row, mut wins, mut first) = (String::new(), 0, 0);
        for seed in 0..seeds {
            env.reset(seed).expect("reset");
            let (mut won, mut stroke) = (false, None);
            for tick in 0..env.config().time_limit {
                let plan = env.expert_plan();
                let mut a = plan.action;
                // The stroke (on track, not yet shot): scale its speed.
                if plan.on_track && !env.state().shot {
                    a[0] *= k;
                    a[1] *= k;
                    stroke.get_or_insert(tick);
                }
                let t = env.step(&Action::new(a)).expect("the step runs");
                if t.terminated || t.truncated {
                    won = t.success;
                    break;
                }
            }
            wins += won as u32;
            first += stroke.unwrap_or(0);
            row.push(if won { '#' } else { '.' });
        }
        println!(
            "x{k:.2}: {row} {wins}/{seeds} (stroke from tick {:.1} on average)",
            first as f32 / seeds as f32
        );
        k += step;
    }
}
