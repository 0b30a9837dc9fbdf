//! The codec against frames packed by openpi-client itself
//! (tests/golden/make_golden.py says how they were made), and every kind of
//! bad input we promise to name.

use expo_core::{Action, CameraSpec, Image, Observation, ObservationSpec, Source, StepRecord};
use expo_wire::actor::{
    ActorMessage, EpisodeStats, ErrorCode, Outcome, ServerMessage, DEFAULT_MAX_FRAME,
};
use expo_wire::ndarray::{bin_key, NdArray};
use expo_wire::openpi::{
    actions_from_reply, actions_reply, decode_frame, encode_value, observation_from_value,
    observation_to_value, ObservationKeys,
};
use expo_wire::WireError;
use rmpv::Value;

const GOLDEN_OBS: &[u8] = include_bytes!("golden/openpi_observation.msgpack");
const GOLDEN_ACTIONS: &[u8] = include_bytes!("golden/openpi_actions.msgpack");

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

/// The pattern make_golden.py draws: (7y + 3x + 50c + k) mod 256.
fn image(k: u32) -> Image {
    let mut data = Vec::new();
    for y in 0..16u32 {
        for x in 0..16u32 {
            for c in 0..3u32 {
                data.push(((y * 7 + x * 3 + c * 50 + k) % 256) as u8);
            }
        }
    }
    Image::new(16, 16, data).unwrap()
}

fn observation() -> Observation {
    Observation {
        cameras: [
            ("side".to_string(), image(0)),
            ("wrist".to_string(), image(1)),
        ]
        .into(),
        proprio: vec![0.1, -0.2, 0.3, 1.5, 0.04],
    }
}

fn decode(bytes: &[u8]) -> Result<Observation, WireError> {
    let v = decode_frame(bytes, DEFAULT_MAX_FRAME)?;
    observation_from_value(&v, &ObservationKeys::cube_pick(), &spec())
}

#[test]
fn decodes_an_openpi_client_observation() {
    let obs = decode(GOLDEN_OBS).unwrap();
    assert_eq!(obs, observation());
}

#[test]
fn encodes_an_observation_byte_for_byte_as_openpi_client() {
    let v = observation_to_value(
        &observation(),
        &ObservationKeys::cube_pick(),
        Some("pick up the cube"),
    )
    .unwrap();
    assert_eq!(encode_value(&v), GOLDEN_OBS);
}

#[test]
fn encodes_actions_byte_for_byte_as_openpi() {
    let actions: Vec<f32> = (0..10).map(|i| i as f32 / 8.0).collect();
    let v = actions_reply(&actions, 5, 1.5, None).unwrap();
    assert_eq!(encode_value(&v), GOLDEN_ACTIONS);
    let (back, rows, dim) =
        actions_from_reply(&decode_frame(GOLDEN_ACTIONS, DEFAULT_MAX_FRAME).unwrap()).unwrap();
    assert_eq!((rows, dim), (2, 5));
    assert_eq!(back, actions);
}

#[test]
fn nested_keys_are_found_by_path() {
    let keys = ObservationKeys {
        cameras: [
            ("side".to_string(), "images/cam_high".to_string()),
            ("wrist".to_string(), "images/cam_wrist".to_string()),
        ]
        .into(),
        state: "state".into(),
    };
    let arr = |img: &Image| NdArray::from_u8(vec![16, 16, 3], img.data.clone()).unwrap();
    let v = Value::Map(vec![
        (
            Value::from("images"),
            Value::Map(vec![
                (Value::from("cam_high"), arr(&image(0)).to_value()),
                (Value::from("cam_wrist"), arr(&image(1)).to_value()),
            ]),
        ),
        (
            Value::from("state"),
            NdArray::from_f32(vec![5], &observation().proprio)
                .unwrap()
                .to_value(),
        ),
    ]);
    assert_eq!(
        observation_from_value(&v, &keys, &spec()).unwrap(),
        observation()
    );
}

/// The golden observation with one field replaced.
fn golden_with(key: &str, value: Value) -> Vec<u8> {
    let mut v = decode_frame(GOLDEN_OBS, DEFAULT_MAX_FRAME).unwrap();
    if let Value::Map(entries) = &mut v {
        entries.retain(|(k, _)| k.as_str() != Some(key));
        entries.push((Value::from(key), value));
    }
    encode_value(&v)
}

fn err_text(bytes: &[u8]) -> String {
    decode(bytes).unwrap_err().to_string()
}

#[test]
fn a_float_image_is_refused_naming_the_dtype_wanted() {
    let arr = NdArray::from_f32(vec![16, 16, 3], &[0.5; 768]).unwrap();
    let e = err_text(&golden_with("observation/image", arr.to_value()));
    assert!(
        e.contains("observation/image") && e.contains("uint8") && e.contains("<f4"),
        "{e}"
    );
}

#[test]
fn a_chw_image_is_refused_naming_the_shape_wanted() {
    let arr = NdArray::from_u8(vec![3, 16, 16], vec![0; 768]).unwrap();
    let e = err_text(&golden_with("observation/wrist_image", arr.to_value()));
    assert!(
        e.contains("[16, 16, 3]") && e.contains("[3, 16, 16]"),
        "{e}"
    );
}

#[test]
fn nan_and_inf_in_the_state_are_refused() {
    for bad in [f32::NAN, f32::INFINITY] {
        let arr = NdArray::from_f32(vec![5], &[0.0, 0.0, bad, 0.0, 0.0]).unwrap();
        let e = err_text(&golden_with("observation/state", arr.to_value()));
        assert!(e.contains("proprio[2]") && e.contains("finite"), "{e}");
    }
}

#[test]
fn a_wrong_state_length_is_refused() {
    let arr = NdArray::from_f32(vec![4], &[0.0; 4]).unwrap();
    let e = err_text(&golden_with("observation/state", arr.to_value()));
    assert!(e.contains("expected 5"), "{e}");
}

#[test]
fn a_missing_key_is_named_with_the_keys_that_came() {
    let mut v = decode_frame(GOLDEN_OBS, DEFAULT_MAX_FRAME).unwrap();
    if let Value::Map(entries) = &mut v {
        entries.retain(|(k, _)| k.as_str() != Some("observation/wrist_image"));
    }
    let e = err_text(&encode_value(&v));
    assert!(
        e.contains("observation/wrist_image") && e.contains("missing") && e.contains("prompt"),
        "{e}"
    );
}

#[test]
fn data_that_disagrees_with_shape_is_refused() {
    let v = Value::Map(vec![
        (bin_key("__ndarray__"), Value::Boolean(true)),
        (bin_key("data"), Value::Binary(vec![0; 700])),
        (bin_key("dtype"), Value::from("|u1")),
        (
            bin_key("shape"),
            Value::Array(vec![16.into(), 16.into(), 3.into()]),
        ),
    ]);
    let e = err_text(&golden_with("observation/image", v));
    assert!(e.contains("700 bytes") && e.contains("expected 768"), "{e}");
}

#[test]
fn big_endian_and_object_dtypes_are_refused() {
    for dtype in [">f4", "|O", "<c8"] {
        let v = Value::Map(vec![
            (bin_key("__ndarray__"), Value::Boolean(true)),
            (bin_key("data"), Value::Binary(vec![0; 20])),
            (bin_key("dtype"), Value::from(dtype)),
            (bin_key("shape"), Value::Array(vec![5.into()])),
        ]);
        let e = err_text(&golden_with("observation/state", v));
        assert!(e.contains(dtype) && e.contains("little-endian"), "{e}");
    }
}

#[test]
fn an_absurd_shape_is_refused_before_allocating() {
    let v = Value::Map(vec![
        (bin_key("__ndarray__"), Value::Boolean(true)),
        (bin_key("data"), Value::Binary(vec![])),
        (bin_key("dtype"), Value::from("|u1")),
        (
            bin_key("shape"),
            Value::Array(vec![u64::MAX.into(), u64::MAX.into()]),
        ),
    ]);
    let e = err_text(&golden_with("observation/image", v));
    assert!(e.contains("too large"), "{e}");
}

#[test]
fn truncated_trailing_and_oversized_frames_are_refused() {
    let e = decode(&GOLDEN_OBS[..GOLDEN_OBS.len() - 10]).unwrap_err();
    assert!(matches!(e, WireError::Msgpack(_)), "{e}");
    let mut extra = GOLDEN_OBS.to_vec();
    extra.push(0xc0);
    let e = decode(&extra).unwrap_err();
    assert!(e.to_string().contains("1 trailing bytes"), "{e}");
    let e = decode_frame(GOLDEN_OBS, 1000).unwrap_err();
    assert!(
        matches!(
            e,
            WireError::TooLarge {
                got: 1776,
                limit: 1000
            }
        ),
        "{e}"
    );
    let e = decode(&[0x93, 0x01, 0x02, 0x03]).unwrap_err();
    assert!(
        e.to_string().contains("expected a map, got an array"),
        "{e}"
    );
}

fn step(k: f32) -> StepRecord {
    StepRecord {
        observation: observation(),
        action: Action::new(vec![k, 0.0, 0.0, 0.0, -1.0]),
        source: Source::Human,
        reward: 0.0,
        terminated: false,
        truncated: false,
        success: false,
    }
}

#[test]
fn actor_messages_round_trip() {
    let msgs = vec![
        ActorMessage::Hello {
            protocol: 1,
            fingerprint: "abc".into(),
            actor: "robot-1".into(),
            session: None,
        },
        ActorMessage::ChunkRequest {
            id: 7,
            observation: observation(),
        },
        ActorMessage::BeginEpisode {
            episode: 3,
            seed: 99,
        },
        ActorMessage::Steps {
            episode: 3,
            first_seq: 16,
            steps: vec![step(0.5), step(-0.25)],
        },
        ActorMessage::EpisodeEnd {
            episode: 3,
            steps: 18,
            outcome: Outcome::Truncated,
            final_observation: observation(),
            stats: EpisodeStats {
                decisions: 3,
                edited: 1,
                q_sum: 1.5,
                watched: true,
                clamps: 2,
                estop: true,
                labelled: false,
            },
        },
        ActorMessage::DiscardEpisode { episode: 4 },
        ActorMessage::Ping { nonce: 5 },
    ];
    for m in msgs {
        assert_eq!(
            ActorMessage::decode(&m.encode(), DEFAULT_MAX_FRAME).unwrap(),
            m
        );
    }
    let e = ServerMessage::error(ErrorCode::Version, "version 9", true);
    assert_eq!(
        ServerMessage::decode(&e.encode(), DEFAULT_MAX_FRAME).unwrap(),
        e
    );
}

#[test]
fn an_unknown_actor_message_is_an_error_naming_it() {
    let v = Value::Map(vec![(
        Value::from("Teleport"),
        Value::Map(vec![(Value::from("x"), 1.into())]),
    )]);
    let e = ActorMessage::decode(&encode_value(&v), DEFAULT_MAX_FRAME).unwrap_err();
    assert!(e.to_string().contains("Teleport"), "{e}");
}
