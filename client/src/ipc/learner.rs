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
use crate::batch::{Batch, BatchLayout};
use iceoryx2::pending_response::PendingResponse;
use iceoryx2::port::client::Client;
use iceoryx2::prelude::*;
use iceoryx2::response::Response;
use std::collections::VecDeque;
use std::time::{Duration, Instant};

use crate::wire::{
    BatchStatus, PriorityUpdates, ResponseHeader, MAX_REQUEST_UPDATES, RESPONSE_HEADER_LEN,
};

type Pending = PendingResponse<Svc, [u8], (), [u8], ()>;
type StreamClient = Client<Svc, [u8], (), [u8], ()>;

/// One received batch, held in shared memory until dropped.
pub struct ReceivedBatch {
    response: Response<Svc, [u8], ()>,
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
    /// The batch, read in place.
    pub fn batch(&self) -> Result<Batch<'_>, IpcError> {
        let p = self.response.payload();
        let bytes = p
            .get(self.offset..self.offset + self.layout.total_len)
            .ok_or_else(|| IpcError::Protocol("response shorter than its batch".into()))?;
        Ok(Batch::new(&self.layout, bytes)?)
    }
}

/// A stream of batches from the daemon.
pub struct BatchStream {
    // Dropped before the node (fields drop in order).
    client: StreamClient,
    _node: Node<Svc>,
    root: std::path::PathBuf,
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
    pending: VecDeque<Pending>,
    prefetch: usize,
    timeout: Duration,
    watch: super::DaemonWatch,
    /// Priority updates not sent yet: they go with the next request.
    updates: PriorityUpdates,
    request_buf: Vec<u8>,
}

impl BatchStream {
    /// Opens a stream; `timeout` bounds every wait for a batch.
    pub fn open(
        control: &Control,
        spec: StreamSpec,
        timeout: Duration,
    ) -> Result<BatchStream, IpcError> {
        let prefetch = spec.prefetch.clamp(1, 16) as usize;
        let info: StreamInfo = control.call_as(&ControlRequest::OpenStream(spec.clone()))?;
        let (node, client) = Self::client(control.root(), &info)?;
        let layout = std::sync::Arc::new(info.layout.clone());
        let mut s = BatchStream {
            _node: node,
            client,
            root: control.root().to_path_buf(),
            spec,
            reconnect_wait: super::reconnect_wait(),
            reconnects: 0,
            closed: None,
            served: false,
            info,
            layout,
            pending: VecDeque::new(),
            prefetch,
            timeout,
            watch: control.watch(),
            updates: PriorityUpdates::default(),
            request_buf: Vec::new(),
        };
        while s.pending.len() < s.prefetch && s.closed.is_none() {
            s.request()?;
        }
        Ok(s)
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
            let control = super::wait_for_daemon(&self.root, gone, deadline, self.reconnect_wait)?;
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
                        self.root.display()
                    )));
                }
                Err(_) if Instant::now() < deadline => {
                    std::thread::sleep(Duration::from_millis(100));
                    continue;
                }
                Err(e) => return Err(e),
            };
            if info.layout != *self.layout {
                return Err(IpcError::Protocol(format!(
                    "the stream of `{}` came back with another batch layout",
                    self.spec.experiment
                )));
            }
            let (node, client) = Self::client(&self.root, &info)?;
            (self.client, self._node) = (client, node);
            self.info = info;
            self.watch = control.watch();
            self.served = false;
            self.closed = None;
            self.updates.clear();
            self.reconnects += 1;
            return Ok(());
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
        let p = self
            .client
            .loan_slice_uninit(self.request_buf.len())
            .map_err(ipc_err("loan a request"))?
            .write_from_slice(&self.request_buf)
            .send()
            .map_err(ipc_err("request a batch"))?;
        self.updates.clear();
        // A request sent once the daemon has dropped the stream's server
        // reaches nobody and would never be answered (nor look
        // disconnected): the stream is closed, and the next call says so.
        if p.number_of_server_connections() > 0 {
            self.served = true;
        } else if self.served {
            // Not when the daemon is gone: then the stream is opened again.
            self.watch.check_now()?;
            self.closed.get_or_insert_with(|| "the daemon closed the stream".into());
            return Ok(());
        }
        self.pending.push_back(p);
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
        let resp = loop {
            let front = self.pending.front().expect("a request is pending");
            if let Some(r) = front.receive().map_err(ipc_err("receive a batch"))? {
                break r;
            }
            if !front.is_connected() && !front.has_response() {
                // Closed by the daemon, or the daemon is gone.
                self.watch.check_now()?;
                let why = "the daemon closed the stream".to_string();
                self.closed = Some(why.clone());
                return Err(IpcError::StreamClosed(why));
            }
            self.watch.check()?;
            if start.elapsed() > self.timeout {
                return Err(IpcError::Timeout {
                    what: "a batch".into(),
                    waited_ms: start.elapsed().as_millis() as u64,
                });
            }
            std::thread::sleep(Duration::from_micros(20));
        };
        self.pending.pop_front();
        while self.pending.len() < self.prefetch && self.closed.is_none() {
            self.request()?;
        }
        let p = resp.payload();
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
        Ok(ReceivedBatch {
            response: resp,
            layout: self.layout.clone(),
            index: h.index,
            offline: h.offline,
            online: h.online,
            env_steps: h.env_steps,
            offset: RESPONSE_HEADER_LEN + h.pad as usize,
        })
    }
}
