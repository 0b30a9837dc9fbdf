//! Minibatches of chunk transitions drawn from the replay: what the SFT
//! phase, the synchronous rounds and the updater thread all sample with.

use expo_algos::expo_ft::ChunkBatch;
use expo_algos::AgentError;
use expo_replay::{ChunkSpec, ReplayBuffer, SampleFrom};
use rand_chacha::ChaCha8Rng;
use tch::Device;

/// Draws a minibatch of chunk transitions.
pub fn sample_batch(
    buffer: &ReplayBuffer,
    spec: &ChunkSpec,
    from: SampleFrom,
    demo_fraction: Option<f32>,
    cameras: &[String],
    rng: &mut ChaCha8Rng,
    n: usize,
) -> Result<ChunkBatch, AgentError> {
    let starts = match (from, demo_fraction) {
        (SampleFrom::All, Some(f)) => buffer.sample_mixed(n, f, rng)?,
        _ => buffer.sample_starts(n, from, rng)?,
    };
    let transitions = starts
        .iter()
        .map(|s| buffer.chunk(*s, spec))
        .collect::<Result<Vec<_>, _>>()?;
    ChunkBatch::from_transitions(&transitions, cameras, Device::Cpu)
}
