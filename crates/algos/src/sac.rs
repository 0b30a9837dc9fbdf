//! The paper's two RL baselines, behind the same [`Agent`] surface as
//! EXPO-FT and on the same critic (image + proprio encoder, REDQ ensemble of
//! Q heads on the executed chunk, Polyak target heads, stop-gradient
//! features for every other network), cameras, augmentation and replay:
//!
//! - **HIL-SERL** ([`Algorithm::HilSerl`]): RLPD, a tanh-Gaussian actor over
//!   the executed chunk trained from scratch (no imitation phase). Its
//!   critic batches are RLPD's symmetric ones, half from the demonstrations
//!   and the human segments of online episodes (HIL-SERL's demo buffer,
//!   which its interventions join) and half from the online episodes
//!   ([`BatchPurpose::DemosAndOnline`]).
//! - **DSRL** ([`Algorithm::Dsrl`]), with noise aliasing (DSRL-NA): the base
//!   flow policy, trained by the imitation phase, stays frozen online; a
//!   tanh-Gaussian actor puts out the flow's input noise
//!   `w = noise_scale * tanh(u)` (`[H*A]`), and the robot executes the first
//!   `C` actions of the base's decode of `w`. The action critic `Q^A(s, a)`
//!   learns by TD on the executed chunks (demonstrations and human steps
//!   included); the noise critic `Q^W(s, w)` regresses, member by member,
//!   on `Q^A(s, decode(s, w))` for `w ~ N(0, I)`; the actor maximises `Q^W`.
//!
//! Both follow the paper's appendix: UTD 10 critic minibatches per round,
//! then one actor and one temperature step; initial temperature 0.1; no
//! entropy term in the backup (`backup_entropy = false`); target entropy
//! `-D/2` for `D` actor outputs; the TD target takes the minimum of a random
//! pair of target heads at the actor's next action. The hyperparameters the
//! baselines share with EXPO-FT (chunk, gamma, batch size, lr, Polyak rate,
//! critic, encoder, augmentation, the base flow policy) come from the same
//! [`ExpoFtConfig`]; what differs is in [`SacConfig`].

use std::collections::{BTreeMap, BTreeSet};

use expo_core::Observation;
use expo_nets::{polyak_update, EnsembleMlp, FlowPolicy, TanhGaussian, Temperature};
use expo_nets::{TanhGaussianConfig, TemperatureConfig};
use expo_replay::ChunkSpec;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use crate::adam::Adam;
use crate::agent::{Agent, Metrics, Policy, Published, Sampler};
use crate::expo_ft::{
    finite_chunk, ms_since, q_heads, q_members, q_values, reseed_torch, target_members, td_target,
    AgentCounters, BatchPurpose, ChunkBatch, Critic, Decision, ExpoFtConfig, Layout, ObsTensors,
};
use crate::AgentError;

/// Which method a run trains.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Algorithm {
    /// EXPO-FT ([`crate::expo_ft::ExpoFt`]), the default.
    #[default]
    ExpoFt,
    /// HIL-SERL's RLPD agent ([`SacAgent`]).
    HilSerl,
    /// DSRL with noise aliasing ([`SacAgent`]).
    Dsrl,
}

impl std::fmt::Display for Algorithm {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Algorithm::ExpoFt => "expo-ft",
            Algorithm::HilSerl => "hil-serl",
            Algorithm::Dsrl => "dsrl",
        })
    }
}

/// What the SAC baselines do not share with EXPO-FT's config. Defaults
/// are the paper's (its appendix on baselines).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SacConfig {
    /// Critic minibatches per update round; the actor and the temperature
    /// then step once.
    pub utd: usize,
    /// The starting temperature.
    pub initial_alpha: f64,
    /// SAC's soft backup (`- alpha log pi(a'|s')` in the TD target); the
    /// paper runs both baselines without it.
    pub backup_entropy: bool,
    /// The temperature's entropy target; absent: `-D/2` for the actor's `D`
    /// outputs (SERL's and DSRL's default). For DSRL it is the entropy of
    /// the unscaled `tanh(u)`.
    pub target_entropy: Option<f64>,
    /// DSRL: the bound of the noise the actor puts out, `w = noise_scale *
    /// tanh(u)`, in units of the flow's standard-normal input noise.
    pub noise_scale: f64,
    /// The actor head (on the critic encoder's features, stop-gradient).
    pub actor: TanhGaussianConfig,
}

impl Default for SacConfig {
    fn default() -> Self {
        Self {
            utd: 10,
            initial_alpha: 0.1,
            backup_entropy: false,
            target_entropy: None,
            noise_scale: 1.0,
            actor: TanhGaussianConfig::default(),
        }
    }
}

impl SacConfig {
    pub fn validate(&self) -> Result<(), AgentError> {
        let bad = |m: String| Err(AgentError::Config(m));
        if self.utd == 0 {
            return bad("sac.utd must be at least 1".into());
        }
        if !(self.initial_alpha.is_finite() && self.initial_alpha > 0.0) {
            return bad(format!(
                "sac.initial_alpha must be finite and > 0, got {}",
                self.initial_alpha
            ));
        }
        if !(self.noise_scale.is_finite() && self.noise_scale > 0.0) {
            return bad(format!(
                "sac.noise_scale must be finite and > 0, got {}",
                self.noise_scale
            ));
        }
        if let Some(t) = self.target_entropy {
            if !t.is_finite() {
                return bad(format!("sac.target_entropy must be finite, got {t}"));
            }
        }
        Ok(())
    }

    /// The entropy target for `dim` actor outputs.
    pub fn target_entropy_for(&self, dim: i64) -> f64 {
        self.target_entropy.unwrap_or(-(dim as f64) / 2.0)
    }
}

/// The TD target of the SAC baselines: the minimum over the target members
/// `next_q [J, B]` at the actor's next action, less `alpha * log pi(a'|s')`
/// (`next_log_prob [B]`) when `backup_entropy`, bootstrapped as EXPO-FT's
/// ([`td_target`]).
pub fn sac_target(
    reward: &Tensor,
    discount: &Tensor,
    done: &Tensor,
    next_q: &Tensor,
    next_log_prob: &Tensor,
    alpha: f64,
    backup_entropy: bool,
) -> Tensor {
    let mut v = next_q.min_dim(0, false).0;
    if backup_entropy {
        v -= next_log_prob * alpha;
    }
    td_target(reward, discount, done, &v)
}

/// The critic loss: the mean over members and rows of `(q - y)^2`, for
/// `q [E, B]` and `y [B]`.
pub fn critic_loss(q: &Tensor, y: &Tensor) -> Tensor {
    (q - y.unsqueeze(0)).square().mean(Kind::Float)
}

/// The actor loss: the mean over rows of `alpha * log pi - mean_e Q_e`, for
/// `q [E, B]` and `log_prob [B]` (REDQ's actor averages every member).
pub fn actor_loss(q: &Tensor, log_prob: &Tensor, alpha: &Tensor) -> Tensor {
    (alpha * log_prob - q.mean_dim(0, false, Kind::Float)).mean(Kind::Float)
}

/// DSRL's noise-aliasing loss: the mean over members and rows of
/// `(Q^W_e(s, w) - Q^A_e(s, decode(s, w)))^2`, member by member (`[E, B]`
/// each; the action critic's side is a target, detached by the caller).
pub fn distill_loss(noise_q: &Tensor, action_q: &Tensor) -> Tensor {
    (noise_q - action_q).square().mean(Kind::Float)
}

/// The networks a SAC baseline acts with (the agent's and every published
/// copy's): the critic (for the reported Q), the actor and, for DSRL, the
/// frozen base flow policy its noise steers.
struct SacNets {
    encoder_vs: VarStore,
    critic_vs: VarStore,
    critic: Critic,
    actor_vs: VarStore,
    actor: TanhGaussian,
    base: Option<(VarStore, FlowPolicy)>,
}

impl SacNets {
    fn new(
        method: Algorithm,
        cfg: &ExpoFtConfig,
        sac: &SacConfig,
        layout: &Layout,
        device: Device,
    ) -> Result<Self, AgentError> {
        let encoder_vs = VarStore::new(device);
        let critic_vs = VarStore::new(device);
        let critic = Critic::new(&encoder_vs, &critic_vs, layout, cfg)?;
        let base = match method {
            Algorithm::Dsrl => {
                let vs = VarStore::new(device);
                let policy = FlowPolicy::new(
                    vs.root() / "policy",
                    &layout.cameras,
                    layout.proprio_dim,
                    layout.action_dim,
                    &cfg.base,
                )?;
                Some((vs, policy))
            }
            _ => None,
        };
        let actor_vs = VarStore::new(device);
        let out = actor_dim(method, cfg, layout);
        let actor = TanhGaussian::new(
            actor_vs.root() / "actor",
            critic.encoder.out_dim(),
            out,
            &sac.actor,
        )?;
        Ok(Self {
            encoder_vs,
            critic_vs,
            critic,
            actor_vs,
            actor,
            base,
        })
    }

    /// Encoder, critic heads, actor, then the base (DSRL).
    /// The acting stores under their checkpoint file stems.
    fn named_stores(&self) -> Vec<(&'static str, &VarStore)> {
        let mut v = vec![
            ("encoder", &self.encoder_vs),
            ("critic", &self.critic_vs),
            ("actor", &self.actor_vs),
        ];
        v.extend(self.base.as_ref().map(|(vs, _)| ("base", vs)));
        v
    }

    fn stores(&self) -> Vec<&VarStore> {
        let mut v = vec![&self.encoder_vs, &self.critic_vs, &self.actor_vs];
        v.extend(self.base.as_ref().map(|(vs, _)| vs));
        v
    }

    fn freeze(&mut self) {
        self.encoder_vs.freeze();
        self.critic_vs.freeze();
        self.actor_vs.freeze();
        if let Some((vs, _)) = &mut self.base {
            vs.freeze();
        }
    }

    /// The chunks `[R, C*A]` the actor's outputs `out [R, D]` execute, on
    /// observations `obs` (DSRL decodes them through the base; `R` rows of
    /// `obs`).
    fn chunks(
        &self,
        cfg: &ExpoFtConfig,
        layout: &Layout,
        obs: &ObsTensors,
        out: &Tensor,
    ) -> Result<Tensor, AgentError> {
        match &self.base {
            None => Ok(out.shallow_clone()),
            Some((_, base)) => {
                let features = base.encode(&obs.images, &obs.proprio)?;
                let chunk = base.sample(&features, out, cfg.flow_steps)?;
                Ok(chunk.narrow(1, 0, layout.chunk_dim(cfg.replan)))
            }
        }
    }

    /// The actor's outputs on `features [R, F]`, scaled (DSRL's noise
    /// bound), and their log-probabilities (of the unscaled `tanh(u)`).
    fn actor_out(
        &self,
        features: &Tensor,
        scale: f64,
        deterministic: bool,
    ) -> Result<(Tensor, Tensor), AgentError> {
        let s = self.actor.sample(features, deterministic)?;
        Ok((s.action * scale, s.log_prob))
    }

    /// One decision: the actor's chunk (sampled, or its mode with
    /// `deterministic`) and the online members' mean Q of it.
    fn act(
        &self,
        cfg: &ExpoFtConfig,
        sac: &SacConfig,
        layout: &Layout,
        device: Device,
        obs: &Observation,
        deterministic: bool,
    ) -> Result<Decision, AgentError> {
        let t = ObsTensors::from_observations(&[obs], &layout.cameras, device)?;
        tch::no_grad(|| {
            let features = self.critic.features(&t)?;
            let (out, _) = self.actor_out(&features, scale_of(self, sac), deterministic)?;
            let chunk = self.chunks(cfg, layout, &t, &out)?;
            let q = q_values(&self.critic.q, &features, &chunk)?.mean(Kind::Float);
            Ok(Decision {
                chunk: finite_chunk(Vec::<f32>::try_from(&chunk.view([-1]))?)?,
                edited: false,
                q: q.double_value(&[]) as f32,
            })
        })
    }

    /// The imitation-only policy: DSRL's base with standard-normal noise
    /// (the SFT policy); HIL-SERL, which has no base, the actor's mode.
    fn act_base(
        &self,
        cfg: &ExpoFtConfig,
        sac: &SacConfig,
        layout: &Layout,
        device: Device,
        obs: &Observation,
    ) -> Result<Vec<f32>, AgentError> {
        match &self.base {
            None => Ok(self.act(cfg, sac, layout, device, obs, true)?.chunk),
            Some((_, base)) => {
                let t = ObsTensors::from_observations(&[obs], &layout.cameras, device)?;
                tch::no_grad(|| {
                    let features = base.encode(&t.images, &t.proprio)?;
                    let noise = Tensor::randn([1, base.chunk_dim()], (Kind::Float, device));
                    let chunk = base.sample(&features, &noise, cfg.flow_steps)?.narrow(
                        1,
                        0,
                        layout.chunk_dim(cfg.replan),
                    );
                    finite_chunk(Vec::<f32>::try_from(&chunk.view([-1]))?)
                })
            }
        }
    }
}

/// The actor's output width: the executed chunk (HIL-SERL) or the base's
/// whole input noise `H*A` (DSRL).
fn actor_dim(method: Algorithm, cfg: &ExpoFtConfig, layout: &Layout) -> i64 {
    match method {
        Algorithm::Dsrl => cfg.base.horizon * layout.action_dim,
        _ => layout.chunk_dim(cfg.replan),
    }
}

/// The actor's output scale: DSRL's noise bound, 1 for HIL-SERL.
fn scale_of(nets: &SacNets, sac: &SacConfig) -> f64 {
    if nets.base.is_some() {
        sac.noise_scale
    } else {
        1.0
    }
}

/// HIL-SERL's or DSRL's learner (see the module docs).
pub struct SacAgent {
    method: Algorithm,
    cfg: ExpoFtConfig,
    sac: SacConfig,
    layout: Layout,
    device: Device,
    nets: SacNets,
    critic_target_vs: VarStore,
    critic_target: EnsembleMlp,
    /// DSRL's noise critic `Q^W` (heads on the encoder's features and `w`).
    noise_critic: Option<(VarStore, EnsembleMlp)>,
    alpha_vs: VarStore,
    temperature: Temperature,
    encoder_opt: Adam,
    critic_opt: Adam,
    actor_opt: Adam,
    alpha_opt: Adam,
    noise_opt: Option<Adam>,
    base_opt: Option<Adam>,
    rng: ChaCha8Rng,
    updates: u64,
}

impl SacAgent {
    /// Builds HIL-SERL's or DSRL's agent; `cfg` gives what the methods
    /// share with EXPO-FT (see the module docs).
    pub fn new(
        method: Algorithm,
        cfg: ExpoFtConfig,
        sac: SacConfig,
        layout: Layout,
        seed: u64,
        device: Device,
    ) -> Result<Self, AgentError> {
        if method == Algorithm::ExpoFt {
            return Err(AgentError::Config(
                "SacAgent runs hil-serl or dsrl; EXPO-FT is ExpoFt".into(),
            ));
        }
        if method == Algorithm::Dsrl && cfg.pi05.is_some() {
            return Err(AgentError::Config(
                "DSRL over pi0.5 is not built: it steers the small flow policy's input noise, \
                 which pi0.5's port does not take from outside; drop [agent.pi05]"
                    .into(),
            ));
        }
        cfg.validate()?;
        sac.validate()?;
        tch::manual_seed(seed as i64);
        let nets = SacNets::new(method, &cfg, &sac, &layout, device)?;
        let feat = nets.critic.encoder.out_dim();
        let mut critic_target_vs = VarStore::new(device);
        let critic_target = q_heads(&critic_target_vs, feat, &layout, &cfg)?;
        critic_target_vs.copy(&nets.critic_vs)?;
        critic_target_vs.freeze();
        let noise_critic = match method {
            Algorithm::Dsrl => {
                let vs = VarStore::new(device);
                let q = EnsembleMlp::new(
                    vs.root() / "q",
                    feat + actor_dim(method, &cfg, &layout),
                    1,
                    &cfg.critic,
                )?;
                Some((vs, q))
            }
            _ => None,
        };
        let alpha_vs = VarStore::new(device);
        let temperature = Temperature::new(
            alpha_vs.root() / "temperature",
            &TemperatureConfig {
                initial_alpha: sac.initial_alpha,
            },
        )?;
        let lr = cfg.lr;
        Ok(Self {
            encoder_opt: Adam::new(&nets.encoder_vs, lr),
            critic_opt: Adam::new(&nets.critic_vs, lr),
            actor_opt: Adam::new(&nets.actor_vs, lr),
            alpha_opt: Adam::new(&alpha_vs, lr),
            noise_opt: noise_critic.as_ref().map(|(vs, _)| Adam::new(vs, lr)),
            base_opt: nets.base.as_ref().map(|(vs, _)| Adam::new(vs, lr)),
            method,
            cfg,
            sac,
            layout,
            device,
            nets,
            critic_target_vs,
            critic_target,
            noise_critic,
            alpha_vs,
            temperature,
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x5ac0),
            updates: 0,
        })
    }

    pub fn method(&self) -> Algorithm {
        self.method
    }

    fn scale(&self) -> f64 {
        scale_of(&self.nets, &self.sac)
    }

    /// What the critic batches are drawn for: RLPD's symmetric batch for
    /// HIL-SERL, uniform over the replay for DSRL.
    pub fn critic_purpose(&self) -> BatchPurpose {
        match self.method {
            Algorithm::HilSerl => BatchPurpose::DemosAndOnline,
            _ => BatchPurpose::Critic,
        }
    }

    /// The TD target of `batch` at its (augmented) next observations,
    /// the minimum over target `members` at the actor's next action.
    fn td_target_of(
        &self,
        batch: &ChunkBatch,
        next: &ObsTensors,
        members: &Tensor,
    ) -> Result<Tensor, AgentError> {
        tch::no_grad(|| {
            let features = self.nets.critic.features(next)?;
            let (out, log_prob) = self.nets.actor_out(&features, self.scale(), false)?;
            let chunk = self.nets.chunks(&self.cfg, &self.layout, next, &out)?;
            let next_q = q_members(&self.critic_target, &features, &chunk, members)?;
            Ok(sac_target(
                &batch.reward,
                &batch.discount,
                &batch.done,
                &next_q,
                &log_prob,
                self.temperature.value(),
                self.sac.backup_entropy,
            ))
        })
    }

    /// One critic step (and DSRL's distillation step) on `batch`; returns
    /// (critic loss, q mean, target mean, distillation loss) and the
    /// augmented observations.
    fn critic_step(&mut self, batch: &ChunkBatch) -> Result<([f64; 4], ObsTensors), AgentError> {
        let obs = batch.obs.augmented(&self.cfg.augment);
        let next = batch.next_obs.augmented(&self.cfg.augment);
        let members = target_members(&mut self.rng, &self.cfg, self.device);
        let y = self.td_target_of(batch, &next, &members)?;
        let features = self.nets.critic.features(&obs)?;
        let q = q_values(&self.nets.critic.q, &features, &batch.actions)?;
        let loss = critic_loss(&q, &y);
        self.encoder_opt.zero_grad();
        self.critic_opt.zero_grad();
        loss.backward();
        self.encoder_opt.step()?;
        self.critic_opt.step()?;
        polyak_update(
            &self.critic_target_vs,
            &self.nets.critic_vs,
            self.cfg.tau_critic,
        )?;
        let distill = match (&self.noise_critic, &mut self.noise_opt) {
            (Some((_, noise_q)), Some(opt)) => {
                let features = features.detach();
                let d = actor_dim(self.method, &self.cfg, &self.layout);
                let rows = features.size()[0];
                let w = Tensor::randn([rows, d], (Kind::Float, self.device));
                let action_q = tch::no_grad(|| {
                    let chunk = self.nets.chunks(&self.cfg, &self.layout, &obs, &w)?;
                    q_values(&self.nets.critic.q, &features, &chunk)
                })?;
                let noise_qs = q_values(noise_q, &features, &w)?;
                let l = distill_loss(&noise_qs, &action_q);
                opt.backward_step(&l)?;
                l.double_value(&[])
            }
            _ => f64::NAN,
        };
        let figures = [
            loss.double_value(&[]),
            q.mean(Kind::Float).double_value(&[]),
            y.mean(Kind::Float).double_value(&[]),
            distill,
        ];
        Ok((figures, obs))
    }

    /// The actor step on `obs` (augmented), maximising the action critic
    /// (HIL-SERL) or the noise critic (DSRL) with the entropy bonus, then
    /// the temperature step. Returns (actor loss, alpha, entropy).
    fn actor_and_alpha_step(&mut self, obs: &ObsTensors) -> Result<[f64; 3], AgentError> {
        let features = tch::no_grad(|| self.nets.critic.features(obs))?;
        let (out, log_prob) = self.nets.actor_out(&features, self.scale(), false)?;
        let q = match &self.noise_critic {
            Some((_, noise_q)) => q_values(noise_q, &features, &out)?,
            None => q_values(&self.nets.critic.q, &features, &out)?,
        };
        let alpha = self.temperature.alpha();
        let loss = actor_loss(&q, &log_prob, &alpha);
        self.actor_opt.backward_step(&loss)?;
        let entropy = (-log_prob).detach();
        let target = self
            .sac
            .target_entropy_for(actor_dim(self.method, &self.cfg, &self.layout));
        let alpha_loss = self.temperature.loss(&entropy, target)?;
        self.alpha_opt.backward_step(&alpha_loss)?;
        Ok([
            loss.double_value(&[]),
            self.temperature.value(),
            entropy.mean(Kind::Float).double_value(&[]),
        ])
    }

    /// One update round: `sac.utd` critic minibatches, then an actor and a
    /// temperature step on the last one.
    pub fn update(&mut self, sample: &mut Sampler<'_>) -> Result<Metrics, AgentError> {
        reseed_torch(&mut self.rng);
        let t0 = std::time::Instant::now();
        let purpose = self.critic_purpose();
        let mut sums = [0.0; 4];
        let mut last = None;
        for _ in 0..self.sac.utd {
            let batch = sample(&mut self.rng, self.cfg.batch_size, purpose)?.to_device(self.device);
            let (figures, obs) = self.critic_step(&batch)?;
            for (s, f) in sums.iter_mut().zip(figures) {
                *s += f;
            }
            last = Some(obs);
        }
        let k = self.sac.utd as f64;
        let mut m = Metrics::new();
        for (name, s) in ["critic_loss", "q_mean", "target_mean", "distill_loss"]
            .into_iter()
            .zip(sums)
        {
            if self.method == Algorithm::Dsrl || name != "distill_loss" {
                m.insert(name.into(), s / k);
            }
        }
        if let Some(obs) = last {
            let [actor, alpha, entropy] = self.actor_and_alpha_step(&obs)?;
            m.insert("actor_loss".into(), actor);
            m.insert("alpha".into(), alpha);
            m.insert("actor_entropy".into(), entropy);
        }
        m.insert("round_ms".into(), ms_since(t0));
        self.updates += 1;
        Ok(m)
    }

    /// DSRL's imitation step: one flow-matching step of the base policy
    /// (the SFT phase; the base is frozen online). HIL-SERL has none.
    pub fn imitation(&mut self, batch: &ChunkBatch) -> Result<f64, AgentError> {
        let (Some((_, base)), Some(opt)) = (&self.nets.base, &mut self.base_opt) else {
            return Err(AgentError::Config(
                "HIL-SERL trains from scratch (RLPD) and takes no imitation steps: set \
                 sft.steps = 0 (its demonstrations go to the replay only)"
                    .into(),
            ));
        };
        reseed_torch(&mut self.rng);
        let batch = batch.to_device(self.device);
        let obs = batch.obs.augmented(&self.cfg.augment);
        opt.zero_grad();
        let features = base.encode(&obs.images, &obs.proprio)?;
        let loss = base.loss_sampled(&features, &batch.base_actions)?;
        loss.backward();
        opt.step()?;
        Ok(loss.double_value(&[]))
    }

    /// Every network, by file stem (checkpoints).
    fn stores(&self) -> Vec<(&'static str, &VarStore)> {
        let mut v = vec![
            ("encoder", &self.nets.encoder_vs),
            ("critic", &self.nets.critic_vs),
            ("critic_target", &self.critic_target_vs),
            ("actor", &self.nets.actor_vs),
            ("temperature", &self.alpha_vs),
        ];
        v.extend(
            self.noise_critic
                .as_ref()
                .map(|(vs, _)| ("noise_critic", vs)),
        );
        v.extend(self.nets.base.as_ref().map(|(vs, _)| ("base", vs)));
        v
    }
}

/// Acting is the same for the agent and its published copies: both hold
/// `cfg`, `sac`, `layout`, `device`, `nets` and an `rng` of their own.
macro_rules! sac_policy {
    ($t:ty) => {
        impl Policy for $t {
            fn act(&mut self, obs: &Observation) -> Result<Decision, AgentError> {
                reseed_torch(&mut self.rng);
                let (cfg, sac, layout) = (&self.cfg, &self.sac, &self.layout);
                self.nets.act(cfg, sac, layout, self.device, obs, false)
            }
            fn act_eval(&mut self, obs: &Observation) -> Result<Decision, AgentError> {
                let (cfg, sac, layout) = (&self.cfg, &self.sac, &self.layout);
                self.nets.act(cfg, sac, layout, self.device, obs, true)
            }
            fn act_base(&mut self, obs: &Observation) -> Result<Vec<f32>, AgentError> {
                reseed_torch(&mut self.rng);
                let (cfg, sac, layout) = (&self.cfg, &self.sac, &self.layout);
                self.nets.act_base(cfg, sac, layout, self.device, obs)
            }
            fn replan(&self) -> usize {
                self.cfg.replan
            }
        }
    };
}

sac_policy!(SacAgent);
sac_policy!(SacPolicy);

/// A published copy of a SAC baseline's acting networks, with its own RNG.
pub struct SacPolicy {
    cfg: ExpoFtConfig,
    sac: SacConfig,
    layout: Layout,
    device: Device,
    nets: SacNets,
    rng: ChaCha8Rng,
    version: u64,
}

impl SacPolicy {
    fn copy_nets(&mut self, from: Vec<&VarStore>, version: u64) -> Result<(), AgentError> {
        for (to, from) in self.nets.stores().into_iter().zip(from) {
            expo_nets::hard_copy(to, from)?;
        }
        self.version = version;
        Ok(())
    }
}

impl Published for SacPolicy {
    fn version(&self) -> u64 {
        self.version
    }
    fn copy_from(&mut self, other: &Self) -> Result<(), AgentError> {
        self.copy_nets(other.nets.stores(), other.version)
    }
    fn trainable_weights(&self) -> BTreeMap<String, Tensor> {
        crate::weights::named_trainable(&self.nets.named_stores(), ("", &BTreeSet::new()))
    }
    fn load_trainable_weights(
        &mut self,
        named: &BTreeMap<String, Tensor>,
        version: u64,
    ) -> Result<(), AgentError> {
        let none = BTreeSet::new();
        crate::weights::load_trainable(&self.nets.named_stores(), ("", &none), named)?;
        self.version = version;
        Ok(())
    }
}

impl Agent for SacAgent {
    type Published = SacPolicy;
    fn layout(&self) -> &Layout {
        &self.layout
    }
    fn chunk_spec(&self) -> ChunkSpec {
        self.cfg.chunk_spec()
    }
    fn imitation_step(&mut self, batch: &ChunkBatch) -> Result<f64, AgentError> {
        self.imitation(batch)
    }
    fn update_round(&mut self, sample: &mut Sampler<'_>) -> Result<Metrics, AgentError> {
        self.update(sample)
    }
    fn updates(&self) -> u64 {
        self.updates
    }
    fn rng(&mut self) -> &mut ChaCha8Rng {
        &mut self.rng
    }
    fn acting_copy(&self, seed: u64) -> Result<SacPolicy, AgentError> {
        let mut nets = SacNets::new(self.method, &self.cfg, &self.sac, &self.layout, self.device)?;
        nets.freeze();
        let mut p = SacPolicy {
            cfg: self.cfg.clone(),
            sac: self.sac.clone(),
            layout: self.layout.clone(),
            device: self.device,
            nets,
            rng: ChaCha8Rng::seed_from_u64(seed),
            version: 0,
        };
        self.publish_into(&mut p)?;
        Ok(p)
    }
    fn publish_into(&self, policy: &mut SacPolicy) -> Result<(), AgentError> {
        policy.copy_nets(self.nets.stores(), self.updates)
    }
    fn var_stores(&self) -> Vec<(&'static str, &VarStore)> {
        self.stores()
    }
    fn var_stores_mut(&mut self) -> Vec<(&'static str, &mut VarStore)> {
        let mut v = vec![
            ("encoder", &mut self.nets.encoder_vs),
            ("critic", &mut self.nets.critic_vs),
            ("critic_target", &mut self.critic_target_vs),
            ("actor", &mut self.nets.actor_vs),
            ("temperature", &mut self.alpha_vs),
        ];
        v.extend(
            self.noise_critic
                .as_mut()
                .map(|(vs, _)| ("noise_critic", vs)),
        );
        v.extend(self.nets.base.as_mut().map(|(vs, _)| ("base", vs)));
        v
    }
    fn optimizers(&self) -> Vec<(&'static str, &Adam)> {
        let mut v = vec![
            ("encoder", &self.encoder_opt),
            ("critic", &self.critic_opt),
            ("actor", &self.actor_opt),
            ("temperature", &self.alpha_opt),
        ];
        v.extend(self.noise_opt.as_ref().map(|o| ("noise_critic", o)));
        v.extend(self.base_opt.as_ref().map(|o| ("base", o)));
        v
    }
    fn optimizers_mut(&mut self) -> Vec<(&'static str, &mut Adam)> {
        let mut v = vec![
            ("encoder", &mut self.encoder_opt),
            ("critic", &mut self.critic_opt),
            ("actor", &mut self.actor_opt),
            ("temperature", &mut self.alpha_opt),
        ];
        v.extend(self.noise_opt.as_mut().map(|o| ("noise_critic", o)));
        v.extend(self.base_opt.as_mut().map(|o| ("base", o)));
        v
    }
    fn counters(&self) -> serde_json::Value {
        AgentCounters {
            updates: self.updates,
            rng: self.rng.clone(),
        }
        .to_json()
    }
    fn restore_counters(&mut self, counters: serde_json::Value) -> Result<(), AgentError> {
        let c = AgentCounters::from_json(counters)?;
        self.updates = c.updates;
        self.rng = c.rng;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    /// One 8x8 camera, 2-d proprio, 2-d actions; H = 4, C = 2.
    fn tiny(method: Algorithm) -> SacAgent {
        let mut cfg = ExpoFtConfig {
            horizon: 4,
            replan: 2,
            batch_size: 3,
            flow_steps: 2,
            ..ExpoFtConfig::default()
        };
        cfg.critic.members = 3;
        cfg.critic.hidden = vec![8];
        cfg.critic_encoder.image.filters = 4;
        cfg.critic_encoder.image.out_dim = 4;
        cfg.critic_encoder.proprio_dim_out = 4;
        cfg.base.horizon = 4;
        cfg.base.hidden = vec![8];
        cfg.base.encoder = cfg.critic_encoder.clone();
        let sac = SacConfig {
            utd: 2,
            noise_scale: 1.5,
            actor: TanhGaussianConfig {
                hidden: vec![8],
                ..TanhGaussianConfig::default()
            },
            ..SacConfig::default()
        };
        let layout = Layout {
            cameras: vec!["side".into()],
            proprio_dim: 2,
            action_dim: 2,
        };
        SacAgent::new(method, cfg, sac, layout, 7, Device::Cpu).unwrap()
    }

    fn observation(v: f32) -> Observation {
        let data = (0..8 * 8 * 3).map(|i| ((i * 7) % 251) as u8).collect();
        let mut cameras = BTreeMap::new();
        cameras.insert(
            "side".to_string(),
            expo_core::Image::new(8, 8, data).unwrap(),
        );
        Observation {
            cameras,
            proprio: vec![v, -v],
        }
    }

    /// `n` random transitions for the tiny layout.
    fn batch(n: i64) -> ChunkBatch {
        let f = (Kind::Float, Device::Cpu);
        let obs = || ObsTensors {
            images: vec![Tensor::rand([n, 3, 8, 8], f)],
            proprio: Tensor::rand([n, 2], f),
        };
        ChunkBatch {
            obs: obs(),
            next_obs: obs(),
            actions: Tensor::rand([n, 4], f) * 2.0 - 1.0,
            reward: Tensor::ones([n], f),
            discount: Tensor::full([n], 0.98, f),
            done: Tensor::zeros([n], f),
            base_actions: Tensor::rand([n, 8], f) * 2.0 - 1.0,
        }
    }

    /// Copies of every store's tensors, by `<store>/<name>`.
    fn snapshot(agent: &SacAgent) -> BTreeMap<String, Tensor> {
        let mut out = BTreeMap::new();
        for (stem, vs) in agent.var_stores() {
            for (k, t) in vs.variables() {
                out.insert(format!("{stem}/{k}"), t.detach().copy());
            }
        }
        out
    }

    /// The stores whose tensors changed between two snapshots.
    fn moved(a: &BTreeMap<String, Tensor>, b: &BTreeMap<String, Tensor>) -> Vec<String> {
        let mut stems: Vec<String> = a
            .iter()
            .filter(|(k, t)| !t.equal(&b[*k]))
            .map(|(k, _)| k.split('/').next().unwrap_or_default().to_string())
            .collect();
        stems.dedup();
        stems
    }

    #[test]
    fn dsrl_executes_the_frozen_bases_decode_of_the_actors_bounded_noise() {
        let _rng = crate::torch_rng_lock();
        let mut agent = tiny(Algorithm::Dsrl);
        let obs = observation(0.4);
        let decision = agent.act_eval(&obs).unwrap();
        // By hand: the actor's mode, scaled by the noise bound, decoded by
        // the base and cut to the executed C = 2 actions of A = 2.
        let t = ObsTensors::from_observations(&[&obs], &agent.layout.cameras, Device::Cpu).unwrap();
        let chunk = tch::no_grad(|| {
            let f = agent.nets.critic.features(&t).unwrap();
            let mode = agent.nets.actor.sample(&f, true).unwrap().action;
            assert_eq!(
                mode.size(),
                [1, 8],
                "the noise is the base's whole H*A input"
            );
            let w = mode * 1.5;
            let (_, base) = agent.nets.base.as_ref().unwrap();
            let bf = base.encode(&t.images, &t.proprio).unwrap();
            base.sample(&bf, &w, 2).unwrap().narrow(1, 0, 4)
        });
        let want = Vec::<f32>::try_from(&chunk.view([-1])).unwrap();
        assert_eq!(decision.chunk.len(), 4);
        for (a, b) in decision.chunk.iter().zip(&want) {
            assert!((a - b).abs() < 1e-6, "{:?} vs {want:?}", decision.chunk);
        }
    }

    #[test]
    fn hil_serl_acts_with_its_own_actor_and_refuses_imitation_steps() {
        let _rng = crate::torch_rng_lock();
        let mut agent = tiny(Algorithm::HilSerl);
        assert!(agent.nets.base.is_none(), "no base policy: from scratch");
        assert_eq!(agent.nets.actor.action_dim(), 4, "the executed chunk C*A");
        let obs = observation(0.2);
        let a = agent.act_eval(&obs).unwrap().chunk;
        let b = agent.act_eval(&obs).unwrap().chunk;
        assert_eq!(a, b, "the evaluation policy is the actor's mode");
        assert!(a.iter().all(|x| x.abs() < 1.0));
        let sampled = agent.act(&obs).unwrap().chunk;
        assert_ne!(sampled, a, "training decisions sample the actor");
        let err = agent.imitation(&batch(3)).unwrap_err().to_string();
        assert!(
            err.contains("from scratch") && err.contains("sft.steps = 0"),
            "{err}"
        );
    }

    #[test]
    fn a_hil_serl_round_draws_rlpd_batches_and_trains_critic_actor_and_temperature() {
        let _rng = crate::torch_rng_lock();
        let mut agent = tiny(Algorithm::HilSerl);
        let before = snapshot(&agent);
        let mut asked = Vec::new();
        let m = agent
            .update(&mut |_, n, purpose| {
                asked.push((n, purpose));
                Ok(batch(n as i64))
            })
            .unwrap();
        assert_eq!(asked, vec![(3, BatchPurpose::DemosAndOnline); 2], "utd = 2");
        let after = snapshot(&agent);
        assert_eq!(
            moved(&before, &after),
            ["actor", "critic", "critic_target", "encoder", "temperature"]
        );
        assert!(!m.contains_key("distill_loss"));
        assert!(m["critic_loss"].is_finite() && m["actor_loss"].is_finite());
        assert_eq!(agent.updates(), 1);
    }

    #[test]
    fn a_dsrl_round_keeps_the_base_frozen_and_distils_the_noise_critic() {
        let _rng = crate::torch_rng_lock();
        let mut agent = tiny(Algorithm::Dsrl);
        // The imitation phase trains the base alone.
        let before = snapshot(&agent);
        agent.imitation(&batch(3)).unwrap();
        assert_eq!(moved(&before, &snapshot(&agent)), ["base"]);
        let before = snapshot(&agent);
        let mut asked = Vec::new();
        let m = agent
            .update(&mut |_, n, purpose| {
                asked.push(purpose);
                Ok(batch(n as i64))
            })
            .unwrap();
        assert_eq!(asked, vec![BatchPurpose::Critic; 2]);
        let after = snapshot(&agent);
        assert_eq!(
            moved(&before, &after),
            [
                "actor",
                "critic",
                "critic_target",
                "encoder",
                "noise_critic",
                "temperature"
            ],
            "online, the base does not move"
        );
        assert!(m["distill_loss"].is_finite() && m["distill_loss"] > 0.0);
    }

    #[test]
    fn hil_serls_actor_climbs_its_critic_on_a_bandit() {
        let _rng = crate::torch_rng_lock();
        // One-step episodes (done): reward 1 - mean((a - 0.5)^2) for
        // uniform random chunks. The critic learns it; the actor's mode
        // must end near 0.5 in every value (a sign slip in the actor or
        // critic loss sends it to the wrong end).
        let mut agent = tiny(Algorithm::HilSerl);
        agent.cfg.lr = 3e-3;
        for (_, opt) in agent.optimizers_mut() {
            opt.lr = 3e-3;
        }
        let f = (Kind::Float, Device::Cpu);
        let draw = |n: i64| {
            let mut b = batch(n);
            b.actions = Tensor::rand([n, 4], f) * 2.0 - 1.0;
            b.reward = 1.0 - (&b.actions - 0.5).square().mean_dim(1, false, Kind::Float);
            b.done = Tensor::ones([n], f);
            b
        };
        for _ in 0..250 {
            agent.update(&mut |_, _, _| Ok(draw(32))).unwrap();
        }
        let mode = agent.act_eval(&observation(0.3)).unwrap().chunk;
        assert!(
            mode.iter().all(|a| (a - 0.5).abs() < 0.2),
            "the actor's mode {mode:?}, the best chunk is 0.5 everywhere"
        );
    }

    #[test]
    fn a_published_copy_acts_as_the_agent_and_follows_its_rounds() {
        let _rng = crate::torch_rng_lock();
        for method in [Algorithm::HilSerl, Algorithm::Dsrl] {
            let mut agent = tiny(method);
            let mut copy = agent.acting_copy(3).unwrap();
            let obs = observation(0.1);
            assert_eq!(
                copy.act_eval(&obs).unwrap().chunk,
                agent.act_eval(&obs).unwrap().chunk
            );
            agent.update(&mut |_, n, _| Ok(batch(n as i64))).unwrap();
            assert_ne!(
                copy.act_eval(&obs).unwrap().chunk,
                agent.act_eval(&obs).unwrap().chunk,
                "{method}: the round moved the actor"
            );
            agent.publish_into(&mut copy).unwrap();
            assert_eq!(copy.version(), 1);
            assert_eq!(
                copy.act_eval(&obs).unwrap().chunk,
                agent.act_eval(&obs).unwrap().chunk,
                "{method}"
            );
        }
    }

    #[test]
    fn dsrl_over_pi05_and_bad_settings_are_refused_by_name() {
        let _rng = crate::torch_rng_lock();
        let agent = tiny(Algorithm::Dsrl);
        let (cfg, layout) = (agent.cfg.clone(), agent.layout.clone());
        let bad = SacConfig {
            noise_scale: 0.0,
            ..SacConfig::default()
        };
        let err = SacAgent::new(
            Algorithm::Dsrl,
            cfg.clone(),
            bad,
            layout.clone(),
            0,
            Device::Cpu,
        )
        .err()
        .unwrap()
        .to_string();
        assert!(err.contains("noise_scale"), "{err}");
        let pi05 = ExpoFtConfig {
            pi05: Some(
                serde_json::from_value(serde_json::json!({"tokenizer": "t", "prompt": "p"}))
                    .unwrap(),
            ),
            ..cfg.clone()
        };
        let err = SacAgent::new(
            Algorithm::Dsrl,
            pi05,
            SacConfig::default(),
            layout.clone(),
            0,
            Device::Cpu,
        )
        .err()
        .unwrap()
        .to_string();
        assert!(err.contains("DSRL over pi0.5 is not built"), "{err}");
        let err = SacAgent::new(
            Algorithm::ExpoFt,
            cfg,
            SacConfig::default(),
            layout,
            0,
            Device::Cpu,
        )
        .err()
        .unwrap()
        .to_string();
        assert!(err.contains("hil-serl or dsrl"), "{err}");
    }
}
