//! The bridge protocol, both directions, in one place (the Python half is
//! `python/expo_gym_bridge.py`; docs/gym-bridge.md describes it).
//!
//! Every message is `u32 LE header length | JSON header | blobs`. The header
//! lists its blobs (`name`, `dtype`, `shape`) and the raw bytes follow in
//! that order: images as `uint8` HxWx3, float arrays as little-endian
//! `float32`. Numbers that are arrays never travel as JSON.

use std::io::{self, Read, Write};

use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

/// Sent in `make`; the Python side refuses any other.
pub const PROTOCOL_VERSION: u32 = 1;
/// A longer header means the stream is broken (or not ours).
pub const MAX_HEADER_BYTES: usize = 1 << 20;
/// The most blob bytes one message may carry (a 224x224 image is 150 KB).
pub const MAX_BLOB_BYTES: usize = 1 << 30;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Dtype {
    Uint8,
    Float32,
}

impl Dtype {
    pub fn size(self) -> usize {
        match self {
            Dtype::Uint8 => 1,
            Dtype::Float32 => 4,
        }
    }
}

/// One blob as a header lists it; also how the spec names an observation key.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct BlobMeta {
    pub name: String,
    pub dtype: Dtype,
    pub shape: Vec<usize>,
}

impl BlobMeta {
    /// Number of values, `None` if the shape overflows.
    pub fn elements(&self) -> Option<usize> {
        self.shape.iter().try_fold(1usize, |n, &s| n.checked_mul(s))
    }

    pub fn nbytes(&self) -> Option<usize> {
        self.elements()?.checked_mul(self.dtype.size())
    }
}

impl std::fmt::Display for BlobMeta {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let dtype = match self.dtype {
            Dtype::Uint8 => "uint8",
            Dtype::Float32 => "float32",
        };
        write!(f, "{} ({dtype} {:?})", self.name, self.shape)
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct Blob {
    pub meta: BlobMeta,
    pub data: Vec<u8>,
}

impl Blob {
    /// A 1-D float32 blob.
    pub fn from_f32(name: &str, values: &[f32]) -> Self {
        Self {
            meta: BlobMeta {
                name: name.to_string(),
                dtype: Dtype::Float32,
                shape: vec![values.len()],
            },
            data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        }
    }

    /// The values of a float32 blob, flattened; `None` for a uint8 one.
    pub fn to_f32(&self) -> Option<Vec<f32>> {
        (self.meta.dtype == Dtype::Float32).then(|| {
            self.data
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect()
        })
    }
}

/// Rust -> Python. Blobs travel beside the header: `step` carries one
/// float32 blob named `action`.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(tag = "type", rename_all = "snake_case")]
#[non_exhaustive]
pub enum Request {
    Make {
        protocol: u32,
        env_id: String,
        /// Python modules imported before `gym.make` (they register env ids).
        imports: Vec<String>,
        kwargs: Value,
        /// `module:callable`s applied in order: `env = f(env)`.
        wrappers: Vec<String>,
        success_key: String,
    },
    Reset {
        seed: u64,
    },
    Step,
    /// The Python side steps its env `steps` times with seeded random actions
    /// and reports how long its own loop took.
    Bench {
        steps: usize,
        seed: u64,
    },
    Close,
}

impl Request {
    pub fn kind(&self) -> &'static str {
        match self {
            Request::Make { .. } => "make",
            Request::Reset { .. } => "reset",
            Request::Step => "step",
            Request::Bench { .. } => "bench",
            Request::Close => "close",
        }
    }
}

/// Python -> Rust.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
#[non_exhaustive]
pub enum Reply {
    /// To `make`; blobs `action_low` and `action_high` (float32, flattened).
    Spec {
        protocol: u32,
        /// Every array leaf of the observation space, keys joined with `/`.
        observation: Vec<BlobMeta>,
        action_shape: Vec<usize>,
        render_fps: Option<f64>,
        max_episode_steps: Option<u64>,
    },
    /// To `reset`; one blob per observation key.
    Observation {
        info: Map<String, Value>,
    },
    /// To `step`; one blob per observation key.
    Step {
        reward: f64,
        terminated: bool,
        truncated: bool,
        /// `info[success_key]`, false where the key is absent.
        success: bool,
        /// The info entries that are bools, numbers (non-finite ones as null) or strings.
        info: Map<String, Value>,
    },
    Bench {
        steps: usize,
        seconds: f64,
        resets: usize,
    },
    Closed,
    Error {
        message: String,
        #[serde(default)]
        traceback: String,
    },
}

impl Reply {
    pub fn kind(&self) -> &'static str {
        match self {
            Reply::Spec { .. } => "spec",
            Reply::Observation { .. } => "observation",
            Reply::Step { .. } => "step",
            Reply::Bench { .. } => "bench",
            Reply::Closed => "closed",
            Reply::Error { .. } => "error",
        }
    }
}

#[derive(Serialize)]
struct RequestHeader<'a> {
    id: u64,
    #[serde(flatten)]
    request: &'a Request,
    blobs: Vec<&'a BlobMeta>,
}

/// A decoded reply: the request id it answers (absent when the Python side
/// could not read the request at all), the reply and its blobs.
#[derive(Clone, Debug, PartialEq)]
pub struct ReplyFrame {
    pub id: Option<u64>,
    pub reply: Reply,
    pub blobs: Vec<Blob>,
}

#[derive(Debug, thiserror::Error)]
pub enum FrameError {
    /// The stream ended inside a message, or a read failed.
    #[error("reading the reply failed: {0}")]
    Io(#[from] io::Error),
    /// Bytes that are not a reply; the stream cannot be trusted after it.
    #[error("{0}")]
    Malformed(String),
}

/// The length-prefixed JSON header of a request with its blobs' metadata.
pub fn encode_request(id: u64, request: &Request, blobs: &[Blob]) -> Vec<u8> {
    let header = RequestHeader {
        id,
        request,
        blobs: blobs.iter().map(|b| &b.meta).collect(),
    };
    // A Request holds only strings, numbers and a JSON value: it always serialises.
    let json = serde_json::to_vec(&header).unwrap_or_default();
    frame_header(&json)
}

/// `json` with its u32 little-endian length in front.
pub fn frame_header(json: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(4 + json.len());
    out.extend_from_slice(&(json.len() as u32).to_le_bytes());
    out.extend_from_slice(json);
    out
}

/// Writes a framed header and then the blobs' bytes, and flushes.
pub fn write_frame(w: &mut impl Write, framed_header: &[u8], blobs: &[Blob]) -> io::Result<()> {
    w.write_all(framed_header)?;
    for blob in blobs {
        w.write_all(&blob.data)?;
    }
    w.flush()
}

/// Reads one reply. `Ok(None)` is a clean end of the stream between messages.
pub fn read_reply(r: &mut impl Read) -> Result<Option<ReplyFrame>, FrameError> {
    let mut prefix = [0u8; 4];
    let mut got = 0;
    while got < 4 {
        match r.read(&mut prefix[got..]) {
            Ok(0) if got == 0 => return Ok(None),
            Ok(0) => {
                return Err(FrameError::Malformed(
                    "stream ended inside a length prefix".into(),
                ))
            }
            Ok(n) => got += n,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e.into()),
        }
    }
    let len = u32::from_le_bytes(prefix) as usize;
    if len > MAX_HEADER_BYTES {
        return Err(FrameError::Malformed(format!(
            "header length {len}, expected at most {MAX_HEADER_BYTES} (is something else writing to the bridge's stdout?)"
        )));
    }
    let mut raw = vec![0u8; len];
    r.read_exact(&mut raw)?;
    let (id, reply, metas) = parse_header(&raw)?;
    let mut total = 0usize;
    let mut blobs = Vec::with_capacity(metas.len());
    for meta in metas {
        let size = meta
            .nbytes()
            .filter(|n| total.checked_add(*n).is_some_and(|t| t <= MAX_BLOB_BYTES))
            .ok_or_else(|| {
                FrameError::Malformed(format!(
                    "blob {meta} is too large: at most {MAX_BLOB_BYTES} bytes per message"
                ))
            })?;
        total += size;
        let mut data = vec![0u8; size];
        r.read_exact(&mut data)?;
        blobs.push(Blob { meta, data });
    }
    Ok(Some(ReplyFrame { id, reply, blobs }))
}

fn parse_header(raw: &[u8]) -> Result<(Option<u64>, Reply, Vec<BlobMeta>), FrameError> {
    let malformed = |what: String| {
        let shown: String = String::from_utf8_lossy(raw).chars().take(200).collect();
        FrameError::Malformed(format!("{what} in header {shown:?}"))
    };
    let mut object = match serde_json::from_slice::<Value>(raw) {
        Ok(Value::Object(object)) => object,
        Ok(other) => {
            return Err(malformed(format!(
                "a JSON {}, expected an object",
                json_kind(&other)
            )))
        }
        Err(e) => return Err(malformed(format!("not JSON ({e})"))),
    };
    let id = match object.remove("id") {
        None | Some(Value::Null) => None,
        Some(Value::Number(n)) if n.as_u64().is_some() => n.as_u64(),
        Some(other) => {
            return Err(malformed(format!(
                "id {other}, expected an unsigned integer"
            )))
        }
    };
    let metas = match object.remove("blobs") {
        None => Vec::new(),
        Some(value) => {
            serde_json::from_value(value).map_err(|e| malformed(format!("bad blob list ({e})")))?
        }
    };
    let reply = serde_json::from_value(Value::Object(object))
        .map_err(|e| malformed(format!("not a reply ({e})")))?;
    Ok((id, reply, metas))
}

fn json_kind(value: &Value) -> &'static str {
    match value {
        Value::Null => "null",
        Value::Bool(_) => "bool",
        Value::Number(_) => "number",
        Value::String(_) => "string",
        Value::Array(_) => "array",
        Value::Object(_) => "object",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Golden bytes, written by hand from the format: if this changes, the
    /// Python side (and PROTOCOL_VERSION) must change with it.
    #[test]
    fn step_request_bytes_are_pinned() {
        let blob = Blob::from_f32("action", &[1.0, -0.5]);
        let header = encode_request(7, &Request::Step, std::slice::from_ref(&blob));
        let json =
            br#"{"id":7,"type":"step","blobs":[{"name":"action","dtype":"float32","shape":[2]}]}"#;
        let mut expected = (json.len() as u32).to_le_bytes().to_vec();
        expected.extend_from_slice(json);
        assert_eq!(header, expected);
        assert_eq!(blob.data, [0, 0, 0x80, 0x3f, 0, 0, 0, 0xbf]);

        let reset = encode_request(1, &Request::Reset { seed: 42 }, &[]);
        assert_eq!(
            &reset[4..],
            br#"{"id":1,"type":"reset","seed":42,"blobs":[]}"#
        );
        assert_eq!(&reset[..4], &(reset.len() as u32 - 4).to_le_bytes());
    }

    fn framed(json: &str, blobs: &[u8]) -> Vec<u8> {
        let mut bytes = frame_header(json.as_bytes());
        bytes.extend_from_slice(blobs);
        bytes
    }

    #[test]
    fn a_step_reply_decodes_with_its_blobs() {
        let json = r#"{"type":"step","id":3,"reward":0.5,"terminated":false,"truncated":true,
            "success":false,"info":{"k":1},"blobs":[{"name":"pixels/top","dtype":"uint8","shape":[1,2,3]},
            {"name":"state","dtype":"float32","shape":[1]}]}"#;
        let mut blobs = vec![1, 2, 3, 4, 5, 6];
        blobs.extend_from_slice(&2.5f32.to_le_bytes());
        let frame = read_reply(&mut &framed(json, &blobs)[..]).unwrap().unwrap();
        assert_eq!(frame.id, Some(3));
        assert!(matches!(
            frame.reply,
            Reply::Step { reward, truncated: true, .. } if reward == 0.5
        ));
        assert_eq!(frame.blobs[0].data, [1, 2, 3, 4, 5, 6]);
        assert_eq!(frame.blobs[1].to_f32(), Some(vec![2.5]));
        assert_eq!(frame.blobs[0].to_f32(), None);
    }

    #[test]
    fn clean_end_truncation_and_garbage_are_told_apart() {
        assert!(read_reply(&mut &[][..]).unwrap().is_none());
        let err = read_reply(&mut &[1u8, 0][..]).unwrap_err();
        assert!(err.to_string().contains("length prefix"), "{err}");

        // A stray print on stdout: "hello\n" read as a length is ~2.6e9.
        let err = read_reply(&mut &b"hello world\n"[..]).unwrap_err();
        assert!(err.to_string().contains("expected at most"), "{err}");

        let err = read_reply(&mut &framed("[1, 2]", &[])[..]).unwrap_err();
        assert!(
            err.to_string().contains("JSON array, expected an object"),
            "{err}"
        );

        let err = read_reply(&mut &framed(r#"{"type":"teleport"}"#, &[])[..]).unwrap_err();
        assert!(err.to_string().contains("not a reply"), "{err}");

        // The header promises 6 bytes of blob; 2 arrive.
        let json = r#"{"type":"closed","blobs":[{"name":"x","dtype":"uint8","shape":[6]}]}"#;
        let err = read_reply(&mut &framed(json, &[1, 2])[..]).unwrap_err();
        assert!(matches!(err, FrameError::Io(_)), "{err}");

        let json = r#"{"type":"closed","blobs":[{"name":"x","dtype":"float32","shape":[4294967296,4294967296]}]}"#;
        let err = read_reply(&mut &framed(json, &[])[..]).unwrap_err();
        assert!(err.to_string().contains("too large"), "{err}");
    }
}
