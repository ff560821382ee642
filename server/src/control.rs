//! The control service: creating, closing and listing experiments, opening
//! and closing streams, flush barriers, status. It runs on its own thread
//! (the daemon's main thread) and never waits behind a gather or an archive
//! write: experiments' data work is the ingest thread's and the archive
//! writers', batches are the streams thread's and the sampler workers'.
//! Requests that need another thread's work to finish (closing an
//! experiment seals its archive; a barrier waits for an actor's chunks)
//! are answered when it has, while other requests go on being served.

use crate::dispatch::{DispatchCmd, StreamShared};
use crate::experiment::{self, lock, ExpShared};
use crate::ingest::IngestCmd;
use crate::limiter::Limiter;
use crate::root::create_cleaning_stale;
use crate::settings::Settings;
use anyhow::{anyhow, bail, Context, Result};
use crossbeam_channel::{Receiver, Sender, TryRecvError};
use iceoryx2::port::server::Server;
use iceoryx2::prelude::*;
use raed_client::archive::{ArchiveWriter, SealInfo, SourceRef, WriterOptions};
use raed_client::ipc::control::{
    ArchiveList, ArchiveSummary, BarrierPassed, Closed, ControlRequest, Created, Envelope,
    ExperimentSpec, PrioritiesSaved, Stopping, StreamClosed, StreamInfo, StreamSpec, WriterInfo,
};
use raed_client::ipc::{names, valid_experiment_name, Svc};
use raed_client::ring::RingReader;
use raed_client::sampler::{Sampler, SamplerConfig};
use raed_client::select::OfflineSet;
use serde_json::Value;
use std::collections::{BTreeMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

pub type ControlReq = iceoryx2::active_request::ActiveRequest<Svc, [u8], (), [u8], ()>;

/// Control clients at once (each actor, learner and CLI call holds one).
/// iceoryx2's server scans its client slots when clients come and go, at a
/// cost that grows with this number: keep it modest.
const CONTROL_CLIENTS: usize = 40;

/// How long a flush barrier may wait.
/// A flush barrier not reached by then is answered `pending` with what
/// was taken so far; the writer asks again while the daemon makes progress
/// (a rate-limited experiment takes chunks only as fast as its learners
/// sample).
const BARRIER_PARTIAL: Duration = Duration::from_secs(5);

/// Longest the control thread waits for the ingest or streams thread to
/// take a new experiment or stream (each answers between two turns).
const HANDOFF: Duration = Duration::from_secs(30);

/// One experiment as control keeps it.
pub struct Entry {
    pub shared: Arc<ExpShared>,
    /// (time, steps inserted, items sampled) snapshots for rates.
    pub history: VecDeque<(Instant, u64, u64)>,
}

/// A flush barrier: answered once the daemon has taken the actor's chunk
/// `seq` and archived every episode finished by then.
struct Barrier {
    req: ControlReq,
    experiment: String,
    actor: u64,
    seq: u64,
    since: Instant,
    /// Episodes handed to the archive writer when `seq` was seen taken.
    need: Option<u64>,
    /// Fail if episodes of the writer were lost (a `sync`, not a
    /// flow-control probe).
    losses: bool,
}

/// A request answered when another thread is done with it.
struct Deferred {
    req: ControlReq,
    rx: Receiver<Result<SealInfo, String>>,
    then: Box<dyn FnOnce(Result<SealInfo, String>) -> Result<Value>>,
    /// The experiment a close is of: its answer is kept in `closed`.
    closing: Option<String>,
    /// The same close asked again while this one runs: answered with it.
    waiters: Vec<ControlReq>,
}

/// How many closes' answers the daemon keeps (see `Control::closed`).
const CLOSES_KEPT: usize = 64;

pub struct Control {
    pub root: PathBuf,
    pub settings: Settings,
    pub node: Node<Svc>,
    /// The control service's server and the service (None only while
    /// they are made again, see `tick`).
    ports: Option<(ControlServer, ControlService)>,
    /// Ticks in a row that found the control service's files gone.
    service_missing: u32,
    ingest: Sender<IngestCmd>,
    dispatch: Sender<DispatchCmd>,
    pub experiments: BTreeMap<String, Entry>,
    pub streams: BTreeMap<u64, Arc<StreamShared>>,
    /// The root's sealed archives, mapped once for every stream.
    pub catalog: crate::catalog::Catalog,
    next_stream: u64,
    pub started: Instant,
    pub stop: bool,
    barriers: Vec<Barrier>,
    deferred: Vec<Deferred>,
    /// Closed experiments whose archive could not be sealed (a full disk),
    /// by name: their archive directory and why. They stay here, shown by
    /// status, until a `close` of the name seals them (or the daemon's
    /// stop or next start does).
    pub unsealed: Arc<Mutex<BTreeMap<String, Unsealed>>>,
    /// The answers of the last CLOSES_KEPT successful closes, by name: a
    /// close sent again (its client lost the first answer) gets the same
    /// answer, marked `already_closed`, so closing is idempotent.
    closed: VecDeque<(String, Value)>,
    /// The shared state of the last CLOSES_KEPT experiments closed (or
    /// closing), by name: a writer's flush barrier that arrives during
    /// the close, or after it, is answered from what the experiment took
    /// and archived (before, it was told "no experiment", although its
    /// episodes were archived).
    recent: VecDeque<(String, Arc<ExpShared>)>,
    /// The gateway's counters, when remote clients are served.
    pub remote: Option<Arc<crate::gateway::Counters>>,
    /// Status snapshots for the Prometheus endpoint, the live page and the
    /// TensorBoard writer, built on this thread when one asks.
    pub snapshots: Arc<crate::observe::Snapshots>,
    /// Where those faces listen or write.
    pub faces: crate::observe::Where,
}

/// A closed experiment whose archive could not be sealed.
#[derive(Clone, Debug, Default)]
pub struct Unsealed {
    pub dir: PathBuf,
    /// Why the seal failed, the last time it was tried.
    pub why: String,
    /// Episodes the archive could not take while the experiment ran.
    pub episodes_lost: u64,
}

/// The control service and its server, on the daemon's node.
fn control_service(node: &Node<Svc>) -> Result<(ControlService, ControlServer)> {
    let control_name = ServiceName::new(names::CONTROL).map_err(|e| anyhow!("{e:?}"))?;
    let svc = create_cleaning_stale(node, || {
        node.service_builder(&control_name)
            .request_response::<[u8], [u8]>()
            .max_clients(CONTROL_CLIENTS)
            .max_nodes(2 * CONTROL_CLIENTS)
            .max_active_requests_per_client(2)
            .max_response_buffer_size(2)
            // Opened when clients of a killed daemon still hold it
            // (this daemon holds the root's lock: the service is its).
            .open_or_create()
    })
    .map_err(|e| anyhow!("cannot create the control service: {e:?}"))?;
    // A killed daemon's server stays registered until its node is
    // cleaned up, which create_cleaning_stale does between tries.
    let server = create_cleaning_stale(node, || {
        svc.server_builder()
            .initial_max_slice_len(4096)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
    })
    .map_err(|e| anyhow!("control server: {e:?}"))?;
    Ok((svc, server))
}

/// Whether the control service can still be opened by name (its files
/// are there): a client's cleanup of a killed daemon's nodes, racing with
/// this daemon's open of the service they held, can remove it under the
/// daemon, which would then serve nobody.
fn control_service_exists(node: &Node<Svc>) -> bool {
    let Ok(name) = ServiceName::new(names::CONTROL) else { return true };
    // An error reading the files is not taken for their absence.
    <Svc as iceoryx2::service::Service>::does_exist(
        &name,
        node.config(),
        MessagingPattern::RequestResponse,
    )
    .unwrap_or(true)
}

type ControlService =
    iceoryx2::service::port_factory::request_response::PortFactory<Svc, [u8], (), [u8], ()>;
type ControlServer = Server<Svc, [u8], (), [u8], ()>;

/// A typed answer as the JSON the envelope carries.
fn to_answer<T: serde::Serialize>(answer: T) -> Result<Value> {
    serde_json::to_value(answer).map_err(|e| anyhow!("cannot encode the answer: {e}"))
}

pub fn answer(req: ControlReq, v: Result<Value>) {
    let body = match v {
        Ok(v) => Envelope::Ok(v),
        Err(e) => Envelope::Error(format!("{e:#}")),
    };
    // serde_json's maps keep their keys sorted: the same bytes as ever.
    let body = serde_json::to_string(&body)
        .unwrap_or_else(|_| r#"{"error":"the answer could not be encoded"}"#.to_string());
    // A client that has gone no longer wants the answer; any other failure
    // leaves the client with a dropped answer channel, so it is logged.
    let sent = req
        .loan_slice_uninit(body.len())
        .map_err(|e| format!("{e:?}"))
        .and_then(|r| r.write_from_slice(body.as_bytes()).send().map_err(|e| format!("{e:?}")));
    if let Err(e) = sent {
        if req.is_connected() {
            eprintln!(
                "raed: the answer to a control request ({} bytes) could not be sent: {e}",
                body.len()
            );
        }
    }
}

fn wait_reply<T>(rx: &Receiver<Result<T, String>>, who: &str) -> Result<T> {
    match rx.recv_timeout(HANDOFF) {
        Ok(r) => r.map_err(|e| anyhow!(e)),
        Err(_) => bail!("the {who} thread did not answer within {} s", HANDOFF.as_secs()),
    }
}

impl Control {
    /// Creates the control service on this thread's node.
    pub fn new(
        root: &Path,
        settings: Settings,
        ingest: Sender<IngestCmd>,
        dispatch: Sender<DispatchCmd>,
    ) -> Result<Control> {
        let node = raed_client::ipc::node(root, "raed-daemon").map_err(|e| anyhow!("{e}"))?;
        let (svc, server) = control_service(&node)?;
        let catalog = crate::catalog::Catalog::new(root.to_path_buf(), settings.archive_resident);
        Ok(Control {
            root: root.to_path_buf(),
            settings,
            node,
            ports: Some((server, svc)),
            service_missing: 0,
            ingest,
            dispatch,
            experiments: BTreeMap::new(),
            streams: BTreeMap::new(),
            catalog,
            // Stream ids differ across daemon restarts, so a learner of an
            // old daemon never holds the name of a new stream.
            next_stream: (u64::from(std::process::id()) << 20) + 1,
            started: Instant::now(),
            stop: false,
            barriers: Vec::new(),
            deferred: Vec::new(),
            unsealed: Arc::default(),
            closed: VecDeque::new(),
            recent: VecDeque::new(),
            remote: None,
            snapshots: Arc::default(),
            faces: crate::observe::Where::default(),
        })
    }

    /// Serves until a shutdown request or SIGINT/SIGTERM.
    pub fn run(&mut self) {
        let mut last_tick = Instant::now();
        while !self.stop {
            let work = self.control_turn() + self.barrier_turn() + self.deferred_turn();
            if self.snapshots.wanted() {
                let began = Instant::now();
                self.snapshots.publish(began, crate::status::daemon(self));
            }
            if last_tick.elapsed() >= self.settings.liveness {
                last_tick = Instant::now();
                self.tick();
            }
            let pause = if work == 0 { Duration::from_millis(1) } else { Duration::ZERO };
            if self.node.wait(pause).is_err() {
                eprintln!("raed: termination requested");
                self.stop = true;
            }
        }
        // Requests still waiting are answered: the daemon is going.
        for b in self.barriers.drain(..) {
            answer(b.req, Err(anyhow!("the daemon is stopping")));
        }
    }

    /// Periodic work: rates, streams the streams thread closed, dead nodes.
    fn tick(&mut self) {
        let now = Instant::now();
        for e in self.experiments.values_mut() {
            let steps = lock(&e.shared.ingest).stats.steps;
            let sampled = lock(&e.shared.limiter).sampled;
            e.history.push_back((now, steps, sampled));
            while e.history.len() > 25 {
                e.history.pop_front();
            }
        }
        self.streams.retain(|_, s| !s.closed.load(Ordering::Acquire));
        let _ = self.node.try_cleanup_dead_nodes();
        self.service_missing =
            if control_service_exists(&self.node) { 0 } else { self.service_missing + 1 };
        // Twice in a row: not a glimpse of files being rewritten.
        if self.service_missing >= 2 || self.ports.is_none() {
            // The node holds the service until its port factory goes:
            // dropped first, or the node refuses to register it again.
            // Requests on the old server are lost with it; their clients
            // ask again (or time out).
            self.ports = None;
            match control_service(&self.node) {
                Ok((svc, server)) => {
                    eprintln!(
                        "raed: the control service was removed under the daemon (a cleanup \
                        of a killed daemon's nodes); made again"
                    );
                    self.ports = Some((server, svc));
                    self.service_missing = 0;
                }
                Err(e) => eprintln!(
                    "raed: the control service was removed under the daemon and \
                    cannot be made again yet: {e:#}"
                ),
            }
        }
    }

    fn control_turn(&mut self) -> usize {
        let mut n = 0;
        loop {
            let req = match self.ports.as_ref().map(|(server, _)| server.receive()) {
                Some(Ok(Some(r))) => r,
                _ => break,
            };
            n += 1;
            match serde_json::from_slice::<ControlRequest>(req.payload()) {
                Ok(ControlRequest::Barrier { experiment, actor, seq, losses }) => {
                    self.barriers.push(Barrier {
                        req,
                        experiment,
                        actor,
                        seq,
                        losses,
                        since: Instant::now(),
                        need: None,
                    })
                }
                Ok(ControlRequest::CloseExperiment { name }) => self.close_experiment(req, name),
                Ok(r) => {
                    let v = self.handle(r);
                    answer(req, v);
                }
                Err(e) => answer(req, Err(anyhow!("malformed control request: {e}"))),
            }
        }
        n
    }

    /// Answers the flush barriers that are reached (or hopeless).
    fn barrier_turn(&mut self) -> usize {
        let mut n = 0;
        let mut i = 0;
        while i < self.barriers.len() {
            let b = &mut self.barriers[i];
            let closing = self.deferred.iter().any(|d| d.closing.as_ref() == Some(&b.experiment));
            let shared = match self.experiments.get(&b.experiment) {
                Some(e) => Some(&e.shared),
                None => self.recent.iter().rev().find(|(n, _)| *n == b.experiment).map(|(_, s)| s),
            };
            let open = self.experiments.contains_key(&b.experiment);
            let verdict = match shared {
                None => Some(Err(anyhow!("no experiment `{}`", b.experiment))),
                Some(shared) => {
                    let (taken, submitted) = {
                        let v = lock(&shared.ingest);
                        (v.last_seq.get(&b.actor).copied(), v.episodes_submitted)
                    };
                    if b.need.is_none() && taken.is_some_and(|s| s >= b.seq) {
                        b.need = Some(submitted);
                    }
                    let archived = shared.archive.done.load(Ordering::Acquire);
                    // Once the writer's episodes are handled, its losses
                    // among them (or earlier, unreported) are counted.
                    let lost = match b.need {
                        Some(need) if archived >= need && b.losses => {
                            shared.archive.take_unreported(b.actor, b.seq)
                        }
                        _ => 0,
                    };
                    match b.need {
                        // Closed, and the chunk never taken: it never will be.
                        None if !open && !closing => Some(Err(anyhow!(
                            "experiment `{}` was closed before it took chunk {} of this writer",
                            b.experiment,
                            b.seq
                        ))),
                        Some(need) if archived >= need && lost > 0 => {
                            let why = shared.archive.last_loss().unwrap_or_default();
                            Some(Err(anyhow!(
                                "the archive lost {lost} episode(s) of this writer \
                                since its last flush: {why}"
                            )))
                        }
                        Some(need) if archived >= need => {
                            Some(to_answer(BarrierPassed { taken, pending: false }))
                        }
                        _ if b.since.elapsed() > BARRIER_PARTIAL => {
                            Some(to_answer(BarrierPassed { taken, pending: true }))
                        }
                        _ => None,
                    }
                }
            };
            match verdict {
                Some(v) => {
                    let b = self.barriers.swap_remove(i);
                    answer(b.req, v);
                    n += 1;
                }
                None => i += 1,
            }
        }
        n
    }

    /// Answers the deferred requests whose work is done.
    fn deferred_turn(&mut self) -> usize {
        let mut n = 0;
        let mut i = 0;
        while i < self.deferred.len() {
            match self.deferred[i].rx.try_recv() {
                Err(TryRecvError::Empty) => i += 1,
                r => {
                    let d = self.deferred.swap_remove(i);
                    let r = r.unwrap_or_else(|_| Err("the thread doing it stopped".into()));
                    let v = (d.then)(r);
                    let again = v.as_ref().map(|v| {
                        let mut again = v.clone();
                        again["already_closed"] = true.into();
                        again
                    });
                    if let (Some(name), Ok(again)) = (d.closing, &again) {
                        self.closed.retain(|(n, _)| *n != name);
                        if self.closed.len() >= CLOSES_KEPT {
                            self.closed.pop_front();
                        }
                        self.closed.push_back((name, again.clone()));
                    }
                    for w in d.waiters {
                        let v = match &again {
                            Ok(a) => Ok(a.clone()),
                            Err(e) => Err(anyhow!("{e:#}")),
                        };
                        answer(w, v);
                    }
                    answer(d.req, v);
                    n += 1;
                }
            }
        }
        n
    }

    fn close_experiment(&mut self, req: ControlReq, name: String) {
        // Asked again while it runs (its client gave up waiting, or lost
        // the answer): answered with it.
        if let Some(d) = self.deferred.iter_mut().find(|d| d.closing.as_ref() == Some(&name)) {
            d.waiters.push(req);
            return;
        }
        let Some(e) = self.experiments.remove(&name) else {
            let known = lock(&self.unsealed).get(&name).cloned();
            match known {
                Some(u) => self.reseal(req, name, u.dir),
                None => match self.closed.iter().find(|(n, _)| *n == name) {
                    Some((_, v)) => answer(req, Ok(v.clone())),
                    None => answer(req, Err(anyhow!("no experiment `{name}`"))),
                },
            }
            return;
        };
        if self.settings.tensorboard.is_some() {
            // Its final TensorBoard interval, before its streams go.
            self.snapshots.closing(crate::status::experiment(&e, &self.streams));
        }
        let _ = self.dispatch.send(DispatchCmd::CloseOf { experiment: name.clone() });
        self.streams.retain(|_, s| s.experiment != name);
        let (tx, rx) = crossbeam_channel::bounded(1);
        if self.ingest.send(IngestCmd::Close { name: name.clone(), reply: tx }).is_err() {
            answer(req, Err(anyhow!("the ingest thread has stopped")));
            return;
        }
        self.recent.retain(|(n, _)| *n != name);
        if self.recent.len() >= CLOSES_KEPT {
            self.recent.pop_front();
        }
        self.recent.push_back((name.clone(), e.shared.clone()));
        let id = e.shared.archive_id.clone();
        let dir = self.root.join("archives").join(&id);
        let unsealed = self.unsealed.clone();
        let shared = e.shared.clone();
        let root = self.root.clone();
        let name_kept = name.clone();
        let then = Box::new(move |r: Result<SealInfo, String>| -> Result<Value> {
            // Closed: whatever came of the seal, a later start does not
            // resume it (an archive left unsealed is sealed then). Removed
            // after the seal, which is what needs the disk's room.
            crate::live::remove(&root, &id);
            let seal = r.map_err(|why| {
                eprintln!(
                    "raed: experiment {name} closed, but its archive {id} could not be \
                    sealed: {why} (close it again once the disk has room)"
                );
                let episodes_lost = shared.archive.lost.load(Ordering::Acquire);
                let u = Unsealed { dir, why: why.clone(), episodes_lost };
                lock(&unsealed).insert(name.clone(), u);
                anyhow!(
                    "the archive {id} could not be sealed: {why}; the daemon keeps it, and \
                    `close {name}` again seals it"
                )
            })?;
            // Read after the seal: every queued episode is handled by then.
            let episodes_lost = shared.archive.lost.load(Ordering::Acquire);
            let lost = match episodes_lost {
                0 => String::new(),
                n => format!("; {n} episode(s) were lost (the archive could not take them)"),
            };
            eprintln!(
                "raed: experiment {name} closed: archive {id} sealed ({} episodes, {} steps){lost}",
                seal.episodes, seal.steps
            );
            to_answer(Closed { archive: id, seal, episodes_lost, already_closed: false })
        });
        self.deferred.push(Deferred {
            req,
            rx,
            then,
            closing: Some(name_kept),
            waiters: Vec::new(),
        });
    }

    /// Seals, on a thread of its own (recovery reads the archive), the
    /// archive of a closed experiment whose seal failed.
    fn reseal(&mut self, req: ControlReq, name: String, dir: PathBuf) {
        let (tx, rx) = crossbeam_channel::bounded(1);
        let sync = self.settings.sync;
        let spawned = std::thread::Builder::new().name("raed-reseal".into()).spawn(move || {
            let r = ArchiveWriter::reopen(&dir, WriterOptions::new(sync))
                .and_then(|(w, _)| w.seal())
                .map_err(|e| e.to_string());
            let _ = tx.send(r);
        });
        if let Err(e) = spawned {
            answer(req, Err(anyhow!("cannot start a thread to seal the archive: {e}")));
            return;
        }
        let unsealed = self.unsealed.clone();
        let name_kept = name.clone();
        let then = Box::new(move |r: Result<SealInfo, String>| -> Result<Value> {
            let mut u = lock(&unsealed);
            match r {
                Ok(seal) => {
                    let Unsealed { dir, episodes_lost, .. } = u.remove(&name).unwrap_or_default();
                    let id = dir
                        .file_name()
                        .map(|f| f.to_string_lossy().into_owned())
                        .unwrap_or_default();
                    eprintln!(
                        "raed: experiment {name}: archive {id} sealed on a second close ({} \
                        episodes, {} steps)",
                        seal.episodes, seal.steps
                    );
                    to_answer(Closed { archive: id, seal, episodes_lost, already_closed: false })
                }
                Err(why) => {
                    if let Some(entry) = u.get_mut(&name) {
                        entry.why = why.clone();
                    }
                    Err(anyhow!("the archive still cannot be sealed: {why}"))
                }
            }
        });
        self.deferred.push(Deferred {
            req,
            rx,
            then,
            closing: Some(name_kept),
            waiters: Vec::new(),
        });
    }

    fn handle(&mut self, req: ControlRequest) -> Result<Value> {
        match req {
            ControlRequest::CreateExperiment(spec) => self.create(spec),
            ControlRequest::OpenWriter { experiment, .. } => {
                let e = self
                    .experiments
                    .get(&experiment)
                    .ok_or_else(|| anyhow!("no experiment `{experiment}`"))?;
                let s = &e.shared.spec;
                let info = WriterInfo {
                    schema: s.schema.clone(),
                    chunk_steps: s.chunk_steps,
                    service: names::steps(&experiment, crate::life()),
                    rejects: names::rejects(&experiment, crate::life()),
                };
                Ok(serde_json::to_value(info)?)
            }
            ControlRequest::OpenStream(spec) => self.open_stream(spec),
            ControlRequest::CloseStream { id } => {
                let (tx, rx) = crossbeam_channel::bounded(1);
                self.dispatch
                    .send(DispatchCmd::Close { id, reply: tx })
                    .map_err(|_| anyhow!("the streams thread has stopped"))?;
                let found = rx.recv_timeout(HANDOFF).unwrap_or(false);
                self.streams.remove(&id);
                if !found {
                    bail!("no stream {id}");
                }
                to_answer(StreamClosed { closed: id })
            }
            ControlRequest::SavePriorities { stream, path } => {
                if !path.is_absolute() {
                    bail!("{} is not an absolute path", path.display());
                }
                let (tx, rx) = crossbeam_channel::bounded(1);
                self.dispatch
                    .send(DispatchCmd::SavePriorities { id: stream, path, reply: tx })
                    .map_err(|_| anyhow!("the streams thread has stopped"))?;
                let bytes = wait_reply(&rx, "streams")?;
                to_answer(PrioritiesSaved { bytes })
            }
            ControlRequest::ListExperiments => to_answer(
                self.experiments
                    .values()
                    .map(|e| crate::status::experiment(e, &self.streams))
                    .collect::<Vec<_>>(),
            ),
            ControlRequest::ListArchives => {
                let (ok, mut bad) = self.catalog.listings()?;
                let mut archives = Vec::with_capacity(ok.len());
                for l in ok {
                    // A sealed archive's counts are its seal's; an open one
                    // is opened for its committed prefix (and closed again).
                    let counts = match &l.seal {
                        Some(s) => Ok((s.steps, s.episodes)),
                        None => raed_client::archive::Archive::open(&l.dir)
                            .map(|a| (a.steps(), a.episodes())),
                    };
                    match counts {
                        Ok((steps, episodes)) => archives.push(ArchiveSummary {
                            id: l.meta.id.clone(),
                            name: l.meta.experiment.name.clone(),
                            steps,
                            episodes,
                            sealed: l.seal.is_some(),
                        }),
                        Err(e) => bad.push(e),
                    }
                }
                let damaged = bad.iter().map(|e| e.to_string()).collect();
                to_answer(ArchiveList { archives, damaged })
            }
            ControlRequest::Status => to_answer(crate::status::daemon(self)),
            ControlRequest::Lineage => to_answer(crate::observe::http::lineage(&self.root)?),
            ControlRequest::Studies => to_answer(crate::observe::http::read_studies(&self.root)),
            ControlRequest::Barrier { .. } | ControlRequest::CloseExperiment { .. } => {
                Err(anyhow!("answered by the loop"))
            }
            ControlRequest::Shutdown => {
                self.stop = true;
                to_answer(Stopping { stopping: true })
            }
        }
    }

    fn create(&mut self, spec: ExperimentSpec) -> Result<Value> {
        if !valid_experiment_name(&spec.name) {
            bail!("experiment name `{}`: 1-64 characters of [A-Za-z0-9_.-]", spec.name);
        }
        if self.experiments.contains_key(&spec.name) {
            bail!("experiment `{}` exists", spec.name);
        }
        self.settings
            .budget
            .check(&format!("experiment `{}`", spec.name))
            .map_err(|e| anyhow!(e))?;
        // Offline data is resolved now, to check it and record the lineage.
        let mut sources = Vec::new();
        let mut skipped = Vec::new();
        if !spec.selection.sources.is_empty() {
            let chosen;
            (chosen, skipped) =
                self.catalog.open_chosen(&spec.selection, None, &self.settings.budget)?;
            let set = OfflineSet::resolve(&spec.selection, &chosen)?;
            for s in &set.sources {
                let a = &set.archives[s.archive];
                spec.schema
                    .check_compatible(a.schema())
                    .with_context(|| format!("archive {}", a.id()))?;
                let f = &spec.selection.sources[s.spec];
                sources.push(SourceRef {
                    archive_id: a.id().to_string(),
                    name: a.meta().experiment.name.clone(),
                    episodes: f.episodes.to_string(),
                    weight: s.weight,
                });
            }
        }
        if spec.schedule.uses_offline() && sources.is_empty() {
            bail!("the schedule needs offline data but the selection names none");
        }
        crate::limiter::validate(&spec.rate).map_err(|e| anyhow!("rate limits: {e}"))?;
        let limiter = Limiter::new(spec.rate.clone(), spec.schedule.uses_online());
        let exp = experiment::create(
            &self.root,
            &self.settings.shm_dir,
            spec,
            sources,
            self.settings.sync,
            limiter,
        )
        .map_err(|e| anyhow!(e))?;
        let shared = self.adopt(exp)?;
        eprintln!("raed: experiment {} created (archive {})", shared.name(), shared.archive_id);
        for why in &skipped {
            eprintln!("raed: experiment {}: {why}", shared.name());
        }
        to_answer(Created {
            name: shared.name().to_string(),
            archive: shared.archive_id.clone(),
            ring: shared.ring_path.display().to_string(),
            skipped,
        })
    }

    /// Hands a new or resumed experiment to the ingest thread and serves it.
    fn adopt(&mut self, exp: experiment::NewExperiment) -> Result<Arc<ExpShared>> {
        let shared = exp.shared.clone();
        let (tx, rx) = crossbeam_channel::bounded(1);
        self.ingest
            .send(IngestCmd::Add { exp: Box::new(exp), reply: tx })
            .map_err(|_| anyhow!("the ingest thread has stopped"))?;
        wait_reply(&rx, "ingest")?;
        self.experiments.insert(
            shared.name().to_string(),
            Entry { shared: shared.clone(), history: VecDeque::new() },
        );
        Ok(shared)
    }

    /// Resumes an experiment a crashed daemon left open (before this daemon
    /// serves any request): its actors and learners reconnect to it.
    pub fn resume(&mut self, rec: &crate::live::LiveRecord) -> Result<()> {
        let spec = &rec.spec;
        if self.experiments.contains_key(&spec.name) {
            bail!("another open archive of experiment `{}` was resumed first", spec.name);
        }
        self.settings
            .budget
            .check(&format!("experiment `{}`", spec.name))
            .map_err(|e| anyhow!(e))?;
        crate::limiter::validate(&spec.rate).map_err(|e| anyhow!("rate limits: {e}"))?;
        let limiter = Limiter::new(spec.rate.clone(), spec.schedule.uses_online());
        let (exp, recovery) = experiment::resume(
            &self.root,
            &self.settings.shm_dir,
            rec,
            self.settings.sync,
            limiter,
        )
        .map_err(|e| anyhow!(e))?;
        let ring = exp.resumed.as_ref().map_or(0, |_| exp.ring.committed());
        let shared = self.adopt(exp)?;
        eprintln!(
            "raed: experiment {} resumed (archive {}: {} episodes, {} steps kept, {} uncommitted \
                bytes cut; {ring} steps back in the ring)",
            shared.name(),
            shared.archive_id,
            recovery.episodes,
            recovery.steps,
            recovery.bytes_cut
        );
        Ok(())
    }

    fn open_stream(&mut self, spec: StreamSpec) -> Result<Value> {
        if let Some(h) =
            spec.held.filter(|h| !(1..=raed_client::ipc::control::MAX_HELD).contains(h))
        {
            bail!(
                "held {h}: must be in 1..={} batches per request slot",
                raed_client::ipc::control::MAX_HELD
            );
        }
        if self.streams.len() >= self.settings.max_streams {
            bail!(
                "{} streams are open, the most this daemon serves (--max-streams {}): close one \
                    first, or start the daemon with a higher --max-streams",
                self.streams.len(),
                self.settings.max_streams
            );
        }
        let e = self
            .experiments
            .get(&spec.experiment)
            .ok_or_else(|| anyhow!("no experiment `{}`", spec.experiment))?;
        let x = &e.shared.spec;
        crate::limiter::validate_stream(
            &x.rate,
            spec.sampler.batch_size as u64,
            u64::from(x.chunk_steps),
        )
        .map_err(|e| anyhow!("rate limits: {e}"))?;
        let offline = if x.selection.sources.is_empty() {
            None
        } else {
            let own = e.shared.archive_id.clone();
            let (chosen, skipped) =
                self.catalog.open_chosen(&x.selection, Some(&own), &self.settings.budget)?;
            for why in skipped {
                eprintln!("raed: a stream of {}: {why}", spec.experiment);
            }
            Some(OfflineSet::resolve(&x.selection, &chosen)?)
        };
        // (Checked after the archives are mapped, right before the
        // stream's iceoryx2 service is made.)
        self.settings
            .budget
            .check(&format!("a stream of `{}`", spec.experiment))
            .map_err(|e| anyhow!(e))?;
        let ring = RingReader::open(&e.shared.ring_path)?;
        let cfg = SamplerConfig { schedule: x.schedule, ..spec.sampler.clone() };
        let mut sampler = Sampler::new(cfg, &x.schema, offline, Some(ring))?;
        let restored = match &spec.priorities {
            Some(p) if !p.is_absolute() => {
                bail!("priorities: {} is not an absolute path", p.display())
            }
            Some(p) => Some(sampler.restore_priorities(p)?),
            None => None,
        };
        // A response buffer is shared memory the daemon loans per batch: keep
        // it to what a learner can use (and what /dev/shm can hold).
        let bytes = sampler.layout().total_len as u64;
        if bytes > 1 << 31 {
            bail!("a batch of this stream would take {bytes} bytes; the most is 2 GiB");
        }
        let layout = sampler.layout().clone();
        let schema = x.schema.clone();
        let id = self.next_stream;
        self.next_stream += 1;
        let (tx, rx) = crossbeam_channel::bounded(1);
        self.dispatch
            .send(DispatchCmd::Open {
                id,
                exp: e.shared.clone(),
                sampler: Box::new(sampler),
                prefetch: spec.prefetch,
                held: spec.held_per_slot(),
                reply: tx,
            })
            .map_err(|_| anyhow!("the streams thread has stopped"))?;
        let shared = wait_reply(&rx, "streams")?;
        let info = StreamInfo {
            id,
            service: names::stream(id),
            layout,
            schema,
            archives: shared.archives(),
            priorities_restored: restored,
        };
        self.streams.insert(id, shared);
        Ok(serde_json::to_value(info)?)
    }
}
