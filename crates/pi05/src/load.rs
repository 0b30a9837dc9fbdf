//! Loading the public PyTorch checkpoints into a [`Pi05`].
//!
//! Two layouts are read: openpi's PyTorch port (`model.safetensors` with
//! keys such as `paligemma_with_expert.paligemma.model.language_model.
//! layers.0.self_attn.q_proj.weight`, `action_in_proj.weight`) and
//! LeRobot's `pi05` policy, the same keys under a `model.` prefix.
//! PaliGemma's token embedding is tied to its output head, and a checkpoint
//! written by `safetensors.torch.save_model` keeps it under the head's name
//! (`paligemma_with_expert.paligemma.lm_head.weight`): it loads as the
//! embedding then. Other keys that the model does not use are skipped by
//! name (the expert's `lm_head`: pi0.5 decodes no text); any other key the model lacks, any
//! weight the checkpoint lacks, and any shape that differs is an error that
//! lists them all. Weights are converted to each variable's kind (a bf16
//! checkpoint loads into a float32 model and back).

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::Path;

use tch::Tensor;

use crate::model::Pi05;
use crate::{Pi05Error, Result};

/// LeRobot's `pi05` policy keeps the model under `model.`.
const LEROBOT_PREFIX: &str = "model.";

/// Checkpoint keys the model has no use for.
fn unused(key: &str) -> bool {
    key.ends_with("lm_head.weight")
}

/// PaliGemma ties its token embedding to its output head, and
/// `safetensors.torch.save_model` (openpi's converter) keeps one of the two:
/// the head's name.
const EMBED: &str = "paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight";
const TIED_HEAD: &str = "paligemma_with_expert.paligemma.lm_head.weight";

/// What a load did: the layout it recognised and the keys it skipped.
#[derive(Clone, Debug, PartialEq)]
pub struct LoadReport {
    pub layout: Layout,
    pub loaded: usize,
    pub skipped: Vec<String>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Layout {
    /// openpi's PyTorch port.
    Openpi,
    /// LeRobot's `pi05` (keys under `model.`).
    Lerobot,
}

/// Reads a safetensors checkpoint into `model`'s weights (the adapters are
/// left as they are: a base checkpoint has none).
pub fn load_checkpoint(model: &mut Pi05, path: &Path) -> Result<LoadReport> {
    load_checkpoint_into(&model.weights().variables(), path)
}

/// [`load_checkpoint`] into variables named as the checkpoint's keys
/// (a [`crate::model::Pi05Net`] built in another store: pass its weights'
/// variables, names relative to the path it was built under).
pub fn load_checkpoint_into(vars: &HashMap<String, Tensor>, path: &Path) -> Result<LoadReport> {
    let shown = path.display().to_string();
    let tensors = Tensor::read_safetensors(path).map_err(|e| Pi05Error::Checkpoint {
        path: shown.clone(),
        problems: format!("not a readable safetensors file: {e}"),
    })?;
    load_tensors_into(vars, tensors, &shown)
}

/// [`load_checkpoint`] for tensors already in memory; `source` names them
/// in errors.
pub fn load_tensors(
    model: &mut Pi05,
    tensors: Vec<(String, Tensor)>,
    source: &str,
) -> Result<LoadReport> {
    load_tensors_into(&model.weights().variables(), tensors, source)
}

/// [`load_tensors`] into variables named as the checkpoint's keys.
pub fn load_tensors_into(
    vars: &HashMap<String, Tensor>,
    tensors: Vec<(String, Tensor)>,
    source: &str,
) -> Result<LoadReport> {
    let lerobot = tensors.iter().any(|(k, _)| {
        k.starts_with(LEROBOT_PREFIX) && vars.contains_key(&k[LEROBOT_PREFIX.len()..])
    });
    let layout = if lerobot {
        Layout::Lerobot
    } else {
        Layout::Openpi
    };
    let mut found = BTreeMap::new();
    let mut unexpected = Vec::new();
    let mut skipped = Vec::new();
    let renamed: Vec<(String, String, Tensor)> = tensors
        .into_iter()
        .map(|(key, t)| {
            let name = match layout {
                Layout::Lerobot => key.strip_prefix(LEROBOT_PREFIX).unwrap_or(&key).to_string(),
                Layout::Openpi => key.clone(),
            };
            (key, name, t)
        })
        .collect();
    let has_embed = renamed.iter().any(|(_, n, _)| n == EMBED);
    for (key, name, t) in renamed {
        if name == TIED_HEAD && !has_embed && vars.contains_key(EMBED) {
            found.insert(EMBED.to_string(), t);
            continue;
        }
        if vars.contains_key(&name) {
            found.insert(name, t);
        } else if unused(&name) {
            skipped.push(key);
        } else {
            unexpected.push(key);
        }
    }
    let missing: BTreeSet<&String> = vars.keys().filter(|k| !found.contains_key(*k)).collect();
    let mut misshapen = Vec::new();
    for (name, t) in &found {
        let want = vars[name].size();
        if t.size() != want {
            misshapen.push(format!("{name}: checkpoint {:?}, model {want:?}", t.size()));
        }
    }
    unexpected.sort();
    if !(missing.is_empty() && unexpected.is_empty() && misshapen.is_empty()) {
        let list = |what: &str, items: Vec<String>| -> Option<String> {
            (!items.is_empty()).then(|| {
                let n = items.len();
                let shown: Vec<_> = items.into_iter().take(20).collect();
                let more = if n > 20 {
                    format!(" (and {} more)", n - 20)
                } else {
                    String::new()
                };
                format!("{n} {what}: {}{more}", shown.join(", "))
            })
        };
        let problems = [
            list("missing keys", missing.into_iter().cloned().collect()),
            list("unexpected keys", unexpected),
            list("shape mismatches", misshapen),
        ]
        .into_iter()
        .flatten()
        .collect::<Vec<_>>()
        .join("; ");
        return Err(Pi05Error::Checkpoint {
            path: source.to_string(),
            problems: format!("does not fit this pi0.5 config ({layout:?} layout): {problems}"),
        });
    }
    let loaded = found.len();
    tch::no_grad(|| {
        for (name, t) in &found {
            let mut var = vars[name].shallow_clone();
            var.copy_(&t.to_kind(var.kind()).to_device(var.device()));
        }
    });
    skipped.sort();
    Ok(LoadReport {
        layout,
        loaded,
        skipped,
    })
}

/// Writes `model`'s weights in openpi's layout (safetensors).
pub fn save_weights(model: &Pi05, path: &Path) -> Result<()> {
    save_store(model.weights(), path)
}

/// Writes the LoRA adapters alone (safetensors; small).
pub fn save_adapters(model: &Pi05, path: &Path) -> Result<()> {
    save_store(model.adapters(), path)
}

/// Reads adapters written by [`save_adapters`]; every adapter must be there
/// with its shape.
pub fn load_adapters(model: &mut Pi05, path: &Path) -> Result<()> {
    let shown = path.display().to_string();
    let tensors = Tensor::read_safetensors(path).map_err(|e| Pi05Error::Checkpoint {
        path: shown.clone(),
        problems: format!("not a readable safetensors file: {e}"),
    })?;
    let vars = model.adapters().variables();
    let found: BTreeMap<String, Tensor> = tensors.into_iter().collect();
    let mut problems = Vec::new();
    for (name, var) in &vars {
        match found.get(name) {
            None => problems.push(format!("missing {name}")),
            Some(t) if t.size() != var.size() => problems.push(format!(
                "{name}: file {:?}, model {:?}",
                t.size(),
                var.size()
            )),
            Some(_) => {}
        }
    }
    problems.extend(
        found
            .keys()
            .filter(|k| !vars.contains_key(*k))
            .map(|k| format!("unexpected {k}")),
    );
    if !problems.is_empty() {
        return Err(Pi05Error::Checkpoint {
            path: shown,
            problems: format!("adapters do not fit this config: {}", problems.join(", ")),
        });
    }
    tch::no_grad(|| {
        for (name, var) in &vars {
            let mut var = var.shallow_clone();
            var.copy_(&found[name].to_kind(var.kind()).to_device(var.device()));
        }
    });
    Ok(())
}

fn save_store(vs: &tch::nn::VarStore, path: &Path) -> Result<()> {
    let vars: BTreeMap<String, Tensor> = vs.variables().into_iter().collect();
    let named: Vec<(&str, &Tensor)> = vars.iter().map(|(k, v)| (k.as_str(), v)).collect();
    Tensor::write_safetensors(&named, path).map_err(|e| Pi05Error::Io {
        path: path.display().to_string(),
        source: std::io::Error::other(e.to_string()),
    })
}
