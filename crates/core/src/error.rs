use thiserror::Error;

/// A value that does not match its spec. Every variant says what was expected
/// and what came, so the message is enough to fix the caller.
#[derive(Debug, Error, Clone, PartialEq)]
#[non_exhaustive]
pub enum SpecError {
    #[error("action has {got} values, expected {expected} (the action spec's dimension)")]
    ActionDim { expected: usize, got: usize },
    #[error("{what}[{index}] is {value}, expected a finite number (NaN and Inf are rejected)")]
    NonFinite {
        what: &'static str,
        index: usize,
        value: f32,
    },
    #[error("action[{index}] = {value} is outside its bounds [{low}, {high}]")]
    ActionOutOfBounds {
        index: usize,
        value: f32,
        low: f32,
        high: f32,
    },
    #[error("proprio has {got} values, expected {expected}")]
    ProprioDim { expected: usize, got: usize },
    #[error(
        "camera '{camera}' image is {got_h}x{got_w}, expected {expected_h}x{expected_w} (HxW)"
    )]
    ImageSize {
        camera: String,
        expected_h: u32,
        expected_w: u32,
        got_h: u32,
        got_w: u32,
    },
    #[error("image buffer has {got} bytes, expected {expected} for {height}x{width}x3 u8")]
    ImageBuffer {
        height: u32,
        width: u32,
        expected: usize,
        got: usize,
    },
    #[error("camera '{camera}' is missing from the observation (expected cameras: {expected})")]
    MissingCamera { camera: String, expected: String },
    #[error("camera '{camera}' is not in the observation spec (expected cameras: {expected})")]
    UnexpectedCamera { camera: String, expected: String },
    #[error("camera '{camera}' size {height}x{width} is out of range: each side must be in [{min}, {max}]")]
    ImageSideOutOfRange {
        camera: String,
        height: u32,
        width: u32,
        min: u32,
        max: u32,
    },
    #[error("action bounds are invalid: {0}")]
    Bounds(String),
}
