//! The wire protocol of expo-ft (see DESIGN.md): msgpack over WebSocket.
//!
//! - [`openpi`]: the inference route, byte-compatible with openpi's policy
//!   server, so `openpi-client` drives a policy served here unchanged.
//! - [`actor`]: the actor route's typed, versioned messages.
//! - [`ndarray`]: numpy arrays as openpi-client packs them.

pub mod actor;
pub mod bound;
mod error;
pub mod ndarray;
pub mod openpi;

pub use error::WireError;
