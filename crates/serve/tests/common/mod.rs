//! What the serve tests share: a training config that runs in seconds.

use expo_learner::TrainConfig;

/// `TrainConfig::tiny` with 2 SFT steps, one critic minibatch and one base
/// step per round, no evaluation before step 1,000.
pub fn tiny(online_steps: u64) -> TrainConfig {
    let mut cfg = TrainConfig::tiny();
    cfg.sft.steps = 2;
    cfg.online.steps = online_steps;
    cfg.eval.every = 1000;
    cfg.agent.utd = 1;
    cfg.agent.base_steps = 1;
    cfg
}
