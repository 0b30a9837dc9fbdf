//! Minibatches of chunk transitions drawn from the replay: what the SFT
//! phase, the synchronous rounds and the updater thread all sample with.

use expo_algos::expo_ft::ChunkBatch;
use expo_algos::AgentError;
use expo_replay::{ChunkSpec, ReplayBuffer, SampleFrom};
use rand_chacha::ChaCha8Rng;
use tch::Device;

/// Where a minibatch's transitions come from.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Draw {
    /// Uniform over the steps of the episodes a filter keeps.
    From(SampleFrom),
    /// RLPD-style: `fraction` of the batch from `demo_side`, the rest from
    /// the online episodes (see [`ReplayBuffer::sample_mixed_from`]).
    Mixed {
        demo_side: SampleFrom,
        fraction: f32,
    },
}

impl Draw {
    /// The critic's draw of EXPO-FT: uniform over everything, or mixed
    /// with the demonstrations when `demo_fraction` is set.
    pub fn critic(demo_fraction: Option<f32>) -> Self {
        match demo_fraction {
            Some(fraction) => Draw::Mixed {
                demo_side: SampleFrom::Demonstrations,
                fraction,
            },
            None => Draw::From(SampleFrom::All),
        }
    }
}

/// Draws a minibatch of chunk transitions.
pub fn sample_batch(
    buffer: &ReplayBuffer,
    spec: &ChunkSpec,
    draw: Draw,
    cameras: &[String],
    rng: &mut ChaCha8Rng,
    n: usize,
) -> Result<ChunkBatch, AgentError> {
    let starts = match draw {
        Draw::Mixed {
            demo_side,
            fraction,
        } => buffer.sample_mixed_from(n, fraction, demo_side, rng)?,
        Draw::From(from) => buffer.sample_starts(n, from, rng)?,
    };
    let transitions = starts
        .iter()
        .map(|s| buffer.chunk(*s, spec))
        .collect::<Result<Vec<_>, _>>()?;
    ChunkBatch::from_transitions(&transitions, cameras, Device::Cpu)
}
