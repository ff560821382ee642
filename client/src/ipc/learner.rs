//! The learners' face: a [`BatchStream`] receives mixed batches of one
//! experiment. Each batch is a request answered by the daemon with a
//! shared-memory response holding the struct-of-arrays batch; the learner
//! reads its arrays in place ([`ReceivedBatch::batch`]), with no copy and no
//! deserialisation. `prefetch` requests stay in flight, so the daemon
//! samples ahead while the learner trains.
//!
//! When the daemon dies, a stream waits for a new daemon on the root (up
//! to [`super::reconnect_wait`]), which resumes the experiment, and opens
//! the same stream there (same spec; priorities start afresh, since the
//! dead daemon's are gone). Batches held from the old daemon stay
//! readable.

use super::control::{Control, ControlRequest, StreamInfo, StreamSpec};
use super::{ipc_err, service_name, IpcError, Svc};
use crate::batch::{Batch, BatchBuf, BatchLayout, BATCH_ALIGN};
use crate::remote::{copy_range, keys, zerr, Endpoint, Link};
use iceoryx2::pending_response::PendingResponse;
use iceoryx2::port::client::Client;
use iceoryx2::prelude::*;
use iceoryx2::response::Response;
use std::collections::VecDeque;
use std::sync::Arc;
use std::time::{Duration, Instant};
use zenoh::bytes::ZBytes;
use zenoh::handlers::FifoChannelHandler;
use zenoh::query::Reply;
use zenoh::Wait;

use crate::wire::{
    BatchStatus, PriorityUpdates, ResponseHeader, MAX_REQUEST_UPDATES, RESPONSE_HEADER_LEN,
};

type StreamClient = Client<Svc, [u8], (), [u8], ()>;

/// A batch request in flight.
enum Pending {
    Local(PendingResponse<Svc, [u8], (), [u8], ()>),
    /// A query to the gateway; its reply is the daemon's response bytes.
    Remote(FifoChannelHandler<Reply>),
}

/// Where a received batch's bytes are held.
enum Held {
    /// The daemon's response in shared memory.
    Local(Response<Svc, [u8], ()>),
    /// A remote daemon's response as Zenoh received it (one contiguous
    /// buffer, the batch 64-byte aligned in it: read in place).
    Remote(ZBytes),
    /// A remote response copied into an aligned buffer (it came in pieces,
    /// or misaligned).
    Copied(Pooled),
}

/// The buffers of a stream's copied remote batches once their batches are
/// dropped, kept for the next ones: a fresh multi-MB buffer costs a pass
/// that zeroes it, besides the copy (2% of a remote vision batch's CPU).
type Spare = Arc<std::sync::Mutex<Vec<BatchBuf>>>;

/// Spare buffers a stream keeps: enough for a learner that drops each
/// batch before it takes the next, or holds one while it takes another.
const SPARE_MAX: usize = 2;

/// A copied batch's buffer, back to its stream's spares when dropped
/// (unless the stream is gone, or has enough).
struct Pooled {
    buf: BatchBuf,
    home: std::sync::Weak<std::sync::Mutex<Vec<BatchBuf>>>,
}

impl Drop for Pooled {
    fn drop(&mut self) {
        let Some(home) = self.home.upgrade() else { return };
        let mut spare = home.lock().unwrap_or_else(|p| p.into_inner());
        if spare.len() < SPARE_MAX {
            spare.push(std::mem::replace(&mut self.buf, BatchBuf::new(0)));
        }
    }
}

/// One received batch, held until dropped (in shared memory, or in the
/// buffer a remote one arrived in).
pub struct ReceivedBatch {
    held: super::Owned<Held>,
    layout: std::sync::Arc<BatchLayout>,
    /// Index of the batch in the stream.
    pub index: u64,
    pub offline: u32,
    pub online: u32,
    /// The experiment's environment steps (transitions ingested) when the
    /// daemon sampled this batch: a learner's clock in env steps, exact per
    /// batch, with no control call.
    pub env_steps: u64,
    offset: usize,
}

impl ReceivedBatch {
    /// The whole response the batch came in (header, padding, batch), for
    /// the daemon's gateway, which sends it on.
    #[doc(hidden)]
    pub fn raw_response(&self) -> &[u8] {
        match &*self.held {
            Held::Local(r) => r.payload(),
            Held::Remote(z) => z.slices().next().unwrap_or(&[]),
            Held::Copied(b) => b.buf.as_bytes(),
        }
    }

    /// The batch, read in place.
    pub fn batch(&self) -> Result<Batch<'_>, IpcError> {
        let p = self.raw_response();
        let bytes = p
            .get(self.offset..self.offset + self.layout.total_len)
            .ok_or_else(|| IpcError::Protocol("response shorter than its batch".into()))?;
        Ok(Batch::new(&self.layout, bytes)?)
    }
}

/// The transport side of a stream: the daemon's stream service
/// (iceoryx2), or a remote daemon's stream key, with the liveliness token
/// that tells its gateway when the learner is gone.
enum StreamPorts {
    // Dropped before the node (fields drop in order).
    Local { client: StreamClient, _node: Node<Svc> },
    Remote { link: Arc<Link>, key: String, _token: zenoh::liveliness::LivelinessToken },
}

/// A stream of batches from the daemon.
pub struct BatchStream {
    ports: super::Owned<StreamPorts>,
    endpoint: Endpoint,
    spec: StreamSpec,
    reconnect_wait: Duration,
    /// Times this stream was opened again on a new daemon.
    pub reconnects: u64,
    /// Why the stream ended, once the daemon said so: later calls answer
    /// at once instead of waiting on requests nobody serves.
    closed: Option<String>,
    /// Whether a request of this stream ever reached the daemon's server.
    served: bool,
    info: StreamInfo,
    layout: std::sync::Arc<BatchLayout>,
    pending: super::Owned<VecDeque<Pending>>,
    prefetch: usize,
    timeout: Duration,
    watch: super::DaemonWatch,
    /// Priority updates not sent yet: they go with the next request.
    updates: PriorityUpdates,
    request_buf: Vec<u8>,
    /// Remote: where in a 64-byte line the last response's buffer began,
    /// told to the gateway with each request so that it pads the batch
    /// onto a line boundary of the buffer the next response arrives in.
    residue: usize,
    /// Remote responses that had to be copied to align them (or to join
    /// their pieces): zero once the gateway's padding meets the buffers.
    pub remote_copies: u64,
    /// Buffers for those copies, back from dropped batches.
    spare: Spare,
    /// Remote requests that ended unanswered while the daemon was in
    /// sight, and were sent again.
    pub lost_queries: u64,
    /// Asked every [`INTERRUPT_EVERY`] while `next` waits: true ends the
    /// wait ([`BatchStream::set_interrupt`]).
    interrupt: Option<Box<dyn FnMut() -> bool + Send>>,
}

/// How often a waiting `next` asks its interrupt check.
const INTERRUPT_EVERY: Duration = Duration::from_millis(50);

impl BatchStream {
    /// Opens a stream; `timeout` bounds every wait for a batch.
    pub fn open(
        control: &Control,
        spec: StreamSpec,
        timeout: Duration,
    ) -> Result<BatchStream, IpcError> {
        let prefetch = spec.prefetch.clamp(1, 16) as usize;
        let info: StreamInfo = control.call_as(&ControlRequest::OpenStream(spec.clone()))?;
        let ports = Self::ports(control, &info)?;
        let layout = std::sync::Arc::new(info.layout.clone());
        let mut s = BatchStream {
            ports: super::Owned::new(ports),
            endpoint: control.endpoint().clone(),
            spec,
            reconnect_wait: super::reconnect_wait(),
            reconnects: 0,
            closed: None,
            served: false,
            info,
            layout,
            pending: super::Owned::new(VecDeque::new()),
            prefetch,
            timeout,
            watch: control.watch(),
            updates: PriorityUpdates::default(),
            request_buf: Vec::new(),
            residue: 0,
            remote_copies: 0,
            spare: Spare::default(),
            lost_queries: 0,
            interrupt: None,
        };
        while s.pending.len() < s.prefetch && s.closed.is_none() {
            s.request()?;
        }
        Ok(s)
    }

    fn ports(control: &Control, info: &StreamInfo) -> Result<StreamPorts, IpcError> {
        if let Some(link) = control.link() {
            let token = link
                .session()
                .liveliness()
                .declare_token(keys::learner(info.id))
                .wait()
                .map_err(zerr(link.locator(), "stream token"))?;
            return Ok(StreamPorts::Remote {
                link: link.clone(),
                key: keys::stream(info.id),
                _token: token,
            });
        }
        let (node, client) = Self::client(control.root(), info)?;
        Ok(StreamPorts::Local { client, _node: node })
    }

    fn client(
        root: &std::path::Path,
        info: &StreamInfo,
    ) -> Result<(Node<Svc>, StreamClient), IpcError> {
        let node = super::node(root, "raed-learner")?;
        let svc = node
            .service_builder(&service_name(&info.service)?)
            .request_response::<[u8], [u8]>()
            .open()
            .map_err(ipc_err("open the stream service"))?;
        let client = svc
            .client_builder()
            .initial_max_slice_len(16)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(ipc_err("stream client"))?;
        Ok((node, client))
    }

    /// A check that `next` calls about every 50 ms while it waits for a
    /// batch (Python's binding checks for Ctrl-C with it). When it returns
    /// true, `next` returns [`IpcError::Interrupted`] at once; the stream
    /// stays usable, and the batch asked for is the next one it returns.
    pub fn set_interrupt(&mut self, check: Box<dyn FnMut() -> bool + Send>) {
        self.interrupt = Some(check);
    }

    /// How long to wait for a new daemon once this one is gone (default
    /// [`super::reconnect_wait`]; zero: fail at once with
    /// [`IpcError::DaemonGone`]).
    pub fn set_reconnect_wait(&mut self, wait: Duration) {
        self.reconnect_wait = wait;
    }

    /// After the daemon died (`gone`, its pid): waits for a new one and
    /// opens the stream there. Its batches must have the same layout.
    fn reconnect(&mut self, mut gone: u32) -> Result<(), IpcError> {
        let deadline = Instant::now() + self.reconnect_wait;
        self.pending.clear();
        // The dead daemon's priorities are gone, and a file restored at
        // the first open is older than what the learner has learnt since.
        let spec = StreamSpec { priorities: None, ..self.spec.clone() };
        loop {
            let control =
                super::wait_for_daemon(&self.endpoint, gone, deadline, self.reconnect_wait)?;
            let info: StreamInfo = match control.call_as(&ControlRequest::OpenStream(spec.clone()))
            {
                Ok(i) => i,
                Err(IpcError::DaemonGone { pid, .. }) => {
                    gone = pid;
                    continue;
                }
                Err(IpcError::Refused(why)) => {
                    return Err(IpcError::StreamClosed(format!(
                        "the daemon of {} is back, but cannot open this stream again: {why}",
                        self.endpoint
                    )));
                }
                Err(_) if Instant::now() < deadline => {
                    std::thread::sleep(Duration::from_millis(100));
                    continue;
                }
                Err(e) => return Err(e),
            };
            return self.adopt(&control, info);
        }
    }

    /// Takes over stream `info`, just opened through `control`, in place
    /// of the one this stream had.
    fn adopt(&mut self, control: &Control, info: StreamInfo) -> Result<(), IpcError> {
        if info.layout != *self.layout {
            return Err(IpcError::Protocol(format!(
                "the stream of `{}` came back with another batch layout",
                self.spec.experiment
            )));
        }
        self.ports = super::Owned::new(Self::ports(control, &info)?);
        self.info = info;
        self.watch = control.watch();
        self.served = false;
        self.closed = None;
        self.updates.clear();
        self.reconnects += 1;
        Ok(())
    }

    /// A remote stream the daemon's gateway dropped while the daemon
    /// stayed: it took this learner for gone (its session was silent past
    /// Zenoh's lease: a stopped process, a long cut). Opened again on the
    /// same daemon, as after a restart (the priorities start afresh).
    fn reopen(&mut self) -> Result<(), IpcError> {
        self.pending.clear();
        let spec = StreamSpec { priorities: None, ..self.spec.clone() };
        let control = Control::connect_to(&self.endpoint)?;
        match control.call_as::<StreamInfo>(&ControlRequest::OpenStream(spec)) {
            Ok(info) => self.adopt(&control, info),
            Err(IpcError::Refused(why)) => Err(IpcError::StreamClosed(format!(
                "the daemon's gateway no longer serves the stream, and it cannot be opened again: \
                    {why}"
            ))),
            Err(e) => Err(e),
        }
    }

    pub fn info(&self) -> &StreamInfo {
        &self.info
    }
    pub fn layout(&self) -> &BatchLayout {
        &self.layout
    }

    /// Queues priority updates for items of earlier batches (`sources`
    /// and `keys` as the batches' arrays give them; priorities >= 0, e.g.
    /// |TD error|). Never blocks and sends nothing now: the updates go
    /// with the stream's next batch request, and the daemon applies them
    /// right before it plans that request's batch. (With `prefetch` batches
    /// in flight, the batches already requested do not see them.) Updates
    /// of keys the stream no longer holds are dropped and counted (`raed
    /// status`, the stream's `priorities`).
    pub fn update_priorities(
        &mut self,
        sources: &[i32],
        keys: &[i64],
        priorities: &[f32],
    ) -> Result<(), IpcError> {
        if sources.len() != keys.len() || keys.len() != priorities.len() {
            return Err(IpcError::Protocol(format!(
                "priority updates: {} sources, {} keys, {} priorities; they must be as many",
                sources.len(),
                keys.len(),
                priorities.len()
            )));
        }
        if self.updates.len() + keys.len() > MAX_REQUEST_UPDATES {
            return Err(IpcError::Protocol(format!(
                "more than {MAX_REQUEST_UPDATES} priority updates are waiting for the next request"
            )));
        }
        self.updates.sources.extend_from_slice(sources);
        self.updates.keys.extend_from_slice(keys);
        self.updates.priorities.extend_from_slice(priorities);
        Ok(())
    }

    /// Priority updates waiting for the next request.
    pub fn pending_updates(&self) -> usize {
        self.updates.len()
    }

    fn request(&mut self) -> Result<(), IpcError> {
        self.updates.encode_request(&mut self.request_buf);
        let (link, key) = match &*self.ports {
            StreamPorts::Local { client, .. } => {
                let p = client
                    .loan_slice_uninit(self.request_buf.len())
                    .map_err(ipc_err("loan a request"))?
                    .write_from_slice(&self.request_buf)
                    .send()
                    .map_err(ipc_err("request a batch"))?;
                self.updates.clear();
                // A request sent once the daemon has dropped the stream's
                // server reaches nobody and would never be answered (nor look
                // disconnected): the stream is closed, and the next call says
                // so.
                if p.number_of_server_connections() > 0 {
                    self.served = true;
                } else if self.served {
                    // Not when the daemon is gone: then the stream is opened
                    // again.
                    self.watch.check_now()?;
                    self.closed.get_or_insert_with(|| "the daemon closed the stream".into());
                    return Ok(());
                }
                self.pending.push_back(Pending::Local(p));
                return Ok(());
            }
            StreamPorts::Remote { link, key, .. } => (link, key),
        };
        // The same request bytes, as a query; the alignment hint rides in
        // the selector's parameters. Blocking congestion control holds the
        // response back on a full link instead of dropping it.
        let replies = link
            .session()
            .get(format!("{key}?{}={}", REMOTE_RESIDUE, self.residue))
            .payload(self.request_buf.clone())
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .consolidation(zenoh::query::ConsolidationMode::None)
            .timeout(self.timeout.max(Duration::from_secs(1)))
            .wait()
            .map_err(zerr(link.locator(), "request a batch"))?;
        self.updates.clear();
        self.served = true;
        self.pending.push_back(Pending::Remote(replies));
        Ok(())
    }

    /// The next batch. Waits at most the stream's timeout. A batch the
    /// daemon could not serve is [`IpcError::NoBatch`] with its status code
    /// (transient ones: the rate limiter, no data yet; the stream stays
    /// usable) and reason; a closed stream is [`IpcError::StreamClosed`].
    // Not `Iterator::next`: a stream's errors (the limiter, a closed stream,
    // a gone daemon) are answers the caller acts on, not an end.
    #[allow(clippy::should_implement_trait)]
    pub fn next(&mut self) -> Result<ReceivedBatch, IpcError> {
        self.ports.check("stream")?;
        loop {
            match self.next_here() {
                Err(IpcError::DaemonGone { pid, .. }) => self.reconnect(pid)?,
                r => return r,
            }
        }
    }

    /// `next`, from the daemon connected now.
    fn next_here(&mut self) -> Result<ReceivedBatch, IpcError> {
        if let Some(why) = &self.closed {
            return Err(IpcError::StreamClosed(why.clone()));
        }
        if self.pending.is_empty() {
            self.request()?;
            if let Some(why) = &self.closed {
                return Err(IpcError::StreamClosed(why.clone()));
            }
        }
        let start = Instant::now();
        // When the interrupt check was last asked.
        let mut asked = start;
        // Opened again once in this call, after the gateway dropped it;
        // queries lost and sent again in this call.
        let (mut reopened, mut lost) = (false, 0);
        let held = loop {
            let front = self.pending.front().expect("a request is pending");
            match front {
                Pending::Local(front) => {
                    let got = front.receive().map_err(|e| match e {
                        iceoryx2::port::ReceiveError::ExceedsMaxBorrows => IpcError::Ipc(format!(
                            "too many batches of this stream are held: it lends {} at once \
                                    (its {} request slots, 2 × (prefetch {} + 1), each {} = held), \
                                    fewer when those kept came through the same slot; let some go \
                                    (a batch's arrays keep it), keep copies (Python: \
                                    batch.copy()), or open the stream with a larger held (at most \
                                    {}) or prefetch",
                            self.spec.lendable(),
                            self.spec.slots(),
                            self.spec.prefetch.clamp(1, 16),
                            self.spec.held_per_slot(),
                            super::control::MAX_HELD
                        )),
                        e => ipc_err("receive a batch")(e),
                    })?;
                    if let Some(r) = got {
                        break Held::Local(r);
                    }
                    if !front.is_connected() && !front.has_response() {
                        // Closed by the daemon, or the daemon is gone.
                        self.watch.check_now()?;
                        let why = "the daemon closed the stream".to_string();
                        self.closed = Some(why.clone());
                        return Err(IpcError::StreamClosed(why));
                    }
                }
                Pending::Remote(replies) => match replies.recv_timeout(Duration::from_millis(20)) {
                    Ok(Some(reply)) => match reply.into_result() {
                        Ok(sample) => break self.hold_remote(sample.payload().clone())?,
                        Err(e) => {
                            let why = e.payload().try_to_string().map_or_else(
                                |_| "the daemon closed the stream".to_string(),
                                |s| s.into_owned(),
                            );
                            self.closed = Some(why.clone());
                            self.pending.clear();
                            return Err(IpcError::StreamClosed(why));
                        }
                    },
                    Ok(None) => {}
                    // The query ended unanswered: the link was cut, the
                    // daemon is gone, or its gateway no longer has the
                    // stream.
                    Err(_) => {
                        // The daemon in sight: the query was lost on the
                        // way (right after the open, a hop may not know the
                        // stream's queryable yet: its declaration can come
                        // after the open's answer), or the gateway no
                        // longer serves the stream. Asked again a few
                        // times, then the stream is opened again.
                        if !self.watch.out_of_sight()
                            && lost < LOST_RETRIES
                            && start.elapsed() <= self.timeout
                        {
                            self.watch.check_now()?;
                            lost += 1;
                            self.lost_queries += 1;
                            std::thread::sleep(Duration::from_millis(50) * lost);
                            self.pending.pop_front();
                            self.request()?;
                            continue;
                        }
                        // The daemon's token may go (or change) a moment
                        // after its queries ended: look for up to SETTLE.
                        let settle = Instant::now();
                        while !self.watch.out_of_sight() && settle.elapsed() < SETTLE {
                            self.watch.check_now()?;
                            std::thread::sleep(Duration::from_millis(20));
                        }
                        self.watch.check_now()?;
                        if self.watch.out_of_sight() {
                            self.watch.wait_in_sight(Instant::now() + self.reconnect_wait)?;
                            // The same daemon, back in sight: ask again.
                            self.pending.clear();
                            while self.pending.len() < self.prefetch {
                                self.request()?;
                            }
                            continue;
                        }
                        if start.elapsed() <= self.timeout && !reopened {
                            reopened = true;
                            self.reopen()?;
                            while self.pending.len() < self.prefetch {
                                self.request()?;
                            }
                            continue;
                        }
                        if start.elapsed() <= self.timeout {
                            let why =
                                "the daemon's gateway no longer serves the stream".to_string();
                            self.closed = Some(why.clone());
                            return Err(IpcError::StreamClosed(why));
                        }
                    }
                },
            }
            self.watch.check()?;
            if asked.elapsed() >= INTERRUPT_EVERY {
                asked = Instant::now();
                if self.interrupt.as_mut().is_some_and(|check| check()) {
                    return Err(IpcError::Interrupted);
                }
            }
            if start.elapsed() > self.timeout {
                return Err(IpcError::Timeout {
                    what: "a batch".into(),
                    waited_ms: start.elapsed().as_millis() as u64,
                });
            }
            if matches!(*self.ports, StreamPorts::Local { .. }) {
                std::thread::sleep(Duration::from_micros(20));
            }
        };
        self.pending.pop_front();
        while self.pending.len() < self.prefetch && self.closed.is_none() {
            self.request()?;
        }
        let p: &[u8] = match &held {
            Held::Local(r) => r.payload(),
            Held::Remote(z) => z.slices().next().unwrap_or(&[]),
            Held::Copied(b) => b.buf.as_bytes(),
        };
        let h = ResponseHeader::decode(p).map_err(|e| IpcError::Protocol(e.to_string()))?;
        match h.status {
            BatchStatus::Ok => {}
            BatchStatus::Closed => {
                let why = h.reason(p);
                self.closed = Some(why.clone());
                self.pending.clear();
                return Err(IpcError::StreamClosed(why));
            }
            status => return Err(IpcError::NoBatch { status, reason: h.reason(p) }),
        }
        let offset = match held {
            Held::Copied(_) => RESPONSE_HEADER_LEN,
            _ => RESPONSE_HEADER_LEN + h.pad as usize,
        };
        Ok(ReceivedBatch {
            held: super::Owned::new(held),

            layout: self.layout.clone(),
            index: h.index,
            offline: h.offline,
            online: h.online,
            env_steps: h.env_steps,
            offset,
        })
    }

    /// Holds a remote response: in place when it is one buffer with its
    /// batch on a 64-byte boundary, else copied to one (the batch alone,
    /// right after the header, which it keeps for `next_here`).
    fn hold_remote(&mut self, z: ZBytes) -> Result<Held, IpcError> {
        let mut slices = z.slices();
        let first = slices.next().unwrap_or(&[]);
        let whole = slices.next().is_none();
        if whole {
            self.residue = first.as_ptr() as usize % BATCH_ALIGN;
        }
        let short = |what: &str| IpcError::Protocol(format!("response shorter than its {what}"));
        let mut head = [0u8; RESPONSE_HEADER_LEN];
        if !copy_range(z.slices(), 0, &mut head) {
            return Err(short("header"));
        }
        let h = ResponseHeader::decode(&head).map_err(|e| IpcError::Protocol(e.to_string()))?;
        let at = RESPONSE_HEADER_LEN + h.pad as usize;
        if h.status != BatchStatus::Ok
            || (whole && (first.as_ptr() as usize + at) % BATCH_ALIGN == 0)
        {
            return Ok(Held::Remote(z));
        }
        // The header goes first (read by `next_here`), the batch at the
        // next 64-byte line, which the header (64 bytes) ends on: one copy
        // from the pieces Zenoh received (a multi-MB batch arrives as its
        // fragments), not joined first.
        let len = RESPONSE_HEADER_LEN + self.layout.total_len;
        // A spare is overwritten whole below (or dropped with the error).
        let spare = self.spare.lock().unwrap_or_else(|p| p.into_inner()).pop();
        let mut buf = match spare {
            Some(b) if b.as_bytes().len() == len => b,
            _ => BatchBuf::new(len),
        };
        let out = buf.as_bytes_mut();
        out[..RESPONSE_HEADER_LEN].copy_from_slice(&head);
        if !copy_range(z.slices(), at, &mut out[RESPONSE_HEADER_LEN..]) {
            return Err(short("batch"));
        }
        self.remote_copies += 1;
        Ok(Held::Copied(Pooled { buf, home: Arc::downgrade(&self.spare) }))
    }
}

/// How long a remote stream whose query ended unanswered watches the
/// daemon's token before it concludes that the gateway closed the stream
/// (rather than that the daemon or the link went).
const SETTLE: Duration = Duration::from_secs(2);

/// Remote queries that end unanswered while the daemon is in sight are
/// sent again this many times in one `next` (after 50, 100, ... ms) before
/// the stream is taken for dropped by the gateway.
const LOST_RETRIES: u32 = 5;

/// The selector parameter of a remote batch request that carries the
/// client's alignment residue.
pub const REMOTE_RESIDUE: &str = "a";

impl BatchStream {
    /// Closes the stream: a local daemon is told, so that its slot (one of
    /// `--max-streams`) is free at once, not after the liveness interval
    /// that finds dead clients (before, 16 learners opening and closing
    /// streams met 30 494 refusals in 60 s). A stream only dropped is
    /// closed by the daemon once it finds the client gone; a remote
    /// stream's token going tells the gateway. Told only to the daemon
    /// that opened it (stream ids are a daemon's own), never from a
    /// forked child (see `Owned`).
    pub fn close(self) -> Result<(), IpcError> {
        self.ports.check("stream")?;
        if self.closed.is_some() || self.watch.check_now().is_err() {
            return Ok(());
        }
        if let (Endpoint::Local(_), StreamPorts::Local { .. }) = (&self.endpoint, &*self.ports) {
            let c = Control::connect_to(&self.endpoint)?;
            match c.call(&ControlRequest::CloseStream { id: self.info.id }) {
                // Closed meanwhile (its experiment, the daemon's sweep).
                Ok(_) | Err(IpcError::Refused(_)) => {}
                Err(e) => return Err(e),
            }
        }
        Ok(())
    }
}
