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
//! `state.json` (agent counters and RNG, optimiser step counts, trainer state,
//! and the CRC-32 of every tensor file) and `config.toml` (the run's config).
//!
//! Every file is fsynced, then the directory, then the swap's parent. A
//! checkpoint loads only if each tensor file matches its checksum and every
//! tensor is finite: a damaged or diverged checkpoint is refused by name,
//! never served.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};

use expo_algos::{optimizer_tensors, Agent};
use serde::{Deserialize, Serialize};
use tch::Tensor;

use crate::state::TrainerState;
use crate::{LearnerError, TrainConfig};

/// 2: the critic's encoder in a file of its own, no target encoder and no
/// base-policy target (version 1 held both).
pub const CHECKPOINT_VERSION: u32 = 2;

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct StateFile {
    version: u32,
    /// The method's counters and RNG state.
    agent: serde_json::Value,
    optimizer_steps: BTreeMap<String, u64>,
    trainer: TrainerState,
    /// CRC-32 of each tensor file, by file name (absent in checkpoints
    /// written before checksums were kept: those load unchecked).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    checksums: BTreeMap<String, u32>,
}

fn io(what: String) -> impl FnOnce(std::io::Error) -> LearnerError {
    move |source| LearnerError::Io { what, source }
}

fn torch(what: String) -> impl FnOnce(tch::TchError) -> LearnerError {
    move |e| LearnerError::Checkpoint(format!("{what}: {e}"))
}

/// Writes a checkpoint of `agent` and `trainer` to `dir` (replacing any).
pub fn save<A: Agent>(
    dir: &Path,
    agent: &A,
    trainer: &TrainerState,
    config: &TrainConfig,
) -> Result<(), LearnerError> {
    let tmp = dir.with_extension("tmp");
    if tmp.exists() {
        fs::remove_dir_all(&tmp).map_err(io(format!("remove {}", tmp.display())))?;
    }
    fs::create_dir_all(&tmp).map_err(io(format!("create {}", tmp.display())))?;
    let mut checksums = BTreeMap::new();
    for (name, vs) in agent.var_stores() {
        let file = format!("{name}.safetensors");
        let path = tmp.join(&file);
        vs.save(&path)
            .map_err(torch(format!("save {}", path.display())))?;
        checksums.insert(file, sync_and_checksum(&path)?);
    }
    let (tensors, optimizer_steps) = optimizer_tensors(agent);
    let named: Vec<(String, Tensor)> = tensors.into_iter().collect();
    let path = tmp.join(OPTIMIZERS_FILE);
    Tensor::write_safetensors(&named, &path).map_err(torch(format!("save {}", path.display())))?;
    checksums.insert(OPTIMIZERS_FILE.into(), sync_and_checksum(&path)?);
    let state = StateFile {
        version: CHECKPOINT_VERSION,
        agent: agent.counters(),
        optimizer_steps,
        trainer: trainer.clone(),
        checksums,
    };
    let json =
        serde_json::to_vec_pretty(&state).map_err(|e| LearnerError::Checkpoint(e.to_string()))?;
    write_synced(&tmp.join("state.json"), &json)?;
    write_synced(&tmp.join("config.toml"), config.to_toml()?.as_bytes())?;
    sync_dir(&tmp)?;
    // Swap: the old checkpoint survives until the new one is complete.
    let old = dir.with_extension("old");
    if old.exists() {
        fs::remove_dir_all(&old).map_err(io(format!("remove {}", old.display())))?;
    }
    if dir.exists() {
        fs::rename(dir, &old).map_err(io(format!("move {} aside", dir.display())))?;
    }
    fs::rename(&tmp, dir).map_err(io(format!("move checkpoint into {}", dir.display())))?;
    if let Some(parent) = dir.parent() {
        sync_dir(parent)?;
    }
    if old.exists() {
        fs::remove_dir_all(&old).map_err(io(format!("remove {}", old.display())))?;
    }
    Ok(())
}

const OPTIMIZERS_FILE: &str = "optimizers.safetensors";

/// Fsyncs a written file and returns the CRC-32 of its bytes.
fn sync_and_checksum(path: &Path) -> Result<u32, LearnerError> {
    let f = fs::File::open(path).map_err(io(format!("open {}", path.display())))?;
    f.sync_all()
        .map_err(io(format!("fsync {}", path.display())))?;
    checksum(path)
}

fn checksum(path: &Path) -> Result<u32, LearnerError> {
    let bytes = fs::read(path).map_err(io(format!("read {}", path.display())))?;
    Ok(crc32fast::hash(&bytes))
}

fn sync_dir(dir: &Path) -> Result<(), LearnerError> {
    fs::File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(io(format!("fsync directory {}", dir.display())))
}

/// Refuses a tensor file whose bytes differ from the checksum `state.json`
/// holds for it.
fn verify(dir: &Path, file: &str, state: &StateFile) -> Result<(), LearnerError> {
    if state.checksums.is_empty() {
        return Ok(());
    }
    let path = dir.join(file);
    let Some(&want) = state.checksums.get(file) else {
        return Err(LearnerError::Checkpoint(format!(
            "{}/state.json holds no checksum for {file}",
            dir.display()
        )));
    };
    let got = checksum(&path)?;
    if got != want {
        return Err(LearnerError::Checkpoint(format!(
            "{} is damaged: CRC-32 {got:08x}, state.json says {want:08x}; refusing to load it",
            path.display()
        )));
    }
    Ok(())
}

/// Refuses a tensor holding NaN or infinite values.
fn check_finite(file: &Path, name: &str, t: &Tensor) -> Result<(), LearnerError> {
    if !t.is_floating_point() {
        return Ok(());
    }
    let finite = t.isfinite().all().int64_value(&[]) != 0;
    if finite {
        return Ok(());
    }
    Err(LearnerError::Checkpoint(format!(
        "{}: tensor {name} holds NaN or infinite values (a diverged run or a damaged \
         file); refusing to load it",
        file.display()
    )))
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
pub fn load<A: Agent>(dir: &Path, agent: &mut A) -> Result<TrainerState, LearnerError> {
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
        let file = format!("{name}.safetensors");
        verify(dir, &file, &state)?;
        let path = dir.join(&file);
        vs.load(&path)
            .map_err(torch(format!("load {}", path.display())))?;
        for (k, t) in vs.variables() {
            check_finite(&path, &k, &t)?;
        }
    }
    verify(dir, OPTIMIZERS_FILE, &state)?;
    let path = dir.join(OPTIMIZERS_FILE);
    let named =
        Tensor::read_safetensors(&path).map_err(torch(format!("load {}", path.display())))?;
    for (k, t) in &named {
        check_finite(&path, k, t)?;
    }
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
    agent
        .restore_counters(state.agent)
        .map_err(|e| LearnerError::Checkpoint(format!("{}/state.json: {e}", dir.display())))?;
    Ok(state.trainer)
}
