//! Ingest: one thread takes every experiment's chunks from its actors.
//! Each received chunk is validated whole, then copied once into the
//! online ring and staged per actor episode; a finished episode goes to
//! the experiment's archive writer (`archiver.rs`), so every step any actor
//! sends is kept and the disk never holds up the ring. A dead actor's open
//! episode is closed as truncated. Chunks are taken from the writers
//! round-robin (up to 2 held per writer, iceoryx2's per-publisher borrow
//! limit), so a rate limit shares out the steps it admits.

use crate::archiver::Archiver;
use crate::experiment::{lock, ExpShared, IngestStats, NewExperiment};
use crate::root::create_cleaning_stale;
use crate::settings::{Idle, Settings};
use crate::validate::{validate, Layouts, Stable, Valid};
use crossbeam_channel::{Receiver, Sender};
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::ReceiveError;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;
use iceoryx2::service::port_factory::PortFactory as _;
use raed_client::archive::SealInfo;
use raed_client::ipc::actor::Feedback;
use raed_client::ipc::{names, Svc};
use raed_client::ring::RingWriter;
use raed_client::schema::{Schema, FLAG_LAST, FLAG_TERMINAL};
use raed_client::status::PolicyLag;
use raed_client::steps::StepBuf;
use raed_client::wire::{schema_hash, ChunkHeader, WireError};
use std::collections::{BTreeMap, HashMap, VecDeque};
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// A received chunk and its header, decoded once on receipt.
type Held = (Result<ChunkHeader, WireError>, Sample<Svc, [u8], ()>);

/// An episode being received: its ring key and its steps so far.
struct OpenEpisode {
    /// (actor, episode).
    id: (u64, u64),
    key: u64,
    pid: u32,
    steps: StepBuf,
    /// Its origin key (actor and episode), recorded in the archive.
    origin: u64,
    /// The archive already holds it (an actor sent it again after a crash
    /// of the daemon): its steps are checked and acknowledged, and go
    /// neither to the ring nor to the archive.
    duplicate: bool,
}

/// One experiment's ingest: its steps, feedback and params services, its
/// ring, its open episodes, and the handle on its archive writer.
pub struct Ingest {
    shared: Arc<ExpShared>,
    schema: Schema,
    hash: u64,
    layouts: Layouts,
    /// The copies of the chunk's checked columns (`validate.rs`).
    stable: Stable,
    steps_svc: PortFactory<Svc, [u8], ()>,
    subscriber: Subscriber<Svc, [u8], ()>,
    /// Chunks received but not yet taken, per writer (actor id; malformed
    /// headers under `u64::MAX`), at most iceoryx2's per-publisher borrow
    /// limit (2) each: `ingest` takes them round-robin, so that a rate
    /// limit shares out the steps it admits among the writers.
    held: BTreeMap<u64, VecDeque<Held>>,
    /// The writer `ingest` took from last.
    served: Option<u64>,
    rejects: Publisher<Svc, [u8], ()>,
    _params_svc: PortFactory<Svc, [u8], ()>,
    /// The daemon's own reader of the params channel: only the version
    /// of the newest publish is read, for the policy lag.
    params: Subscriber<Svc, [u8], ()>,
    /// The newest params version published, and the version each actor's
    /// chunks say it acts with (low 32 bits).
    params_newest: Option<u64>,
    acting: HashMap<u64, u32>,
    _rejects_svc: PortFactory<Svc, [u8], ()>,
    ring: RingWriter,
    archiver: Archiver,
    open: HashMap<(u64, u64), OpenEpisode>,
    next_key: u64,
    stats: IngestStats,
    /// Episodes handed to the archive writer.
    submitted: u64,
    /// Actors seen, with the last time they sent.
    actors: HashMap<u64, Instant>,
    /// The last chunk sequence number taken from each actor.
    last_seq: HashMap<u64, u64>,
    receive_error_logged: bool,
    /// Origins of the episodes the archive held when the experiment was
    /// resumed (empty for a new one).
    origins: std::collections::HashSet<u64>,
    /// Per actor, its finished episodes not yet known to be archived:
    /// (episode, the number of episodes submitted once it was).
    finished: HashMap<u64, VecDeque<(u64, u64)>>,
    /// Per actor, the last episode known to be handled by the archive
    /// writer (acknowledged as `archived`: the writer may forget it).
    archived: HashMap<u64, u64>,
}

fn pub_sub(
    node: &Node<Svc>,
    name: &str,
    publishers: usize,
    subscribers: usize,
    lossless: bool,
    history: usize,
) -> Result<PortFactory<Svc, [u8], ()>, String> {
    let sn = ServiceName::new(name).map_err(|e| format!("service name {name}: {e:?}"))?;
    create_cleaning_stale(node, || {
        node.service_builder(&sn)
            .publish_subscribe::<[u8]>()
            .max_publishers(publishers)
            .max_subscribers(subscribers)
            .max_nodes(publishers + subscribers + 4)
            .subscriber_max_buffer_size(64)
            .history_size(history)
            .enable_safe_overflow(!lossless)
            // Opened when peers of a killed daemon still hold it.
            .open_or_create()
    })
    .map_err(|e| format!("create service {name}: {e:?}"))
}

impl Ingest {
    /// Creates the experiment's services on this thread's node.
    fn new(node: &Node<Svc>, exp: NewExperiment) -> Result<Ingest, String> {
        let NewExperiment { shared, ring, archiver, resumed } = exp;
        let resumed = resumed.unwrap_or_default();
        let stats = IngestStats {
            steps: resumed.steps,
            episodes: resumed.episodes,
            ..IngestStats::default()
        };
        let name = shared.spec.name.clone();
        let steps_svc = pub_sub(
            node,
            &names::steps(&name, crate::life()),
            raed_client::ipc::MAX_ACTORS,
            1,
            true,
            0,
        )?;
        let subscriber =
            create_cleaning_stale(node, || steps_svc.subscriber_builder().buffer_size(64).create())
                .map_err(|e| format!("steps subscriber: {e:?}"))?;
        let rejects_svc = pub_sub(
            node,
            &names::rejects(&name, crate::life()),
            1,
            raed_client::ipc::MAX_ACTORS,
            false,
            0,
        )?;
        let rejects = create_cleaning_stale(node, || {
            rejects_svc
                .publisher_builder()
                .initial_max_slice_len(256)
                .allocation_strategy(AllocationStrategy::PowerOfTwo)
                .create()
        })
        .map_err(|e| format!("rejects publisher: {e:?}"))?;
        let params_svc =
            pub_sub(node, &names::params(&name), 4, raed_client::ipc::MAX_ACTORS + 4, false, 1)?;
        let params =
            create_cleaning_stale(node, || params_svc.subscriber_builder().buffer_size(1).create())
                .map_err(|e| format!("params subscriber: {e:?}"))?;
        Ok(Ingest {
            hash: schema_hash(&shared.spec.schema),
            schema: shared.spec.schema.clone(),
            shared,
            layouts: Layouts::default(),
            stable: Stable::default(),
            steps_svc,
            subscriber,
            held: BTreeMap::new(),
            served: None,
            rejects,
            _params_svc: params_svc,
            params,
            params_newest: None,
            acting: HashMap::new(),
            _rejects_svc: rejects_svc,
            ring,
            archiver,
            open: HashMap::new(),
            next_key: resumed.ring_keys,
            stats,
            submitted: 0,
            actors: HashMap::new(),
            last_seq: HashMap::new(),
            receive_error_logged: false,
            origins: resumed.origins,
            finished: HashMap::new(),
            archived: HashMap::new(),
        })
    }

    fn reject(&mut self, actor: u64, seq: u64, kind: &str, reason: String) {
        *self.stats.rejected.entry(kind.to_string()).or_default() += 1;
        let msg = Feedback::Rejected { actor, seq, kind: kind.to_string(), reason }.encode();
        if let Ok(s) = self.rejects.loan_slice_uninit(msg.len()) {
            let _ = s.write_from_slice(msg.as_bytes()).send();
        }
    }

    /// Rejects a chunk of episode `id`; an episode already open is ended
    /// there, truncated, so that nothing is left waiting for steps that
    /// will never fit (the writer's later chunks of it are rejected too).
    fn reject_in_episode(&mut self, id: (u64, u64), seq: u64, kind: &str, reason: String) {
        self.reject(id.0, seq, kind, format!("{reason} (episode {} ends here, truncated)", id.1));
        if let Some(ep) = self.open.remove(&id) {
            self.finish(ep, false, false);
        }
    }

    /// Receives what the writers have sent, up to the borrow limit per
    /// writer (iceoryx2's `receive` passes over a publisher that has that
    /// many held, and otherwise always serves the first publisher with
    /// data first: taken in that order, one busy writer would starve the
    /// others whenever a rate limit admits less than they send).
    fn receive_all(&mut self) {
        loop {
            match self.subscriber.receive() {
                Ok(Some(s)) => {
                    let header = ChunkHeader::decode(s.payload());
                    let writer = header.as_ref().map_or(u64::MAX, |h| h.actor);
                    self.held.entry(writer).or_default().push_back((header, s));
                }
                Ok(None) | Err(ReceiveError::ExceedsMaxBorrows) => return,
                Err(e) => {
                    if !self.receive_error_logged {
                        eprintln!(
                            "raed: experiment {}: receiving chunks failed: {e:?}",
                            self.shared.name()
                        );
                        self.receive_error_logged = true;
                    }
                    return;
                }
            }
        }
    }

    /// The next held chunk, round-robin over the writers.
    fn next_held(&mut self) -> Option<Held> {
        let after = self.served.map(|w| (std::ops::Bound::Excluded(w), std::ops::Bound::Unbounded));
        let writer = after
            .and_then(|r| self.held.range(r).next().map(|(w, _)| *w))
            .or_else(|| self.held.keys().next().copied())?;
        let queue = self.held.get_mut(&writer)?;
        let sample = queue.pop_front();
        if queue.is_empty() {
            self.held.remove(&writer);
        }
        self.served = Some(writer);
        sample
    }

    /// Takes up to `burst` chunks; returns how many it took. Takes none
    /// while the archive writer is `backlog` bytes behind, and no more
    /// steps than the rate limiter lets in. Writers take turns, a chunk
    /// each.
    pub fn ingest(&mut self, burst: usize, backlog: u64) -> usize {
        if self.archiver.backlog() > backlog {
            return 0;
        }
        let mut taken = 0;
        let mut acked: Vec<(u64, u64)> = Vec::new();
        let mut budget = {
            let mut l = lock(&self.shared.limiter);
            l.inserted = self.ring.committed();
            l.insert_allowance()
        };
        while taken < burst {
            if budget == Some(0) {
                break;
            }
            self.receive_all();
            let Some((header, sample)) = self.next_held() else { break };
            taken += 1;
            // Every 8th chunk of an actor is acknowledged (its window is 32).
            if let Some(h) = header.as_ref().ok().filter(|h| h.seq % 8 == 7) {
                match acked.iter_mut().find(|(a, _)| *a == h.actor) {
                    Some(x) => x.1 = x.1.max(h.seq),
                    None => acked.push((h.actor, h.seq)),
                }
            }
            let n = self.handle_chunk(header, sample.payload());
            if let Some(b) = budget.as_mut() {
                *b = b.saturating_sub(n);
            }
        }
        if taken > 0 {
            lock(&self.shared.limiter).inserted = self.ring.committed();
            self.publish();
        }
        // Acknowledge what was taken: writers keep a bounded window in flight.
        for (actor, seq) in acked {
            self.acknowledge(actor, seq);
        }
        taken
    }

    /// Tells `actor` that its chunks up to `seq` are taken and, where
    /// known, up to which episode the archive writer has handled its
    /// episodes (what it may stop keeping for a resend after a crash).
    /// A writer with a lost episode no barrier has reported yet hears of
    /// no episode archived after it (which one was lost is not known
    /// here): its `archived_through` stops before the loss, and it keeps
    /// its copies, until a failed `sync` or `close` has told it.
    fn acknowledge(&mut self, actor: u64, seq: u64) {
        let done = self.shared.archive.done.load(Ordering::Acquire);
        // (Read after `done`: a loss is counted before its episode is done.)
        let unreported = self.shared.archive.has_unreported(actor);
        if let Some(q) = self.finished.get_mut(&actor).filter(|_| !unreported) {
            while let Some(&(episode, need)) = q.front().filter(|(_, need)| *need <= done) {
                let _ = need;
                self.archived.insert(actor, episode);
                q.pop_front();
            }
        }
        let archived = self.archived.get(&actor).copied();
        let msg = Feedback::Taken { actor, taken: seq, archived }.encode();
        if let Ok(s) = self.rejects.loan_slice_uninit(msg.len()) {
            let _ = s.write_from_slice(msg.as_bytes()).send();
        }
    }

    /// Hands the counters to the other threads, a burst's effects whole.
    fn publish(&mut self) {
        // Never back: an end marker finishes an episode whose last step
        // was counted as a transition when it came.
        self.shared
            .env_steps
            .fetch_max(self.stats.steps.saturating_sub(self.stats.episodes), Ordering::AcqRel);
        let mut v = lock(&self.shared.ingest);
        v.stats.clone_from(&self.stats);
        v.last_seq.clone_from(&self.last_seq);
        v.episodes_submitted = self.submitted;
        v.active_actors = self.actors.len();
        v.connected_actors = self.steps_svc.dynamic_config().number_of_publishers();
        v.open_episodes = self.open.len();
        v.ring_committed = self.ring.committed();
    }

    /// Validates and applies one chunk (`header`: its header, decoded on
    /// receipt); returns the steps it added.
    fn handle_chunk(&mut self, header: Result<ChunkHeader, WireError>, p: &[u8]) -> u64 {
        let mut stable = std::mem::take(&mut self.stable);
        let n = self.apply_chunk(header, p, &mut stable);
        self.stable = stable;
        n
    }

    fn apply_chunk(
        &mut self,
        header: Result<ChunkHeader, WireError>,
        p: &[u8],
        stable: &mut Stable,
    ) -> u64 {
        let valid = validate(&self.schema, self.hash, &mut self.layouts, header, p, stable);
        let (h, steps) = match valid {
            Err(r) => {
                if r.from_writer {
                    self.actors.insert(r.actor, Instant::now());
                    self.last_seq.insert(r.actor, r.seq);
                }
                match r.in_episode {
                    true => self.reject_in_episode((r.actor, r.episode), r.seq, r.kind, r.reason),
                    false => self.reject(r.actor, r.seq, r.kind, r.reason),
                }
                return 0;
            }
            Ok(Valid::End { header: h, terminal }) => {
                self.actors.insert(h.actor, Instant::now());
                self.last_seq.insert(h.actor, h.seq);
                match self.open.remove(&(h.actor, h.episode)) {
                    Some(ep) => self.finish(ep, terminal, false),
                    None => self.reject(
                        h.actor,
                        h.seq,
                        "unknown episode",
                        format!("episode {} of actor {} is not open", h.episode, h.actor),
                    ),
                }
                return 0;
            }
            Ok(Valid::Steps { header: h, steps }) => (h, steps),
        };
        self.actors.insert(h.actor, Instant::now());
        self.last_seq.insert(h.actor, h.seq);
        if let Some(v) = h.policy {
            self.acting.insert(h.actor, v);
        }
        let id = (h.actor, h.episode);
        let staged = self.open.get(&id).map_or(0, |e| e.steps.len() as u64);
        if u64::from(h.first_pos) != staged {
            let why = format!(
                "chunk starts at step {} of episode {}, {staged} received",
                h.first_pos, h.episode
            );
            self.reject_in_episode(id, h.seq, "out of order", why);
            return 0;
        }
        let origin = raed_client::wire::episode_origin(h.actor, h.episode);
        let (key, duplicate) = match self.open.get(&id) {
            Some(e) => (e.key, e.duplicate),
            None if self.origins.contains(&origin) => (0, true),
            None => {
                self.next_key += 1;
                (self.next_key, false)
            }
        };
        // The ring validates flags, sizes and rewards whole; a rejected
        // chunk leaves ring and archive untouched. An episode the archive
        // already holds is only checked.
        let checked = if duplicate {
            steps.check(&self.schema).map_err(|e| e.to_string())
        } else {
            self.ring.append(key, &steps).map_err(|e| e.to_string())
        };
        if let Err(e) = checked {
            self.reject_in_episode(id, h.seq, "invalid steps", e);
            return 0;
        }
        let n = steps.len as u64;
        if duplicate {
            let ep = self.open.entry(id).or_insert_with(|| OpenEpisode {
                id,
                key,
                pid: h.pid,
                steps: StepBuf::new(&self.schema),
                origin,
                duplicate,
            });
            ep.steps.extend_from(&steps);
            if ep.steps.last_flags().is_some_and(|f| f & FLAG_LAST != 0) {
                if let Some(ep) = self.open.remove(&id) {
                    self.finish(ep, false, true);
                }
            }
            return 0;
        }
        self.stats.chunks += 1;
        self.stats.steps += n;
        self.stats.bytes += steps.columns.iter().map(|c| c.len() as u64).sum::<u64>();
        let ep = match self.open.entry(id) {
            std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
            std::collections::hash_map::Entry::Vacant(e) => e.insert(OpenEpisode {
                id,
                key,
                pid: h.pid,
                steps: self.archiver.staging(&self.schema),
                origin,
                duplicate,
            }),
        };
        ep.steps.extend_from(&steps);
        if ep.steps.last_flags().is_some_and(|f| f & FLAG_LAST != 0) {
            if let Some(ep) = self.open.remove(&id) {
                self.finish(ep, false, true);
            }
        }
        n
    }

    /// Hands a finished episode to the archive writer. `flagged`: its last
    /// step already carries its end; otherwise it ends now (`terminal` or
    /// truncated).
    fn finish(&mut self, mut ep: OpenEpisode, terminal: bool, flagged: bool) {
        let (actor, episode) = ep.id;
        if ep.duplicate {
            // The archive has it: acknowledged as archived once what was
            // submitted before it is.
            self.stats.duplicates_skipped += 1;
            self.finished.entry(actor).or_default().push_back((episode, self.submitted));
            return;
        }
        if !flagged {
            self.ring.end_episode(ep.key, terminal);
            let f = ep.steps.last_flags().unwrap_or(0)
                | FLAG_LAST
                | if terminal { FLAG_TERMINAL } else { 0 };
            ep.steps.set_last_flags(f);
        }
        self.stats.episodes += 1;
        self.submitted += 1;
        self.finished.entry(actor).or_default().push_back((episode, self.submitted));
        self.archiver.append(ep.steps, actor, ep.pid, ep.origin);
    }

    /// Repeats the latest acknowledgement of every actor seen in the last
    /// second (the feedback broadcast may have overwritten one).
    pub fn reacknowledge(&mut self) {
        let recent: Vec<(u64, u64)> = self
            .actors
            .iter()
            .filter(|(_, t)| t.elapsed() < std::time::Duration::from_secs(1))
            .filter_map(|(a, _)| self.last_seq.get(a).map(|s| (*a, *s)))
            .collect();
        for (actor, seq) in recent {
            self.acknowledge(actor, seq);
        }
    }

    /// Closes the open episodes of actors whose processes are gone, as
    /// truncated. Returns how many.
    pub fn reap_dead_actors(&mut self) -> usize {
        let dead: Vec<(u64, u64)> = self
            .open
            .iter()
            .filter(|(_, e)| !crate::root::pid_alive(e.pid))
            .map(|(k, _)| *k)
            .collect();
        for id in &dead {
            if let Some(ep) = self.open.remove(id) {
                self.finish(ep, false, false);
                self.stats.episodes_truncated_by_dead_actors += 1;
            }
        }
        dead.len()
    }

    /// Closes the experiment: open episodes end truncated, the archive is
    /// sealed (the answer goes to `reply` once it is), the ring removed.
    pub fn close(mut self, reply: Sender<Result<SealInfo, String>>) {
        let ids: Vec<(u64, u64)> = self.open.keys().copied().collect();
        for id in ids {
            if let Some(ep) = self.open.remove(&id) {
                self.finish(ep, false, false);
            }
        }
        self.publish();
        self.archiver.seal(reply);
    }

    /// Periodic work: repeated acknowledgements, dead actors' episodes,
    /// actors gone quiet.
    pub fn tick(&mut self) {
        self.reacknowledge();
        let n = self.reap_dead_actors();
        if n > 0 {
            eprintln!(
                "raed: experiment {}: {n} episode(s) of dead actors closed as truncated",
                self.shared.name()
            );
        }
        self.actors.retain(|_, t| t.elapsed() < Duration::from_secs(60));
        let actors = &self.actors;
        self.last_seq.retain(|a, _| actors.contains_key(a));
        self.acting.retain(|a, _| actors.contains_key(a));
        // The newest params published: the last sample's first 8 bytes.
        while let Ok(Some(p)) = self.params.receive() {
            if let Some(v) = p.payload().get(..8) {
                let mut b = [0u8; 8];
                b.copy_from_slice(v);
                self.params_newest = Some(u64::from_le_bytes(b));
            }
        }
        lock(&self.shared.ingest).policy =
            PolicyLag::of(self.params_newest, self.acting.values().copied());
        self.finished.retain(|a, _| actors.contains_key(a));
        self.archived.retain(|a, _| actors.contains_key(a));
        self.publish();
    }

    /// Episodes begun and not yet ended.
    pub fn episodes_open(&self) -> usize {
        self.open.len()
    }
}

/// What the ingest thread is asked to do.
pub enum IngestCmd {
    /// Take an experiment (its services are created here); the answer says
    /// whether they could be.
    Add { exp: Box<NewExperiment>, reply: Sender<Result<(), String>> },
    /// Close an experiment; `reply` gets its seal once its archive has it.
    Close { name: String, reply: Sender<Result<SealInfo, String>> },
}

/// Starts the ingest thread on `root`; it runs until `stop` is set and then
/// closes every experiment it has (their seals go to the returned
/// handle's join value).
/// Each experiment's seal (or why not) when the ingest thread stops.
pub type Seals = Vec<(String, Result<SealInfo, String>)>;

pub fn spawn(
    root: &Path,
    settings: Settings,
    stop: Arc<AtomicBool>,
) -> std::io::Result<(Sender<IngestCmd>, JoinHandle<Seals>)> {
    let (tx, rx) = crossbeam_channel::unbounded();
    let root = root.to_path_buf();
    let h = std::thread::Builder::new()
        .name("raed-ingest".into())
        .spawn(move || run(&root, settings, stop, rx))?;
    Ok((tx, h))
}

fn run(root: &Path, settings: Settings, stop: Arc<AtomicBool>, rx: Receiver<IngestCmd>) -> Seals {
    let node = match raed_client::ipc::node(root, "raed-ingest") {
        Ok(n) => Some(n),
        Err(e) => {
            eprintln!("raed: the ingest thread has no iceoryx2 node: {e}");
            None
        }
    };
    let mut exps: BTreeMap<String, Ingest> = BTreeMap::new();
    let mut idle = Idle::new(settings.poll);
    let mut last_tick = Instant::now();
    while !stop.load(Ordering::Acquire) {
        let mut work = 0;
        while let Ok(cmd) = rx.try_recv() {
            work += 1;
            match cmd {
                IngestCmd::Add { exp, reply } => {
                    let name = exp.shared.spec.name.clone();
                    let r = match &node {
                        Some(n) => Ingest::new(n, *exp).map(|i| {
                            exps.insert(name, i);
                        }),
                        None => Err("the ingest thread has no iceoryx2 node".into()),
                    };
                    let _ = reply.send(r);
                }
                IngestCmd::Close { name, reply } => match exps.remove(&name) {
                    Some(e) => e.close(reply),
                    None => {
                        let _ = reply.send(Err(format!("no experiment `{name}`")));
                    }
                },
            }
        }
        for e in exps.values_mut() {
            work += e.ingest(settings.burst, settings.archive_backlog);
        }
        if last_tick.elapsed() >= settings.liveness {
            last_tick = Instant::now();
            exps.values_mut().for_each(Ingest::tick);
        }
        let pause = idle.pause(work);
        if !pause.is_zero() {
            std::thread::sleep(pause);
        }
    }
    // Stopping: every experiment ends (open episodes truncated) and is sealed.
    let mut seals = Vec::new();
    for (name, e) in std::mem::take(&mut exps) {
        let (tx, rx) = crossbeam_channel::bounded(1);
        e.close(tx);
        seals.push((name, rx.recv().unwrap_or_else(|_| Err("the archive writer stopped".into()))));
    }
    seals
}
