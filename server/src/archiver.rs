//! Archive writing, off the ingest path: one thread per experiment appends
//! the episodes ingest finished to the experiment's archive (the kernel's
//! copy into the page cache, the checksums and the syncs happen here), and
//! seals it at the end. An append that fails (a full disk) reopens the
//! archive (recovery settles whether the episode was committed) and tries
//! once more; if that fails too, the episode is counted lost, its
//! writer's next flush barrier fails with the reason, and the archive's error
//! stands until an episode is archived again (the disk has room). Losses
//! are logged at a bounded rate.

use crate::experiment::ExpShared;
use crossbeam_channel::{Receiver, Sender};
use raed_client::archive::{ArchiveWriter, SealInfo, WriterOptions};
use raed_client::steps::StepBuf;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::thread::JoinHandle;

/// What the archive thread is asked to do.
pub enum ArchiveCmd {
    /// Append one finished episode (its flags already end it).
    Episode { steps: StepBuf, actor: u64, pid: u32, origin: u64 },
    /// Seal the archive, answer, and stop.
    Seal { reply: Sender<Result<SealInfo, String>> },
}

/// The ingest side's handle on an experiment's archive thread.
pub struct Archiver {
    tx: Sender<ArchiveCmd>,
    thread: Option<JoinHandle<()>>,
    shared: Arc<ExpShared>,
    /// Staging buffers the thread has written and hands back, emptied but
    /// with their memory, so that staging an episode neither faults in
    /// fresh pages nor grows (and copies) its buffer step by step.
    recycled: Receiver<StepBuf>,
}

/// Emptied staging buffers kept for reuse, at most.
const POOL: usize = 8;

impl Archiver {
    /// Starts the archive thread of `writer`.
    pub fn spawn(
        writer: ArchiveWriter,
        sync: bool,
        shared: Arc<ExpShared>,
    ) -> std::io::Result<Archiver> {
        let (tx, rx) = crossbeam_channel::unbounded();
        let (back, recycled) = crossbeam_channel::bounded(POOL);
        let s = shared.clone();
        let thread = std::thread::Builder::new()
            .name(format!("raed-archive-{}", shared.spec.name))
            .spawn(move || run(writer, sync, s, rx, back))?;
        Ok(Archiver { tx, thread: Some(thread), shared, recycled })
    }

    /// An empty staging buffer for a new episode: a recycled one when
    /// there is one.
    pub fn staging(&self, schema: &raed_client::schema::Schema) -> StepBuf {
        self.recycled.try_recv().unwrap_or_else(|_| StepBuf::new(schema))
    }

    /// Queues a finished episode; its bytes count toward the backlog until
    /// it is written.
    /// `actor`: the writer whose episode it is (a loss is reported to
    /// its next flush barrier).
    pub fn append(&self, steps: StepBuf, actor: u64, pid: u32, origin: u64) {
        self.shared.archive.backlog.fetch_add(steps.bytes() as u64, Ordering::AcqRel);
        if self.tx.send(ArchiveCmd::Episode { steps, actor, pid, origin }).is_err() {
            // The thread is gone (it only stops after sealing): say so.
            let a = &self.shared.archive;
            a.fail(actor, "the archive writer has stopped".into());
            a.done.fetch_add(1, Ordering::AcqRel);
        }
    }

    /// Bytes queued and not yet written.
    pub fn backlog(&self) -> u64 {
        self.shared.archive.backlog.load(Ordering::Acquire)
    }

    /// Asks for the seal; the answer goes to `reply` once every queued
    /// episode is written.
    pub fn seal(mut self, reply: Sender<Result<SealInfo, String>>) {
        if self.tx.send(ArchiveCmd::Seal { reply: reply.clone() }).is_err() {
            let _ = reply.send(Err("the archive writer has stopped".into()));
        }
        // The thread ends after sealing; nobody waits for it here.
        drop(self.thread.take());
    }
}

/// The log of lost episodes: the first loss of a spell in full, then at
/// most one line per [`LOSS_LOG_EVERY`] with the count since, and one line
/// when the archive takes episodes again (a full disk that loses hundreds
/// of episodes writes a handful of lines, not two per episode).
struct LossLog {
    name: String,
    spell: u64,
    unlogged: u64,
    logged_at: Option<std::time::Instant>,
}

const LOSS_LOG_EVERY: std::time::Duration = std::time::Duration::from_secs(10);

impl LossLog {
    fn lost(&mut self, why: &str) {
        self.spell += 1;
        match self.logged_at {
            Some(t) if t.elapsed() < LOSS_LOG_EVERY => self.unlogged += 1,
            _ => {
                let more = std::mem::take(&mut self.unlogged);
                let since = if more > 0 {
                    format!(" ({more} more lost since the last line)")
                } else {
                    String::new()
                };
                eprintln!(
                    "raed: experiment {}: an episode could not be archived{since}: {why}",
                    self.name
                );
                self.logged_at = Some(std::time::Instant::now());
            }
        }
    }

    fn archived(&mut self) {
        if self.spell == 0 {
            return;
        }
        eprintln!(
            "raed: experiment {}: the archive takes episodes again, after {} lost",
            self.name, self.spell
        );
        (self.spell, self.unlogged, self.logged_at) = (0, 0, None);
    }
}

fn run(
    writer: ArchiveWriter,
    sync: bool,
    shared: Arc<ExpShared>,
    rx: Receiver<ArchiveCmd>,
    back: Sender<StepBuf>,
) {
    let name = shared.spec.name.clone();
    let dir = writer.dir().to_path_buf();
    let mut writer = Some(writer);
    let mut log = LossLog { name: name.clone(), spell: 0, unlogged: 0, logged_at: None };
    while let Ok(cmd) = rx.recv() {
        match cmd {
            ArchiveCmd::Episode { mut steps, actor, pid, origin } => {
                let bytes = steps.bytes() as u64;
                let r = append(&mut writer, &dir, &steps, pid, origin, sync);
                let a = &shared.archive;
                match r {
                    Ok((episodes, total)) => {
                        a.episodes.store(episodes, Ordering::Release);
                        a.steps.store(total, Ordering::Release);
                        a.recovered();
                        log.archived();
                    }
                    Err(e) => {
                        log.lost(&e);
                        a.fail(actor, e);
                    }
                }
                a.backlog.fetch_sub(bytes, Ordering::AcqRel);
                a.done.fetch_add(1, Ordering::AcqRel);
                steps.clear();
                let _ = back.try_send(steps);
            }
            ArchiveCmd::Seal { reply } => {
                let w = match writer.take() {
                    Some(w) => Ok(w),
                    None => ArchiveWriter::reopen(&dir, WriterOptions::new(sync))
                        .map(|(w, _)| w)
                        .map_err(|e| format!("cannot reopen the archive: {e}")),
                };
                let r = w.and_then(|w| w.seal().map_err(|e| e.to_string()));
                let _ = reply.send(r);
                return;
            }
        }
    }
    // Dropped without a seal (the daemon is going down hard): the archive
    // stays unsealed and the next start recovers it.
}

/// Appends one episode; returns the archive's committed (episodes, steps).
/// After an I/O error the writer is reopened (recovery settles whether the
/// episode was committed) and the append tried once more; a writer that
/// could not be reopened is reopened at the next episode, so that the
/// archive takes episodes again once the disk has room.
fn append(
    writer: &mut Option<ArchiveWriter>,
    dir: &std::path::Path,
    steps: &StepBuf,
    pid: u32,
    origin: u64,
    sync: bool,
) -> Result<(u64, u64), String> {
    let before = match writer.as_mut() {
        Some(archive) => match archive.append_episode_from(&steps.as_steps(), pid, origin) {
            Ok(_) => return Ok((archive.episodes(), archive.steps())),
            Err(_) => Some(archive.episodes()),
        },
        None => None,
    };
    *writer = None;
    let (mut w, _) = ArchiveWriter::reopen(dir, WriterOptions::new(sync))
        .map_err(|e| format!("cannot reopen the archive: {e}"))?;
    let r = if before.is_some_and(|b| w.episodes() > b) {
        Ok(())
    } else {
        w.append_episode_from(&steps.as_steps(), pid, origin).map(|_| ())
    };
    let counts = (w.episodes(), w.steps());
    *writer = Some(w);
    r.map(|_| counts).map_err(|e| e.to_string())
}
