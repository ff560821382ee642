//! raed-client: the library every part of raed links.
//!
//! - [`schema`]: named, typed step fields and their compatibility.
//! - [`steps`]: columnar runs of steps that writers append.
//! - [`archive`]: the on-disk experiment archive (writer, reader, verify).
//! - [`ring`]: the online ring in shared memory (one writer, many readers).
//! - [`select`]: which offline archives and episodes a stream replays.
//! - [`mix`]: exact per-batch offline quotas and schedules.
//! - [`batch`]: item kinds and the struct-of-arrays batch layout.
//! - [`sampler`]: fills batches from archives and the ring.
//! - [`priority`], [`picks`]: selectors (uniform, prioritized, FIFO, LIFO)
//!   and the priorities behind them.
//! - [`rng`]: the pinned pseudo-random generator behind every draw.
#![deny(unsafe_op_in_unsafe_fn)]

pub mod archive;
pub mod batch;
pub mod gather;
pub mod ipc;
mod le;
pub mod mix;
pub mod picks;
mod prefetch;
pub mod priority;
pub mod ring;
pub mod rng;
pub mod sampler;
pub mod schema;
pub mod select;
pub mod steps;
#[doc(hidden)]
pub mod testing;
pub mod wire;

pub use archive::{Archive, ArchiveError, ArchiveWriter, EpisodeEnd, ExperimentInfo};
pub use batch::{Batch, BatchBuf, BatchLayout, ItemKind, ItemSpec};
pub use mix::{Ratio, Schedule};
pub use priority::{Selector, Selectors};
pub use ring::{RingReader, RingWriter};
pub use sampler::{Sampler, SamplerConfig};
pub use schema::{DType, Field, Schema};
pub use select::{ArchiveSelector, EpisodeFilter, OfflineSet, Selection, SourceSpec};
pub use steps::{StepBuf, Steps};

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
