//! `expo-ft export-lerobot` and `expo-ft import-lerobot`: LeRobotDataset
//! v3.0 out of and into episode stores.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::Args;
use expo_core::Episode;
use expo_learner::TrainConfig;
use expo_replay::{EpisodeStore, StoreHeader};

#[derive(Args)]
pub struct ExportArgs {
    /// A run directory (its `replay/`) or an episode store.
    pub run: PathBuf,
    /// The dataset directory to write (must not exist, or be empty).
    #[arg(long)]
    pub out: PathBuf,
    /// Control rate of the episodes, Hz (default: the run's config).
    #[arg(long)]
    pub fps: Option<f64>,
    /// LeRobot's `robot_type` field.
    #[arg(long, default_value = "expo-ft-sim")]
    pub robot_type: String,
}

#[derive(Args)]
pub struct ImportArgs {
    /// A LeRobotDataset v3.0 directory (meta/, data/).
    pub dataset: PathBuf,
    /// The episode store to write the demonstrations into (created when
    /// absent; an existing one must have the same cameras, state and
    /// actions), or a run directory (into its `replay/`, cameras resized to
    /// the run's).
    #[arg(long)]
    pub out: PathBuf,
    /// Which features become cameras, state and action (TOML; see
    /// docs/lerobot.md). LeRobot's usual names when absent.
    #[arg(long)]
    pub map: Option<PathBuf>,
    /// The task name of a new store (default `lerobot:<dataset dir name>`).
    #[arg(long)]
    pub task: Option<String>,
}

/// The store under `path`: `path/replay` for a run, else `path`.
fn store_dir(path: &Path) -> PathBuf {
    if path.join("replay/store.json").exists() {
        path.join("replay")
    } else {
        path.to_path_buf()
    }
}

pub fn export(args: &ExportArgs) -> Result<()> {
    let dir = store_dir(&args.run);
    let store = EpisodeStore::open(&dir).with_context(|| format!("open {}", dir.display()))?;
    let fps = match args.fps {
        Some(f) if f > 0.0 && f.is_finite() => f,
        Some(f) => bail!("--fps must be a positive rate, got {f}"),
        None => {
            let cfg_path = args.run.join("config.toml");
            if !cfg_path.exists() {
                bail!(
                    "{} has no config.toml to take the control rate from: pass --fps",
                    args.run.display()
                );
            }
            f64::from(TrainConfig::from_file(&cfg_path)?.task.control_hz)
        }
    };
    let t = Instant::now();
    let (episodes, incomplete) = store.load_complete()?;
    if !incomplete.is_empty() {
        eprintln!(
            "note: {} unfinished episode(s) left out (ids {:?})",
            incomplete.len(),
            incomplete
        );
    }
    let header = store.header();
    let task = header.task.clone();
    let report = expo_lerobot::write(
        &episodes,
        &header.observation_spec,
        &header.action_spec,
        fps,
        Some(&args.robot_type),
        &args.out,
        &|_: &Episode| task.clone(),
    )?;
    let secs = t.elapsed().as_secs_f64();
    println!(
        "wrote {} episodes, {} frames ({} data file(s), {:.1} MB) to {} in {secs:.1} s ({:.0} frames/s)",
        report.episodes,
        report.frames,
        report.data_files,
        report.bytes as f64 / 1e6,
        args.out.display(),
        report.frames as f64 / secs.max(1e-9)
    );
    Ok(())
}

pub fn import(args: &ImportArgs) -> Result<()> {
    let mapping = match &args.map {
        Some(p) => expo_lerobot::Mapping::from_toml_str(
            &std::fs::read_to_string(p).with_context(|| format!("read {}", p.display()))?,
        )?,
        None => expo_lerobot::Mapping::default(),
    };
    let dir = store_dir(&args.out);
    // A run's replay has one writer at a time: not while a trainer holds it.
    let _lock = if dir != args.out {
        Some(expo_learner::train::lock_run_dir(&args.out)?)
    } else {
        None
    };
    let t = Instant::now();
    let existing = dir
        .join("store.json")
        .exists()
        .then(|| EpisodeStore::open(&dir))
        .transpose()?;
    let name = args.dataset.file_name().map_or_else(
        || "dataset".to_string(),
        |n| n.to_string_lossy().into_owned(),
    );
    let task = match &existing {
        Some(s) => s.header().task.clone(),
        None => args.task.clone().unwrap_or(format!("lerobot:{name}")),
    };
    let target = existing
        .as_ref()
        .map(|s| (&s.header().observation_spec, &s.header().action_spec));
    let imported = expo_lerobot::read(&args.dataset, &mapping, target, &task)?;
    let store = match existing {
        Some(s) => s,
        None => EpisodeStore::create_or_open(
            &dir,
            StoreHeader::new(
                &task,
                imported.observation_spec.clone(),
                imported.action_spec.clone(),
            ),
        )?,
    };
    let mut frames = 0;
    for mut ep in imported.episodes {
        ep.meta.id = store.next_id()?;
        frames += ep.len();
        store.write_episode(&ep)?;
    }
    let secs = t.elapsed().as_secs_f64();
    println!(
        "imported {} episodes, {frames} frames into {} in {secs:.1} s ({:.0} frames/s)",
        imported.episode_tasks.len(),
        dir.display(),
        frames as f64 / secs.max(1e-9)
    );
    if !imported.unused_features.is_empty() {
        println!("not imported: {}", imported.unused_features.join(", "));
    }
    Ok(())
}
