//! raed-core: the storage core of raed. Schemas, step runs, the on-disk
//! archive, the online ring, offline selection, exact-ratio mixing, batch
//! layouts, priorities and the sampler; no IPC, no burn, no MuJoCo.
//!
//! - [`schema`]: named, typed step fields and their compatibility.
//! - [`steps`]: columnar runs of steps that writers append.
//! - [`archive`]: the on-disk experiment archive (writer, reader, verify).
//! - [`ring`]: the online ring in shared memory (one writer, many readers).
//! - [`select`]: which offline archives and episodes a stream replays.
//! - [`mix`]: exact per-batch offline quotas and schedules.
//! - [`batch`]: item kinds and the struct-of-arrays batch layout.
//! - [`priority`]: the selectors (uniform, prioritized, FIFO, LIFO) and the
//!   sum trees behind prioritized replay.
//! - [`sampler`]: fills batches from archives and the ring (its settings,
//!   [`sampler::SamplerConfig`], are a leaf of their own).
//! - [`rng`]: the pinned pseudo-random generator behind every draw.
//! - [`le`]: the little-endian integer codec every header uses.
#![deny(unsafe_op_in_unsafe_fn)]

pub mod archive;
pub mod batch;
pub mod bounds;
pub mod le;
pub mod lineage;
pub mod mix;
mod prefetch;
pub mod priority;
mod racy;
pub mod ring;
pub mod rng;
pub mod sampler;
pub mod schema;
pub mod select;
pub mod steps;
#[cfg(any(test, feature = "testing"))]
pub mod testing;

/// The default data root: `$RAED_ROOT`, else `$XDG_DATA_HOME/raed`, else
/// `$HOME/.local/share/raed`, else `./raed-data` (empty variables count as
/// unset). The CLI, `rae-actor` and the Python package all use it.
pub fn default_root() -> std::path::PathBuf {
    let var = |k: &str| std::env::var_os(k).filter(|x| !x.is_empty());
    if let Some(r) = var("RAED_ROOT") {
        return r.into();
    }
    if let Some(x) = var("XDG_DATA_HOME") {
        return std::path::PathBuf::from(x).join("raed");
    }
    if let Some(h) = var("HOME") {
        return std::path::PathBuf::from(h).join(".local/share/raed");
    }
    std::path::PathBuf::from("raed-data")
}
