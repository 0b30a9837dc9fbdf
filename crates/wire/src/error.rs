use thiserror::Error;

/// What can be wrong with a message. Every variant names what was expected,
/// so the error text sent back to a peer tells it what to fix.
#[derive(Debug, Error)]
pub enum WireError {
    #[error("malformed msgpack: {0}")]
    Msgpack(String),
    #[error("message of {got} bytes exceeds the limit of {limit} bytes")]
    TooLarge { got: usize, limit: usize },
    #[error("message holds more than {limit} msgpack values (send images and arrays as bin)")]
    TooComplex { limit: usize },
    #[error("unsupported dtype {got:?}: expected {expected}")]
    DType { got: String, expected: &'static str },
    #[error("bad array: {0}")]
    Array(String),
    #[error("field {field}: expected {expected}, got {got}")]
    Field {
        field: String,
        expected: String,
        got: String,
    },
    #[error(transparent)]
    Spec(#[from] expo_core::SpecError),
    #[error("protocol version {got} is not supported: this server speaks version {expected}")]
    Version { got: u32, expected: u32 },
}
