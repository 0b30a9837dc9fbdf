//! `expo-ft q-bias`: how far a run's TD target sits from what the stored
//! steps actually returned. For chunk transitions drawn from the run's
//! online episodes, the target `y = R + gamma^k (1 - done) min Q'(s', a*)`
//! of the checkpoint's critic is set against the Monte-Carlo return
//! `G_t = sum_k gamma^k r_{t+k}` of the same step to its episode's end,
//! both ways of valuing `a*`: by a second, independently drawn pair of
//! target heads (what training does), and by the same pair that chose it
//! (the max-of-min the fidelity issue removed). `G_t` is the behaviour
//! policy's return when the step was recorded, 0 for an episode that timed
//! out (a lower bound there), so read the successful episodes' row first.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use expo_algos::expo_ft::{ChunkBatch, Layout};
use expo_core::Env;
use expo_learner::checkpoint;
use expo_replay::{ChunkStart, EpisodeStore, ReplayBuffer, SampleFrom};
use rand::seq::index::sample as sample_indices;
use rand::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;

#[derive(Args)]
pub struct QBiasArgs {
    /// A run directory (its checkpoint/ and replay/).
    #[arg(long)]
    pub run: PathBuf,
    /// Chunk transitions drawn, uniformly over the online episodes' steps.
    #[arg(long, default_value_t = 2048)]
    pub samples: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

/// Sums of `target - return` over one group of transitions.
#[derive(Default)]
struct Gap {
    n: usize,
    double: f64,
    same: f64,
    ret: f64,
}

impl Gap {
    fn row(&self, name: &str) -> String {
        let n = self.n.max(1) as f64;
        format!(
            "{name:<22} {:>6}  {:>9.4}  {:>+10.4}  {:>+10.4}",
            self.n,
            self.ret / n,
            self.double / n,
            self.same / n
        )
    }
}

pub fn q_bias(args: &QBiasArgs) -> Result<()> {
    let dir = checkpoint::locate(&args.run.join("checkpoint")).with_context(|| {
        format!(
            "{} holds no checkpoint/ (a run directory of `expo-ft train`)",
            args.run.display()
        )
    })?;
    let cfg = checkpoint::load_config(&dir)?;
    let env = expo_learner::task::make_env(&cfg)?;
    let layout = Layout::new(env.observation_spec(), env.action_spec());
    let cameras = layout.cameras.clone();
    let device = cfg.device.tch()?;
    let mut agent = expo_learner::train::make_expo_ft(&cfg, layout)?;
    let state = checkpoint::load(&dir, &mut agent)?;
    let store = EpisodeStore::open(&args.run.join("replay"))
        .with_context(|| format!("open {}/replay", args.run.display()))?;
    let buffer = ReplayBuffer::open(store)?;
    let spec = cfg.agent.chunk_spec();
    let gamma = f64::from(spec.gamma);
    let members = cfg.agent.critic.members as usize;
    let pairs = cfg.agent.target_subsample.min(members);
    let mut rng = ChaCha8Rng::seed_from_u64(args.seed);
    let starts = buffer.sample_starts(args.samples, SampleFrom::Online, &mut rng)?;
    let (mut all, mut won, mut lost) = (Gap::default(), Gap::default(), Gap::default());
    for part in starts.chunks(64) {
        let ts = part
            .iter()
            .map(|&s| buffer.chunk(s, &spec))
            .collect::<Result<Vec<_>, _>>()?;
        let batch = ChunkBatch::from_transitions(&ts, &cameras, device)?;
        let mut pair = || -> Vec<i64> {
            sample_indices(&mut rng, members, pairs)
                .into_iter()
                .map(|i| i as i64)
                .collect()
        };
        let (choose, value) = (pair(), pair());
        let seed = (rng.next_u64() >> 1) as i64;
        tch::manual_seed(seed);
        let double = Vec::<f32>::try_from(&agent.td_target_with(&batch, &choose, &value)?)?;
        tch::manual_seed(seed);
        let same = Vec::<f32>::try_from(&agent.td_target_with(&batch, &choose, &choose)?)?;
        for (i, &start) in part.iter().enumerate() {
            let (g, success) = monte_carlo_return(&buffer, start, gamma);
            let group = if success { &mut won } else { &mut lost };
            for gap in [&mut all, group] {
                gap.n += 1;
                gap.ret += g;
                gap.double += f64::from(double[i]) - g;
                gap.same += f64::from(same[i]) - g;
            }
        }
    }
    println!(
        "checkpoint at {} online steps, {} update rounds; {} chunk transitions from online episodes",
        state.online_steps,
        agent.updates(),
        all.n
    );
    println!(
        "{:<22} {:>6}  {:>9}  {:>10}  {:>10}",
        "episodes", "n", "mean G_t", "y - G (2 pairs)", "y - G (1 pair)"
    );
    for (name, gap) in [
        ("all", &all),
        ("successful", &won),
        ("failed (G_t = 0)", &lost),
    ] {
        println!("{}", gap.row(name));
    }
    Ok(())
}

/// `sum_k gamma^k r_{t+k}` from `start` to its episode's end, and whether
/// the episode succeeded.
fn monte_carlo_return(buffer: &ReplayBuffer, start: ChunkStart, gamma: f64) -> (f64, bool) {
    let episode = &buffer.episodes()[start.episode];
    let g = episode.steps[start.t..]
        .iter()
        .rev()
        .fold(0.0, |acc, s| f64::from(s.reward) + gamma * acc);
    (g, episode.success())
}
