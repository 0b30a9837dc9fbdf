//! More update rounds on a finished pool-shot run's replay, as it stands
//! (no new episodes; the base policy kept as it is), written as a new
//! checkpoint: does the critic learn to tell the strokes that pocket from
//! those that miss with more updates on the same data? Compare
//! `pool_critic` on the run's checkpoint and on OUT.
//! `cargo run -p expo-learner --example critic_rounds -- runs/pool OUT 150`

use std::path::Path;

use expo_algos::expo_ft::Layout;
use expo_core::Env;
use expo_learner::sampling::Sampling;
use expo_learner::{checkpoint, train::make_expo_ft};
use expo_replay::{EpisodeStore, ReplayBuffer};
use expo_sim::PoolShot;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let [_, run, out, rounds] = &args[..] else {
        return Err("usage: critic_rounds RUN_DIR OUT_CHECKPOINT ROUNDS".into());
    };
    let run = Path::new(run);
    let rounds: usize = rounds.parse()?;
    let dir = run.join("checkpoint");
    let mut cfg = checkpoint::load_config(&dir)?;
    cfg.agent.base_steps = 0;
    let pool = cfg.pool_shot.clone().ok_or("not a pool-shot run")?;
    let env = PoolShot::new(pool)?;
    let layout = Layout::new(env.observation_spec(), env.action_spec());
    let cameras = layout.cameras.clone();
    let mut agent = make_expo_ft(&cfg, layout)?;
    let state = checkpoint::load(&dir, &mut agent)?;
    let buffer = ReplayBuffer::open(EpisodeStore::open(&run.join("replay"))?)?;
    let buffer = std::sync::RwLock::new(buffer);
    let sampling = Sampling::new(&cfg, cameras);
    let started = std::time::Instant::now();
    for r in 0..rounds {
        let info = sampling.round(&mut agent, &buffer)?;
        if (r + 1) % 10 == 0 {
            eprintln!(
                "round {}/{rounds} ({:.0} s): {:?}",
                r + 1,
                started.elapsed().as_secs_f64(),
                info
            );
        }
    }
    checkpoint::save(Path::new(out), &agent, &state, &cfg)?;
    Ok(())
}
