//! raed's iceoryx2 services: how every process finds the daemon of a data
//! root, the service names, and the error type shared by the client faces
//! ([`control`] for experiments and streams, [`actor`] for publishing steps,
//! [`learner`] for receiving batches, [`params`] for policy parameters).
//!
//! Every process that uses the same data root uses the same iceoryx2
//! configuration, that of the root's [`Runtime`]: node and service files in
//! an owner-only directory under /dev/shm and a shared-memory prefix, both
//! named by a random key the daemon keeps in the root. Two roots never see
//! each other's services, so tests run in parallel on their own roots, and
//! no other user can reach them.

pub mod actor;
pub mod control;
pub mod learner;
pub mod params;

use crate::remote::{DaemonId, Endpoint, Link};
use iceoryx2::prelude::*;
use std::path::{Path, PathBuf};
use thiserror::Error;

#[derive(Debug, Error)]
#[non_exhaustive]
pub enum IpcError {
    #[error("iceoryx2: {0}")]
    Ipc(String),
    #[error("no raed daemon answers on {root} (is `raed start --root {root}` running?)")]
    NoDaemon { root: PathBuf },
    #[error("permission denied: {path}: {detail}")]
    PermissionDenied { path: PathBuf, detail: String },
    #[error("timed out after {waited_ms} ms waiting for {what}")]
    Timeout { what: String, waited_ms: u64 },
    #[error("the daemon refused: {0}")]
    Refused(String),
    #[error("no batch ({status:?}): {reason}")]
    NoBatch { status: crate::wire::BatchStatus, reason: String },
    #[error("the stream is closed: {0}")]
    StreamClosed(String),
    #[error("the raed daemon of {root} (pid {pid}) is gone: it was killed or crashed")]
    DaemonGone { root: PathBuf, pid: u32 },
    #[error(
        "the raed daemon of {root} (pid {pid}) is gone: it was killed or crashed, and no \
        daemon came back within {waited_s} s (set RAED_RECONNECT_S to wait longer)"
    )]
    DaemonNotBack { root: PathBuf, pid: u32, waited_s: u64 },
    #[error("the daemon at {endpoint} is unreachable: {detail}")]
    Unreachable { endpoint: String, detail: String },
    #[error("protocol: {0}")]
    Protocol(String),
    #[error("invalid step: {0}")]
    InvalidStep(String),
    /// A wait ended by the stream's interrupt check
    /// ([`learner::BatchStream::set_interrupt`]).
    #[error("interrupted while waiting for a batch")]
    Interrupted,
    #[error(
        "this {what} belongs to process {owner}, which forked this one ({pid}): a forked child \
        cannot use its parent's raed handles; connect again in the child (raed.connect, \
        Control::connect)"
    )]
    Forked { what: &'static str, owner: u32, pid: u32 },
    #[error("{0}")]
    Io(#[from] std::io::Error),
    #[error(transparent)]
    Batch(#[from] crate::batch::BatchError),
}

/// A value that holds resources of the process that made it (iceoryx2
/// nodes, ports and loaned samples; Zenoh sessions). After `fork`, the
/// child has a copy of it that it must neither use nor drop: dropping it
/// would deregister the parent's ports, return its loans and end its
/// episodes. So it is dropped only in the process that made it, and leaked
/// in any other (the child's copy of the memory; the parent's is
/// untouched), and [`Owned::check`] refuses a use from another process.
pub(crate) struct Owned<T> {
    pid: u32,
    value: std::mem::ManuallyDrop<T>,
}

/// This process's id, cached (a writer asks at every step): forgotten in
/// a child `fork` makes (a `pthread_atfork` handler), so read anew there.
fn current_pid() -> u32 {
    use std::sync::atomic::{AtomicU32, Ordering};
    static PID: AtomicU32 = AtomicU32::new(0);
    static HANDLER: std::sync::Once = std::sync::Once::new();
    extern "C" fn forked() {
        PID.store(0, Ordering::Relaxed);
    }
    HANDLER.call_once(|| {
        // SAFETY: registers a handler that only stores to an atomic
        // (async-signal-safe, as a handler run in a fork child must be).
        unsafe { libc::pthread_atfork(None, None, Some(forked)) };
    });
    match PID.load(Ordering::Relaxed) {
        0 => {
            let pid = std::process::id();
            PID.store(pid, Ordering::Relaxed);
            pid
        }
        pid => pid,
    }
}

impl<T> Owned<T> {
    pub(crate) fn new(value: T) -> Owned<T> {
        Owned { pid: current_pid(), value: std::mem::ManuallyDrop::new(value) }
    }

    /// Whether this process made it (not a child forked since).
    pub(crate) fn here(&self) -> bool {
        current_pid() == self.pid
    }

    /// Refuses the use of `what` in a process forked from its owner.
    pub(crate) fn check(&self, what: &'static str) -> Result<(), IpcError> {
        match current_pid() {
            pid if pid == self.pid => Ok(()),
            pid => Err(IpcError::Forked { what, owner: self.pid, pid }),
        }
    }
}

impl<T: std::fmt::Debug> std::fmt::Debug for Owned<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        (*self.value).fmt(f)
    }
}

impl<T> std::ops::Deref for Owned<T> {
    type Target = T;
    fn deref(&self) -> &T {
        &self.value
    }
}

impl<T> std::ops::DerefMut for Owned<T> {
    fn deref_mut(&mut self) -> &mut T {
        &mut self.value
    }
}

impl<T> Drop for Owned<T> {
    fn drop(&mut self) {
        if self.here() {
            // SAFETY: dropped once, here; `value` is not used after.
            unsafe { std::mem::ManuallyDrop::drop(&mut self.value) }
        }
    }
}

/// Converts any iceoryx2 error.
pub(crate) fn ipc_err<E: std::fmt::Debug>(what: &str) -> impl FnOnce(E) -> IpcError + '_ {
    move |e| IpcError::Ipc(format!("{what}: {e:?}"))
}

/// raed's iceoryx2 service type: iceoryx2's `ipc::Service` with every
/// file it makes inside the root's owner-only runtime directory
/// ([`Runtime`], on the same tmpfs as /dev/shm), not at the top of
/// /dev/shm. There, `ipc::Service` would put segments whose names anyone
/// can list, and so predict for services yet to come and pre-create, and
/// its node counter, which it makes world-writable (0666): one write to it
/// denies every new node of the root. Memory, connections, events and
/// storages are iceoryx2's file-based variants of the same code.
#[derive(Debug, Clone)]
pub struct Svc {}

mod service_type {
    use iceoryx2_bb_elementary_traits::testing::abandonable::Abandonable;
    use iceoryx2_bb_elementary_traits::zero_copy_send::ZeroCopySend;
    use iceoryx2_bb_lock_free::mpmc::counting_bit_set::RelocatableCountingBitSet;
    use iceoryx2_cal::event::trigger::{
        unix_datagram_socket::GenericUnixDatagramSocketTrigger, State,
    };
    use iceoryx2_cal::shm_allocator::bump_allocator::BumpAllocator;
    use iceoryx2_cal::shm_allocator::pool_allocator::PoolAllocator;
    use iceoryx2_cal::*;
    use std::fmt::Debug;

    type Memory<A> = shared_memory::file::Memory<A>;

    impl iceoryx2::service::Service for super::Svc {
        type StaticStorage = static_storage::recommended::Ipc;
        type ConfigSerializer = serialize::recommended::Recommended;
        type PersistentDynamicStorage<T: Debug + Send + Sync + ZeroCopySend + 'static> =
            dynamic_storage::file::Storage<T>;
        type Bag = bag::recommended::Recommended;
        type DynamicStorage<T: Debug + Send + Sync + ZeroCopySend + 'static> =
            dynamic_storage::file::Storage<T>;
        type ServiceNameHasher = hash::recommended::Recommended;
        type SharedMemory = Memory<PoolAllocator>;
        type ResizableSharedMemory =
            resizable_shared_memory::dynamic::DynamicMemory<PoolAllocator, Memory<PoolAllocator>>;
        type Connection = zero_copy_connection::file::Connection;
        type Event = GenericUnixDatagramSocketTrigger<
            RelocatableCountingBitSet,
            dynamic_storage::file::Storage<State<RelocatableCountingBitSet, ()>>,
        >;
        type Monitoring = monitoring::recommended::Ipc;
        type Reactor = reactor::recommended::Ipc;
        type ArcThreadSafetyPolicy<T: Send + Debug + Abandonable> =
            arc_sync_policy::single_threaded::SingleThreaded<T>;
        type BlackboardMgmt<KeyType: Send + Sync + Debug + ZeroCopySend + 'static> =
            dynamic_storage::file::Storage<KeyType>;
        type BlackboardPayload = Memory<BumpAllocator>;
        type UniqueId = iceoryx2::unique_id_generator::unique_system_id::UniqueSystemId;
    }

    impl iceoryx2::service::internal::ServiceInternal<super::Svc> for super::Svc {}
}

/// A client's daemon as a process. A local one: its pid, read from
/// `<root>/daemon.lock` when a client connects, is checked (signal 0) at
/// most every [`WATCH_EVERY`] by the waits of actors, learners and control
/// calls, so that a killed daemon is noticed within about a second
/// whatever the client is doing, instead of after its timeouts. A remote
/// one: the daemon's liveliness token that the link sees ([`Link`]); it is
/// gone once another daemon's token is seen (a restart). While no token is
/// seen (a cut link, or a daemon not back yet) nothing is concluded: the
/// remote waits ride it out up to [`reconnect_wait`].
#[derive(Debug)]
pub(crate) enum DaemonWatch {
    Local {
        root: PathBuf,
        pid: Option<u32>,
        checked: std::cell::Cell<std::time::Instant>,
    },
    /// `daemon`: the one it watches; a watch made while none was in sight
    /// adopts the first it sees.
    Remote {
        link: Owned<std::sync::Arc<Link>>,
        daemon: std::cell::Cell<Option<DaemonId>>,
    },
}

pub(crate) const WATCH_EVERY: std::time::Duration = std::time::Duration::from_millis(250);

impl DaemonWatch {
    pub(crate) fn new(endpoint: &Endpoint) -> Result<DaemonWatch, IpcError> {
        Ok(match endpoint {
            Endpoint::Local(root) => DaemonWatch::Local {
                root: root.to_path_buf(),
                pid: daemon_pid(root),
                checked: std::cell::Cell::new(std::time::Instant::now()),
            },
            Endpoint::Remote(at) => {
                let link = Link::to(at)?;
                let daemon = std::cell::Cell::new(link.daemon());
                DaemonWatch::Remote { link: Owned::new(link), daemon }
            }
        })
    }

    /// A watch on the same daemon.
    pub(crate) fn duplicate(&self) -> DaemonWatch {
        match self {
            DaemonWatch::Local { root, pid, .. } => DaemonWatch::Local {
                root: root.clone(),
                pid: *pid,
                checked: std::cell::Cell::new(std::time::Instant::now()),
            },
            DaemonWatch::Remote { link, daemon } => {
                DaemonWatch::Remote { link: Owned::new((**link).clone()), daemon: daemon.clone() }
            }
        }
    }

    /// `DaemonGone` once the daemon's process has ended (looked at no
    /// more often than every WATCH_EVERY).
    pub(crate) fn check(&self) -> Result<(), IpcError> {
        if let DaemonWatch::Local { checked, .. } = self {
            if checked.get().elapsed() < WATCH_EVERY {
                return Ok(());
            }
        }
        self.check_now()
    }

    /// `check`, looking now.
    pub(crate) fn check_now(&self) -> Result<(), IpcError> {
        match self {
            DaemonWatch::Local { root, pid, checked } => {
                let Some(pid) = *pid else { return Ok(()) };
                checked.set(std::time::Instant::now());
                if !process_alive(pid) {
                    return Err(IpcError::DaemonGone { root: root.clone(), pid });
                }
                Ok(())
            }
            DaemonWatch::Remote { link, daemon } => match (link.daemon(), daemon.get()) {
                (Some(now), Some(was)) if now != was => Err(IpcError::DaemonGone {
                    root: PathBuf::from(link.locator().as_str()),
                    pid: was.pid,
                }),
                (Some(now), None) => {
                    daemon.set(Some(now));
                    Ok(())
                }
                _ => Ok(()),
            },
        }
    }

    /// Whether the daemon is out of sight now (remote: no token seen).
    pub(crate) fn out_of_sight(&self) -> bool {
        matches!(self, DaemonWatch::Remote { link, .. } if link.daemon().is_none())
    }

    /// Remote: waits until a daemon is in sight again, until `deadline`;
    /// `Ok` when it is the same one, `DaemonGone` when another, and
    /// `Unreachable` when none came. Local: `check_now`.
    pub(crate) fn wait_in_sight(&self, deadline: std::time::Instant) -> Result<(), IpcError> {
        if let DaemonWatch::Remote { link, .. } = self {
            if link.wait_daemon(None, deadline).is_none() {
                return Err(IpcError::Unreachable {
                    endpoint: link.locator().as_str().to_string(),
                    detail: "no answer and no sign of the daemon (a cut link, or a daemon that is \
                        down); set RAED_RECONNECT_S to wait longer"
                        .into(),
                });
            }
        }
        self.check_now()
    }
}

/// How long actors and learners wait for a new daemon on their root once
/// theirs is gone, before they fail with [`IpcError::DaemonNotBack`]:
/// `$RAED_RECONNECT_S` seconds (0: fail at once with
/// [`IpcError::DaemonGone`]), else [`DEFAULT_RECONNECT_WAIT`].
pub fn reconnect_wait() -> std::time::Duration {
    std::env::var("RAED_RECONNECT_S")
        .ok()
        .and_then(|v| v.trim().parse::<f64>().ok())
        .filter(|s| s.is_finite() && *s >= 0.0)
        .map_or(DEFAULT_RECONNECT_WAIT, |s| std::time::Duration::from_secs_f64(s.min(86_400.0)))
}

/// The default of [`reconnect_wait`].
pub const DEFAULT_RECONNECT_WAIT: std::time::Duration = std::time::Duration::from_secs(30);

/// Whether process `pid` exists and runs (one of another user counts). A
/// zombie does not: a daemon killed under a supervisor that has not yet
/// waited for it is gone, though its pid still answers signal 0 (before,
/// its clients took it for alive and failed rather than reconnect to the
/// daemon started at once after it).
pub fn process_alive(pid: u32) -> bool {
    // SAFETY: signal 0 only checks that the process exists.
    let r = unsafe { libc::kill(pid as libc::pid_t, 0) };
    let exists = r == 0 || std::io::Error::last_os_error().raw_os_error() != Some(libc::ESRCH);
    exists && !zombie(pid)
}

/// Whether `pid` has exited and waits for its parent (state Z or X in
/// /proc/PID/stat, the field after the command's closing parenthesis).
fn zombie(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .ok()
        .and_then(|s| s.rsplit_once(')').map(|(_, rest)| rest.trim_start().starts_with(['Z', 'X'])))
        .unwrap_or(false)
}

/// The pid in `<root>/daemon.lock`, if any.
pub(crate) fn daemon_pid(root: &Path) -> Option<u32> {
    std::fs::read_to_string(root.join("daemon.lock"))
        .ok()
        .and_then(|s| s.trim().parse::<u32>().ok())
        .filter(|&p| p > 0)
}

/// Waits until a daemon other than `gone` (a pid) runs at `endpoint` and
/// its control service can be opened, until `deadline`; `wait` is how
/// long that was (for the error). A zero wait fails at once with
/// `DaemonGone`.
pub(crate) fn wait_for_daemon(
    endpoint: &Endpoint,
    gone: u32,
    deadline: std::time::Instant,
    wait: std::time::Duration,
) -> Result<control::Control, IpcError> {
    let path = endpoint.path();
    if wait.is_zero() {
        return Err(IpcError::DaemonGone { root: path, pid: gone });
    }
    loop {
        let back = match endpoint {
            Endpoint::Local(root) => {
                daemon_pid(root).is_some_and(|p| p != gone && process_alive(p))
            }
            Endpoint::Remote(at) => {
                Link::to(at).ok().and_then(|l| l.daemon()).is_some_and(|d| d.pid != gone)
            }
        };
        if back {
            if let Ok(c) = control::Control::connect_to(endpoint) {
                return Ok(c);
            }
        }
        if std::time::Instant::now() >= deadline {
            return Err(IpcError::DaemonNotBack {
                root: path,
                pid: gone,
                waited_s: wait.as_secs(),
            });
        }
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
}

/// The file in a data root that holds its runtime key (owner-only).
pub const KEY_FILE: &str = "ipc.key";

/// Where a data root's processes meet: an owner-only directory under
/// /dev/shm named by a random key kept in `<root>/ipc.key` (mode 0600).
/// It holds every iceoryx2 file of the root (see [`Svc`]) and the
/// daemon's online rings. Another user can read neither the key nor the
/// directory, so can open nothing there; a directory of that name made by
/// someone else is refused, and the daemon then draws a new key. As
/// nothing of it lives on the data root's filesystem, a full disk there
/// cuts no process off.
#[derive(Debug, Clone)]
pub struct Runtime {
    /// The owner-only directory (`/dev/shm/raed-<key>`).
    pub dir: PathBuf,
}

fn permission_denied(path: &Path, e: &std::io::Error) -> IpcError {
    let owner = std::fs::metadata(path)
        .or_else(|_| std::fs::metadata(path.parent().unwrap_or(path)))
        .map(|m| std::os::unix::fs::MetadataExt::uid(&m))
        .ok();
    IpcError::PermissionDenied {
        path: path.to_path_buf(),
        detail: match owner {
            Some(uid) => {
                format!("{e}; it belongs to uid {uid}, and this process runs as uid {}", euid())
            }
            None => e.to_string(),
        },
    }
}

fn euid() -> u32 {
    // SAFETY: geteuid has no preconditions.
    unsafe { libc::geteuid() }
}

fn runtime_of(key: &str) -> Result<Runtime, IpcError> {
    if key.len() != 32 || !key.bytes().all(|b| b.is_ascii_hexdigit()) {
        return Err(IpcError::Protocol(format!(
            "the runtime key is damaged (expected 32 hex digits, \
            found {key:?}); remove {KEY_FILE} with no raed process running on the root"
        )));
    }
    Ok(Runtime { dir: PathBuf::from(format!("/dev/shm/raed-{key}")) })
}

/// Checks that `dir` is a directory (not a link) of this user that no one
/// else can enter.
fn check_private_dir(dir: &Path) -> Result<(), IpcError> {
    use std::os::unix::fs::{MetadataExt, PermissionsExt};
    let md = std::fs::symlink_metadata(dir).map_err(|e| match e.kind() {
        std::io::ErrorKind::PermissionDenied => permission_denied(dir, &e),
        _ => IpcError::Io(e),
    })?;
    if !md.is_dir() || md.uid() != euid() || md.permissions().mode() & 0o077 != 0 {
        return Err(IpcError::Protocol(format!(
            "refusing the runtime directory {}: it must be a directory of uid {} that only it can \
                enter (found uid {}, mode {:o}{})",
            dir.display(),
            euid(),
            md.uid(),
            md.permissions().mode() & 0o7777,
            if md.is_dir() { "" } else { ", not a directory" }
        )));
    }
    Ok(())
}

/// The runtime of a data root whose daemon has run: reads the key, and
/// checks the directory. Creates nothing, so a mistyped root leaves
/// nothing behind.
pub fn runtime(root: &Path) -> Result<Runtime, IpcError> {
    let path = root.join(KEY_FILE);
    let key = match std::fs::read_to_string(&path) {
        Ok(k) => k,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(IpcError::NoDaemon { root: root.to_path_buf() })
        }
        Err(e) => return Err(io_at(&path, e)),
    };
    let rt = runtime_of(key.trim())?;
    match std::fs::symlink_metadata(&rt.dir) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(IpcError::NoDaemon { root: root.to_path_buf() })
        }
        _ => check_private_dir(&rt.dir)?,
    }
    Ok(rt)
}

/// The runtime of a data root for its daemon, which holds the root's lock:
/// creates the key (kept for the root's life, so that clients of an
/// earlier daemon find this one) and the directory when missing. A
/// directory of the key's name that is not this user's own and private
/// (someone made it while it was gone) is left alone, and a new key drawn.
pub fn create_runtime(root: &Path) -> Result<Runtime, IpcError> {
    use std::os::unix::fs::DirBuilderExt;
    let path = root.join(KEY_FILE);
    if !path.exists() {
        write_new_key(root)?;
    }
    for attempt in 0..2 {
        let key = std::fs::read_to_string(&path).map_err(|e| io_at(&path, e))?;
        let rt = runtime_of(key.trim())?;
        match std::fs::DirBuilder::new().mode(0o700).create(&rt.dir) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
            Err(e) => return Err(io_at(&rt.dir, e)),
        }
        match check_private_dir(&rt.dir) {
            Ok(()) => return Ok(rt),
            Err(e) if attempt == 0 => {
                eprintln!("raed: {e}; drawing a new runtime key for {}", root.display());
                write_new_key(root)?;
            }
            Err(e) => return Err(e),
        }
    }
    unreachable!("the loop returns")
}

fn io_at(path: &Path, e: std::io::Error) -> IpcError {
    match e.kind() {
        std::io::ErrorKind::PermissionDenied => permission_denied(path, &e),
        _ => IpcError::Io(std::io::Error::new(e.kind(), format!("{}: {e}", path.display()))),
    }
}

/// Writes a new random key to `<root>/ipc.key` (0600): whole under a
/// temporary name, then renamed into place, so nobody ever reads half a key.
fn write_new_key(root: &Path) -> Result<(), IpcError> {
    use std::io::Write;
    use std::os::unix::fs::OpenOptionsExt;
    let raw = crate::rng::os_random::<16>()?;
    let key: String = raw.iter().map(|b| format!("{b:02x}")).collect();
    let tmp = root.join(format!(".{KEY_FILE}.{}", std::process::id()));
    let _ = std::fs::remove_file(&tmp);
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o600)
        .open(&tmp)
        .map_err(|e| io_at(&tmp, e))?;
    let done = f
        .write_all(format!("{key}\n").as_bytes())
        .and_then(|_| f.sync_all())
        .and_then(|_| std::fs::rename(&tmp, root.join(KEY_FILE)));
    if let Err(e) = done {
        let _ = std::fs::remove_file(&tmp);
        return Err(io_at(&root.join(KEY_FILE), e));
    }
    Ok(())
}

/// Removes a data root's runtime directory, and with it every iceoryx2
/// file of the root. Only for when no process of the root runs any more
/// (tests, benchmarks): processes killed with SIGKILL leave their files
/// behind, and when every process of a root is gone nobody else cleans
/// them. Returns whether there was one.
pub fn remove_runtime_of(root: &Path) -> Result<bool, IpcError> {
    match runtime(root) {
        Ok(rt) => Ok(std::fs::remove_dir_all(&rt.dir).is_ok()),
        Err(IpcError::NoDaemon { .. }) => Ok(false),
        Err(e) => Err(e),
    }
}

/// The iceoryx2 configuration of a data root.
pub fn config(root: &Path) -> Result<Config, IpcError> {
    config_of(&runtime(root)?)
}

/// The iceoryx2 configuration of a runtime.
pub fn config_of(rt: &Runtime) -> Result<Config, IpcError> {
    let mut c = Config::default();
    let dir = format!("{}/", rt.dir.display());
    c.global.set_root_path(
        &iceoryx2::prelude::Path::new(dir.as_bytes()).map_err(ipc_err("root path"))?,
    );
    c.global.prefix = FileName::new(b"raed_").map_err(ipc_err("prefix"))?;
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
        .map_err(|e| match shm_free() {
            // iceoryx2 says only "InternalError" when the tmpfs is full.
            Some(free) if free < SHM_LOW => IpcError::Ipc(format!(
                "no space in /dev/shm ({free} bytes free), where every raed process meets: free \
                    some (another user's files?) and try again ({e:?})"
            )),
            _ => IpcError::Ipc(format!("node: {e:?}")),
        })
}

/// Below this many free bytes in /dev/shm, a failed node is blamed on it.
const SHM_LOW: u64 = 1 << 20;

/// Bytes free in /dev/shm for this user (None if it cannot be read).
fn shm_free() -> Option<u64> {
    let mut st = std::mem::MaybeUninit::<libc::statvfs>::uninit();
    // SAFETY: a NUL-terminated path and a buffer statvfs fills on success.
    let r = unsafe { libc::statvfs(c"/dev/shm".as_ptr(), st.as_mut_ptr()) };
    // SAFETY: statvfs returned 0, so it filled the buffer.
    (r == 0).then(|| unsafe { st.assume_init() }).map(|st| st.f_bavail * st.f_frsize)
}

/// Names of the services of a root.
pub mod names {
    pub const CONTROL: &str = "raed/control";
    /// An experiment's steps service in the daemon life `life` (a nonce of
    /// each daemon start, which `OpenWriter` hands the writer with the
    /// name): the publishers of a killed daemon's writers hold its service
    /// open until they notice, and would reach the next daemon's
    /// subscriber under one name for all lives.
    pub fn steps(experiment: &str, life: u64) -> String {
        format!("raed/exp/{experiment}/steps/{life:016x}")
    }
    /// The acknowledgements and rejections of `steps(experiment, life)`.
    pub fn rejects(experiment: &str, life: u64) -> String {
        format!("raed/exp/{experiment}/rejects/{life:016x}")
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
/// Most streams (learners) one root serves at once, by default (`raed
/// start --max-streams`).
pub const MAX_STREAMS: usize = 32;

/// A service name from text.
pub(crate) fn service_name(s: &str) -> Result<ServiceName, IpcError> {
    ServiceName::new(s).map_err(ipc_err("service name"))
}

/// Experiment names: 1-64 characters of [A-Za-z0-9_.-].
pub fn valid_experiment_name(name: &str) -> bool {
    !name.is_empty()
        && name.len() <= 64
        && name.chars().all(|c| c.is_ascii_alphanumeric() || "_.-".contains(c))
}
