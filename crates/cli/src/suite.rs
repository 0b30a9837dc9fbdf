//! `expo-ft suite`: the comparison matrix (tasks x methods x seeds), each
//! cell an `expo-ft train` run in its own directory, then a 100-trial
//! evaluation of its final checkpoint, then one report over the finished
//! cells (crates/learner/src/suite.rs).

use std::collections::VecDeque;
use std::path::PathBuf;
use std::process::Command;
use std::sync::Mutex;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::Args;
use expo_learner::suite::{
    plan, read_cell, recorded_cells, write_report, Cell, CellResult, Method,
};

#[derive(Args)]
pub struct SuiteArgs {
    /// Tasks, comma-separated (cube-pick, insert, pool-shot).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "cube-pick,insert,pool-shot"
    )]
    pub tasks: Vec<String>,
    /// Methods, comma-separated: expo-ft, sft, hg-dagger, hil-serl, dsrl,
    /// and the EXPO-FT ablations frozen-base, no-interventions,
    /// half-interventions, replan-C, n-step-N.
    #[arg(long, value_delimiter = ',', default_value = "expo-ft,sft,hg-dagger")]
    pub methods: Vec<String>,
    /// Seeds per cell (0..K).
    #[arg(long, default_value_t = 3)]
    pub seeds: u64,
    /// Online steps of every cell (default: each task's preset, the
    /// paper's budget).
    #[arg(long)]
    pub budget: Option<u64>,
    /// The suite's directory: a run directory per cell, and the report.
    #[arg(long, default_value = "runs/suite")]
    pub out: PathBuf,
    /// Trials of each cell's final evaluation.
    #[arg(long, default_value_t = 100)]
    pub trials: usize,
    /// Cells run side by side.
    #[arg(long, default_value_t = 2)]
    pub jobs: usize,
    /// libtorch threads of each cell.
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// A directory kept in git (e.g. docs/suite): each finished cell's
    /// config, final evaluation and logs are copied there, cells it holds
    /// are restored from it rather than run again, and the report is
    /// written there too. A suite goes on across machines this way.
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// Write the report from the finished cells only; run nothing.
    #[arg(long)]
    pub report_only: bool,
    /// Every cell at the tiny test sizes (16x16 cameras, 2 demos, tiny
    /// nets, at most 200 online steps): checks the machinery in seconds.
    #[arg(long)]
    pub smoke: bool,
}

pub fn suite(args: &SuiteArgs) -> Result<()> {
    if args.jobs == 0 || args.threads == 0 || args.seeds == 0 || args.trials == 0 {
        bail!("--jobs, --threads, --seeds and --trials must each be at least 1");
    }
    let methods = args
        .methods
        .iter()
        .map(|m| m.parse::<Method>())
        .collect::<Result<Vec<_>, _>>()?;
    let cells = plan(&args.out, &args.tasks, &methods, args.seeds);
    // Every cell's config first: a bad task or method stops the suite
    // before anything runs.
    for cell in &cells {
        cell.config(args.budget, args.smoke)
            .with_context(|| format!("{}/{}/s{}", cell.task, cell.method, cell.seed))?;
    }
    std::fs::create_dir_all(&args.out).with_context(|| format!("create {}", args.out.display()))?;
    if let Some(record) = &args.record {
        let mut restored = 0;
        for cell in &cells {
            restored += usize::from(cell.restore_record(record)?);
        }
        if restored > 0 {
            println!(
                "suite: {restored} finished cell(s) restored from {}",
                record.display()
            );
        }
        // Cells finished here by a suite run without the record (or before
        // it was given) go into it too, so the record holds them all.
        let mut recorded = 0;
        for cell in cells
            .iter()
            .filter(|c| c.finished() && !c.recorded_in(record))
        {
            cell.save_record(record)?;
            recorded += 1;
        }
        if recorded > 0 {
            println!(
                "suite: {recorded} finished cell(s) recorded into {}",
                record.display()
            );
        }
    }
    let todo: VecDeque<&Cell> = cells.iter().filter(|c| !c.finished()).collect();
    println!(
        "suite: {} cells ({} finished, {} to run), {} at a time, {} libtorch thread(s) each, in {}",
        cells.len(),
        cells.len() - todo.len(),
        todo.len(),
        args.jobs,
        args.threads,
        args.out.display()
    );
    if !args.report_only && !todo.is_empty() {
        run_cells(args, todo)?;
    }
    let finished: Vec<&Cell> = cells.iter().filter(|c| c.finished()).collect();
    let results = finished
        .iter()
        .map(|c| read_cell(c))
        .collect::<Result<Vec<_>, _>>()?;
    let command = format!(
        "expo-ft suite --tasks {} --methods {} --seeds {}{} --trials {}",
        args.tasks.join(","),
        args.methods.join(","),
        args.seeds,
        args.budget
            .map(|b| format!(" --budget {b}"))
            .unwrap_or_default(),
        args.trials
    ) + if args.smoke { " --smoke" } else { "" }
        + &args
            .record
            .as_ref()
            .map(|r| format!(" --record {}", r.display()))
            .unwrap_or_default();
    let report = |dir: &std::path::Path, results: &[CellResult], command: &str| -> Result<()> {
        std::fs::create_dir_all(dir).with_context(|| format!("create {}", dir.display()))?;
        write_report(dir, results, command)?;
        println!(
            "report of {} finished cells: {}/results.md, results.csv, <task>.png",
            results.len(),
            dir.display()
        );
        Ok(())
    };
    report(&args.out, &results, &command)?;
    // The record's report covers every cell it holds, this suite's and
    // those recorded by earlier ones.
    if let Some(record) = &args.record {
        let all = recorded_cells(record)?
            .iter()
            .map(read_cell)
            .collect::<Result<Vec<_>, _>>()?;
        report(
            record,
            &all,
            &format!(
                "{command} (with the cells recorded in {} before it)",
                record.display()
            ),
        )?;
    }
    if results.len() < cells.len() {
        bail!(
            "{} of {} cells are not finished (see each cell's train.log); run the same \
             command again to go on",
            cells.len() - results.len(),
            cells.len()
        );
    }
    Ok(())
}

/// Runs the cells `jobs` at a time; a failed cell is reported and the
/// others go on.
fn run_cells(args: &SuiteArgs, todo: VecDeque<&Cell>) -> Result<()> {
    let exe = std::env::current_exe().context("locating the expo-ft binary")?;
    let total = todo.len();
    let queue = Mutex::new(todo);
    let failures = Mutex::new(Vec::new());
    let done = Mutex::new(0usize);
    std::thread::scope(|scope| {
        for _ in 0..args.jobs.min(total) {
            scope.spawn(|| loop {
                let cell = {
                    let mut q = queue.lock().unwrap_or_else(|p| p.into_inner());
                    match q.pop_front() {
                        Some(c) => c,
                        None => break,
                    }
                };
                let name = format!("{}/{}/s{}", cell.task, cell.method, cell.seed);
                println!("suite: {name}: training ({})", cell.run_dir().display());
                let start = Instant::now();
                let result = run_cell(&exe, args, cell);
                let mut n = done.lock().unwrap_or_else(|p| p.into_inner());
                *n += 1;
                match result {
                    Ok(line) => println!(
                        "suite: [{n}/{total}] {name}: {line} ({:.1} min)",
                        start.elapsed().as_secs_f64() / 60.0
                    ),
                    Err(e) => {
                        println!("suite: [{n}/{total}] {name}: FAILED: {e:#}");
                        failures
                            .lock()
                            .unwrap_or_else(|p| p.into_inner())
                            .push(name);
                    }
                }
            });
        }
    });
    let failures = failures.into_inner().unwrap_or_else(|p| p.into_inner());
    if !failures.is_empty() {
        println!(
            "suite: {} cell(s) failed: {}",
            failures.len(),
            failures.join(", ")
        );
    }
    Ok(())
}

/// One cell: its config, `expo-ft train` (resuming), then the final
/// evaluation into `final-eval.json`. Returns the evaluation's line.
fn run_cell(exe: &std::path::Path, args: &SuiteArgs, cell: &Cell) -> Result<String> {
    std::fs::create_dir_all(&cell.dir)?;
    let cfg = cell.config(args.budget, args.smoke)?;
    let config = cell.dir.join("config.toml");
    std::fs::write(&config, cfg.to_toml()?)
        .with_context(|| format!("write {}", config.display()))?;
    let log = |name: &str| -> Result<std::fs::File> {
        let path = cell.dir.join(name);
        std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .with_context(|| format!("open {}", path.display()))
    };
    let threads = args.threads.to_string();
    let train = Command::new(exe)
        .arg("train")
        .arg("--config")
        .arg(&config)
        .arg("--out")
        .arg(cell.run_dir())
        .args(["--resume", "--quiet"])
        .env("OMP_NUM_THREADS", &threads)
        .stdout(log("train.log")?)
        .stderr(log("train.log")?)
        .status()
        .context("starting expo-ft train")?;
    if !train.success() {
        bail!(
            "expo-ft train exited with {train}; see {}",
            cell.dir.join("train.log").display()
        );
    }
    let out = Command::new(exe)
        .arg("eval")
        .arg("--checkpoint")
        .arg(cell.run_dir().join("checkpoint"))
        .arg("--trials")
        .arg(args.trials.to_string())
        .arg("--json")
        .arg(cell.final_path())
        .args(cell.method.base_only().then_some("--base-only"))
        .env("OMP_NUM_THREADS", &threads)
        .output()
        .context("starting expo-ft eval")?;
    std::fs::write(
        cell.dir.join("eval.log"),
        [&out.stdout[..], &out.stderr[..]].concat(),
    )?;
    if !out.status.success() {
        bail!(
            "expo-ft eval exited with {}; see {}",
            out.status,
            cell.dir.join("eval.log").display()
        );
    }
    if let Some(record) = &args.record {
        cell.save_record(record)?;
    }
    let text = String::from_utf8_lossy(&out.stdout);
    Ok(text.lines().next().unwrap_or_default().to_string())
}
