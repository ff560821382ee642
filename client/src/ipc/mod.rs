//! raed's iceoryx2 services: how every process finds the daemon of a data
//! root, the service names, and the error type shared by the client faces
//! ([`control`] for experiments and streams, [`actor`] for publishing steps,
//! [`learner`] for receiving batches, [`params`] for policy parameters).
//!
//! Every process that uses the same data root uses the same iceoryx2
//! configuration: node files under `<root>/ipc/` and a shared-memory prefix
//! derived from the root's path. Two roots never see each other's services,
//! so tests run in parallel on their own roots.

pub mod actor;
pub mod control;
pub mod learner;
pub mod params;

use iceoryx2::prelude::*;
use std::path::{Path, PathBuf};
use thiserror::Error;

/// The iceoryx2 service kind raed uses (single-threaded ports).
pub type Svc = ipc::Service;

#[derive(Debug, Error)]
#[non_exhaustive]
pub enum IpcError {
    #[error("iceoryx2: {0}")]
    Ipc(String),
    #[error("no raed daemon answers on {root} (is `raed start --root {root}` running?)")]
    NoDaemon { root: PathBuf },
    #[error("timed out after {waited_ms} ms waiting for {what}")]
    Timeout { what: String, waited_ms: u64 },
    #[error("the daemon refused: {0}")]
    Refused(String),
    #[error("no batch ({status:?}): {reason}")]
    NoBatch { status: crate::wire::BatchStatus, reason: String },
    #[error("the stream is closed: {0}")]
    StreamClosed(String),
    #[error("protocol: {0}")]
    Protocol(String),
    #[error("invalid step: {0}")]
    InvalidStep(String),
    #[error("{0}")]
    Io(#[from] std::io::Error),
    #[error(transparent)]
    Batch(#[from] crate::batch::BatchError),
}

/// Converts any iceoryx2 error.
pub(crate) fn ipc_err<E: std::fmt::Debug>(what: &str) -> impl FnOnce(E) -> IpcError + '_ {
    move |e| IpcError::Ipc(format!("{what}: {e:?}"))
}

/// The shared-memory name prefix of a data root's iceoryx2 segments.
pub fn shm_prefix(root: &Path) -> Result<String, IpcError> {
    let abs = std::fs::canonicalize(root)?;
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in abs.as_os_str().as_encoded_bytes() {
        h ^= u64::from(*b);
        h = h.wrapping_mul(0x100_0000_01b3);
    }
    Ok(format!("raed_{:08x}_", h as u32))
}

/// Removes every iceoryx2 segment of a data root from /dev/shm. Only for
/// when no process of the root runs any more (tests, benchmarks): processes
/// killed with SIGKILL leave their segments behind, and when every process
/// of a root is gone nobody else cleans them.
pub fn remove_shm_of(root: &Path) -> Result<usize, IpcError> {
    let prefix = shm_prefix(root)?;
    let mut n = 0;
    for e in std::fs::read_dir("/dev/shm")?.flatten() {
        if e.file_name().to_string_lossy().starts_with(&prefix) && std::fs::remove_file(e.path()).is_ok() {
            n += 1;
        }
    }
    Ok(n)
}

/// The iceoryx2 configuration of a data root.
pub fn config(root: &Path) -> Result<Config, IpcError> {
    std::fs::create_dir_all(root.join("ipc"))?;
    let prefix = shm_prefix(root)?;
    let abs = std::fs::canonicalize(root)?;
    let mut c = Config::default();
    let dir = format!("{}/", abs.join("ipc").display());
    c.global
        .set_root_path(&iceoryx2::prelude::Path::new(dir.as_bytes()).map_err(ipc_err("root path"))?);
    c.global.prefix = FileName::new(prefix.as_bytes()).map_err(ipc_err("prefix"))?;
    c.global.node.cleanup_dead_nodes_on_creation = true;
    c.global.service.cleanup_dead_nodes_on_open = true;
    Ok(c)
}

/// A node on a data root's configuration.
pub fn node(root: &Path, name: &str) -> Result<Node<Svc>, IpcError> {
    set_log_level(LogLevel::Error);
    let cfg = config(root)?;
    NodeBuilder::new()
        .name(&NodeName::new(name).map_err(ipc_err("node name"))?)
        .config(&cfg)
        .create::<Svc>()
        .map_err(ipc_err("node"))
}

/// Names of the services of a root.
pub mod names {
    pub const CONTROL: &str = "raed/control";
    pub fn steps(experiment: &str) -> String {
        format!("raed/exp/{experiment}/steps")
    }
    pub fn rejects(experiment: &str) -> String {
        format!("raed/exp/{experiment}/rejects")
    }
    pub fn params(experiment: &str) -> String {
        format!("raed/exp/{experiment}/params")
    }
    pub fn stream(id: u64) -> String {
        format!("raed/stream/{id}")
    }
}

/// Most actor processes (publishers) one experiment accepts.
pub const MAX_ACTORS: usize = 64;
/// Most streams (learners) one root serves at once.
pub const MAX_STREAMS: usize = 32;

/// A service name from text.
pub(crate) fn service_name(s: &str) -> Result<ServiceName, IpcError> {
    ServiceName::new(s).map_err(ipc_err("service name"))
}

/// Experiment names: 1-64 characters of [A-Za-z0-9_.-].
pub fn valid_experiment_name(name: &str) -> bool {
    !name.is_empty() && name.len() <= 64 && name.chars().all(|c| c.is_ascii_alphanumeric() || "_.-".contains(c))
}
