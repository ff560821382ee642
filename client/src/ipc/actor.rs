//! The actors' face: an [`ActorWriter`] publishes steps of one experiment.
//! Each step's fields are written straight into a loaned shared-memory
//! chunk (columnar, see [`crate::wire`]); a full chunk, an episode end or a
//! flush sends it. Nothing is serialised.
//!
//! **Reconnection.** A writer keeps a private copy of every chunk of the
//! episodes the daemon has not yet said are archived (at most
//! [`DEFAULT_RESEND_LIMIT`] bytes; see [`ActorWriter::set_resend_limit`]).
//! When its daemon dies, the writer waits for a new daemon on the root
//! (up to [`super::reconnect_wait`]), which resumes the experiment from
//! its archive, and sends those chunks again: the new daemon skips the
//! episodes its archive already holds (by their origin key), so every
//! episode is archived once. An episode in flight whose copy outgrew the
//! limit cannot be sent whole: it is truncated there, and its remaining
//! steps go on as a new episode.

use super::control::{BarrierPassed, Control, ControlRequest, WriterInfo};
use super::{ipc_err, service_name, IpcError, Owned, Svc};
use crate::archive::EpisodeEnd;
use crate::remote::Endpoint;
use crate::remote::{keys, zerr, Link};
use crate::schema::{Schema, FLAG_FIRST, FLAG_LAST, FLAG_TERMINAL};
use crate::steps::Steps;
use crate::wire::{schema_hash, ChunkEnd, ChunkHeader, ChunkKind, ChunkLayout, CHUNK_HEADER_LEN};
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::{BackpressureAction, BackpressureInfo};
use iceoryx2::prelude::*;
use iceoryx2::sample_mut_uninit::SampleMutUninit;
use std::collections::VecDeque;
use std::mem::MaybeUninit;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use zenoh::bytes::ZBytes;
use zenoh::handlers::{RingChannel, RingChannelHandler};
use zenoh::qos::CongestionControl;
use zenoh::sample::Sample;
use zenoh::Wait;

/// How long a flush barrier waits without the daemon taking any of the
/// writer's chunks before it fails.
const BARRIER_STALL: Duration = Duration::from_secs(60);

/// How long a remote writer's barrier waits without the daemon taking any
/// chunk before it sends the untaken ones again.
const RESEND_AFTER: Duration = Duration::from_secs(1);

/// Chunks a writer keeps in flight before it waits for the daemon's
/// acknowledgement (below the daemon's queue of 64).
pub const WINDOW: u64 = 32;

/// How long a send waits for the daemon to take a chunk before failing.
pub const DEFAULT_SEND_TIMEOUT: Duration = Duration::from_secs(30);

/// Most bytes of chunk copies a writer keeps for a resend after a crash of
/// the daemon (the episodes not yet archived: typically the one in
/// flight).
pub const DEFAULT_RESEND_LIMIT: usize = 256 << 20;

/// The chunk being filled: loaned from the daemon's shared memory, or a
/// buffer for a remote daemon.
enum Chunk {
    Local(SampleMutUninit<Svc, [MaybeUninit<u8>], ()>),
    Remote(Vec<u8>),
}

/// A sent chunk kept for a resend: its episode and its bytes.
struct Kept {
    episode: u64,
    bytes: KeptBytes,
}

/// A kept chunk's bytes: a copy of a local chunk (whose shared memory went
/// to the daemon), or the very buffer a remote chunk went to Zenoh in,
/// shared with it (no copy: Zenoh's buffers are reference-counted and
/// never written after they are sent).
enum KeptBytes {
    Copy(Vec<u8>),
    Sent(ZBytes),
}

impl KeptBytes {
    fn bytes(&self) -> std::borrow::Cow<'_, [u8]> {
        match self {
            KeptBytes::Copy(v) => std::borrow::Cow::Borrowed(v),
            KeptBytes::Sent(z) => z.to_bytes(),
        }
    }

    fn len(&self) -> usize {
        match self {
            KeptBytes::Copy(v) => v.len(),
            KeptBytes::Sent(z) => z.len(),
        }
    }

    /// A copy's buffer back to `spare` (which keeps at most 4).
    fn recycle(self, spare: &mut Vec<Vec<u8>>) {
        if let KeptBytes::Copy(v) = self {
            if spare.len() < 4 {
                spare.push(v);
            }
        }
    }
}

/// The transport side of a writer, made again on reconnection: the
/// daemon's steps and feedback services (iceoryx2), or, for a remote
/// daemon, the writer's Zenoh publisher of its chunks, its subscriber of
/// the experiment's feedback and its liveliness token (which tells the
/// daemon's gateway when the writer is gone).
enum Ports {
    // Dropped before the node (fields drop in order).
    Local {
        publisher: Publisher<Svc, [u8], ()>,
        rejects: Subscriber<Svc, [u8], ()>,
        _node: Node<Svc>,
    },
    Remote {
        link: Arc<Link>,
        publisher: zenoh::pubsub::Publisher<'static>,
        feedback: zenoh::pubsub::Subscriber<RingChannelHandler<Sample>>,
        _token: zenoh::liveliness::LivelinessToken,
    },
}

fn ports(
    control: &Control,
    experiment: &str,
    actor: u64,
    info: &WriterInfo,
    layout: &ChunkLayout,
    send_timeout: Duration,
) -> Result<Ports, IpcError> {
    if let Some(link) = control.link() {
        let at = link.locator();
        let session = link.session();
        // Reliable (Zenoh's default) and blocking: a chunk is never dropped
        // by Zenoh; a full link holds the writer back (with the ack window
        // above it).
        let publisher = session
            .declare_publisher(keys::steps(experiment, actor))
            .congestion_control(CongestionControl::Block)
            .wait()
            .map_err(zerr(at, "steps publisher"))?;
        // Feedback is a broadcast of the latest: a ring that keeps the
        // newest messages never blocks the session.
        let feedback = session
            .declare_subscriber(keys::feedback(experiment))
            .with(RingChannel::new(256))
            .wait()
            .map_err(zerr(at, "feedback subscriber"))?;
        let token = session
            .liveliness()
            .declare_token(keys::writer(experiment, actor))
            .wait()
            .map_err(zerr(at, "writer token"))?;
        return Ok(Ports::Remote { link: link.clone(), publisher, feedback, _token: token });
    }
    let node = super::node(control.root(), "raed-actor")?;
    let svc = node
        .service_builder(&service_name(&info.service)?)
        .publish_subscribe::<[u8]>()
        .open()
        .map_err(ipc_err("open the steps service"))?;
    let publisher = svc
        .publisher_builder()
        .initial_max_slice_len(layout.total_len)
        .allocation_strategy(AllocationStrategy::Static)
        .max_loaned_samples(2)
        .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
        .set_backpressure_handler(move |i: &BackpressureInfo| {
            if i.elapsed_time > send_timeout {
                BackpressureAction::DiscardDataAndFail
            } else {
                BackpressureAction::Retry
            }
        })
        .create()
        .map_err(ipc_err("steps publisher"))?;
    let rsvc = node
        .service_builder(&service_name(&info.rejects)?)
        .publish_subscribe::<[u8]>()
        .open()
        .map_err(ipc_err("open the rejects service"))?;
    let rejects = rsvc
        .subscriber_builder()
        .buffer_size(64)
        .create()
        .map_err(ipc_err("feedback subscriber"))?;
    Ok(Ports::Local { publisher, rejects, _node: node })
}

/// A writer id: 64 random bits (never 0), so that writers of processes
/// whose ids the kernel reuses never share one, nor origin keys.
fn new_actor_id() -> u64 {
    let fallback = (u64::from(std::process::id()) << 24)
        ^ NEXT_ACTOR.fetch_add(1, Ordering::Relaxed)
        ^ crate::archive::now_unix_us().rotate_left(40);
    let id = crate::rng::os_random::<8>().map_or(fallback, u64::from_le_bytes);
    id.max(1)
}

/// What the daemon tells a writer about its chunks, on the experiment's
/// feedback service (each writer keeps the messages of its own `actor`).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(untagged)]
pub enum Feedback {
    /// Chunk `seq` was refused whole: nothing of it reached the ring or the
    /// archive.
    Rejected { actor: u64, seq: u64, kind: String, reason: String },
    /// Every chunk up to `taken` is in; episodes up to `archived` are in
    /// the archive.
    Taken {
        actor: u64,
        taken: u64,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        archived: Option<u64>,
    },
}

impl Feedback {
    /// The message as it travels: JSON, its keys sorted.
    pub fn encode(&self) -> String {
        serde_json::to_value(self).map(|v| v.to_string()).unwrap_or_default()
    }

    pub fn actor(&self) -> u64 {
        match self {
            Feedback::Rejected { actor, .. } | Feedback::Taken { actor, .. } => *actor,
        }
    }
}

/// Publishes steps of one experiment.
pub struct ActorWriter {
    /// A control connection, opened only when needed (flush barriers), so
    /// that idle writers hold none of the daemon's control slots.
    control: Option<Control>,
    endpoint: Endpoint,
    experiment: String,
    closed: bool,
    // Dropped before the control connection.
    ports: Owned<Ports>,
    schema: Schema,
    layout: ChunkLayout,
    hash: u64,
    actor: u64,
    pid: u32,
    /// The params version the policy acts with, as chunks carry it.
    policy: Option<u32>,
    chunk: Option<Chunk>,
    /// Steps in the chunk being filled.
    n: u32,
    /// The chunk's last step was handed out by `next_step` and is not
    /// checked yet (`commit_step`).
    unchecked: bool,
    episode: u64,
    /// Steps of the current episode so far (0: none begun).
    pos: u32,
    seq: u64,
    rejected: Vec<String>,
    /// The daemon's last acknowledged chunk of this writer.
    acked: Option<u64>,
    send_timeout: Duration,
    watch: super::DaemonWatch,
    /// The first chunk sent to the current daemon (barriers ask for
    /// nothing before it).
    first_seq: u64,
    /// Copies of the sent chunks of episodes not yet archived, in order.
    kept: VecDeque<Kept>,
    kept_bytes: usize,
    resend_limit: usize,
    /// Emptied copies, for reuse.
    spare: Vec<Vec<u8>>,
    /// The episode in flight whose copy outgrew the limit, if any.
    uncovered: Option<u64>,
    /// The last episode the daemon has said is archived.
    archived: Option<u64>,
    reconnect_wait: Duration,
    /// Chunks sent.
    pub chunks_sent: u64,
    /// Steps sent.
    pub steps_sent: u64,
    /// Times this writer reconnected to a new daemon.
    pub reconnects: u64,
    /// Chunks sent again after reconnecting.
    pub chunks_resent: u64,
    /// Episodes truncated at a reconnection (their copy had outgrown the
    /// resend limit), and episodes not sent again for the same reason.
    pub episodes_truncated: u64,
    pub episodes_unsent: u64,
}

static NEXT_ACTOR: AtomicU64 = AtomicU64::new(0);

/// The bytes of one step's columns inside a loaned chunk (every column but
/// flags, in schema order), for writing fields in place.
pub struct StepSlot<'a> {
    cols: Vec<&'a mut [u8]>,
}

impl StepSlot<'_> {
    /// Column `i` (schema column order) of this step.
    pub fn column(&mut self, i: usize) -> &mut [u8] {
        self.cols[i]
    }
    /// Number of columns (every schema column but flags).
    pub fn len(&self) -> usize {
        self.cols.len()
    }
    pub fn is_empty(&self) -> bool {
        self.cols.is_empty()
    }
}

impl ActorWriter {
    /// Connects to experiment `experiment` of the daemon behind `control`.
    /// Fails with the daemon's reason if the experiment does not exist.
    pub fn connect(control: &Control, experiment: &str) -> Result<ActorWriter, IpcError> {
        ActorWriter::connect_with(control, experiment, DEFAULT_SEND_TIMEOUT)
    }

    pub fn connect_with(
        control: &Control,
        experiment: &str,
        send_timeout: Duration,
    ) -> Result<ActorWriter, IpcError> {
        let actor = new_actor_id();
        let info: WriterInfo = control.call_as(&ControlRequest::OpenWriter {
            experiment: experiment.to_string(),
            actor: control.link().map(|_| actor),
            seq: control.link().map(|_| 0),
        })?;
        let layout = ChunkLayout::new(&info.schema, info.chunk_steps)
            .ok_or_else(|| IpcError::Protocol("chunk too large".into()))?;
        let ports = ports(control, experiment, actor, &info, &layout, send_timeout)?;
        let pid = std::process::id();
        Ok(ActorWriter {
            watch: control.watch(),
            control: None,
            endpoint: control.endpoint().clone(),
            experiment: experiment.to_string(),
            closed: false,
            ports: Owned::new(ports),
            hash: schema_hash(&info.schema),
            schema: info.schema,
            layout,
            actor,
            pid,
            policy: None,
            chunk: None,
            n: 0,
            unchecked: false,
            episode: 0,
            pos: 0,
            seq: 0,
            rejected: Vec::new(),
            acked: None,
            send_timeout,
            first_seq: 0,
            kept: VecDeque::new(),
            kept_bytes: 0,
            resend_limit: DEFAULT_RESEND_LIMIT,
            spare: Vec::new(),
            uncovered: None,
            archived: None,
            reconnect_wait: super::reconnect_wait(),
            chunks_sent: 0,
            steps_sent: 0,
            reconnects: 0,
            chunks_resent: 0,
            episodes_truncated: 0,
            episodes_unsent: 0,
        })
    }

    /// Most bytes of chunk copies kept for a resend after a crash of the
    /// daemon (default [`DEFAULT_RESEND_LIMIT`]; 0: keep none, so an
    /// episode in flight at a crash is truncated and the episodes the
    /// daemon had not archived are lost).
    pub fn set_resend_limit(&mut self, bytes: usize) {
        self.resend_limit = bytes;
        self.trim_kept();
    }

    /// How long to wait for a new daemon once this one is gone (default
    /// [`super::reconnect_wait`]; zero: fail at once with
    /// [`IpcError::DaemonGone`]).
    pub fn set_reconnect_wait(&mut self, wait: Duration) {
        self.reconnect_wait = wait;
    }

    /// The last episode of this writer the daemon has said is archived
    /// (every earlier one is too, but those a failed `sync` or `close`
    /// reported lost): what survives any crash from now on. Known from
    /// the daemon's acknowledgements, and after `sync`. After a loss (a
    /// full disk) it stops before the lost episode until a `sync` or
    /// `close` has failed saying so, and the copies of the episodes after
    /// it are kept meanwhile.
    pub fn archived_through(&self) -> Option<u64> {
        self.archived
    }

    /// Bytes of chunk copies kept for a resend now.
    pub fn kept_bytes(&self) -> usize {
        self.kept_bytes
    }

    /// Says which params version (`ParamsReader`'s) the policy acting
    /// from now on was built from; every chunk sent after this carries it
    /// (its low 32 bits), so the daemon can say how far the actors lag
    /// the newest policy (`raed status`, the metrics, TensorBoard's
    /// `policy/lag_*`). None: a policy of no learner (random, a file).
    pub fn set_policy_version(&mut self, version: Option<u64>) {
        self.policy = version.map(|v| v as u32);
    }

    pub fn schema(&self) -> &Schema {
        &self.schema
    }
    /// This writer's actor id (unique per process and writer).
    pub fn actor_id(&self) -> u64 {
        self.actor
    }
    /// The current episode number of this actor (0, 1, ...).
    pub fn episode(&self) -> u64 {
        self.episode
    }

    fn loan(&mut self) -> Result<(), IpcError> {
        let c = match &*self.ports {
            Ports::Local { publisher, .. } => {
                let mut c = publisher
                    .loan_slice_uninit(self.layout.total_len)
                    .map_err(ipc_err("loan a chunk"))?;
                for b in c.payload_mut().iter_mut() {
                    b.write(0);
                }
                Chunk::Local(c)
            }
            Ports::Remote { .. } => Chunk::Remote(vec![0; self.layout.total_len]),
        };
        self.chunk = Some(c);
        self.n = 0;
        Ok(())
    }

    fn payload(&mut self) -> &mut [u8] {
        payload_of(self.chunk.as_mut().expect("a chunk is loaned"))
    }

    /// Checks the step [`ActorWriter::next_step`] handed out last, once its
    /// columns are filled, by the rule the daemon applies to every chunk
    /// ([`Steps::check_values`]: finite floats, a discount in [0, 1]). A
    /// step that breaks it is taken back, never sent (the episode goes on
    /// from the step before it; an `end_episode`, `flush` or `sync` that
    /// finds it still does its work up to that step), and the call fails
    /// naming the value.
    /// Every later call of the writer checks it first, so a step filled in
    /// place is refused at the next call at the latest; `append_step`
    /// checks at once.
    pub fn commit_step(&mut self) -> Result<(), IpcError> {
        if !std::mem::take(&mut self.unchecked) || self.n == 0 {
            return Ok(());
        }
        let Some(chunk) = self.chunk.as_mut() else { return Ok(()) };
        let i = self.n as usize - 1;
        let p = payload_of(chunk);
        let layout = &self.layout;
        let col = |c: usize| {
            layout.offsets[c] + i * layout.strides[c]
                ..layout.offsets[c] + (i + 1) * layout.strides[c]
        };
        let step =
            Steps { len: 1, columns: (0..layout.offsets.len()).map(|c| &p[col(c)]).collect() };
        let Err(e) = step.check_values(&self.schema) else { return Ok(()) };
        // Taken back: its bytes zeroed again, as a fresh slot's are.
        for c in 0..layout.offsets.len() {
            p[col(c)].fill(0);
        }
        self.n -= 1;
        self.pos -= 1;
        Err(IpcError::InvalidStep(format!(
            "step {} of episode {} was not sent: {e}",
            self.pos, self.episode
        )))
    }

    /// Begins the next step and hands out its columns to fill in place
    /// (every column but flags; unset bytes are zero). The step belongs to
    /// the current episode (a new one after `end_episode`).
    pub fn next_step(&mut self) -> Result<StepSlot<'_>, IpcError> {
        self.ports.check("writer")?;
        self.commit_step()?;
        if self.pos == u32::MAX {
            return Err(IpcError::InvalidStep("an episode holds at most 2^32 - 1 steps".into()));
        }
        if self.chunk.is_some() && self.n == self.layout.capacity {
            self.send(ChunkEnd::Open)?;
        }
        if self.chunk.is_none() {
            self.loan()?;
        }
        let i = self.n as usize;
        let flags = if self.pos == 0 { FLAG_FIRST } else { 0 };
        let ncols = self.layout.offsets.len();
        let (offsets, strides) = (self.layout.offsets.clone(), self.layout.strides.clone());
        self.n += 1;
        self.pos += 1;
        self.unchecked = true;
        let p = self.payload();
        p[offsets[ncols - 1] + i] = flags;
        let mut cols = Vec::with_capacity(ncols - 1);
        let mut rest: &mut [u8] = p;
        let mut base = 0usize;
        for c in 0..ncols - 1 {
            let start = offsets[c] + i * strides[c];
            let (_, tail) = rest.split_at_mut(start - base);
            let (mine, tail) = tail.split_at_mut(strides[c]);
            cols.push(mine);
            rest = tail;
            base = start + strides[c];
        }
        Ok(StepSlot { cols })
    }

    /// Appends one step from its column values (schema order, all columns
    /// but flags): one copy, into the shared-memory chunk.
    pub fn append_step(&mut self, values: &[&[u8]]) -> Result<(), IpcError> {
        let ncols = self.layout.strides.len() - 1;
        if values.len() != ncols {
            return Err(IpcError::InvalidStep(format!(
                "{} values given, the schema has {ncols} columns besides flags",
                values.len()
            )));
        }
        for (c, v) in values.iter().enumerate() {
            if v.len() != self.layout.strides[c] {
                return Err(IpcError::InvalidStep(format!(
                    "column {c}: {} bytes, expected {}",
                    v.len(),
                    self.layout.strides[c]
                )));
            }
        }
        let mut slot = self.next_step()?;
        for (c, v) in values.iter().enumerate() {
            slot.column(c).copy_from_slice(v);
        }
        self.commit_step()
    }

    /// Ends the current episode at its last appended step (which holds the
    /// final observation) and sends what is pending.
    pub fn end_episode(&mut self, end: EpisodeEnd) -> Result<(), IpcError> {
        self.ports.check("writer")?;
        // A last step that breaks the rule is taken back, and the episode
        // ends at the step before it; the call still fails, naming it.
        let committed = self.commit_step();
        if self.pos == 0 {
            committed?;
            return Err(IpcError::InvalidStep("no episode in progress".into()));
        }
        let code = match end {
            EpisodeEnd::Terminal => ChunkEnd::Terminal,
            EpisodeEnd::Truncated => ChunkEnd::Truncated,
        };
        if self.chunk.is_some() && self.n > 0 {
            let flags_off =
                self.layout.offsets[self.layout.offsets.len() - 1] + self.n as usize - 1;
            let last = FLAG_LAST | if end == EpisodeEnd::Terminal { FLAG_TERMINAL } else { 0 };
            self.payload()[flags_off] |= last;
            self.send(code)?;
        } else {
            // The last step went out with an earlier chunk: a marker ends it.
            self.loan()?;
            self.send_kind(ChunkKind::End, code)?;
        }
        self.episode += 1;
        self.pos = 0;
        // Rejections of earlier chunks are reported once the episode has
        // ended here too, so the writer's state stays true.
        committed.and(self.check_rejected())
    }

    /// Sends the steps gathered so far (the episode stays open).
    pub fn flush(&mut self) -> Result<(), IpcError> {
        self.ports.check("writer")?;
        // A bad last step is taken back; the steps before it still go.
        let committed = self.commit_step();
        if self.chunk.is_some() && self.n > 0 {
            self.send(ChunkEnd::Open)?;
        }
        committed.and(self.check_rejected())
    }

    fn send(&mut self, end: ChunkEnd) -> Result<(), IpcError> {
        self.send_kind(ChunkKind::Steps, end)
    }

    fn send_kind(&mut self, kind: ChunkKind, end: ChunkEnd) -> Result<(), IpcError> {
        let n = if kind == ChunkKind::End { 0 } else { self.n };
        loop {
            let h = ChunkHeader {
                kind,
                schema_hash: self.hash,
                actor: self.actor,
                episode: self.episode,
                first_pos: self.pos - n,
                steps: n,
                capacity: self.layout.capacity,
                end,
                seq: self.seq,
                pid: self.pid,
                policy: self.policy,
            };
            match self.transmit(h) {
                Err(IpcError::DaemonGone { pid, .. }) => {
                    if !self.reconnect(pid)? {
                        self.n = 0;
                        return Ok(());
                    }
                }
                Ok(()) => {
                    self.n = 0;
                    return Ok(());
                }
                Err(e) => return Err(e),
            }
        }
    }

    /// Sends the loaned chunk with header `h` (its seq this writer's next),
    /// after waiting for the flow-control window, and keeps a copy of it
    /// for a resend. `DaemonGone` before the send leaves the chunk loaned;
    /// after it, the chunk counts as sent (its copy goes again).
    fn transmit(&mut self, mut h: ChunkHeader) -> Result<(), IpcError> {
        // Flow control: at most WINDOW chunks in flight (sent, not yet
        // acknowledged), fewer than the daemon's queue holds, so a send
        // never meets a full queue.
        self.ports.check("writer")?;
        let start = Instant::now();
        self.watch.check()?;
        while self.seq >= self.acked.map_or(0, |a| a + 1) + WINDOW {
            self.watch.check()?;
            self.poll_feedback()?;
            if start.elapsed() > self.send_timeout {
                return Err(IpcError::Timeout {
                    what: "the daemon to take chunks (is it running? rate-limited?)".into(),
                    waited_ms: start.elapsed().as_millis() as u64,
                });
            }
            if start.elapsed() > Duration::from_millis(200) {
                // Acknowledgements travel on a lossy broadcast; after a
                // while ask the daemon directly (a barrier on the chunk
                // this send needs taken).
                let need = self.seq + 1 - WINDOW;
                let taken = self.barrier(need, false)?;
                self.acked = Some(self.acked.map_or(taken, |a| a.max(taken)));
                break;
            }
            std::thread::sleep(Duration::from_micros(50));
        }
        h.seq = self.seq;
        h.encode(&mut self.payload()[..CHUNK_HEADER_LEN]);
        if matches!(self.chunk, Some(Chunk::Remote(_))) {
            return self.transmit_remote(h);
        }
        self.keep(h.episode);
        let Some(Chunk::Local(c)) = self.chunk.take() else { unreachable!("a chunk is loaned") };
        // SAFETY: every byte was initialised when the chunk was loaned.
        let sent = unsafe { c.assume_init() }.send();
        if !matches!(sent, Ok(d) if d > 0) {
            if let Err(gone) = self.watch.check_now() {
                // Sent as far as this writer can tell: its copy goes to the
                // next daemon.
                self.count_sent(&h);
                return Err(gone);
            }
        }
        match sent {
            Ok(0) => Err(IpcError::Ipc(format!("chunk {} reached no daemon", h.seq))),
            Ok(_) => {
                self.count_sent(&h);
                Ok(())
            }
            Err(iceoryx2::port::SendError::UnableToDeliver) => Err(IpcError::Timeout {
                what: "the daemon to take a chunk (is it running? rate-limited?)".into(),
                waited_ms: 0,
            }),
            Err(e) => Err(IpcError::Ipc(format!("send a chunk: {e:?}"))),
        }
    }

    fn count_sent(&mut self, h: &ChunkHeader) {
        self.seq += 1;
        self.chunks_sent += 1;
        self.steps_sent += u64::from(h.steps);
    }

    /// Keeps a copy of the loaned chunk (of `episode`) for a resend,
    /// within the resend limit.
    fn keep(&mut self, episode: u64) {
        if !self.keeps(episode) {
            return;
        }
        let mut copy = self.spare.pop().unwrap_or_default();
        copy.clear();
        copy.extend_from_slice(self.payload());
        self.keep_bytes(episode, KeptBytes::Copy(copy));
    }

    /// [`Self::transmit`]'s send of a remote chunk: Zenoh takes the buffer
    /// as it is (no copy here), and the copy kept for a resend is the same
    /// buffer; whether it arrived is the acknowledgements' and barriers'
    /// business.
    fn transmit_remote(&mut self, h: ChunkHeader) -> Result<(), IpcError> {
        let Some(Chunk::Remote(v)) = self.chunk.take() else { unreachable!("a remote chunk") };
        let z = ZBytes::from(v);
        if self.keeps(h.episode) {
            self.keep_bytes(h.episode, KeptBytes::Sent(z.clone()));
        }
        let Ports::Remote { publisher, link, .. } = &*self.ports else {
            unreachable!("a remote chunk is loaned only with remote ports")
        };
        publisher.put(z).wait().map_err(zerr(link.locator(), "send a chunk"))?;
        self.count_sent(&h);
        Ok(())
    }

    /// Whether chunks of `episode` are kept for a resend.
    fn keeps(&self, episode: u64) -> bool {
        self.resend_limit > 0 && self.uncovered != Some(episode)
    }

    fn keep_bytes(&mut self, episode: u64, bytes: KeptBytes) {
        self.kept_bytes += bytes.len();
        self.kept.push_back(Kept { episode, bytes });
        self.trim_kept();
    }

    /// Drops the oldest episodes' copies while over the limit; once only
    /// the episode in flight is left, it stops being covered.
    fn trim_kept(&mut self) {
        while self.kept_bytes > self.resend_limit {
            let Some(oldest) = self.kept.front().map(|k| k.episode) else { break };
            if oldest == self.episode {
                self.uncovered = Some(oldest);
            } else {
                self.episodes_unsent += 1;
            }
            self.forget(|e| e == oldest);
        }
    }

    /// Drops the copies of the episodes `done` says are settled.
    fn forget(&mut self, done: impl Fn(u64) -> bool) {
        while let Some(k) = self.kept.front() {
            if !done(k.episode) {
                break;
            }
            let k = self.kept.pop_front().expect("just looked");
            self.kept_bytes -= k.bytes.len();
            k.bytes.recycle(&mut self.spare);
        }
    }

    /// After the daemon died (`gone`, its pid): waits for a new daemon on
    /// the root, reopens the experiment there and sends the kept chunks
    /// again. Returns whether the chunk in hand, if any, is still to be
    /// sent (false: there is none, or it was an end marker of an episode
    /// the new daemon cannot have).
    fn reconnect(&mut self, mut gone: u32) -> Result<bool, IpcError> {
        let deadline = Instant::now() + self.reconnect_wait;
        let n = self.n;
        // The chunk in hand belongs to the old daemon's publisher: its
        // bytes go into a chunk of the new one.
        let mut in_hand: Option<Vec<u8>> = None;
        if self.chunk.is_some() {
            in_hand = Some(self.payload().to_vec());
            self.chunk = None;
        }
        self.control = None;
        let mut kept: VecDeque<Kept> = VecDeque::new();
        loop {
            // What a daemon that died during the resend took again comes
            // first, then what was not sent yet.
            let mut again = std::mem::take(&mut self.kept);
            again.append(&mut kept);
            kept = again;
            self.kept_bytes = 0;
            let control =
                super::wait_for_daemon(&self.endpoint, gone, deadline, self.reconnect_wait)?;
            // The resend below begins at this writer's next seq.
            let open = ControlRequest::OpenWriter {
                experiment: self.experiment.clone(),
                actor: control.link().map(|_| self.actor),
                seq: control.link().map(|_| self.seq),
            };
            let info: WriterInfo = match control.call_as(&open) {
                Ok(i) => i,
                Err(IpcError::DaemonGone { pid, .. }) => {
                    gone = pid;
                    continue;
                }
                Err(IpcError::Refused(why)) => {
                    return Err(IpcError::Refused(format!(
                        "the daemon of {} is back, without \
                        experiment `{}` (it was closed, or not resumed): {why}",
                        self.endpoint, self.experiment
                    )))
                }
                Err(_) if Instant::now() < deadline => {
                    std::thread::sleep(Duration::from_millis(100));
                    continue;
                }
                Err(e) => return Err(e),
            };
            if schema_hash(&info.schema) != self.hash || info.chunk_steps != self.layout.capacity {
                return Err(IpcError::Protocol(format!(
                    "experiment `{}` came back with another schema or chunk size",
                    self.experiment
                )));
            }
            let p = ports(
                &control,
                &self.experiment,
                self.actor,
                &info,
                &self.layout,
                self.send_timeout,
            )?;
            // The old ports go first (a remote writer's token is declared
            // again, by the new ones).
            self.ports = Owned::new(p);
            self.watch = control.watch();
            self.control = Some(control);
            // The new daemon has taken nothing of this writer.
            self.acked = self.seq.checked_sub(1);
            self.first_seq = self.seq;
            self.reconnects += 1;
            match self.resend(&mut kept) {
                Ok(()) => break,
                Err(IpcError::DaemonGone { pid, .. }) => gone = pid,
                Err(e) => return Err(e),
            }
        }
        let episode_covered = self.uncovered != Some(self.episode);
        if !episode_covered && self.pos > 0 {
            // Its first steps cannot be sent again: the episode is
            // truncated where the new daemon takes over, and its remaining
            // steps begin a new episode.
            self.episodes_truncated += 1;
            self.uncovered = None;
            self.episode += 1;
            match &mut in_hand {
                Some(bytes)
                    if ChunkHeader::decode(bytes).is_ok_and(|h| h.kind == ChunkKind::Steps) =>
                {
                    let flags = self.layout.offsets[self.layout.offsets.len() - 1];
                    bytes[flags] |= crate::schema::FLAG_FIRST;
                    self.pos = n;
                }
                _ => {
                    self.pos = 0;
                    in_hand = None;
                }
            }
        }
        match in_hand {
            Some(bytes) => {
                self.loan()?;
                self.payload().copy_from_slice(&bytes);
                self.n = n;
                Ok(true)
            }
            None => Ok(false),
        }
    }

    /// Sends `kept` (copies of chunks sent to a daemon now gone) again, in
    /// order, with new sequence numbers; each is kept again as it goes.
    fn resend(&mut self, kept: &mut VecDeque<Kept>) -> Result<(), IpcError> {
        while let Some(k) = kept.front() {
            let bytes = k.bytes.bytes();
            let h = ChunkHeader::decode(&bytes)
                .map_err(|e| IpcError::Protocol(format!("a kept chunk: {e}")))?;
            self.loan()?;
            self.payload().copy_from_slice(&bytes);
            drop(bytes);
            self.transmit(h)?;
            self.chunks_resent += 1;
            let k = kept.pop_front().expect("just looked");
            k.bytes.recycle(&mut self.spare);
        }
        Ok(())
    }

    /// Sends what is pending and waits until the daemon has taken every
    /// chunk this writer sent (iceoryx2 drops the queued samples of a
    /// publisher whose process ends before they are read: an actor must
    /// close before it exits). An open episode stays open.
    pub fn sync(&mut self) -> Result<(), IpcError> {
        self.ports.check("writer")?;
        // A bad last step is taken back; the steps before it still go.
        let committed = self.commit_step();
        let synced = self.sync_sent();
        committed.and(synced)
    }

    fn sync_sent(&mut self) -> Result<(), IpcError> {
        if self.chunk.is_some() && self.n > 0 {
            self.send(ChunkEnd::Open)?;
        }
        while self.seq > self.first_seq {
            match self.barrier(self.seq - 1, true) {
                Ok(taken) => {
                    self.acked = Some(self.acked.map_or(taken, |a| a.max(taken)));
                    // Every episode ended before is archived now.
                    let current = self.episode;
                    self.forget(|e| e < current);
                    if let Some(last) = current.checked_sub(1) {
                        self.archived = Some(self.archived.map_or(last, |a| a.max(last)));
                    }
                    break;
                }
                Err(IpcError::DaemonGone { pid, .. }) => {
                    self.reconnect(pid)?;
                }
                Err(e) => return Err(e),
            }
        }
        self.check_rejected()
    }

    /// Waits until the daemon has taken chunk `seq`; returns the last chunk
    /// it has taken from this writer.
    /// `losses`: fail if episodes of this writer were lost (see
    /// `ControlRequest::Barrier`).
    fn barrier(&mut self, seq: u64, losses: bool) -> Result<u64, IpcError> {
        self.watch.check_now()?;
        if self.control.is_none() {
            match Control::connect_to(&self.endpoint) {
                Ok(c) => self.control = Some(c),
                Err(e) => {
                    self.watch.check_now()?;
                    return Err(e);
                }
            }
        }
        // The daemon answers `pending` after a few seconds; ask again while
        // it keeps taking this writer's chunks (a paced experiment takes
        // them as fast as its learners sample), give up once it has taken
        // none for BARRIER_STALL. A remote writer whose chunks stop being
        // taken for RESEND_AFTER sends those after the last taken again
        // (chunks put while a link was down reached nobody; the gateway
        // drops the ones it already has).
        let (start, mut progress, mut last) = (Instant::now(), Instant::now(), None);
        let mut resent = Instant::now();
        loop {
            // The writer's own watch: its control connection may have been
            // made after the daemon it wrote to was gone.
            self.watch.check_now()?;
            let c = self.control.as_ref().expect("just connected");
            let v = match c.call(&ControlRequest::Barrier {
                experiment: self.experiment.clone(),
                actor: self.actor,
                seq,
                losses,
            }) {
                Ok(v) => v,
                Err(e) => {
                    // A daemon that died mid-call is said as such.
                    self.watch.check_now()?;
                    return Err(e);
                }
            };
            let passed: BarrierPassed =
                serde_json::from_value(v).map_err(|e| IpcError::Protocol(e.to_string()))?;
            let taken = passed.taken;
            if !passed.pending {
                return Ok(taken.unwrap_or(seq));
            }
            if taken > last {
                (last, progress) = (taken, Instant::now());
            } else if progress.elapsed() > BARRIER_STALL {
                return Err(IpcError::Timeout {
                    what: format!(
                        "the daemon to take chunk {seq}: it took none of this writer's \
                        for {} s (last taken: {last:?})",
                        BARRIER_STALL.as_secs()
                    ),
                    waited_ms: start.elapsed().as_millis() as u64,
                });
            }
            if matches!(*self.ports, Ports::Remote { .. })
                && progress.elapsed() > RESEND_AFTER
                && resent.elapsed() > RESEND_AFTER
            {
                self.resend_untaken(taken)?;
                resent = Instant::now();
            }
        }
    }

    /// A remote writer's resend to the same daemon: every kept chunk after
    /// `taken` goes again as it was (same sequence number), in order.
    fn resend_untaken(&mut self, taken: Option<u64>) -> Result<(), IpcError> {
        let Ports::Remote { publisher, link, .. } = &*self.ports else { return Ok(()) };
        for k in &self.kept {
            let h = ChunkHeader::decode(&k.bytes.bytes())
                .map_err(|e| IpcError::Protocol(format!("a kept chunk: {e}")))?;
            if taken.is_some_and(|t| h.seq <= t) || h.seq < self.first_seq {
                continue;
            }
            let again = match &k.bytes {
                KeptBytes::Sent(z) => z.clone(),
                KeptBytes::Copy(v) => ZBytes::from(v.clone()),
            };
            publisher.put(again).wait().map_err(zerr(link.locator(), "send a chunk again"))?;
            self.chunks_resent += 1;
        }
        Ok(())
    }

    /// Ends an open episode as truncated, sends everything and waits until
    /// the daemon has it (see [`ActorWriter::sync`]).
    pub fn close(mut self) -> Result<(), IpcError> {
        self.close_inner()
    }

    fn close_inner(&mut self) -> Result<(), IpcError> {
        if self.closed {
            return Ok(());
        }
        self.ports.check("writer")?;
        self.closed = true;
        // The barrier always runs, whatever went wrong before it: chunks
        // still queued would be lost when the process exits. A last step
        // that breaks the rules is taken back, and the episode ends at the
        // step before it.
        let committed = self.commit_step();
        let ended = if self.pos > 0 { self.end_episode(EpisodeEnd::Truncated) } else { Ok(()) };
        let synced = self.sync();
        committed.and(ended).and(synced)
    }

    /// Reads the daemon's feedback: acknowledgements and rejections.
    fn poll_feedback(&mut self) -> Result<(), IpcError> {
        // A forked child must not take the parent's feedback.
        self.ports.check("writer")?;
        loop {
            let f = match &*self.ports {
                Ports::Local { rejects, .. } => {
                    match rejects.receive().map_err(ipc_err("feedback"))? {
                        Some(s) => serde_json::from_slice::<Feedback>(s.payload()),
                        None => break,
                    }
                }
                Ports::Remote { feedback, .. } => match feedback.try_recv() {
                    Ok(Some(s)) => serde_json::from_slice::<Feedback>(&s.payload().to_bytes()),
                    _ => break,
                },
            };
            // A message this client cannot read is another version's: the
            // writer goes on without it (its close still waits on the
            // barrier, which is typed and checked).
            let Ok(f) = f else { continue };
            if f.actor() != self.actor {
                continue;
            }
            match f {
                Feedback::Taken { taken, archived, .. } => {
                    self.acked = Some(self.acked.map_or(taken, |a| a.max(taken)));
                    if let Some(a) = archived {
                        self.forget(|e| e <= a);
                        self.archived = Some(self.archived.map_or(a, |x| x.max(a)));
                    }
                }
                Feedback::Rejected { reason, .. } => self.rejected.push(reason),
            }
        }
        Ok(())
    }

    /// Rejections the daemon reported for this actor's chunks.
    fn check_rejected(&mut self) -> Result<(), IpcError> {
        self.poll_feedback()?;
        match self.rejected.pop() {
            Some(r) => Err(IpcError::Refused(format!("a chunk was rejected: {r}"))),
            None => Ok(()),
        }
    }

    /// Waits up to `timeout` for the daemon's verdict on chunks sent so far
    /// (rejections arrive asynchronously); returns the reasons.
    pub fn rejections(&mut self, timeout: Duration) -> Vec<String> {
        let until = std::time::Instant::now() + timeout;
        let mut out = Vec::new();
        while std::time::Instant::now() < until {
            match self.check_rejected() {
                Err(IpcError::Refused(r)) => out.push(r),
                _ => std::thread::sleep(Duration::from_millis(5)),
            }
        }
        out
    }

    /// Sends raw bytes as a chunk, for tests of the daemon's validation.
    #[doc(hidden)]
    pub fn send_raw(&mut self, bytes: &[u8]) -> Result<(), IpcError> {
        match &*self.ports {
            Ports::Local { publisher, .. } => {
                let c = publisher.loan_slice_uninit(bytes.len()).map_err(ipc_err("loan"))?;
                c.write_from_slice(bytes).send().map_err(ipc_err("send"))?;
            }
            Ports::Remote { publisher, link, .. } => {
                publisher.put(bytes.to_vec()).wait().map_err(zerr(link.locator(), "send"))?;
            }
        }
        Ok(())
    }

    /// The chunk layout and header this writer would use, for tests.
    #[doc(hidden)]
    pub fn raw_parts(&self) -> (ChunkLayout, u64, u64, u32) {
        (self.layout.clone(), self.hash, self.actor, self.pid)
    }
}

/// The bytes of a loaned chunk.
fn payload_of(chunk: &mut Chunk) -> &mut [u8] {
    match chunk {
        Chunk::Local(c) => {
            let p = c.payload_mut();
            // SAFETY: every byte was initialised (zeroed) when the chunk
            // was loaned; MaybeUninit<u8> and u8 have the same layout.
            unsafe { std::slice::from_raw_parts_mut(p.as_mut_ptr() as *mut u8, p.len()) }
        }
        Chunk::Remote(v) => v,
    }
}

impl Drop for ActorWriter {
    fn drop(&mut self) {
        if !self.ports.here() {
            // A forked child's copy: nothing of it is the child's to end,
            // send or return (see `Owned`).
            std::mem::forget(self.chunk.take());
            return;
        }
        // As `close`; errors cannot be reported here (call `close` to see them).
        let _ = self.close_inner();
    }
}
