//! One experiment inside the daemon: its ingest service, online ring and
//! archive. Each received chunk is validated whole, then copied once into
//! the ring and staged per actor episode; a finished episode is appended to
//! the archive (so every step any actor sends is kept). A dead actor's open
//! episode is closed as truncated.

use raed_client::archive::{ArchiveWriter, ExperimentInfo, SealInfo, SourceRef, WriterOptions};
use raed_client::ipc::control::ExperimentSpec;
use raed_client::ipc::{names, Svc};
use raed_client::ring::RingWriter;
use raed_client::schema::{Schema, FLAG_LAST, FLAG_TERMINAL};
use raed_client::steps::StepBuf;
use raed_client::wire::{schema_hash, ChunkEnd, ChunkHeader, ChunkKind, ChunkLayout, WireError};
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::ReceiveError;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;
use iceoryx2::service::port_factory::PortFactory as _;
use std::collections::{BTreeMap, HashMap, VecDeque};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// A received chunk and its header, decoded once on receipt.
type Held = (Result<ChunkHeader, WireError>, Sample<Svc, [u8], ()>);

/// An episode being received: its ring key and its steps so far.
struct OpenEpisode {
    key: u64,
    pid: u32,
    steps: StepBuf,
}

/// Counters of one experiment (shown by `raed status`).
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct IngestStats {
    pub chunks: u64,
    pub steps: u64,
    pub episodes: u64,
    pub episodes_truncated_by_dead_actors: u64,
    pub rejected: BTreeMap<String, u64>,
    pub bytes: u64,
}

pub struct Experiment {
    pub spec: ExperimentSpec,
    pub schema: Schema,
    hash: u64,
    layouts: HashMap<u32, Option<ChunkLayout>>,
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
    _rejects_svc: PortFactory<Svc, [u8], ()>,
    pub ring: RingWriter,
    archive: Option<ArchiveWriter>,
    pub archive_id: String,
    open: HashMap<(u64, u64), OpenEpisode>,
    next_key: u64,
    pub stats: IngestStats,
    /// Actors seen, with the last time they sent.
    pub actors: HashMap<u64, Instant>,
    /// The last chunk sequence number taken from each actor.
    pub last_seq: HashMap<u64, u64>,
    /// When the experiment was created.
    pub created: Instant,
    receive_error_logged: bool,
    sync: bool,
    /// Set when the archive could not take an episode even after reopening
    /// (recovery): flush barriers then fail with it, so writers learn.
    pub archive_error: Option<String>,
}

/// Runs `create` until it succeeds, cleaning up the resources of dead
/// processes between tries (a daemon killed earlier leaves its services
/// behind; this daemon holds the root's lock, so whatever it finds is
/// stale; a live holder is not waited for). Gives up after about 0.5 s.
pub fn create_cleaning_stale<T, E: std::fmt::Debug>(node: &Node<Svc>, mut create: impl FnMut() -> Result<T, E>) -> Result<T, E> {
    let mut tries = 0;
    loop {
        match create() {
            Ok(t) => return Ok(t),
            Err(e) if tries >= 5 => return Err(e),
            Err(_) => {
                tries += 1;
                let _ = node.try_cleanup_dead_nodes();
                let _ = Node::<Svc>::list(node.config(), |state| {
                    if let NodeState::Dead(view) = state {
                        let _ = view.try_remove_stale_resources();
                    }
                    CallbackProgression::Continue
                });
                std::thread::sleep(std::time::Duration::from_millis(100));
            }
        }
    }
}

fn pub_sub(node: &Node<Svc>, name: &str, publishers: usize, subscribers: usize, lossless: bool, history: usize) -> Result<PortFactory<Svc, [u8], ()>, String> {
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
            .create()
    })
    .map_err(|e| format!("create service {name}: {e:?}"))
}

impl Experiment {
    /// Creates the experiment: its services, ring and archive.
    pub fn create(node: &Node<Svc>, root: &Path, shm_dir: &Path, spec: ExperimentSpec, sources: Vec<SourceRef>, sync: bool) -> Result<Experiment, String> {
        spec.schema.validate().map_err(|e| e.to_string())?;
        if spec.chunk_steps == 0 || spec.chunk_steps > 1 << 16 {
            return Err(format!("chunk_steps {}: must be in 1..=65536", spec.chunk_steps));
        }
        if spec.ring_capacity < u64::from(spec.chunk_steps) {
            return Err(format!("ring_capacity {} is smaller than one chunk ({} steps)", spec.ring_capacity, spec.chunk_steps));
        }
        let steps_svc = pub_sub(node, &names::steps(&spec.name), raed_client::ipc::MAX_ACTORS, 1, true, 0)?;
        let subscriber = steps_svc.subscriber_builder().buffer_size(64).create().map_err(|e| format!("steps subscriber: {e:?}"))?;
        let rejects_svc = pub_sub(node, &names::rejects(&spec.name), 1, raed_client::ipc::MAX_ACTORS, false, 0)?;
        let rejects = rejects_svc
            .publisher_builder()
            .initial_max_slice_len(256)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(|e| format!("rejects publisher: {e:?}"))?;
        let params_svc = pub_sub(node, &names::params(&spec.name), 4, raed_client::ipc::MAX_ACTORS + 4, false, 1)?;
        let ring_path: PathBuf = shm_dir.join(format!("raed-{}-{}", std::process::id(), spec.name));
        let _ = std::fs::remove_file(&ring_path);
        let ring = RingWriter::create(&ring_path, &spec.schema, spec.ring_capacity).map_err(|e| e.to_string())?;
        let info = ExperimentInfo {
            name: spec.name.clone(),
            task: spec.task.clone(),
            algorithm: spec.algorithm.clone(),
            seed: spec.seed,
            tags: spec.tags.clone(),
            sources,
        };
        let archive = ArchiveWriter::create(root, info, spec.schema.clone(), WriterOptions { sync, fault: None }).map_err(|e| e.to_string())?;
        Ok(Experiment {
            hash: schema_hash(&spec.schema),
            schema: spec.schema.clone(),
            archive_id: archive.id().to_string(),
            spec,
            layouts: HashMap::new(),
            steps_svc,
            subscriber,
            held: BTreeMap::new(),
            served: None,
            rejects,
            _params_svc: params_svc,
            _rejects_svc: rejects_svc,
            ring,
            archive: Some(archive),
            open: HashMap::new(),
            next_key: 0,
            stats: IngestStats::default(),
            actors: HashMap::new(),
            last_seq: HashMap::new(),
            created: Instant::now(),
            receive_error_logged: false,
            sync,
            archive_error: None,
        })
    }

    pub fn ring_path(&self) -> &Path {
        self.ring.path()
    }

    /// Actor processes connected to the steps service.
    pub fn connected_actors(&self) -> usize {
        self.steps_svc.dynamic_config().number_of_publishers()
    }

    /// Archive counters so far (committed episodes and steps).
    pub fn archived(&self) -> (u64, u64) {
        self.archive.as_ref().map_or((0, 0), |a| (a.episodes(), a.steps()))
    }

    fn reject(&mut self, actor: u64, seq: u64, kind: &str, reason: String) {
        *self.stats.rejected.entry(kind.to_string()).or_default() += 1;
        let msg = serde_json::json!({ "actor": actor, "seq": seq, "kind": kind, "reason": reason }).to_string();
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
                        eprintln!("raed: experiment {}: receiving chunks failed: {e:?}", self.spec.name);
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

    /// Takes up to `burst` chunks; returns how many it took. `allow` says
    /// how many more steps the rate limiter lets in (None: any). Writers
    /// take turns, a chunk each.
    pub fn ingest(&mut self, burst: usize, allow: Option<u64>) -> usize {
        let mut taken = 0;
        let mut acked: Vec<(u64, u64)> = Vec::new();
        let mut budget = allow;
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
        // Acknowledge what was taken: writers keep a bounded window in flight.
        for (actor, seq) in acked {
            let msg = serde_json::json!({ "actor": actor, "taken": seq }).to_string();
            if let Ok(s) = self.rejects.loan_slice_uninit(msg.len()) {
                let _ = s.write_from_slice(msg.as_bytes()).send();
            }
        }
        taken
    }

    /// Validates and applies one chunk (`header`: its header, decoded on
    /// receipt); returns the steps it added.
    fn handle_chunk(&mut self, header: Result<ChunkHeader, WireError>, p: &[u8]) -> u64 {
        let h = match header {
            Ok(h) => h,
            Err(e) => {
                self.reject(0, 0, "malformed header", e.to_string());
                return 0;
            }
        };
        if h.schema_hash != self.hash {
            self.reject(h.actor, h.seq, "wrong schema", format!("schema hash {:#018x}, the experiment's is {:#018x}", h.schema_hash, self.hash));
            return 0;
        }
        self.actors.insert(h.actor, Instant::now());
        self.last_seq.insert(h.actor, h.seq);
        let schema = &self.schema;
        if self.layouts.len() > 16 && !self.layouts.contains_key(&h.capacity) {
            // Capacities come from headers: keep the cache small.
            self.layouts.clear();
        }
        let layout = self.layouts.entry(h.capacity).or_insert_with(|| ChunkLayout::new(schema, h.capacity)).clone();
        let Some(layout) = layout else {
            self.reject(h.actor, h.seq, "wrong sizes", format!("capacity {} is too large", h.capacity));
            return 0;
        };
        let id = (h.actor, h.episode);
        if h.kind == ChunkKind::End {
            if h.end == ChunkEnd::Open {
                self.reject(h.actor, h.seq, "malformed header", "an end marker that ends nothing".into());
                return 0;
            }
            match self.open.remove(&id) {
                Some(ep) => self.finish(ep, h.end == ChunkEnd::Terminal, false),
                None => self.reject(h.actor, h.seq, "unknown episode", format!("episode {} of actor {} is not open", h.episode, h.actor)),
            }
            return 0;
        }
        let steps = match layout.steps(p, h.steps) {
            Ok(s) => s,
            Err(e) => {
                self.reject_in_episode(id, h.seq, "wrong sizes", e.to_string());
                return 0;
            }
        };
        if steps.len == 0 {
            self.reject_in_episode(id, h.seq, "wrong sizes", "a steps chunk with no steps".into());
            return 0;
        }
        if let Err(e) = steps.check_finite(&self.schema) {
            self.reject_in_episode(id, h.seq, "non-finite value", e);
            return 0;
        }
        let staged = self.open.get(&id).map_or(0, |e| e.steps.len() as u64);
        if u64::from(h.first_pos) != staged {
            let why = format!("chunk starts at step {} of episode {}, {staged} received", h.first_pos, h.episode);
            self.reject_in_episode(id, h.seq, "out of order", why);
            return 0;
        }
        let key = match self.open.get(&id) {
            Some(e) => e.key,
            None => {
                self.next_key += 1;
                self.next_key
            }
        };
        // The ring validates flags, sizes and rewards whole; a rejected
        // chunk leaves ring and archive untouched.
        if let Err(e) = self.ring.append(key, &steps) {
            self.reject_in_episode(id, h.seq, "invalid steps", e.to_string());
            return 0;
        }
        let n = steps.len as u64;
        self.stats.chunks += 1;
        self.stats.steps += n;
        self.stats.bytes += steps.columns.iter().map(|c| c.len() as u64).sum::<u64>();
        let schema = self.schema.clone();
        let ep = self.open.entry(id).or_insert_with(|| OpenEpisode { key, pid: h.pid, steps: StepBuf::new(&schema) });
        ep.steps.extend_from(&steps);
        if ep.steps.last_flags().is_some_and(|f| f & FLAG_LAST != 0) {
            if let Some(ep) = self.open.remove(&id) {
                self.finish(ep, false, true);
            }
        }
        n
    }

    /// Appends a finished episode to the archive. `flagged`: its last step
    /// already carries its end; otherwise it ends now (`terminal` or
    /// truncated).
    fn finish(&mut self, mut ep: OpenEpisode, terminal: bool, flagged: bool) {
        if !flagged {
            self.ring.end_episode(ep.key, terminal);
            let f = ep.steps.last_flags().unwrap_or(0) | FLAG_LAST | if terminal { FLAG_TERMINAL } else { 0 };
            ep.steps.set_last_flags(f);
        }
        let Some(archive) = self.archive.as_mut() else { return };
        let first = archive.append_episode(&ep.steps.as_steps(), ep.pid);
        let result = match first {
            Ok(_) => Ok(()),
            Err(e) => {
                // After an I/O error the writer must be reopened (recovery
                // settles whether the episode was committed); then retry.
                eprintln!("raed: experiment {}: archive append failed ({e}); reopening the archive", self.spec.name);
                let dir = archive.dir().to_path_buf();
                let episodes_before = archive.episodes();
                self.archive = None;
                match ArchiveWriter::reopen(&dir, WriterOptions { sync: self.sync, fault: None }) {
                    Ok((mut w, _)) => {
                        let r = if w.episodes() > episodes_before { Ok(()) } else { w.append_episode(&ep.steps.as_steps(), ep.pid).map(|_| ()) };
                        self.archive = Some(w);
                        r.map_err(|e| e.to_string())
                    }
                    Err(e) => Err(format!("cannot reopen the archive: {e}")),
                }
            }
        };
        match result {
            Ok(()) => self.stats.episodes += 1,
            Err(e) => {
                eprintln!("raed: experiment {}: an episode could not be archived: {e}", self.spec.name);
                *self.stats.rejected.entry("archive error".into()).or_default() += 1;
                self.archive_error = Some(e);
            }
        }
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
            let msg = serde_json::json!({ "actor": actor, "taken": seq }).to_string();
            if let Ok(s) = self.rejects.loan_slice_uninit(msg.len()) {
                let _ = s.write_from_slice(msg.as_bytes()).send();
            }
        }
    }

    /// Closes the open episodes of actors whose processes are gone, as
    /// truncated. Returns how many.
    pub fn reap_dead_actors(&mut self) -> usize {
        let dead: Vec<(u64, u64)> = self
            .open
            .iter()
            .filter(|(_, e)| !pid_alive(e.pid))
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
    /// sealed, the ring removed.
    pub fn close(mut self) -> Result<SealInfo, String> {
        let ids: Vec<(u64, u64)> = self.open.keys().copied().collect();
        for id in ids {
            if let Some(ep) = self.open.remove(&id) {
                self.finish(ep, false, false);
            }
        }
        let archive = self.archive.take().ok_or("already closed")?;
        archive.seal().map_err(|e| e.to_string())
    }

    /// Episodes begun and not yet ended.
    pub fn episodes_open(&self) -> usize {
        self.open.len()
    }
}

/// Whether a process exists (signal 0).
pub fn pid_alive(pid: u32) -> bool {
    if pid == 0 {
        return true;
    }
    // SAFETY: kill with signal 0 only checks permissions and existence.
    let rc = unsafe { libc::kill(pid as libc::pid_t, 0) };
    rc == 0 || std::io::Error::last_os_error().raw_os_error() != Some(libc::ESRCH)
}
