//! `norm_stats.json` (openpi's format, shipped beside every checkpoint) and
//! the normalisations pi0.5 uses: quantile (pi0.5: state and actions to
//! [-1, 1] by their 1st and 99th percentiles) or z-score (pi0).
//!
//! LeRobot's pi05 policies keep the same statistics in their processor
//! files instead: `policy_preprocessor.json` names a `normalizer_processor`
//! step whose `state_file` (safetensors) holds `<feature>.<stat>` tensors
//! (`observation.state.q01`, `action.q99`, ...), and LeRobot's quantile
//! formula is `2 (x - q01) / (q99 - q01) - 1`, with its `eps` (1e-8) only
//! where `q99 == q01`. [`load_norm_stats`] reads either; statistics read
//! from LeRobot's files normalise by LeRobot's formula.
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
    /// Statistics from LeRobot's processor files: its quantile formula,
    /// with this eps only where `q99 == q01`. `None`: openpi's, `+ 1e-6`.
    #[serde(skip)]
    pub lerobot_eps: Option<f64>,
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

/// Reads `norm_stats.json` (a file, or a directory holding one), or
/// LeRobot's `policy_preprocessor.json` and its normaliser's safetensors (a
/// directory holding them, or the JSON file): LeRobot's `observation.state`
/// and `action` become `state` and `actions`.
pub fn load_norm_stats(path: &Path) -> Result<BTreeMap<String, NormStats>> {
    let lerobot = if path.is_dir() {
        path.join("policy_preprocessor.json")
    } else {
        path.to_path_buf()
    };
    if lerobot
        .file_name()
        .is_some_and(|n| n == "policy_preprocessor.json")
        && lerobot.exists()
    {
        return load_lerobot_norm_stats(&lerobot);
    }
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
    validate(&parsed.norm_stats, source)?;
    Ok(parsed.norm_stats)
}

/// Every key's statistics have one length and are finite.
fn validate(stats: &BTreeMap<String, NormStats>, source: &str) -> Result<()> {
    for (key, s) in stats {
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
    Ok(())
}

/// LeRobot's processor files (see the module docs).
fn load_lerobot_norm_stats(json: &Path) -> Result<BTreeMap<String, NormStats>> {
    let shown = json.display().to_string();
    let parse = |reason: String| Pi05Error::Parse {
        path: shown.clone(),
        reason,
    };
    let text = std::fs::read_to_string(json).map_err(|source| Pi05Error::Io {
        path: shown.clone(),
        source,
    })?;
    let v: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| parse(format!("not JSON: {e}")))?;
    let step = v["steps"]
        .as_array()
        .into_iter()
        .flatten()
        .find(|s| s["registry_name"] == "normalizer_processor")
        .ok_or_else(|| parse("no `normalizer_processor` step".into()))?;
    let eps = step["config"]["eps"].as_f64().unwrap_or(1e-8);
    let state_file = step["state_file"]
        .as_str()
        .ok_or_else(|| parse("the normalizer step has no `state_file`".into()))?;
    let file = json.parent().unwrap_or(Path::new(".")).join(state_file);
    let tensors = tch::Tensor::read_safetensors(&file).map_err(|e| Pi05Error::Parse {
        path: file.display().to_string(),
        reason: format!("not a safetensors file: {e}"),
    })?;
    let mut by_key: BTreeMap<String, BTreeMap<String, Vec<f64>>> = BTreeMap::new();
    for (name, t) in tensors {
        let Some((feature, stat)) = name.rsplit_once('.') else {
            continue;
        };
        let values = Vec::<f64>::try_from(t.to_kind(tch::Kind::Double).flatten(0, -1))
            .map_err(|e| parse(format!("{name}: {e}")))?;
        by_key
            .entry(feature.to_string())
            .or_default()
            .insert(stat.to_string(), values);
    }
    let mut out = BTreeMap::new();
    for (lerobot_key, ours) in [("observation.state", "state"), ("action", "actions")] {
        let Some(mut stats) = by_key.remove(lerobot_key) else {
            continue;
        };
        let n = stats.get("q01").or(stats.get("mean")).map_or(0, Vec::len);
        let s = NormStats {
            mean: stats.remove("mean").unwrap_or_else(|| vec![0.0; n]),
            std: stats.remove("std").unwrap_or_else(|| vec![1.0; n]),
            q01: stats.remove("q01"),
            q99: stats.remove("q99"),
            lerobot_eps: Some(eps),
        };
        out.insert(ours.to_string(), s);
    }
    if out.is_empty() {
        return Err(parse(
            "the normalizer holds neither observation.state nor action statistics".into(),
        ));
    }
    validate(&out, &shown)?;
    Ok(out)
}

impl NormStats {
    /// `q99 - q01` as the quantile formula divides by it.
    fn span(&self, q01: f64, q99: f64) -> f64 {
        match self.lerobot_eps {
            Some(eps) if q99 == q01 => eps,
            Some(_) => q99 - q01,
            None => q99 - q01 + EPS,
        }
    }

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
                    .map(|(i, v)| (v - q01[i]) / self.span(q01[i], q99[i]) * 2.0 - 1.0)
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
                            (v + 1.0) / 2.0 * self.span(q01[i], q99[i]) + q01[i]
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
