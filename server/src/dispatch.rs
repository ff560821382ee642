//! Streams: one thread serves every learner's batch requests. Per stream,
//! requests are taken in order; for the oldest, the rate limiter is asked,
//! the batch planned (its draw decisions, `Sampler::plan`, made here in a
//! deterministic order), its response loaned, and its gathering handed to
//! the sampler workers (`workers.rs`). When the workers are done the batch
//! is sent. A request the limiter or the data holds back waits, and is
//! answered with a status code and the reason after `max_wait_ms`. Nothing
//! here waits on a learner: a slow or stopped one only leaves its own
//! requests unanswered.

use crate::experiment::{lock, ExpShared};
use crate::root::create_cleaning_stale;
use crate::settings::Settings;
use crate::workers::{Done, Workers};
use crossbeam_channel::{Receiver, RecvTimeoutError, Sender};
use iceoryx2::active_request::ActiveRequest;
use iceoryx2::port::server::Server;
use iceoryx2::prelude::*;
use iceoryx2::response_mut_uninit::ResponseMutUninit;
use iceoryx2::service::port_factory::request_response::PortFactory;
use iceoryx2::service::port_factory::PortFactory as _;
use raed_client::ipc::{names, Svc};
use raed_client::priority::{PriorityStats, Selectors};
use raed_client::sampler::{SampleError, Sampler, SamplerCore, SamplerStats, Ticket};
use raed_client::status::Log2Histogram;
use raed_client::wire::{BatchStatus, PriorityUpdates, ResponseHeader, RESPONSE_HEADER_LEN};
use std::collections::{BTreeMap, HashMap, VecDeque};
use std::mem::MaybeUninit;
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

type Request = ActiveRequest<Svc, [u8], (), [u8], ()>;
type Response = ResponseMutUninit<Svc, [MaybeUninit<u8>], ()>;

/// A stream as the control thread sees it (status).
pub struct StreamShared {
    pub id: u64,
    pub experiment: String,
    core: Arc<SamplerCore>,
    /// Batches and items planned.
    planned: [AtomicU64; 3],
    pub served: AtomicU64,
    pub errors: AtomicU64,
    pub clients: AtomicUsize,
    /// Set once the stream is closing (by a request, its experiment's end,
    /// or its learner's death).
    pub closed: AtomicBool,
    waiting: Mutex<Option<String>>,
    pub selectors: Selectors,
    priorities: Mutex<PriorityStats>,
    /// The priorities set and the IS weights planned (the status's
    /// `priorities_set` and `is_weights`); written by this thread only.
    hists: Mutex<(Log2Histogram, Log2Histogram)>,
}

impl StreamShared {
    /// Why the oldest request waits, if it does.
    pub fn waiting(&self) -> Option<String> {
        lock(&self.waiting).clone()
    }
    pub fn stats(&self) -> SamplerStats {
        SamplerStats {
            batches: self.planned[0].load(Ordering::Relaxed),
            offline_items: self.planned[1].load(Ordering::Relaxed),
            online_items: self.planned[2].load(Ordering::Relaxed),
            per_archive: self.core.per_archive(),
            online_redraws: self.core.online_redraws(),
            online_age: self.core.ages().0,
            offline_age: self.core.ages().1,
        }
    }
    /// What the stream's selectors hold and what its priority updates did.
    pub fn priorities(&self) -> PriorityStats {
        lock(&self.priorities).clone()
    }
    /// The priorities set and the IS weights planned so far.
    pub fn histograms(&self) -> (Log2Histogram, Log2Histogram) {
        lock(&self.hists).clone()
    }
    pub fn archives(&self) -> Vec<String> {
        self.core
            .offline()
            .map(|o| o.archives.iter().map(|a| a.id().to_string()).collect())
            .unwrap_or_default()
    }
    fn set_waiting(&self, why: Option<String>) {
        let mut w = lock(&self.waiting);
        if *w != why {
            *w = why;
        }
    }
}

/// What the streams thread is asked to do.
pub enum DispatchCmd {
    /// Serve a new stream; the answer is its shared state (or why not).
    Open {
        id: u64,
        exp: Arc<ExpShared>,
        sampler: Box<Sampler>,
        prefetch: u32,
        /// Batches each request slot lends at once (`StreamSpec::held`).
        held: u32,
        reply: Sender<Result<Arc<StreamShared>, String>>,
    },
    /// Close a stream (the answer: whether it existed).
    Close { id: u64, reply: Sender<bool> },
    /// Close every stream of an experiment.
    CloseOf { experiment: String },
    /// Write a stream's priority state to a file (the answer: its bytes).
    SavePriorities { id: u64, path: std::path::PathBuf, reply: Sender<Result<u64, String>> },
}

/// A batch being gathered: the request it answers and its loaned response.
struct InFlight {
    req: Request,
    resp: Response,
    ticket: Ticket,
    offline_only: bool,
    pad: usize,
    env_steps: u64,
}

struct Stream {
    shared: Arc<StreamShared>,
    exp: Arc<ExpShared>,
    svc: PortFactory<Svc, [u8], (), [u8], ()>,
    server: Server<Svc, [u8], (), [u8], ()>,
    sampler: Box<Sampler>,
    /// Requests in order: when each came, and whether the priority updates
    /// it carries were applied (once, right before its batch is planned).
    queue: VecDeque<(Request, Instant, bool)>,
    in_flight: HashMap<u64, InFlight>,
    next_job: u64,
    /// When the stream last had a client (to close abandoned streams).
    last_client: Instant,
    /// Closing: answers what comes with `Closed`, goes once nothing is in
    /// flight.
    closing: bool,
    /// The archive fault epoch last looked at (`archive::guard`), and why
    /// the stream serves no batch since (an archive it selects was found
    /// damaged under it).
    faults_seen: u64,
    damaged: Option<String>,
}

/// Draws the readiness probe of a stream makes before planning a batch
/// with online items.
const READY_TRIES: u32 = 256;

impl Stream {
    fn create(
        node: &Node<Svc>,
        id: u64,
        exp: Arc<ExpShared>,
        sampler: Box<Sampler>,
        prefetch: u32,
        held: u32,
    ) -> Result<Stream, String> {
        let name = names::stream(id);
        let sn = ServiceName::new(&name).map_err(|e| format!("{e:?}"))?;
        let svc = create_cleaning_stale(node, || {
            node.service_builder(&sn)
                .request_response::<[u8], [u8]>()
                .max_servers(1)
                .max_clients(2)
                .max_active_requests_per_client(prefetch.clamp(1, 16) as usize)
                .max_response_buffer_size(2)
                .max_borrowed_responses_per_pending_response(held as usize)
                .create()
        })
        .map_err(|e| format!("stream service: {e:?}"))?;
        let server = svc
            .server_builder()
            .initial_max_slice_len(sampler.layout().total_len + RESPONSE_HEADER_LEN + 64)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(|e| format!("stream server: {e:?}"))?;
        {
            let mut l = lock(&exp.limiter);
            if l.batch == 0 {
                l.batch = sampler.config().batch_size as u64;
            }
        }
        let shared = Arc::new(StreamShared {
            id,
            experiment: exp.name().to_string(),
            core: sampler.core().clone(),
            planned: Default::default(),
            served: AtomicU64::new(0),
            errors: AtomicU64::new(0),
            clients: AtomicUsize::new(0),
            closed: AtomicBool::new(false),
            waiting: Mutex::new(None),
            selectors: sampler.config().selectors,
            priorities: Mutex::new(sampler.priority_stats()),
            hists: Mutex::default(),
        });
        Ok(Stream {
            shared,
            exp,
            svc,
            server,
            sampler,
            queue: VecDeque::new(),
            in_flight: HashMap::new(),
            next_job: 0,
            last_client: Instant::now(),
            closing: false,
            faults_seen: u64::MAX,
            damaged: None,
        })
    }

    fn clients(&self) -> usize {
        self.svc.dynamic_config().number_of_clients()
    }

    /// Starts closing; false if it already was.
    fn close(&mut self) -> bool {
        self.shared.closed.store(true, Ordering::Release);
        !std::mem::replace(&mut self.closing, true)
    }

    /// Takes new requests and plans and hands out what it can; returns the
    /// batches handed to the workers.
    /// Why this stream may serve no batch: an archive it selects faulted
    /// (its file was cut short while mapped; the reads there gave zeros).
    /// Looked for only when the process's fault epoch moved.
    fn damage(&mut self) -> Option<String> {
        let now = raed_client::archive::guard::epoch();
        if now != self.faults_seen && self.damaged.is_none() {
            self.faults_seen = now;
            let hit = self.sampler.offline().and_then(|o| o.archives.iter().find(|a| a.faulted()));
            self.damaged = hit.map(|a| {
                format!(
                    "archive {} is damaged: one of its files was cut short while mapped, so this \
                        stream, which selects it, serves no more batches (an experiment without it \
                        can)",
                    a.id()
                )
            });
            if let Some(why) = &self.damaged {
                eprintln!("raed: stream {}: {why}", self.shared.id);
            }
        }
        self.damaged.clone()
    }

    fn serve(&mut self, workers: &Workers, done: &Sender<Done>) -> usize {
        while let Ok(Some(r)) = self.server.receive() {
            self.queue.push_back((r, Instant::now(), false));
        }
        if let Some(why) = self.damage() {
            while let Some((req, _, _)) = self.queue.pop_front() {
                self.fail(req, BatchStatus::Error, &why);
            }
            return 0;
        }
        if self.closing {
            while let Some((req, _, _)) = self.queue.pop_front() {
                self.fail(req, BatchStatus::Closed, "the stream is closed");
            }
            return 0;
        }
        let max_wait = Duration::from_millis(self.exp.spec.rate.max_wait_ms);
        let b = self.sampler.config().batch_size as u64;
        let mut n = 0;
        while let Some((req, since, applied)) = self.queue.front_mut() {
            let since = *since;
            if !req.is_connected() {
                self.queue.pop_front();
                continue;
            }
            if !*applied {
                *applied = true;
                match PriorityUpdates::decode_request(req.payload()) {
                    Ok(u) if u.is_empty() => {}
                    Ok(u) => {
                        self.sampler.update_priorities(&u.sources, &u.keys, &u.priorities);
                        *lock(&self.shared.priorities) = self.sampler.priority_stats();
                        let mut h = lock(&self.shared.hists);
                        u.priorities.iter().for_each(|&p| h.0.add(p));
                    }
                    Err(e) => {
                        let (req, _, _) = self.queue.pop_front().expect("front exists");
                        self.fail(req, BatchStatus::Error, &e.to_string());
                        continue;
                    }
                }
            }
            let offline_only = self.sampler.next_is_offline_only();
            let limited = lock(&self.exp.limiter).may_sample(b, offline_only).err();
            if let Some(why) = limited {
                if self.hold(
                    since,
                    max_wait,
                    BatchStatus::RateLimited,
                    format!("rate limiter: waited {} ms: {why}", max_wait.as_millis()),
                    why,
                ) {
                    break;
                }
                continue;
            }
            let (mixer, rng) = self.sampler.mix_state();
            let t = match self.sampler.plan() {
                Ok(t) => t,
                Err(SampleError::Waiting(why)) => {
                    if self.hold(since, max_wait, BatchStatus::NoData, why.clone(), why) {
                        break;
                    }
                    continue;
                }
                Err(e) => {
                    let (req, _, _) = self.queue.pop_front().expect("front exists");
                    self.fail(req, BatchStatus::Error, &e.to_string());
                    continue;
                }
            };
            if t.online > 0
                && !self.sampler.picks_online()
                && !self.sampler.core().online_ready(READY_TRIES)
            {
                self.sampler.unplan(&t, mixer, rng);
                let committed = self.sampler.online().map_or(0, |r| r.committed());
                let why = format!("no complete online item yet ({committed} steps in the ring)");
                if self.hold(since, max_wait, BatchStatus::NoData, why.clone(), why) {
                    break;
                }
                continue;
            }
            let total = self.sampler.layout().total_len;
            let (req, _, _) = self.queue.front().expect("front exists");
            let mut resp = match req.loan_slice_uninit(RESPONSE_HEADER_LEN + 64 + total) {
                Ok(r) => r,
                Err(e) => {
                    self.sampler.unplan(&t, mixer, rng);
                    let (req, _, _) = self.queue.pop_front().expect("front exists");
                    self.fail(req, BatchStatus::Busy, &format!("cannot loan a response: {e:?}"));
                    continue;
                }
            };
            let base = resp.payload_mut().as_mut_ptr() as *mut u8;
            // Page-aligned mappings keep this offset's alignment in the learner.
            let pad = (64 - (base as usize + RESPONSE_HEADER_LEN) % 64) % 64;
            lock(&self.exp.limiter).sampled(b, t.offline as u64, t.online as u64, offline_only);
            for (c, v) in self.shared.planned.iter().zip([1, t.offline as u64, t.online as u64]) {
                c.fetch_add(v, Ordering::Relaxed);
            }
            let job = self.next_job;
            self.next_job += 1;
            // SAFETY: the response stays loaned (held in `in_flight`, its
            // segment mapped by this stream's server) until the workers
            // report this job done; nothing else writes its batch bytes.
            unsafe {
                workers.submit(
                    self.shared.id,
                    job,
                    self.sampler.core().clone(),
                    t.clone(),
                    base.add(RESPONSE_HEADER_LEN + pad),
                    total,
                    done.clone(),
                )
            };
            if let Some(p) = &t.picks {
                *lock(&self.shared.priorities) = self.sampler.priority_stats();
                // The weights as the gatherers write them: an item of a
                // side that is not prioritized has the uniform weight.
                let mut h = lock(&self.shared.hists);
                p.weight
                    .iter()
                    .for_each(|&w| h.1.add(if w.is_nan() { p.uniform_weight } else { w }));
            }
            let (req, _, _) = self.queue.pop_front().expect("front exists");
            self.in_flight.insert(
                job,
                InFlight {
                    req,
                    resp,
                    ticket: t,
                    offline_only,
                    pad,
                    env_steps: self.exp.env_steps(),
                },
            );
            self.shared.set_waiting(None);
            n += 1;
        }
        n
    }

    /// The front request cannot be served yet: true to keep it waiting
    /// (`why`), false when it has waited `max_wait` and was failed.
    fn hold(
        &mut self,
        since: Instant,
        max_wait: Duration,
        status: BatchStatus,
        failure: String,
        why: String,
    ) -> bool {
        if since.elapsed() > max_wait {
            let (req, _, _) = self.queue.pop_front().expect("front exists");
            self.fail(req, status, &failure);
            return false;
        }
        self.shared.set_waiting(Some(why));
        true
    }

    /// A batch the workers finished: sent, or its failure answered.
    fn complete(&mut self, d: Done) {
        let Some(mut f) = self.in_flight.remove(&d.job) else { return };
        lock(&self.exp.limiter).gathered(f.offline_only);
        // A fault during the gather (the workers' handler ran before they
        // reported) shows in the epoch now: zeros are not sent as data.
        if let Some(why) = self.damage() {
            drop(f.resp);
            self.fail(f.req, BatchStatus::Error, &why);
            return;
        }
        if let Err(e) = d.result {
            let status = if matches!(e, SampleError::OnlineStarved { .. }) {
                BatchStatus::NoData
            } else {
                BatchStatus::Error
            };
            drop(f.resp);
            self.fail(f.req, status, &e.to_string());
            return;
        }
        let t = &f.ticket;
        let h = ResponseHeader {
            status: BatchStatus::Ok,
            index: t.index,
            offline: t.offline as u32,
            online: t.online as u32,
            pad: f.pad as u32,
            len: self.sampler.layout().total_len as u64,
            msg_len: 0,
            env_steps: f.env_steps,
        };
        let mut head = [0u8; RESPONSE_HEADER_LEN + 64];
        h.encode(&mut head);
        for (d, s) in f.resp.payload_mut().iter_mut().zip(&head[..RESPONSE_HEADER_LEN + f.pad]) {
            d.write(*s);
        }
        // SAFETY: the header and padding were written just above and the
        // workers wrote the batch; the rest (alignment gaps between
        // arrays) is iceoryx2's shared memory, zero-filled by the kernel
        // and only ever holding bytes raed wrote: initialised memory.
        // MaybeUninit<u8> has u8's layout.
        let resp = unsafe { f.resp.assume_init() };
        let _ = resp.send();
        self.shared.served.fetch_add(1, Ordering::Relaxed);
        drop(f.req);
    }

    fn fail(&mut self, req: Request, status: BatchStatus, why: &str) {
        self.shared.errors.fetch_add(1, Ordering::Relaxed);
        let msg = why.as_bytes();
        if let Ok(mut r) = req.loan_slice_uninit(RESPONSE_HEADER_LEN + msg.len()) {
            let mut head = [0u8; RESPONSE_HEADER_LEN];
            ResponseHeader::refusal(status, why).encode(&mut head);
            for (d, s) in r.payload_mut().iter_mut().zip(head.iter().chain(msg)) {
                d.write(*s);
            }
            // SAFETY: every byte was written just above.
            let _ = unsafe { r.assume_init() }.send();
        }
    }
}

/// Starts the streams thread and its sampler workers.
pub fn spawn(
    root: &Path,
    settings: Settings,
    stop: Arc<AtomicBool>,
) -> std::io::Result<(Sender<DispatchCmd>, JoinHandle<()>)> {
    let (tx, rx) = crossbeam_channel::unbounded();
    let root = root.to_path_buf();
    let workers = Workers::spawn(settings.workers)?;
    let h = std::thread::Builder::new()
        .name("raed-streams".into())
        .spawn(move || run(&root, settings, workers, stop, rx))?;
    Ok((tx, h))
}

fn run(
    root: &Path,
    settings: Settings,
    workers: Workers,
    stop: Arc<AtomicBool>,
    rx: Receiver<DispatchCmd>,
) {
    let node = match raed_client::ipc::node(root, "raed-streams") {
        Ok(n) => Some(n),
        Err(e) => {
            eprintln!("raed: the streams thread has no iceoryx2 node: {e}");
            None
        }
    };
    let (done_tx, done_rx) = crossbeam_channel::unbounded::<Done>();
    let mut streams: BTreeMap<u64, Stream> = BTreeMap::new();
    let mut idle = crate::settings::Idle::new(settings.poll);
    let mut last_tick = Instant::now();
    loop {
        let stopping = stop.load(Ordering::Acquire);
        let mut work = 0;
        while let Ok(cmd) = rx.try_recv() {
            work += 1;
            match cmd {
                DispatchCmd::Open { id, exp, sampler, prefetch, held, reply } => {
                    let r = match &node {
                        Some(n) => Stream::create(n, id, exp, sampler, prefetch, held).map(|s| {
                            let shared = s.shared.clone();
                            streams.insert(id, s);
                            shared
                        }),
                        None => Err("the streams thread has no iceoryx2 node".into()),
                    };
                    let _ = reply.send(r);
                }
                DispatchCmd::Close { id, reply } => {
                    let found = streams.get_mut(&id).is_some_and(Stream::close);
                    let _ = reply.send(found);
                }
                DispatchCmd::CloseOf { experiment } => {
                    streams.values_mut().filter(|s| s.exp.name() == experiment).for_each(|s| {
                        s.close();
                    })
                }
                DispatchCmd::SavePriorities { id, path, reply } => {
                    let r = match streams.get(&id) {
                        Some(s) => s.sampler.save_priorities(&path).map_err(|e| e.to_string()),
                        None => Err(format!("no stream {id}")),
                    };
                    let _ = reply.send(r);
                }
            }
        }
        for s in streams.values_mut() {
            if stopping {
                s.close();
            }
            work += s.serve(&workers, &done_tx);
        }
        while let Ok(d) = done_rx.try_recv() {
            work += 1;
            if let Some(s) = streams.get_mut(&d.stream) {
                s.complete(d);
            }
        }
        if last_tick.elapsed() >= settings.liveness {
            last_tick = Instant::now();
            let _ = node.as_ref().map(|n| n.try_cleanup_dead_nodes());
            for s in streams.values_mut() {
                let c = s.clients();
                s.shared.clients.store(c, Ordering::Relaxed);
                if c > 0 {
                    s.last_client = Instant::now();
                } else if !s.closing && s.last_client.elapsed() > Duration::from_secs(5) {
                    // Its learner is gone (no client for 5 s).
                    eprintln!("raed: stream {}: its learner is gone; closed", s.shared.id);
                    s.close();
                }
            }
        }
        // A closing stream goes once its batches in flight are done (the
        // workers write into its loaned responses until then).
        streams.retain(|_, s| !(s.closing && s.in_flight.is_empty()));
        if stopping && streams.is_empty() {
            return;
        }
        let pause = idle.pause(work);
        if !pause.is_zero() {
            // A finished batch ends the pause at once.
            match done_rx.recv_timeout(pause) {
                Ok(d) => {
                    if let Some(s) = streams.get_mut(&d.stream) {
                        s.complete(d);
                    }
                }
                Err(RecvTimeoutError::Timeout) | Err(RecvTimeoutError::Disconnected) => {}
            }
        }
    }
}
