//! `expo-ft`: one binary, one subcommand per job.

mod bench;
mod bench_pi05;
mod bench_serve;
mod demos;
mod lerobot;
mod media;
mod net;
mod qbias;
mod suite;
mod train;

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand, ValueEnum};

#[derive(Parser)]
#[command(
    name = "expo-ft",
    version,
    about = "Sample-efficient RL finetuning of robot policies (EXPO-FT)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

/// Built-in simulated tasks.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum Task {
    CubePick,
    Insert,
    PoolShot,
}

impl Task {
    pub fn name(self) -> &'static str {
        match self {
            Task::CubePick => "cube-pick",
            Task::Insert => "insert",
            Task::PoolShot => "pool-shot",
        }
    }

    /// The task's env from its config file (defaults when absent).
    pub fn sim(self, config: Option<&PathBuf>) -> Result<Box<dyn expo_sim::ScriptedTask>> {
        Ok(match (self, config) {
            (Task::CubePick, c) => Box::new(expo_sim::CubePick::new(load_config(c)?)?),
            (Task::Insert, Some(p)) => Box::new(expo_sim::Insert::new(
                expo_sim::InsertConfig::from_file(p)?,
            )?),
            (Task::Insert, None) => Box::new(expo_sim::Insert::new(Default::default())?),
            (Task::PoolShot, Some(p)) => Box::new(expo_sim::PoolShot::new(
                expo_sim::PoolShotConfig::from_file(p)?,
            )?),
            (Task::PoolShot, None) => Box::new(expo_sim::PoolShot::new(Default::default())?),
        })
    }
}

#[derive(Subcommand)]
enum Command {
    /// Train EXPO-FT: demos -> SFT -> online RL with interventions -> evaluations.
    Train(train::TrainArgs),
    /// The learner as a server: remote actors on /actor, openpi clients on /.
    Serve(net::ServeArgs),
    /// A simulated actor that trains against `expo-ft serve`.
    Act(net::ActArgs),
    /// Evaluate a checkpoint over N trials without interventions.
    Eval(train::EvalArgs),
    /// The comparison: tasks x methods x seeds, each cell a resumable run,
    /// then results.md, results.csv and a figure per task.
    Suite(suite::SuiteArgs),
    /// Redraw a run's curves.png from its metrics.jsonl and evals.jsonl,
    /// or draw several runs' curves in one figure (`--compare`).
    Plot {
        /// The run directory.
        #[arg(long, required_unless_present = "compare", conflicts_with = "compare")]
        run: Option<PathBuf>,
        /// Run directories to draw together: success rate (periodic
        /// evaluations) and intervention rate against online steps, a line
        /// per run. Needs `--out`.
        #[arg(long, num_args = 1.., requires = "out")]
        compare: Vec<PathBuf>,
        /// Names of the compared runs' lines, in order (default: the run
        /// directories' names).
        #[arg(long, value_delimiter = ',')]
        labels: Vec<String>,
        /// The comparison figure (PNG).
        #[arg(long)]
        out: Option<PathBuf>,
        /// The comparison's title (its panels' titles start with it).
        #[arg(long, default_value = "runs compared")]
        title: String,
    },
    /// Write runs' TensorBoard events (<run>/tb/) from their metrics.jsonl
    /// and evals.jsonl (training writes them as it goes; this is for runs
    /// from before, or after editing the JSON lines).
    Tensorboard {
        /// Run directories.
        #[arg(required = true)]
        runs: Vec<PathBuf>,
    },
    /// Write a run's episodes (demos, online, human segments) as a
    /// LeRobotDataset v3.0.
    ExportLerobot(lerobot::ExportArgs),
    /// Read a LeRobotDataset v3.0 into an episode store as demonstrations.
    ImportLerobot(lerobot::ImportArgs),
    /// Record scripted-expert demonstrations into an episode store.
    CollectDemos(demos::CollectArgs),
    /// Render a stored episode to an animated GIF (both cameras side by side).
    Render(media::RenderArgs),
    /// Measure throughput (env steps per second with and without cameras).
    Bench(bench::BenchArgs),
    /// A run's TD target against the Monte-Carlo return of the same steps.
    QBias(qbias::QBiasArgs),
    /// Report the linked libtorch and the devices it sees.
    Doctor,
}

/// Keeps freed memory in the heap: libtorch's large temporaries (the
/// encoders' activations, tens of MB each) would otherwise come from fresh
/// `mmap`s and go back to the kernel on every free, about 3 million page
/// faults per `bench learner` run (an update round 13% slower). glibc only;
/// elsewhere the allocator's defaults stand.
fn keep_freed_memory_in_the_heap() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets allocator parameters; it runs before any
    // other thread exists.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20); // glibc's largest
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
    }
}

fn main() -> Result<()> {
    keep_freed_memory_in_the_heap();
    match Cli::parse().command {
        Command::Train(args) => train::train(&args),
        Command::Serve(args) => net::serve(&args),
        Command::Act(args) => net::act(&args),
        Command::Eval(args) => train::eval(&args),
        Command::Suite(args) => suite::suite(&args),
        Command::Plot {
            run,
            compare,
            labels,
            out,
            title,
        } => match (run, out) {
            (Some(run), _) => {
                expo_learner::write_curves(&run)?;
                println!("wrote {}", run.join("curves.png").display());
                Ok(())
            }
            (None, Some(out)) => plot_compare(&compare, &labels, &title, &out),
            (None, None) => anyhow::bail!("give --run, or --compare with --out"),
        },
        Command::Tensorboard { runs } => {
            for run in &runs {
                let file = expo_learner::write_tensorboard(run)?;
                println!("wrote {}", file.display());
            }
            if let Some(parent) = runs[0].parent() {
                println!("view: tensorboard --logdir {}", parent.display());
            }
            Ok(())
        }
        Command::ExportLerobot(args) => lerobot::export(&args),
        Command::ImportLerobot(args) => lerobot::import(&args),
        Command::CollectDemos(args) => demos::collect(&args),
        Command::Render(args) => media::render_episode(&args),
        Command::Bench(args) => bench::run(&args),
        Command::QBias(args) => qbias::q_bias(&args),
        Command::Doctor => {
            let info = expo_nets::torch_info();
            println!("libtorch: linked (tch 0.24, torch 2.11.0)");
            println!("threads:  {}", info.threads);
            println!(
                "libtorch_cuda.so: {}",
                if info.cuda_backend_loaded {
                    "loaded"
                } else {
                    "not on the library path (CPU build)"
                }
            );
            println!(
                "cuda:     {} ({} device(s), cuDNN {})",
                if info.cuda_available {
                    "available"
                } else {
                    "not available"
                },
                info.cuda_devices,
                if info.cudnn_available { "yes" } else { "no" }
            );
            let decoders = expo_lerobot::video::decoders();
            if decoders.is_empty() {
                println!("video:    not in this build (expo-lerobot without `video`)");
            } else {
                let list: Vec<String> = decoders
                    .iter()
                    .map(|(name, found)| format!("{name} {}", if *found { "yes" } else { "no" }))
                    .collect();
                println!("video:    FFmpeg decoders: {}", list.join(", "));
            }
            Ok(())
        }
    }
}

/// Loads a task config from a TOML file, or the defaults.
pub fn load_config(path: Option<&PathBuf>) -> Result<expo_sim::CubePickConfig> {
    Ok(match path {
        Some(p) => expo_sim::CubePickConfig::from_file(p)?,
        None => expo_sim::CubePickConfig::default(),
    })
}

/// `expo-ft plot --compare`: the runs' curves in one figure.
fn plot_compare(
    runs: &[PathBuf],
    labels: &[String],
    title: &str,
    out: &std::path::Path,
) -> Result<()> {
    if !labels.is_empty() && labels.len() != runs.len() {
        anyhow::bail!(
            "--labels names {} line(s) for {} run(s): give one per run, in order",
            labels.len(),
            runs.len()
        );
    }
    let mut curves = Vec::with_capacity(runs.len());
    for (i, run) in runs.iter().enumerate() {
        let name = labels.get(i).cloned().unwrap_or_else(|| {
            run.file_name().map_or_else(
                || run.display().to_string(),
                |n| n.to_string_lossy().into_owned(),
            )
        });
        curves.push((name, expo_learner::suite::RunCurves::read(run)?));
    }
    let panels = expo_learner::suite::compare_panels(title, &curves);
    expo_learner::plot::write_png(out, &panels)
        .with_context(|| format!("write {}", out.display()))?;
    println!("wrote {} ({} runs)", out.display(), runs.len());
    Ok(())
}
