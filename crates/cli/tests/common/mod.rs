//! What the binary's tests share.

/// A training config that runs in seconds: 16x16 cameras, 40-tick
/// episodes, 2 demonstrations, 2 SFT steps, 40 online steps, tiny nets.
pub const TINY: &str = r#"
[task]
image_size = 16
time_limit = 40
[demos]
episodes = 2
[sft]
steps = 2
[online]
steps = 40
schedule = { kind = "per-episode", rounds = 1 }
[eval]
trials = 2
every = 40
[agent]
horizon = 4
replan = 4
num_samples = 2
utd = 1
batch_size = 4
flow_steps = 2
critic = { members = 2, hidden = [8] }
edit = { hidden = [8] }
critic_encoder = { proprio_dim_out = 4, image = { filters = 4, out_dim = 4 } }
base = { horizon = 4, hidden = [8], encoder = { proprio_dim_out = 4, image = { filters = 4, out_dim = 4 } } }
"#;
