//! `norm_stats.json` (openpi's format, shipped beside every checkpoint) and
//! the normalisations pi0.5 uses: quantile (pi0.5: state and actions to
//! [-1, 1] by their 1st and 99th percentiles) or z-score (pi0).
//!
//! The file: `{"norm_stats": {"state": {"mean": [...], "std": [...],
//! "q01": [...], "q99": [...]}, "actions": {...}, ...}}`. As in openpi,
//! normalising uses the first `dim` statistics of a `dim`-long vector;
//! unnormalising a vector longer than the statistics (the model's padded
//! action dimension) passes the extra values through (quantile) or pads
//! mean 0 / std 1 (z-score).

use std::collections::BTreeMap;
use std::path::Path;

use serde::Deserialize;

use crate::{Pi05Error, Result};

/// Statistics of one key (`state`, `actions`, ...).
#[derive(Clone, Debug, PartialEq, Deserialize)]
pub struct NormStats {
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
    #[serde(default)]
    pub q01: Option<Vec<f64>>,
    #[serde(default)]
    pub q99: Option<Vec<f64>>,
}

#[derive(Deserialize)]
struct File {
    norm_stats: BTreeMap<String, NormStats>,
}

/// Which normalisation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Normalization {
    /// `(x - q01) / (q99 - q01 + 1e-6) * 2 - 1` (pi0.5).
    Quantile,
    /// `(x - mean) / (std + 1e-6)` (pi0).
    ZScore,
}

const EPS: f64 = 1e-6;

/// Reads `norm_stats.json` (a file, or a directory holding one).
pub fn load_norm_stats(path: &Path) -> Result<BTreeMap<String, NormStats>> {
    let file = if path.is_dir() {
        path.join("norm_stats.json")
    } else {
        path.to_path_buf()
    };
    let shown = file.display().to_string();
    let text = std::fs::read_to_string(&file).map_err(|source| Pi05Error::Io {
        path: shown.clone(),
        source,
    })?;
    parse_norm_stats(&text, &shown)
}

/// Parses the contents of a `norm_stats.json`; `source` names it in errors.
pub fn parse_norm_stats(text: &str, source: &str) -> Result<BTreeMap<String, NormStats>> {
    let parsed: File = serde_json::from_str(text).map_err(|e| Pi05Error::Parse {
        path: source.into(),
        reason: format!(
            "expected openpi's {{\"norm_stats\": {{key: {{mean, std, q01, q99}}}}}}: {e}"
        ),
    })?;
    for (key, s) in &parsed.norm_stats {
        let n = s.mean.len();
        let lens = [
            Some(s.std.len()),
            s.q01.as_ref().map(Vec::len),
            s.q99.as_ref().map(Vec::len),
        ];
        if lens.iter().flatten().any(|&l| l != n) {
            return Err(Pi05Error::Parse {
                path: source.into(),
                reason: format!("`{key}`: mean, std, q01 and q99 must have the same length"),
            });
        }
        let all = s
            .mean
            .iter()
            .chain(&s.std)
            .chain(s.q01.iter().flatten())
            .chain(s.q99.iter().flatten());
        if all.clone().any(|v| !v.is_finite()) {
            return Err(Pi05Error::Parse {
                path: source.into(),
                reason: format!("`{key}`: statistics must be finite"),
            });
        }
    }
    Ok(parsed.norm_stats)
}

impl NormStats {
    fn quantiles(&self) -> Result<(&[f64], &[f64])> {
        match (&self.q01, &self.q99) {
            (Some(a), Some(b)) => Ok((a, b)),
            _ => Err(Pi05Error::Config(
                "quantile normalisation needs q01 and q99 in norm_stats.json (recompute the \
                 statistics with openpi's compute_norm_stats)"
                    .into(),
            )),
        }
    }

    /// Normalises `x` with the first `x.len()` statistics.
    pub fn normalize(&self, x: &[f64], how: Normalization) -> Result<Vec<f64>> {
        if x.len() > self.mean.len() {
            return Err(Pi05Error::Input {
                what: "vector to normalise".into(),
                expected: format!(
                    "at most {} values (the statistics' length)",
                    self.mean.len()
                ),
                got: format!("{} values", x.len()),
            });
        }
        Ok(match how {
            Normalization::Quantile => {
                let (q01, q99) = self.quantiles()?;
                x.iter()
                    .enumerate()
                    .map(|(i, v)| (v - q01[i]) / (q99[i] - q01[i] + EPS) * 2.0 - 1.0)
                    .collect()
            }
            Normalization::ZScore => x
                .iter()
                .enumerate()
                .map(|(i, v)| (v - self.mean[i]) / (self.std[i] + EPS))
                .collect(),
        })
    }

    /// Inverse of [`NormStats::normalize`]; values past the statistics'
    /// length pass through unchanged (the model's padding dimensions).
    pub fn unnormalize(&self, x: &[f64], how: Normalization) -> Result<Vec<f64>> {
        let n = self.mean.len();
        Ok(match how {
            Normalization::Quantile => {
                let (q01, q99) = self.quantiles()?;
                x.iter()
                    .enumerate()
                    .map(|(i, v)| {
                        if i < n {
                            (v + 1.0) / 2.0 * (q99[i] - q01[i] + EPS) + q01[i]
                        } else {
                            *v
                        }
                    })
                    .collect()
            }
            Normalization::ZScore => x
                .iter()
                .enumerate()
                .map(|(i, v)| {
                    if i < n {
                        v * (self.std[i] + EPS) + self.mean[i]
                    } else {
                        v * (1.0 + EPS)
                    }
                })
                .collect(),
        })
    }
}
