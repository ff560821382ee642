//! A data root's daemon-wide state at start: the root lock (one daemon per
//! root), recovery of the archives a crashed daemon left open, removal of
//! dead daemons' rings, and cleaning of stale iceoryx2 resources.

use anyhow::{bail, Context, Result};
use iceoryx2::prelude::*;
use raed_client::archive::{self, ArchiveWriter};
use raed_client::ipc::Svc;
use std::os::unix::fs::{DirBuilderExt, OpenOptionsExt, PermissionsExt};
use std::os::unix::io::AsRawFd;
use std::path::Path;

/// Refuses a root another user could change under the daemon, as ssh
/// refuses such key files: the root, every directory above it and every
/// directory right inside it must belong to this user or the superuser
/// and be writable by nobody else; above the root, a
/// directory writable by all but sticky and the superuser's (`/tmp`) is
/// fine, since nobody else can rename or remove what is in it. Otherwise
/// another user could hide archives, swap `ipc.key` or move
/// `daemon.lock` aside so that a second daemon runs on the same root.
pub fn check_ownership(root: &Path) -> Result<()> {
    use std::os::unix::fs::MetadataExt;
    // SAFETY: geteuid has no preconditions.
    let me = unsafe { libc::geteuid() };
    let root = std::fs::canonicalize(root)
        .with_context(|| format!("cannot resolve the data root {}", root.display()))?;
    let check = |dir: &Path, inside: bool| -> Result<()> {
        let m = std::fs::symlink_metadata(dir)
            .with_context(|| format!("cannot read {}", dir.display()))?;
        let mode = m.mode() & 0o7777;
        // The superuser's (a mount point's `lost+found`) is trusted too.
        let owner_ok = m.uid() == me || m.uid() == 0;
        let sticky_tmp = !inside && m.uid() == 0 && mode & 0o1000 != 0;
        let what = if dir == root { "the data root" } else { "a directory" };
        if !owner_ok {
            bail!(
                "{what} {} belongs to uid {}, not to you (uid {me}): another user could change the \
                    root under the daemon. Use a root of your own (the default is \
                    ~/.local/share/raed), or `chown` it",
                dir.display(),
                m.uid()
            );
        }
        if mode & 0o022 != 0 && !sticky_tmp {
            bail!(
                "{what} {} is writable by others (mode {mode:04o}): another user could change the \
                    root under the daemon. `chmod go-w {}` (or use a root of your own)",
                dir.display(),
                dir.display()
            );
        }
        Ok(())
    };
    for dir in root.ancestors() {
        check(dir, dir.starts_with(&root))?;
    }
    for e in std::fs::read_dir(&root).with_context(|| format!("cannot list {}", root.display()))? {
        let e = e?;
        if e.file_type()?.is_dir() {
            check(&e.path(), true)?;
        }
    }
    Ok(())
}

/// How long `raed start` waits for the root's lock to be let go.
const LOCK_WAIT: std::time::Duration = std::time::Duration::from_secs(5);

/// Takes `<root>/daemon.lock` (flock): one daemon per root. The lock lives
/// as long as the returned file.
pub fn lock_root(root: &Path) -> Result<std::fs::File> {
    // A new root is owner-only; an existing one keeps its mode (its
    // archives are owner-only files whatever the folder's mode).
    std::fs::DirBuilder::new()
        .recursive(true)
        .mode(0o700)
        .create(root)
        .with_context(|| format!("cannot create the data root {}", root.display()))?;
    check_ownership(root)?;
    let path = root.join("daemon.lock");
    // Owner-only: anyone who can open the lock can hold it (flock needs
    // only a descriptor) and keep every daemon off the root.
    let f = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .mode(0o600)
        .open(&path)
        .with_context(|| format!("cannot open {}", path.display()))?;
    if f.metadata()?.permissions().mode() & 0o077 != 0 {
        f.set_permissions(std::fs::Permissions::from_mode(0o600))
            .with_context(|| format!("cannot make {} owner-only", path.display()))?;
    }
    // A daemon killed a moment ago still holds the lock until the kernel
    // has closed its files: wait for that, within a bound, rather than
    // take it for a daemon that runs (`kill -9 $D; raed start` failed so
    // in 11 of 20 tries).
    let since = std::time::Instant::now();
    // SAFETY: a valid fd.
    while unsafe { libc::flock(f.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
        if since.elapsed() >= LOCK_WAIT {
            let pid = std::fs::read_to_string(&path).unwrap_or_default();
            bail!(
                "another raed daemon runs on {} (pid {}; waited {} s for it to end)",
                root.display(),
                pid.trim(),
                LOCK_WAIT.as_secs()
            );
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    f.set_len(0)?;
    use std::io::Write;
    (&f).write_all(std::process::id().to_string().as_bytes())?;
    Ok(f)
}

/// Recovers and seals the archives of experiments a crashed daemon left
/// open (anything past the last committed record is cut), but those of
/// `keep` (ids of archives whose experiments are resumed).
pub fn recover_archives(root: &Path, keep: &[&str]) -> Result<()> {
    for dir in archive::list_archive_dirs(root)? {
        let id = dir.file_name().and_then(|f| f.to_str()).unwrap_or_default();
        if dir.join(archive::SEAL_FILE).exists() || keep.contains(&id) {
            continue;
        }
        recover_one(&dir);
    }
    Ok(())
}

/// Recovers and seals one archive a crashed writer left open.
pub fn recover_one(dir: &Path) {
    match ArchiveWriter::recover_and_seal(dir) {
        Ok((rec, seal)) => eprintln!(
            "raed: recovered {}: {} episodes, {} steps kept, {} uncommitted bytes cut",
            dir.display(),
            seal.episodes,
            seal.steps,
            rec.bytes_cut
        ),
        Err(e) => eprintln!("raed: cannot recover {}: {e}", dir.display()),
    }
}

/// Removes the rings (`raed-<pid>-<n>-<experiment>`) of daemons that died
/// without cleaning up.
pub fn remove_dead_rings(shm_dir: &Path) {
    let Ok(rd) = std::fs::read_dir(shm_dir) else { return };
    for e in rd.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let pid = name
            .strip_prefix("raed-")
            .and_then(|r| r.split('-').next())
            .and_then(|p| p.parse::<u32>().ok());
        if let Some(pid) = pid.filter(|&p| p != std::process::id() && !pid_alive(p)) {
            let _ = std::fs::remove_file(e.path());
            eprintln!("raed: removed the ring {name} of dead daemon {pid}");
        }
    }
}

/// Whether a process exists and runs (a zombie does not: see
/// [`raed_client::ipc::process_alive`]).
pub fn pid_alive(pid: u32) -> bool {
    pid == 0 || raed_client::ipc::process_alive(pid)
}

/// Runs `create` until it succeeds, cleaning up the resources of dead
/// processes between tries (a daemon killed earlier leaves its services
/// behind; this daemon holds the root's lock, so whatever it finds is
/// stale; a live holder is not waited for). Gives up after about 0.5 s.
pub fn create_cleaning_stale<T, E: std::fmt::Debug>(
    node: &Node<Svc>,
    mut create: impl FnMut() -> Result<T, E>,
) -> Result<T, E> {
    let mut tries = 0;
    loop {
        match create() {
            Ok(t) => return Ok(t),
            Err(e) if tries >= 5 => return Err(e),
            Err(_) => {
                tries += 1;
                let _ = node.try_cleanup_dead_nodes();
                let _ = Node::<Svc>::list(node.config(), |state| {
                    if let NodeState::Dead(view) = state {
                        let _ = view.try_remove_stale_resources();
                    }
                    CallbackProgression::Continue
                });
                std::thread::sleep(std::time::Duration::from_millis(100));
            }
        }
    }
}

/// At a clean stop, removes the root's runtime directory (every iceoryx2
/// file and ring of the root) when no other process of the root still has
/// a node there; a live client, or one whose state cannot be read, keeps
/// it. (Without this, the files of the root would stay in /dev/shm until
/// the next daemon's dead-node cleanup.)
pub fn remove_runtime_if_unused(rt: &raed_client::ipc::Runtime, config: &iceoryx2::config::Config) {
    let mut others = 0;
    let listed = Node::<Svc>::list(config, |state| {
        if !matches!(state, NodeState::Dead(_)) {
            others += 1;
        }
        CallbackProgression::Continue
    });
    if listed.is_ok() && others == 0 && std::fs::remove_dir_all(&rt.dir).is_ok() {
        eprintln!("raed: removed the runtime directory {}", rt.dir.display());
    }
}

/// What [`clean`] found in a root's runtime directory and did.
#[derive(Debug, Default)]
pub struct Cleaned {
    /// The runtime directory, if the root has one.
    pub dir: Option<std::path::PathBuf>,
    /// Bytes of its files before and after.
    pub bytes_before: u64,
    pub bytes_after: u64,
    /// iceoryx2 nodes of processes still alive (clients of the dead daemon):
    /// their files stay, and the directory with them.
    pub live: usize,
    /// Whether the directory itself is gone.
    pub removed: bool,
}

/// Bytes of the files under `dir` (what they hold of /dev/shm).
fn bytes_under(dir: &Path) -> u64 {
    use std::os::unix::fs::MetadataExt;
    let Ok(rd) = std::fs::read_dir(dir) else { return 0 };
    rd.flatten()
        .map(|e| match e.file_type() {
            Ok(t) if t.is_dir() => bytes_under(&e.path()),
            _ => e.metadata().map(|m| m.blocks() * 512).unwrap_or(0),
        })
        .sum()
}

/// `raed clean`: takes the root's lock (so it refuses while a daemon
/// runs, and no daemon starts meanwhile), then removes what dead
/// processes of the root left in /dev/shm: the files of dead iceoryx2
/// nodes, the rings of dead daemons and, when no process of the root is
/// left, the whole runtime directory. A daemon killed by a signal leaves
/// its files until its successor starts; this is for a root that gets
/// none.
pub fn clean(root: &Path) -> Result<Cleaned> {
    if !root.is_dir() {
        bail!("no data root at {}", root.display());
    }
    let _lock = lock_root(root).context(
        "raed clean is for a root whose daemon is gone (a running daemon cleans up after dead \
            processes itself, and everything at its clean stop)",
    )?;
    let rt = match raed_client::ipc::runtime(root) {
        Ok(rt) => rt,
        Err(raed_client::ipc::IpcError::NoDaemon { .. }) => return Ok(Cleaned::default()),
        Err(e) => return Err(anyhow::anyhow!("{e}")),
    };
    let mut out = Cleaned {
        dir: Some(rt.dir.clone()),
        bytes_before: bytes_under(&rt.dir),
        ..Cleaned::default()
    };
    let config = raed_client::ipc::config_of(&rt).map_err(|e| anyhow::anyhow!("{e}"))?;
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    let listed = Node::<Svc>::list(&config, |state| {
        match state {
            NodeState::Dead(view) => {
                let _ = view.try_remove_stale_resources();
            }
            _ => out.live += 1,
        }
        CallbackProgression::Continue
    });
    remove_dead_rings(&rt.dir);
    if listed.is_ok() && out.live == 0 {
        std::fs::remove_dir_all(&rt.dir)
            .with_context(|| format!("cannot remove {}", rt.dir.display()))?;
        out.removed = true;
    } else {
        out.bytes_after = bytes_under(&rt.dir);
    }
    Ok(out)
}
