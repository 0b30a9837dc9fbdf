//! Property tests of the decoders: whatever bytes arrive, decoding returns
//! (an observation or an error) and never panics or over-allocates.

use expo_core::{CameraSpec, ObservationSpec};
use expo_wire::actor::{ActorMessage, DEFAULT_MAX_FRAME};
use expo_wire::openpi::{decode_frame, observation_from_value, ObservationKeys};
use proptest::prelude::*;

const GOLDEN_OBS: &[u8] = include_bytes!("golden/openpi_observation.msgpack");

fn spec() -> ObservationSpec {
    ObservationSpec {
        cameras: vec![
            CameraSpec::new("side", 16, 16).unwrap(),
            CameraSpec::new("wrist", 16, 16).unwrap(),
        ],
        proprio_dim: 5,
        proprio_names: (0..5).map(|i| format!("p{i}")).collect(),
    }
}

fn decode_all(bytes: &[u8]) {
    if let Ok(v) = decode_frame(bytes, DEFAULT_MAX_FRAME) {
        let _ = observation_from_value(&v, &ObservationKeys::cube_pick(), &spec());
    }
    let _ = ActorMessage::decode(bytes, DEFAULT_MAX_FRAME);
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(512))]

    #[test]
    fn random_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..512)) {
        decode_all(&bytes);
    }

    /// Flips bytes of a valid frame: each mutant decodes or is refused, and
    /// one that decodes still matches the spec.
    #[test]
    fn mutated_golden_frames_never_panic(
        edits in proptest::collection::vec((0..GOLDEN_OBS.len(), any::<u8>()), 1..8),
        cut in 0..GOLDEN_OBS.len(),
    ) {
        let mut bytes = GOLDEN_OBS.to_vec();
        for (i, b) in edits {
            bytes[i] = b;
        }
        decode_all(&bytes);
        if let Ok(v) = decode_frame(&bytes, DEFAULT_MAX_FRAME) {
            if let Ok(obs) = observation_from_value(&v, &ObservationKeys::cube_pick(), &spec()) {
                prop_assert!(spec().validate(&obs).is_ok());
            }
        }
        decode_all(&bytes[..cut]);
    }
}
