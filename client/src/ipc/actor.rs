//! The actors' face: an [`ActorWriter`] publishes steps of one experiment.
//! Each step's fields are written straight into a loaned shared-memory
//! chunk (columnar, see [`crate::wire`]); a full chunk, an episode end or a
//! flush sends it. Nothing is serialised.

use super::control::{Control, ControlRequest, WriterInfo};
use super::{ipc_err, service_name, IpcError, Svc};
use crate::schema::{Schema, FLAG_FIRST, FLAG_LAST, FLAG_TERMINAL};
use crate::wire::{schema_hash, ChunkEnd, ChunkHeader, ChunkKind, ChunkLayout, CHUNK_HEADER_LEN};
use crate::EpisodeEnd;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::{BackpressureAction, BackpressureInfo};
use iceoryx2::prelude::*;
use iceoryx2::sample_mut_uninit::SampleMutUninit;
use std::mem::MaybeUninit;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// How long a flush barrier waits without the daemon taking any of the
/// writer's chunks before it fails.
const BARRIER_STALL: Duration = Duration::from_secs(60);

/// Chunks a writer keeps in flight before it waits for the daemon's
/// acknowledgement (below the daemon's queue of 64).
pub const WINDOW: u64 = 32;

/// How long a send waits for the daemon to take a chunk before failing.
pub const DEFAULT_SEND_TIMEOUT: Duration = Duration::from_secs(30);

type Chunk = SampleMutUninit<Svc, [MaybeUninit<u8>], ()>;

/// Publishes steps of one experiment.
pub struct ActorWriter {
    /// A control connection, opened only when needed (flush barriers), so
    /// that idle writers hold none of the daemon's control slots.
    control: Option<Control>,
    root: std::path::PathBuf,
    experiment: String,
    closed: bool,
    _node: Node<Svc>,
    publisher: Publisher<Svc, [u8], ()>,
    rejects: Subscriber<Svc, [u8], ()>,
    schema: Schema,
    layout: ChunkLayout,
    hash: u64,
    actor: u64,
    pid: u32,
    chunk: Option<Chunk>,
    /// Steps in the chunk being filled.
    n: u32,
    episode: u64,
    /// Steps of the current episode so far (0: none begun).
    pos: u32,
    seq: u64,
    rejected: Vec<String>,
    /// The daemon's last acknowledged chunk of this writer.
    acked: Option<u64>,
    send_timeout: Duration,
    watch: super::DaemonWatch,
    /// Chunks sent.
    pub chunks_sent: u64,
    /// Steps sent.
    pub steps_sent: u64,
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

    pub fn connect_with(control: &Control, experiment: &str, send_timeout: Duration) -> Result<ActorWriter, IpcError> {
        let info: WriterInfo = control.call_as(&ControlRequest::OpenWriter { experiment: experiment.to_string() })?;
        let node = super::node(control.root(), "raed-actor")?;
        let svc = node
            .service_builder(&service_name(&info.service)?)
            .publish_subscribe::<[u8]>()
            .open()
            .map_err(ipc_err("open the steps service"))?;
        let layout = ChunkLayout::new(&info.schema, info.chunk_steps).ok_or_else(|| IpcError::Protocol("chunk too large".into()))?;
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
        let rejects = rsvc.subscriber_builder().buffer_size(64).create().map_err(ipc_err("feedback subscriber"))?;
        let pid = std::process::id();
        Ok(ActorWriter {
            watch: control.watch(),
            control: None,
            root: control.root().to_path_buf(),
            experiment: experiment.to_string(),
            closed: false,
            _node: node,
            publisher,
            rejects,
            hash: schema_hash(&info.schema),
            schema: info.schema,
            layout,
            actor: (u64::from(pid) << 24) | (NEXT_ACTOR.fetch_add(1, Ordering::Relaxed) & 0xff_ffff),
            pid,
            chunk: None,
            n: 0,
            episode: 0,
            pos: 0,
            seq: 0,
            rejected: Vec::new(),
            acked: None,
            send_timeout,
            chunks_sent: 0,
            steps_sent: 0,
        })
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
        let mut c = self.publisher.loan_slice_uninit(self.layout.total_len).map_err(ipc_err("loan a chunk"))?;
        for b in c.payload_mut().iter_mut() {
            b.write(0);
        }
        self.chunk = Some(c);
        self.n = 0;
        Ok(())
    }

    fn payload(&mut self) -> &mut [u8] {
        let c = self.chunk.as_mut().expect("a chunk is loaned");
        let p = c.payload_mut();
        // SAFETY: every byte was initialised (zeroed) when the chunk was
        // loaned; MaybeUninit<u8> and u8 have the same layout.
        unsafe { std::slice::from_raw_parts_mut(p.as_mut_ptr() as *mut u8, p.len()) }
    }

    /// Begins the next step and hands out its columns to fill in place
    /// (every column but flags; unset bytes are zero). The step belongs to
    /// the current episode (a new one after `end_episode`).
    pub fn next_step(&mut self) -> Result<StepSlot<'_>, IpcError> {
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
            return Err(IpcError::InvalidStep(format!("{} values given, the schema has {ncols} columns besides flags", values.len())));
        }
        for (c, v) in values.iter().enumerate() {
            if v.len() != self.layout.strides[c] {
                return Err(IpcError::InvalidStep(format!("column {c}: {} bytes, expected {}", v.len(), self.layout.strides[c])));
            }
        }
        let mut slot = self.next_step()?;
        for (c, v) in values.iter().enumerate() {
            slot.column(c).copy_from_slice(v);
        }
        Ok(())
    }

    /// Ends the current episode at its last appended step (which holds the
    /// final observation) and sends what is pending.
    pub fn end_episode(&mut self, end: EpisodeEnd) -> Result<(), IpcError> {
        if self.pos == 0 {
            return Err(IpcError::InvalidStep("no episode in progress".into()));
        }
        let code = match end {
            EpisodeEnd::Terminal => ChunkEnd::Terminal,
            EpisodeEnd::Truncated => ChunkEnd::Truncated,
        };
        if self.chunk.is_some() && self.n > 0 {
            let flags_off = self.layout.offsets[self.layout.offsets.len() - 1] + self.n as usize - 1;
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
        self.check_rejected()
    }

    /// Sends the steps gathered so far (the episode stays open).
    pub fn flush(&mut self) -> Result<(), IpcError> {
        if self.chunk.is_some() && self.n > 0 {
            self.send(ChunkEnd::Open)?;
        }
        self.check_rejected()
    }

    fn send(&mut self, end: ChunkEnd) -> Result<(), IpcError> {
        self.send_kind(ChunkKind::Steps, end)
    }

    fn send_kind(&mut self, kind: ChunkKind, end: ChunkEnd) -> Result<(), IpcError> {
        // Flow control: at most WINDOW chunks in flight (sent, not yet
        // acknowledged), fewer than the daemon's queue holds, so a send
        // never meets a full queue.
        let start = Instant::now();
        self.watch.check()?;
        while self.seq >= self.acked.map_or(0, |a| a + 1) + WINDOW {
            self.watch.check()?;
            self.poll_feedback()?;
            if start.elapsed() > self.send_timeout {
                return Err(IpcError::Timeout { what: "the daemon to take chunks (is it running? rate-limited?)".into(), waited_ms: start.elapsed().as_millis() as u64 });
            }
            if start.elapsed() > Duration::from_millis(200) {
                // Acknowledgements travel on a lossy broadcast; after a
                // while ask the daemon directly (a barrier on the chunk
                // this send needs taken).
                let need = self.seq + 1 - WINDOW;
                let taken = self.barrier(need)?;
                self.acked = Some(self.acked.map_or(taken, |a| a.max(taken)));
                break;
            }
            std::thread::sleep(Duration::from_micros(50));
        }
        let n = if kind == ChunkKind::End { 0 } else { self.n };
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
        };
        h.encode(&mut self.payload()[..CHUNK_HEADER_LEN]);
        let c = self.chunk.take().expect("a chunk is loaned");
        // SAFETY: every byte was initialised when the chunk was loaned.
        let c = unsafe { c.assume_init() };
        let delivered = c.send().map_err(|e| match e {
            iceoryx2::port::SendError::UnableToDeliver => IpcError::Timeout { what: "the daemon to take a chunk (is it running? rate-limited?)".into(), waited_ms: 0 },
            e => IpcError::Ipc(format!("send a chunk: {e:?}")),
        })?;
        if delivered == 0 {
            return Err(IpcError::Ipc(format!("chunk {} reached no daemon", self.seq)));
        }
        self.seq += 1;
        self.chunks_sent += 1;
        self.steps_sent += u64::from(n);
        self.n = 0;
        Ok(())
    }

    /// Sends what is pending and waits until the daemon has taken every
    /// chunk this writer sent (iceoryx2 drops the queued samples of a
    /// publisher whose process ends before they are read: an actor must
    /// close before it exits). An open episode stays open.
    pub fn sync(&mut self) -> Result<(), IpcError> {
        if self.chunk.is_some() && self.n > 0 {
            self.send(ChunkEnd::Open)?;
        }
        if self.seq > 0 {
            let taken = self.barrier(self.seq - 1)?;
            self.acked = Some(self.acked.map_or(taken, |a| a.max(taken)));
        }
        self.check_rejected()
    }

    /// Waits until the daemon has taken chunk `seq`; returns the last chunk
    /// it has taken from this writer.
    fn barrier(&mut self, seq: u64) -> Result<u64, IpcError> {
        if self.control.is_none() {
            self.control = Some(Control::connect(&self.root)?);
        }
        let c = self.control.as_ref().expect("just connected");
        // The daemon answers `pending` after a few seconds; ask again while
        // it keeps taking this writer's chunks (a paced experiment takes
        // them as fast as its learners sample), give up once it has taken
        // none for BARRIER_STALL.
        let (start, mut progress, mut last) = (Instant::now(), Instant::now(), None);
        loop {
            let v = c.call(&ControlRequest::Barrier { experiment: self.experiment.clone(), actor: self.actor, seq })?;
            let taken = v.get("taken").and_then(|t| t.as_u64());
            if v.get("pending").and_then(|p| p.as_bool()) != Some(true) {
                return Ok(taken.unwrap_or(seq));
            }
            if taken > last {
                (last, progress) = (taken, Instant::now());
            } else if progress.elapsed() > BARRIER_STALL {
                return Err(IpcError::Timeout {
                    what: format!("the daemon to take chunk {seq}: it took none of this writer's for {} s (last taken: {last:?})", BARRIER_STALL.as_secs()),
                    waited_ms: start.elapsed().as_millis() as u64,
                });
            }
        }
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
        self.closed = true;
        // The barrier always runs, whatever went wrong before it: chunks
        // still queued would be lost when the process exits.
        let ended = if self.pos > 0 { self.end_episode(EpisodeEnd::Truncated) } else { Ok(()) };
        let synced = self.sync();
        ended.and(synced)
    }

    /// Reads the daemon's feedback: acknowledgements and rejections.
    fn poll_feedback(&mut self) -> Result<(), IpcError> {
        while let Some(s) = self.rejects.receive().map_err(ipc_err("feedback"))? {
            let v: serde_json::Value = serde_json::from_slice(s.payload()).unwrap_or_default();
            if v.get("actor").and_then(|a| a.as_u64()) != Some(self.actor) {
                continue;
            }
            if let Some(t) = v.get("taken").and_then(|t| t.as_u64()) {
                self.acked = Some(self.acked.map_or(t, |a| a.max(t)));
            }
            if let Some(r) = v.get("reason").and_then(|r| r.as_str()) {
                self.rejected.push(r.to_string());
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
        let c = self.publisher.loan_slice_uninit(bytes.len()).map_err(ipc_err("loan"))?;
        c.write_from_slice(bytes).send().map_err(ipc_err("send"))?;
        Ok(())
    }

    /// The chunk layout and header this writer would use, for tests.
    #[doc(hidden)]
    pub fn raw_parts(&self) -> (ChunkLayout, u64, u64, u32) {
        (self.layout.clone(), self.hash, self.actor, self.pid)
    }
}

impl Drop for ActorWriter {
    fn drop(&mut self) {
        // As `close`; errors cannot be reported here (call `close` to see them).
        let _ = self.close_inner();
    }
}
