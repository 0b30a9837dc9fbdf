//! Minibatches of chunk transitions drawn from the replay: what the SFT
//! phase, the synchronous rounds and the updater thread all sample with.

use std::sync::{PoisonError, RwLock};

use expo_algos::expo_ft::{BatchPurpose, ChunkBatch};
use expo_algos::{Agent, AgentError, Metrics};
use expo_replay::{ChunkSpec, ReplayBuffer, SampleFrom};
use rand_chacha::ChaCha8Rng;
use tch::Device;

use crate::{LearnerError, TrainConfig};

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

/// Where an update round's minibatches come from, by purpose: the
/// learner's rounds and tools that run rounds on a stored replay.
pub struct Sampling {
    spec: ChunkSpec,
    cameras: Vec<String>,
    demo_fraction: Option<f32>,
    base_from: SampleFrom,
}

impl Sampling {
    pub fn new(cfg: &TrainConfig, cameras: Vec<String>) -> Self {
        Self {
            spec: cfg.agent.chunk_spec(),
            cameras,
            demo_fraction: cfg.agent.demo_fraction,
            base_from: cfg.agent.base_data.sample_from(),
        }
    }

    /// One update round on the whole buffer, read-locked per minibatch.
    pub fn round<A: Agent>(
        &self,
        agent: &mut A,
        buffer: &RwLock<ReplayBuffer>,
    ) -> Result<Metrics, LearnerError> {
        Ok(agent.update_round(&mut |rng, n, purpose| {
            let draw = match purpose {
                BatchPurpose::Critic => Draw::critic(self.demo_fraction),
                BatchPurpose::Base => Draw::From(self.base_from),
                BatchPurpose::DemosAndOnline => Draw::Mixed {
                    demo_side: SampleFrom::DemosAndHuman,
                    fraction: 0.5,
                },
            };
            let buffer = buffer.read().unwrap_or_else(PoisonError::into_inner);
            sample_batch(&buffer, &self.spec, draw, &self.cameras, rng, n)
        })?)
    }
}
