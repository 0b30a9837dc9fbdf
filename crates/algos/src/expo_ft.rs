//! EXPO-FT: a flow-matching base policy proposes chunks, a small tanh-Gaussian
//! edit policy nudges them, and a REDQ critic ensemble picks the best of the
//! base and edited candidates on the fly (OTF), both for acting and for the
//! TD target. See `shared/docs/ALGORITHM.md`; this file reads top to bottom:
//! config, networks, batches, OTF, the four update steps, acting, state.
//!
//! Chunks are flattened row-major: a chunk of `C` actions of dimension `A` is
//! a `[C*A]` row whose first `A` values are the first action.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::PathBuf;
use std::sync::Arc;

use expo_core::{ActionSpec, Observation, ObservationSpec};
use expo_nets::{
    images_to_tensor, polyak_update, rows_to_tensor, share_variables, EnsembleConfig, EnsembleMlp,
    FlowConfig, FlowPolicy, FusedEncoders, ObsEncoder, ObsEncoderConfig, TanhGaussian,
    TanhGaussianConfig, Temperature, TemperatureConfig,
};
use expo_pi05::policy::{Pi05Policy, Pi05PolicyConfig};
use expo_replay::{ChunkSpec, ChunkTransition, SampleFrom, Takeover, Timeout};
use rand::seq::index::sample as sample_indices;
use rand::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use crate::adam::Adam;
use crate::agent::{Agent, FrozenBase, Metrics, Policy, Published, Sampler};
use crate::augment::{augment, AugmentConfig};
use crate::AgentError;

/// What the base policy imitates during the online phase.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BaseData {
    /// Everything stored (demonstrations, policy and human steps alike).
    All,
    /// Successful episodes only; demonstrations count as successful. The
    /// default: on cube-pick it took all three seeds to at least 29/30
    /// within 10k online steps, against one seed of three with `all`
    /// (README, results).
    #[default]
    Successful,
    /// Demonstrations plus the human segments of online episodes
    /// (HG-DAgger's imitation data).
    DemosAndHuman,
    /// Successful episodes without the policy's steps before a human
    /// takeover (what the person had to rescue); their human segments and
    /// the policy's steps after the last one stay. See
    /// [`SampleFrom::SuccessfulUnrescued`].
    SuccessfulUnrescued,
}

impl BaseData {
    /// The replay filter the base policy's batches are drawn with.
    pub fn sample_from(self) -> SampleFrom {
        match self {
            BaseData::All => SampleFrom::All,
            BaseData::Successful => SampleFrom::SuccessfulOnly,
            BaseData::DemosAndHuman => SampleFrom::DemosAndHuman,
            BaseData::SuccessfulUnrescued => SampleFrom::SuccessfulUnrescued,
        }
    }
}

/// Every hyperparameter of the agent. Defaults are the paper's, with a small
/// encoder for 64x64 images on a CPU.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ExpoFtConfig {
    /// Actions per base-policy chunk, `H`.
    pub horizon: usize,
    /// Actions executed (and scored) per decision, `C <= H`. Default 4: the
    /// paper runs Cube Pick at 8, and its ablation finds 4 and 8 equal; on
    /// the built-in cube-pick 4 scored 95 and 98 of 100 against 92 and 86
    /// with 8 (seeds 0 and 1, docs/results.md): half the open-loop time
    /// before the grasp.
    pub replan: usize,
    /// Base samples per decision, `N` (2N candidates with the edits).
    pub num_samples: usize,
    /// Edit scale `beta`: edited = base + beta * tanh(u).
    pub edit_scale: f64,
    pub gamma: f64,
    /// Chunks in the return (1 = one-step chunk TD).
    pub n_step: usize,
    /// What an episode's time limit means to the TD target: `bootstrap`
    /// (from the episode's final observation) or `terminal` (the authors'
    /// masks: the return stops there). See [`Timeout`].
    pub timeout: Timeout,
    /// What a human taking over inside a chunk the policy began means to
    /// its TD target: `bootstrap` (the paper's: the executed chunk's return
    /// runs on past the takeover) or `terminal` (it stops there, worth
    /// nothing: a state the person must rescue is a failure of the
    /// policy's). See [`Takeover`].
    pub takeover: Takeover,
    /// Critic minibatches per update round.
    pub utd: usize,
    pub batch_size: usize,
    pub lr: f64,
    /// Polyak rate of the target Q heads. (The paper's base-policy target,
    /// `tau_pi = 1e-3`, is not kept: the authors' code updates one but
    /// never reads it; every proposal comes from the online base.)
    pub tau_critic: f64,
    /// Target-ensemble members whose minimum scores candidates and backs up values.
    pub target_subsample: usize,
    /// Euler steps of base-policy sampling.
    pub flow_steps: usize,
    /// Share of each critic batch drawn from demonstrations (RLPD-style);
    /// absent: uniform over all stored steps.
    pub demo_fraction: Option<f32>,
    /// What the base policy imitates during the online phase: `successful`
    /// (the default) or `demos-and-human` draw its own batch each round
    /// ([`BatchPurpose::Base`]); `all` reuses the critic's last minibatch
    /// for the first base step. See [`BaseData`].
    pub base_data: BaseData,
    /// Base-policy (flow-matching) steps per update round; the first reuses
    /// the critic's last minibatch when `base_data = "all"`, the others
    /// draw their own. The paper takes one step (its pi0.5 starts from a
    /// strong prior); our small flow policy, finetuned from 10 demos, learns
    /// from the online data much faster with 8 (cube-pick seed 1: 27/30 at
    /// 5k online steps against 19/30 with one), for ~1 s more per round.
    /// 0 keeps the base policy frozen online (the paper's frozen-base
    /// ablation; its loss is then NaN, not measured).
    pub base_steps: usize,
    /// Temperature target in the edit's own units: `-D/2 + D ln(beta)`
    /// (`D = C * A`), i.e. ALGORITHM.md's `-D/2` for the unscaled
    /// `tanh(u)`, carried over by the same `-D ln(beta)` the log-prob
    /// gets (the EXPO-FT code's `adjust_target_entropy` flag, which
    /// defaults to off there). `false`, the authors' default, compares the
    /// scaled edit's entropy with `-D/2` itself, which no edit can reach
    /// when `beta < 1 / (2 sqrt(e))` (~0.30; its largest entropy, uniform
    /// on the box, is `D ln(2 beta)`), so alpha only ever rises. With one
    /// temperature step per round at lr 3e-4 alpha stays within ~10% of 1
    /// over a run either way (docs/algorithm.md).
    pub adjust_target_entropy: bool,
    /// HG-DAgger (the paper's imitation baseline) instead of EXPO-FT: the
    /// base policy alone acts (one sample, no edits, no critic), and a round
    /// is `base_steps` flow-matching steps on `base_data` batches only (no
    /// critic, edit or temperature step). Set with `base_data =
    /// "demos-and-human"` for HG-DAgger proper.
    pub imitation_only: bool,
    pub critic: EnsembleConfig,
    pub critic_encoder: ObsEncoderConfig,
    pub edit: TanhGaussianConfig,
    pub temperature: TemperatureConfig,
    pub base: FlowConfig,
    /// pi0.5 as the base policy instead of the small flow policy (`base`
    /// is then unused): a GPU setting (see configs/pi05-*.toml).
    pub pi05: Option<Pi05PolicyConfig>,
    pub augment: AugmentConfig,
    /// At a decision, run the base's and the critic's image encoders as one
    /// grouped network ([`FusedEncoders`]: the same features up to float
    /// rounding, in fewer and larger convolutions; docs/results.md has the
    /// decision's time with and without); `false` runs them one by one.
    /// Where the two encoders' configurations differ, the critic's cameras
    /// are fused alone.
    pub fuse_acting_encoders: bool,
}

impl Default for ExpoFtConfig {
    fn default() -> Self {
        Self {
            horizon: 8,
            replan: 4,
            num_samples: 8,
            edit_scale: 0.2,
            gamma: 0.99,
            n_step: 1,
            timeout: Timeout::Bootstrap,
            takeover: Takeover::Bootstrap,
            utd: 20,
            batch_size: 64,
            lr: 3e-4,
            tau_critic: 5e-3,
            target_subsample: 2,
            flow_steps: 10,
            demo_fraction: None,
            base_data: BaseData::Successful,
            base_steps: 8,
            adjust_target_entropy: true,
            imitation_only: false,
            critic: EnsembleConfig::default(),
            critic_encoder: ObsEncoderConfig::default(),
            edit: TanhGaussianConfig::default(),
            temperature: TemperatureConfig::default(),
            base: FlowConfig::default(),
            pi05: None,
            augment: AugmentConfig::default(),
            fuse_acting_encoders: true,
        }
    }
}

impl ExpoFtConfig {
    /// The temperature's entropy target for edits of `dim = C * A` values
    /// (see [`ExpoFtConfig::adjust_target_entropy`]).
    pub fn target_entropy(&self, dim: i64) -> f64 {
        let dim = dim as f64;
        let unscaled = -dim / 2.0;
        if self.adjust_target_entropy {
            unscaled + dim * self.edit_scale.ln()
        } else {
            unscaled
        }
    }

    pub fn validate(&self) -> Result<(), AgentError> {
        let bad = |m: String| Err(AgentError::Config(m));
        if self.replan == 0 {
            return bad("replan (C) must be at least 1".into());
        }
        if self.imitation_only && self.base_steps == 0 {
            return bad(
                "imitation_only needs base_steps >= 1: its rounds are base steps only".into(),
            );
        }
        if self.replan > self.horizon {
            return bad(format!(
                "replan (C = {}) must not exceed horizon (H = {}): the robot cannot execute \
                 more actions than a chunk holds",
                self.replan, self.horizon
            ));
        }
        if self.pi05.is_none() && self.base.horizon != self.horizon as i64 {
            return bad(format!(
                "base.horizon ({}) must equal horizon ({})",
                self.base.horizon, self.horizon
            ));
        }
        for (name, v) in [
            ("num_samples", self.num_samples),
            ("n_step", self.n_step),
            ("utd", self.utd),
            ("batch_size", self.batch_size),
            ("flow_steps", self.flow_steps),
        ] {
            if v == 0 {
                return bad(format!("{name} must be at least 1"));
            }
        }
        if !(self.edit_scale > 0.0 && self.edit_scale.is_finite()) {
            return bad(format!("edit_scale must be > 0, got {}", self.edit_scale));
        }
        if !(self.gamma > 0.0 && self.gamma <= 1.0) {
            return bad(format!("gamma must be in (0, 1], got {}", self.gamma));
        }
        if !(self.tau_critic > 0.0 && self.tau_critic <= 1.0) {
            return bad(format!(
                "tau_critic must be in (0, 1], got {}",
                self.tau_critic
            ));
        }
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return bad(format!("lr must be > 0, got {}", self.lr));
        }
        if self.target_subsample == 0 || self.target_subsample as i64 > self.critic.members {
            return bad(format!(
                "target_subsample ({}) must be in 1..={} (critic.members)",
                self.target_subsample, self.critic.members
            ));
        }
        if let Some(f) = self.demo_fraction {
            if !(0.0..=1.0).contains(&f) {
                return bad(format!("demo_fraction must be in [0, 1], got {f}"));
            }
        }
        Ok(())
    }

    /// The replay buffer's chunk layout for this agent.
    pub fn chunk_spec(&self) -> ChunkSpec {
        ChunkSpec {
            chunk_len: self.replan,
            horizon: self.horizon,
            gamma: self.gamma as f32,
            n_step: self.n_step,
            timeout: self.timeout,
            takeover: self.takeover,
        }
    }
}

/// Images (one `[B, 3, H, W]` float tensor per camera, spec order) and proprio `[B, P]`.
pub struct ObsTensors {
    pub images: Vec<Tensor>,
    pub proprio: Tensor,
}

impl ObsTensors {
    pub fn from_observations(
        obs: &[&Observation],
        cameras: &[String],
        device: Device,
    ) -> Result<Self, AgentError> {
        let mut images = Vec::with_capacity(cameras.len());
        for name in cameras {
            let imgs: Vec<_> = obs
                .iter()
                .map(|o| {
                    o.camera(name).ok_or_else(|| {
                        AgentError::Config(format!("observation lacks camera '{name}'"))
                    })
                })
                .collect::<Result<_, _>>()?;
            images.push(images_to_tensor(&imgs, device)?);
        }
        let rows: Vec<&[f32]> = obs.iter().map(|o| o.proprio.as_slice()).collect();
        Ok(Self {
            images,
            proprio: rows_to_tensor(&rows, device),
        })
    }

    pub(crate) fn augmented(&self, cfg: &AugmentConfig) -> Self {
        Self {
            images: self.images.iter().map(|i| augment(i, cfg)).collect(),
            proprio: self.proprio.shallow_clone(),
        }
    }
}

/// A minibatch of chunk transitions as tensors.
pub struct ChunkBatch {
    pub obs: ObsTensors,
    pub next_obs: ObsTensors,
    /// Executed chunk `[B, C*A]`.
    pub actions: Tensor,
    /// Discounted reward inside the chunk(s) `[B]`.
    pub reward: Tensor,
    /// Bootstrap factor `gamma^k` `[B]`.
    pub discount: Tensor,
    /// 1.0 where the episode terminated inside `[B]`.
    pub done: Tensor,
    /// Base-policy target chunk `[B, H*A]`.
    pub base_actions: Tensor,
}

impl ChunkBatch {
    pub fn from_transitions(
        ts: &[ChunkTransition<'_>],
        cameras: &[String],
        device: Device,
    ) -> Result<Self, AgentError> {
        let obs: Vec<&Observation> = ts.iter().map(|t| t.observation).collect();
        let next: Vec<&Observation> = ts.iter().map(|t| t.next_observation).collect();
        let actions: Vec<&[f32]> = ts.iter().map(|t| t.actions.as_slice()).collect();
        let base: Vec<&[f32]> = ts.iter().map(|t| t.base_actions.as_slice()).collect();
        let col = |f: &dyn Fn(&ChunkTransition<'_>) -> f32| {
            Tensor::from_slice(&ts.iter().map(f).collect::<Vec<f32>>()).to_device(device)
        };
        Ok(Self {
            obs: ObsTensors::from_observations(&obs, cameras, device)?,
            next_obs: ObsTensors::from_observations(&next, cameras, device)?,
            actions: rows_to_tensor(&actions, device),
            reward: col(&|t| t.reward),
            discount: col(&|t| t.discount),
            done: col(&|t| if t.done { 1.0 } else { 0.0 }),
            base_actions: rows_to_tensor(&base, device),
        })
    }

    /// The batch on `device` (the agent's; batches are assembled on the CPU).
    pub fn to_device(&self, device: Device) -> ChunkBatch {
        let obs = |o: &ObsTensors| ObsTensors {
            images: o.images.iter().map(|i| i.to_device(device)).collect(),
            proprio: o.proprio.to_device(device),
        };
        ChunkBatch {
            obs: obs(&self.obs),
            next_obs: obs(&self.next_obs),
            actions: self.actions.to_device(device),
            reward: self.reward.to_device(device),
            discount: self.discount.to_device(device),
            done: self.done.to_device(device),
            base_actions: self.base_actions.to_device(device),
        }
    }
}

/// The critic: an image + proprio encoder and an ensemble of Q heads on
/// `(features, chunk)`. The encoder and the heads live in var stores of
/// their own: the target critic is a Polyak copy of the heads alone, and
/// every state (`s`, `s'`, acting) is encoded by the one online encoder,
/// under stop-gradient except in the critic loss (as the authors' code,
/// and DrQ-v2, do).
pub(crate) struct Critic {
    pub(crate) encoder: ObsEncoder,
    pub(crate) q: EnsembleMlp,
}

impl Critic {
    pub(crate) fn new(
        encoder_vs: &VarStore,
        q_vs: &VarStore,
        layout: &Layout,
        cfg: &ExpoFtConfig,
    ) -> Result<Self, AgentError> {
        let encoder = ObsEncoder::new(
            encoder_vs.root() / "encoder",
            &layout.cameras,
            layout.proprio_dim,
            &cfg.critic_encoder,
        )?;
        let q = q_heads(q_vs, encoder.out_dim(), layout, cfg)?;
        Ok(Self { encoder, q })
    }

    pub(crate) fn features(&self, obs: &ObsTensors) -> Result<Tensor, AgentError> {
        Ok(self.encoder.forward(&obs.images, &obs.proprio)?)
    }
}

/// The ensemble of Q heads on `features (F) + chunk (C*A)`, under `q`.
pub(crate) fn q_heads(
    vs: &VarStore,
    feature_dim: i64,
    layout: &Layout,
    cfg: &ExpoFtConfig,
) -> Result<EnsembleMlp, AgentError> {
    Ok(EnsembleMlp::new(
        vs.root() / "q",
        feature_dim + layout.chunk_dim(cfg.replan),
        1,
        &cfg.critic,
    )?)
}

/// Every member's Q: `features [R, F]`, `chunks [R, C*A]` -> `[E, R]`.
pub(crate) fn q_values(
    q: &EnsembleMlp,
    features: &Tensor,
    chunks: &Tensor,
) -> Result<Tensor, AgentError> {
    let x = Tensor::cat(&[features, chunks], 1);
    Ok(q.forward(&x)?.squeeze_dim(2))
}

/// Only the members listed (`[J]`): `[J, R]`.
pub(crate) fn q_members(
    q: &EnsembleMlp,
    features: &Tensor,
    chunks: &Tensor,
    members: &Tensor,
) -> Result<Tensor, AgentError> {
    let x = Tensor::cat(&[features, chunks], 1);
    Ok(q.forward_members(&x, members)?.squeeze_dim(2))
}

/// The base policy: the small flow policy (CPU, sims, tests) or pi0.5.
/// (A few of these exist per agent: their size does not matter.)
#[allow(clippy::large_enum_variant)]
enum Base {
    Flow(FlowPolicy),
    Pi05(Pi05Policy),
}

impl Base {
    /// Builds the base policy in `vs` (pi0.5: its weights under the
    /// checkpoint's names at the root, its LoRA adapters under `lora`).
    fn new(vs: &VarStore, layout: &Layout, cfg: &ExpoFtConfig) -> Result<Self, AgentError> {
        let Some(p) = &cfg.pi05 else {
            let policy = FlowPolicy::new(
                vs.root() / "policy",
                &layout.cameras,
                layout.proprio_dim,
                layout.action_dim,
                &cfg.base,
            )?;
            return Ok(Base::Flow(policy));
        };
        let mut p = p.clone();
        p.model.num_steps = cfg.flow_steps;
        let policy = Pi05Policy::new_in(
            &p,
            cfg.horizon,
            layout.action_dim as usize,
            layout.proprio_dim as usize,
            &vs.root(),
            &(vs.root() / PI05_ADAPTERS),
        )
        .map_err(pi05_error)?;
        if p.bf16 {
            expo_pi05::model::to_bfloat16(&pi05_weights(vs));
        }
        Ok(Base::Pi05(policy))
    }

    /// `n` chunks per observation, cut to the first `C` actions: `[B*n, C*A]`
    /// (row `b*n + i` is sample `i` of observation `b`).
    fn propose(
        &self,
        obs: &ObsTensors,
        n: i64,
        c: usize,
        steps: usize,
        a: i64,
    ) -> Result<Tensor, AgentError> {
        self.propose_encoded(obs, None, n, c, steps, a)
    }

    /// [`Base::propose`], with the flow policy's encoder features of `obs`
    /// given where they were computed already (by [`FusedEncoders`]).
    fn propose_encoded(
        &self,
        obs: &ObsTensors,
        features: Option<Tensor>,
        n: i64,
        c: usize,
        steps: usize,
        a: i64,
    ) -> Result<Tensor, AgentError> {
        let chunks = match self {
            Base::Flow(policy) => {
                let features = match features {
                    Some(f) => f,
                    None => policy.encode(&obs.images, &obs.proprio)?,
                };
                policy.sample_n(&features, n, steps)?
            }
            Base::Pi05(policy) => policy
                .propose(&obs.images, &obs.proprio, n)
                .map_err(pi05_error)?,
        };
        Ok(chunks.narrow(1, 0, c as i64 * a))
    }

    /// The flow policy's features of `obs` (its encoder's; pi0.5 encodes
    /// inside [`Base::propose_encoded`]: `None`).
    fn encode(&self, obs: &ObsTensors) -> Result<Option<Tensor>, AgentError> {
        Ok(match self.encoder() {
            Some(e) => Some(e.forward(&obs.images, &obs.proprio)?),
            None => None,
        })
    }

    /// The flow policy's observation encoder (pi0.5 has none of this kind).
    fn encoder(&self) -> Option<&ObsEncoder> {
        match self {
            Base::Flow(policy) => Some(policy.encoder()),
            Base::Pi05(_) => None,
        }
    }

    /// The flow-matching loss of target chunks `[B, H*A]`, back-propagated
    /// (pi0.5 with gradient checkpointing when configured); returns it.
    fn backward_loss(&self, obs: &ObsTensors, chunks: &Tensor) -> Result<f64, AgentError> {
        match self {
            Base::Flow(policy) => {
                let features = policy.encode(&obs.images, &obs.proprio)?;
                let loss = policy.loss_sampled(&features, chunks)?;
                loss.backward();
                Ok(loss.double_value(&[]))
            }
            Base::Pi05(policy) => policy
                .backward_loss(&obs.images, &obs.proprio, chunks)
                .map_err(pi05_error),
        }
    }
}

/// Where pi0.5's LoRA adapters sit in the base policy's var store.
const PI05_ADAPTERS: &str = "lora";

/// pi0.5's weights in a base var store, under the checkpoint's names.
fn pi05_weights(vs: &VarStore) -> HashMap<String, Tensor> {
    let prefix = format!("{PI05_ADAPTERS}.");
    vs.variables()
        .into_iter()
        .filter(|(k, _)| !k.starts_with(&prefix))
        .collect()
}

fn pi05_error(e: expo_pi05::Pi05Error) -> AgentError {
    AgentError::Config(format!("pi0.5 base policy: {e}"))
}

/// What a minibatch is drawn for: the caller decides where it comes from
/// (the trainer draws `Base` batches with [`BaseData::sample_from`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BatchPurpose {
    Critic,
    Base,
    /// RLPD's symmetric batch (HIL-SERL): half from the demonstrations and
    /// the human segments of online episodes (HIL-SERL's demo buffer, which
    /// its interventions join), half from the online episodes.
    DemosAndOnline,
}

/// Names and sizes the networks are built for.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Layout {
    pub cameras: Vec<String>,
    pub proprio_dim: i64,
    pub action_dim: i64,
}

impl Layout {
    pub fn new(obs: &ObservationSpec, act: &ActionSpec) -> Self {
        Self {
            cameras: obs.cameras.iter().map(|c| c.name.clone()).collect(),
            proprio_dim: obs.proprio_dim as i64,
            action_dim: act.dim() as i64,
        }
    }

    pub fn chunk_dim(&self, c: usize) -> i64 {
        c as i64 * self.action_dim
    }
}

/// What the critic scored: the winning chunk per observation, its value and
/// whether an edited candidate won.
struct OtfChoice {
    /// `[B, C*A]`
    chunk: Tensor,
    /// `[B]`: min over the subsampled members, of the winner.
    value: Tensor,
    /// `[B]` bool-as-float: 1 where an edited candidate won.
    edited: Tensor,
}

/// Losses and statistics of one update round, logged per episode.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct UpdateInfo {
    pub critic_loss: f64,
    pub q_mean: f64,
    pub target_mean: f64,
    pub base_loss: f64,
    pub edit_loss: f64,
    pub alpha: f64,
    pub edit_entropy: f64,
    /// Share of TD-target candidates that were edited chunks.
    pub edited_share: f64,
}

impl UpdateInfo {
    /// The figures by name, as `metrics.jsonl` logs them.
    pub fn metrics(&self) -> Metrics {
        Metrics::from([
            ("critic_loss".to_string(), self.critic_loss),
            ("q_mean".to_string(), self.q_mean),
            ("target_mean".to_string(), self.target_mean),
            ("base_loss".to_string(), self.base_loss),
            ("edit_loss".to_string(), self.edit_loss),
            ("alpha".to_string(), self.alpha),
            ("edit_entropy".to_string(), self.edit_entropy),
            ("edited_share".to_string(), self.edited_share),
        ])
    }
}

/// Where one update round's wall time went, in milliseconds (see
/// [`ExpoFt::last_round_timings`]; `expo-ft bench learner` prints them).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct RoundTimings {
    /// Drawing minibatches from the replay and making them tensors.
    pub assembly: f64,
    /// Image augmentation of `s` and `s'` (critic and base batches).
    pub augment: f64,
    /// The TD target's image encoders on `s'` (the critic's and the
    /// flow base's; pi0.5 encodes inside its proposals).
    pub td_encoders: f64,
    /// The TD target's N base samples per next state.
    pub td_propose: f64,
    /// The TD target's edits, candidates scored by the choosing pair, the
    /// winner valued by the other pair, `y` formed.
    pub td_score: f64,
    /// The critic's forward: encoder on `s`, Q heads, loss.
    pub critic_forward: f64,
    pub critic_backward: f64,
    /// Adam steps of encoder and heads, and the heads' Polyak update.
    pub critic_optimiser: f64,
    /// The base policy's flow-matching steps (forward, backward, Adam).
    pub base: f64,
    /// The edit and temperature steps.
    pub edit: f64,
}

impl RoundTimings {
    /// The whole TD target: encoders on `s'`, proposals, edits and scoring.
    pub fn td_target(&self) -> f64 {
        self.td_encoders + self.td_propose + self.td_score
    }

    pub fn total(&self) -> f64 {
        self.assembly
            + self.augment
            + self.td_target()
            + self.critic_forward
            + self.critic_backward
            + self.critic_optimiser
            + self.base
            + self.edit
    }
}

/// Where one decision's wall time went, in milliseconds (see
/// [`ExpoFt::last_decision_timings`]; `expo-ft bench learner` prints them).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct DecisionTimings {
    /// The observation made tensors.
    pub input: f64,
    /// The image encoders on the observation: the critic's and the flow
    /// base's (pi0.5 encodes inside `propose`), fused or one by one.
    pub encoders: f64,
    /// Whether the encoders ran fused ([`FusedEncoders`], on by default:
    /// `fuse_acting_encoders`; the fusing's own time is in `encoders`).
    pub fused_encoders: bool,
    /// The base policy's N chunks from the encoded observation: the flow's
    /// Euler steps.
    pub propose: f64,
    /// The edit policy on the N chunks, the 2N candidates' Q heads and the
    /// choice.
    pub edit_and_score: f64,
    /// The chosen chunk read back (and checked finite).
    pub output: f64,
}

impl DecisionTimings {
    pub fn total(&self) -> f64 {
        self.input + self.encoders + self.propose + self.edit_and_score + self.output
    }
}

/// Milliseconds since `t`.
pub(crate) fn ms_since(t: std::time::Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// What one decision returned.
#[derive(Clone, Debug)]
pub struct Decision {
    /// The chosen chunk, `C` actions of `A` values, flattened.
    pub chunk: Vec<f32>,
    pub edited: bool,
    pub q: f32,
}

/// The 2N candidates of one OTF decision ([`OtfPolicy::candidates`]): the N
/// base chunks, then their N edits, each with its score (the minimum of the
/// drawn target members); the decision takes the first highest.
#[derive(Clone, Debug, PartialEq)]
pub struct Candidates {
    /// `C` actions of `A` values each, flattened.
    pub chunks: Vec<Vec<f32>>,
    pub scores: Vec<f32>,
}

impl Candidates {
    /// Whether candidate `i` is an edit (the second half).
    pub fn edited(&self, i: usize) -> bool {
        i >= self.chunks.len() / 2
    }

    /// The candidate a decision takes: the first of the highest scores.
    pub fn chosen(&self) -> usize {
        let mut best = 0;
        for (i, s) in self.scores.iter().enumerate() {
            if *s > self.scores[best] {
                best = i;
            }
        }
        best
    }
}

pub struct ExpoFt {
    cfg: ExpoFtConfig,
    layout: Layout,
    device: Device,
    encoder_vs: VarStore,
    critic_vs: VarStore,
    critic: Critic,
    /// Polyak copy of the Q heads (no encoder: see [`Critic`]).
    critic_target_vs: VarStore,
    critic_target: EnsembleMlp,
    edit_vs: VarStore,
    edit: TanhGaussian,
    alpha_vs: VarStore,
    temperature: Temperature,
    base_vs: VarStore,
    base: Base,
    /// The base store's frozen variables (pi0.5 under LoRA; none for the
    /// flow policy): acting copies share them instead of copying them.
    frozen: Arc<BTreeSet<String>>,
    /// The base checkpoint they came from and its SHA-256.
    base_source: Option<(PathBuf, String)>,
    /// Where acting copies live (default: the learner's device).
    acting_device: Device,
    /// The frozen weights on `acting_device`, once, when that is another
    /// device (every copy there shares them).
    acting_frozen: Option<HashMap<String, Tensor>>,
    encoder_opt: Adam,
    critic_opt: Adam,
    edit_opt: Adam,
    alpha_opt: Adam,
    base_opt: Adam,
    rng: ChaCha8Rng,
    /// Data-parallel learning ([`ExpoFt::join_group`]): this rank's own
    /// stream for drawing minibatches (the shared `rng` keeps every other
    /// choice the same on all ranks).
    batch_rng: Option<ChaCha8Rng>,
    updates: u64,
    timings: RoundTimings,
    decision_timings: DecisionTimings,
}

impl ExpoFt {
    pub fn new(
        cfg: ExpoFtConfig,
        layout: Layout,
        seed: u64,
        device: Device,
    ) -> Result<Self, AgentError> {
        cfg.validate()?;
        tch::manual_seed(seed as i64);
        let encoder_vs = VarStore::new(device);
        let critic_vs = VarStore::new(device);
        let critic = Critic::new(&encoder_vs, &critic_vs, &layout, &cfg)?;
        let feat = critic.encoder.out_dim();
        let mut critic_target_vs = VarStore::new(device);
        let critic_target = q_heads(&critic_target_vs, feat, &layout, &cfg)?;
        critic_target_vs.copy(&critic_vs)?;
        critic_target_vs.freeze();
        let edit_vs = VarStore::new(device);
        let chunk = layout.chunk_dim(cfg.replan);
        let edit = TanhGaussian::new(edit_vs.root() / "edit", feat + chunk, chunk, &cfg.edit)?;
        let alpha_vs = VarStore::new(device);
        let temperature = Temperature::new(alpha_vs.root() / "temperature", &cfg.temperature)?;
        let base_vs = VarStore::new(device);
        let base = Base::new(&base_vs, &layout, &cfg)?;
        let mut base_source = None;
        if let Some(path) = cfg.pi05.as_ref().and_then(|p| p.checkpoint.as_ref()) {
            expo_pi05::load::load_checkpoint_into(&pi05_weights(&base_vs), path)
                .map_err(pi05_error)?;
            base_source = Some((path.clone(), sha256_of(path)?));
        }
        let frozen: BTreeSet<String> = base_vs
            .variables()
            .into_iter()
            .filter(|(_, t)| !t.requires_grad())
            .map(|(k, _)| k)
            .collect();
        let encoder_opt = Adam::new(&encoder_vs, cfg.lr);
        let critic_opt = Adam::new(&critic_vs, cfg.lr);
        let edit_opt = Adam::new(&edit_vs, cfg.lr);
        let alpha_opt = Adam::new(&alpha_vs, cfg.lr);
        let base_opt = Adam::new(&base_vs, cfg.lr);
        Ok(Self {
            cfg,
            layout,
            device,
            encoder_vs,
            critic_vs,
            critic,
            critic_target_vs,
            critic_target,
            edit_vs,
            edit,
            alpha_vs,
            temperature,
            base_vs,
            base,
            frozen: Arc::new(frozen),
            base_source,
            acting_device: device,
            acting_frozen: None,
            encoder_opt,
            critic_opt,
            edit_opt,
            alpha_opt,
            base_opt,
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0xa6e7),
            batch_rng: None,
            updates: 0,
            timings: RoundTimings::default(),
            decision_timings: DecisionTimings::default(),
        })
    }

    pub fn config(&self) -> &ExpoFtConfig {
        &self.cfg
    }

    pub fn layout(&self) -> &Layout {
        &self.layout
    }

    pub fn device(&self) -> Device {
        self.device
    }

    /// Puts acting copies (those made from now on) on `device`: the
    /// weights that train are copied there at every publish, the frozen
    /// ones once, shared by every copy there.
    pub fn set_acting_device(&mut self, device: Device) -> Result<(), AgentError> {
        self.acting_frozen = if device == self.device || self.frozen.is_empty() {
            None
        } else {
            let vars = self.base_vs.variables();
            let mut on = HashMap::with_capacity(self.frozen.len());
            for name in self.frozen.iter() {
                let t = tch::no_grad(|| vars[name].f_to_device(device))?;
                on.insert(name.clone(), t);
            }
            Some(on)
        };
        self.acting_device = device;
        Ok(())
    }

    /// Where acting copies live.
    pub fn acting_device(&self) -> Device {
        self.acting_device
    }

    /// Names of the base policy's frozen variables (empty for the flow
    /// policy).
    pub fn frozen_names(&self) -> &BTreeSet<String> {
        &self.frozen
    }

    /// Update rounds done so far.
    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// The agent's own RNG (batch sampling, target subsets, libtorch seeds).
    pub fn rng(&mut self) -> &mut ChaCha8Rng {
        &mut self.rng
    }

    /// Where the last update round's wall time went.
    pub fn last_round_timings(&self) -> &RoundTimings {
        &self.timings
    }

    /// The networks acting reads, borrowed.
    fn nets(&self) -> ActingNets<'_> {
        ActingNets {
            cfg: &self.cfg,
            layout: &self.layout,
            device: self.device,
            base: &self.base,
            critic: &self.critic,
            critic_target: &self.critic_target,
            edit: &self.edit,
        }
    }

    /// The TD target of `batch` at its (augmented) next observations
    /// `next`: OTF over `N` chunks of the **online** base policy and their
    /// edits picks `a*` by the minimum of one random pair of target heads
    /// (`choose`), and an independently drawn pair (`value`) values it:
    /// `y = R + gamma^k (1 - done) min_{value} Q'(s', a*)`. Returns `y`
    /// `[B]` and the share of edited winners.
    fn td_target_of(
        &self,
        batch: &ChunkBatch,
        next: &ObsTensors,
        choose: &Tensor,
        value: &Tensor,
        timings: &mut RoundTimings,
    ) -> Result<(Tensor, f64), AgentError> {
        let n = self.cfg.num_samples as i64;
        let (c, a) = (self.cfg.replan, self.layout.action_dim);
        tch::no_grad(|| {
            let t = std::time::Instant::now();
            let features = self.critic.features(next)?;
            let base_features = self.base.encode(next)?;
            timings.td_encoders += ms_since(t);
            let t = std::time::Instant::now();
            let base =
                self.base
                    .propose_encoded(next, base_features, n, c, self.cfg.flow_steps, a)?;
            timings.td_propose += ms_since(t);
            let t = std::time::Instant::now();
            let choice = self.nets().otf(&features, &base, choose)?;
            let v = q_members(&self.critic_target, &features, &choice.chunk, value)?
                .min_dim(0, false)
                .0;
            let y = td_target(&batch.reward, &batch.discount, &batch.done, &v);
            let edited = choice.edited.mean(Kind::Float).double_value(&[]);
            timings.td_score += ms_since(t);
            Ok((y, edited))
        })
    }

    /// The TD target of `batch` as it is (no augmentation), choosing among
    /// the candidates with target members `choose` and valuing the winner
    /// with members `value`: what a critic step regresses on, for
    /// inspection (Q-bias measurements, tests). Draws from libtorch's
    /// generator (reseed it for a repeatable answer).
    pub fn td_target_with(
        &self,
        batch: &ChunkBatch,
        choose: &[i64],
        value: &[i64],
    ) -> Result<Tensor, AgentError> {
        let members = self.cfg.critic.members;
        let to_tensor = |m: &[i64]| {
            if m.is_empty() || m.iter().any(|&i| !(0..members).contains(&i)) {
                return Err(AgentError::Config(format!(
                    "target members {m:?}: expected at least one index in 0..{members}"
                )));
            }
            Ok(Tensor::from_slice(m).to_device(self.device))
        };
        let (choose, value) = (to_tensor(choose)?, to_tensor(value)?);
        let batch = batch.to_device(self.device);
        let mut timings = RoundTimings::default();
        Ok(self
            .td_target_of(&batch, &batch.next_obs, &choose, &value, &mut timings)?
            .0)
    }

    /// One critic step on `batch` (already sampled); returns (loss, q mean,
    /// target mean, edited share) and the augmented observations for reuse.
    fn critic_step(&mut self, batch: &ChunkBatch) -> Result<(UpdateInfo, ObsTensors), AgentError> {
        let t = std::time::Instant::now();
        let obs = batch.obs.augmented(&self.cfg.augment);
        let next = batch.next_obs.augmented(&self.cfg.augment);
        self.timings.augment += ms_since(t);
        let choose = target_members(&mut self.rng, &self.cfg, self.device);
        let value = target_members(&mut self.rng, &self.cfg, self.device);
        let mut timings = std::mem::take(&mut self.timings);
        let target = self.td_target_of(batch, &next, &choose, &value, &mut timings);
        self.timings = timings;
        let (target, edited_share) = target?;
        let t = std::time::Instant::now();
        let features = self.critic.features(&obs)?;
        let q = q_values(&self.critic.q, &features, &batch.actions)?;
        let loss = (&q - target.unsqueeze(0)).square().mean(Kind::Float);
        self.timings.critic_forward += ms_since(t);
        let t = std::time::Instant::now();
        self.encoder_opt.zero_grad();
        self.critic_opt.zero_grad();
        loss.backward();
        self.timings.critic_backward += ms_since(t);
        let t = std::time::Instant::now();
        self.encoder_opt.step()?;
        self.critic_opt.step()?;
        polyak_update(&self.critic_target_vs, &self.critic_vs, self.cfg.tau_critic)?;
        self.timings.critic_optimiser += ms_since(t);
        let info = UpdateInfo {
            critic_loss: loss.double_value(&[]),
            q_mean: q.mean(Kind::Float).double_value(&[]),
            target_mean: target.mean(Kind::Float).double_value(&[]),
            edited_share,
            ..UpdateInfo::default()
        };
        Ok((info, obs))
    }

    /// Flow-matching step of the base policy on `obs` (augmented) and target
    /// chunks `[B, H*A]`.
    fn base_step(&mut self, obs: &ObsTensors, chunks: &Tensor) -> Result<f64, AgentError> {
        self.base_opt.zero_grad();
        let loss = self.base.backward_loss(obs, chunks)?;
        self.base_opt.step()?;
        Ok(loss)
    }

    /// Edit-policy step on the critic's last minibatch: the edit of each
    /// **stored executed chunk** `actions [B, C*A]` (policy, edited, human
    /// or demonstration alike), on the same augmented `obs` the critic saw,
    /// maximises the online members' mean Q with an entropy bonus; then the
    /// temperature step. Returns (edit loss, alpha, entropy).
    pub fn edit_and_alpha_step(
        &mut self,
        obs: &ObsTensors,
        actions: &Tensor,
    ) -> Result<(f64, f64, f64), AgentError> {
        let features = tch::no_grad(|| self.critic.features(obs))?;
        let (edited, log_prob) = self.nets().edit_chunks(&features, actions, false)?;
        let q = q_values(&self.critic.q, &features, &edited)?.mean_dim(0, false, Kind::Float);
        let alpha = self.temperature.alpha().detach();
        let loss = (&alpha * &log_prob - q).mean(Kind::Float);
        self.edit_opt.backward_step(&loss)?;
        let entropy = (-log_prob).detach();
        let target_entropy = self
            .cfg
            .target_entropy(self.layout.chunk_dim(self.cfg.replan));
        let alpha_loss = self.temperature.loss(&entropy, target_entropy)?;
        self.alpha_opt.backward_step(&alpha_loss)?;
        Ok((
            loss.double_value(&[]),
            self.temperature.value(),
            entropy.mean(Kind::Float).double_value(&[]),
        ))
    }

    /// One update round: `utd` critic minibatches, then on the last one a
    /// base step, an edit step and a temperature step. `sample` draws a
    /// minibatch of chunk transitions for a purpose, given the agent's RNG;
    /// the base steps ask for their own batches ([`BatchPurpose::Base`]),
    /// all but the first when `base_data` is `all`.
    pub fn update<F>(&mut self, mut sample: F) -> Result<UpdateInfo, AgentError>
    where
        F: FnMut(&mut ChaCha8Rng, usize, BatchPurpose) -> Result<ChunkBatch, AgentError>,
    {
        reseed_torch(&mut self.rng);
        self.timings = RoundTimings::default();
        if self.cfg.imitation_only {
            return self.imitation_round(sample);
        }
        let mut sums = UpdateInfo::default();
        let mut last = None;
        for _ in 0..self.cfg.utd {
            let t = std::time::Instant::now();
            let rng = self.batch_rng.as_mut().unwrap_or(&mut self.rng);
            let batch =
                sample(rng, self.cfg.batch_size, BatchPurpose::Critic)?.to_device(self.device);
            self.timings.assembly += ms_since(t);
            let (info, obs) = self.critic_step(&batch)?;
            sums.critic_loss += info.critic_loss;
            sums.q_mean += info.q_mean;
            sums.target_mean += info.target_mean;
            sums.edited_share += info.edited_share;
            last = Some((batch, obs));
        }
        let k = self.cfg.utd as f64;
        let mut info = UpdateInfo {
            critic_loss: sums.critic_loss / k,
            q_mean: sums.q_mean / k,
            target_mean: sums.target_mean / k,
            edited_share: sums.edited_share / k,
            ..UpdateInfo::default()
        };
        if let Some((batch, obs)) = last {
            let mut base_loss = 0.0;
            for i in 0..self.cfg.base_steps {
                base_loss += if i == 0 && self.cfg.base_data == BaseData::All {
                    let t = std::time::Instant::now();
                    let loss = self.base_step(&obs, &batch.base_actions)?;
                    self.timings.base += ms_since(t);
                    loss
                } else {
                    self.base_step_on_own_batch(&mut sample)?
                };
            }
            // No base step (a frozen base): no loss was measured.
            info.base_loss = match self.cfg.base_steps {
                0 => f64::NAN,
                n => base_loss / n as f64,
            };
            let t = std::time::Instant::now();
            let (edit_loss, alpha, entropy) = self.edit_and_alpha_step(&obs, &batch.actions)?;
            self.timings.edit += ms_since(t);
            info.edit_loss = edit_loss;
            info.alpha = alpha;
            info.edit_entropy = entropy;
        }
        self.updates += 1;
        Ok(info)
    }

    /// A base step on a `Base` batch of its own (augmented), timed.
    fn base_step_on_own_batch<F>(&mut self, sample: &mut F) -> Result<f64, AgentError>
    where
        F: FnMut(&mut ChaCha8Rng, usize, BatchPurpose) -> Result<ChunkBatch, AgentError>,
    {
        let t = std::time::Instant::now();
        let rng = self.batch_rng.as_mut().unwrap_or(&mut self.rng);
        let b = sample(rng, self.cfg.batch_size, BatchPurpose::Base)?.to_device(self.device);
        self.timings.assembly += ms_since(t);
        let t = std::time::Instant::now();
        let obs = b.obs.augmented(&self.cfg.augment);
        self.timings.augment += ms_since(t);
        let t = std::time::Instant::now();
        let loss = self.base_step(&obs, &b.base_actions)?;
        self.timings.base += ms_since(t);
        Ok(loss)
    }

    /// An imitation-only round (`imitation_only`): `base_steps` base steps,
    /// each on its own `Base` batch.
    fn imitation_round<F>(&mut self, mut sample: F) -> Result<UpdateInfo, AgentError>
    where
        F: FnMut(&mut ChaCha8Rng, usize, BatchPurpose) -> Result<ChunkBatch, AgentError>,
    {
        let mut base_loss = 0.0;
        for _ in 0..self.cfg.base_steps {
            base_loss += self.base_step_on_own_batch(&mut sample)?;
        }
        self.updates += 1;
        Ok(UpdateInfo {
            base_loss: base_loss / self.cfg.base_steps as f64,
            ..UpdateInfo::default()
        })
    }

    /// Supervised flow-matching step of the base policy alone (the SFT
    /// phase). Returns the loss.
    pub fn sft_step(&mut self, batch: &ChunkBatch) -> Result<f64, AgentError> {
        reseed_torch(&mut self.rng);
        let batch = batch.to_device(self.device);
        let obs = batch.obs.augmented(&self.cfg.augment);
        self.base_opt.zero_grad();
        let loss = self.base.backward_loss(&obs, &batch.base_actions)?;
        self.base_opt.step()?;
        Ok(loss)
    }

    /// One decision for one observation: OTF over N base samples and their
    /// edits, scored by the minimum of a random pair of target Q-nets.
    pub fn act(&mut self, obs: &Observation) -> Result<Decision, AgentError> {
        reseed_torch(&mut self.rng);
        if self.cfg.imitation_only {
            return base_decision(self.nets().act_base(obs)?);
        }
        let members = target_members(&mut self.rng, &self.cfg, self.device);
        let mut timings = DecisionTimings::default();
        let decision = self.nets().act(obs, &members, &mut timings);
        self.decision_timings = timings;
        decision
    }

    /// Where the last decision's time went.
    pub fn last_decision_timings(&self) -> &DecisionTimings {
        &self.decision_timings
    }

    /// The base policy alone (no critic, no edit): the SFT policy's action.
    pub fn act_base(&mut self, obs: &Observation) -> Result<Vec<f32>, AgentError> {
        reseed_torch(&mut self.rng);
        self.nets().act_base(obs)
    }

    /// A copy of the acting networks (base, critic encoder and heads,
    /// target heads, edit policy) as they are now, with its own RNG: what
    /// an acting thread uses while updates go on elsewhere.
    pub fn acting_copy(&self, seed: u64) -> Result<OtfPolicy, AgentError> {
        let mut p = OtfPolicy::new(
            self.cfg.clone(),
            self.layout.clone(),
            seed,
            self.acting_device,
            self.frozen.clone(),
        )?;
        if !self.frozen.is_empty() {
            // Built with weights of its own, which this frees: the frozen
            // ones exist once per device.
            let own;
            let source = match &self.acting_frozen {
                Some(on) => on,
                None => {
                    own = self.base_vs.variables();
                    &own
                }
            };
            share_variables(&p.base_vs, source, &self.frozen)?;
        }
        self.publish_into(&mut p)?;
        Ok(p)
    }

    /// Copies the acting networks into `policy` (no allocation) and stamps
    /// it with the number of update rounds behind these weights.
    pub fn publish_into(&self, policy: &mut OtfPolicy) -> Result<(), AgentError> {
        policy.copy_nets(self.acting_stores(), self.updates)
    }

    fn acting_stores(&self) -> [&VarStore; 5] {
        [
            &self.base_vs,
            &self.encoder_vs,
            &self.critic_vs,
            &self.critic_target_vs,
            &self.edit_vs,
        ]
    }

    /// Data-parallel learning over `group` (one process per rank, every
    /// rank built with the same config and seed): every network becomes
    /// rank 0's, each optimiser averages its gradients over the ranks
    /// before every step, and the minibatches come from a stream of this
    /// rank's own (seeded by `seed` and the rank), so the ranks learn from
    /// different samples while the algorithm's other draws (target members,
    /// libtorch's generator) stay alike. An update round on R ranks of
    /// batch B is then one of batch R x B. Rounds of all ranks must be
    /// called in step: a rank that stops makes the others' next collective
    /// fail after the group's timeout.
    pub fn join_group(
        &mut self,
        group: Arc<expo_dist::ProcessGroup>,
        seed: u64,
    ) -> Result<(), AgentError> {
        // The frozen base weights (pi0.5) come from the same file on every
        // rank: only what trains, and the targets, cross.
        // By name: a store's map has its own order in every process.
        for (name, vs) in self.var_stores() {
            let mut vars: Vec<(String, Tensor)> = vs
                .variables()
                .into_iter()
                .filter(|(k, _)| name != "base" || !self.frozen.contains(k))
                .collect();
            vars.sort_by(|a, b| a.0.cmp(&b.0));
            let vars: Vec<Tensor> = vars.into_iter().map(|(_, t)| t).collect();
            group.broadcast(&vars, 0)?;
        }
        for (_, opt) in self.optimizers_mut() {
            opt.set_sync(Some(group.clone()));
        }
        let rank = group.rank() as u64;
        self.batch_rng = Some(ChaCha8Rng::seed_from_u64(
            seed ^ 0x5eed_ba7c ^ rank.wrapping_mul(0x9e37_79b9_7f4a_7c15),
        ));
        Ok(())
    }

    /// Every network, by file stem, for checkpoints.
    pub fn var_stores(&self) -> [(&'static str, &VarStore); 6] {
        [
            ("encoder", &self.encoder_vs),
            ("critic", &self.critic_vs),
            ("critic_target", &self.critic_target_vs),
            ("edit", &self.edit_vs),
            ("temperature", &self.alpha_vs),
            ("base", &self.base_vs),
        ]
    }

    pub fn var_stores_mut(&mut self) -> [(&'static str, &mut VarStore); 6] {
        [
            ("encoder", &mut self.encoder_vs),
            ("critic", &mut self.critic_vs),
            ("critic_target", &mut self.critic_target_vs),
            ("edit", &mut self.edit_vs),
            ("temperature", &mut self.alpha_vs),
            ("base", &mut self.base_vs),
        ]
    }

    pub fn optimizers(&self) -> [(&'static str, &Adam); 5] {
        [
            ("encoder", &self.encoder_opt),
            ("critic", &self.critic_opt),
            ("edit", &self.edit_opt),
            ("temperature", &self.alpha_opt),
            ("base", &self.base_opt),
        ]
    }

    pub fn optimizers_mut(&mut self) -> [(&'static str, &mut Adam); 5] {
        [
            ("encoder", &mut self.encoder_opt),
            ("critic", &mut self.critic_opt),
            ("edit", &mut self.edit_opt),
            ("temperature", &mut self.alpha_opt),
            ("base", &mut self.base_opt),
        ]
    }

    /// Counters and RNG state, for checkpoints.
    pub fn counters(&self) -> AgentCounters {
        AgentCounters {
            updates: self.updates,
            rng: self.rng.clone(),
        }
    }

    pub fn restore_counters(&mut self, c: AgentCounters) {
        self.updates = c.updates;
        self.rng = c.rng;
    }
}

/// The agent's non-tensor state.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct AgentCounters {
    pub updates: u64,
    pub rng: ChaCha8Rng,
}

impl AgentCounters {
    /// As a checkpoint's `Agent::counters` holds it.
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::to_value(self).unwrap_or_default()
    }

    /// From a checkpoint's counters, refused by name where malformed.
    pub fn from_json(value: serde_json::Value) -> Result<Self, AgentError> {
        serde_json::from_value(value)
            .map_err(|e| AgentError::Checkpoint(format!("agent counters: {e}")))
    }
}

/// Reseeds libtorch's generator from `rng`, so every random tensor is a
/// function of state the checkpoint holds.
pub(crate) fn reseed_torch(rng: &mut ChaCha8Rng) {
    tch::manual_seed((rng.next_u64() >> 1) as i64);
}

/// A random subset of `target_subsample` ensemble members, as indices.
pub(crate) fn target_members(rng: &mut ChaCha8Rng, cfg: &ExpoFtConfig, device: Device) -> Tensor {
    let e = cfg.critic.members as usize;
    let idx: Vec<i64> = sample_indices(rng, e, cfg.target_subsample)
        .into_iter()
        .map(|i| i as i64)
        .collect();
    Tensor::from_slice(&idx).to_device(device)
}

/// The networks acting reads (and the TD target's OTF), borrowed from the
/// agent or from a published [`OtfPolicy`].
struct ActingNets<'a> {
    cfg: &'a ExpoFtConfig,
    layout: &'a Layout,
    device: Device,
    base: &'a Base,
    critic: &'a Critic,
    critic_target: &'a EnsembleMlp,
    edit: &'a TanhGaussian,
}

/// The acting encoders fused: the flow base's and the critic's where their
/// image configurations match, else the critic's cameras alone; `None`
/// where neither can be (a camera-less layout) or `fuse_acting_encoders`
/// is off.
fn fuse_encoders(cfg: &ExpoFtConfig, base: &Base, critic: &Critic) -> Option<FusedEncoders> {
    if !cfg.fuse_acting_encoders {
        return None;
    }
    if let Some(b) = base.encoder() {
        if let Ok(f) = FusedEncoders::new(&[b, &critic.encoder]) {
            return Some(f);
        }
    }
    FusedEncoders::new(&[&critic.encoder]).ok()
}

impl ActingNets<'_> {
    /// Edits chunks with the edit policy: `features [R, F]` (detached),
    /// `chunks [R, C*A]` -> (edited chunk, log-prob of the edit `[R]`).
    fn edit_chunks(
        &self,
        features: &Tensor,
        chunks: &Tensor,
        deterministic: bool,
    ) -> Result<(Tensor, Tensor), AgentError> {
        let x = Tensor::cat(&[features, chunks], 1);
        let s = self.edit.sample(&x, deterministic)?;
        let edited = self.apply_edit(chunks, &s.action);
        let log_prob = scaled_edit_log_prob(&s.log_prob, chunks.size()[1], self.cfg.edit_scale);
        Ok((edited, log_prob))
    }

    /// `chunks + beta * u`, kept in the action box.
    fn apply_edit(&self, chunks: &Tensor, u: &Tensor) -> Tensor {
        (chunks + u * self.cfg.edit_scale).clamp(-1.0, 1.0)
    }

    /// OTF selection among `base [B*N, C*A]` and their edits, scored by the
    /// minimum over `members` of the target heads on the encoder's
    /// `features [B, F]` (which the edit policy sees too).
    fn otf(
        &self,
        features: &Tensor,
        base: &Tensor,
        members: &Tensor,
    ) -> Result<OtfChoice, AgentError> {
        let b = features.size()[0];
        let n = self.cfg.num_samples as i64;
        let d = base.size()[1];
        let (candidates, q) = self.scored_candidates(features, base, members)?;
        let all = Tensor::arange(q.size()[0], (Kind::Int64, q.device()));
        let (best, value) = otf_select(&q, &all);
        let chunk = candidates
            .gather(1, &best.view([b, 1, 1]).expand([b, 1, d], false), false)
            .squeeze_dim(1);
        let edited = best.ge(n).to_kind(Kind::Float);
        Ok(OtfChoice {
            chunk,
            value,
            edited,
        })
    }

    /// OTF's candidates, `[B, 2N, D]` (the N base chunks, then their N
    /// edits), and every one's score by each of `members` of the target
    /// heads, `[J, B, 2N]`.
    fn scored_candidates(
        &self,
        features: &Tensor,
        base: &Tensor,
        members: &Tensor,
    ) -> Result<(Tensor, Tensor), AgentError> {
        let b = features.size()[0];
        let n = self.cfg.num_samples as i64;
        let d = base.size()[1];
        let edit_in = features.repeat_interleave_self_int(n, 0, None);
        // The edits alone: no log-prob is needed to choose.
        let u = self
            .edit
            .sample_action(&Tensor::cat(&[&edit_in, base], 1), false)?;
        let edited = self.apply_edit(base, &u);
        let candidates = Tensor::cat(&[base.view([b, n, d]), edited.view([b, n, d])], 1);
        let flat = candidates.view([b * 2 * n, d]);
        let feats = features.repeat_interleave_self_int(2 * n, 0, None);
        let j = members.size()[0];
        let q = q_members(self.critic_target, &feats, &flat, members)?.view([j, b, 2 * n]);
        Ok((candidates, q))
    }

    /// The candidates one decision on `obs` chooses among, with their
    /// scores (the minimum over `members`): what [`Self::act`] computes
    /// before its argmax, for tools that ask whether the critic prefers the
    /// candidates that do better.
    fn candidates(&self, obs: &Observation, members: &Tensor) -> Result<Candidates, AgentError> {
        let t = ObsTensors::from_observations(&[obs], &self.layout.cameras, self.device)?;
        let d = self.cfg.replan * self.layout.action_dim as usize;
        tch::no_grad(|| {
            let (features, base) = self.encode_and_propose(&t, &mut DecisionTimings::default())?;
            let (candidates, q) = self.scored_candidates(&features, &base, members)?;
            let scores = q.min_dim(0, false).0.view([-1]);
            let values = Vec::<f32>::try_from(&candidates.view([-1]))?;
            Ok(Candidates {
                chunks: values.chunks(d).map(|x| x.to_vec()).collect(),
                scores: Vec::<f32>::try_from(&scores)?,
            })
        })
    }

    /// A decision's first half: the critic's features of `t` and the base
    /// policy's N chunks `[N, C*A]` (encoders fused where they can be).
    fn encode_and_propose(
        &self,
        t: &ObsTensors,
        timings: &mut DecisionTimings,
    ) -> Result<(Tensor, Tensor), AgentError> {
        let (c, a) = (self.cfg.replan, self.layout.action_dim);
        let n = self.cfg.num_samples as i64;
        // The encoders fused afresh at every decision, from the weights
        // as they are now (a snapshot kept between decisions measured
        // no faster: oneDNN prepares its weights on every call), so no
        // weight update can leave a stale copy behind.
        let t0 = std::time::Instant::now();
        let fused = FusedEncoders::fusable(&t.images)
            .then(|| fuse_encoders(self.cfg, self.base, self.critic))
            .flatten();
        timings.fused_encoders = fused.is_some();
        let (base_features, features) = match fused {
            Some(fused) => {
                // The critic's features last, the base's (if fused) before.
                let mut encoded = fused.forward(&t.images, &t.proprio)?;
                let critic = encoded
                    .pop()
                    .expect("FusedEncoders holds at least one encoder");
                (encoded.pop(), critic)
            }
            None => (self.base.encode(t)?, self.critic.features(t)?),
        };
        timings.encoders = ms_since(t0);
        let t0 = std::time::Instant::now();
        let base = self
            .base
            .propose_encoded(t, base_features, n, c, self.cfg.flow_steps, a)?;
        timings.propose = ms_since(t0);
        Ok((features, base))
    }

    /// One OTF decision for one observation, scored by `members` of the
    /// target heads; `timings` gets where its time went.
    fn act(
        &self,
        obs: &Observation,
        members: &Tensor,
        timings: &mut DecisionTimings,
    ) -> Result<Decision, AgentError> {
        let t0 = std::time::Instant::now();
        let t = ObsTensors::from_observations(&[obs], &self.layout.cameras, self.device)?;
        timings.input = ms_since(t0);
        tch::no_grad(|| {
            let (features, base) = self.encode_and_propose(&t, timings)?;
            let t0 = std::time::Instant::now();
            let choice = self.otf(&features, &base, members)?;
            timings.edit_and_score = ms_since(t0);
            let t0 = std::time::Instant::now();
            let decision = Decision {
                chunk: finite_chunk(Vec::<f32>::try_from(&choice.chunk.view([-1]))?)?,
                edited: choice.edited.double_value(&[0]) > 0.5,
                q: choice.value.double_value(&[0]) as f32,
            };
            timings.output = ms_since(t0);
            Ok(decision)
        })
    }

    fn act_base(&self, obs: &Observation) -> Result<Vec<f32>, AgentError> {
        let t = ObsTensors::from_observations(&[obs], &self.layout.cameras, self.device)?;
        let (c, a) = (self.cfg.replan, self.layout.action_dim);
        tch::no_grad(|| {
            let chunk = self.base.propose(&t, 1, c, self.cfg.flow_steps, a)?;
            finite_chunk(Vec::<f32>::try_from(&chunk.view([-1]))?)
        })
    }
}

/// A chunk to act on, refused if any of its values is NaN or infinite.
pub(crate) fn finite_chunk(chunk: Vec<f32>) -> Result<Vec<f32>, AgentError> {
    match chunk.iter().position(|x| !x.is_finite()) {
        None => Ok(chunk),
        Some(i) => Err(AgentError::NonFinite(format!(
            "the policy's chunk holds {} at value {i} of {} (a diverged or damaged policy); \
             it is not acted on",
            chunk[i],
            chunk.len()
        ))),
    }
}

/// A published copy of the agent's acting networks with its own RNG: the
/// policy an acting thread uses while update rounds run on another thread
/// (the asynchronous schedule). It never trains; [`ExpoFt::publish_into`]
/// refreshes its weights in place.
pub struct OtfPolicy {
    cfg: ExpoFtConfig,
    layout: Layout,
    device: Device,
    base_vs: VarStore,
    base: Base,
    encoder_vs: VarStore,
    critic_vs: VarStore,
    critic: Critic,
    critic_target_vs: VarStore,
    critic_target: EnsembleMlp,
    edit_vs: VarStore,
    edit: TanhGaussian,
    /// The base store's frozen variables: shared with the agent (or with
    /// the other copies on this device), never copied at a publish.
    frozen: Arc<BTreeSet<String>>,
    timings: DecisionTimings,
    rng: ChaCha8Rng,
    version: u64,
}

impl OtfPolicy {
    fn new(
        cfg: ExpoFtConfig,
        layout: Layout,
        seed: u64,
        device: Device,
        frozen: Arc<BTreeSet<String>>,
    ) -> Result<Self, AgentError> {
        let mut base_vs = VarStore::new(device);
        let base = Base::new(&base_vs, &layout, &cfg)?;
        let mut encoder_vs = VarStore::new(device);
        let mut critic_vs = VarStore::new(device);
        let critic = Critic::new(&encoder_vs, &critic_vs, &layout, &cfg)?;
        let feat = critic.encoder.out_dim();
        let mut critic_target_vs = VarStore::new(device);
        let critic_target = q_heads(&critic_target_vs, feat, &layout, &cfg)?;
        let mut edit_vs = VarStore::new(device);
        let chunk = layout.chunk_dim(cfg.replan);
        let edit = TanhGaussian::new(edit_vs.root() / "edit", feat + chunk, chunk, &cfg.edit)?;
        for vs in [
            &mut base_vs,
            &mut encoder_vs,
            &mut critic_vs,
            &mut critic_target_vs,
            &mut edit_vs,
        ] {
            vs.freeze();
        }
        Ok(Self {
            cfg,
            layout,
            device,
            base_vs,
            base,
            encoder_vs,
            critic_vs,
            critic,
            critic_target_vs,
            critic_target,
            edit_vs,
            edit,
            frozen,
            timings: DecisionTimings::default(),
            rng: ChaCha8Rng::seed_from_u64(seed),
            version: 0,
        })
    }

    fn nets(&self) -> ActingNets<'_> {
        ActingNets {
            cfg: &self.cfg,
            layout: &self.layout,
            device: self.device,
            base: &self.base,
            critic: &self.critic,
            critic_target: &self.critic_target,
            edit: &self.edit,
        }
    }

    fn stores(&self) -> [&VarStore; 5] {
        [
            &self.base_vs,
            &self.encoder_vs,
            &self.critic_vs,
            &self.critic_target_vs,
            &self.edit_vs,
        ]
    }

    /// The acting stores under their checkpoint file stems.
    fn named_stores(&self) -> [(&'static str, &VarStore); 5] {
        let [b, e, c, t, x] = self.stores();
        [
            ("base", b),
            ("encoder", e),
            ("critic", c),
            ("critic_target", t),
            ("edit", x),
        ]
    }

    /// Copies `[base, encoder, critic heads, target heads, edit]` weights in
    /// (of the base, only what trains: the frozen weights are shared).
    fn copy_nets(&mut self, from: [&VarStore; 5], version: u64) -> Result<(), AgentError> {
        let none = BTreeSet::new();
        for (i, (t, f)) in self.stores().into_iter().zip(from).enumerate() {
            let skip = if i == 0 { &*self.frozen } else { &none };
            expo_nets::hard_copy_except(t, f, skip)?;
        }
        self.version = version;
        Ok(())
    }

    /// Where the last [`Policy::act`] decision's time went.
    pub fn last_decision_timings(&self) -> &DecisionTimings {
        &self.timings
    }

    /// The candidates a [`Policy::act`] from this RNG state would choose
    /// among, with their scores (it draws from the RNG as `act` does). An
    /// imitation-only policy chooses among none: an error.
    pub fn candidates(&mut self, obs: &Observation) -> Result<Candidates, AgentError> {
        if self.cfg.imitation_only {
            return Err(AgentError::Config(
                "an imitation-only policy acts on the base policy's sample: it has no \
                 candidates to score"
                    .into(),
            ));
        }
        reseed_torch(&mut self.rng);
        let members = target_members(&mut self.rng, &self.cfg, self.device);
        self.nets().candidates(obs, &members)
    }

    /// Where this copy lives.
    pub fn device(&self) -> Device {
        self.device
    }

    /// The base policy's variables, by name (tests compare storages).
    pub fn base_variables(&self) -> HashMap<String, Tensor> {
        self.base_vs.variables()
    }

    /// Copies another published policy's weights (and version) in.
    pub fn copy_from(&mut self, other: &OtfPolicy) -> Result<(), AgentError> {
        self.copy_nets(other.stores(), other.version)
    }

    /// Update rounds the agent had done when these weights were published.
    pub fn version(&self) -> u64 {
        self.version
    }

    /// The agent's RNG stream for acting (tests align two policies with it).
    pub fn rng_mut(&mut self) -> &mut ChaCha8Rng {
        &mut self.rng
    }
}

impl Policy for ExpoFt {
    fn act(&mut self, obs: &Observation) -> Result<Decision, AgentError> {
        ExpoFt::act(self, obs)
    }
    fn act_base(&mut self, obs: &Observation) -> Result<Vec<f32>, AgentError> {
        ExpoFt::act_base(self, obs)
    }
    fn replan(&self) -> usize {
        self.cfg.replan
    }
}

/// The base policy's chunk as a decision (`imitation_only`): nothing scored
/// it, so its Q is NaN (the acting metrics leave it out).
fn base_decision(chunk: Vec<f32>) -> Result<Decision, AgentError> {
    Ok(Decision {
        chunk,
        edited: false,
        q: f32::NAN,
    })
}

impl Policy for OtfPolicy {
    fn act(&mut self, obs: &Observation) -> Result<Decision, AgentError> {
        reseed_torch(&mut self.rng);
        if self.cfg.imitation_only {
            return base_decision(self.nets().act_base(obs)?);
        }
        let members = target_members(&mut self.rng, &self.cfg, self.device);
        let mut timings = DecisionTimings::default();
        let decision = self.nets().act(obs, &members, &mut timings);
        self.timings = timings;
        decision
    }
    fn act_base(&mut self, obs: &Observation) -> Result<Vec<f32>, AgentError> {
        reseed_torch(&mut self.rng);
        self.nets().act_base(obs)
    }
    fn replan(&self) -> usize {
        self.cfg.replan
    }
}

impl Published for OtfPolicy {
    fn version(&self) -> u64 {
        self.version
    }
    fn copy_from(&mut self, other: &Self) -> Result<(), AgentError> {
        OtfPolicy::copy_from(self, other)
    }
    fn trainable_weights(&self) -> BTreeMap<String, Tensor> {
        crate::weights::named_trainable(&self.named_stores(), ("base", &self.frozen))
    }
    fn load_trainable_weights(
        &mut self,
        named: &BTreeMap<String, Tensor>,
        version: u64,
    ) -> Result<(), AgentError> {
        crate::weights::load_trainable(&self.named_stores(), ("base", &self.frozen), named)?;
        self.version = version;
        Ok(())
    }
}

impl Agent for ExpoFt {
    type Published = OtfPolicy;
    fn layout(&self) -> &Layout {
        &self.layout
    }
    fn chunk_spec(&self) -> ChunkSpec {
        self.cfg.chunk_spec()
    }
    fn imitation_step(&mut self, batch: &ChunkBatch) -> Result<f64, AgentError> {
        self.sft_step(batch)
    }
    fn update_round(&mut self, sample: &mut Sampler<'_>) -> Result<Metrics, AgentError> {
        Ok(self
            .update(|rng, n, purpose| sample(rng, n, purpose))?
            .metrics())
    }
    fn updates(&self) -> u64 {
        self.updates
    }
    fn rng(&mut self) -> &mut ChaCha8Rng {
        &mut self.rng
    }
    fn acting_copy(&self, seed: u64) -> Result<OtfPolicy, AgentError> {
        ExpoFt::acting_copy(self, seed)
    }
    fn publish_into(&self, policy: &mut OtfPolicy) -> Result<(), AgentError> {
        ExpoFt::publish_into(self, policy)
    }
    fn var_stores(&self) -> Vec<(&'static str, &VarStore)> {
        ExpoFt::var_stores(self).into()
    }
    fn var_stores_mut(&mut self) -> Vec<(&'static str, &mut VarStore)> {
        ExpoFt::var_stores_mut(self).into()
    }
    fn optimizers(&self) -> Vec<(&'static str, &Adam)> {
        ExpoFt::optimizers(self).into()
    }
    fn optimizers_mut(&mut self) -> Vec<(&'static str, &mut Adam)> {
        ExpoFt::optimizers_mut(self).into()
    }
    fn counters(&self) -> serde_json::Value {
        ExpoFt::counters(self).to_json()
    }
    fn restore_counters(&mut self, counters: serde_json::Value) -> Result<(), AgentError> {
        ExpoFt::restore_counters(self, AgentCounters::from_json(counters)?);
        Ok(())
    }
    fn join_group(
        &mut self,
        group: std::sync::Arc<expo_dist::ProcessGroup>,
        seed: u64,
    ) -> Result<(), AgentError> {
        ExpoFt::join_group(self, group, seed)
    }
    fn frozen_base(&self) -> Option<FrozenBase> {
        let (checkpoint, sha256) = self.base_source.clone()?;
        (!self.frozen.is_empty()).then(|| FrozenBase {
            store: "base",
            names: (*self.frozen).clone(),
            checkpoint,
            sha256,
        })
    }
}

/// The SHA-256 of a file, hex (read in 8 MiB pieces).
fn sha256_of(path: &std::path::Path) -> Result<String, AgentError> {
    use sha2::{Digest, Sha256};
    use std::io::Read;
    let fail = |e: std::io::Error| {
        AgentError::Config(format!("pi0.5 base policy: hash {}: {e}", path.display()))
    };
    let mut f = std::fs::File::open(path).map_err(fail)?;
    let mut hasher = Sha256::new();
    let mut buf = vec![0u8; 8 << 20];
    loop {
        let n = f.read(&mut buf).map_err(fail)?;
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
    }
    Ok(hasher
        .finalize()
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect())
}

/// OTF's core: given candidate scores `[E, B, K]` of every ensemble member
/// and the members to use, the argmax over `K` of the members' minimum, per
/// row (`[B]`), and that minimum (`[B]`).
pub fn otf_select(scores: &Tensor, members: &Tensor) -> (Tensor, Tensor) {
    let s = scores.index_select(0, members).min_dim(0, false).0;
    let best = s.argmax(1, false);
    let value = s.gather(1, &best.unsqueeze(1), false).squeeze_dim(1);
    (best, value)
}

/// Log-density of an edit `beta * tanh(u)` from the log-density of `tanh(u)`:
/// scaling a `dim`-dimensional variable by `beta` divides its density by
/// `beta^dim`.
pub fn scaled_edit_log_prob(tanh_log_prob: &Tensor, dim: i64, edit_scale: f64) -> Tensor {
    tanh_log_prob - dim as f64 * edit_scale.ln()
}

/// The chunk TD target `y = R + gamma^k (1 - done) v(s')`, with the bootstrap
/// factor `discount = gamma^k` per row (no entropy term in the backup).
pub fn td_target(reward: &Tensor, discount: &Tensor, done: &Tensor, next_value: &Tensor) -> Tensor {
    reward + discount * (1.0 - done) * next_value
}
