//! Runs a gymnasium env through the bridge and measures it.
//!
//! ```text
//! cargo run --release -p expo-gym --example gym_bench -- crates/gym/examples/tiny.toml 500
//! cargo run --release -p expo-gym --example gym_bench -- crates/gym/examples/panda-pick-cube.toml 300
//! ```
//! (run from the repo root: the configs' paths are relative to it). Prints
//! the specs, then `steps` random-action steps through the bridge (steps/s,
//! episodes, successes), then [`expo_gym::bridge_overhead`] over the same
//! number of steps.

use std::time::Instant;

use expo_core::{Action, Env};
use expo_gym::{GymConfig, GymEnv};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let path = args.next().ok_or("usage: gym_bench CONFIG.toml [STEPS]")?;
    let steps: usize = args.next().map_or(Ok(300), |s| s.parse())?;
    let cfg = GymConfig::from_toml_str(&std::fs::read_to_string(&path)?)?;

    let start = Instant::now();
    let mut env = GymEnv::spawn(&cfg)?;
    println!("spawn + make: {:.2} s", start.elapsed().as_secs_f64());
    println!(
        "observation keys: {:?}",
        env.observation_keys()
            .iter()
            .map(|k| k.to_string())
            .collect::<Vec<_>>()
    );
    println!("observation spec: {:?}", env.observation_spec());
    println!(
        "action spec: {:?}; control {} Hz",
        env.action_spec(),
        env.control_hz()
    );

    let spec = env.action_spec().clone();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let (mut episodes, mut successes, mut seed) = (1, 0, 0);
    let start = Instant::now();
    env.reset(seed)?;
    for _ in 0..steps {
        let values = spec
            .low
            .iter()
            .zip(&spec.high)
            .map(|(&lo, &hi)| rng.random_range(lo..=hi));
        let t = env.step(&Action::new(values.collect()))?;
        if t.terminated || t.truncated {
            successes += usize::from(t.success);
            episodes += 1;
            seed += 1;
            env.reset(seed)?;
        }
    }
    let seconds = start.elapsed().as_secs_f64();
    println!(
        "random actions: {steps} steps in {seconds:.2} s = {:.1} steps/s; {episodes} episodes started, {successes} successes",
        steps as f64 / seconds
    );
    env.close()?;

    println!("{}", expo_gym::bridge_overhead(&cfg, steps)?);
    Ok(())
}
