//! The run's random streams: every seed a run draws is `mix(cfg.seed,
//! stream, index)` of one stream below, so that episodes, humans, acting
//! copies and evaluations are decorrelated and each repeats on its own
//! (resume replays the same draws).

/// The seed of draw `index` of `stream` (splitmix64 of a combined key).
pub fn mix(seed: u64, stream: u64, index: u64) -> u64 {
    // splitmix64 of a combined key: decorrelated streams from one seed.
    let mut z = seed
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add(stream.wrapping_mul(0xD1B5_4A32_D192_ED03))
        .wrapping_add(index);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Demonstration resets.
pub const STREAM_DEMO: u64 = 1;
/// Online episode resets.
pub const STREAM_ONLINE: u64 = 2;
/// The simulated human of each episode.
pub const STREAM_HUMAN: u64 = 3;
/// Whether the human watches an episode.
pub const STREAM_WATCH: u64 = 4;
/// The demonstrating expert's noise.
pub const STREAM_EXPERT: u64 = 5;
/// Acting copies published to the updater.
pub const STREAM_ACTING: u64 = 6;
/// Evaluation policies.
pub const STREAM_EVAL: u64 = 7;
/// Env episodes and the simulated human of data-parallel ranks other
/// than rank 0 (indexed by rank), and their SFT minibatches (by rank + 2^32).
pub const STREAM_RANK: u64 = 8;
