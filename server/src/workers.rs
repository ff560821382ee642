//! The sampler workers: a pool of threads that gather the items of every
//! stream's batches into their loaned responses. A batch is cut into parts
//! (disjoint item ranges, one per worker at most), so one batch uses every
//! worker and several batches in flight keep them all busy; the last part
//! to finish reports the batch done. Workers never wait on a peer: they
//! only read mapped archives and the ring and write shared memory the
//! daemon has loaned.

use crossbeam_channel::{Receiver, Sender};
use raed_client::sampler::{BatchOut, SampleError, SamplerCore, Ticket};
use std::ops::Range;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

/// A batch to gather: where it goes and what it holds.
pub struct Job {
    /// Who asked (the stream) and which of its batches this is.
    pub stream: u64,
    pub job: u64,
    pub core: Arc<SamplerCore>,
    pub ticket: Ticket,
    out: OutPtr,
    remaining: AtomicUsize,
    error: Mutex<Option<SampleError>>,
    done: Sender<Done>,
}

/// The loaned response bytes a job fills.
struct OutPtr {
    ptr: *mut u8,
    len: usize,
}

// SAFETY: the pointer is to shared memory the dispatcher keeps loaned (and
// mapped) until the job is done; parts write disjoint items of it.
unsafe impl Send for OutPtr {}
// SAFETY: as for Send: shared use writes disjoint items only.
unsafe impl Sync for OutPtr {}

/// A finished batch: the stream and job it belongs to, and whether every
/// part succeeded.
pub struct Done {
    pub stream: u64,
    pub job: u64,
    pub result: Result<(), SampleError>,
}

struct Part {
    job: Arc<Job>,
    items: Range<usize>,
}

/// The pool. Dropping it lets the workers finish what is queued and stop.
pub struct Workers {
    tx: Option<Sender<Part>>,
    threads: Vec<JoinHandle<()>>,
    n: usize,
}

/// Items below which a batch is not cut further (cache lines of adjacent
/// items would be shared between workers for no gain).
const MIN_PART: usize = 16;

impl Workers {
    pub fn spawn(n: usize) -> std::io::Result<Workers> {
        let (tx, rx) = crossbeam_channel::unbounded::<Part>();
        let mut threads = Vec::with_capacity(n);
        for k in 0..n {
            let rx: Receiver<Part> = rx.clone();
            threads.push(
                std::thread::Builder::new()
                    .name(format!("raed-sampler-{k}"))
                    .spawn(move || work(rx))?,
            );
        }
        Ok(Workers { tx: Some(tx), threads, n })
    }

    pub fn count(&self) -> usize {
        self.n
    }

    /// Queues the batch of `ticket`, to be gathered into `len` bytes at
    /// `out`; `done` hears when it is.
    ///
    /// # Safety
    /// `out..out + len` must stay writable, mapped and touched by nothing
    /// else until `done` has received this job's [`Done`].
    #[allow(clippy::too_many_arguments)]
    pub unsafe fn submit(
        &self,
        stream: u64,
        job: u64,
        core: Arc<SamplerCore>,
        ticket: Ticket,
        out: *mut u8,
        len: usize,
        done: Sender<Done>,
    ) {
        let b = ticket.items();
        let parts = self.n.min(b.div_ceil(MIN_PART)).max(1);
        // Part boundaries on multiples of 8 items.
        let per = b.div_ceil(parts).next_multiple_of(8).max(1);
        let ranges: Vec<Range<usize>> = (0..b).step_by(per).map(|a| a..(a + per).min(b)).collect();
        let job = Arc::new(Job {
            stream,
            job,
            core,
            ticket,
            out: OutPtr { ptr: out, len },
            remaining: AtomicUsize::new(ranges.len().max(1)),
            error: Mutex::new(None),
            done,
        });
        if ranges.is_empty() {
            finish(&job);
            return;
        }
        for items in ranges {
            let part = Part { job: job.clone(), items };
            let part = match &self.tx {
                Some(tx) => match tx.send(part) {
                    Ok(()) => continue,
                    Err(e) => e.into_inner(),
                },
                None => part,
            };
            // No workers left: gather here, so the batch still completes.
            gather(part);
        }
    }
}

impl Drop for Workers {
    fn drop(&mut self) {
        self.tx = None;
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

fn work(rx: Receiver<Part>) {
    while let Ok(part) = rx.recv() {
        gather(part);
    }
}

fn gather(part: Part) {
    let job = &part.job;
    if !part.items.is_empty() {
        // SAFETY: `submit`'s caller keeps the bytes loaned and mapped until
        // the job is done, which is after this part; parts are disjoint.
        let out = unsafe { BatchOut::from_raw(job.out.ptr, job.out.len) };
        // SAFETY: the parts of a job are disjoint item ranges.
        let filled = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| unsafe {
            job.core.fill(&job.ticket, part.items.clone(), &out)
        }));
        // A panic (a bug) fails this batch instead of leaving it in flight
        // forever (its stream would wait for it, and so would a shutdown).
        let r = filled.unwrap_or_else(|_| {
            Err(SampleError::Config("a sampler worker panicked while gathering this batch".into()))
        });
        if let Err(e) = r {
            let mut slot = job.error.lock().unwrap_or_else(|p| p.into_inner());
            slot.get_or_insert(e);
        }
    }
    if job.remaining.fetch_sub(1, Ordering::AcqRel) == 1 {
        finish(job);
    }
}

fn finish(job: &Job) {
    let err = job.error.lock().unwrap_or_else(|p| p.into_inner()).take();
    let _ =
        job.done.send(Done { stream: job.stream, job: job.job, result: err.map_or(Ok(()), Err) });
}
