//! `curves.png`: the success rate and the intervention rate over a run;
//! `tb/`: TensorBoard's copy of the run's metrics.

use super::*;

/// Draws `<run>/curves.png` from `<run>/metrics.jsonl` and `<run>/evals.jsonl`.
pub fn write_curves(run: &Path) -> Result<(), LearnerError> {
    let rows = crate::metrics::read_lines(&run.join("metrics.jsonl")).unwrap_or_default();
    let window = 10usize;
    let get = |r: &serde_json::Value, k: &str| r[k].as_f64().unwrap_or(0.0);
    let xs: Vec<f64> = rows.iter().map(|r| get(r, "online_steps")).collect();
    let rolling = |key: &str| -> Vec<(f64, f64)> {
        let vals: Vec<f64> = rows
            .iter()
            .map(|r| match &r[key] {
                serde_json::Value::Bool(b) => f64::from(u8::from(*b)),
                v => v.as_f64().unwrap_or(0.0),
            })
            .collect();
        (0..vals.len())
            .map(|i| {
                let lo = i.saturating_sub(window - 1);
                let mean = vals[lo..=i].iter().sum::<f64>() / (i - lo + 1) as f64;
                (xs[i], mean)
            })
            .collect()
    };
    let eval_rows = crate::metrics::read_lines(&run.join("evals.jsonl")).unwrap_or_default();
    let evals: Vec<(f64, f64)> = eval_rows
        .iter()
        .map(|e| {
            (
                get(e, "online_steps"),
                get(e, "successes") / get(e, "trials").max(1.0),
            )
        })
        .collect();
    let panels = [
        Panel {
            title: "success".into(),
            x_label: "online steps".into(),
            y_range: Some((0.0, 1.0)),
            series: vec![
                Series {
                    name: "train (10 ep)".into(),
                    color: [60, 120, 230],
                    points: rolling("success"),
                },
                Series {
                    name: "eval x/30".into(),
                    color: [220, 50, 50],
                    points: evals,
                },
            ],
        },
        Panel {
            title: "intervention rate".into(),
            x_label: "online steps".into(),
            y_range: Some((0.0, 1.0)),
            series: vec![Series {
                name: "human steps (10 ep)".into(),
                color: [240, 120, 30],
                points: rolling("intervention_rate"),
            }],
        },
    ];
    plot::write_png(&run.join("curves.png"), &panels).map_err(|e| LearnerError::Io {
        what: "write curves.png".into(),
        source: e,
    })
}

/// Rewrites `<run>/tb/` (TensorBoard events) from the run's
/// `metrics.jsonl` and `evals.jsonl`, for a run that is not live (it takes
/// the run's lock); returns the events file written.
pub fn write_tensorboard(run: &Path) -> Result<PathBuf, LearnerError> {
    if !run.join("metrics.jsonl").exists() && !run.join("evals.jsonl").exists() {
        return Err(LearnerError::Config(format!(
            "{} has neither metrics.jsonl nor evals.jsonl: expected a run directory",
            run.display()
        )));
    }
    let _lock = super::open::lock_run_dir(run)?;
    let w = crate::tensorboard::rewrite(run).map_err(|e| LearnerError::Io {
        what: format!("write {}", run.join(crate::tensorboard::TB_DIR).display()),
        source: e,
    })?;
    Ok(w.path().to_path_buf())
}

impl<A: Agent> Trainer<A> {
    pub(super) fn write_curves(&self) -> Result<(), LearnerError> {
        write_curves(&self.out)
    }
}
