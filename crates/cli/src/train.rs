//! `expo-ft train` and `expo-ft eval`.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Args;
use expo_algos::expo_ft::Layout;
use expo_algos::{Agent, Algorithm};
use expo_core::Env;
use expo_learner::train::{evaluate_observed, MakeAgent};
use expo_learner::{checkpoint, Limits, TrainConfig, Trainer};

#[derive(Args)]
pub struct TrainArgs {
    /// Training config (TOML); the built-in cube-pick preset when absent.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Run directory: replay, checkpoint, metrics, curves.
    #[arg(long, default_value = "runs/cube-pick")]
    pub out: PathBuf,
    /// Continue the run in --out from its checkpoint (its own config wins);
    /// starts fresh when --out holds no checkpoint yet.
    #[arg(long)]
    pub resume: bool,
    /// Override the config's seed.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Stop (with a checkpoint) after this many online episodes; resume later.
    #[arg(long)]
    pub stop_after_episodes: Option<u64>,
    /// No progress bars (logs only).
    #[arg(long)]
    pub quiet: bool,
    /// With --resume: move episode files damaged past a torn write to
    /// replay/quarantine/ (every byte kept) and go on without them.
    #[arg(long, requires = "resume")]
    pub quarantine_damaged: bool,
    /// Demonstrations from elsewhere instead of the scripted expert:
    /// `lerobot:DIR` (a LeRobotDataset v3.0; sets the config's
    /// `demos.lerobot`).
    #[arg(long, value_name = "lerobot:DIR")]
    pub demos: Option<String>,
}

pub fn train(args: &TrainArgs) -> Result<()> {
    let mut cfg = match &args.config {
        Some(p) => TrainConfig::from_file(p)?,
        None => TrainConfig::default(),
    };
    if let Some(seed) = args.seed {
        cfg.seed = seed;
    }
    if let Some(d) = &args.demos {
        let Some(dir) = d.strip_prefix("lerobot:") else {
            anyhow::bail!("--demos {d:?}: expected lerobot:DIR (a LeRobotDataset v3.0 directory)");
        };
        cfg.demos.lerobot = Some(PathBuf::from(dir));
    }
    let how = Opening {
        resume: args.resume,
        config_given: args.config.is_some() || args.seed.is_some() || args.demos.is_some(),
        quarantine_damaged: args.quarantine_damaged,
        progress: !args.quiet,
    };
    // Under torchrun's variables (WORLD_SIZE > 1) this process is one rank
    // of a data-parallel run: rank 0 in --out, rank r in --out/ranks/r.
    let rendezvous = expo_dist::Rendezvous::from_env()?.filter(|r| r.world > 1);
    let out = match &rendezvous {
        Some(r) if r.rank > 0 => args.out.join("ranks").join(r.rank.to_string()),
        _ => args.out.clone(),
    };
    // A resumed run goes on with its own method, whatever --config says
    // (a differing --config is refused by `open_run`).
    let algorithm = match checkpoint::locate(&out.join("checkpoint")) {
        Some(dir) if args.resume => checkpoint::load_config(&dir)?.algorithm,
        _ => cfg.algorithm,
    };
    let how = Opening {
        progress: how.progress && rendezvous.as_ref().is_none_or(|r| r.rank == 0),
        ..how
    };
    match algorithm {
        Algorithm::ExpoFt => {
            let trainer = open_run(cfg, &out, how, &expo_learner::train::make_expo_ft)?;
            run_and_report(trainer, args, &out, rendezvous.as_ref())
        }
        Algorithm::HilSerl | Algorithm::Dsrl => {
            let trainer = open_run(cfg, &out, how, &expo_learner::train::make_sac)?;
            run_and_report(trainer, args, &out, rendezvous.as_ref())
        }
    }
}

/// Runs an opened trainer (joined to the group of `rendezvous`, if any) to
/// its end (or `--stop-after-episodes`) and prints the summary.
fn run_and_report<A: Agent>(
    mut trainer: Trainer<A>,
    args: &TrainArgs,
    out: &Path,
    rendezvous: Option<&expo_dist::Rendezvous>,
) -> Result<()> {
    if let Some(r) = rendezvous {
        let timeout = std::time::Duration::from_secs_f64(trainer.config().dist.timeout_s);
        eprintln!(
            "rank {} of {}: joining the group at {}:{} (run directory {})",
            r.rank,
            r.world,
            r.addr,
            r.port,
            out.display()
        );
        let group = expo_dist::ProcessGroup::new(r, timeout)?;
        trainer.join(std::sync::Arc::new(group))?;
    }
    let s = trainer.run(Limits {
        episodes: args.stop_after_episodes,
    })?;
    let fmt = |e: &Option<expo_learner::train::EvalRecord>| {
        e.as_ref()
            .map_or("-".to_string(), |e| format!("{}/{}", e.successes, e.trials))
    };
    println!("run:            {}", out.display());
    if let Some(r) = rendezvous {
        println!(
            "rank:           {} of {} (rank 0 evaluates)",
            r.rank, r.world
        );
    }
    println!("SFT policy:     {}", fmt(&s.sft));
    println!("latest eval:    {}", fmt(&s.last));
    let hz = trainer.control_hz();
    let at = |steps: u64| {
        format!(
            "{steps} online steps ({:.1} robot minutes at {hz} Hz)",
            steps as f64 / f64::from(hz) / 60.0
        )
    };
    if let Some(b) = &s.best {
        println!("best eval:      {} at {}", fmt(&s.best), at(b.online_steps));
    }
    match s.first_perfect_at {
        Some(steps) => println!("first perfect:  {}", at(steps)),
        None => println!("first perfect:  not reached"),
    }
    println!(
        "online:         {} steps in {} episodes; wall time {:.1} min",
        s.online_steps,
        s.online_episodes,
        s.wall_s / 60.0
    );
    println!(
        "human steps:    {} ({:.1}% of the online steps)",
        s.human_steps,
        100.0 * s.human_steps as f64 / s.online_steps.max(1) as f64
    );
    println!(
        "files:          metrics.jsonl, evals.jsonl, curves.png, tb/ (TensorBoard), checkpoint/ in {}",
        out.display()
    );
    Ok(())
}

#[derive(Args)]
pub struct EvalArgs {
    /// A checkpoint directory (`<run>/checkpoint`).
    #[arg(long)]
    pub checkpoint: PathBuf,
    #[arg(long, default_value_t = 30)]
    pub trials: usize,
    /// Evaluate the base policy alone (no critic, no edits).
    #[arg(long)]
    pub base_only: bool,
    /// Also write the result as JSON here (written whole or not at all).
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Write a GIF of every failed trial into this directory
    /// (`trial-NNN.gif`: both cameras side by side, the last frame's strip
    /// red) and `failures.png`, seven frames of each in a row.
    #[arg(long)]
    pub failure_gifs: Option<PathBuf>,
}

pub fn eval(args: &EvalArgs) -> Result<()> {
    let dir = checkpoint::locate(&args.checkpoint).with_context(|| {
        format!(
            "{} holds no checkpoint (expected state.json inside)",
            args.checkpoint.display()
        )
    })?;
    let cfg = checkpoint::load_config(&dir)?;
    let mut env = expo_learner::task::make_env(&cfg)?;
    let layout = Layout::new(env.observation_spec(), env.action_spec());
    let (mut policy, state) = expo_learner::train::load_policy(&dir, &cfg, layout)?;
    let mut gifs = args
        .failure_gifs
        .as_deref()
        .map(crate::media::FailureGifs::new)
        .transpose()?;
    let out = evaluate_observed(
        &mut *policy,
        &mut *env,
        args.trials,
        args.base_only,
        &mut |event| {
            if let Some(g) = gifs.as_mut() {
                g.observe(event);
            }
        },
    )?;
    let gifs = gifs.map(|g| g.finish()).transpose()?;
    // Task progress, where the env is a built-in sim (read from its state).
    let progress = match env.sim().and_then(expo_sim::scripted) {
        Some(task) => format!(
            ", mean best progress {:.2} of {}",
            out.mean_progress,
            task.progress_max()
        ),
        None => String::new(),
    };
    let (lo, hi) = wilson_interval(out.successes, args.trials);
    if let Some(path) = &args.json {
        let record = expo_learner::suite::FinalEval {
            trials: args.trials,
            successes: out.successes,
            low: lo,
            high: hi,
            online_steps: state.online_steps,
            wall_s: state.wall_s,
        };
        let tmp = path.with_extension("json.tmp");
        std::fs::write(&tmp, serde_json::to_string_pretty(&record)?)
            .and_then(|_| std::fs::rename(&tmp, path))
            .with_context(|| format!("write {}", path.display()))?;
    }
    println!(
        "{}/{} successes (95% interval {:.1}-{:.1}%; {} policy, checkpoint at {} online steps, mean length {:.1} steps{progress})",
        out.successes,
        args.trials,
        100.0 * lo,
        100.0 * hi,
        match (args.base_only, cfg.algorithm) {
            (true, _) => "base".to_string(),
            (false, Algorithm::ExpoFt) => "EXPO-FT".to_string(),
            (false, other) => other.to_string(),
        },
        state.online_steps,
        out.mean_length,
    );
    if !out.failed.is_empty() {
        let list: Vec<String> = out
            .failed
            .iter()
            .map(|(i, p)| format!("{i} ({p:.2})"))
            .collect();
        println!(
            "failed trials (evaluation seed {} + index; best progress): {}",
            expo_learner::train::EVAL_SEED_BASE,
            list.join(", ")
        );
    }
    if let (Some((paths, sheet)), Some(dir)) = (gifs, &args.failure_gifs) {
        println!(
            "wrote {} GIF(s) of the failed trials to {}{}",
            paths.len(),
            dir.display(),
            if sheet.is_some() {
                " and their frames in failures.png"
            } else {
                ""
            }
        );
    }
    Ok(())
}

/// The Wilson score interval (95%) of a success rate of `k` in `n` trials.
pub fn wilson_interval(k: usize, n: usize) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let (k, n, z) = (k as f64, n as f64, 1.959_964);
    let p = k / n;
    let denom = 1.0 + z * z / n;
    let centre = (p + z * z / (2.0 * n)) / denom;
    let half = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / denom;
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

/// How `train` and `serve` open their run directory.
pub struct Opening {
    pub resume: bool,
    /// A --config or --seed was given (checked against a resumed run's).
    pub config_given: bool,
    pub quarantine_damaged: bool,
    pub progress: bool,
}

/// Opens (or resumes) the run in `out`: refuses a resume whose given
/// config differs from the run's own, moves damaged episode files aside
/// when asked, and names the way forward when one blocks the resume.
pub fn open_run<A: Agent>(
    cfg: TrainConfig,
    out: &Path,
    how: Opening,
    make: &MakeAgent<A>,
) -> Result<Trainer<A>> {
    if how.resume && how.config_given {
        if let Some(dir) = checkpoint::locate(&out.join("checkpoint")) {
            let theirs = checkpoint::load_config(&dir)?;
            if theirs != cfg {
                anyhow::bail!(
                    "--resume continues {} with the config it was started with \
                     ({}/config.toml), which differs from the --config/--seed given; drop \
                     them to resume, or start a new run with another --out",
                    out.display(),
                    dir.display()
                );
            }
        }
    }
    if how.quarantine_damaged {
        for q in expo_learner::quarantine_damaged(out)? {
            eprintln!(
                "quarantined episode {} ({} bytes) to {}: the run goes on without its {} \
                 intact steps",
                q.id,
                q.bytes,
                q.to.display(),
                q.intact_steps
            );
        }
    }
    match Trainer::open_with(cfg, out, how.resume, how.progress, make) {
        Err(e) if e.is_damaged_episode() => Err(anyhow::Error::new(e).context(format!(
            "the replay of {} holds a damaged episode file; nothing was changed. \
             Resuming with --quarantine-damaged moves it to replay/quarantine/ and says how \
             many steps that leaves out",
            out.display()
        ))),
        other => Ok(other?),
    }
}

#[cfg(test)]
mod tests {
    use super::wilson_interval;

    #[test]
    fn the_wilson_interval_matches_its_known_values() {
        // 98/100: 93.0-99.4%; 30/30: 88.6-100%; 0/10: 0-27.8%.
        let (lo, hi) = wilson_interval(98, 100);
        assert!(
            (lo - 0.9300).abs() < 5e-4 && (hi - 0.9945).abs() < 5e-4,
            "{lo} {hi}"
        );
        let (lo, hi) = wilson_interval(30, 30);
        assert!((lo - 0.8865).abs() < 5e-4 && hi == 1.0, "{lo} {hi}");
        let (lo, hi) = wilson_interval(0, 10);
        assert!(lo == 0.0 && (hi - 0.2775).abs() < 5e-4, "{lo} {hi}");
    }
}
