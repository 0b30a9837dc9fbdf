//! Any method plugs into the learner through the `Agent` trait: a tiny
//! agent of this test's own trains, checkpoints and resumes, and its
//! figures reach `metrics.jsonl` under its own names.

use std::collections::BTreeMap;
use std::path::Path;

use expo_algos::adam::Adam;
use expo_algos::expo_ft::{ChunkBatch, Decision, Layout};
use expo_algos::{Agent, AgentError, Metrics, Policy, Published, Sampler};
use expo_core::Observation;
use expo_learner::metrics::read_lines;
use expo_learner::{Limits, Schedule, TrainConfig, Trainer};
use expo_replay::ChunkSpec;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tch::nn::VarStore;
use tch::Device;

/// Acts with one learned constant action; an update round moves it toward
/// the mean action of a minibatch.
struct Mean {
    layout: Layout,
    spec: ChunkSpec,
    replan: usize,
    vs: VarStore,
    opt: Adam,
    rounds: u64,
    rng: ChaCha8Rng,
}

#[derive(Clone)]
struct MeanCopy {
    action: Vec<f32>,
    replan: usize,
    version: u64,
}

impl Mean {
    fn new(cfg: &TrainConfig, layout: Layout) -> Self {
        let vs = VarStore::new(Device::Cpu);
        let _ = vs.root().zeros("action", &[layout.action_dim]);
        let opt = Adam::new(&vs, 0.05);
        Self {
            layout,
            spec: cfg.agent.chunk_spec(),
            replan: cfg.agent.replan,
            vs,
            opt,
            rounds: 0,
            rng: ChaCha8Rng::seed_from_u64(cfg.seed),
        }
    }

    fn action(&self) -> Vec<f32> {
        let t = self.vs.variables()["action"].shallow_clone();
        Vec::<f32>::try_from(&t.clamp(-1.0, 1.0)).unwrap_or_default()
    }
}

fn chunk_of(action: &[f32], replan: usize) -> Decision {
    Decision {
        chunk: action.repeat(replan),
        edited: false,
        q: 0.0,
    }
}

impl Policy for Mean {
    fn act(&mut self, _: &Observation) -> Result<Decision, AgentError> {
        Ok(chunk_of(&self.action(), self.replan))
    }
    fn act_base(&mut self, _: &Observation) -> Result<Vec<f32>, AgentError> {
        Ok(self.action().repeat(self.replan))
    }
    fn replan(&self) -> usize {
        self.replan
    }
}

impl Policy for MeanCopy {
    fn act(&mut self, _: &Observation) -> Result<Decision, AgentError> {
        Ok(chunk_of(&self.action, self.replan))
    }
    fn act_base(&mut self, _: &Observation) -> Result<Vec<f32>, AgentError> {
        Ok(self.action.repeat(self.replan))
    }
    fn replan(&self) -> usize {
        self.replan
    }
}

impl Published for MeanCopy {
    fn version(&self) -> u64 {
        self.version
    }
    fn copy_from(&mut self, other: &Self) -> Result<(), AgentError> {
        *self = other.clone();
        Ok(())
    }
    fn trainable_weights(&self) -> BTreeMap<String, tch::Tensor> {
        BTreeMap::from([(
            "mean/action".to_string(),
            tch::Tensor::from_slice(&self.action),
        )])
    }
    fn load_trainable_weights(
        &mut self,
        named: &BTreeMap<String, tch::Tensor>,
        version: u64,
    ) -> Result<(), AgentError> {
        let t = named
            .get("mean/action")
            .ok_or_else(|| AgentError::Checkpoint("mean/action is missing".into()))?;
        self.action = Vec::<f32>::try_from(t)?;
        self.version = version;
        Ok(())
    }
}

impl Agent for Mean {
    type Published = MeanCopy;
    fn layout(&self) -> &Layout {
        &self.layout
    }
    fn chunk_spec(&self) -> ChunkSpec {
        self.spec
    }
    fn imitation_step(&mut self, batch: &ChunkBatch) -> Result<f64, AgentError> {
        self.fit(batch)
    }
    fn update_round(&mut self, sample: &mut Sampler<'_>) -> Result<Metrics, AgentError> {
        let batch = sample(&mut self.rng, 4, expo_algos::expo_ft::BatchPurpose::Critic)?;
        let loss = self.fit(&batch)?;
        self.rounds += 1;
        Ok(Metrics::from([("mean_fit_loss".to_string(), loss)]))
    }
    fn updates(&self) -> u64 {
        self.rounds
    }
    fn rng(&mut self) -> &mut ChaCha8Rng {
        &mut self.rng
    }
    fn acting_copy(&self, _seed: u64) -> Result<MeanCopy, AgentError> {
        Ok(MeanCopy {
            action: self.action(),
            replan: self.replan,
            version: self.rounds,
        })
    }
    fn publish_into(&self, policy: &mut MeanCopy) -> Result<(), AgentError> {
        *policy = self.acting_copy(0)?;
        Ok(())
    }
    fn var_stores(&self) -> Vec<(&'static str, &VarStore)> {
        vec![("mean", &self.vs)]
    }
    fn var_stores_mut(&mut self) -> Vec<(&'static str, &mut VarStore)> {
        vec![("mean", &mut self.vs)]
    }
    fn optimizers(&self) -> Vec<(&'static str, &Adam)> {
        vec![("mean", &self.opt)]
    }
    fn optimizers_mut(&mut self) -> Vec<(&'static str, &mut Adam)> {
        vec![("mean", &mut self.opt)]
    }
    fn counters(&self) -> serde_json::Value {
        serde_json::json!({ "rounds": self.rounds, "rng": self.rng })
    }
    fn restore_counters(&mut self, v: serde_json::Value) -> Result<(), AgentError> {
        let bad = |e: String| AgentError::Checkpoint(e);
        self.rounds = v["rounds"].as_u64().ok_or_else(|| bad("rounds".into()))?;
        self.rng = serde_json::from_value(v["rng"].clone()).map_err(|e| bad(e.to_string()))?;
        Ok(())
    }
}

impl Mean {
    /// One Adam step of the constant toward the batch's first actions.
    fn fit(&mut self, batch: &ChunkBatch) -> Result<f64, AgentError> {
        let a = self.layout.action_dim;
        let target = batch.actions.narrow(1, 0, a);
        let action = self.vs.variables()["action"].shallow_clone();
        let loss = (target - action.unsqueeze(0)).square().mean(None);
        self.opt.zero_grad();
        loss.backward();
        self.opt.step()?;
        Ok(loss.double_value(&[]))
    }
}

fn tiny() -> TrainConfig {
    let mut cfg = TrainConfig::tiny();
    cfg.online.steps = 96;
    cfg.online.schedule = Schedule::PerEpisode { rounds: 2 };
    cfg.eval.every = 1000;
    cfg
}

fn open(dir: &Path, resume: bool) -> Trainer<Mean> {
    Trainer::open_with(tiny(), dir, resume, false, &|cfg, layout| {
        Ok(Mean::new(cfg, layout))
    })
    .unwrap()
}

#[test]
fn another_method_trains_checkpoints_and_resumes_through_the_agent_trait() {
    let dir = tempfile::tempdir().unwrap();
    let mut t = open(dir.path(), false);
    t.run(Limits { episodes: Some(2) }).unwrap();
    assert_eq!(t.agent().updates(), 4, "2 rounds after each of 2 episodes");
    let learned = t.agent().action();
    drop(t);
    // Its own figures, under its own names.
    let lines = read_lines(&dir.path().join("metrics.jsonl")).unwrap();
    assert_eq!(lines.len(), 2);
    assert!(
        lines[1]["mean_fit_loss"].as_f64().unwrap() >= 0.0,
        "{:?}",
        lines[1]
    );
    assert!(lines[1].get("critic_loss").is_none());
    // Its checkpoint holds its weights, optimiser and counters.
    let mut t = open(dir.path(), true);
    assert_eq!(t.agent().updates(), 4);
    assert_eq!(t.agent().action(), learned);
    assert_ne!(
        learned,
        vec![0.0; learned.len()],
        "the constant never moved"
    );
    t.run(Limits { episodes: Some(1) }).unwrap();
    assert_eq!(t.agent().updates(), 6);
}
