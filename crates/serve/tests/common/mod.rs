//! What the serve tests share: a training config that runs in seconds.

use expo_learner::{Schedule, TrainConfig};

/// Tiny nets, 16x16 images, 2 demos, 2 SFT steps, one round per episode.
pub fn tiny(online_steps: u64) -> TrainConfig {
    let mut cfg = TrainConfig::default();
    cfg.task.image_size = 16;
    cfg.task.time_limit = 24;
    cfg.demos.episodes = 2;
    cfg.sft.steps = 2;
    cfg.online.steps = online_steps;
    cfg.online.schedule = Schedule::PerEpisode { rounds: 1 };
    cfg.online.updates_after_episodes = 0;
    cfg.eval.trials = 1;
    cfg.eval.every = 1000;
    let a = &mut cfg.agent;
    a.horizon = 4;
    a.replan = 4;
    a.num_samples = 2;
    a.utd = 1;
    a.batch_size = 4;
    a.base_steps = 1;
    a.flow_steps = 2;
    a.critic.members = 2;
    a.critic.hidden = vec![16];
    a.edit.hidden = vec![16];
    a.critic_encoder.image.filters = 4;
    a.critic_encoder.image.out_dim = 8;
    a.critic_encoder.proprio_dim_out = 8;
    a.base.horizon = 4;
    a.base.hidden = vec![16];
    a.base.encoder = a.critic_encoder.clone();
    cfg
}
