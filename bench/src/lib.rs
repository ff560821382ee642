//! raed-bench: raed's measurements. `raed bench` (sampling beside a
//! random-gather memcpy of the same bytes; with `--ipc`, the daemon with
//! real actor and learner processes; with `--remote`, its clients on
//! another host; with `--peers`, beside cpprb and TorchRL), and `raed soak` (the reliability soak: processes killed and
//! started again, every acknowledged episode checked). Their worker
//! processes are `raed bench-role ROLE ...`, dispatched by [`role`].
//!
//! - [`bench`](mod@bench): in-process sampling and its command line;
//! - [`benchipc`]: through the daemon, with worker processes;
//! - [`benchpeers`]: the same workloads as the peers' harness;
//! - [`benchremote`]: clients on another host (network namespaces), beside
//!   a plain TCP stream and a TLS stream on the same link ([`stream`]);
//! - [`netns`]: two hosts on one machine (the remote benchmark's and the
//!   fault tests');
//! - [`soak`]: the soak and its checks.
#![deny(unsafe_op_in_unsafe_fn)]

pub mod bench;
pub mod benchipc;
pub mod benchpeers;
pub mod benchremote;
pub mod netns;
pub mod soak;
pub mod stream;

use anyhow::{anyhow, bail, Result};
use std::process::ExitCode;

/// A worker process of `raed bench --ipc`, `raed bench --peers` or `raed
/// soak`: `args` is the role's name, then its own arguments. Each family
/// names its roles exactly; anything else is an error.
pub fn role(args: &[String]) -> Result<ExitCode> {
    let name = args.first().ok_or_else(|| anyhow!("bench-role: no role named"))?.as_str();
    if benchipc::ROLES.contains(&name) {
        benchipc::role(args)
    } else if benchpeers::ROLES.contains(&name) {
        benchpeers::role(args)
    } else if stream::ROLES.contains(&name) {
        stream::role(args)
    } else if soak::ROLES.contains(&name) {
        soak::role(args)
    } else {
        bail!("bench-role: unknown role `{name}`")
    }
}

/// A benchmark's scratch directory, removed with its contents (read-only
/// files in it included) on the way out, error or not.
pub(crate) struct ScratchDir(pub std::path::PathBuf);

impl ScratchDir {
    /// Creates `path` afresh: whatever an earlier run left there goes first.
    pub(crate) fn new(path: std::path::PathBuf) -> std::io::Result<ScratchDir> {
        let _ = std::fs::remove_dir_all(&path);
        std::fs::create_dir_all(&path)?;
        Ok(ScratchDir(path))
    }
}

impl Drop for ScratchDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}
