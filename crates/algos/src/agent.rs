//! What the learner needs of a method, and nothing more: an [`Agent`] acts,
//! takes imitation steps and update rounds on minibatches the learner draws
//! for it, publishes acting copies of its weights, and exposes its
//! checkpointable state by name. EXPO-FT ([`crate::expo_ft::ExpoFt`])
//! implements it; the learner, its update thread, the server and
//! checkpoints see methods only through these traits.

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;

use expo_core::Observation;
use rand_chacha::ChaCha8Rng;
use tch::nn::VarStore;

use crate::adam::Adam;
use crate::expo_ft::{BatchPurpose, ChunkBatch, Decision, Layout};
use crate::AgentError;
use expo_replay::ChunkSpec;

/// A method's per-round figures by name (`metrics.jsonl` gains a field per
/// entry; the learner does not name them).
pub type Metrics = BTreeMap<String, f64>;

/// Draws a minibatch of `n` chunk transitions for a purpose, with the
/// agent's RNG (the learner decides where they come from).
pub type Sampler<'a> =
    dyn FnMut(&mut ChaCha8Rng, usize, BatchPurpose) -> Result<ChunkBatch, AgentError> + 'a;

/// What acting and evaluation need of a policy.
pub trait Policy {
    /// One decision: the chunk to execute (`replan()` actions) and where it
    /// came from.
    fn act(&mut self, obs: &Observation) -> Result<Decision, AgentError>;
    /// A decision of an evaluation (no exploration): the same as
    /// [`Policy::act`] unless the method explores by sampling (the SAC
    /// baselines act with their actor's mode here).
    fn act_eval(&mut self, obs: &Observation) -> Result<Decision, AgentError> {
        self.act(obs)
    }
    /// The base policy alone (the imitation-only policy).
    fn act_base(&mut self, obs: &Observation) -> Result<Vec<f32>, AgentError>;
    /// Actions per decision.
    fn replan(&self) -> usize;
}

/// An acting copy of an agent's weights, published after update rounds.
pub trait Published: Policy + Send + 'static {
    /// Update rounds behind these weights.
    fn version(&self) -> u64;
    /// Takes another copy's weights and version (no allocation).
    fn copy_from(&mut self, other: &Self) -> Result<(), AgentError>;
    /// The weights that train, by `<store>/<variable>` (frozen base weights
    /// left out): what an inference replica receives ([`crate::weights`]).
    fn trainable_weights(&self) -> BTreeMap<String, tch::Tensor>;
    /// Copies such weights in (all of them, shapes checked, nothing extra)
    /// and takes `version`.
    fn load_trainable_weights(
        &mut self,
        named: &BTreeMap<String, tch::Tensor>,
        version: u64,
    ) -> Result<(), AgentError>;
}

/// A learning method as the learner drives it.
pub trait Agent: Policy + Send + 'static {
    type Published: Published;
    fn layout(&self) -> &Layout;
    /// How the chunk transitions it learns from are cut.
    fn chunk_spec(&self) -> ChunkSpec;
    /// One imitation step on demonstration-like data; returns its loss.
    fn imitation_step(&mut self, batch: &ChunkBatch) -> Result<f64, AgentError>;
    /// One update round, drawing its minibatches from `sample`.
    fn update_round(&mut self, sample: &mut Sampler<'_>) -> Result<Metrics, AgentError>;
    /// Update rounds done.
    fn updates(&self) -> u64;
    /// The agent's RNG stream, which minibatches for it are drawn with
    /// (checkpointed with its counters, so a resumed run draws the same).
    fn rng(&mut self) -> &mut ChaCha8Rng;
    /// A copy of the acting weights as they are now, with its own RNG.
    fn acting_copy(&self, seed: u64) -> Result<Self::Published, AgentError>;
    /// Copies the acting weights into `policy`, stamped with `updates()`.
    fn publish_into(&self, policy: &mut Self::Published) -> Result<(), AgentError>;
    /// Every network, by file stem (checkpoints).
    fn var_stores(&self) -> Vec<(&'static str, &VarStore)>;
    fn var_stores_mut(&mut self) -> Vec<(&'static str, &mut VarStore)>;
    /// Every optimiser, by name (checkpoints).
    fn optimizers(&self) -> Vec<(&'static str, &Adam)>;
    fn optimizers_mut(&mut self) -> Vec<(&'static str, &mut Adam)>;
    /// Counters and RNG state (checkpoints), as JSON.
    fn counters(&self) -> serde_json::Value;
    fn restore_counters(&mut self, counters: serde_json::Value) -> Result<(), AgentError>;
    /// Weights loaded from a fixed base checkpoint that never train (with
    /// pi0.5: the vision tower and the Gemma weights under LoRA).
    /// Checkpoints leave them out and record the base checkpoint's path and
    /// hash instead; `None`: every variable is checkpointed.
    fn frozen_base(&self) -> Option<FrozenBase> {
        None
    }
    /// Data-parallel learning over `group`: the weights become rank 0's,
    /// every optimiser averages its gradients over the ranks before each
    /// step, and minibatches come from a stream of this rank's own (seeded
    /// by `seed` and the rank). Methods that do not learn data-parallel
    /// say so.
    fn join_group(
        &mut self,
        group: std::sync::Arc<expo_dist::ProcessGroup>,
        seed: u64,
    ) -> Result<(), AgentError> {
        let _ = (group, seed);
        Err(AgentError::Config(
            "this method does not learn data-parallel (EXPO-FT does): run it as one process".into(),
        ))
    }
}

/// A store's frozen weights and the base checkpoint they come from (see
/// [`Agent::frozen_base`]).
#[derive(Clone, Debug, PartialEq)]
pub struct FrozenBase {
    /// The var store holding them (its checkpoint file stem).
    pub store: &'static str,
    /// Their names in that store.
    pub names: BTreeSet<String>,
    /// The base checkpoint they were loaded from.
    pub checkpoint: PathBuf,
    /// Its SHA-256, hex.
    pub sha256: String,
}

/// Every optimiser's checkpointable tensors, keyed `<optimiser>/<tensor>`,
/// and its step count.
pub fn optimizer_tensors<A: Agent + ?Sized>(
    agent: &A,
) -> (BTreeMap<String, tch::Tensor>, BTreeMap<String, u64>) {
    let mut tensors = BTreeMap::new();
    let mut steps = BTreeMap::new();
    for (name, opt) in agent.optimizers() {
        let (state, step) = opt.state();
        for (k, t) in state {
            tensors.insert(format!("{name}/{k}"), t);
        }
        steps.insert(name.to_string(), step);
    }
    (tensors, steps)
}
