//! One experiment as every thread of the daemon sees it: its spec, the
//! counters ingest and the archive writer keep (read by status and flush
//! barriers), and its rate limiter (shared by ingest and the streams).
//! Each counter has one writer; the experiment's own methods update them.

use crate::archiver::Archiver;
use crate::limiter::Limiter;
use raed_client::archive::{ArchiveWriter, ExperimentInfo, SourceRef, WriterOptions};
use raed_client::ipc::control::ExperimentSpec;
use raed_client::ring::RingWriter;
use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Instant;

/// Counters of one experiment's ingest (shown by `raed status`).
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct IngestStats {
    pub chunks: u64,
    pub steps: u64,
    pub episodes: u64,
    pub episodes_truncated_by_dead_actors: u64,
    /// Episodes actors sent again after a crash of the daemon that the
    /// archive already held (skipped, so each is archived once).
    pub duplicates_skipped: u64,
    pub rejected: BTreeMap<String, u64>,
    pub bytes: u64,
}

/// What ingest knows, as of its last chunk (written by the ingest thread
/// only, under the lock, so a reader sees a chunk's effects whole).
#[derive(Clone, Debug, Default)]
pub struct IngestView {
    pub stats: IngestStats,
    /// The last chunk sequence number taken from each actor.
    pub last_seq: HashMap<u64, u64>,
    /// Episodes handed to the archive writer so far.
    pub episodes_submitted: u64,
    /// Actors that sent in the last minute.
    pub active_actors: usize,
    /// Actor processes connected to the steps service.
    pub connected_actors: usize,
    pub open_episodes: usize,
    /// Steps ever appended to the ring.
    pub ring_committed: u64,
    /// The actors' policy lag (updated at each tick).
    pub policy: raed_client::status::PolicyLag,
}

/// What the archive writer has done (written by the archive thread only).
#[derive(Debug, Default)]
pub struct ArchiveView {
    /// Committed episodes and steps.
    pub episodes: AtomicU64,
    pub steps: AtomicU64,
    /// Episodes handled (written or failed).
    pub done: AtomicU64,
    /// Bytes queued and not yet written.
    pub backlog: AtomicU64,
    /// Episodes that could not be archived even after reopening.
    pub lost: AtomicU64,
    /// Whether the last append failed (a full disk that has not yet freed).
    failing: std::sync::atomic::AtomicBool,
    /// Why the last lost episode was lost.
    last_loss: Mutex<Option<String>>,
    /// Per writer (actor id), its lost episodes no flush barrier of it
    /// has reported yet (`take_unreported`). Counted before `done`, so a
    /// barrier that sees its episodes done sees their losses too.
    unreported: Mutex<HashMap<u64, u64>>,
    /// Per writer, the last barrier (its seq) that reported losses, and
    /// how many: the same barrier asked again (its answer was lost on
    /// the way) gets the same answer.
    reported: Mutex<HashMap<u64, (u64, u64)>>,
}

impl ArchiveView {
    /// An episode of writer `actor` could not be archived.
    pub fn fail(&self, actor: u64, why: String) {
        *lock(&self.last_loss) = Some(why);
        *lock(&self.unreported).entry(actor).or_default() += 1;
        self.lost.fetch_add(1, Ordering::AcqRel);
        self.failing.store(true, Ordering::Release);
    }
    /// The lost episodes of writer `actor` not yet reported to it, now
    /// reported: a flush barrier that spans one fails, and the next
    /// barrier answers for the episodes after it.
    /// `seq`: the barrier's; asked again, it is answered alike.
    pub fn take_unreported(&self, actor: u64, seq: u64) -> u64 {
        let n = lock(&self.unreported).remove(&actor).unwrap_or(0);
        let mut reported = lock(&self.reported);
        if n > 0 {
            reported.insert(actor, (seq, n));
            return n;
        }
        match reported.get(&actor) {
            Some(&(s, n)) if s == seq => n,
            _ => 0,
        }
    }
    /// Whether writer `actor` has lost episodes not yet reported to it.
    pub fn has_unreported(&self, actor: u64) -> bool {
        lock(&self.unreported).get(&actor).is_some_and(|&n| n > 0)
    }
    /// An episode was archived: the archive takes episodes again.
    pub fn recovered(&self) {
        self.failing.store(false, Ordering::Release);
    }
    /// Why the archive cannot take episodes now (None once it can again).
    pub fn error(&self) -> Option<String> {
        if self.failing.load(Ordering::Acquire) {
            self.last_loss()
        } else {
            None
        }
    }
    /// Why the last lost episode was lost, even if the archive has since
    /// taken episodes again.
    pub fn last_loss(&self) -> Option<String> {
        lock(&self.last_loss).clone()
    }
}

/// Locks a mutex whose data stays consistent even if a holder panicked
/// (every writer updates whole values).
pub fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

pub struct ExpShared {
    pub spec: ExperimentSpec,
    pub archive_id: String,
    pub ring_path: PathBuf,
    pub ring_capacity: u64,
    pub ring_shm_bytes: u64,
    pub created: Instant,
    pub ingest: Mutex<IngestView>,
    pub archive: ArchiveView,
    pub limiter: Mutex<Limiter>,
    /// Transitions ingested (steps less one per finished episode): the
    /// learners' clock, stamped on every batch.
    pub env_steps: AtomicU64,
}

impl ExpShared {
    pub fn name(&self) -> &str {
        &self.spec.name
    }
    pub fn env_steps(&self) -> u64 {
        self.env_steps.load(Ordering::Acquire)
    }
}

/// A created experiment, before the ingest thread takes it: its shared
/// state, its ring and its archive writer's thread.
pub struct NewExperiment {
    pub shared: Arc<ExpShared>,
    pub ring: RingWriter,
    pub archiver: Archiver,
    /// For an experiment resumed after a crash: what ingest carries on from.
    pub resumed: Option<Resumed>,
}

/// What ingest carries on from in a resumed experiment.
#[derive(Debug, Default)]
pub struct Resumed {
    /// The origin keys of the archive's episodes: an episode an actor sends
    /// again (it was archived, but the actor was not told before the crash)
    /// is recognised by its origin and skipped.
    pub origins: HashSet<u64>,
    /// Episodes and steps the archive holds (ingest's counters go on from
    /// them, so the learners' clock does too).
    pub episodes: u64,
    pub steps: u64,
    /// Ring keys used by the episodes copied back into the ring.
    pub ring_keys: u64,
}

fn check_spec(spec: &ExperimentSpec) -> Result<(), String> {
    spec.schema.validate().map_err(|e| e.to_string())?;
    if spec.chunk_steps == 0 || spec.chunk_steps > 1 << 16 {
        return Err(format!("chunk_steps {}: must be in 1..=65536", spec.chunk_steps));
    }
    if spec.ring_capacity < u64::from(spec.chunk_steps) {
        return Err(format!(
            "ring_capacity {} is smaller than one chunk ({} steps)",
            spec.ring_capacity, spec.chunk_steps
        ));
    }
    raed_client::archive::check_action_repeat(spec.action_repeat)?;
    Ok(())
}

fn new_ring(shm_dir: &Path, spec: &ExperimentSpec) -> Result<(PathBuf, RingWriter), String> {
    // Unique per experiment of this daemon: a closing experiment's ring is
    // removed by the ingest thread, perhaps after a new one of the same
    // name was created. And unpredictable: in a directory others can
    // write (`--shm-dir /dev/shm`), another user who pre-created the name
    // would block the create. (The daemon's pid comes first, for
    // `remove_dead_rings`.)
    static RINGS: AtomicU64 = AtomicU64::new(0);
    let random = raed_client::rng::os_random::<8>()
        .map_err(|e| format!("cannot read /dev/urandom for the ring's name: {e}"))?;
    let ring_path: PathBuf = shm_dir.join(format!(
        "raed-{}-{}-{:016x}-{}",
        std::process::id(),
        RINGS.fetch_add(1, Ordering::Relaxed),
        u64::from_le_bytes(random),
        spec.name
    ));
    let _ = std::fs::remove_file(&ring_path);
    let ring = RingWriter::create(&ring_path, &spec.schema, spec.ring_capacity)
        .map_err(|e| e.to_string())?;
    Ok((ring_path, ring))
}

fn start(
    spec: ExperimentSpec,
    writer: ArchiveWriter,
    ring_path: PathBuf,
    ring: RingWriter,
    sync: bool,
    limiter: Limiter,
    resumed: Option<Resumed>,
) -> Result<NewExperiment, String> {
    let shared = Arc::new(ExpShared {
        archive_id: writer.id().to_string(),
        ring_path,
        ring_capacity: ring.capacity(),
        ring_shm_bytes: ring.shm_bytes(),
        created: Instant::now(),
        ingest: Mutex::new(IngestView::default()),
        archive: ArchiveView::default(),
        limiter: Mutex::new(limiter),
        env_steps: AtomicU64::new(
            resumed.as_ref().map_or(0, |r| r.steps.saturating_sub(r.episodes)),
        ),
        spec,
    });
    shared.archive.episodes.store(writer.episodes(), Ordering::Release);
    shared.archive.steps.store(writer.steps(), Ordering::Release);
    let archiver = Archiver::spawn(writer, sync, shared.clone())
        .map_err(|e| format!("cannot start the archive writer: {e}"))?;
    Ok(NewExperiment { shared, ring, archiver, resumed })
}

/// Creates the ring and the archive of an experiment (its iceoryx2
/// services are the ingest thread's to create) and starts its archive
/// writer.
pub fn create(
    root: &Path,
    shm_dir: &Path,
    spec: ExperimentSpec,
    sources: Vec<SourceRef>,
    sync: bool,
    limiter: Limiter,
) -> Result<NewExperiment, String> {
    check_spec(&spec)?;
    let (ring_path, ring) = new_ring(shm_dir, &spec)?;
    let info = ExperimentInfo {
        name: spec.name.clone(),
        task: spec.task.clone(),
        algorithm: spec.algorithm.clone(),
        seed: spec.seed,
        tags: spec.tags.clone(),
        sources: sources.clone(),
        model_edits: spec.model_edits.clone(),
        action_repeat: spec.action_repeat,
    };
    let writer = ArchiveWriter::create(root, info, spec.schema.clone(), WriterOptions::new(sync))
        .map_err(|e| e.to_string())?;
    let rec = crate::live::LiveRecord {
        archive_id: writer.id().to_string(),
        spec: spec.clone(),
        sources,
    };
    crate::live::save(root, &rec).map_err(|e| {
        format!(
            "cannot write the experiment's live record under {}: {e}",
            root.join(crate::live::LIVE_DIR).display()
        )
    })?;
    start(spec, writer, ring_path, ring, sync, limiter, None)
}

/// Resumes an experiment a crashed daemon left open: reopens its archive
/// (recovery cuts what was not committed), makes a new ring and copies
/// into it the archive's latest whole episodes that fit, and carries the
/// counters on from the archive's.
pub fn resume(
    root: &Path,
    shm_dir: &Path,
    rec: &crate::live::LiveRecord,
    sync: bool,
    limiter: Limiter,
) -> Result<(NewExperiment, raed_client::archive::Recovery), String> {
    let spec = rec.spec.clone();
    check_spec(&spec)?;
    let dir = raed_client::archive::archive_dir(root, &rec.archive_id);
    let (writer, recovery) =
        ArchiveWriter::reopen(&dir, WriterOptions::new(sync)).map_err(|e| e.to_string())?;
    if writer.schema() != &spec.schema {
        return Err(format!("archive {} has another schema than its live record", rec.archive_id));
    }
    let (ring_path, mut ring) = new_ring(shm_dir, &spec)?;
    let archive = raed_client::archive::Archive::open(&dir).map_err(|e| e.to_string())?;
    let records = archive.records().map_err(|e| e.to_string())?;
    let mut resumed = Resumed {
        origins: records.iter().map(|r| r.origin).filter(|&o| o != 0).collect(),
        episodes: writer.episodes(),
        steps: writer.steps(),
        ring_keys: 0,
    };
    // The newest whole episodes that fit, oldest of them first.
    let (mut from, mut held) = (records.len(), 0u64);
    while from > 0 && held + records[from - 1].length <= ring.capacity() {
        from -= 1;
        held += records[from].length;
    }
    let strides: Vec<usize> = spec.schema.columns().iter().map(|f| f.stride()).collect();
    for r in &records[from..] {
        let (a, b) = (r.first_step as usize, (r.first_step + r.length) as usize);
        let columns = (0..strides.len())
            .map(|c| &archive.column(c)[a * strides[c]..b * strides[c]])
            .collect();
        resumed.ring_keys += 1;
        ring.append(
            resumed.ring_keys,
            &raed_client::steps::Steps { len: r.length as usize, columns },
        )
        .map_err(|e| format!("cannot copy episode {} back into the ring: {e}", r.position))?;
    }
    drop(archive);
    Ok((start(spec, writer, ring_path, ring, sync, limiter, Some(resumed))?, recovery))
}
