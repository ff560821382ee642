//! raed-client: what actors and learners link to talk to a raed daemon.
//! The iceoryx2 faces ([`ipc`]: the actor writer, the learner stream, the
//! policy parameters, the typed control messages), the daemon's typed
//! [`status`], and the byte layouts of the messages they exchange
//! ([`wire`]); the storage core's modules are re-exported, so that one
//! dependency gives both.
#![deny(unsafe_op_in_unsafe_fn)]

pub mod ipc;
pub mod remote;
pub mod status;
pub mod wire;

#[cfg(feature = "testing")]
pub use raed_core::testing;
pub use raed_core::{
    archive, batch, bounds, default_root, lineage, mix, priority, ring, rng, sampler, schema,
    select, steps,
};
