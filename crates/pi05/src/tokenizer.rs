//! The PaliGemma SentencePiece tokenizer, in Rust, and pi0.5's prompt.
//!
//! openpi tokenizes pi0.5's prompt with the `sentencepiece` library and
//! `gs://big_vision/paligemma_tokenizer.model`, the Gemma tokenizer with
//! PaliGemma's `<loc….>`/`<seg…>` pieces added. This module reads that file
//! and encodes as `sentencepiece` does, without C++ and without the network:
//!
//! - [`SentencePiece`] loads a `.model` file (a serialized sentencepiece
//!   `ModelProto`) with a small protobuf wire-format reader, checks it the
//!   way sentencepiece's loader does, and encodes and decodes text with a
//!   **BPE** model, the kind PaliGemma's is. Encoding follows sentencepiece's
//!   `normalizer.cc`, `bpe_model.cc` and `sentencepiece_processor.cc`:
//!   whitespace escaped to `▁` (U+2581), the dummy prefix and the removal of
//!   extra whitespace as the normaliser spec says, USER_DEFINED pieces matched
//!   longest-first and never merged, then BPE: repeatedly merge the adjacent
//!   pair whose concatenation is a piece with the highest score (the leftmost
//!   on ties), split merged UNUSED pieces back, and spell characters outside
//!   the vocabulary as their UTF-8 bytes `<0xXX>` (byte fallback) or as
//!   `<unk>` (one `<unk>` for a run of them).
//! - [`PaligemmaTokenizer`] adds openpi's `PaligemmaTokenizer.tokenize`: the
//!   prompt cleaned, the state discretised into 256 bins with numpy's
//!   `digitize` semantics, the pi0.5 text
//!   `"Task: {prompt}, State: {bins};\nAction: "` (or pi0's prompt + `"\n"`),
//!   padded with 0 or truncated to a fixed length with a mask.
//!
//! - Or, from a Hugging Face `tokenizer.json` (what LeRobot's pi05 policy
//!   tokenises with: PaliGemma's, made by transformers' `GemmaConverter`),
//!   the same prompts through Hugging Face's own `tokenizers` crate, as
//!   LeRobot's `AutoTokenizer` runs it: `<bos>` first, padded with `<pad>`
//!   on the right. The one difference from the SentencePiece path is
//!   Hugging Face's: special-token text in a prompt (`"<eos>"`) is that
//!   token, where sentencepiece spells it out.
//!
//! What is refused, with an error saying so: UNIGRAM, WORD and CHAR models;
//! any normaliser or denormaliser with a precompiled character map (only
//! identity normalisation, the PaliGemma tokenizer's, is implemented: its
//! charsmap is empty); malformed protobuf; models sentencepiece itself would
//! refuse to load (no `<unk>`, duplicate pieces, missing byte pieces, ...);
//! a NaN in the state. `tests/data/tok/README.md` says how the golden data
//! that pin all of this to sentencepiece and numpy were made.

use std::cmp::Ordering;
use std::collections::{BinaryHeap, HashMap, HashSet};
use std::path::{Path, PathBuf};

/// The PaliGemma vocabulary: Gemma's 256 000 pieces, 1 024 `<locNNNN>` and
/// 128 `<segNNN>` pieces (the number of rows of PaliGemma's embedding).
pub const PALIGEMMA_VOCAB_SIZE: usize = 257_152;

/// sentencepiece's whitespace symbol, U+2581 LOWER ONE EIGHTH BLOCK.
const SPACE_SYMBOL: &str = "\u{2581}";

/// What sentencepiece shows for `<unk>` when the model names no surface.
const DEFAULT_UNK_SURFACE: &str = " \u{2047} ";

// ---------------------------------------------------------------------------
// Errors
// ---------------------------------------------------------------------------

/// Everything that can go wrong loading a model or tokenizing.
#[derive(Debug, thiserror::Error)]
pub enum TokenizerError {
    #[error("reading the SentencePiece model {path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    #[error(
        "not a SentencePiece model: {0}; expected a serialized sentencepiece ModelProto \
         (a `.model` file)"
    )]
    NotAModel(String),

    #[error("malformed SentencePiece model: at byte {offset}, expected {expected}")]
    Malformed { offset: usize, expected: String },

    #[error("invalid SentencePiece model: {0}")]
    InvalidModel(String),

    #[error("unsupported SentencePiece model: {0}")]
    Unsupported(String),

    #[error(
        "the model's self-test failed on {input:?}: sentencepiece gave {expected:?}, \
         this tokenizer {actual:?}"
    )]
    SelfTest {
        input: String,
        expected: String,
        actual: String,
    },

    #[error(
        "the text {text:?} contains the control piece {piece:?}, which sentencepiece cannot encode"
    )]
    ControlPieceInText { text: String, piece: String },

    #[error("the model has no control piece {piece:?} to use as BOS")]
    NoBos { piece: String },

    #[error("token id {id} is out of range: the vocabulary has {vocab_size} pieces")]
    IdOutOfRange { id: u32, vocab_size: usize },

    #[error(
        "state[{index}] is NaN: expected a normalised state in [-1, 1] \
         (numpy would silently put NaN in the last bin)"
    )]
    NanState { index: usize },
    #[error("the Hugging Face tokenizer {path}: {message}")]
    TokenizerJson { path: String, message: String },
}

type Result<T> = std::result::Result<T, TokenizerError>;

fn malformed(offset: usize, expected: impl Into<String>) -> TokenizerError {
    TokenizerError::Malformed {
        offset,
        expected: expected.into(),
    }
}

// ---------------------------------------------------------------------------
// Protobuf wire format (https://protobuf.dev/programming-guides/encoding/)
// ---------------------------------------------------------------------------

/// One field of a protobuf message, as read off the wire.
struct Field<'a> {
    number: u32,
    /// Where the field's key starts, counted from the start of the file.
    offset: usize,
    value: WireValue<'a>,
}

enum WireValue<'a> {
    Varint(u64),
    /// A 64-bit value (no field read here has one: skipped).
    Fixed64,
    /// Length-delimited: a string, bytes or an embedded message, with the
    /// file offset of its first byte.
    Len(&'a [u8], usize),
    Fixed32(u32),
}

impl WireValue<'_> {
    fn kind(&self) -> &'static str {
        match self {
            WireValue::Varint(_) => "a varint",
            WireValue::Fixed64 => "a 64-bit value",
            WireValue::Len(..) => "a length-delimited value",
            WireValue::Fixed32(_) => "a 32-bit value",
        }
    }
}

/// Reads the fields of one message, one after another. Offsets in errors
/// count from the start of the file.
struct WireReader<'a> {
    data: &'a [u8],
    pos: usize,
    base: usize,
}

impl<'a> WireReader<'a> {
    fn new(data: &'a [u8], base: usize) -> Self {
        Self { data, pos: 0, base }
    }

    fn offset(&self) -> usize {
        self.base + self.pos
    }

    fn varint(&mut self, what: &str) -> Result<u64> {
        let start = self.offset();
        let mut value = 0u64;
        for i in 0..10 {
            let Some(&byte) = self.data.get(self.pos) else {
                return Err(malformed(
                    start,
                    format!("{what} (a varint), found the end of the data"),
                ));
            };
            self.pos += 1;
            if i == 9 && byte > 1 {
                return Err(malformed(
                    start,
                    format!("{what} (a varint of at most 64 bits)"),
                ));
            }
            value |= u64::from(byte & 0x7f) << (7 * i);
            if byte & 0x80 == 0 {
                return Ok(value);
            }
        }
        Err(malformed(
            start,
            format!("{what} (a varint of at most 10 bytes)"),
        ))
    }

    fn take(&mut self, len: usize, what: &str) -> Result<&'a [u8]> {
        let start = self.offset();
        if self.data.len() - self.pos < len {
            return Err(malformed(
                start,
                format!(
                    "{len} bytes of {what}, found the end of the data after {}",
                    self.data.len() - self.pos
                ),
            ));
        }
        let bytes = &self.data[self.pos..self.pos + len];
        self.pos += len;
        Ok(bytes)
    }

    /// The next field, or `None` at the end of the message.
    fn next_field(&mut self) -> Result<Option<Field<'a>>> {
        if self.pos == self.data.len() {
            return Ok(None);
        }
        let offset = self.offset();
        let key = self.varint("a field key")?;
        let number = key >> 3;
        if number == 0 || number > (1 << 29) - 1 {
            return Err(malformed(
                offset,
                format!("a field number in 1..=536870911, found {number}"),
            ));
        }
        let number = number as u32;
        let value = match key & 7 {
            0 => WireValue::Varint(self.varint("a varint field")?),
            1 => {
                self.take(8, "a 64-bit field")?;
                WireValue::Fixed64
            }
            2 => {
                let len = self.varint("a length")?;
                let len = usize::try_from(len)
                    .map_err(|_| malformed(offset, "a length that fits in memory"))?;
                let start = self.offset();
                WireValue::Len(self.take(len, "a length-delimited field")?, start)
            }
            5 => {
                let b = self.take(4, "a 32-bit field")?;
                WireValue::Fixed32(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            }
            wire => {
                return Err(malformed(
                    offset,
                    format!(
                        "wire type 0, 1, 2 or 5 for field {number}, found {wire} \
                         (groups are not used by SentencePiece models)"
                    ),
                ))
            }
        };
        Ok(Some(Field {
            number,
            offset,
            value,
        }))
    }
}

impl<'a> Field<'a> {
    fn wrong_type(&self, name: &str, expected: &str) -> TokenizerError {
        malformed(
            self.offset,
            format!(
                "{name} (field {}) as {expected}, found {}",
                self.number,
                self.value.kind()
            ),
        )
    }

    fn varint(&self, name: &str) -> Result<u64> {
        match self.value {
            WireValue::Varint(v) => Ok(v),
            _ => Err(self.wrong_type(name, "a varint")),
        }
    }

    fn bool(&self, name: &str) -> Result<bool> {
        Ok(self.varint(name)? != 0)
    }

    /// An `int32` (and enums): the low 32 bits of the varint, as protobuf
    /// reads them (negative numbers are sent as 10-byte varints).
    fn int32(&self, name: &str) -> Result<i32> {
        Ok(self.varint(name)? as u32 as i32)
    }

    fn float(&self, name: &str) -> Result<f32> {
        match self.value {
            WireValue::Fixed32(v) => Ok(f32::from_bits(v)),
            _ => Err(self.wrong_type(name, "a 32-bit float")),
        }
    }

    /// Bytes (or an embedded message) and the file offset of their start.
    fn bytes(&self, name: &str) -> Result<(&'a [u8], usize)> {
        match self.value {
            WireValue::Len(b, start) => Ok((b, start)),
            _ => Err(self.wrong_type(name, "a length-delimited value")),
        }
    }

    fn string(&self, name: &str) -> Result<String> {
        let (bytes, start) = self.bytes(name)?;
        String::from_utf8(bytes.to_vec()).map_err(|e| {
            malformed(
                start + e.utf8_error().valid_up_to(),
                format!("{name} (field {}) as UTF-8 text", self.number),
            )
        })
    }
}

// ---------------------------------------------------------------------------
// The parts of sentencepiece's ModelProto that matter for encoding
// (src/sentencepiece_model.proto)
// ---------------------------------------------------------------------------

/// A piece's type (`ModelProto.SentencePiece.Type`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PieceType {
    /// An ordinary piece, learnt by the trainer.
    Normal,
    /// `<unk>`: exactly one per model.
    Unknown,
    /// `<bos>`, `<eos>`, `<pad>`...: never produced from text, decoded as "".
    Control,
    /// Matched in the text before BPE, longest first, and never merged.
    UserDefined,
    /// `<0xXX>`: the byte pieces of byte fallback.
    Byte,
    /// Known to the merges but never emitted: split back into its halves.
    Unused,
}

impl PieceType {
    fn from_proto(value: i32, offset: usize) -> Result<Self> {
        Ok(match value {
            1 => Self::Normal,
            2 => Self::Unknown,
            3 => Self::Control,
            4 => Self::UserDefined,
            5 => Self::Unused,
            6 => Self::Byte,
            other => {
                return Err(malformed(
                    offset,
                    format!(
                        "a piece type 1..=6 (NORMAL, UNKNOWN, CONTROL, USER_DEFINED, UNUSED, \
                         BYTE), found {other}"
                    ),
                ))
            }
        })
    }
}

/// The model's algorithm (`TrainerSpec.ModelType`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ModelType {
    Unigram,
    Bpe,
    Word,
    Char,
}

/// One vocabulary entry; its id is its index.
#[derive(Clone, Debug, PartialEq)]
pub struct Piece {
    pub piece: String,
    pub score: f32,
    pub kind: PieceType,
}

/// The trainer options that matter at encoding time (and a few for
/// information). Defaults are the proto's.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainerSpec {
    pub model_type: ModelType,
    pub vocab_size: i32,
    pub byte_fallback: bool,
    pub treat_whitespace_as_suffix: bool,
    /// Informational: it shapes training, not encoding.
    pub split_digits: bool,
    /// Informational: it shapes training, not encoding.
    pub allow_whitespace_only_pieces: bool,
    /// The ids the trainer was asked for. At run time sentencepiece (and
    /// this module) find `<unk>` by its type and BOS/EOS/PAD by their piece
    /// names instead; see [`SentencePiece::bos_id`].
    pub unk_id: i32,
    pub bos_id: i32,
    pub eos_id: i32,
    pub pad_id: i32,
    pub unk_piece: Option<String>,
    pub bos_piece: Option<String>,
    pub eos_piece: Option<String>,
    pub pad_piece: Option<String>,
    pub unk_surface: Option<String>,
}

impl Default for TrainerSpec {
    fn default() -> Self {
        Self {
            model_type: ModelType::Unigram,
            vocab_size: 8000,
            byte_fallback: false,
            treat_whitespace_as_suffix: false,
            split_digits: false,
            allow_whitespace_only_pieces: false,
            unk_id: 0,
            bos_id: 1,
            eos_id: 2,
            pad_id: -1,
            unk_piece: None,
            bos_piece: None,
            eos_piece: None,
            pad_piece: None,
            unk_surface: None,
        }
    }
}

impl TrainerSpec {
    /// Reads one occurrence of the message into `self` (protobuf merges
    /// repeated occurrences of an embedded message; the last scalar wins).
    fn merge_from(&mut self, data: &[u8], base: usize) -> Result<()> {
        let mut reader = WireReader::new(data, base);
        while let Some(f) = reader.next_field()? {
            match f.number {
                3 => {
                    self.model_type = match f.int32("trainer_spec.model_type")? {
                        1 => ModelType::Unigram,
                        2 => ModelType::Bpe,
                        3 => ModelType::Word,
                        4 => ModelType::Char,
                        other => {
                            return Err(malformed(
                                f.offset,
                                format!(
                                    "trainer_spec.model_type 1..=4 (UNIGRAM, BPE, WORD, CHAR), \
                                     found {other}"
                                ),
                            ))
                        }
                    }
                }
                4 => self.vocab_size = f.int32("trainer_spec.vocab_size")?,
                24 => {
                    self.treat_whitespace_as_suffix =
                        f.bool("trainer_spec.treat_whitespace_as_suffix")?
                }
                25 => self.split_digits = f.bool("trainer_spec.split_digits")?,
                26 => {
                    self.allow_whitespace_only_pieces =
                        f.bool("trainer_spec.allow_whitespace_only_pieces")?
                }
                35 => self.byte_fallback = f.bool("trainer_spec.byte_fallback")?,
                40 => self.unk_id = f.int32("trainer_spec.unk_id")?,
                41 => self.bos_id = f.int32("trainer_spec.bos_id")?,
                42 => self.eos_id = f.int32("trainer_spec.eos_id")?,
                43 => self.pad_id = f.int32("trainer_spec.pad_id")?,
                44 => self.unk_surface = Some(f.string("trainer_spec.unk_surface")?),
                45 => self.unk_piece = Some(f.string("trainer_spec.unk_piece")?),
                46 => self.bos_piece = Some(f.string("trainer_spec.bos_piece")?),
                47 => self.eos_piece = Some(f.string("trainer_spec.eos_piece")?),
                48 => self.pad_piece = Some(f.string("trainer_spec.pad_piece")?),
                _ => {} // training-only options
            }
        }
        Ok(())
    }
}

/// The normaliser options (`NormalizerSpec`). Defaults are the proto's.
#[derive(Clone, Debug, PartialEq)]
pub struct NormalizerSpec {
    /// "identity" for PaliGemma; informational (what counts is the charsmap).
    pub name: Option<String>,
    /// Length of the precompiled character map: must be 0 here.
    pub precompiled_charsmap_len: usize,
    pub add_dummy_prefix: bool,
    pub remove_extra_whitespaces: bool,
    pub escape_whitespaces: bool,
}

impl Default for NormalizerSpec {
    fn default() -> Self {
        Self {
            name: None,
            precompiled_charsmap_len: 0,
            add_dummy_prefix: true,
            remove_extra_whitespaces: true,
            escape_whitespaces: true,
        }
    }
}

impl NormalizerSpec {
    fn merge_from(&mut self, data: &[u8], base: usize, which: &str) -> Result<()> {
        let mut reader = WireReader::new(data, base);
        while let Some(f) = reader.next_field()? {
            match f.number {
                1 => self.name = Some(f.string(&format!("{which}.name"))?),
                2 => {
                    self.precompiled_charsmap_len =
                        f.bytes(&format!("{which}.precompiled_charsmap"))?.0.len()
                }
                3 => self.add_dummy_prefix = f.bool(&format!("{which}.add_dummy_prefix"))?,
                4 => {
                    self.remove_extra_whitespaces =
                        f.bool(&format!("{which}.remove_extra_whitespaces"))?
                }
                5 => self.escape_whitespaces = f.bool(&format!("{which}.escape_whitespaces"))?,
                _ => {} // normalization_rule_tsv (training only), extensions
            }
        }
        Ok(())
    }

    fn describe(&self) -> String {
        match &self.name {
            Some(name) => format!("{name:?}"),
            None => "unnamed".to_string(),
        }
    }
}

/// The decoded `ModelProto`, before validation.
#[derive(Default)]
struct ModelProto {
    pieces: Vec<Piece>,
    trainer: TrainerSpec,
    normalizer: NormalizerSpec,
    denormalizer: Option<NormalizerSpec>,
    /// Whether the trainer and normaliser specs were there at all.
    has_trainer: bool,
    has_normalizer: bool,
    /// `self_test_data.samples`: (input, expected pieces joined by spaces).
    self_test: Vec<(String, String)>,
}

impl ModelProto {
    fn parse(data: &[u8]) -> Result<Self> {
        let mut model = ModelProto::default();
        let mut reader = WireReader::new(data, 0);
        while let Some(f) = reader.next_field()? {
            match f.number {
                1 => {
                    let (bytes, start) = f.bytes("pieces")?;
                    model
                        .pieces
                        .push(parse_piece(bytes, start, model.pieces.len())?);
                }
                2 => {
                    let (bytes, start) = f.bytes("trainer_spec")?;
                    model.trainer.merge_from(bytes, start)?;
                    model.has_trainer = true;
                }
                3 => {
                    let (bytes, start) = f.bytes("normalizer_spec")?;
                    model
                        .normalizer
                        .merge_from(bytes, start, "normalizer_spec")?;
                    model.has_normalizer = true;
                }
                4 => {
                    let (bytes, start) = f.bytes("self_test_data")?;
                    parse_self_test(bytes, start, &mut model.self_test)?;
                }
                5 => {
                    let (bytes, start) = f.bytes("denormalizer_spec")?;
                    model
                        .denormalizer
                        .get_or_insert_with(NormalizerSpec::default)
                        .merge_from(bytes, start, "denormalizer_spec")?;
                }
                _ => {} // extensions
            }
        }
        Ok(model)
    }
}

fn parse_piece(data: &[u8], base: usize, index: usize) -> Result<Piece> {
    let mut piece = Piece {
        piece: String::new(),
        score: 0.0,
        kind: PieceType::Normal,
    };
    let mut reader = WireReader::new(data, base);
    while let Some(f) = reader.next_field()? {
        match f.number {
            1 => piece.piece = f.string(&format!("pieces[{index}].piece"))?,
            2 => piece.score = f.float(&format!("pieces[{index}].score"))?,
            3 => {
                piece.kind =
                    PieceType::from_proto(f.int32(&format!("pieces[{index}].type"))?, f.offset)?
            }
            _ => {}
        }
    }
    Ok(piece)
}

fn parse_self_test(data: &[u8], base: usize, samples: &mut Vec<(String, String)>) -> Result<()> {
    let mut reader = WireReader::new(data, base);
    while let Some(f) = reader.next_field()? {
        if f.number != 1 {
            continue;
        }
        let (bytes, start) = f.bytes("self_test_data.samples")?;
        let (mut input, mut expected) = (String::new(), String::new());
        let mut sample = WireReader::new(bytes, start);
        while let Some(g) = sample.next_field()? {
            match g.number {
                1 => input = g.string("self_test_data.samples.input")?,
                2 => expected = g.string("self_test_data.samples.expected")?,
                _ => {}
            }
        }
        samples.push((input, expected));
    }
    Ok(())
}

/// Tells a few common wrong files apart before parsing, for a clearer error.
fn sniff_wrong_format(data: &[u8]) -> Option<&'static str> {
    let first = data.iter().find(|b| !b.is_ascii_whitespace()).copied();
    if data.is_empty() {
        Some("the data are empty")
    } else if first == Some(b'{') || first == Some(b'[') {
        Some("the data look like JSON (a Hugging Face tokenizer.json?)")
    } else if data.starts_with(&[0x1f, 0x8b]) {
        Some("the data are gzip-compressed")
    } else if data.starts_with(b"PK\x03\x04") {
        Some("the data are a zip archive")
    } else {
        None
    }
}

/// The byte a `<0xXX>` piece stands for (sentencepiece's `PieceToByte`:
/// exactly this spelling, upper-case hex).
fn byte_of_piece(piece: &str) -> Option<u8> {
    let hex = piece.strip_prefix("<0x")?.strip_suffix('>')?;
    if hex.len() != 2
        || !hex
            .bytes()
            .all(|b| b.is_ascii_digit() || (b'A'..=b'F').contains(&b))
    {
        return None;
    }
    u8::from_str_radix(hex, 16).ok()
}

// ---------------------------------------------------------------------------
// The tokenizer
// ---------------------------------------------------------------------------

/// Refuses what sentencepiece would not load or this module does not
/// implement: no pieces, no specs, other model types, character maps.
fn check_supported(proto: &ModelProto) -> Result<()> {
    if proto.pieces.is_empty() {
        return Err(TokenizerError::NotAModel(
            "the data hold no pieces".to_string(),
        ));
    }
    // sentencepiece would fill in defaults, but every trained model has both
    // specs (the normaliser's comes last): without them the file is most
    // likely cut short.
    for (present, what) in [
        (proto.has_trainer, "trainer_spec (field 2)"),
        (proto.has_normalizer, "normalizer_spec (field 3)"),
    ] {
        if !present {
            return Err(TokenizerError::InvalidModel(format!(
                "no {what}: the file is truncated or was not written by sentencepiece's trainer"
            )));
        }
    }
    if proto.trainer.model_type != ModelType::Bpe {
        return Err(TokenizerError::Unsupported(format!(
            "model_type {:?}: only BPE models (such as PaliGemma's) are implemented",
            proto.trainer.model_type
        )));
    }
    let normalizer = &proto.normalizer;
    if normalizer.precompiled_charsmap_len > 0 {
        return Err(TokenizerError::Unsupported(format!(
            "the {} normaliser has a precompiled character map ({} bytes): only identity \
             normalisation (no charsmap, as in PaliGemma's tokenizer) is implemented",
            normalizer.describe(),
            normalizer.precompiled_charsmap_len
        )));
    }
    if let Some(denormalizer) = proto
        .denormalizer
        .as_ref()
        .filter(|d| d.precompiled_charsmap_len > 0)
    {
        return Err(TokenizerError::Unsupported(format!(
            "the {} denormaliser has a precompiled character map: decoding with one is not \
             implemented",
            denormalizer.describe()
        )));
    }
    Ok(())
}

/// The lookup tables over the pieces, built with the checks of
/// sentencepiece's `ModelInterface::InitializePieces`.
struct PieceIndex {
    normal: HashMap<String, u32>,
    reserved: HashMap<String, u32>,
    user_defined: UserDefined,
    byte_values: HashMap<u32, u8>,
    unk_id: u32,
}

impl PieceIndex {
    fn build(pieces: &[Piece], byte_fallback: bool) -> Result<Self> {
        let invalid = |msg: String| TokenizerError::InvalidModel(msg);
        let mut normal = HashMap::new();
        let mut reserved = HashMap::new();
        let mut user_defined = UserDefined::default();
        let mut byte_values = HashMap::new();
        let mut bytes_seen = [false; 256];
        let mut unk_id = None;
        for (i, p) in pieces.iter().enumerate() {
            let id = u32::try_from(i).map_err(|_| invalid("more than 2^32 pieces".into()))?;
            if p.piece.is_empty() {
                return Err(invalid(format!("piece {id} is empty")));
            }
            let map = match p.kind {
                PieceType::Normal | PieceType::UserDefined | PieceType::Unused => &mut normal,
                PieceType::Unknown | PieceType::Control | PieceType::Byte => &mut reserved,
            };
            if let Some(first) = map.insert(p.piece.clone(), id) {
                return Err(invalid(format!(
                    "piece {:?} is defined twice (ids {first} and {id})",
                    p.piece
                )));
            }
            match p.kind {
                PieceType::UserDefined => user_defined.insert(&p.piece),
                PieceType::Unknown => {
                    if let Some(first) = unk_id.replace(id) {
                        return Err(invalid(format!(
                            "two UNKNOWN pieces (ids {first} and {id}): expected exactly one"
                        )));
                    }
                }
                PieceType::Byte => {
                    if !byte_fallback {
                        return Err(invalid(format!(
                            "byte piece {:?} found although byte_fallback is false",
                            p.piece
                        )));
                    }
                    let byte = byte_of_piece(&p.piece).ok_or_else(|| {
                        invalid(format!(
                            "byte piece {:?} is not of the form <0xXX>",
                            p.piece
                        ))
                    })?;
                    bytes_seen[usize::from(byte)] = true;
                    byte_values.insert(id, byte);
                }
                PieceType::Normal | PieceType::Control | PieceType::Unused => {}
            }
        }
        let unk_id = unk_id.ok_or_else(|| invalid("no UNKNOWN (<unk>) piece".into()))?;
        if byte_fallback {
            if let Some(missing) = bytes_seen.iter().position(|seen| !seen) {
                return Err(invalid(format!(
                    "byte_fallback is true but there is no byte piece <0x{missing:02X}> \
                     (expected all 256)"
                )));
            }
        }
        Ok(Self {
            normal,
            reserved,
            user_defined,
            byte_values,
            unk_id,
        })
    }
}

/// USER_DEFINED pieces, matched longest-first at a position (sentencepiece's
/// `PrefixMatcher`).
struct UserDefined {
    pieces: HashSet<String>,
    /// The longest piece's length in bytes.
    max_len: usize,
    /// Which bytes some piece starts with (a quick first test).
    first_bytes: [bool; 256],
}

impl Default for UserDefined {
    fn default() -> Self {
        Self {
            pieces: HashSet::new(),
            max_len: 0,
            first_bytes: [false; 256],
        }
    }
}

impl UserDefined {
    fn insert(&mut self, piece: &str) {
        self.max_len = self.max_len.max(piece.len());
        if let Some(&b) = piece.as_bytes().first() {
            self.first_bytes[usize::from(b)] = true;
        }
        self.pieces.insert(piece.to_string());
    }

    /// The byte length of the longest user-defined piece `text` starts with.
    fn longest_prefix(&self, text: &str) -> Option<usize> {
        let &first = text.as_bytes().first()?;
        if !self.first_bytes[usize::from(first)] {
            return None;
        }
        (1..=self.max_len.min(text.len()))
            .rev()
            .filter(|&n| text.is_char_boundary(n))
            .find(|&n| self.pieces.contains(&text[..n]))
    }

    /// The length of the user-defined piece at the start of `text`, else of
    /// its first character, and whether it was a user-defined piece.
    fn next_unit(&self, text: &str) -> (usize, bool) {
        match self.longest_prefix(text) {
            Some(n) => (n, true),
            None => (text.chars().next().map_or(0, char::len_utf8), false),
        }
    }
}

/// A SentencePiece BPE model, loaded from its `.model` file.
pub struct SentencePiece {
    pieces: Vec<Piece>,
    /// NORMAL, USER_DEFINED and UNUSED pieces: the ones merges may produce.
    normal: HashMap<String, u32>,
    /// CONTROL, UNKNOWN and BYTE pieces: looked up first.
    reserved: HashMap<String, u32>,
    user_defined: UserDefined,
    /// The value of each BYTE piece, by id.
    byte_values: HashMap<u32, u8>,
    unk_id: u32,
    unk_surface: String,
    trainer: TrainerSpec,
    normalizer: NormalizerSpec,
}

impl std::fmt::Debug for SentencePiece {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SentencePiece")
            .field("vocab_size", &self.pieces.len())
            .field("trainer", &self.trainer)
            .field("normalizer", &self.normalizer)
            .finish_non_exhaustive()
    }
}

impl SentencePiece {
    /// Loads a `.model` file.
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let data = std::fs::read(path).map_err(|source| TokenizerError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_bytes(&data)
    }

    /// Loads a serialized `ModelProto`, checking it as sentencepiece's
    /// loader does, and refusing what this module does not implement.
    pub fn from_bytes(data: &[u8]) -> Result<Self> {
        if let Some(why) = sniff_wrong_format(data) {
            return Err(TokenizerError::NotAModel(why.to_string()));
        }
        let proto = ModelProto::parse(data)?;
        check_supported(&proto)?;
        let index = PieceIndex::build(&proto.pieces, proto.trainer.byte_fallback)?;
        let model = SentencePiece {
            pieces: proto.pieces,
            normal: index.normal,
            reserved: index.reserved,
            user_defined: index.user_defined,
            byte_values: index.byte_values,
            unk_id: index.unk_id,
            unk_surface: proto
                .trainer
                .unk_surface
                .clone()
                .unwrap_or_else(|| DEFAULT_UNK_SURFACE.to_string()),
            trainer: proto.trainer,
            normalizer: proto.normalizer,
        };
        model.self_test(&proto.self_test)?;
        Ok(model)
    }

    /// sentencepiece runs the self-test samples a model carries on load:
    /// each input's pieces, joined by spaces, must be the expected string.
    fn self_test(&self, samples: &[(String, String)]) -> Result<()> {
        for (input, expected) in samples {
            let pieces: Vec<String> = self
                .encode_pieces(input)?
                .into_iter()
                .map(|(p, _)| p)
                .collect();
            let actual = pieces.join(" ");
            if &actual != expected {
                return Err(TokenizerError::SelfTest {
                    input: input.clone(),
                    expected: expected.clone(),
                    actual,
                });
            }
        }
        Ok(())
    }

    /// The number of pieces (ids are `0..vocab_size`).
    pub fn vocab_size(&self) -> usize {
        self.pieces.len()
    }

    /// All pieces, by id.
    pub fn pieces(&self) -> &[Piece] {
        &self.pieces
    }

    pub fn trainer_spec(&self) -> &TrainerSpec {
        &self.trainer
    }

    pub fn normalizer_spec(&self) -> &NormalizerSpec {
        &self.normalizer
    }

    /// The piece with this id.
    pub fn id_to_piece(&self, id: u32) -> Option<&str> {
        self.pieces.get(id as usize).map(|p| p.piece.as_str())
    }

    /// The id of a piece, `<unk>`'s for a string that is none (CONTROL,
    /// UNKNOWN and BYTE pieces first, as sentencepiece's `PieceToId`).
    pub fn piece_to_id(&self, piece: &str) -> u32 {
        self.reserved
            .get(piece)
            .or_else(|| self.normal.get(piece))
            .copied()
            .unwrap_or(self.unk_id)
    }

    fn kind(&self, id: u32) -> PieceType {
        self.pieces[id as usize].kind
    }

    /// The UNKNOWN piece's id.
    pub fn unk_id(&self) -> u32 {
        self.unk_id
    }

    /// BOS as sentencepiece's `bos_id()` finds it: the id of the piece named
    /// `trainer_spec.bos_piece` (default `<s>`) if that is a CONTROL piece.
    /// PaliGemma's is `<bos>`, id 2.
    pub fn bos_id(&self) -> Option<u32> {
        self.control_id(self.trainer.bos_piece.as_deref(), "<s>")
    }

    /// EOS likewise (`eos_piece`, default `</s>`). PaliGemma's: `<eos>`, 1.
    pub fn eos_id(&self) -> Option<u32> {
        self.control_id(self.trainer.eos_piece.as_deref(), "</s>")
    }

    /// PAD likewise (`pad_piece`, default `<pad>`). PaliGemma's: `<pad>`, 0.
    pub fn pad_id(&self) -> Option<u32> {
        self.control_id(self.trainer.pad_piece.as_deref(), "<pad>")
    }

    fn control_id(&self, name: Option<&str>, default: &str) -> Option<u32> {
        let id = self.piece_to_id(special_name(name, default));
        (self.kind(id) == PieceType::Control).then_some(id)
    }

    /// Encodes text to ids, with BOS first if `add_bos` (sentencepiece's
    /// `encode(text, add_bos=add_bos)`).
    pub fn encode(&self, text: &str, add_bos: bool) -> Result<Vec<u32>> {
        let mut ids = Vec::new();
        if add_bos {
            let bos = self.bos_id().ok_or_else(|| TokenizerError::NoBos {
                piece: special_name(self.trainer.bos_piece.as_deref(), "<s>").to_string(),
            })?;
            ids.push(bos);
        }
        ids.extend(self.encode_pieces(text)?.into_iter().map(|(_, id)| id));
        Ok(ids)
    }

    /// Encodes text to (piece, id) pairs, as sentencepiece's
    /// `encode(text, out_type=str)` and `encode(text)` together.
    pub fn encode_pieces(&self, text: &str) -> Result<Vec<(String, u32)>> {
        let normalized = self.normalize(text);
        let mut out: Vec<(String, u32)> = Vec::new();
        let mut prev_unknown = false;
        for (piece, id) in self.bpe(&normalized) {
            let kind = self.kind(id);
            if kind == PieceType::Control {
                // sentencepiece gives a control piece no surface, consumes
                // nothing for it and then fails its final check.
                return Err(TokenizerError::ControlPieceInText {
                    text: text.to_string(),
                    piece: piece.to_string(),
                });
            }
            let unknown = kind == PieceType::Unknown;
            if unknown && self.trainer.byte_fallback {
                for byte in piece.bytes() {
                    let name = format!("<0x{byte:02X}>");
                    let byte_id = self.piece_to_id(&name);
                    out.push((name, byte_id));
                }
            } else if unknown && prev_unknown {
                // A run of unknown characters becomes one <unk>.
                if let Some(last) = out.last_mut() {
                    last.0.push_str(piece);
                }
            } else {
                out.push((piece.to_string(), id));
            }
            prev_unknown = unknown;
        }
        Ok(out)
    }

    /// sentencepiece's `Normalizer::Normalize` without a character map:
    /// leading, trailing and repeated spaces dropped if
    /// `remove_extra_whitespaces`, the dummy prefix (or suffix) added if
    /// `add_dummy_prefix`, spaces turned into `▁` if `escape_whitespaces`.
    /// User-defined pieces pass as units (they matter only for the space
    /// handling).
    fn normalize(&self, text: &str) -> String {
        let spec = &self.normalizer;
        let suffix = self.trainer.treat_whitespace_as_suffix;
        let space = if spec.escape_whitespaces {
            SPACE_SYMBOL
        } else {
            " "
        };
        let mut out = String::with_capacity(text.len() * 3);
        let mut rest = text;

        if spec.remove_extra_whitespaces {
            while !rest.is_empty() {
                let (n, _) = self.user_defined.next_unit(rest);
                if &rest[..n] != " " {
                    break;
                }
                rest = &rest[n..];
            }
        }
        if rest.is_empty() {
            return out;
        }

        if spec.add_dummy_prefix && !suffix {
            out.push_str(space);
        }
        let mut prev_is_space = spec.remove_extra_whitespaces;
        while !rest.is_empty() {
            let (n, _) = self.user_defined.next_unit(rest);
            let mut unit = &rest[..n];
            if prev_is_space {
                unit = unit.trim_start_matches(' ');
            }
            if !unit.is_empty() {
                for c in unit.chars() {
                    if c == ' ' {
                        out.push_str(space);
                    } else {
                        out.push(c);
                    }
                }
                prev_is_space = unit.ends_with(' ');
            }
            rest = &rest[n..];
            if !spec.remove_extra_whitespaces {
                prev_is_space = false;
            }
        }
        if spec.remove_extra_whitespaces {
            while out.ends_with(space) {
                out.truncate(out.len() - space.len());
            }
        }
        if spec.add_dummy_prefix && suffix {
            out.push_str(space);
        }
        out
    }

    /// sentencepiece's `bpe::Model::Encode` on normalised text: (piece, id)
    /// pairs whose pieces concatenate to `text`.
    fn bpe<'t>(&self, text: &'t str) -> Vec<(&'t str, u32)> {
        let mut merger = Merger {
            model: self,
            text,
            symbols: Vec::new(),
            agenda: BinaryHeap::new(),
            unused_splits: HashMap::new(),
        };

        // One symbol per user-defined piece (frozen) or character.
        let mut start = 0;
        while start < text.len() {
            let (len, frozen) = self.user_defined.next_unit(&text[start..]);
            let index = merger.symbols.len();
            merger.symbols.push(Symbol {
                start,
                len,
                prev: index.checked_sub(1),
                next: (start + len < text.len()).then_some(index + 1),
                frozen,
            });
            start += len;
        }
        if merger.symbols.is_empty() {
            return Vec::new();
        }
        for right in 1..merger.symbols.len() {
            merger.consider(Some(right - 1), Some(right));
        }

        // Merge the best pair until none is left.
        while let Some(top) = merger.agenda.pop() {
            let (left, right) = (&merger.symbols[top.left], &merger.symbols[top.right]);
            if left.len == 0 || right.len == 0 || left.len + right.len != top.len {
                continue; // stale: one side has been merged since
            }
            let right_next = right.next;
            merger.symbols[top.left].len += merger.symbols[top.right].len;
            merger.symbols[top.left].next = right_next;
            if let Some(next) = right_next {
                merger.symbols[next].prev = Some(top.left);
            }
            merger.symbols[top.right].len = 0;
            merger.consider(merger.symbols[top.left].prev, Some(top.left));
            merger.consider(Some(top.left), merger.symbols[top.left].next);
        }

        // Read the symbols off in order, splitting UNUSED pieces back.
        let mut out = Vec::new();
        let mut index = Some(0);
        while let Some(i) = index {
            let s = &merger.symbols[i];
            merger.resegment(&text[s.start..s.start + s.len], &mut out);
            index = s.next;
        }
        out
    }

    /// Decodes ids to text as sentencepiece's `decode(ids)`: control pieces
    /// vanish, `▁` becomes a space, runs of byte pieces become their UTF-8
    /// text (U+FFFD for each byte that is not part of a valid character),
    /// `<unk>` shows as the model's unk surface (default " ⁇ "), and the
    /// first `▁` goes if the normaliser adds a dummy prefix or removes extra
    /// whitespace.
    pub fn decode(&self, ids: &[u32]) -> Result<String> {
        let mut pieces = Vec::with_capacity(ids.len());
        for &id in ids {
            let piece = self.id_to_piece(id).ok_or(TokenizerError::IdOutOfRange {
                id,
                vocab_size: self.pieces.len(),
            })?;
            pieces.push(piece);
        }

        let mut text = String::new();
        let mut bytes = Vec::new();
        let mut at_start = true; // whether a leading `▁` may still be dropped
        let mut dropped_start_space = false;
        for piece in pieces {
            // sentencepiece looks each piece up again by name.
            let id = self.piece_to_id(piece);
            if let Some(&byte) = self.byte_values.get(&id) {
                bytes.push(byte);
                continue;
            }
            push_utf8_lossy(&bytes, &mut text);
            bytes.clear();
            if dropped_start_space || !text.is_empty() {
                at_start = false;
            }
            let (decoded, dropped) = self.decode_piece(piece, id, at_start);
            dropped_start_space = dropped;
            text.push_str(&decoded);
        }
        push_utf8_lossy(&bytes, &mut text);
        Ok(text)
    }

    /// One non-byte piece's text, and whether a leading `▁` was dropped as
    /// the dummy prefix.
    fn decode_piece(&self, piece: &str, id: u32, at_start: bool) -> (String, bool) {
        match self.kind(id) {
            PieceType::Control => return (String::new(), false),
            PieceType::Unknown if self.pieces[id as usize].piece == piece => {
                return (self.unk_surface.clone(), false);
            }
            PieceType::Unknown => return (piece.to_string(), false),
            _ => {}
        }
        let spec = &self.normalizer;
        let mut piece = piece;
        let mut dropped = false;
        if at_start && (spec.add_dummy_prefix || spec.remove_extra_whitespaces) {
            if let Some(rest) = piece.strip_prefix(SPACE_SYMBOL) {
                piece = rest;
                // Removing extra whitespace drops every leading `▁`, so it
                // does not count as the one dummy prefix.
                dropped = !spec.remove_extra_whitespaces;
            }
        }
        (piece.replace(SPACE_SYMBOL, " "), dropped)
    }
}

/// `name` unless it is missing or empty (sentencepiece's `RETURN_PIECE`).
fn special_name<'a>(name: Option<&'a str>, default: &'a str) -> &'a str {
    name.filter(|n| !n.is_empty()).unwrap_or(default)
}

/// A symbol of the BPE segmentation: a span of the normalised text, linked
/// to its neighbours. Merged-away symbols have `len == 0`.
struct Symbol {
    start: usize,
    len: usize,
    prev: Option<usize>,
    next: Option<usize>,
    /// A user-defined piece: never merged.
    frozen: bool,
}

/// A possible merge of two adjacent symbols.
struct Candidate {
    score: f32,
    left: usize,
    right: usize,
    /// The merged piece's length when it was proposed (to spot stale ones).
    len: usize,
}

/// Best first: the higher score, then the leftmost (as sentencepiece's
/// comparator: scores compared with `<`, so -0.0 ties with 0.0).
impl Ord for Candidate {
    fn cmp(&self, other: &Self) -> Ordering {
        let by_score = if self.score < other.score {
            Ordering::Less
        } else if self.score > other.score {
            Ordering::Greater
        } else {
            Ordering::Equal
        };
        by_score.then_with(|| other.left.cmp(&self.left))
    }
}

impl PartialOrd for Candidate {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

impl PartialEq for Candidate {
    fn eq(&self, other: &Self) -> bool {
        self.cmp(other) == Ordering::Equal
    }
}

impl Eq for Candidate {}

/// The state of one BPE segmentation.
struct Merger<'m, 't> {
    model: &'m SentencePiece,
    text: &'t str,
    symbols: Vec<Symbol>,
    agenda: BinaryHeap<Candidate>,
    /// For merged UNUSED pieces: the two halves they were last made of.
    unused_splits: HashMap<&'t str, (&'t str, &'t str)>,
}

impl<'t> Merger<'_, 't> {
    fn span(&self, i: usize) -> &'t str {
        let s = &self.symbols[i];
        &self.text[s.start..s.start + s.len]
    }

    /// Proposes merging `left` and `right` if their concatenation is a piece
    /// (NORMAL, USER_DEFINED or UNUSED) and neither is frozen.
    fn consider(&mut self, left: Option<usize>, right: Option<usize>) {
        let (Some(left), Some(right)) = (left, right) else {
            return;
        };
        let (l, r) = (&self.symbols[left], &self.symbols[right]);
        if l.frozen || r.frozen {
            return;
        }
        let merged = &self.text[l.start..l.start + l.len + r.len];
        let Some(&id) = self.model.normal.get(merged) else {
            return;
        };
        let piece = &self.model.pieces[id as usize];
        self.agenda.push(Candidate {
            score: piece.score,
            left,
            right,
            len: merged.len(),
        });
        if piece.kind == PieceType::Unused {
            let halves = (self.span(left), self.span(right));
            self.unused_splits.insert(merged, halves);
        }
    }

    /// Emits a final symbol, splitting UNUSED pieces into the halves they
    /// were merged from (recursively).
    fn resegment(&self, piece: &'t str, out: &mut Vec<(&'t str, u32)>) {
        let id = self.model.piece_to_id(piece);
        if self.model.kind(id) == PieceType::Unused {
            if let Some(&(left, right)) = self.unused_splits.get(piece) {
                self.resegment(left, out);
                self.resegment(right, out);
                return;
            }
        }
        out.push((piece, id));
    }
}

/// Appends bytes as text the way sentencepiece's decoder does: each valid
/// UTF-8 character as itself, each other byte as U+FFFD.
fn push_utf8_lossy(bytes: &[u8], out: &mut String) {
    let mut i = 0;
    while i < bytes.len() {
        let want = match bytes[i] {
            0x00..=0x7f => 1,
            0xc0..=0xdf => 2,
            0xe0..=0xef => 3,
            0xf0..=0xf7 => 4,
            _ => 0,
        };
        let char_text = bytes
            .get(i..i + want)
            .filter(|_| want > 0)
            .and_then(|b| std::str::from_utf8(b).ok());
        match char_text {
            Some(s) => {
                out.push_str(s);
                i += want;
            }
            None => {
                out.push('\u{FFFD}');
                i += 1;
            }
        }
    }
}

// ---------------------------------------------------------------------------
// pi0.5's prompt (openpi's PaligemmaTokenizer)
// ---------------------------------------------------------------------------

/// A prompt as the model takes it: `max_len` token ids (padded with 0), the
/// mask of real tokens, and whether tokens were cut off (openpi logs a
/// warning then; callers should too).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Tokenized {
    pub tokens: Vec<i64>,
    pub mask: Vec<bool>,
    pub truncated: bool,
}

/// Gemma's BOS token, which a `tokenizer.json`'s encodings start with.
const BOS_PIECE: &str = "<bos>";

/// Where the PaliGemma vocabulary comes from.
#[derive(Debug)]
enum Backend {
    /// openpi's `paligemma_tokenizer.model`, encoded by [`SentencePiece`].
    SentencePiece(Box<SentencePiece>),
    /// LeRobot's `tokenizer.json`, encoded by Hugging Face's `tokenizers`.
    HuggingFace {
        tokenizer: Box<tokenizers::Tokenizer>,
        bos: u32,
        what: String,
    },
}

/// The PaliGemma tokenizer with openpi's prompt formats.
#[derive(Debug)]
pub struct PaligemmaTokenizer {
    backend: Backend,
}

impl PaligemmaTokenizer {
    /// Loads `paligemma_tokenizer.model` (or any SentencePiece BPE model),
    /// or, for a path ending in `.json`, a Hugging Face `tokenizer.json`
    /// (LeRobot's).
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        if path.extension().is_some_and(|e| e == "json") {
            let what = path.display().to_string();
            let tokenizer = tokenizers::Tokenizer::from_file(path).map_err(|e| {
                TokenizerError::TokenizerJson {
                    path: what.clone(),
                    message: format!("{e}; expected a Hugging Face tokenizer.json"),
                }
            })?;
            return Self::from_hugging_face(tokenizer, what);
        }
        Ok(Self {
            backend: Backend::SentencePiece(Box::new(SentencePiece::from_file(path)?)),
        })
    }

    pub fn from_bytes(data: &[u8]) -> Result<Self> {
        Ok(Self {
            backend: Backend::SentencePiece(Box::new(SentencePiece::from_bytes(data)?)),
        })
    }

    fn from_hugging_face(tokenizer: tokenizers::Tokenizer, what: String) -> Result<Self> {
        let bos =
            tokenizer
                .token_to_id(BOS_PIECE)
                .ok_or_else(|| TokenizerError::TokenizerJson {
                    path: what.clone(),
                    message: format!("no {BOS_PIECE} token (not a Gemma/PaliGemma tokenizer)"),
                })?;
        Ok(Self {
            backend: Backend::HuggingFace {
                tokenizer: Box::new(tokenizer),
                bos,
                what,
            },
        })
    }

    /// The underlying SentencePiece model (`None` for a `tokenizer.json`).
    pub fn sentencepiece(&self) -> Option<&SentencePiece> {
        match &self.backend {
            Backend::SentencePiece(sp) => Some(sp),
            Backend::HuggingFace { .. } => None,
        }
    }

    /// The number of pieces ([`PALIGEMMA_VOCAB_SIZE`] for PaliGemma's).
    pub fn vocab_size(&self) -> usize {
        match &self.backend {
            Backend::SentencePiece(sp) => sp.vocab_size(),
            Backend::HuggingFace { tokenizer, .. } => tokenizer.get_vocab_size(true),
        }
    }

    fn hf_error(what: &str, e: impl std::fmt::Display) -> TokenizerError {
        TokenizerError::TokenizerJson {
            path: what.to_string(),
            message: e.to_string(),
        }
    }

    /// See [`SentencePiece::encode`]; a `tokenizer.json` encodes without
    /// its post-processor and puts `<bos>` first when asked.
    pub fn encode(&self, text: &str, add_bos: bool) -> Result<Vec<u32>> {
        match &self.backend {
            Backend::SentencePiece(sp) => sp.encode(text, add_bos),
            Backend::HuggingFace {
                tokenizer,
                bos,
                what,
            } => {
                let enc = tokenizer
                    .encode(text, false)
                    .map_err(|e| Self::hf_error(what, e))?;
                let mut ids = Vec::with_capacity(enc.len() + 1);
                if add_bos {
                    ids.push(*bos);
                }
                ids.extend_from_slice(enc.get_ids());
                Ok(ids)
            }
        }
    }

    /// See [`SentencePiece::decode`].
    pub fn decode(&self, ids: &[u32]) -> Result<String> {
        match &self.backend {
            Backend::SentencePiece(sp) => sp.decode(ids),
            Backend::HuggingFace {
                tokenizer, what, ..
            } => {
                let vocab = tokenizer.get_vocab_size(true);
                if let Some(&id) = ids.iter().find(|&&id| id as usize >= vocab) {
                    return Err(TokenizerError::IdOutOfRange {
                        id,
                        vocab_size: vocab,
                    });
                }
                tokenizer
                    .decode(ids, false)
                    .map_err(|e| Self::hf_error(what, e))
            }
        }
    }

    /// pi0.5's prompt: `"Task: {cleaned prompt}, State: {bins};\nAction: "`
    /// encoded with BOS, padded or truncated to `max_len`. `state` is the
    /// robot state as openpi hands it to `TokenizePrompt`: normalised
    /// (quantile normalisation maps it to about [-1, 1]), not yet padded to
    /// the action dimension. Values outside [-1, 1] land in bins -1 and 255
    /// as in openpi; NaN is an error.
    pub fn tokenize_pi05(&self, prompt: &str, state: &[f32], max_len: usize) -> Result<Tokenized> {
        let text = pi05_prompt(prompt, state)?;
        Ok(pad_or_truncate(self.encode(&text, true)?, max_len))
    }

    /// pi0's prompt: the cleaned prompt encoded with BOS, then `"\n"`
    /// encoded on its own (the "start of answer" token), padded or truncated
    /// to `max_len`.
    pub fn tokenize_pi0(&self, prompt: &str, max_len: usize) -> Result<Tokenized> {
        let mut ids = self.encode(&clean_prompt(prompt), true)?;
        ids.extend(self.encode("\n", false)?);
        Ok(pad_or_truncate(ids, max_len))
    }
}

/// openpi's prompt cleaning: Python's `prompt.strip()`, then every `_` and
/// `\n` replaced by a space.
pub fn clean_prompt(prompt: &str) -> String {
    prompt
        .trim_matches(is_python_whitespace)
        .replace(['_', '\n'], " ")
}

/// What Python's `str.strip()` strips: `str.isspace()` characters (Unicode
/// category Zs or bidirectional class WS, B or S). That is Rust's
/// `char::is_whitespace` plus the four information separators U+001C..U+001F.
fn is_python_whitespace(c: char) -> bool {
    matches!(
        c,
        '\u{9}'..='\u{d}'
            | '\u{1c}'..='\u{20}'
            | '\u{85}'
            | '\u{a0}'
            | '\u{1680}'
            | '\u{2000}'..='\u{200a}'
            | '\u{2028}'
            | '\u{2029}'
            | '\u{202f}'
            | '\u{205f}'
            | '\u{3000}'
    )
}

/// The state's 256 bins as openpi computes them:
/// `np.digitize(state, bins=np.linspace(-1, 1, 257)[:-1]) - 1`.
///
/// The bin edges are `-1 + i/128` for `i` in `0..256` (numpy's linspace
/// values, exact in binary). digitize returns how many edges are `<= x`, so
/// the result is -1 below -1, 0 for [-1, -1 + 1/128), ..., 255 from
/// `1 - 1/128` up (including 1, values above 1 and +inf). Each f32 compares
/// exactly as the f64 numpy promotes it to. NaN is refused (numpy would give
/// 255).
pub fn discretize_state(state: &[f32]) -> Result<Vec<i32>> {
    const STEP: f64 = 2.0 / 256.0;
    state
        .iter()
        .enumerate()
        .map(|(index, &x)| {
            if x.is_nan() {
                return Err(TokenizerError::NanState { index });
            }
            let x = f64::from(x);
            let edges_at_or_below = (0..256)
                .filter(|&i| -1.0 + f64::from(i) * STEP <= x)
                .count();
            Ok(edges_at_or_below as i32 - 1)
        })
        .collect()
}

/// The text pi0.5 tokenizes: `"Task: {cleaned}, State: {bins};\nAction: "`.
pub fn pi05_prompt(prompt: &str, state: &[f32]) -> Result<String> {
    let bins = discretize_state(state)?
        .iter()
        .map(i32::to_string)
        .collect::<Vec<_>>()
        .join(" ");
    Ok(format!(
        "Task: {}, State: {bins};\nAction: ",
        clean_prompt(prompt)
    ))
}

/// openpi's fixed length: pad with 0 (mask false) or keep the first
/// `max_len` tokens.
fn pad_or_truncate(ids: Vec<u32>, max_len: usize) -> Tokenized {
    let n = ids.len();
    let mut tokens: Vec<i64> = ids.into_iter().take(max_len).map(i64::from).collect();
    let mut mask = vec![true; tokens.len()];
    tokens.resize(max_len, 0);
    mask.resize(max_len, false);
    Tokenized {
        tokens,
        mask,
        truncated: n > max_len,
    }
}
