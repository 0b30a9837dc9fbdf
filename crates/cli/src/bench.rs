//! `expo-ft bench`: throughput figures, measured, never asserted in tests.

use std::time::Instant;

use anyhow::Result;
use clap::{Args, ValueEnum};
use expo_core::Env;
use expo_sim::{CubePick, CubePickConfig, ScriptedExpert};

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum Target {
    /// Env steps per second of cube-pick, with and without the two cameras.
    Sim,
}

#[derive(Args)]
pub struct BenchArgs {
    #[arg(value_enum, default_value = "sim")]
    pub target: Target,
    /// Env steps per measurement.
    #[arg(long, default_value_t = 3000)]
    pub steps: usize,
    /// Camera image side for the rendering run.
    #[arg(long, default_value_t = 64)]
    pub image_size: u32,
}

pub fn run(args: &BenchArgs) -> Result<()> {
    match args.target {
        Target::Sim => bench_sim(args),
    }
}

/// Steps of the noisy expert, resetting on episode end; returns steps/s.
fn steps_per_second(cfg: CubePickConfig, steps: usize) -> Result<f64> {
    let mut env = CubePick::new(cfg)?;
    let mut expert = ScriptedExpert::new(0.1, 7)?;
    let mut seed = 0;
    env.reset(seed)?;
    let start = Instant::now();
    for _ in 0..steps {
        let action = expert.act(env.state(), env.config());
        let t = env.step(&action)?;
        if t.terminated || t.truncated {
            seed += 1;
            env.reset(seed)?;
        }
    }
    Ok(steps as f64 / start.elapsed().as_secs_f64())
}

fn bench_sim(args: &BenchArgs) -> Result<()> {
    let base = CubePickConfig {
        image_size: args.image_size,
        ..CubePickConfig::default()
    };
    let physics_hz = base.physics_hz;
    let without = steps_per_second(
        CubePickConfig {
            render: false,
            ..base.clone()
        },
        args.steps,
    )?;
    let with = steps_per_second(base, args.steps)?;
    let size = args.image_size;
    println!(
        "cube-pick, {} steps each, physics {physics_hz} Hz, 10 Hz control",
        args.steps
    );
    println!(
        "  physics only:              {without:>8.0} steps/s  ({:.3} ms/step)",
        1e3 / without
    );
    println!(
        "  physics + 2 cameras {size}x{size}: {with:>8.0} steps/s  ({:.3} ms/step)",
        1e3 / with
    );
    println!(
        "  rendering costs {:.1}x; real time is 10 steps/s, so {:.0}x faster than real time with cameras",
        without / with,
        with / 10.0
    );
    Ok(())
}
