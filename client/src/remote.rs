//! Clients on other hosts: where a client finds its daemon ([`Endpoint`]),
//! and the Zenoh session it reaches a remote one through ([`Link`]).
//!
//! A client talks to the daemon of a data root on its own host through
//! iceoryx2 (zero copy), or, with `RAED_CONNECT=tcp/HOST:PORT` in its
//! environment (or an [`Endpoint::Remote`] given explicitly), to a daemon
//! started with `raed start --listen tcp/HOST:PORT` on another host,
//! through Eclipse Zenoh. The client faces ([`crate::ipc::control`],
//! [`crate::ipc::actor`], [`crate::ipc::learner`], [`crate::ipc::params`])
//! are the same types either way; the messages are the same bytes (the
//! control JSON, the columnar chunks, the batch responses); only their
//! transport differs. The daemon's side is its gateway (raed-server's
//! `gateway` module), a local client of the daemon that relays these keys:
//!
//! | key | what | who |
//! |---|---|---|
//! | `raed/daemon/<pid>/<instance>` | liveliness token of the daemon | gateway |
//! | `raed/ctl` | control requests and their answers (queries) | gateway answers |
//! | `raed/steps/<exp>/<actor>` | an actor's chunks, in order (puts) | remote writers |
//! | `raed/writer/<exp>/<actor>` | liveliness token of a remote writer | remote writers |
//! | `raed/fb/<exp>` | acknowledgements and rejections (puts) | gateway |
//! | `raed/stream/<id>` | batch requests and their responses (queries) | gateway answers |
//! | `raed/learner/<id>` | liveliness token of a remote stream | remote learners |
//! | `raed/params/<exp>` | policy parameters, newest wins (puts, and the latest by query) | both |
//!
//! Every key ends in names that raed validates (experiment names are
//! `[A-Za-z0-9_.-]`, actors and streams are numbers), so no key of one
//! experiment matches another's.

use crate::ipc::IpcError;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, Weak};
use std::time::{Duration, Instant};
use zenoh::Wait;

/// The environment variable that points every client at a remote daemon.
pub const CONNECT_ENV: &str = "RAED_CONNECT";

/// The Zenoh lease: how long a silent link stays open before either side
/// closes it, and so how soon a host that vanished (power, cable) is
/// noticed. Longer than the link cuts raed rides out without a resend (the
/// TCP connection survives them, and Zenoh's reliable channel delivers
/// what was queued).
pub const LEASE: Duration = Duration::from_secs(15);

/// Where a client's daemon is.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Endpoint {
    /// The daemon of a data root on this host (iceoryx2).
    Local(PathBuf),
    /// A daemon on another host, at a Zenoh locator (`tcp/HOST:PORT`).
    Remote(Locator),
}

impl Endpoint {
    /// `Remote` when `RAED_CONNECT` is set (and not empty), or when `root`
    /// itself is written `tcp/HOST:PORT` (so that a client given a root
    /// can be given a remote daemon instead: `raed.connect("tcp/...")`);
    /// else the local daemon of `root`.
    pub fn from_env(root: &Path) -> Result<Endpoint, IpcError> {
        match std::env::var(CONNECT_ENV) {
            Ok(s) if !s.trim().is_empty() => Ok(Endpoint::Remote(Locator::parse(s.trim())?)),
            _ => match root.to_str().filter(|r| r.starts_with("tcp/")) {
                Some(r) => Ok(Endpoint::Remote(Locator::parse(r)?)),
                None => Ok(Endpoint::Local(root.to_path_buf())),
            },
        }
    }

    /// How errors name it: the root's path, or the locator.
    pub fn path(&self) -> PathBuf {
        match self {
            Endpoint::Local(root) => root.clone(),
            Endpoint::Remote(l) => PathBuf::from(l.as_str()),
        }
    }
}

impl std::fmt::Display for Endpoint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Endpoint::Local(root) => write!(f, "{}", root.display()),
            Endpoint::Remote(l) => write!(f, "{}", l.as_str()),
        }
    }
}

/// A Zenoh locator raed accepts: `tcp/HOST:PORT`.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub struct Locator(String);

impl Locator {
    /// Checks the form `tcp/HOST:PORT` (HOST a name, an IPv4 address or
    /// a bracketed IPv6 address; PORT 1-65535).
    pub fn parse(s: &str) -> Result<Locator, IpcError> {
        let bad = |why: &str| {
            IpcError::Protocol(format!(
                "`{s}` is not an endpoint raed accepts ({why}); write tcp/HOST:PORT, e.g. tcp/10.0.0.2:7447"
            ))
        };
        let rest = s.strip_prefix("tcp/").ok_or_else(|| bad("it must begin with tcp/"))?;
        let (host, port) = rest.rsplit_once(':').ok_or_else(|| bad("it has no :PORT"))?;
        let port: u16 = port.parse().map_err(|_| bad("the port is not a number of 1-65535"))?;
        if port == 0 {
            return Err(bad("the port is 0"));
        }
        let host_ok = match host.strip_prefix('[').and_then(|h| h.strip_suffix(']')) {
            Some(v6) => v6.parse::<std::net::Ipv6Addr>().is_ok(),
            None => {
                !host.is_empty()
                    && host.len() <= 253
                    && host.chars().all(|c| c.is_ascii_alphanumeric() || ".-_".contains(c))
            }
        };
        if !host_ok {
            return Err(bad("the host is not a name or an address"));
        }
        Ok(Locator(s.to_string()))
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }

    /// The host part, without brackets.
    pub fn host(&self) -> &str {
        let rest = &self.0["tcp/".len()..];
        let host = rest.rsplit_once(':').map_or(rest, |(h, _)| h);
        host.trim_start_matches('[').trim_end_matches(']')
    }

    /// Whether the host is a loopback address (or `localhost`).
    pub fn is_loopback(&self) -> bool {
        let h = self.host();
        h == "localhost" || h.parse::<std::net::IpAddr>().is_ok_and(|a| a.is_loopback())
    }
}

/// The keys of the remote protocol (see the module's table).
pub mod keys {
    pub const CONTROL: &str = "raed/ctl";
    pub const DAEMONS: &str = "raed/daemon/*/*";
    pub fn daemon(pid: u32, instance: u64) -> String {
        format!("raed/daemon/{pid}/{instance:016x}")
    }
    pub fn steps(experiment: &str, actor: u64) -> String {
        format!("raed/steps/{experiment}/{actor:016x}")
    }
    pub const ALL_STEPS: &str = "raed/steps/*/*";
    pub fn writer(experiment: &str, actor: u64) -> String {
        format!("raed/writer/{experiment}/{actor:016x}")
    }
    pub const ALL_WRITERS: &str = "raed/writer/*/*";
    pub fn feedback(experiment: &str) -> String {
        format!("raed/fb/{experiment}")
    }
    pub fn stream(id: u64) -> String {
        format!("raed/stream/{id}")
    }
    pub fn learner(id: u64) -> String {
        format!("raed/learner/{id}")
    }
    pub fn params(experiment: &str) -> String {
        format!("raed/params/{experiment}")
    }
    pub const ALL_PARAMS: &str = "raed/params/*";

    /// The last chunk of a key (an experiment, an actor, a stream).
    pub fn last(key: &str) -> &str {
        key.rsplit('/').next().unwrap_or("")
    }
    /// The chunk before the last.
    pub fn second_last(key: &str) -> &str {
        key.rsplit('/').nth(1).unwrap_or("")
    }
}

/// The Zenoh configuration every raed session starts from: no multicast
/// scouting and no gossip (a session reaches exactly the endpoints it is
/// given), and raed's lease.
fn base_config() -> Result<zenoh::Config, IpcError> {
    let mut c = zenoh::Config::default();
    let set = |c: &mut zenoh::Config, k: &str, v: &str| {
        c.insert_json5(k, v).map_err(|e| IpcError::Protocol(format!("zenoh config {k}: {e}")))
    };
    set(&mut c, "scouting/multicast/enabled", "false")?;
    set(&mut c, "scouting/gossip/enabled", "false")?;
    set(&mut c, "transport/link/tx/lease", &LEASE.as_millis().to_string())?;
    // Adminspace and timestamps are not used.
    set(&mut c, "adminspace/enabled", "false")?;
    Ok(c)
}

/// The configuration of a daemon's gateway session: a router listening
/// on `listen`.
pub fn daemon_config(listen: &[Locator]) -> Result<zenoh::Config, IpcError> {
    let mut c = base_config()?;
    let eps: Vec<&str> = listen.iter().map(|l| l.as_str()).collect();
    let eps = serde_json::to_string(&eps).map_err(|e| IpcError::Protocol(e.to_string()))?;
    let set = |c: &mut zenoh::Config, k: &str, v: &str| {
        c.insert_json5(k, v).map_err(|e| IpcError::Protocol(format!("zenoh config {k}: {e}")))
    };
    set(&mut c, "mode", "\"router\"")?;
    set(&mut c, "listen/endpoints", &eps)?;
    set(&mut c, "connect/endpoints", "[]")?;
    // A port another process holds is an error at start, not a retry.
    set(&mut c, "listen/exit_on_failure", "true")?;
    Ok(c)
}

/// The configuration of a client session connected to `at`: it fails at
/// once when nothing answers there, and once open reconnects on its own
/// after a cut.
fn client_config(at: &Locator) -> Result<zenoh::Config, IpcError> {
    let mut c = base_config()?;
    let eps =
        serde_json::to_string(&[at.as_str()]).map_err(|e| IpcError::Protocol(e.to_string()))?;
    let set = |c: &mut zenoh::Config, k: &str, v: &str| {
        c.insert_json5(k, v).map_err(|e| IpcError::Protocol(format!("zenoh config {k}: {e}")))
    };
    set(&mut c, "mode", "\"client\"")?;
    set(&mut c, "connect/endpoints", &eps)?;
    set(&mut c, "listen/endpoints", "[]")?;
    set(&mut c, "connect/timeout_ms", "5000")?;
    set(&mut c, "connect/exit_on_failure", "true")?;
    Ok(c)
}

/// The daemon a link sees: its pid and its instance (drawn at each
/// start, so that a daemon restarted under the same pid is told apart).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DaemonId {
    pub pid: u32,
    pub instance: u64,
}

impl DaemonId {
    fn from_key(key: &str) -> Option<DaemonId> {
        let instance = u64::from_str_radix(keys::last(key), 16).ok()?;
        let pid = keys::second_last(key).parse().ok()?;
        Some(DaemonId { pid, instance })
    }
}

/// One process's Zenoh session to a remote daemon, shared by every client
/// face of the process that connects there, and what it sees of the
/// daemon (its liveliness token).
pub struct Link {
    pub(crate) session: zenoh::Session,
    pub(crate) at: Locator,
    daemons: Arc<Mutex<Vec<DaemonId>>>,
    _watch: zenoh::pubsub::Subscriber<()>,
}

impl std::fmt::Debug for Link {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Link").field("at", &self.at).finish()
    }
}

static LINKS: Mutex<Vec<(Locator, u32, Weak<Link>)>> = Mutex::new(Vec::new());

fn unreachable(at: &Locator, why: impl std::fmt::Display) -> IpcError {
    IpcError::Unreachable { endpoint: at.as_str().to_string(), detail: why.to_string() }
}

impl Link {
    /// The process's link to `at`, opened on first use. A process forked
    /// from one that had a link opens its own (a Zenoh session's threads
    /// do not survive a fork).
    pub fn to(at: &Locator) -> Result<Arc<Link>, IpcError> {
        let pid = std::process::id();
        let mut links = LINKS.lock().unwrap_or_else(|p| p.into_inner());
        links.retain(|(_, p, w)| *p == pid && w.strong_count() > 0);
        if let Some(l) = links.iter().find(|(l, _, _)| l == at).and_then(|(_, _, w)| w.upgrade()) {
            return Ok(l);
        }
        let link = Arc::new(Link::open(at)?);
        links.push((at.clone(), pid, Arc::downgrade(&link)));
        Ok(link)
    }

    fn open(at: &Locator) -> Result<Link, IpcError> {
        let session = zenoh::open(client_config(at)?).wait().map_err(|e| unreachable(at, e))?;
        let daemons: Arc<Mutex<Vec<DaemonId>>> = Arc::default();
        let seen = daemons.clone();
        let watch = session
            .liveliness()
            .declare_subscriber(keys::DAEMONS)
            .history(true)
            .callback(move |s: zenoh::sample::Sample| {
                let Some(id) = DaemonId::from_key(s.key_expr().as_str()) else { return };
                let mut d = seen.lock().unwrap_or_else(|p| p.into_inner());
                d.retain(|x| *x != id);
                if s.kind() == zenoh::sample::SampleKind::Put {
                    d.push(id);
                }
            })
            .wait()
            .map_err(|e| unreachable(at, e))?;
        let link = Link { session, at: at.clone(), daemons, _watch: watch };
        // The token's history arrives shortly after the subscription.
        let deadline = Instant::now() + Duration::from_secs(5);
        while link.daemon().is_none() && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(5));
        }
        if link.daemon().is_none() {
            return Err(unreachable(at, "a Zenoh router answers there, but no raed daemon"));
        }
        Ok(link)
    }

    /// The daemon seen now, if any (the newest, if two are: a restarted
    /// daemon's token may be seen before its predecessor's goes).
    pub fn daemon(&self) -> Option<DaemonId> {
        self.daemons.lock().unwrap_or_else(|p| p.into_inner()).last().copied()
    }

    /// Waits until a daemon other than `not` is seen (or any, with
    /// `None`), until `deadline`.
    pub fn wait_daemon(&self, not: Option<DaemonId>, deadline: Instant) -> Option<DaemonId> {
        loop {
            match self.daemon() {
                Some(d) if Some(d) != not => return Some(d),
                _ if Instant::now() >= deadline => return None,
                _ => std::thread::sleep(Duration::from_millis(20)),
            }
        }
    }

    pub fn locator(&self) -> &Locator {
        &self.at
    }

    /// The Zenoh session (for the client faces).
    pub fn session(&self) -> &zenoh::Session {
        &self.session
    }
}

/// Converts a Zenoh error of a remote call.
pub(crate) fn zerr<'a>(at: &'a Locator, what: &str) -> impl FnOnce(zenoh::Error) -> IpcError + 'a {
    let what = what.to_string();
    move |e| unreachable(at, format!("{what}: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn locators_are_checked() {
        for ok in ["tcp/127.0.0.1:7447", "tcp/gpu-box.lab:1", "tcp/[::1]:65535"] {
            assert!(Locator::parse(ok).is_ok(), "{ok}");
        }
        for bad in [
            "127.0.0.1:7447",
            "udp/1.2.3.4:5",
            "tcp/host",
            "tcp/:7447",
            "tcp/h:0",
            "tcp/h:99999",
            "tcp/a b:1",
            "tcp/[zz]:1",
        ] {
            let e = Locator::parse(bad).unwrap_err().to_string();
            assert!(e.contains("tcp/HOST:PORT"), "{bad}: {e}");
        }
        assert!(Locator::parse("tcp/127.0.0.5:1").unwrap().is_loopback());
        assert!(Locator::parse("tcp/localhost:1").unwrap().is_loopback());
        assert!(Locator::parse("tcp/[::1]:1").unwrap().is_loopback());
        assert!(!Locator::parse("tcp/10.0.0.1:1").unwrap().is_loopback());
        assert!(!Locator::parse("tcp/0.0.0.0:1").unwrap().is_loopback());
    }

    #[test]
    fn daemon_tokens_name_pid_and_instance() {
        let k = keys::daemon(42, 0xabc);
        assert_eq!(DaemonId::from_key(&k), Some(DaemonId { pid: 42, instance: 0xabc }));
        assert_eq!(DaemonId::from_key("raed/daemon/x/1"), None);
    }
}
