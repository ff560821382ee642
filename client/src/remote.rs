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
//! | `raed/ctl/<role>` | control requests and their answers (queries), by the client's role | gateway answers |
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
            _ => match root.to_str().filter(|r| r.starts_with("tcp/") || r.starts_with("tls/")) {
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

/// A Zenoh locator raed accepts: `tcp/HOST:PORT`, or `tls/HOST:PORT`
/// (TLS with client certificates, see [`Credentials`]).
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub struct Locator(String);

impl Locator {
    /// Checks the form `tcp/HOST:PORT` or `tls/HOST:PORT` (HOST a name,
    /// an IPv4 address or a bracketed IPv6 address; PORT 1-65535).
    pub fn parse(s: &str) -> Result<Locator, IpcError> {
        let bad = |why: &str| {
            IpcError::Protocol(format!(
                "`{s}` is not an endpoint raed accepts ({why}); write tcp/HOST:PORT or \
                    tls/HOST:PORT, e.g. tls/10.0.0.2:7447"
            ))
        };
        let rest = s
            .strip_prefix("tcp/")
            .or_else(|| s.strip_prefix("tls/"))
            .ok_or_else(|| bad("it must begin with tcp/ or tls/"))?;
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

    /// Whether it is a TLS endpoint.
    pub fn is_tls(&self) -> bool {
        self.0.starts_with("tls/")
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

/// The environment variable that names a client's credentials directory.
pub const CREDENTIALS_ENV: &str = "RAED_CREDENTIALS";

/// What a remote client may do, as its credentials say (the daemon
/// enforces it: Zenoh's access control on the keys, and the gateway on
/// the control requests).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    /// Publish steps, read params.
    Actor,
    /// Open streams, publish params.
    Learner,
    /// Control: create, close, status, and everything the others may.
    Admin,
}

impl Role {
    pub const ALL: [Role; 3] = [Role::Actor, Role::Learner, Role::Admin];

    pub fn name(self) -> &'static str {
        match self {
            Role::Actor => "actor",
            Role::Learner => "learner",
            Role::Admin => "admin",
        }
    }

    pub fn parse(s: &str) -> Option<Role> {
        Role::ALL.into_iter().find(|r| r.name() == s)
    }
}

/// A client's credentials: a directory `raed remote client` wrote, with
/// the CA's certificate (`ca.pem`), the client's certificate and key
/// (`cert.pem`, `key.pem`, owner-only) and `client.json` (its name and
/// role).
#[derive(Clone, Debug)]
pub struct Credentials {
    pub dir: PathBuf,
    pub name: String,
    pub role: Role,
}

/// The `client.json` of a credentials directory.
#[derive(serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClientFile {
    pub name: String,
    pub role: Role,
}

impl Credentials {
    /// The credentials `RAED_CREDENTIALS` names, if set.
    pub fn from_env() -> Result<Option<Credentials>, IpcError> {
        match std::env::var_os(CREDENTIALS_ENV) {
            Some(d) if !d.is_empty() => Credentials::load(Path::new(&d)).map(Some),
            _ => Ok(None),
        }
    }

    /// Reads a credentials directory, checking that its files are there.
    pub fn load(dir: &Path) -> Result<Credentials, IpcError> {
        let bad = |why: String| {
            IpcError::Protocol(format!(
                "credentials {}: {why} (write them with `raed remote client NAME --role ROLE --out \
                    DIR` on the daemon's host)",
                dir.display()
            ))
        };
        let text = std::fs::read_to_string(dir.join("client.json"))
            .map_err(|e| bad(format!("client.json: {e}")))?;
        let f: ClientFile =
            serde_json::from_str(&text).map_err(|e| bad(format!("client.json: {e}")))?;
        for file in ["ca.pem", "cert.pem", "key.pem"] {
            if !dir.join(file).is_file() {
                return Err(bad(format!("{file} is missing")));
            }
        }
        Ok(Credentials { dir: dir.to_path_buf(), name: f.name, role: f.role })
    }
}

/// The keys of the remote protocol (see the module's table).
pub mod keys {
    use super::Role;
    /// The control key of clients of `role` (each role its own, so that
    /// Zenoh's access control can tell them apart).
    pub fn control(role: Role) -> String {
        format!("raed/ctl/{}", role.name())
    }
    pub(crate) const DAEMONS: &str = "raed/daemon/*/*";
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
    // Zenoh's default (10 s) would end a query a cut link holds up for
    // longer, its answer lost: raed's calls bound their own waits.
    set(&mut c, "queries_default_timeout", "120000")?;
    // Adminspace and timestamps are not used.
    set(&mut c, "adminspace/enabled", "false")?;
    Ok(c)
}

fn set(c: &mut zenoh::Config, k: &str, v: &str) -> Result<(), IpcError> {
    c.insert_json5(k, v).map_err(|e| IpcError::Protocol(format!("zenoh config {k}: {e}")))
}

fn json<T: serde::Serialize>(v: &T) -> Result<String, IpcError> {
    serde_json::to_string(v).map_err(|e| IpcError::Protocol(e.to_string()))
}

fn path_str(p: &Path) -> Result<String, IpcError> {
    p.to_str()
        .map(str::to_string)
        .ok_or_else(|| IpcError::Protocol(format!("{} is not UTF-8", p.display())))
}

/// A daemon's TLS: its CA, certificate and key, and the common names of
/// the client certificates it issued, by role.
#[derive(Clone, Debug)]
pub struct ServerTls {
    pub ca: PathBuf,
    pub cert: PathBuf,
    pub key: PathBuf,
    pub clients: Vec<(String, Role)>,
}

/// What each role may send in (ingress), by key; everything may go out to
/// every client (what it asked for; Zenoh routes nothing else to it).
fn acl_rules(role: Role) -> Vec<(Vec<&'static str>, Vec<String>)> {
    let daemon = vec!["raed/daemon/**".to_string()];
    let watch = (vec!["declare_liveliness_subscriber", "liveliness_query"], daemon);
    let ctl = (vec!["query"], vec![keys::control(role)]);
    match role {
        Role::Actor => vec![
            watch,
            ctl,
            (vec!["put"], vec!["raed/steps/**".into()]),
            (vec!["liveliness_token"], vec!["raed/writer/**".into()]),
            (vec!["declare_subscriber"], vec!["raed/fb/**".into(), "raed/params/**".into()]),
            (vec!["query"], vec!["raed/params/**".into()]),
        ],
        Role::Learner => vec![
            watch,
            ctl,
            (vec!["query"], vec!["raed/stream/**".into(), "raed/params/**".into()]),
            (vec!["liveliness_token"], vec!["raed/learner/**".into()]),
            (vec!["put"], vec!["raed/params/**".into()]),
            (vec!["declare_subscriber"], vec!["raed/params/**".into()]),
        ],
        // Everything: the host that runs studies runs their actors and
        // learners under its credentials too.
        Role::Admin => vec![(
            vec![
                "put",
                "delete",
                "declare_subscriber",
                "query",
                "declare_queryable",
                "liveliness_token",
                "declare_liveliness_subscriber",
                "liveliness_query",
            ],
            vec!["raed/**".into()],
        )],
    }
}

/// Zenoh's access control for `tls`: deny by default; each issued
/// certificate's common name is a subject of its role.
fn access_control(tls: &ServerTls) -> Result<String, IpcError> {
    use serde_json::json;
    let all = [
        "put",
        "delete",
        "declare_subscriber",
        "query",
        "declare_queryable",
        "reply",
        "liveliness_token",
        "declare_liveliness_subscriber",
        "liveliness_query",
    ];
    let mut rules = vec![json!({
        "id": "out",
        "messages": all,
        "flows": ["egress"],
        "permission": "allow",
        "key_exprs": ["raed/**"],
    })];
    let (mut subjects, mut policies) = (Vec::new(), Vec::new());
    for role in Role::ALL {
        let names: Vec<&str> =
            tls.clients.iter().filter(|(_, r)| *r == role).map(|(n, _)| n.as_str()).collect();
        if names.is_empty() {
            continue;
        }
        let mut ids = vec!["out".to_string()];
        for (i, (messages, key_exprs)) in acl_rules(role).into_iter().enumerate() {
            let id = format!("{}-{i}", role.name());
            rules.push(json!({
                "id": id,
                "messages": messages,
                "flows": ["ingress"],
                "permission": "allow",
                "key_exprs": key_exprs,
            }));
            ids.push(id);
        }
        subjects.push(json!({"id": role.name(), "cert_common_names": names}));
        policies.push(json!({"rules": ids, "subjects": [role.name()]}));
    }
    json(&json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }))
}

/// The configuration of a daemon's gateway session: a router listening
/// on `listen`; with `tls`, TLS endpoints demand a client certificate of
/// the daemon's CA, and the access control follows the certificates'
/// roles.
pub fn daemon_config(
    listen: &[Locator],
    tls: Option<&ServerTls>,
) -> Result<zenoh::Config, IpcError> {
    let mut c = base_config()?;
    let eps: Vec<&str> = listen.iter().map(|l| l.as_str()).collect();
    set(&mut c, "mode", "\"router\"")?;
    set(&mut c, "listen/endpoints", &json(&eps)?)?;
    set(&mut c, "connect/endpoints", "[]")?;
    // A port another process holds is an error at start, not a retry.
    set(&mut c, "listen/exit_on_failure", "true")?;
    if let Some(t) = tls {
        set(&mut c, "transport/link/tls/root_ca_certificate", &json(&path_str(&t.ca)?)?)?;
        set(&mut c, "transport/link/tls/listen_certificate", &json(&path_str(&t.cert)?)?)?;
        set(&mut c, "transport/link/tls/listen_private_key", &json(&path_str(&t.key)?)?)?;
        set(&mut c, "transport/link/tls/enable_mtls", "true")?;
        set(&mut c, "access_control", &access_control(t)?)?;
    }
    Ok(c)
}

/// The configuration of a client session connected to `at`: it fails at
/// once when nothing answers there, and once open reconnects on its own
/// after a cut. A TLS endpoint needs `creds`.
fn client_config(at: &Locator, creds: Option<&Credentials>) -> Result<zenoh::Config, IpcError> {
    let mut c = base_config()?;
    set(&mut c, "mode", "\"client\"")?;
    set(&mut c, "connect/endpoints", &json(&[at.as_str()])?)?;
    set(&mut c, "listen/endpoints", "[]")?;
    set(&mut c, "connect/timeout_ms", "5000")?;
    set(&mut c, "connect/exit_on_failure", "true")?;
    if at.is_tls() {
        let Some(cr) = creds else {
            return Err(IpcError::Protocol(format!(
                "{} is a TLS endpoint: set {CREDENTIALS_ENV} to a credentials directory (`raed \
                    remote client` writes one)",
                at.as_str()
            )));
        };
        let f = |n: &str| json(&path_str(&cr.dir.join(n))?);
        set(&mut c, "transport/link/tls/root_ca_certificate", &f("ca.pem")?)?;
        set(&mut c, "transport/link/tls/connect_certificate", &f("cert.pem")?)?;
        set(&mut c, "transport/link/tls/connect_private_key", &f("key.pem")?)?;
        set(&mut c, "transport/link/tls/enable_mtls", "true")?;
    }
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
    /// The role its credentials give (admin without credentials, on an
    /// insecure loopback daemon).
    role: Role,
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
        let creds = Credentials::from_env()?;
        let role = match (&creds, at.is_tls()) {
            (Some(c), true) => c.role,
            _ => Role::Admin,
        };
        let session = zenoh::open(client_config(at, creds.as_ref())?)
            .wait()
            .map_err(|e| unreachable(at, e))?;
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
        let link = Link { session, at: at.clone(), role, daemons, _watch: watch };
        // The token's history arrives shortly after the subscription.
        let deadline = Instant::now() + Duration::from_secs(5);
        while link.daemon().is_none() && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(5));
        }
        if link.daemon().is_none() {
            return Err(unreachable(
                at,
                "a Zenoh router answers there, but no raed daemon is seen (or these credentials \
                    may not see it)",
            ));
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
    pub(crate) fn wait_daemon(&self, not: Option<DaemonId>, deadline: Instant) -> Option<DaemonId> {
        loop {
            match self.daemon() {
                Some(d) if Some(d) != not => return Some(d),
                _ if Instant::now() >= deadline => return None,
                _ => std::thread::sleep(Duration::from_millis(20)),
            }
        }
    }

    pub(crate) fn locator(&self) -> &Locator {
        &self.at
    }

    /// The role this link's requests go as.
    pub fn role(&self) -> Role {
        self.role
    }

    /// The Zenoh session (for the client faces).
    pub fn session(&self) -> &zenoh::Session {
        &self.session
    }
}

/// Copies the bytes `from..from + out.len()` of the concatenation of
/// `slices` (the pieces a Zenoh payload arrived in, `ZBytes::slices`)
/// into `out`, with no joined copy first; false when the slices end first.
pub fn copy_range<'a>(slices: impl Iterator<Item = &'a [u8]>, from: usize, out: &mut [u8]) -> bool {
    // `pos`: where the slice at hand begins in the concatenation; `done`:
    // the bytes of `out` written, which end at `from + done`.
    let (mut pos, mut done) = (0usize, 0usize);
    for s in slices {
        if done == out.len() {
            break;
        }
        let end = pos + s.len();
        if end > from + done {
            let start = from + done - pos;
            let k = (s.len() - start).min(out.len() - done);
            out[done..done + k].copy_from_slice(&s[start..start + k]);
            done += k;
        }
        pos = end;
    }
    done == out.len()
}

/// Converts a Zenoh error of a remote call.
pub(crate) fn zerr<'a>(at: &'a Locator, what: &str) -> impl FnOnce(zenoh::Error) -> IpcError + 'a {
    let what = what.to_string();
    move |e| unreachable(at, format!("{what}: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every range of a buffer, copied from every cut of it into pieces,
    /// is the range itself; a range past the end is refused.
    #[test]
    fn a_range_is_copied_from_pieces_as_from_the_whole() {
        let whole: Vec<u8> = (0..200u8).collect();
        for cuts in [vec![], vec![1], vec![64], vec![3, 70, 71, 199], vec![100, 150]] {
            let mut pieces = Vec::new();
            let mut at = 0;
            for &c in cuts.iter().chain([whole.len()].iter()) {
                pieces.push(&whole[at..c]);
                at = c;
            }
            for (from, len) in [(0, 64), (64, 136), (5, 1), (63, 100), (0, 200), (199, 1), (7, 0)] {
                let mut out = vec![0u8; len];
                assert!(copy_range(pieces.iter().copied(), from, &mut out), "{cuts:?} {from}");
                assert_eq!(out, &whole[from..from + len], "{cuts:?} {from} {len}");
            }
            let mut out = vec![0u8; 10];
            assert!(!copy_range(pieces.iter().copied(), 195, &mut out), "{cuts:?}");
        }
    }

    #[test]
    fn locators_are_checked() {
        for ok in
            ["tcp/127.0.0.1:7447", "tcp/gpu-box.lab:1", "tcp/[::1]:65535", "tls/10.0.0.2:7447"]
        {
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
            assert!(e.contains("tcp/HOST:PORT or tls/HOST:PORT"), "{bad}: {e}");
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
