//! The comparison suite (`expo-ft suite`): tasks x methods x seeds, each
//! cell a normal run directory (`<out>/<task>/<method>/s<seed>/run`), so a
//! cell resumes like any run and a finished one is not run again; then one
//! report over every finished cell: `results.md`, `results.csv` and a
//! `<task>.png` per task (success and intervention rate against online
//! steps, a line per method).
//!
//! Methods are what a cell's config is: the task's preset, changed as the
//! method says (the RL baselines by its `algorithm`).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use expo_algos::Algorithm;

use crate::plot::{self, Panel, Series};
use crate::{LearnerError, Schedule, TrainConfig};

/// The tasks a suite can run, with their presets.
pub const TASKS: &[(&str, &str)] = &[
    (
        "cube-pick",
        include_str!("../../../configs/train-cube-pick.toml"),
    ),
    ("insert", include_str!("../../../configs/train-insert.toml")),
    (
        "pool-shot",
        include_str!("../../../configs/train-pool-shot.toml"),
    ),
];

/// A method of the comparison: EXPO-FT, a baseline or an ablation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Method {
    /// The task's preset as it is.
    ExpoFt,
    /// The base policy after imitation only: no online phase.
    Sft,
    /// EXPO-FT without the simulated human.
    NoInterventions,
    /// EXPO-FT with half the human's step budget.
    HalfInterventions,
    /// EXPO-FT replanning every C steps (H grows to C where C > H).
    Replan(usize),
    /// EXPO-FT with an n-step chunk return.
    NStep(usize),
    /// HG-DAgger: the base policy imitates the demonstrations and the
    /// human's segments; no reward, no critic.
    HgDagger,
    /// EXPO-FT with the base policy frozen online (no base steps).
    FrozenBase,
    /// HIL-SERL: RLPD from scratch with the human's interventions.
    HilSerl,
    /// DSRL: SAC over the frozen SFT base's input noise, no interventions.
    Dsrl,
}

/// Every method name `--methods` takes.
pub const METHOD_NAMES: &[&str] = &[
    "expo-ft",
    "sft",
    "no-interventions",
    "half-interventions",
    "replan-4",
    "replan-8",
    "replan-16",
    "n-step-1",
    "n-step-3",
    "frozen-base",
    "hg-dagger",
    "hil-serl",
    "dsrl",
];

impl std::str::FromStr for Method {
    type Err = LearnerError;

    fn from_str(s: &str) -> Result<Self, LearnerError> {
        let num = |p: &str| s.strip_prefix(p).and_then(|n| n.parse::<usize>().ok());
        Ok(match s {
            "expo-ft" => Method::ExpoFt,
            "sft" => Method::Sft,
            "no-interventions" => Method::NoInterventions,
            "half-interventions" => Method::HalfInterventions,
            "frozen-base" => Method::FrozenBase,
            "hg-dagger" => Method::HgDagger,
            "hil-serl" => Method::HilSerl,
            "dsrl" => Method::Dsrl,
            _ => match (num("replan-"), num("n-step-")) {
                (Some(c), _) if c >= 1 => Method::Replan(c),
                (_, Some(n)) if n >= 1 => Method::NStep(n),
                _ => {
                    return Err(LearnerError::Config(format!(
                        "unknown method {s:?}; expected one of {} (replan-C and n-step-N \
                         take any C, N >= 1)",
                        METHOD_NAMES.join(", ")
                    )))
                }
            },
        })
    }
}

impl std::fmt::Display for Method {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Method::ExpoFt => f.write_str("expo-ft"),
            Method::Sft => f.write_str("sft"),
            Method::NoInterventions => f.write_str("no-interventions"),
            Method::HalfInterventions => f.write_str("half-interventions"),
            Method::Replan(c) => write!(f, "replan-{c}"),
            Method::NStep(n) => write!(f, "n-step-{n}"),
            Method::FrozenBase => f.write_str("frozen-base"),
            Method::HgDagger => f.write_str("hg-dagger"),
            Method::HilSerl => f.write_str("hil-serl"),
            Method::Dsrl => f.write_str("dsrl"),
        }
    }
}

impl Method {
    /// Whether the final evaluation runs the base policy alone (the
    /// imitation-only methods, which train no critic).
    pub fn base_only(self) -> bool {
        matches!(self, Method::Sft | Method::HgDagger)
    }

    /// Changes a task's preset into this method's config.
    pub fn apply(self, cfg: &mut TrainConfig) -> Result<(), LearnerError> {
        match self {
            Method::ExpoFt => {}
            Method::Sft => cfg.online.steps = 0,
            Method::NoInterventions => cfg.human.enabled = false,
            Method::HalfInterventions => cfg.human.budget_steps /= 2,
            Method::Replan(c) => {
                let a = &mut cfg.agent;
                a.replan = c;
                if c > a.horizon {
                    a.horizon = c;
                    a.base.horizon = c as i64;
                }
            }
            Method::NStep(n) => cfg.agent.n_step = n,
            Method::HgDagger => {
                cfg.agent.imitation_only = true;
                cfg.agent.base_data = expo_algos::expo_ft::BaseData::DemosAndHuman;
            }
            Method::FrozenBase => cfg.agent.base_steps = 0,
            // The paper's appendix: RLPD from scratch (no imitation phase),
            // one action per decision as HIL-SERL acts, the human's
            // interventions on, about one critic step per env step (UTD 10
            // rounds every 10 steps; the paper's asynchronous learner
            // averaged one optimizer step per env step).
            Method::HilSerl => {
                cfg.algorithm = Algorithm::HilSerl;
                cfg.sft.steps = 0;
                let a = &mut cfg.agent;
                a.replan = 1;
                a.horizon = 1;
                a.base.horizon = 1;
                cfg.online.schedule = Schedule::PerStep { every: 10 };
            }
            // DSRL steers the SFT base's noise and cannot take the human's
            // actions online (the paper, related work): no interventions;
            // the same update rate as HIL-SERL.
            Method::Dsrl => {
                cfg.algorithm = Algorithm::Dsrl;
                cfg.human.enabled = false;
                cfg.online.schedule = Schedule::PerStep { every: 10 };
            }
        }
        cfg.validate()
    }
}

/// The preset of a suite task.
pub fn task_preset(task: &str) -> Result<TrainConfig, LearnerError> {
    let (_, text) = TASKS
        .iter()
        .find(|(name, _)| *name == task)
        .ok_or_else(|| {
            let names: Vec<&str> = TASKS.iter().map(|(n, _)| *n).collect();
            LearnerError::Config(format!(
                "unknown suite task {task:?}; expected one of {}",
                names.join(", ")
            ))
        })?;
    TrainConfig::from_toml(text)
}

/// One cell of the matrix.
#[derive(Clone, Debug, PartialEq)]
pub struct Cell {
    pub task: String,
    pub method: Method,
    pub seed: u64,
    /// `<out>/<task>/<method>/s<seed>`.
    pub dir: PathBuf,
}

impl Cell {
    /// The cell's run directory.
    pub fn run_dir(&self) -> PathBuf {
        self.dir.join("run")
    }

    /// Where the final evaluation is recorded (its presence marks the cell
    /// finished).
    pub fn final_path(&self) -> PathBuf {
        self.dir.join("final-eval.json")
    }

    pub fn finished(&self) -> bool {
        self.final_path().is_file()
    }

    /// The cell's training config: the task's preset, the method, the seed,
    /// `budget` online steps where given (not for `sft`), and with `smoke`
    /// [`TrainConfig::tiny`]'s sizes (a check that the suite runs end to end
    /// in seconds, not a result).
    pub fn config(&self, budget: Option<u64>, smoke: bool) -> Result<TrainConfig, LearnerError> {
        let mut cfg = task_preset(&self.task)?;
        cfg.seed = self.seed;
        if let Some(b) = budget {
            cfg.online.steps = b;
        }
        if smoke {
            cfg.make_tiny();
        }
        self.method.apply(&mut cfg)?;
        Ok(cfg)
    }
}

/// What a finished cell's record holds, relative to its directory: its
/// config, its final evaluation and the two logs the report reads (a few
/// hundred KB, small enough to commit, so a suite goes on across machines).
pub const RECORD_FILES: &[&str] = &[
    "config.toml",
    "final-eval.json",
    "run/evals.jsonl",
    "run/metrics.jsonl",
];

impl Cell {
    /// The cell's directory under a record root (`<record>/<task>/<method>/s<seed>`).
    pub fn record_dir(&self, record: &Path) -> PathBuf {
        record
            .join(&self.task)
            .join(self.method.to_string())
            .join(format!("s{}", self.seed))
    }

    /// Whether `record` holds this cell finished.
    pub fn recorded_in(&self, record: &Path) -> bool {
        self.record_dir(record).join("final-eval.json").is_file()
    }

    /// Copies a finished cell's record files into `record`.
    pub fn save_record(&self, record: &Path) -> Result<(), LearnerError> {
        if !self.finished() {
            return Err(LearnerError::Config(format!(
                "{}: not finished (no final-eval.json), nothing to record",
                self.dir.display()
            )));
        }
        copy_files(&self.dir, &self.record_dir(record))
    }

    /// Where this cell is not finished but `record` holds it finished,
    /// copies the record in (the cell then counts as finished and is not
    /// run again). Returns whether it did.
    pub fn restore_record(&self, record: &Path) -> Result<bool, LearnerError> {
        if self.finished() || !self.recorded_in(record) {
            return Ok(false);
        }
        copy_files(&self.record_dir(record), &self.dir)?;
        Ok(true)
    }
}

/// Every finished cell a record holds (`<record>/<task>/<method>/s<seed>`
/// with its `final-eval.json`), in the plan's order: seed, task, method.
/// Directories that are not cells (a report's files, an unknown method)
/// are skipped.
pub fn recorded_cells(record: &Path) -> Result<Vec<Cell>, LearnerError> {
    let dirs = |p: &Path| -> Result<Vec<(String, PathBuf)>, LearnerError> {
        let mut out = Vec::new();
        let entries = match std::fs::read_dir(p) {
            Ok(e) => e,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(out),
            Err(e) => return Err(io(format!("read {}", p.display()))(e)),
        };
        for entry in entries {
            let entry = entry.map_err(io(format!("read {}", p.display())))?;
            if entry.path().is_dir() {
                out.push((
                    entry.file_name().to_string_lossy().into_owned(),
                    entry.path(),
                ));
            }
        }
        out.sort();
        Ok(out)
    };
    let mut cells = Vec::new();
    for (task, task_dir) in dirs(record)? {
        if task_preset(&task).is_err() {
            continue;
        }
        for (method, method_dir) in dirs(&task_dir)? {
            let Ok(method) = method.parse::<Method>() else {
                continue;
            };
            for (seed, dir) in dirs(&method_dir)? {
                let Some(seed) = seed.strip_prefix('s').and_then(|n| n.parse().ok()) else {
                    continue;
                };
                let cell = Cell {
                    task: task.clone(),
                    method,
                    seed,
                    dir,
                };
                if cell.finished() {
                    cells.push(cell);
                }
            }
        }
    }
    let order = |m: Method| METHOD_NAMES.iter().position(|n| *n == m.to_string());
    cells.sort_by_key(|c| {
        (
            c.seed,
            c.task.clone(),
            order(c.method),
            c.method.to_string(),
        )
    });
    Ok(cells)
}

/// Copies [`RECORD_FILES`] from one cell directory to another, each through
/// a temporary file and a rename, `final-eval.json` last (its presence
/// marks the cell finished, so a copy cut short is never taken for one).
fn copy_files(from: &Path, to: &Path) -> Result<(), LearnerError> {
    let mut names: Vec<&str> = RECORD_FILES.to_vec();
    names.sort_by_key(|n| *n == "final-eval.json");
    for name in names {
        let (src, dst) = (from.join(name), to.join(name));
        if !src.is_file() {
            return Err(LearnerError::Config(format!(
                "{}: missing (a cell's record needs {})",
                src.display(),
                RECORD_FILES.join(", ")
            )));
        }
        if let Some(parent) = dst.parent() {
            std::fs::create_dir_all(parent).map_err(io(format!("create {}", parent.display())))?;
        }
        let tmp = dst.with_extension("tmp");
        std::fs::copy(&src, &tmp).map_err(io(format!(
            "copy {} to {}",
            src.display(),
            tmp.display()
        )))?;
        std::fs::rename(&tmp, &dst).map_err(io(format!("rename {}", dst.display())))?;
    }
    Ok(())
}

/// The matrix in run order: seed by seed, so a stopped suite has whole
/// seeds of every cell rather than all seeds of the first cells.
pub fn plan(out: &Path, tasks: &[String], methods: &[Method], seeds: u64) -> Vec<Cell> {
    let mut cells = Vec::new();
    for seed in 0..seeds {
        for task in tasks {
            for &method in methods {
                cells.push(Cell {
                    task: task.clone(),
                    method,
                    seed,
                    dir: out
                        .join(task)
                        .join(method.to_string())
                        .join(format!("s{seed}")),
                });
            }
        }
    }
    cells
}

/// A cell's final evaluation, `final-eval.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FinalEval {
    pub trials: usize,
    pub successes: usize,
    /// The 95% Wilson interval of the success rate.
    pub low: f64,
    pub high: f64,
    pub online_steps: u64,
    /// The run's wall time, seconds (resumes add up).
    pub wall_s: f64,
}

/// What the report reads from a finished cell.
#[derive(Clone, Debug, PartialEq)]
pub struct CellResult {
    pub task: String,
    pub method: Method,
    pub seed: u64,
    /// Its run's evaluations, episodes and human steps.
    pub curves: RunCurves,
    pub online_steps: u64,
    pub control_hz: f64,
    pub final_eval: FinalEval,
    pub wall_s: f64,
}

impl CellResult {
    /// The SFT policy's score (the first evaluation).
    pub fn sft(&self) -> Option<(usize, usize)> {
        self.curves.evals.first().map(|&(_, k, n)| (k, n))
    }

    /// The last periodic evaluation.
    pub fn last(&self) -> Option<(usize, usize)> {
        self.curves.evals.last().map(|&(_, k, n)| (k, n))
    }

    /// The best periodic score and the online steps of its first
    /// occurrence.
    pub fn best(&self) -> Option<(usize, usize, u64)> {
        let best = self.curves.evals.iter().map(|e| e.1).max()?;
        self.curves
            .evals
            .iter()
            .find(|e| e.1 == best)
            .map(|&(steps, k, n)| (k, n, steps))
    }

    pub fn human_share(&self) -> f64 {
        if self.online_steps == 0 {
            0.0
        } else {
            self.curves.human_steps / self.online_steps as f64
        }
    }
}

fn io(what: String) -> impl FnOnce(std::io::Error) -> LearnerError {
    move |source| LearnerError::Io { what, source }
}

/// What a run's logs say over its online phase.
#[derive(Clone, Debug, PartialEq)]
pub struct RunCurves {
    /// (online steps, successes, trials) of every periodic evaluation.
    pub evals: Vec<(u64, usize, usize)>,
    /// (online steps at the episode's end, share of its steps a person
    /// controlled) of every online episode.
    pub episodes: Vec<(u64, f64)>,
    /// Steps a person controlled over the run.
    pub human_steps: f64,
}

impl RunCurves {
    /// From `run`'s `evals.jsonl` and `metrics.jsonl`; a missing or
    /// unreadable file is an error naming it.
    pub fn read(run: &Path) -> Result<Self, LearnerError> {
        Self::read_evals_of(run, None)
    }

    /// As [`RunCurves::read`], with only the evaluations of `policy` (its
    /// `policy` field: `sft` for the SFT policy alone) where given.
    pub fn read_evals_of(run: &Path, policy: Option<&str>) -> Result<Self, LearnerError> {
        let lines = |name: &str| {
            crate::metrics::read_lines(&run.join(name))
                .map_err(io(format!("read {}", run.join(name).display())))
        };
        let num = |v: &serde_json::Value, k: &str| v[k].as_f64().unwrap_or(0.0);
        let evals = lines("evals.jsonl")?
            .iter()
            .filter(|e| policy.is_none_or(|p| e["policy"].as_str() == Some(p)))
            .map(|e| {
                (
                    num(e, "online_steps") as u64,
                    num(e, "successes") as usize,
                    num(e, "trials") as usize,
                )
            })
            .collect();
        let metrics = lines("metrics.jsonl")?;
        let episodes = metrics
            .iter()
            .map(|m| (num(m, "online_steps") as u64, num(m, "intervention_rate")))
            .collect();
        let human_steps = metrics
            .iter()
            .map(|m| num(m, "intervention_rate") * num(m, "length"))
            .sum::<f64>()
            .round();
        Ok(Self {
            evals,
            episodes,
            human_steps,
        })
    }
}

/// Reads a finished cell (its run's logs and its final evaluation).
pub fn read_cell(cell: &Cell) -> Result<CellResult, LearnerError> {
    let run = cell.run_dir();
    let text = std::fs::read_to_string(cell.final_path())
        .map_err(io(format!("read {}", cell.final_path().display())))?;
    let final_eval: FinalEval = serde_json::from_str(&text)
        .map_err(|e| LearnerError::Config(format!("{}: {e}", cell.final_path().display())))?;
    // An SFT cell is the SFT policy alone: its run's evaluation of the
    // EXPO-FT acting rule (the untrained critic choosing) is not the cell's.
    let policy = (cell.method == Method::Sft).then_some("sft");
    let curves = RunCurves::read_evals_of(&run, policy)?;
    let cfg = cell.config(None, false)?;
    let control_hz = match (&cfg.insert, &cfg.pool_shot) {
        (Some(i), _) => f64::from(i.control_hz),
        (None, Some(p)) => f64::from(p.control_hz),
        (None, None) => f64::from(cfg.task.control_hz),
    };
    Ok(CellResult {
        task: cell.task.clone(),
        method: cell.method,
        seed: cell.seed,
        curves,
        online_steps: final_eval.online_steps,
        control_hz,
        wall_s: final_eval.wall_s,
        final_eval,
    })
}

fn frac(k: usize, n: usize) -> String {
    format!("{k}/{n}")
}

/// `results.csv`: one row per cell.
pub fn csv(results: &[CellResult]) -> String {
    let mut out = String::from(
        "task,method,seed,sft,last,best,best_at_steps,best_at_robot_min,final_successes,\
         final_trials,final_low,final_high,online_steps,human_share,wall_min\n",
    );
    for r in results {
        let (sk, sn) = r.sft().unwrap_or((0, 0));
        let (lk, ln) = r.last().unwrap_or((0, 0));
        let (bk, bn, bs) = r.best().unwrap_or((0, 0, 0));
        let f = &r.final_eval;
        let _ = writeln!(
            out,
            "{},{},{},{},{},{},{},{:.1},{},{},{:.3},{:.3},{},{:.4},{:.1}",
            r.task,
            r.method,
            r.seed,
            frac(sk, sn),
            frac(lk, ln),
            frac(bk, bn),
            bs,
            bs as f64 / r.control_hz / 60.0,
            f.successes,
            f.trials,
            f.low,
            f.high,
            r.online_steps,
            r.human_share(),
            r.wall_s / 60.0,
        );
    }
    out
}

/// `results.md`: per task a table, a row per method, every seed's figures
/// side by side.
pub fn markdown(results: &[CellResult], command: &str) -> String {
    let mut by_task: BTreeMap<&str, BTreeMap<Method, Vec<&CellResult>>> = BTreeMap::new();
    for r in results {
        by_task
            .entry(&r.task)
            .or_default()
            .entry(r.method)
            .or_default()
            .push(r);
    }
    let mut out = String::from("# Suite results\n\n");
    let _ = writeln!(out, "Command: `{command}`\n");
    out.push_str(
        "Per cell (seeds in order): the last periodic evaluation (no \
         interventions), the final checkpoint's score over the suite's \
         `--trials` with its 95% interval, the online steps (and robot minutes) to the best periodic \
         score, and the share of online steps a person controlled.\n",
    );
    for (task, methods) in &by_task {
        let _ = write!(
            out,
            "\n## {task}\n\n![{task}]({task}.png)\n\n\
             | method | seeds | last eval | final eval | steps to best | human share |\n\
             |---|---|---|---|---|---|\n"
        );
        for (method, cells) in methods {
            let join = |f: &dyn Fn(&CellResult) -> String| {
                cells.iter().map(|c| f(c)).collect::<Vec<_>>().join(", ")
            };
            let last = join(&|c| {
                let (k, n) = c.last().unwrap_or((0, 0));
                frac(k, n)
            });
            let fin = join(&|c| {
                let f = &c.final_eval;
                format!(
                    "{}/{} ({:.0}-{:.0}%)",
                    f.successes,
                    f.trials,
                    100.0 * f.low,
                    100.0 * f.high
                )
            });
            let best = join(&|c| match c.best() {
                Some((k, n, s)) => format!(
                    "{} at {s} ({:.1} min)",
                    frac(k, n),
                    s as f64 / c.control_hz / 60.0
                ),
                None => "-".into(),
            });
            let human = join(&|c| format!("{:.1}%", 100.0 * c.human_share()));
            let _ = writeln!(
                out,
                "| {method} | {} | {last} | {fin} | {best} | {human} |",
                cells.len()
            );
        }
    }
    out
}

/// Line colours, one per method in order.
const COLORS: [[u8; 3]; 8] = [
    [214, 39, 40],
    [31, 119, 180],
    [44, 160, 44],
    [255, 127, 14],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [127, 127, 127],
];

/// The mean over seeds of per-seed curves sampled at common x values
/// (each curve held at its last value past its end).
fn mean_curve(curves: &[Vec<(f64, f64)>]) -> Vec<(f64, f64)> {
    let mut xs: Vec<f64> = curves.iter().flatten().map(|p| p.0).collect();
    xs.sort_by(f64::total_cmp);
    xs.dedup();
    xs.iter()
        .map(|&x| {
            let ys: Vec<f64> = curves
                .iter()
                .filter_map(|c| c.iter().take_while(|p| p.0 <= x).last().map(|p| p.1))
                .collect();
            (x, ys.iter().sum::<f64>() / ys.len().max(1) as f64)
        })
        .filter(|p| p.1.is_finite())
        .collect()
}

/// The panels of one task's figure: success rate (periodic evaluations)
/// and intervention rate (mean of the last 10 episodes) against online
/// steps, a line per method, the mean over its seeds.
pub fn task_panels(task: &str, results: &[CellResult]) -> Vec<Panel> {
    let mut methods: BTreeMap<Method, Vec<&CellResult>> = BTreeMap::new();
    for r in results.iter().filter(|r| r.task == task) {
        methods.entry(r.method).or_default().push(r);
    }
    let lines: Vec<Line> = methods
        .iter()
        .map(|(method, cells)| {
            let n = cells.len();
            Line {
                name: format!("{method} ({n} seed{})", if n == 1 { "" } else { "s" }),
                seeds: cells.iter().map(|c| &c.curves).collect(),
            }
        })
        .collect();
    curve_panels(task, &lines)
}

/// The runs' curves side by side (`expo-ft plot --compare`): the same two
/// panels as a suite's task figure, a line per run.
pub fn compare_panels(title: &str, runs: &[(String, RunCurves)]) -> Vec<Panel> {
    let lines: Vec<Line> = runs
        .iter()
        .map(|(name, c)| Line {
            name: name.clone(),
            seeds: vec![c],
        })
        .collect();
    curve_panels(title, &lines)
}

/// One line of a figure: the mean over its seeds' curves.
struct Line<'a> {
    name: String,
    seeds: Vec<&'a RunCurves>,
}

/// Success rate (periodic evaluations) and intervention rate (mean of the
/// last 10 episodes) against online steps, a line per `lines` entry.
fn curve_panels(title: &str, lines: &[Line<'_>]) -> Vec<Panel> {
    let (mut success, mut human) = (Vec::new(), Vec::new());
    for (i, line) in lines.iter().enumerate() {
        let color = COLORS[i % COLORS.len()];
        let evals: Vec<Vec<(f64, f64)>> = line
            .seeds
            .iter()
            .map(|c| {
                c.evals
                    .iter()
                    .map(|&(s, k, n)| (s as f64, k as f64 / n.max(1) as f64))
                    .collect()
            })
            .collect();
        let mut s = Series::line(&line.name, color, mean_curve(&evals));
        s.markers = true;
        success.push(s);
        let rates: Vec<Vec<(f64, f64)>> = line
            .seeds
            .iter()
            .map(|c| {
                let eps = &c.episodes;
                (0..eps.len())
                    .map(|j| {
                        let w = &eps[j.saturating_sub(9)..=j];
                        let mean = w.iter().map(|e| e.1).sum::<f64>() / w.len() as f64;
                        (eps[j].0 as f64, mean)
                    })
                    .collect()
            })
            .collect();
        human.push(Series::line(&line.name, color, mean_curve(&rates)));
    }
    let steps = "online steps".to_string();
    vec![
        Panel {
            title: format!("{title}: success rate (periodic evaluations, no interventions)"),
            x_label: steps.clone(),
            y_label: "success rate".into(),
            y_range: Some((0.0, 1.0)),
            series: success,
        },
        Panel {
            title: format!("{title}: intervention rate (last 10 episodes)"),
            x_label: steps,
            y_label: "share of steps a person acted".into(),
            y_range: Some((0.0, 1.0)),
            series: human,
        },
    ]
}

/// Writes `results.md`, `results.csv` and one PNG per task into `out`.
pub fn write_report(out: &Path, results: &[CellResult], command: &str) -> Result<(), LearnerError> {
    let write = |name: &str, text: String| {
        std::fs::write(out.join(name), text).map_err(io(format!("write {name}")))
    };
    write("results.md", markdown(results, command))?;
    write("results.csv", csv(results))?;
    let mut tasks: Vec<&str> = results.iter().map(|r| r.task.as_str()).collect();
    tasks.dedup();
    for task in tasks {
        let path = out.join(format!("{task}.png"));
        plot::write_png(&path, &task_panels(task, results))
            .map_err(io(format!("write {}", path.display())))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_method_name_parses_back_to_itself_and_unknown_ones_are_named() {
        for name in METHOD_NAMES {
            let m: Method = name.parse().unwrap();
            assert_eq!(&m.to_string(), name);
        }
        assert_eq!("replan-12".parse::<Method>().unwrap(), Method::Replan(12));
        for bad in ["expo", "replan-0", "n-step-x", ""] {
            let err = bad.parse::<Method>().unwrap_err().to_string();
            assert!(err.contains("expo-ft, sft"), "{bad}: {err}");
        }
    }

    fn cell(task: &str, method: &str) -> Cell {
        plan(
            Path::new("/s"),
            &[task.into()],
            &[method.parse().unwrap()],
            1,
        )
        .remove(0)
    }

    #[test]
    fn a_cells_config_is_its_tasks_preset_changed_as_its_method_says() {
        let base = cell("insert", "expo-ft").config(None, false).unwrap();
        assert_eq!(base, task_preset("insert").unwrap());
        assert!(base.insert.is_some());
        let sft = cell("insert", "sft").config(Some(500), false).unwrap();
        assert_eq!(sft.online.steps, 0);
        let base_cube = cell("cube-pick", "expo-ft").config(None, false).unwrap();
        let budget = cell("cube-pick", "expo-ft")
            .config(Some(500), false)
            .unwrap();
        assert_eq!(budget.online.steps, 500);
        let r16 = cell("cube-pick", "replan-16").config(None, false).unwrap();
        assert_eq!((r16.agent.replan, r16.agent.horizon), (16, 16));
        assert_eq!(r16.agent.base.horizon, 16);
        let r4 = cell("cube-pick", "replan-4").config(None, false).unwrap();
        assert_eq!((r4.agent.replan, r4.agent.horizon), (4, 8));
        let half = cell("cube-pick", "half-interventions")
            .config(None, false)
            .unwrap();
        assert_eq!(half.human.budget_steps * 2, base.human.budget_steps);
        let none = cell("cube-pick", "no-interventions")
            .config(None, false)
            .unwrap();
        assert!(!none.human.enabled);
        let n3 = cell("cube-pick", "n-step-3").config(None, false).unwrap();
        assert_eq!(n3.agent.n_step, 3);
        assert_eq!(n3.seed, 0);
        let smoke = cell("insert", "expo-ft").config(None, true).unwrap();
        assert_eq!(smoke.insert.as_ref().unwrap().image_size, 16);
        assert_eq!(
            smoke.agent.edit_scale, 0.05,
            "smoke keeps the preset's algorithm"
        );
        let hg = cell("insert", "hg-dagger").config(None, false).unwrap();
        assert!(hg.agent.imitation_only);
        assert_eq!(
            hg.agent.base_data,
            expo_algos::expo_ft::BaseData::DemosAndHuman
        );
        assert!(Method::HgDagger.base_only() && Method::Sft.base_only());
        assert!(!Method::ExpoFt.base_only());
        let frozen = cell("cube-pick", "frozen-base")
            .config(None, false)
            .unwrap();
        assert_eq!(frozen.agent.base_steps, 0);
        let hil = cell("insert", "hil-serl").config(None, false).unwrap();
        assert_eq!(hil.algorithm, Algorithm::HilSerl);
        assert_eq!(
            (hil.sft.steps, hil.agent.replan, hil.agent.horizon),
            (0, 1, 1)
        );
        assert!(
            hil.human.enabled,
            "HIL-SERL takes the human's interventions"
        );
        assert_eq!(hil.online.schedule, Schedule::PerStep { every: 10 });
        let dsrl = cell("cube-pick", "dsrl").config(None, false).unwrap();
        assert_eq!(dsrl.algorithm, Algorithm::Dsrl);
        assert!(!dsrl.human.enabled, "DSRL cannot take the human's actions");
        assert_eq!(
            dsrl.sft.steps, base_cube.sft.steps,
            "DSRL steers the SFT base"
        );
        assert_eq!(dsrl.agent.replan, base_cube.agent.replan);
        assert!(!Method::HilSerl.base_only() && !Method::Dsrl.base_only());
        let err = task_preset("pool").unwrap_err().to_string();
        assert!(err.contains("cube-pick, insert, pool-shot"), "{err}");
    }

    #[test]
    fn the_plan_runs_seed_by_seed_with_a_directory_per_cell() {
        let methods = [Method::ExpoFt, Method::Sft];
        let cells = plan(Path::new("out"), &["a".into(), "b".into()], &methods, 2);
        assert_eq!(cells.len(), 8);
        assert!(cells[..4].iter().all(|c| c.seed == 0));
        assert_eq!(cells[1].dir, Path::new("out/a/sft/s0"));
        assert_eq!(cells[5].dir, Path::new("out/a/sft/s1"));
        assert_eq!(cells[5].run_dir(), Path::new("out/a/sft/s1/run"));
    }

    #[test]
    fn a_finished_cells_record_restores_it_finished_elsewhere_and_an_unfinished_one_has_none() {
        let tmp = tempfile::tempdir().unwrap();
        let (out, record, fresh) = (
            tmp.path().join("out"),
            tmp.path().join("record"),
            tmp.path().join("fresh"),
        );
        let methods = [Method::Sft];
        let here = plan(&out, &["insert".into()], &methods, 1).remove(0);
        std::fs::create_dir_all(here.run_dir()).unwrap();
        for name in RECORD_FILES {
            std::fs::write(here.dir.join(name), format!("{name}\n")).unwrap();
        }
        std::fs::remove_file(here.final_path()).unwrap();
        let err = here.save_record(&record).unwrap_err().to_string();
        assert!(err.contains("not finished"), "{err}");
        std::fs::write(here.final_path(), "final\n").unwrap();
        here.save_record(&record).unwrap();
        assert_eq!(
            here.record_dir(&record),
            record.join("insert").join("sft").join("s0")
        );
        let there = plan(&fresh, &["insert".into()], &methods, 1).remove(0);
        assert!(!there.finished());
        assert!(there.restore_record(&record).unwrap());
        assert!(there.finished());
        for name in RECORD_FILES {
            assert_eq!(
                std::fs::read(there.dir.join(name)).unwrap(),
                std::fs::read(here.dir.join(name)).unwrap(),
                "{name}"
            );
        }
        // Finished already: nothing copied over it.
        std::fs::write(there.final_path(), "mine\n").unwrap();
        assert!(!there.restore_record(&record).unwrap());
        assert_eq!(
            std::fs::read_to_string(there.final_path()).unwrap(),
            "mine\n"
        );
        // A record missing a log is refused by name, and leaves no final
        // evaluation behind (the cell stays unfinished).
        std::fs::remove_file(here.record_dir(&record).join("run/metrics.jsonl")).unwrap();
        let other = plan(&tmp.path().join("other"), &["insert".into()], &methods, 1).remove(0);
        let err = other.restore_record(&record).unwrap_err().to_string();
        assert!(err.contains("metrics.jsonl"), "{err}");
        assert!(!other.finished());
    }

    fn result(method: Method, seed: u64, evals: Vec<(u64, usize, usize)>) -> CellResult {
        CellResult {
            task: "insert".into(),
            method,
            seed,
            curves: RunCurves {
                evals,
                episodes: vec![(10, 1.0), (20, 0.0), (30, 0.5)],
                human_steps: 15.0,
            },
            online_steps: 300,
            control_hz: 10.0,
            final_eval: FinalEval {
                trials: 100,
                successes: 97,
                low: 0.915,
                high: 0.99,
                online_steps: 300,
                wall_s: 120.0,
            },
            wall_s: 120.0,
        }
    }

    #[test]
    fn the_report_shows_each_cells_scores_first_best_and_human_share() {
        let a = result(
            Method::ExpoFt,
            0,
            vec![(0, 10, 30), (100, 29, 30), (200, 29, 30), (300, 28, 30)],
        );
        let b = result(Method::Sft, 0, vec![(0, 12, 30)]);
        assert_eq!(a.best(), Some((29, 30, 100)), "the first of equal bests");
        assert_eq!(a.sft(), Some((10, 30)));
        assert!((a.human_share() - 0.05).abs() < 1e-12);
        let csv = csv(&[a.clone(), b.clone()]);
        let rows: Vec<&str> = csv.lines().collect();
        assert_eq!(rows.len(), 3);
        assert_eq!(
            rows[1],
            "insert,expo-ft,0,10/30,28/30,29/30,100,0.2,97,100,0.915,0.990,300,0.0500,2.0"
        );
        assert!(rows[2].starts_with("insert,sft,0,12/30,12/30,12/30,0,"));
        let md = markdown(&[a, b], "expo-ft suite --seeds 1");
        assert!(md.contains("## insert"));
        assert!(
            md.contains(
                "| expo-ft | 1 | 28/30 | 97/100 (92-99%) | 29/30 at 100 (0.2 min) | 5.0% |"
            ),
            "{md}"
        );
        assert!(md.contains("`expo-ft suite --seeds 1`"));
    }

    #[test]
    fn seeds_are_averaged_at_every_step_any_of_them_was_measured_at() {
        let curves = vec![vec![(0.0, 0.0), (10.0, 1.0)], vec![(0.0, 0.5), (5.0, 0.7)]];
        let mean = mean_curve(&curves);
        assert_eq!(mean, vec![(0.0, 0.25), (5.0, 0.35), (10.0, 0.85)]);
    }

    #[test]
    fn runs_compared_get_a_line_each_read_from_their_logs() {
        let dir = tempfile::tempdir().unwrap();
        let write = |run: &str, evals: &str, metrics: &str| {
            let d = dir.path().join(run);
            std::fs::create_dir_all(&d).unwrap();
            std::fs::write(d.join("evals.jsonl"), evals).unwrap();
            std::fs::write(d.join("metrics.jsonl"), metrics).unwrap();
            d
        };
        let a = write(
            "a",
            "{\"online_steps\":0,\"successes\":15,\"trials\":30}\n\
             {\"online_steps\":1000,\"successes\":30,\"trials\":30}\n",
            "{\"online_steps\":100,\"intervention_rate\":0.5,\"length\":100}\n\
             {\"online_steps\":180,\"intervention_rate\":0.0,\"length\":80}\n",
        );
        let b = write(
            "b",
            "{\"online_steps\":0,\"successes\":3,\"trials\":30}\n",
            "",
        );
        let ca = RunCurves::read(&a).unwrap();
        assert_eq!(ca.evals, vec![(0, 15, 30), (1000, 30, 30)]);
        let sft = write(
            "sft",
            "{\"online_steps\":0,\"successes\":19,\"trials\":30,\"policy\":\"sft\"}\n\
             {\"online_steps\":0,\"successes\":11,\"trials\":30,\"policy\":\"expo-ft\"}\n",
            "",
        );
        assert_eq!(RunCurves::read(&sft).unwrap().evals.len(), 2);
        assert_eq!(
            RunCurves::read_evals_of(&sft, Some("sft")).unwrap().evals,
            vec![(0, 19, 30)]
        );
        assert_eq!(ca.episodes, vec![(100, 0.5), (180, 0.0)]);
        assert_eq!(ca.human_steps, 50.0);
        let cb = RunCurves::read(&b).unwrap();
        let panels = compare_panels("cube-pick", &[("fp32".into(), ca), ("bf16".into(), cb)]);
        assert_eq!(panels.len(), 2);
        let names: Vec<&str> = panels[0].series.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(names, ["fp32", "bf16"]);
        assert_eq!(panels[0].series[0].points, vec![(0.0, 0.5), (1000.0, 1.0)]);
        assert_eq!(panels[0].series[1].points, vec![(0.0, 0.1)]);
        // The intervention rate is the mean over the last 10 episodes.
        assert_eq!(
            panels[1].series[0].points,
            vec![(100.0, 0.5), (180.0, 0.25)]
        );
        assert!(panels[1].series[1].points.is_empty());
        assert_ne!(panels[0].series[0].color, panels[0].series[1].color);
        let missing = RunCurves::read(&dir.path().join("c"))
            .unwrap_err()
            .to_string();
        assert!(missing.contains("evals.jsonl"), "{missing}");
    }
}
