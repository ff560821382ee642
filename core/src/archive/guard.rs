//! Surviving a mapped archive file cut short under its reader.
//!
//! An archive is mapped read-only and promised never to change (sealed
//! files, and committed prefixes). But another process can still truncate
//! a file (a user, a full-disk cleanup, damage): reading a mapped page past
//! the new end raises SIGBUS, which would kill the daemon and every
//! experiment on it.
//!
//! Each archive mapping is registered here, lock-free (a fixed table of
//! address ranges). [`install`] sets a SIGBUS handler. When the faulting
//! address lies in a registered mapping, the handler maps one zero page
//! over the faulting page (so the read completes, with zeros), counts the
//! fault against the mapping, and bumps the process's fault epoch
//! ([`epoch`]). A reader that sees the epoch move asks its archives
//! [`crate::archive::Archive::faulted`] and treats a faulted one as damaged:
//! its zeros are never served as data. Any other SIGBUS (a full /dev/shm
//! under a ring, a hardware error) goes to the previous action, as
//! before.
//!
//! The cost on the read path is nothing: no check per access, one atomic
//! load per batch.

use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};

/// Mappings that can be guarded at once (more are mapped unguarded).
const SLOTS: usize = 1 << 16;

/// `start` while a slot is being filled.
const FILLING: usize = 1;

struct Slot {
    /// The mapping's first byte (0: free).
    start: AtomicUsize,
    /// One past its last byte.
    end: AtomicUsize,
    faults: AtomicU64,
}

#[allow(clippy::declare_interior_mutable_const)]
const FREE: Slot =
    Slot { start: AtomicUsize::new(0), end: AtomicUsize::new(0), faults: AtomicU64::new(0) };

static TABLE: [Slot; SLOTS] = [FREE; SLOTS];
/// Where the next registration starts looking for a free slot.
static HINT: AtomicUsize = AtomicUsize::new(0);
static EPOCH: AtomicU64 = AtomicU64::new(0);
static PAGE: AtomicUsize = AtomicUsize::new(4096);

/// A registered mapping; unregisters on drop (before the mapping goes:
/// hold it in a field declared before the mapping's).
#[derive(Debug)]
pub(crate) struct Guard {
    slot: Option<usize>,
}

impl Guard {
    /// Registers `len` bytes at `start` (a mapping's).
    pub(crate) fn register(start: *const u8, len: usize) -> Guard {
        let (start, end) = (start as usize, start as usize + len);
        if start <= FILLING || len == 0 {
            return Guard { slot: None };
        }
        let from = HINT.load(Ordering::Relaxed);
        for k in 0..SLOTS {
            let i = (from + k) % SLOTS;
            let s = &TABLE[i];
            if s.start.compare_exchange(0, FILLING, Ordering::AcqRel, Ordering::Relaxed).is_ok() {
                s.faults.store(0, Ordering::Relaxed);
                s.end.store(end, Ordering::Relaxed);
                s.start.store(start, Ordering::Release);
                HINT.store(i + 1, Ordering::Relaxed);
                return Guard { slot: Some(i) };
            }
        }
        Guard { slot: None }
    }

    /// Reads of this mapping that faulted (its file was cut short).
    pub(crate) fn faults(&self) -> u64 {
        self.slot.map_or(0, |i| TABLE[i].faults.load(Ordering::Acquire))
    }
}

impl Drop for Guard {
    fn drop(&mut self) {
        if let Some(i) = self.slot {
            TABLE[i].start.store(0, Ordering::Release);
        }
    }
}

/// Faults handled in this process so far: a reader compares it before and
/// after its reads, and asks its archives only when it moved.
pub fn epoch() -> u64 {
    EPOCH.load(Ordering::Acquire)
}

/// The SIGBUS action before [`install`].
static PREVIOUS: std::sync::OnceLock<libc::sigaction> = std::sync::OnceLock::new();

/// Installs the SIGBUS handler (once per process; later calls do nothing).
/// The daemon calls it at start.
pub fn install() -> std::io::Result<()> {
    let mut result = Ok(());
    let mut fresh = false;
    PREVIOUS.get_or_init(|| {
        fresh = true;
        // SAFETY: sysconf has no preconditions.
        let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) };
        if page > 0 {
            PAGE.store(page as usize, Ordering::Relaxed);
        }
        // The action now, read (not replaced) first, so that the handler
        // can fall back on it from its first signal on.
        // SAFETY: zeroed is a valid sigaction; a null new action only reads.
        unsafe {
            let mut previous: libc::sigaction = std::mem::zeroed();
            if libc::sigaction(libc::SIGBUS, std::ptr::null(), &mut previous) != 0 {
                result = Err(std::io::Error::last_os_error());
            }
            previous
        }
    });
    if fresh && result.is_ok() {
        // SAFETY: zeroed is a valid sigaction (no handler, empty mask);
        // the handler is async-signal-safe (atomics, mmap, sigaction and
        // raise alone).
        unsafe {
            let mut action: libc::sigaction = std::mem::zeroed();
            action.sa_sigaction = on_sigbus as *const () as usize;
            action.sa_flags = libc::SA_SIGINFO | libc::SA_NODEFER;
            libc::sigemptyset(&mut action.sa_mask);
            if libc::sigaction(libc::SIGBUS, &action, std::ptr::null_mut()) != 0 {
                result = Err(std::io::Error::last_os_error());
            }
        }
    }
    result
}

extern "C" fn on_sigbus(sig: libc::c_int, info: *mut libc::siginfo_t, _ctx: *mut libc::c_void) {
    // SAFETY: the kernel hands a valid siginfo to an SA_SIGINFO handler.
    let (code, addr) = unsafe { ((*info).si_code, (*info).si_addr() as usize) };
    let page = PAGE.load(Ordering::Relaxed);
    // A fault the kernel raised (a mapped page past the file's end), not
    // a signal someone sent (`kill -BUS`, si_code <= 0: no address).
    let fault = code > 0;
    for s in TABLE.iter().filter(|_| fault) {
        let start = s.start.load(Ordering::Acquire);
        let end = s.end.load(Ordering::Acquire);
        // Read again: a slot freed and taken between the two loads would
        // pair one mapping's start with another's end.
        if start > FILLING
            && addr >= start
            && addr < end
            && s.start.load(Ordering::Acquire) == start
        {
            let at = addr & !(page - 1);
            // SAFETY: replaces one page of a read-only file mapping of
            // this process (registered, so still mapped) with a private
            // zero page; nothing else lives at that address.
            let r = unsafe {
                libc::mmap(
                    at as *mut libc::c_void,
                    page,
                    libc::PROT_READ,
                    libc::MAP_PRIVATE | libc::MAP_ANONYMOUS | libc::MAP_FIXED,
                    -1,
                    0,
                )
            };
            if r != libc::MAP_FAILED {
                s.faults.fetch_add(1, Ordering::AcqRel);
                EPOCH.fetch_add(1, Ordering::AcqRel);
                return;
            }
            break;
        }
    }
    // Not an archive's: the action before ours. A fault re-runs the
    // faulting access into it on return (the default ends the process, as
    // before); a sent signal is raised again.
    if let Some(previous) = PREVIOUS.get() {
        // SAFETY: restores an action the kernel gave us; raise is
        // async-signal-safe.
        unsafe {
            libc::sigaction(sig, previous, std::ptr::null_mut());
            if !fault {
                libc::raise(sig);
            }
        }
    }
}
