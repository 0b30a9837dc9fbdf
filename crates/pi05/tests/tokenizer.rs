//! The SentencePiece tokenizer and pi0.5's prompt against sentencepiece and
//! numpy: golden data made by scripts/pi05_tok_golden.py (see
//! tests/data/tok/README.md), plus the errors.

use std::collections::HashMap;
use std::path::PathBuf;

use expo_pi05::tokenizer::{
    clean_prompt, discretize_state, pi05_prompt, ModelType, PaligemmaTokenizer, SentencePiece,
    TokenizerError,
};
use serde_json::Value;

fn data_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/tok")
}

fn model_bytes(name: &str) -> Vec<u8> {
    let path = data_dir().join(name);
    std::fs::read(&path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()))
}

fn load(name: &str) -> SentencePiece {
    SentencePiece::from_bytes(&model_bytes(name)).unwrap_or_else(|e| panic!("loading {name}: {e}"))
}

fn golden() -> Value {
    let path = data_dir().join("golden.json");
    let text = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("reading {}: {e}", path.display()));
    serde_json::from_str(&text).expect("golden.json is JSON")
}

fn records<'a>(golden: &'a Value, key: &str) -> &'a Vec<Value> {
    golden[key]
        .as_array()
        .unwrap_or_else(|| panic!("golden.json has no list {key:?}"))
}

fn ids(value: &Value) -> Vec<u32> {
    value
        .as_array()
        .expect("a list of ids")
        .iter()
        .map(|v| v.as_u64().expect("an id") as u32)
        .collect()
}

/// A golden case's proprio state, stored bit for bit (`state_bits`).
fn state_of(case: &Value) -> Vec<f32> {
    case["state_bits"]
        .as_array()
        .unwrap()
        .iter()
        .map(|b| f32::from_bits(b.as_u64().unwrap() as u32))
        .collect()
}

fn string(value: &Value) -> &str {
    value.as_str().expect("a string")
}

/// The models named in the golden data, loaded once.
fn models(golden: &Value) -> HashMap<String, SentencePiece> {
    golden["models"]
        .as_object()
        .expect("models")
        .keys()
        .map(|name| (name.clone(), load(name)))
        .collect()
}

const MAIN: &str = "tiny_bpe.model";

// ---------------------------------------------------------------------------
// Against sentencepiece
// ---------------------------------------------------------------------------

#[test]
fn models_load_with_sentencepieces_vocabulary_and_special_ids() {
    let golden = golden();
    for (name, model) in models(&golden) {
        let want = &golden["models"][&name];
        assert_eq!(
            model.vocab_size() as u64,
            want["vocab_size"].as_u64().unwrap(),
            "{name}"
        );
        for (key, got) in [
            ("bos_id", model.bos_id()),
            ("eos_id", model.eos_id()),
            ("pad_id", model.pad_id()),
            ("unk_id", Some(model.unk_id())),
        ] {
            assert_eq!(got.map(i64::from), want[key].as_i64(), "{name} {key}");
        }
        for (id, piece) in want["first_pieces"].as_array().unwrap().iter().enumerate() {
            assert_eq!(
                model.id_to_piece(id as u32),
                Some(string(piece)),
                "{name} piece {id}"
            );
        }
        assert_eq!(model.trainer_spec().model_type, ModelType::Bpe);
    }
    let main = load(MAIN);
    assert!(main.trainer_spec().byte_fallback);
    let norm = main.normalizer_spec();
    assert_eq!(norm.name.as_deref(), Some("identity"));
    assert!(!norm.add_dummy_prefix && !norm.remove_extra_whitespaces && norm.escape_whitespaces);
}

#[test]
fn encodings_match_sentencepiece() {
    let golden = golden();
    let models = models(&golden);
    let cases = records(&golden, "encode");
    assert!(
        cases.len() >= 120,
        "expected ~45 strings x 3 models, found {}",
        cases.len()
    );
    for case in cases {
        let model = &models[string(&case["model"])];
        let text = string(&case["text"]);
        let want = ids(&case["ids"]);
        let got = model.encode(text, false).unwrap();
        assert_eq!(got, want, "{}: ids of {text:?}", string(&case["model"]));

        let pieces: Vec<String> = model
            .encode_pieces(text)
            .unwrap()
            .into_iter()
            .map(|(p, _)| p)
            .collect();
        let want_pieces: Vec<&str> = case["pieces"]
            .as_array()
            .unwrap()
            .iter()
            .map(string)
            .collect();
        assert_eq!(
            pieces,
            want_pieces,
            "{}: pieces of {text:?}",
            string(&case["model"])
        );

        let bos = model.bos_id().expect("the test models have <bos>");
        let with_bos = model.encode(text, true).unwrap();
        assert_eq!(with_bos[0], bos);
        assert_eq!(&with_bos[1..], &want[..]);
    }
}

#[test]
fn decodings_match_sentencepiece() {
    let golden = golden();
    let models = models(&golden);
    let mut n = 0;
    for case in records(&golden, "encode") {
        let model = &models[string(&case["model"])];
        let got = model.decode(&ids(&case["ids"])).unwrap();
        assert_eq!(
            got,
            string(&case["decoded"]),
            "decoding the encoding of {:?}",
            string(&case["text"])
        );
        n += 1;
    }
    for case in records(&golden, "decode") {
        let model = &models[string(&case["model"])];
        let ids = ids(&case["ids"]);
        let got = model.decode(&ids).unwrap();
        assert_eq!(
            got,
            string(&case["text"]),
            "{}: decoding {ids:?}",
            string(&case["model"])
        );
        n += 1;
    }
    assert!(n >= 150, "only {n} decodings");
}

#[test]
fn main_model_round_trips_text() {
    // No dummy prefix, no whitespace removal, byte fallback: every text comes
    // back, except that a literal U+2581 decodes as a space.
    let golden = golden();
    let model = load(MAIN);
    let tok = PaligemmaTokenizer::from_bytes(&model_bytes(MAIN)).unwrap();
    for case in records(&golden, "encode") {
        if string(&case["model"]) != MAIN {
            continue;
        }
        let text = string(&case["text"]);
        let ids = model.encode(text, true).unwrap();
        let back = model.decode(&ids).unwrap();
        if text.contains('\u{2581}') {
            assert_eq!(back, text.replace('\u{2581}', " "));
        } else {
            assert_eq!(back, text);
        }
        assert_eq!(tok.decode(&tok.encode(text, false).unwrap()).unwrap(), back);
    }
}

// ---------------------------------------------------------------------------
// pi0.5 and pi0 prompts against openpi
// ---------------------------------------------------------------------------

#[test]
fn pi05_prompts_match_openpi() {
    let golden = golden();
    let tok = PaligemmaTokenizer::from_bytes(&model_bytes(MAIN)).unwrap();
    let cases = records(&golden, "pi05");
    assert!(cases.len() >= 10);
    let mut truncated_seen = false;
    for case in cases {
        let prompt = string(&case["prompt"]);
        let state = state_of(case);
        let max_len = case["max_len"].as_u64().unwrap() as usize;

        assert_eq!(
            clean_prompt(prompt),
            string(&case["cleaned"]),
            "cleaning {prompt:?}"
        );
        let bins: Vec<i64> = case["discretized"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_i64().unwrap())
            .collect();
        let got_bins: Vec<i64> = discretize_state(&state)
            .unwrap()
            .into_iter()
            .map(i64::from)
            .collect();
        assert_eq!(got_bins, bins, "bins of {:?}", case["state_repr"]);
        assert_eq!(
            pi05_prompt(prompt, &state).unwrap(),
            string(&case["full_prompt"])
        );

        let got = tok.tokenize_pi05(prompt, &state, max_len).unwrap();
        let (tokens, mask) = expected_tokens(case);
        assert_eq!(got.tokens, tokens, "tokens of {prompt:?}");
        assert_eq!(got.mask, mask, "mask of {prompt:?}");
        assert_eq!(
            got.truncated,
            case["truncated"].as_bool().unwrap(),
            "truncated, {prompt:?}"
        );
        truncated_seen |= got.truncated;
    }
    assert!(truncated_seen, "the golden data should truncate once");
}

/// A golden record's `tokens` and `mask`.
fn expected_tokens(case: &Value) -> (Vec<i64>, Vec<bool>) {
    let tokens = case["tokens"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_i64().unwrap())
        .collect();
    let mask = case["mask"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_bool().unwrap())
        .collect();
    (tokens, mask)
}

#[test]
fn pi0_prompts_match_openpi() {
    let golden = golden();
    let tok = PaligemmaTokenizer::from_bytes(&model_bytes(MAIN)).unwrap();
    for case in records(&golden, "pi0") {
        let prompt = string(&case["prompt"]);
        let max_len = case["max_len"].as_u64().unwrap() as usize;
        let got = tok.tokenize_pi0(prompt, max_len).unwrap();
        let (tokens, mask) = expected_tokens(case);
        assert_eq!((got.tokens, got.mask), (tokens, mask), "{prompt:?}");
        assert_eq!(
            got.truncated,
            case["truncated"].as_bool().unwrap(),
            "{prompt:?}"
        );
    }
}

#[test]
fn state_bins_follow_numpy_digitize_at_the_edges() {
    let cases: [(f32, i32); 14] = [
        (-1.0, 0),
        (1.0, 255),
        (-1.000_000_1, -1),
        (0.99999, 255),
        (2.0, 255),
        (-3.0, -1),
        (0.0, 128),
        (-0.0, 128),
        (-1.0 + 1.0 / 128.0, 1),
        (-1.0 + 1.0 / 128.0 - 1e-7, 0),
        (1.0 - 1.0 / 128.0, 255),
        (1.0 - 1.0 / 128.0 - 1e-7, 254),
        (f32::INFINITY, 255),
        (f32::NEG_INFINITY, -1),
    ];
    let state: Vec<f32> = cases.iter().map(|c| c.0).collect();
    let want: Vec<i32> = cases.iter().map(|c| c.1).collect();
    assert_eq!(discretize_state(&state).unwrap(), want);
}

#[test]
fn nan_state_is_an_error_not_a_token() {
    let tok = PaligemmaTokenizer::from_bytes(&model_bytes(MAIN)).unwrap();
    let err = tok
        .tokenize_pi05("pick", &[0.0, f32::NAN, 0.5], 48)
        .unwrap_err();
    assert!(
        matches!(err, TokenizerError::NanState { index: 1 }),
        "{err}"
    );
    assert!(err.to_string().contains("state[1] is NaN"), "{err}");
    assert!(discretize_state(&[f32::NAN]).is_err());
    // numpy itself would have put NaN in bin 255.
    assert_eq!(golden()["numpy_nan_bin"].as_i64(), Some(255));
}

#[test]
fn padding_and_truncation() {
    let tok = PaligemmaTokenizer::from_bytes(&model_bytes(MAIN)).unwrap();
    let full = tok
        .encode(&pi05_prompt("pick up the bowl", &[0.5]).unwrap(), true)
        .unwrap();
    let n = full.len();

    let exact = tok.tokenize_pi05("pick up the bowl", &[0.5], n).unwrap();
    assert!(!exact.truncated && exact.mask.iter().all(|&m| m));
    assert_eq!(
        exact.tokens,
        full.iter().map(|&i| i64::from(i)).collect::<Vec<_>>()
    );

    let short = tok
        .tokenize_pi05("pick up the bowl", &[0.5], n - 3)
        .unwrap();
    assert!(short.truncated);
    assert_eq!(short.tokens.len(), n - 3);
    assert_eq!(short.tokens[..], exact.tokens[..n - 3]);

    let long = tok
        .tokenize_pi05("pick up the bowl", &[0.5], n + 5)
        .unwrap();
    assert!(!long.truncated);
    assert_eq!(&long.tokens[n..], &[0; 5]);
    assert_eq!(long.mask.iter().filter(|&&m| m).count(), n);

    let none = tok.tokenize_pi05("pick", &[], 0).unwrap();
    assert!(none.truncated && none.tokens.is_empty() && none.mask.is_empty());
}

#[test]
fn prompt_cleaning_is_pythons_strip_then_replace() {
    assert_eq!(clean_prompt("  pick_up\nthe cup \t"), "pick up the cup");
    assert_eq!(clean_prompt("_x_"), " x ");
    assert_eq!(clean_prompt("\u{1c}\u{3000}\u{a0}x\u{85}\u{2029}"), "x");
    // Not whitespace to Python: zero-width space, U+2581.
    assert_eq!(clean_prompt("\u{200b}x\u{2581}"), "\u{200b}x\u{2581}");
}

// ---------------------------------------------------------------------------
// Errors
// ---------------------------------------------------------------------------

#[test]
fn every_truncation_of_a_model_is_an_error() {
    let bytes = model_bytes(MAIN);
    for len in 0..bytes.len() {
        assert!(
            SentencePiece::from_bytes(&bytes[..len]).is_err(),
            "a model cut to {len} of {} bytes loaded",
            bytes.len()
        );
    }
    let err = SentencePiece::from_bytes(&bytes[..bytes.len() / 2]).unwrap_err();
    assert!(matches!(err, TokenizerError::Malformed { .. }), "{err}");
    assert!(err.to_string().contains("expected"), "{err}");
}

#[test]
fn garbage_and_wrong_formats_are_refused() {
    let cases: Vec<(&str, Vec<u8>)> = vec![
        ("empty", vec![]),
        ("text", b"this is not a sentencepiece model".to_vec()),
        ("json", br#"{"model": {"type": "BPE"}}"#.to_vec()),
        ("gzip", vec![0x1f, 0x8b, 8, 0, 0, 0]),
        ("zip", b"PK\x03\x04rest".to_vec()),
        ("zeros", vec![0; 64]),
        ("ones", vec![0xff; 64]),
    ];
    for (what, bytes) in cases {
        let err = SentencePiece::from_bytes(&bytes).unwrap_err();
        assert!(
            matches!(
                err,
                TokenizerError::NotAModel(_) | TokenizerError::Malformed { .. }
            ),
            "{what}: {err}"
        );
    }
    let err = SentencePiece::from_bytes(b"{\"a\":1}").unwrap_err();
    assert!(err.to_string().contains("JSON"), "{err}");

    // Random bytes (a fixed LCG): never a model.
    let mut x: u64 = 0x9e37_79b9_7f4a_7c15;
    for _ in 0..200 {
        let bytes: Vec<u8> = (0..256)
            .map(|_| {
                x = x
                    .wrapping_mul(6_364_136_223_846_793_005)
                    .wrapping_add(1_442_695_040_888_963_407);
                (x >> 56) as u8
            })
            .collect();
        assert!(SentencePiece::from_bytes(&bytes).is_err());
    }
}

#[test]
fn missing_file_names_the_path() {
    let path = data_dir().join("no_such.model");
    let err = PaligemmaTokenizer::from_file(&path).unwrap_err();
    assert!(matches!(err, TokenizerError::Io { .. }));
    assert!(err.to_string().contains("no_such.model"), "{err}");
    assert!(PaligemmaTokenizer::from_file(data_dir().join(MAIN)).is_ok());
}

#[test]
fn out_of_range_id_is_an_error() {
    let model = load(MAIN);
    let n = model.vocab_size() as u32;
    let err = model.decode(&[5, n]).unwrap_err();
    assert!(
        matches!(err, TokenizerError::IdOutOfRange { id, .. } if id == n),
        "{err}"
    );
}

// ---------------------------------------------------------------------------
// Models changed on the wire: protobuf merges a message's repeated
// occurrences, so appending fields to a model file amends it.
// ---------------------------------------------------------------------------

fn varint(mut v: u64, out: &mut Vec<u8>) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn field_varint(number: u32, v: u64) -> Vec<u8> {
    let mut out = Vec::new();
    varint(u64::from(number) << 3, &mut out);
    varint(v, &mut out);
    out
}

fn field_bytes(number: u32, bytes: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    varint((u64::from(number) << 3) | 2, &mut out);
    varint(bytes.len() as u64, &mut out);
    out.extend_from_slice(bytes);
    out
}

fn amended(parts: &[Vec<u8>]) -> Vec<u8> {
    let mut bytes = model_bytes(MAIN);
    for p in parts {
        bytes.extend_from_slice(p);
    }
    bytes
}

fn piece(text: &str, kind: u64) -> Vec<u8> {
    let mut msg = field_bytes(1, text.as_bytes());
    msg.extend(field_varint(3, kind));
    field_bytes(1, &msg)
}

#[test]
fn unigram_and_other_model_types_are_refused() {
    for (model_type, name) in [(1, "Unigram"), (3, "Word"), (4, "Char")] {
        let bytes = amended(&[field_bytes(2, &field_varint(3, model_type))]);
        let err = SentencePiece::from_bytes(&bytes).unwrap_err();
        assert!(matches!(err, TokenizerError::Unsupported(_)), "{err}");
        assert!(
            err.to_string().contains(name) && err.to_string().contains("BPE"),
            "{err}"
        );
    }
    let bytes = amended(&[field_bytes(2, &field_varint(3, 9))]);
    assert!(matches!(
        SentencePiece::from_bytes(&bytes),
        Err(TokenizerError::Malformed { .. })
    ));
}

#[test]
fn normalisers_with_a_charsmap_are_refused() {
    let mut spec = field_bytes(1, b"nmt_nfkc");
    spec.extend(field_bytes(2, &[4, 0, 0, 0, 1, 2, 3, 4, b'x', 0]));
    let err = SentencePiece::from_bytes(&amended(&[field_bytes(3, &spec)])).unwrap_err();
    assert!(matches!(err, TokenizerError::Unsupported(_)), "{err}");
    let msg = err.to_string();
    assert!(
        msg.contains("nmt_nfkc") && msg.contains("identity"),
        "{msg}"
    );

    let err = SentencePiece::from_bytes(&amended(&[field_bytes(5, &spec)])).unwrap_err();
    assert!(err.to_string().contains("denormaliser"), "{err}");
}

#[test]
fn models_sentencepiece_would_not_load_are_refused() {
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        ("second unk", amended(&[piece("<unk2>", 2)]), "UNKNOWN"),
        (
            "duplicate piece",
            amended(&[piece("pick", 1)]),
            "defined twice",
        ),
        ("bad byte piece", amended(&[piece("<0xZZ>", 6)]), "<0xXX>"),
        (
            "empty piece",
            amended(&[field_bytes(1, &field_varint(3, 1))]),
            "empty",
        ),
        ("unknown type", amended(&[piece("odd", 7)]), "piece type"),
        (
            "byte pieces, no byte_fallback",
            amended(&[field_bytes(2, &field_varint(35, 0))]),
            "byte_fallback is false",
        ),
        (
            "wrong wire type",
            amended(&[field_bytes(2, &field_bytes(35, b"yes"))]),
            "trainer_spec.byte_fallback",
        ),
        (
            "bad utf-8",
            amended(&[field_bytes(1, &field_bytes(1, &[0xff, 0xfe]))]),
            "UTF-8",
        ),
    ];
    for (what, bytes, needle) in cases {
        let err = SentencePiece::from_bytes(&bytes).unwrap_err();
        assert!(err.to_string().contains(needle), "{what}: {err}");
    }
}

#[test]
fn self_test_samples_are_checked_on_load() {
    let sample = |input: &str, expected: &str| {
        let mut s = field_bytes(1, input.as_bytes());
        s.extend(field_bytes(2, expected.as_bytes()));
        field_bytes(4, &field_bytes(1, &s))
    };
    let good = sample(
        "pick up the black bowl",
        "pick \u{2581}up \u{2581}the \u{2581}black \u{2581}bowl",
    );
    assert!(SentencePiece::from_bytes(&amended(&[good])).is_ok());
    let bad = sample("pick up", "pick up");
    let err = SentencePiece::from_bytes(&amended(&[bad])).unwrap_err();
    assert!(matches!(err, TokenizerError::SelfTest { .. }), "{err}");
}

#[test]
fn control_pieces_in_text_and_a_missing_bos_are_errors() {
    // A one-character control piece: sentencepiece cannot encode text with it.
    let model = SentencePiece::from_bytes(&amended(&[piece("\u{a7}", 3)])).unwrap();
    assert!(model.encode("abc", false).is_ok());
    let err = model.encode("a\u{a7}b", false).unwrap_err();
    assert!(
        matches!(err, TokenizerError::ControlPieceInText { .. }),
        "{err}"
    );

    // bos_piece names no control piece: no BOS.
    let model =
        SentencePiece::from_bytes(&amended(&[field_bytes(2, &field_bytes(46, b"<start>"))]))
            .unwrap();
    assert_eq!(model.bos_id(), None);
    assert!(model.encode("abc", false).is_ok());
    let err = model.encode("abc", true).unwrap_err();
    assert!(err.to_string().contains("<start>"), "{err}");
}

// ---------------------------------------------------------------------------
// The real tokenizer, where one is at hand
// ---------------------------------------------------------------------------

/// `PALIGEMMA_TOKENIZER=/path/to/paligemma_tokenizer.model cargo test -p
/// expo-pi05 --test tokenizer -- --ignored` checks a real file's spec.
#[test]
#[ignore = "needs PALIGEMMA_TOKENIZER=path to paligemma_tokenizer.model"]
fn real_paligemma_tokenizer() {
    let path = std::env::var("PALIGEMMA_TOKENIZER").expect("PALIGEMMA_TOKENIZER is set");
    let tok = PaligemmaTokenizer::from_file(&path).unwrap();
    let sp = tok.sentencepiece().expect("a SentencePiece model");
    assert_eq!(tok.vocab_size(), expo_pi05::tokenizer::PALIGEMMA_VOCAB_SIZE);
    assert!(sp.trainer_spec().byte_fallback);
    assert!(!sp.normalizer_spec().add_dummy_prefix);
    assert_eq!(
        (sp.pad_id(), sp.eos_id(), sp.bos_id(), sp.unk_id()),
        (Some(0), Some(1), Some(2), 3)
    );
    let t = tok
        .tokenize_pi05("pick up the fork", &[0.0, -1.0, 1.0], 48)
        .unwrap();
    assert_eq!(t.tokens[0], 2);
    assert_eq!(
        tok.decode(&tok.encode("Task: pick up the fork", true).unwrap())
            .unwrap(),
        "Task: pick up the fork"
    );
}

// ---------------------------------------------------------------------------
// LeRobot's route: a Hugging Face tokenizer.json
// ---------------------------------------------------------------------------

/// `tiny_bpe.tokenizer.json` is `tiny_bpe.model` converted by transformers'
/// `GemmaConverter` (how PaliGemma's tokenizer.json, which LeRobot's pi05
/// loads, was made); `tokenizer_json_golden.json` holds Hugging Face's own
/// `tokenizers` encodings and LeRobot-style padded pi0.5 prompts
/// (`scripts/pi05_tokjson_golden.py`).
#[test]
fn a_tokenizer_json_encodes_as_hugging_face_and_pads_pi05_prompts_as_lerobot() {
    let tok = PaligemmaTokenizer::from_file(data_dir().join("tiny_bpe.tokenizer.json")).unwrap();
    assert!(tok.sentencepiece().is_none());
    let sp = PaligemmaTokenizer::from_bytes(&model_bytes(MAIN)).unwrap();
    assert_eq!(tok.vocab_size(), sp.vocab_size());
    let text = std::fs::read_to_string(data_dir().join("tokenizer_json_golden.json")).unwrap();
    let golden: Value = serde_json::from_str(&text).unwrap();
    let texts = records(&golden, "texts");
    assert!(texts.len() >= 40);
    let mut unlike_sentencepiece = Vec::new();
    for case in texts {
        let text = string(&case["text"]);
        assert_eq!(
            tok.encode(text, false).unwrap(),
            ids(&case["ids"]),
            "{text:?}"
        );
        assert_eq!(
            tok.encode(text, true).unwrap(),
            ids(&case["ids_with_bos"]),
            "{text:?} with <bos>"
        );
        if sp.encode(text, false).unwrap() != ids(&case["ids"]) {
            unlike_sentencepiece.push(text.to_string());
        }
    }
    // Only special-token text differs: Hugging Face makes "<eos>" the
    // token, sentencepiece spells it out.
    assert_eq!(unlike_sentencepiece, ["<bos> <eos> <pad> <unk> <s>"]);
    let cases = records(&golden, "pi05");
    assert!(cases.len() >= 10);
    for case in cases {
        let prompt = string(&case["prompt"]);
        let state = state_of(case);
        let max_len = case["max_len"].as_u64().unwrap() as usize;
        let got = tok.tokenize_pi05(prompt, &state, max_len).unwrap();
        let want: Vec<i64> = ids(&case["input_ids"]).into_iter().map(i64::from).collect();
        let mask: Vec<bool> = case["attention_mask"]
            .as_array()
            .unwrap()
            .iter()
            .map(|m| m.as_u64() == Some(1))
            .collect();
        assert_eq!(got.tokens, want, "{prompt:?}");
        assert_eq!(got.mask, mask, "{prompt:?}");
        // And the same tokens as openpi's SentencePiece route.
        assert_eq!(got, sp.tokenize_pi05(prompt, &state, max_len).unwrap());
    }
    // A decoded id past the vocabulary is an error, not a panic.
    assert!(tok.decode(&[tok.vocab_size() as u32]).is_err());
}

#[test]
fn a_file_that_is_not_a_tokenizer_json_is_refused_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("tokenizer.json");
    std::fs::write(&path, "{\"not\": \"a tokenizer\"}").unwrap();
    let err = PaligemmaTokenizer::from_file(&path)
        .unwrap_err()
        .to_string();
    assert!(err.contains("tokenizer.json"), "{err}");
    let no_bos = {
        let json = std::fs::read_to_string(data_dir().join("tiny_bpe.tokenizer.json")).unwrap();
        json.replace("\"<bos>\"", "\"<nobos>\"")
    };
    std::fs::write(&path, no_bos).unwrap();
    let err = PaligemmaTokenizer::from_file(&path)
        .unwrap_err()
        .to_string();
    assert!(err.contains("no <bos> token"), "{err}");
}
