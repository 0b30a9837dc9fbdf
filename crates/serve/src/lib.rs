//! The learner server and the remote actor.
//!
//! `expo-ft serve` holds one [`expo_learner::Trainer`] (models, replay,
//! schedule, checkpoints) on a learner thread and answers, on one port:
//! - `/` the inference route in openpi's convention (any `openpi-client`
//!   drives it);
//! - `/actor` the actor route ([`expo_wire::actor`]): chunks, executed
//!   steps acknowledged once durable, episode ends;
//! - `/weights` the acting weights that train, for inference replicas
//!   ([`Replica`]: `expo-ft serve --role inference`), which answer `/` and
//!   `/actor` near the robots and forward the actors' steps to the learner.
//!
//! Every connection has its own thread that only does I/O: it polls its
//! socket, answers keepalives at once (even while the learner is busy with
//! an update round) and hands requests to the learner thread. A peer silent
//! for `dead_after` is dropped. `expo-ft act` runs
//! [`expo_learner::actor::SimActor`] against a [`RemoteLink`], which
//! reconnects with backoff and resends whatever was not acknowledged.

mod client;
mod conn;
mod error;
mod replica;
mod server;

pub use client::{ActorOptions, OpenpiClient, RemoteLink, MAX_BATCH};
pub use error::ServeError;
pub use replica::{Replica, ReplicaHandle, ReplicaOptions};
pub use server::{fingerprint, ServeOptions, Server, ServerHandle};
