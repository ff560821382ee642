//! One learner's batch stream: requests arrive over iceoryx2
//! request/response; each is answered, when the rate limiter allows, with
//! a batch sampled straight into the loaned response (the one copy on the
//! batch path). Requests the limiter holds back wait in order; one that
//! waits too long is answered with an error saying why.

use crate::limiter::Limiter;
use iceoryx2::active_request::ActiveRequest;
use iceoryx2::port::server::Server;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::request_response::PortFactory;
use iceoryx2::service::port_factory::PortFactory as _;
use raed_client::batch::BatchLayout;
use raed_client::ipc::learner::{encode_response_header, RESPONSE_HEADER_LEN, STATUS_ERROR, STATUS_OK};
use raed_client::ipc::{names, Svc};
use raed_client::sampler::{SampleError, Sampler};
use std::collections::VecDeque;
use std::time::{Duration, Instant};

type Request = ActiveRequest<Svc, [u8], (), [u8], ()>;

pub struct Stream {
    pub id: u64,
    pub experiment: String,
    svc: PortFactory<Svc, [u8], (), [u8], ()>,
    server: Server<Svc, [u8], (), [u8], ()>,
    pub sampler: Sampler,
    queue: VecDeque<(Request, Instant)>,
    pub served: u64,
    pub errors: u64,
    /// When the stream last had a client (to close abandoned streams).
    pub last_client: Instant,
    /// Why the oldest request waits, if it does.
    pub waiting: Option<String>,
}

impl Stream {
    pub fn create(node: &Node<Svc>, id: u64, experiment: &str, sampler: Sampler, prefetch: u32) -> Result<Stream, String> {
        let name = names::stream(id);
        let sn = ServiceName::new(&name).map_err(|e| format!("{e:?}"))?;
        let svc = crate::experiment::create_cleaning_stale(node, || {
            node.service_builder(&sn)
                .request_response::<[u8], [u8]>()
                .max_servers(1)
                .max_clients(2)
                .max_active_requests_per_client(prefetch.clamp(1, 16) as usize)
                .max_response_buffer_size(2)
                .create()
        })
        .map_err(|e| format!("stream service: {e:?}"))?;
        let server = svc
            .server_builder()
            .initial_max_slice_len(sampler.layout().total_len + RESPONSE_HEADER_LEN + 64)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(|e| format!("stream server: {e:?}"))?;
        Ok(Stream {
            id,
            experiment: experiment.to_string(),
            svc,
            server,
            sampler,
            queue: VecDeque::new(),
            served: 0,
            errors: 0,
            last_client: Instant::now(),
            waiting: None,
        })
    }

    pub fn layout(&self) -> &BatchLayout {
        self.sampler.layout()
    }

    pub fn service(&self) -> String {
        names::stream(self.id)
    }

    pub fn clients(&self) -> usize {
        self.svc.dynamic_config().number_of_clients()
    }

    /// Serves what it can; returns the batches served.
    pub fn serve(&mut self, limiter: &mut Limiter, max_wait: Duration, env_steps: u64) -> usize {
        while let Ok(Some(r)) = self.server.receive() {
            self.queue.push_back((r, Instant::now()));
        }
        if self.clients() > 0 {
            self.last_client = Instant::now();
        }
        let mut served = 0;
        while let Some((req, since)) = self.queue.front() {
            let since = *since;
            if !req.is_connected() {
                self.queue.pop_front();
                continue;
            }
            let b = self.sampler.config().batch_size as u64;
            let offline_only = self.sampler.next_is_offline_only();
            if let Err(why) = limiter.may_sample(b, offline_only) {
                if since.elapsed() > max_wait {
                    let (req, _) = self.queue.pop_front().expect("front exists");
                    self.fail(req, &format!("rate limiter: waited {} ms: {why}", max_wait.as_millis()));
                    continue;
                }
                self.waiting = Some(why);
                break;
            }
            match self.respond(env_steps) {
                Ok(Some((off, on))) => {
                    limiter.sampled(b, off, on, offline_only);
                    served += 1;
                    self.waiting = None;
                }
                Ok(None) => {}
                Err(SampleError::OnlineStarved { committed, .. }) => {
                    // No complete online item yet: wait, like the limiter.
                    let why = format!("no complete online item yet ({committed} steps in the ring)");
                    if since.elapsed() > max_wait {
                        let (req, _) = self.queue.pop_front().expect("front exists");
                        self.fail(req, &why);
                        continue;
                    }
                    self.waiting = Some(why);
                    break;
                }
                Err(e) => {
                    let (req, _) = self.queue.pop_front().expect("front exists");
                    self.fail(req, &e.to_string());
                }
            }
        }
        served
    }

    /// Samples into the loaned response of the front request and sends it.
    fn respond(&mut self, env_steps: u64) -> Result<Option<(u64, u64)>, SampleError> {
        let total = self.sampler.layout().total_len;
        let (req, _) = self.queue.front().expect("front exists");
        let mut resp = match req.loan_slice_uninit(RESPONSE_HEADER_LEN + 64 + total) {
            Ok(r) => r,
            Err(e) => {
                let (req, _) = self.queue.pop_front().expect("front exists");
                self.fail(req, &format!("cannot loan a response: {e:?}"));
                return Ok(None);
            }
        };
        let p = resp.payload_mut();
        // SAFETY: iceoryx2's shared memory is zero-filled by the kernel and
        // only ever holds bytes that raed wrote; viewing it as bytes reads
        // initialised memory. MaybeUninit<u8> has u8's layout.
        let bytes = unsafe { std::slice::from_raw_parts_mut(p.as_mut_ptr() as *mut u8, p.len()) };
        let addr = bytes.as_ptr() as usize + RESPONSE_HEADER_LEN;
        // Page-aligned mappings keep this offset's alignment in the learner.
        let pad = (64 - addr % 64) % 64;
        let start = RESPONSE_HEADER_LEN + pad;
        let info = self.sampler.sample_into(&mut bytes[start..start + total])?;
        bytes[..start].fill(0);
        encode_response_header(bytes, STATUS_OK, info.index, info.offline as u32, info.online as u32, pad as u32, total as u64, 0, env_steps);
        // SAFETY: as above: every byte is initialised memory.
        let resp = unsafe { resp.assume_init() };
        let _ = resp.send();
        self.queue.pop_front();
        self.served += 1;
        Ok(Some((info.offline as u64, info.online as u64)))
    }

    fn fail(&mut self, req: Request, why: &str) {
        self.errors += 1;
        let msg = why.as_bytes();
        if let Ok(mut r) = req.loan_slice_uninit(RESPONSE_HEADER_LEN + msg.len()) {
            let p = r.payload_mut();
            let mut head = [0u8; RESPONSE_HEADER_LEN];
            encode_response_header(&mut head, STATUS_ERROR, 0, 0, 0, 0, 0, msg.len() as u32, 0);
            for (d, s) in p.iter_mut().zip(head.iter().chain(msg)) {
                d.write(*s);
            }
            // SAFETY: every byte was written just above.
            let _ = unsafe { r.assume_init() }.send();
        }
    }
}
