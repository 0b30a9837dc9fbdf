//! `curves.png`: success, intervention rate, Q and temperature over a run;
//! `tb/`: TensorBoard's copy of the run's metrics.

use super::*;

/// Draws `<run>/curves.png` (success, intervention rate, Q, alpha against
/// online steps) from `<run>/metrics.jsonl` and `<run>/evals.jsonl`.
pub fn write_curves(run: &Path) -> Result<(), LearnerError> {
    let rows = crate::metrics::read_lines(&run.join("metrics.jsonl")).unwrap_or_default();
    let window = 10usize;
    let get = |r: &serde_json::Value, k: &str| r[k].as_f64().unwrap_or(0.0);
    let xs: Vec<f64> = rows.iter().map(|r| get(r, "online_steps")).collect();
    // The mean of the last `window` rows that have `key` (booleans as 0 or
    // 1); rows without it (update metrics before the first round) are left
    // out rather than read as 0.
    let rolling = |key: &str| -> Vec<(f64, f64)> {
        let vals: Vec<(f64, f64)> = rows
            .iter()
            .zip(&xs)
            .filter_map(|(r, &x)| match &r[key] {
                serde_json::Value::Bool(b) => Some((x, f64::from(u8::from(*b)))),
                v => v.as_f64().map(|y| (x, y)),
            })
            .collect();
        (0..vals.len())
            .map(|i| {
                let lo = i.saturating_sub(window - 1);
                let mean = vals[lo..=i].iter().map(|v| v.1).sum::<f64>() / (i - lo + 1) as f64;
                (vals[i].0, mean)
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
    let has = |key: &str| {
        rows.iter()
            .any(|r| r.get(key).is_some_and(|v| v.is_number()))
    };
    let mut q = vec![Series::line(
        "Q of the acted chunk (10 ep)",
        [60, 120, 230],
        rolling("q_acting"),
    )];
    if has("target_mean") {
        q.push(Series::line(
            "TD target, round mean",
            [140, 60, 180],
            rolling("target_mean"),
        ));
    }
    let steps = "online steps".to_string();
    let panels = [
        Panel {
            title: "success".into(),
            x_label: steps.clone(),
            y_label: "success rate".into(),
            y_range: Some((0.0, 1.0)),
            series: vec![
                Series::line("train (10 ep)", [60, 120, 230], rolling("success")),
                Series {
                    markers: true,
                    ..Series::line("eval x/30", [220, 50, 50], evals)
                },
            ],
        },
        Panel {
            title: "interventions".into(),
            x_label: steps.clone(),
            y_label: "share of human steps".into(),
            y_range: Some((0.0, 1.0)),
            series: vec![Series::line(
                "human steps (10 ep)",
                [240, 120, 30],
                rolling("intervention_rate"),
            )],
        },
        Panel {
            title: "Q".into(),
            x_label: steps.clone(),
            y_label: "Q".into(),
            y_range: None,
            series: q,
        },
        Panel {
            title: "temperature".into(),
            x_label: steps,
            y_label: "alpha".into(),
            y_range: None,
            series: if has("alpha") {
                vec![Series::line("alpha", [40, 150, 90], rolling("alpha"))]
            } else {
                Vec::new()
            },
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
