//! The learners' face: a [`BatchStream`] receives mixed batches of one
//! experiment. Each batch is a request answered by the daemon with a
//! shared-memory response holding the struct-of-arrays batch; the learner
//! reads its arrays in place ([`ReceivedBatch::batch`]), with no copy and no
//! deserialisation. `prefetch` requests stay in flight, so the daemon
//! samples ahead while the learner trains.

use super::control::{Control, ControlRequest, StreamInfo, StreamSpec};
use super::{ipc_err, service_name, IpcError, Svc};
use crate::batch::{Batch, BatchLayout};
use crate::le::{u32_at, u64_at};
use iceoryx2::pending_response::PendingResponse;
use iceoryx2::port::client::Client;
use iceoryx2::prelude::*;
use iceoryx2::response::Response;
use std::collections::VecDeque;
use std::time::{Duration, Instant};

/// The response header in front of every batch (then padding to a 64-byte
/// boundary, then the batch).
pub const RESPONSE_HEADER_LEN: usize = 64;
pub const RESPONSE_MAGIC: u32 = u32::from_le_bytes(*b"RBAT");
/// Status codes of a response.
pub const STATUS_OK: u32 = 0;
pub const STATUS_ERROR: u32 = 1;

/// Encodes a response header: magic, status, batch index, offline and
/// online item counts, padding before the batch, batch length, message
/// length (an error message follows the header when status != 0), and the
/// experiment's environment steps when the batch was sampled.
#[allow(clippy::too_many_arguments)]
pub fn encode_response_header(b: &mut [u8], status: u32, index: u64, offline: u32, online: u32, pad: u32, len: u64, msg_len: u32, env_steps: u64) {
    b[0..4].copy_from_slice(&RESPONSE_MAGIC.to_le_bytes());
    b[4..8].copy_from_slice(&status.to_le_bytes());
    b[8..16].copy_from_slice(&index.to_le_bytes());
    b[16..20].copy_from_slice(&offline.to_le_bytes());
    b[20..24].copy_from_slice(&online.to_le_bytes());
    b[24..28].copy_from_slice(&pad.to_le_bytes());
    b[28..36].copy_from_slice(&len.to_le_bytes());
    b[36..40].copy_from_slice(&msg_len.to_le_bytes());
    b[40..48].copy_from_slice(&env_steps.to_le_bytes());
}


type Pending = PendingResponse<Svc, [u8], (), [u8], ()>;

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
    _node: Node<Svc>,
    client: Client<Svc, [u8], (), [u8], ()>,
    info: StreamInfo,
    layout: std::sync::Arc<BatchLayout>,
    pending: VecDeque<Pending>,
    prefetch: usize,
    timeout: Duration,
}

impl BatchStream {
    /// Opens a stream; `timeout` bounds every wait for a batch.
    pub fn open(control: &Control, spec: StreamSpec, timeout: Duration) -> Result<BatchStream, IpcError> {
        let prefetch = spec.prefetch.clamp(1, 16) as usize;
        let info: StreamInfo = control.call_as(&ControlRequest::OpenStream(spec))?;
        let node = super::node(control.root(), "raed-learner")?;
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
        let layout = std::sync::Arc::new(info.layout.clone());
        let mut s = BatchStream { _node: node, client, info, layout, pending: VecDeque::new(), prefetch, timeout };
        while s.pending.len() < s.prefetch {
            s.request()?;
        }
        Ok(s)
    }

    pub fn info(&self) -> &StreamInfo {
        &self.info
    }
    pub fn layout(&self) -> &BatchLayout {
        &self.layout
    }

    fn request(&mut self) -> Result<(), IpcError> {
        let p = self
            .client
            .loan_slice_uninit(8)
            .map_err(ipc_err("loan a request"))?
            .write_from_slice(&0u64.to_le_bytes())
            .send()
            .map_err(ipc_err("request a batch"))?;
        self.pending.push_back(p);
        Ok(())
    }

    /// The next batch. Waits at most the stream's timeout; a batch the
    /// daemon could not serve (rate limiter, no data) is an error with its
    /// reason, and the stream stays usable.
    pub fn next(&mut self) -> Result<ReceivedBatch, IpcError> {
        if self.pending.is_empty() {
            self.request()?;
        }
        let start = Instant::now();
        let resp = loop {
            let front = self.pending.front().expect("a request is pending");
            if let Some(r) = front.receive().map_err(ipc_err("receive a batch"))? {
                break r;
            }
            if !front.is_connected() && !front.has_response() {
                return Err(IpcError::Refused("the daemon closed the stream".into()));
            }
            if start.elapsed() > self.timeout {
                return Err(IpcError::Timeout { what: "a batch".into(), waited_ms: start.elapsed().as_millis() as u64 });
            }
            std::thread::sleep(Duration::from_micros(20));
        };
        self.pending.pop_front();
        while self.pending.len() < self.prefetch {
            self.request()?;
        }
        let p = resp.payload();
        if p.len() < RESPONSE_HEADER_LEN || u32_at(p, 0) != RESPONSE_MAGIC {
            return Err(IpcError::Protocol("bad batch response".into()));
        }
        let status = u32_at(p, 4);
        if status != STATUS_OK {
            let n = u32_at(p, 36) as usize;
            let msg = p.get(RESPONSE_HEADER_LEN..RESPONSE_HEADER_LEN + n).map(|m| String::from_utf8_lossy(m).into_owned()).unwrap_or_default();
            return Err(IpcError::Refused(msg));
        }
        let (index, offline, online, pad) = (u64_at(p, 8), u32_at(p, 16), u32_at(p, 20), u32_at(p, 24) as usize);
        let env_steps = u64_at(p, 40);
        Ok(ReceivedBatch { response: resp, layout: self.layout.clone(), index, offline, online, env_steps, offset: RESPONSE_HEADER_LEN + pad })
    }
}
