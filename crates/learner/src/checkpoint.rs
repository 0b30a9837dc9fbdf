//! Checkpoints: every network as safetensors, the optimisers' moment buffers
//! as safetensors, and the counters and RNG states as JSON, written to a
//! temporary directory and swapped in, so a crash never leaves half a
//! checkpoint behind.
//!
//! Layout of `<run>/checkpoint/`:
//! `encoder.safetensors` (the critic's encoder), `critic.safetensors` and
//! `critic_target.safetensors` (its Q heads and their Polyak copy),
//! `edit.safetensors`, `temperature.safetensors`, `base.safetensors`,
//! `optimizers.safetensors` (keys `<optimiser>/m.<var>`, `<optimiser>/v.<var>`),
//! `state.json` (agent counters and RNG, optimiser step counts, trainer state)
//! and `config.toml` (the run's config).

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};

use expo_algos::expo_ft::{optimizer_tensors, AgentCounters, ExpoFt};
use serde::{Deserialize, Serialize};
use tch::Tensor;

use crate::train::TrainerState;
use crate::{LearnerError, TrainConfig};

/// 2: the critic's encoder in a file of its own, no target encoder and no
/// base-policy target (version 1 held both).
pub const CHECKPOINT_VERSION: u32 = 2;

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct StateFile {
    version: u32,
    agent: AgentCounters,
    optimizer_steps: BTreeMap<String, u64>,
    trainer: TrainerState,
}

fn io(what: String) -> impl FnOnce(std::io::Error) -> LearnerError {
    move |source| LearnerError::Io { what, source }
}

fn torch(what: String) -> impl FnOnce(tch::TchError) -> LearnerError {
    move |e| LearnerError::Checkpoint(format!("{what}: {e}"))
}

/// Writes a checkpoint of `agent` and `trainer` to `dir` (replacing any).
pub fn save(
    dir: &Path,
    agent: &ExpoFt,
    trainer: &TrainerState,
    config: &TrainConfig,
) -> Result<(), LearnerError> {
    let tmp = dir.with_extension("tmp");
    if tmp.exists() {
        fs::remove_dir_all(&tmp).map_err(io(format!("remove {}", tmp.display())))?;
    }
    fs::create_dir_all(&tmp).map_err(io(format!("create {}", tmp.display())))?;
    for (name, vs) in agent.var_stores() {
        let path = tmp.join(format!("{name}.safetensors"));
        vs.save(&path)
            .map_err(torch(format!("save {}", path.display())))?;
    }
    let (tensors, optimizer_steps) = optimizer_tensors(agent);
    let named: Vec<(String, Tensor)> = tensors.into_iter().collect();
    let path = tmp.join("optimizers.safetensors");
    Tensor::write_safetensors(&named, &path).map_err(torch(format!("save {}", path.display())))?;
    let state = StateFile {
        version: CHECKPOINT_VERSION,
        agent: agent.counters(),
        optimizer_steps,
        trainer: trainer.clone(),
    };
    let json =
        serde_json::to_vec_pretty(&state).map_err(|e| LearnerError::Checkpoint(e.to_string()))?;
    write_synced(&tmp.join("state.json"), &json)?;
    write_synced(&tmp.join("config.toml"), config.to_toml()?.as_bytes())?;
    // Swap: the old checkpoint survives until the new one is complete.
    let old = dir.with_extension("old");
    if old.exists() {
        fs::remove_dir_all(&old).map_err(io(format!("remove {}", old.display())))?;
    }
    if dir.exists() {
        fs::rename(dir, &old).map_err(io(format!("move {} aside", dir.display())))?;
    }
    fs::rename(&tmp, dir).map_err(io(format!("move checkpoint into {}", dir.display())))?;
    if old.exists() {
        fs::remove_dir_all(&old).map_err(io(format!("remove {}", old.display())))?;
    }
    Ok(())
}

fn write_synced(path: &Path, bytes: &[u8]) -> Result<(), LearnerError> {
    use std::io::Write;
    let mut f = fs::File::create(path).map_err(io(format!("create {}", path.display())))?;
    f.write_all(bytes)
        .and_then(|_| f.sync_all())
        .map_err(io(format!("write {}", path.display())))
}

/// The checkpoint directory to read: `dir` itself, or the one a crash left
/// aside mid-swap.
pub fn locate(dir: &Path) -> Option<PathBuf> {
    if dir.join("state.json").exists() {
        return Some(dir.to_path_buf());
    }
    let old = dir.with_extension("old");
    old.join("state.json").exists().then_some(old)
}

/// Reads the config a checkpoint was written with.
pub fn load_config(dir: &Path) -> Result<TrainConfig, LearnerError> {
    TrainConfig::from_file(&dir.join("config.toml"))
}

/// Restores `agent` (built with the checkpoint's config) and returns the
/// trainer state.
pub fn load(dir: &Path, agent: &mut ExpoFt) -> Result<TrainerState, LearnerError> {
    let text = fs::read(dir.join("state.json"))
        .map_err(io(format!("read {}", dir.join("state.json").display())))?;
    let state: StateFile = serde_json::from_slice(&text)
        .map_err(|e| LearnerError::Checkpoint(format!("{}/state.json: {e}", dir.display())))?;
    if state.version != CHECKPOINT_VERSION {
        return Err(LearnerError::Checkpoint(format!(
            "{} is checkpoint version {}, this build reads version {CHECKPOINT_VERSION}",
            dir.display(),
            state.version
        )));
    }
    for (name, vs) in agent.var_stores_mut() {
        let path = dir.join(format!("{name}.safetensors"));
        vs.load(&path)
            .map_err(torch(format!("load {}", path.display())))?;
    }
    let path = dir.join("optimizers.safetensors");
    let named =
        Tensor::read_safetensors(&path).map_err(torch(format!("load {}", path.display())))?;
    let mut per: BTreeMap<String, BTreeMap<String, Tensor>> = BTreeMap::new();
    for (key, t) in named {
        let Some((opt, rest)) = key.split_once('/') else {
            return Err(LearnerError::Checkpoint(format!(
                "{}: unexpected key {key}",
                path.display()
            )));
        };
        per.entry(opt.to_string())
            .or_default()
            .insert(rest.to_string(), t);
    }
    let empty = BTreeMap::new();
    for (name, opt) in agent.optimizers_mut() {
        let step = state.optimizer_steps.get(name).copied().ok_or_else(|| {
            LearnerError::Checkpoint(format!(
                "state.json lacks the step count of optimiser {name}"
            ))
        })?;
        opt.load_state(per.get(name).unwrap_or(&empty), step)?;
    }
    agent.restore_counters(state.agent);
    Ok(state.trainer)
}
