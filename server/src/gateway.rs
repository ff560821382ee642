//! The gateway: the daemon's face to clients on other hosts, over Zenoh
//! (`raed start --listen tcp/HOST:PORT`). It runs inside the daemon's
//! process and is a local client of the daemon like any other: each
//! message it relays goes through the same control service, steps
//! service, stream services and params services, so validation, status
//! codes and errors are the daemon's own, and the daemon's threads know
//! nothing of the network. Keys and what travels on them: the table in
//! [`raed_client::remote`].
//!
//! Threads, each owning its iceoryx2 ports (which stay on their thread):
//!
//! - control workers, answering `raed/ctl` queries through a local
//!   control client each (a slow barrier holds one worker, not all);
//! - the steps relay: remote writers' chunks, in arrival order, into one
//!   publisher per experiment, and the experiment's feedback back out. It
//!   drops a chunk it already relayed (a writer's resend after a cut) or
//!   one past a gap (the writer sends the missing ones again), so the
//!   daemon sees each writer's chunks once and in order. A remote writer's
//!   pid means nothing here: the relay stamps its own, and ends a writer's
//!   open episode as truncated when the writer's liveliness token goes
//!   (its process died, or its host was silent for the Zenoh lease);
//! - one thread per remote stream, holding a local stream and answering
//!   the learner's batch queries in order, with the batch placed on a
//!   64-byte line of the learner's receive buffer;
//! - the params relay: remote learners' parameters into the local params
//!   service, and the local ones out to remote actors (newest wins).

use anyhow::{anyhow, Result};
use crossbeam_channel::{bounded, Receiver, RecvTimeoutError};
use raed_client::ipc::control::{
    Control, ControlRequest, Envelope, StreamInfo, StreamSpec, WriterInfo,
};
use raed_client::ipc::learner::{BatchStream, REMOTE_RESIDUE};
use raed_client::ipc::params::{ParamsPublisher, ParamsReader};
use raed_client::ipc::{names, IpcError};
use raed_client::remote::{copy_range, daemon_config, keys, Endpoint, Locator, Role};
use raed_client::wire::{
    BatchStatus, ChunkEnd, ChunkHeader, ChunkKind, ChunkLayout, PriorityUpdates, ResponseHeader,
    CHUNK_HEADER_LEN, RESPONSE_HEADER_LEN,
};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use zenoh::bytes::ZBytes;
use zenoh::query::Query;
use zenoh::sample::{Sample, SampleKind};
use zenoh::Wait;

/// How long a remote client's liveliness token may be gone before the
/// gateway takes the client for dead: a link that Zenoh closed and
/// opened again (a cut past the lease) declares the token again within it.
const GONE_GRACE: Duration = Duration::from_secs(5);

/// Control queries answered at once (each worker holds a control client).
const CONTROL_WORKERS: usize = 4;

/// How long a relayed stream waits for a batch of the daemon: long, since
/// the learner's own query has its own timeout.
const STREAM_WAIT: Duration = Duration::from_secs(60);

/// What the gateway counts (shown by `raed status`).
#[derive(Debug, Default)]
pub struct Counters {
    pub chunks: AtomicU64,
    pub chunks_duplicate: AtomicU64,
    pub chunks_after_gap: AtomicU64,
    pub chunks_unopened: AtomicU64,
    pub refused: AtomicU64,
    pub writers_gone: AtomicU64,
    pub streams_opened: AtomicU64,
    pub batches: AtomicU64,
    pub control_calls: AtomicU64,
}

/// A running gateway; `stop` ends it.
pub struct Gateway {
    pub listen: Vec<Locator>,
    pub counters: Arc<Counters>,
    threads: Vec<JoinHandle<()>>,
    // Dropped after the threads end: their declarations go with it.
    _token: zenoh::liveliness::LivelinessToken,
    session: zenoh::Session,
}

impl Gateway {
    /// Waits for every thread (after `stop` was set) and closes the session.
    pub fn join(self) {
        for t in self.threads {
            let _ = t.join();
        }
        let _ = self.session.close().wait();
    }
}

fn envelope_ok(v: serde_json::Value) -> Vec<u8> {
    serde_json::to_vec(&Envelope::Ok(v)).unwrap_or_default()
}

fn envelope_err(why: String) -> Vec<u8> {
    serde_json::to_vec(&Envelope::Error(why)).unwrap_or_default()
}

/// The envelope a local call's result travels in: the daemon's answer or
/// refusal as it gave them; any other failure as a refusal that says so.
fn envelope(r: Result<serde_json::Value, IpcError>) -> Vec<u8> {
    match r {
        Ok(v) => envelope_ok(v),
        Err(IpcError::Refused(why)) => envelope_err(why),
        Err(e) => envelope_err(format!("the daemon's gateway could not relay the request: {e}")),
    }
}

fn reply(q: &Query, bytes: impl Into<ZBytes>) {
    let _ = q.reply(q.key_expr().clone(), bytes).wait();
}

/// A stream's reply buffers, back from Zenoh once it has sent them: a
/// fresh buffer for each multi-MB batch would cost the kernel's zeroing of
/// its pages besides the copy into it.
type Replies = Arc<Mutex<Vec<Vec<u8>>>>;

/// Reply buffers a stream keeps: one in Zenoh's hands while the next is
/// filled, and one to spare.
const REPLIES_MAX: usize = 2;

/// A reply's bytes in Zenoh's hands, back to its stream's buffers when
/// Zenoh drops them (unless the stream is gone, or has enough).
struct ReplyBuf {
    bytes: Vec<u8>,
    home: std::sync::Weak<Mutex<Vec<Vec<u8>>>>,
}

impl AsRef<[u8]> for ReplyBuf {
    fn as_ref(&self) -> &[u8] {
        &self.bytes
    }
}

impl Drop for ReplyBuf {
    fn drop(&mut self) {
        let Some(home) = self.home.upgrade() else { return };
        let mut spare = lock(&home);
        if spare.len() < REPLIES_MAX {
            spare.push(std::mem::take(&mut self.bytes));
        }
    }
}

/// `bytes` as a reply that brings its buffer back to `home`.
fn pooled(bytes: Vec<u8>, home: &Replies) -> ZBytes {
    ZBytes::from(bytes::Bytes::from_owner(ReplyBuf { bytes, home: Arc::downgrade(home) }))
}

/// Whether a client of `role` may send `req` (the daemon refuses the rest,
/// saying why, and counts it).
fn allowed(role: Role, req: &ControlRequest) -> bool {
    use ControlRequest as R;
    let reading = matches!(req, R::Status | R::ListExperiments | R::Lineage | R::Studies);
    match role {
        Role::Admin => true,
        Role::Actor => reading || matches!(req, R::OpenWriter { .. } | R::Barrier { .. }),
        Role::Learner => {
            reading || matches!(req, R::OpenStream(_) | R::CloseStream { .. } | R::ListArchives)
        }
    }
}

/// A remote control request as the gateway reads it: `payload` parsed and
/// checked against the sender's role. `Err`: why it is refused (told to
/// the client and counted).
pub fn control_request(role: Role, payload: Option<&[u8]>) -> Result<ControlRequest, String> {
    let p = payload.ok_or_else(|| "an empty control request".to_string())?;
    let req = serde_json::from_slice::<ControlRequest>(p)
        .map_err(|e| format!("not a control request: {e}"))?;
    if !allowed(role, &req) {
        let op = serde_json::to_value(&req)
            .ok()
            .and_then(|v| v["op"].as_str().map(str::to_string))
            .unwrap_or_default();
        return Err(format!("a client of role `{}` may not {op}", role.name()));
    }
    match req {
        // A path names a file on the daemon's host: not for remote clients
        // to choose; nor is stopping the daemon.
        ControlRequest::SavePriorities { .. } | ControlRequest::Shutdown => {
            Err("this request is served to local clients only".into())
        }
        req => Ok(req),
    }
}

/// What the relay does with a remote writer's chunk.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Verdict {
    /// Relayed to the daemon (whose validation checks the rest; a header
    /// that does not decode goes too, to be refused and counted there).
    Relay,
    /// Its writer has not opened through this gateway, or it was sent
    /// before its writer's opening (to a daemon now gone).
    Unopened,
    /// Already relayed.
    Duplicate,
    /// An earlier chunk is missing (its writer sends both again).
    AfterGap,
    /// Its header names another actor than its key.
    ForeignActor,
    /// Larger than its experiment's chunks (refused before it takes any
    /// shared memory).
    Oversized,
}

/// The relay's rule for a chunk of `len` bytes on the key of `actor`:
/// `opening`, its writer's opening here (None: not opened here); `last`,
/// the last seq relayed of it since.
pub fn chunk_verdict(
    actor: u64,
    opening: Option<Opening>,
    last: Option<u64>,
    len: usize,
    header: Result<&ChunkHeader, &raed_client::wire::WireError>,
) -> Verdict {
    let Some(Opening { first, len: max }) = opening else { return Verdict::Unopened };
    if len > max {
        return Verdict::Oversized;
    }
    let Ok(h) = header else { return Verdict::Relay };
    if h.actor != actor {
        return Verdict::ForeignActor;
    }
    if h.seq < first {
        return Verdict::Unopened;
    }
    // (A writer that opened again goes on from its new first.)
    let next = match last {
        Some(l) if l + 1 >= first => l + 1,
        _ => first,
    };
    match h.seq.cmp(&next) {
        std::cmp::Ordering::Less => Verdict::Duplicate,
        std::cmp::Ordering::Greater => Verdict::AfterGap,
        std::cmp::Ordering::Equal => Verdict::Relay,
    }
}

/// A remote params message: the version (u64, little-endian), then the
/// bytes. None when it is shorter than the version.
pub fn params_message(b: &[u8]) -> Option<(u64, &[u8])> {
    let (v, rest) = b.split_first_chunk::<8>()?;
    Some((u64::from_le_bytes(*v), rest))
}

/// A batch request's alignment hint (its selector parameter): where in a
/// 64-byte line the learner's last response buffer began; 0 unless it is
/// a number below 64.
pub fn residue_param(v: Option<&str>) -> usize {
    v.and_then(|r| r.parse().ok()).filter(|r| *r < 64).unwrap_or(0)
}

/// Starts the gateway of the daemon of `root` on `listen`; it runs until
/// `stop` is set. TLS endpoints use the root's credentials
/// ([`crate::credentials`]).
pub fn spawn(root: &Path, listen: &[Locator], stop: Arc<AtomicBool>) -> Result<Gateway> {
    let tls = match listen.iter().any(Locator::is_tls) {
        true => Some(crate::credentials::server_tls(root)?),
        false => None,
    };
    let config = daemon_config(listen, tls.as_ref()).map_err(|e| anyhow!("{e}"))?;
    let session = zenoh::open(config).wait().map_err(|e| {
        anyhow!(
            "cannot listen on {}: {e}",
            listen.iter().map(|l| l.as_str()).collect::<Vec<_>>().join(", ")
        )
    })?;
    let instance = raed_client::rng::os_random::<8>()?;
    let counters = Arc::new(Counters::default());
    let streams: Streams = Arc::default();
    let opened: Opened = Arc::default();
    let mut threads = Vec::new();
    let err = |what: &'static str| move |e: zenoh::Error| anyhow!("gateway {what}: {e}");

    // Control: a key per role, which Zenoh's access control lets only
    // that role's certificates query.
    let (ctl_tx, ctl_rx) = bounded::<(Role, Query)>(64);
    let mut ctl = Vec::new();
    for role in Role::ALL {
        let tx = ctl_tx.clone();
        let q = session
            .declare_queryable(keys::control(role))
            .callback(move |q| {
                // A full queue (every worker busy, 64 waiting) is told so.
                if let Err(e) = tx.try_send((role, q)) {
                    let (_, q) = e.into_inner();
                    reply(&q, envelope_err("the daemon's gateway is busy; try again".into()));
                }
            })
            .wait()
            .map_err(err("control queryable"))?;
        ctl.push(q);
    }
    drop(ctl_tx);
    let ctl = Arc::new(Mutex::new(ctl));
    for i in 0..CONTROL_WORKERS {
        let w = ControlWorker {
            root: root.to_path_buf(),
            rx: ctl_rx.clone(),
            stop: stop.clone(),
            session: session.clone(),
            counters: counters.clone(),
            streams: streams.clone(),
            opened: opened.clone(),
            _queryable: (i == 0).then(|| ctl.clone()),
        };
        threads.push(thread(&format!("raed-gw-ctl{i}"), move || w.run())?);
    }

    // Steps and writers.
    let (steps_tx, steps_rx) = bounded::<StepsMsg>(64);
    let tx = steps_tx.clone();
    let steps_sub = session
        .declare_subscriber(keys::ALL_STEPS)
        .callback(move |s: Sample| {
            // Blocking when the relay is behind: Zenoh then holds the
            // writers back (their publishers block), nothing is dropped.
            let _ = tx.send(StepsMsg::Chunk(s));
        })
        .wait()
        .map_err(err("steps subscriber"))?;
    let tx = steps_tx;
    let writers_sub = session
        .liveliness()
        .declare_subscriber(keys::ALL_WRITERS)
        .callback(move |s: Sample| {
            let key = s.key_expr().as_str().to_string();
            let _ = tx.send(match s.kind() {
                SampleKind::Delete => StepsMsg::WriterGone(key),
                SampleKind::Put => StepsMsg::WriterBack(key),
            });
        })
        .wait()
        .map_err(err("writers subscriber"))?;
    let (r, st, se, c, op) =
        (root.to_path_buf(), stop.clone(), session.clone(), counters.clone(), opened.clone());
    let relay = move || {
        // Made on its thread: its iceoryx2 ports stay there.
        StepsRelay {
            root: r,
            rx: steps_rx,
            stop: st,
            session: se,
            counters: c,
            opened: op,
            experiments: HashMap::new(),
            writers: HashMap::new(),
            gone: HashMap::new(),
            _subs: (steps_sub, writers_sub),
        }
        .run()
    };
    threads.push(thread("raed-gw-steps", relay)?);

    // Params.
    let (params_tx, params_rx) = bounded::<ParamsMsg>(16);
    let tx = params_tx.clone();
    let params_sub = session
        .declare_subscriber(keys::ALL_PARAMS)
        .allowed_origin(zenoh::sample::Locality::Remote)
        .callback(move |s: Sample| {
            let _ = tx.send(ParamsMsg::Put(s));
        })
        .wait()
        .map_err(err("params subscriber"))?;
    let tx = params_tx;
    let params_q = session
        .declare_queryable(keys::ALL_PARAMS)
        .callback(move |q| {
            let _ = tx.try_send(ParamsMsg::Latest(q));
        })
        .wait()
        .map_err(err("params queryable"))?;
    let (r, st, se) = (root.to_path_buf(), stop.clone(), session.clone());
    let params = move || {
        ParamsRelay {
            root: r,
            rx: params_rx,
            stop: st,
            session: se,
            experiments: HashMap::new(),
            _decl: (params_sub, params_q),
        }
        .run()
    };
    threads.push(thread("raed-gw-params", params)?);

    let token = session
        .liveliness()
        .declare_token(keys::daemon(std::process::id(), u64::from_le_bytes(instance)))
        .wait()
        .map_err(err("daemon token"))?;
    Ok(Gateway { listen: listen.to_vec(), counters, threads, _token: token, session })
}

fn thread(name: &str, f: impl FnOnce() + Send + 'static) -> Result<JoinHandle<()>> {
    std::thread::Builder::new()
        .name(name.into())
        .spawn(f)
        .map_err(|e| anyhow!("cannot start the gateway thread {name}: {e}"))
}

/// A local control client of the daemon, connected on first use (the
/// daemon's control service answers once the daemon has started).
fn local_control(root: &Path, stop: &AtomicBool) -> Option<Control> {
    while !stop.load(Ordering::Acquire) {
        if let Ok(c) = Control::connect_to(&Endpoint::Local(root.to_path_buf())) {
            return Some(c);
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    None
}

/// The remote writers that opened through this gateway (their actor ids),
/// each with the sequence number its first chunk through this opening
/// carries (only those chunks and the ones after them are relayed) and
/// the size of its experiment's chunks (no larger one is relayed).
type Opened = Arc<Mutex<HashMap<u64, Opening>>>;

/// A remote writer's opening through this gateway.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Opening {
    /// The seq of its first chunk through this opening.
    pub first: u64,
    /// Bytes of its experiment's chunks.
    pub len: usize,
}

/// The open remote streams: each one's stop flag, by stream id.
type Streams = Arc<Mutex<HashMap<u64, Arc<AtomicBool>>>>;

type ControlQueryable = Arc<Mutex<Vec<zenoh::query::Queryable<()>>>>;

struct ControlWorker {
    root: PathBuf,
    rx: Receiver<(Role, Query)>,
    stop: Arc<AtomicBool>,
    session: zenoh::Session,
    counters: Arc<Counters>,
    streams: Streams,
    opened: Opened,
    /// The first worker keeps the queryable declared for the gateway's life.
    _queryable: Option<ControlQueryable>,
}

impl ControlWorker {
    fn run(self) {
        let Some(control) = local_control(&self.root, &self.stop) else { return };
        while !self.stop.load(Ordering::Acquire) {
            let (role, q) = match self.rx.recv_timeout(Duration::from_millis(100)) {
                Ok(q) => q,
                Err(RecvTimeoutError::Timeout) => continue,
                Err(RecvTimeoutError::Disconnected) => return,
            };
            self.counters.control_calls.fetch_add(1, Ordering::Relaxed);
            let payload = q.payload().map(|p| p.to_bytes().into_owned());
            let req = match control_request(role, payload.as_deref()) {
                Ok(r) => r,
                Err(why) => {
                    self.counters.refused.fetch_add(1, Ordering::Relaxed);
                    reply(&q, envelope_err(format!("refused: {why}")));
                    continue;
                }
            };
            match req {
                ControlRequest::OpenStream(spec) => self.open_stream(q, spec),
                ControlRequest::OpenWriter { experiment, actor, seq } => {
                    let r = control.call(&ControlRequest::OpenWriter {
                        experiment,
                        actor: None,
                        seq: None,
                    });
                    let len = r
                        .as_ref()
                        .ok()
                        .and_then(|v| serde_json::from_value::<WriterInfo>(v.clone()).ok())
                        .and_then(|i| ChunkLayout::new(&i.schema, i.chunk_steps))
                        .map(|l| l.total_len);
                    if let (Some(len), Some(a)) = (len, actor) {
                        lock(&self.opened).insert(a, Opening { first: seq.unwrap_or(0), len });
                    }
                    reply(&q, envelope(r));
                }
                ControlRequest::CloseStream { id } => {
                    if let Some(stop) = lock(&self.streams).remove(&id) {
                        stop.store(true, Ordering::Release);
                    }
                    reply(&q, envelope(control.call(&ControlRequest::CloseStream { id })));
                }
                req => reply(&q, envelope(control.call(&req))),
            }
        }
    }

    /// Opens the stream on a thread of its own, which answers `q` once the
    /// local stream is open (or refused).
    fn open_stream(&self, q: Query, spec: StreamSpec) {
        let relay = StreamRelay {
            root: self.root.clone(),
            stop: self.stop.clone(),
            session: self.session.clone(),
            counters: self.counters.clone(),
            streams: self.streams.clone(),
        };
        if let Err(e) = thread("raed-gw-stream", move || relay.run(q, spec)) {
            eprintln!("raed: {e}");
        }
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

struct StreamRelay {
    root: PathBuf,
    stop: Arc<AtomicBool>,
    session: zenoh::Session,
    counters: Arc<Counters>,
    streams: Streams,
}

impl StreamRelay {
    fn run(self, open: Query, spec: StreamSpec) {
        let Some(control) = local_control(&self.root, &self.stop) else { return };
        let mut stream = match BatchStream::open(&control, spec, STREAM_WAIT) {
            Ok(s) => s,
            Err(e) => {
                reply(&open, envelope(Err(e)));
                return;
            }
        };
        // Its own reconnection is not for the gateway: a dead daemon takes
        // the gateway with it.
        stream.set_reconnect_wait(Duration::ZERO);
        let info: StreamInfo = stream.info().clone();
        let id = info.id;
        let mine = Arc::new(AtomicBool::new(false));
        lock(&self.streams).insert(id, mine.clone());
        // Since when the learner's token is gone (None: present).
        let gone: Arc<Mutex<Option<Instant>>> = Arc::default();
        let g = gone.clone();
        let token = self
            .session
            .liveliness()
            .declare_subscriber(keys::learner(id))
            .callback(move |s: Sample| {
                *lock(&g) = (s.kind() == SampleKind::Delete).then(Instant::now);
            })
            .wait();
        let (tx, rx) = bounded::<Query>(32);
        let queryable = self
            .session
            .declare_queryable(keys::stream(id))
            .callback(move |q| {
                let _ = tx.try_send(q);
            })
            .wait();
        let (Ok(_token), Ok(_queryable)) = (token, queryable) else {
            reply(&open, envelope_err("the daemon's gateway cannot serve the stream".into()));
            let _ = control.call(&ControlRequest::CloseStream { id });
            return;
        };
        self.counters.streams_opened.fetch_add(1, Ordering::Relaxed);
        reply(
            &open,
            envelope(serde_json::to_value(&info).map_err(|e| IpcError::Protocol(e.to_string()))),
        );
        // Dropped, the query is final: its answer is not held back.
        drop(open);
        let replies = Replies::default();
        while !self.stop.load(Ordering::Acquire) && !mine.load(Ordering::Acquire) {
            // A learner whose token went and stayed gone is dead.
            if lock(&gone).is_some_and(|t| t.elapsed() > GONE_GRACE) {
                break;
            }
            let q = match rx.recv_timeout(Duration::from_millis(100)) {
                Ok(q) => q,
                Err(RecvTimeoutError::Timeout) => continue,
                Err(RecvTimeoutError::Disconnected) => break,
            };
            let residue = residue_param(q.parameters().get(REMOTE_RESIDUE));
            let mut out = lock(&replies).pop().unwrap_or_default();
            if let Some(p) = q.payload() {
                match PriorityUpdates::decode_request(&p.to_bytes()) {
                    Ok(u) if !u.is_empty() => {
                        if let Err(e) = stream.update_priorities(&u.sources, &u.keys, &u.priorities)
                        {
                            self.counters.refused.fetch_add(1, Ordering::Relaxed);
                            refusal(&mut out, BatchStatus::Error, &e.to_string());
                            reply(&q, out);
                            continue;
                        }
                    }
                    Ok(_) => {}
                    Err(e) => {
                        self.counters.refused.fetch_add(1, Ordering::Relaxed);
                        refusal(&mut out, BatchStatus::Error, &e.to_string());
                        reply(&q, out);
                        continue;
                    }
                }
            }
            let closed = match stream.next() {
                Ok(b) => {
                    aligned_response(&mut out, b.raw_response(), residue);
                    self.counters.batches.fetch_add(1, Ordering::Relaxed);
                    false
                }
                Err(IpcError::NoBatch { status, reason }) => {
                    refusal(&mut out, status, &reason);
                    false
                }
                Err(IpcError::StreamClosed(why)) => {
                    refusal(&mut out, BatchStatus::Closed, &why);
                    true
                }
                Err(e) => {
                    refusal(&mut out, BatchStatus::Error, &format!("the daemon's gateway: {e}"));
                    false
                }
            };
            reply(&q, pooled(out, &replies));
            if closed {
                break;
            }
        }
        lock(&self.streams).remove(&id);
        drop(stream);
        let _ = control.call(&ControlRequest::CloseStream { id });
    }
}

/// A refusal response (header, then the reason), as the daemon writes them.
fn refusal(out: &mut Vec<u8>, status: BatchStatus, reason: &str) {
    out.clear();
    out.resize(RESPONSE_HEADER_LEN, 0);
    ResponseHeader::refusal(status, reason).encode(out);
    out.extend_from_slice(reason.as_bytes());
}

/// The daemon's response `raw` again, its batch padded so that it starts
/// on a 64-byte line of a receive buffer whose first byte sits at
/// `residue` in its line.
fn aligned_response(out: &mut Vec<u8>, raw: &[u8], residue: usize) {
    out.clear();
    let Ok(mut h) = ResponseHeader::decode(raw) else {
        return refusal(out, BatchStatus::Busy, "the daemon's gateway: a damaged response");
    };
    let from = RESPONSE_HEADER_LEN + h.pad as usize;
    let Some(batch) = raw.get(from..from + h.len as usize) else {
        return refusal(out, BatchStatus::Busy, "the daemon's gateway: a short response");
    };
    h.pad = ((64 - (residue + RESPONSE_HEADER_LEN) % 64) % 64) as u32;
    out.resize(RESPONSE_HEADER_LEN + h.pad as usize, 0);
    h.encode(out);
    out.extend_from_slice(batch);
}

enum StepsMsg {
    Chunk(Sample),
    /// A writer's liveliness key, deleted.
    WriterGone(String),
    /// A writer's liveliness key, declared (again).
    WriterBack(String),
}

/// What the relay knows of one remote writer.
struct WriterState {
    experiment: String,
    last_seq: u64,
    /// The last header relayed (the one an end marker is made from).
    last: ChunkHeader,
    /// Bytes of its chunks (an end marker has the same size).
    len: usize,
    /// Whether its episode `last.episode` is open.
    open: bool,
}

/// The local ports of one experiment with remote writers.
struct ExperimentPorts {
    publisher: iceoryx2::port::publisher::Publisher<raed_client::ipc::Svc, [u8], ()>,
    feedback: iceoryx2::port::subscriber::Subscriber<raed_client::ipc::Svc, [u8], ()>,
    _node: iceoryx2::node::Node<raed_client::ipc::Svc>,
}

struct StepsRelay {
    root: PathBuf,
    rx: Receiver<StepsMsg>,
    stop: Arc<AtomicBool>,
    session: zenoh::Session,
    counters: Arc<Counters>,
    opened: Opened,
    experiments: HashMap<String, ExperimentPorts>,
    writers: HashMap<u64, WriterState>,
    /// Writers whose token went, and when: taken for dead after GONE_GRACE.
    gone: HashMap<u64, Instant>,
    _subs: (zenoh::pubsub::Subscriber<()>, zenoh::pubsub::Subscriber<()>),
}

impl StepsRelay {
    fn run(mut self) {
        let mut last_feedback = Instant::now();
        while !self.stop.load(Ordering::Acquire) {
            match self.rx.recv_timeout(Duration::from_millis(2)) {
                Ok(StepsMsg::Chunk(s)) => self.chunk(&s),
                Ok(StepsMsg::WriterGone(key)) => {
                    if let Ok(actor) = u64::from_str_radix(keys::last(&key), 16) {
                        self.gone.insert(actor, Instant::now());
                    }
                }
                Ok(StepsMsg::WriterBack(key)) => {
                    if let Ok(actor) = u64::from_str_radix(keys::last(&key), 16) {
                        self.gone.remove(&actor);
                    }
                }
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => return,
            }
            let dead: Vec<u64> = self
                .gone
                .iter()
                .filter(|(_, t)| t.elapsed() > GONE_GRACE)
                .map(|(a, _)| *a)
                .collect();
            for actor in dead {
                self.gone.remove(&actor);
                self.writer_gone(actor);
            }
            if last_feedback.elapsed() > Duration::from_millis(1) {
                self.relay_feedback();
                last_feedback = Instant::now();
            }
        }
    }

    fn refuse(&self, why: impl std::fmt::Display) {
        self.counters.refused.fetch_add(1, Ordering::Relaxed);
        eprintln!("raed: gateway: {why}");
    }

    fn chunk(&mut self, s: &Sample) {
        let key = s.key_expr().as_str();
        let experiment = keys::second_last(key).to_string();
        let Ok(actor) = u64::from_str_radix(keys::last(key), 16) else {
            return self.refuse(format_args!("a chunk on {key}: not an actor's key"));
        };
        // A writer that has not opened through this gateway (one that has
        // not yet seen that its daemon was restarted) is not relayed: it
        // opens the experiment again and resends what it must.
        let first = lock(&self.opened).get(&actor).copied();
        // A multi-MB chunk arrives in pieces (Zenoh's fragments): they are
        // copied once, into the loan, never joined first.
        let payload = s.payload();
        let len = payload.len();
        let mut head = [0u8; CHUNK_HEADER_LEN];
        let head = &mut head[..len.min(CHUNK_HEADER_LEN)];
        copy_range(payload.slices(), 0, head);
        let header = ChunkHeader::decode(head);
        let last = self.writers.get(&actor).map(|w| w.last_seq);
        // A chunk of an earlier opening (sent to a daemon now gone,
        // delivered late) is not this opening's: the writer sends again
        // what this daemon lacks, from its opening's first seq on.
        let c = &self.counters;
        let dropped = match chunk_verdict(actor, first, last, len, header.as_ref()) {
            Verdict::Relay => None,
            Verdict::Unopened => Some(&c.chunks_unopened),
            Verdict::Duplicate => Some(&c.chunks_duplicate),
            Verdict::AfterGap => Some(&c.chunks_after_gap),
            Verdict::ForeignActor => {
                let said = header.as_ref().map_or(0, |h| h.actor);
                return self
                    .refuse(format_args!("a chunk on {key} says it is of actor {said:016x}"));
            }
            Verdict::Oversized => {
                return self.refuse(format_args!(
                    "a chunk on {key} of {len} bytes, larger than its experiment's chunks"
                ));
            }
        };
        if let Some(counter) = dropped {
            counter.fetch_add(1, Ordering::Relaxed);
            return;
        }
        // A chunk whose header does not decode goes to the daemon as it
        // is: its validation refuses it and counts it, as a local one.
        let pid = header.as_ref().ok().map(|_| std::process::id());
        if let Err(e) = self.send(&experiment, len, payload.slices(), pid) {
            return self.refuse(format_args!("a chunk of experiment {experiment}: {e}"));
        }
        self.counters.chunks.fetch_add(1, Ordering::Relaxed);
        if let Ok(h) = header {
            let open = h.kind == ChunkKind::Steps && h.end == ChunkEnd::Open;
            self.writers
                .insert(actor, WriterState { experiment, last_seq: h.seq, last: h, len, open });
        }
    }

    /// Sends the `len` bytes of `pieces` on the experiment's steps service,
    /// with the header's pid set to `pid` when given.
    fn send<'a>(
        &mut self,
        experiment: &str,
        len: usize,
        pieces: impl Iterator<Item = &'a [u8]>,
        pid: Option<u32>,
    ) -> Result<(), String> {
        if !self.experiments.contains_key(experiment) {
            let ports = experiment_ports(&self.root, experiment).map_err(|e| e.to_string())?;
            self.experiments.insert(experiment.to_string(), ports);
        }
        let ports = &self.experiments[experiment];
        let mut c = ports.publisher.loan_slice_uninit(len).map_err(|e| format!("loan: {e:?}"))?;
        let mut at = 0;
        for piece in pieces {
            let Some(to) = c.payload_mut().get_mut(at..at + piece.len()) else {
                return Err(format!("a payload longer than its {len} bytes"));
            };
            for (d, b) in to.iter_mut().zip(piece) {
                d.write(*b);
            }
            at += piece.len();
        }
        if at != len {
            return Err(format!("a payload of {at} bytes, not its {len}"));
        }
        // SAFETY: every byte was written above (the pieces cover 0..len).
        let mut c = unsafe { c.assume_init() };
        if let Some(pid) = pid {
            if let Ok(mut h) = ChunkHeader::decode(c.payload()) {
                h.pid = pid;
                h.encode(&mut c.payload_mut()[..CHUNK_HEADER_LEN]);
            }
        }
        match c.send() {
            Ok(_) => Ok(()),
            Err(e) => {
                // The experiment may be gone: its ports are made again next time.
                self.experiments.remove(experiment);
                Err(format!("send: {e:?}"))
            }
        }
    }

    /// A writer's token went and stayed gone: its open episode ends
    /// truncated, as a local writer's does when its process dies.
    fn writer_gone(&mut self, actor: u64) {
        lock(&self.opened).remove(&actor);
        let Some(w) = self.writers.remove(&actor) else { return };
        self.counters.writers_gone.fetch_add(1, Ordering::Relaxed);
        if !w.open {
            return;
        }
        let end = ChunkHeader {
            kind: ChunkKind::End,
            first_pos: w.last.first_pos + w.last.steps,
            steps: 0,
            end: ChunkEnd::Truncated,
            ..w.last
        };
        let mut bytes = vec![0u8; w.len];
        end.encode(&mut bytes[..CHUNK_HEADER_LEN]);
        let pieces = std::iter::once(&bytes[..]);
        if let Err(e) = self.send(&w.experiment, w.len, pieces, Some(std::process::id())) {
            self.refuse(format_args!("cannot end the episode of a gone writer: {e}"));
        }
    }

    /// The experiments' feedback (acknowledgements, rejections) out to
    /// their remote writers.
    fn relay_feedback(&mut self) {
        for (name, ports) in &self.experiments {
            while let Ok(Some(s)) = ports.feedback.receive() {
                let _ = self
                    .session
                    .put(keys::feedback(name), s.payload().to_vec())
                    .congestion_control(zenoh::qos::CongestionControl::Drop)
                    .wait();
            }
        }
    }
}

fn experiment_ports(root: &Path, experiment: &str) -> Result<ExperimentPorts, IpcError> {
    use iceoryx2::prelude::*;
    let node = raed_client::ipc::node(root, "raed-gateway")?;
    let name =
        |s: String| ServiceName::new(&s).map_err(|e| IpcError::Ipc(format!("service name: {e:?}")));
    let svc = node
        .service_builder(&name(names::steps(experiment, crate::life()))?)
        .publish_subscribe::<[u8]>()
        .open()
        .map_err(|_| IpcError::Refused(format!("no experiment `{experiment}`")))?;
    let publisher = svc
        .publisher_builder()
        .initial_max_slice_len(4096)
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .max_loaned_samples(2)
        .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
        .create()
        .map_err(|e| IpcError::Ipc(format!("steps publisher: {e:?}")))?;
    let fsvc = node
        .service_builder(&name(names::rejects(experiment, crate::life()))?)
        .publish_subscribe::<[u8]>()
        .open()
        .map_err(|e| IpcError::Ipc(format!("open the rejects service: {e:?}")))?;
    let feedback = fsvc
        .subscriber_builder()
        .buffer_size(64)
        .create()
        .map_err(|e| IpcError::Ipc(format!("feedback subscriber: {e:?}")))?;
    Ok(ExperimentPorts { publisher, feedback, _node: node })
}

enum ParamsMsg {
    Put(Sample),
    Latest(Query),
}

/// The params of one experiment, both ways.
struct ParamsPorts {
    publisher: Option<ParamsPublisher>,
    reader: Option<ParamsReader>,
    latest: Option<(u64, Vec<u8>)>,
}

struct ParamsRelay {
    root: PathBuf,
    rx: Receiver<ParamsMsg>,
    stop: Arc<AtomicBool>,
    session: zenoh::Session,
    experiments: HashMap<String, ParamsPorts>,
    _decl: (zenoh::pubsub::Subscriber<()>, zenoh::query::Queryable<()>),
}

impl ParamsRelay {
    fn run(mut self) {
        let local = |root: &Path| Endpoint::Local(root.to_path_buf());
        while !self.stop.load(Ordering::Acquire) {
            match self.rx.recv_timeout(Duration::from_millis(20)) {
                Ok(ParamsMsg::Put(s)) => {
                    let exp = keys::last(s.key_expr().as_str()).to_string();
                    let b = s.payload().to_bytes();
                    let Some((version, _)) = params_message(&b) else { continue };
                    let root = self.root.clone();
                    let e = self.ports(&exp);
                    if e.publisher.is_none() {
                        e.publisher = ParamsPublisher::open_at(&local(&root), &exp).ok();
                    }
                    if let Some(p) = &e.publisher {
                        let _ = p.publish(version, &b[8..]);
                    }
                    if e.latest.as_ref().is_none_or(|(v, _)| version >= *v) {
                        e.latest = Some((version, b.into_owned()));
                    }
                }
                Ok(ParamsMsg::Latest(q)) => {
                    let exp = keys::last(q.key_expr().as_str()).to_string();
                    let root = self.root.clone();
                    let e = self.ports(&exp);
                    if e.reader.is_none() {
                        e.reader = ParamsReader::open_at(&local(&root), &exp).ok();
                    }
                    poll_local(e);
                    if let Some((_, b)) = &e.latest {
                        reply(&q, b.clone());
                    }
                }
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => return,
            }
            for (exp, e) in &mut self.experiments {
                if let Some(new) = poll_local(e) {
                    let _ = self.session.put(keys::params(exp), new).wait();
                }
            }
            for p in self.experiments.values().filter_map(|e| e.publisher.as_ref()) {
                let _ = p.refresh();
            }
        }
    }

    fn ports(&mut self, exp: &str) -> &mut ParamsPorts {
        self.experiments.entry(exp.to_string()).or_insert(ParamsPorts {
            publisher: None,
            reader: None,
            latest: None,
        })
    }
}

/// Reads the local params of `e`; returns the bytes of a version newer
/// than any seen (to go out to remote readers).
fn poll_local(e: &mut ParamsPorts) -> Option<Vec<u8>> {
    let (version, blob) = e.reader.as_mut()?.latest().ok()??;
    if e.latest.as_ref().is_some_and(|(v, _)| version <= *v) {
        return None;
    }
    let mut b = Vec::with_capacity(8 + blob.len());
    b.extend_from_slice(&version.to_le_bytes());
    b.extend_from_slice(&blob);
    e.latest = Some((version, b.clone()));
    Some(b)
}
