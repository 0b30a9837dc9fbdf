//! `expo-ft collect-demos`: scripted-expert demonstrations into an episode store.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Result};
use clap::Args;
use expo_core::{Env, EpisodeKind, EpisodeMeta};
use expo_replay::{EpisodeFile, EpisodeStore, StoreHeader};
use expo_sim::{expert_episode, ScriptedExpert};
use indicatif::{ProgressBar, ProgressStyle};

use crate::Task;

/// The expert's noise stream is seeded from the episode seed, salted so it is
/// not the env's own stream.
const EXPERT_SEED_SALT: u64 = 0x005e_ed0f_e4be;

#[derive(Args)]
pub struct CollectArgs {
    #[arg(long, value_enum, default_value = "cube-pick")]
    pub task: Task,
    /// Task config (TOML, the task's own fields: configs/cube-pick.toml);
    /// defaults when absent.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Number of successful demonstrations the store should hold. Existing
    /// ones count: a second run with the same arguments does nothing.
    #[arg(long, default_value_t = 10)]
    pub episodes: usize,
    /// Episode store directory (created if absent).
    #[arg(long, default_value = "runs/demos")]
    pub out: PathBuf,
    /// Seed of the first attempt; attempt k resets the env with seed + k.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Gaussian action noise of the expert, in action units.
    #[arg(long, default_value_t = 0.1)]
    pub noise: f32,
    /// Keep failed attempts too (they are skipped by default).
    #[arg(long)]
    pub keep_failures: bool,
    /// Give up after this many attempts per requested episode.
    #[arg(long, default_value_t = 5)]
    pub max_attempts_per_episode: usize,
}

pub fn collect(args: &CollectArgs) -> Result<()> {
    let mut env = args.task.sim(args.config.as_ref())?;
    let header = StoreHeader::new(
        args.task.name(),
        env.observation_spec().clone(),
        env.action_spec().clone(),
    );
    let store = EpisodeStore::create_or_open(&args.out, header)?;
    let ids = store.episode_ids()?;
    // Resume after the last attempt already stored.
    let mut attempt = match ids.last() {
        Some(&id) => match store.read(id)? {
            EpisodeFile::Complete(e) => e.meta.seed.saturating_sub(args.seed) + 1,
            EpisodeFile::Incomplete { meta, .. } => meta.seed.saturating_sub(args.seed) + 1,
        },
        None => 0,
    };
    let mut have = ids.len();
    if have >= args.episodes {
        println!(
            "{} already holds {have} episodes (>= {} requested); nothing to do",
            args.out.display(),
            args.episodes
        );
        return Ok(());
    }
    let bar = ProgressBar::new(args.episodes as u64);
    bar.set_style(ProgressStyle::with_template(
        "{msg:>12} [{bar:30}] {pos}/{len} episodes, {elapsed} (eta {eta})",
    )?);
    bar.set_message("demos");
    bar.set_position(have as u64);
    let start = Instant::now();
    let (mut attempts, mut failures, mut steps) = (0usize, 0usize, 0usize);
    let max_attempts = args.episodes * args.max_attempts_per_episode;
    let mut next_id = store.next_id()?;
    while have < args.episodes {
        if attempts >= max_attempts {
            bar.abandon();
            bail!(
                "gave up after {attempts} attempts with {have}/{} successes: \
                 the expert's noise ({}) is too high for this task config",
                args.episodes,
                args.noise
            );
        }
        let seed = args.seed + attempt;
        let mut expert = ScriptedExpert::new(args.noise, seed ^ EXPERT_SEED_SALT)?;
        let meta = EpisodeMeta {
            id: next_id,
            task: args.task.name().into(),
            kind: EpisodeKind::Demonstration,
            seed,
            actor: None,
        };
        let episode = expert_episode(env.as_mut(), &mut expert, meta)?;
        attempts += 1;
        attempt += 1;
        if episode.success() || args.keep_failures {
            steps += episode.len();
            store.write_episode(&episode)?;
            next_id += 1;
            have += 1;
            bar.inc(1);
        }
        if !episode.success() {
            failures += 1;
        }
    }
    bar.finish_and_clear();
    let new = attempts - if args.keep_failures { 0 } else { failures };
    println!(
        "{} now holds {have} episodes: {new} new from {attempts} attempts ({failures} failed), \
         mean length {:.1} steps, {:.1} s",
        args.out.display(),
        steps as f64 / new.max(1) as f64,
        start.elapsed().as_secs_f64()
    );
    Ok(())
}
