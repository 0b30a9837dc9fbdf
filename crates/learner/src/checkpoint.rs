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
//! With a pi0.5 base under LoRA, `base.safetensors` holds only what trains
//! (adapters, the action and time projections): the frozen weights are the
//! base checkpoint's, whose path and SHA-256 `state.json` records, and a
//! resume from another base file is refused.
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

/// 3: a base policy with frozen weights from a base checkpoint (pi0.5
/// under LoRA) is saved without them, `state.json` naming that checkpoint
/// and its SHA-256 (`frozen_base`). 2: the critic's encoder in a file of
/// its own, no target encoder and no base-policy target (version 1 held
/// both). Versions 2 and 3 are read.
pub const CHECKPOINT_VERSION: u32 = 3;
const READS: [u32; 2] = [2, 3];

/// Where a checkpoint's left-out frozen weights come from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct FrozenRecord {
    /// The tensor file they were left out of.
    store: String,
    /// The base checkpoint, as the run's config names it, and its SHA-256.
    checkpoint: PathBuf,
    sha256: String,
    /// How many variables were left out.
    tensors: usize,
}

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
    /// Frozen base weights left out of their tensor file (version 3).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    frozen_base: Option<FrozenRecord>,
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
    let frozen = agent.frozen_base();
    for (name, vs) in agent.var_stores() {
        let file = format!("{name}.safetensors");
        let path = tmp.join(&file);
        match &frozen {
            Some(f) if f.store == name => {
                // Only what trains; the frozen weights are the base
                // checkpoint's, named in state.json.
                let mut named: Vec<(String, Tensor)> = vs
                    .variables()
                    .into_iter()
                    .filter(|(k, _)| !f.names.contains(k))
                    .collect();
                named.sort_by(|a, b| a.0.cmp(&b.0));
                Tensor::write_safetensors(&named, &path)
                    .map_err(torch(format!("save {}", path.display())))?;
            }
            _ => vs
                .save(&path)
                .map_err(torch(format!("save {}", path.display())))?,
        }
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
        frozen_base: frozen.map(|f| FrozenRecord {
            store: f.store.to_string(),
            checkpoint: f.checkpoint,
            sha256: f.sha256,
            tensors: f.names.len(),
        }),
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

/// A checkpoint without its frozen base weights loads only into an agent
/// whose base checkpoint is the same file (by SHA-256).
fn check_base(
    dir: &Path,
    rec: &FrozenRecord,
    now: Option<&expo_algos::FrozenBase>,
) -> Result<(), LearnerError> {
    let Some(now) = now else {
        return Err(LearnerError::Checkpoint(format!(
            "{} leaves out the frozen weights of base checkpoint {} (sha256 {}), but this \
             run's base policy has no base checkpoint to take them from",
            dir.display(),
            rec.checkpoint.display(),
            rec.sha256
        )));
    };
    if now.sha256 != rec.sha256 || now.store != rec.store || now.names.len() != rec.tensors {
        return Err(LearnerError::Checkpoint(format!(
            "{} was made from base checkpoint {} (sha256 {}, {} frozen tensors); this run's \
             base checkpoint {} has sha256 {} ({} frozen tensors): resume with the file the \
             run started from",
            dir.display(),
            rec.checkpoint.display(),
            rec.sha256,
            rec.tensors,
            now.checkpoint.display(),
            now.sha256,
            now.names.len()
        )));
    }
    Ok(())
}

/// Loads a tensor file that holds every variable of `vs` but the `frozen`
/// ones, which stay as the base checkpoint set them.
fn load_trainable(
    path: &Path,
    vs: &mut tch::nn::VarStore,
    frozen: &std::collections::BTreeSet<String>,
) -> Result<(), LearnerError> {
    let named =
        Tensor::read_safetensors(path).map_err(torch(format!("load {}", path.display())))?;
    let vars = vs.variables();
    let want: std::collections::BTreeSet<&String> =
        vars.keys().filter(|k| !frozen.contains(*k)).collect();
    let got: std::collections::BTreeSet<&String> = named.iter().map(|(k, _)| k).collect();
    if want != got {
        let missing: Vec<&&String> = want.difference(&got).take(5).collect();
        let extra: Vec<&&String> = got.difference(&want).take(5).collect();
        return Err(LearnerError::Checkpoint(format!(
            "{}: holds other variables than the base policy's trainable ones (missing \
             {missing:?}, unexpected {extra:?})",
            path.display()
        )));
    }
    tch::no_grad(|| -> Result<(), LearnerError> {
        for (k, t) in &named {
            let mut v = vars[k].shallow_clone();
            if v.size() != t.size() {
                return Err(LearnerError::Checkpoint(format!(
                    "{}: {k} has shape {:?}, the model's {:?}",
                    path.display(),
                    t.size(),
                    v.size()
                )));
            }
            v.f_copy_(t)
                .map_err(torch(format!("load {k} from {}", path.display())))?;
        }
        Ok(())
    })
}

/// Restores `agent` (built with the checkpoint's config) and returns the
/// trainer state.
pub fn load<A: Agent>(dir: &Path, agent: &mut A) -> Result<TrainerState, LearnerError> {
    let text = fs::read(dir.join("state.json"))
        .map_err(io(format!("read {}", dir.join("state.json").display())))?;
    let state: StateFile = serde_json::from_slice(&text)
        .map_err(|e| LearnerError::Checkpoint(format!("{}/state.json: {e}", dir.display())))?;
    if !READS.contains(&state.version) {
        return Err(LearnerError::Checkpoint(format!(
            "{} is checkpoint version {}, this build reads versions {READS:?}",
            dir.display(),
            state.version
        )));
    }
    let frozen = agent.frozen_base();
    if let Some(rec) = &state.frozen_base {
        check_base(dir, rec, frozen.as_ref())?;
    }
    for (name, vs) in agent.var_stores_mut() {
        let file = format!("{name}.safetensors");
        verify(dir, &file, &state)?;
        let path = dir.join(&file);
        match (&state.frozen_base, &frozen) {
            (Some(rec), Some(f)) if rec.store == name => load_trainable(&path, vs, &f.names)?,
            _ => vs
                .load(&path)
                .map_err(torch(format!("load {}", path.display())))?,
        }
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
