//! The online ring: a fixed-capacity FIFO of the current experiment's steps
//! in a shared-memory file (owner-only, under /dev/shm), columnar like the
//! archive. One writer appends; any number of readers, in any process,
//! sample concurrently without locks.
//!
//! Steps are numbered globally (0, 1, 2, ... over the ring's life); step g
//! lives in slot g % capacity. Each slot's metadata links it to the previous
//! and next step of its episode, so episodes from many actors may
//! interleave. The writer announces a slot before overwriting it
//! (`reserved`) and publishes it after (`committed`); a reader copies what
//! it needs, then checks that none of the steps it read was reserved for
//! overwriting meanwhile, and redraws if one was (the seqlock pattern).

use crate::batch::ItemKind;
use crate::le::{put_u32, put_u64, u32_at, u64_at};
use crate::racy;
use crate::schema::{Schema, FLAG_FIRST, FLAG_LAST, FLAG_TERMINAL};
use crate::steps::Steps;
use memmap2::{MmapOptions, MmapRaw};
use std::collections::HashMap;
use std::fs::OpenOptions;
use std::os::unix::fs::{OpenOptionsExt, PermissionsExt};
use std::os::unix::io::AsRawFd;
use std::path::{Path, PathBuf};
use std::sync::atomic::{fence, AtomicU32, AtomicU64, Ordering};
use thiserror::Error;

#[cfg(not(target_endian = "little"))]
compile_error!("raed's shared-memory and file formats are little-endian");

pub const RING_MAGIC: [u8; 8] = *b"RAEDRNG\0";
pub const RING_VERSION: u32 = 1;
/// Written last into the `ready` word once the header is complete.
const READY: u32 = 0x5245_4459;
/// "No step" in a link.
pub(crate) const NONE: u64 = u64::MAX;

// Header fields, each after the previous.
const H_MAGIC: usize = 0;
const H_VERSION: usize = H_MAGIC + 8;
const H_READY: usize = H_VERSION + 4;
const H_CAPACITY: usize = H_READY + 4;
const H_TOTAL: usize = H_CAPACITY + 8;
const H_SCHEMA_LEN: usize = H_TOTAL + 8;
const H_WRITER_PID: usize = H_SCHEMA_LEN + 4;
/// The two cursors, each on its own cache line.
const H_RESERVED: usize = 64;
const H_COMMITTED: usize = H_RESERVED + 64;
const H_SCHEMA: usize = H_COMMITTED + 64;
const PAGE: usize = 4096;

#[derive(Debug, Error)]
#[non_exhaustive]
pub enum RingError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(
        "{path}: not enough shared memory for the ring: it needs {needed} bytes, {available} \
        are free"
    )]
    NoSpace { path: PathBuf, needed: u64, available: u64 },
    #[error("{path}: not a usable raed ring: {what}")]
    Invalid { path: PathBuf, what: String },
    #[error("rejected chunk: {what}")]
    BadChunk { what: String },
    #[error("rejected chunk: {0}")]
    BadSteps(#[from] crate::steps::StepsError),
    #[error(transparent)]
    Schema(#[from] crate::schema::SchemaError),
}

/// Why a ring of a schema and capacity has no layout.
#[derive(Debug, Error, PartialEq, Eq)]
#[non_exhaustive]
pub enum LayoutError {
    #[error("capacity must be at least 1")]
    ZeroCapacity,
    #[error("a ring of {capacity} steps is larger than this machine can address")]
    TooLarge { capacity: u64 },
    #[error("a schema of {bytes} bytes is too large for a ring header")]
    SchemaTooLarge { bytes: usize },
}

/// Per-slot metadata. Every word is atomic: the writer may update a
/// committed slot (its `next` link, or `flags` when an episode is cut).
#[repr(C)]
pub(crate) struct SlotMeta {
    /// Global step number the slot holds.
    pub step: AtomicU64,
    /// Previous step of the episode, or [`NONE`].
    pub prev: AtomicU64,
    /// Next step of the episode, or [`NONE`] while not yet written.
    pub next: AtomicU64,
    pub flags: AtomicU32,
    /// Index of the step within its episode.
    pub pos: AtomicU32,
}
const META_LEN: usize = std::mem::size_of::<SlotMeta>();
const _: () = assert!(META_LEN == 32);

/// Where everything lives in the ring file; a pure function of the schema
/// and the capacity, so readers recompute it.
#[derive(Clone, Debug)]
pub(crate) struct RingLayout {
    pub capacity: u64,
    pub meta_offset: usize,
    /// Offsets of the data columns (every schema column but `flags`, whose
    /// bits live in the slot metadata).
    pub column_offsets: Vec<usize>,
    pub strides: Vec<usize>,
    pub total_len: usize,
}

fn round_up(x: usize, a: usize) -> Option<usize> {
    x.div_ceil(a).checked_mul(a)
}

impl RingLayout {
    pub fn new(
        schema: &Schema,
        capacity: u64,
        schema_json_len: usize,
    ) -> Result<RingLayout, LayoutError> {
        if capacity == 0 {
            return Err(LayoutError::ZeroCapacity);
        }
        let too_large = || LayoutError::TooLarge { capacity };
        let cap = usize::try_from(capacity).map_err(|_| too_large())?;
        let header_len = round_up(
            H_SCHEMA
                .checked_add(schema_json_len)
                .ok_or(LayoutError::SchemaTooLarge { bytes: schema_json_len })?,
            PAGE,
        )
        .ok_or(LayoutError::SchemaTooLarge { bytes: schema_json_len })?;
        let meta_offset = header_len;
        let mut off = round_up(
            meta_offset
                .checked_add(cap.checked_mul(META_LEN).ok_or_else(too_large)?)
                .ok_or_else(too_large)?,
            PAGE,
        )
        .ok_or_else(too_large)?;
        let cols = schema.columns();
        let mut column_offsets = Vec::new();
        let mut strides = Vec::new();
        for f in &cols[..cols.len() - 1] {
            column_offsets.push(off);
            strides.push(f.stride());
            let bytes = cap.checked_mul(f.stride()).ok_or_else(too_large)?;
            off = round_up(off.checked_add(bytes).ok_or_else(too_large)?, PAGE)
                .ok_or_else(too_large)?;
        }
        Ok(RingLayout { capacity, meta_offset, column_offsets, strides, total_len: off })
    }
}

/// Shared read access to a mapped ring: the cursors, slot metadata and
/// column data. Both the writer and readers use it.
struct RingView {
    /// Raw pointer to the mapping (writable for the writer); no Rust
    /// reference ever spans memory another process writes.
    base: *mut u8,
    layout: RingLayout,
}

// SAFETY: the view points into a shared mapping owned by the RingWriter or
// RingReader that holds it; all concurrent accesses go through atomics or
// through copies validated afterwards.
unsafe impl Send for RingView {}
// SAFETY: as for Send: shared accesses are atomics or validated copies.
unsafe impl Sync for RingView {}

impl RingView {
    fn atomic_u64(&self, off: usize) -> &AtomicU64 {
        // SAFETY: `off` is a fixed, 8-aligned header offset inside the
        // mapping (page-aligned base); AtomicU64 has u64's layout.
        unsafe { &*(self.base.add(off) as *const AtomicU64) }
    }

    fn meta(&self, step: u64) -> &SlotMeta {
        let slot = (step % self.layout.capacity) as usize;
        // SAFETY: slot < capacity, so the 32-byte record lies inside the
        // meta array; the array starts page-aligned and META_LEN is a
        // multiple of 8, so every field is aligned.
        unsafe { &*(self.base.add(self.layout.meta_offset + slot * META_LEN) as *const SlotMeta) }
    }

    /// Pointer to `stride` bytes of data column `col` for `step`.
    fn data(&self, col: usize, step: u64) -> *const u8 {
        let slot = (step % self.layout.capacity) as usize;
        // SAFETY: slot < capacity and col < columns: inside the mapping.
        unsafe { self.base.add(self.layout.column_offsets[col] + slot * self.layout.strides[col]) }
    }

    fn reserved(&self) -> u64 {
        self.atomic_u64(H_RESERVED).load(Ordering::Acquire)
    }

    fn committed(&self) -> u64 {
        self.atomic_u64(H_COMMITTED).load(Ordering::Acquire)
    }
}

/// The single writer of a ring.
pub struct RingWriter {
    /// Keeps the mapping alive; all access goes through `view`.
    _map: MmapRaw,
    view: RingView,
    path: PathBuf,
    schema: Schema,
    /// Open episodes: key -> last step written.
    open: HashMap<u64, u64>,
    head: u64,
    remove_on_drop: bool,
}

fn shm_available(dir: &Path) -> Option<u64> {
    let c = std::ffi::CString::new(dir.as_os_str().as_encoded_bytes()).ok()?;
    // SAFETY: statvfs is plain C data (integers): all zeros is a valid value.
    let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
    // SAFETY: `c` is a valid C string and `st` a valid out-pointer.
    let rc = unsafe { libc::statvfs(c.as_ptr(), &mut st) };
    (rc == 0).then(|| st.f_bavail as u64 * st.f_frsize as u64)
}

impl RingWriter {
    /// Creates a ring file at `path` (e.g. `/dev/shm/raed-<experiment>`),
    /// owner read/write only. The whole size is allocated up front, so a
    /// full /dev/shm is an error now rather than a SIGBUS later.
    pub fn create(path: &Path, schema: &Schema, capacity: u64) -> Result<RingWriter, RingError> {
        schema.validate()?;
        let json = serde_json::to_vec(schema)
            .map_err(|e| RingError::Invalid { path: path.into(), what: e.to_string() })?;
        let layout = RingLayout::new(schema, capacity, json.len())
            .map_err(|e| RingError::Invalid { path: path.into(), what: e.to_string() })?;
        let io = |e| RingError::Io { path: path.into(), source: e };
        if let Some(avail) = path.parent().and_then(shm_available) {
            if avail < layout.total_len as u64 {
                return Err(RingError::NoSpace {
                    path: path.into(),
                    needed: layout.total_len as u64,
                    available: avail,
                });
            }
        }
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .create_new(true)
            .mode(0o600)
            .open(path)
            .map_err(io)?;
        let cleanup = |e: RingError| {
            let _ = std::fs::remove_file(path);
            e
        };
        file.set_permissions(std::fs::Permissions::from_mode(0o600))
            .map_err(io)
            .map_err(cleanup)?;
        // SAFETY: valid fd; offsets in range.
        let rc =
            unsafe { libc::posix_fallocate(file.as_raw_fd(), 0, layout.total_len as libc::off_t) };
        if rc != 0 {
            let e = if rc == libc::ENOSPC {
                RingError::NoSpace {
                    path: path.into(),
                    needed: layout.total_len as u64,
                    available: path.parent().and_then(shm_available).unwrap_or(0),
                }
            } else {
                io(std::io::Error::from_raw_os_error(rc))
            };
            return Err(cleanup(e));
        }
        // SAFETY: we created the file and are its only writer; readers map
        // it read-only and access shared words atomically.
        let map = MmapRaw::map_raw(&file).map_err(io).map_err(cleanup)?;
        {
            let mut b = vec![0u8; H_SCHEMA + json.len()];
            b[H_MAGIC..H_MAGIC + 8].copy_from_slice(&RING_MAGIC);
            put_u32(&mut b, H_VERSION, RING_VERSION);
            put_u64(&mut b, H_CAPACITY, capacity);
            put_u64(&mut b, H_TOTAL, layout.total_len as u64);
            put_u32(&mut b, H_SCHEMA_LEN, json.len() as u32);
            put_u32(&mut b, H_WRITER_PID, std::process::id());
            b[H_SCHEMA..].copy_from_slice(&json);
            // SAFETY: the header lies inside the fresh mapping; no reader
            // looks before the ready word is set below.
            unsafe { std::ptr::copy_nonoverlapping(b.as_ptr(), map.as_mut_ptr(), b.len()) };
        }
        let view = RingView { base: map.as_mut_ptr(), layout };
        for g in 0..capacity {
            let m = view.meta(g);
            m.step.store(NONE, Ordering::Relaxed);
            m.next.store(NONE, Ordering::Relaxed);
            m.prev.store(NONE, Ordering::Relaxed);
        }
        // The ready word last: readers check it.
        fence(Ordering::Release);
        // SAFETY: H_READY is 4-aligned inside the header.
        unsafe { &*(map.as_mut_ptr().add(H_READY) as *const AtomicU32) }
            .store(READY, Ordering::Release);
        Ok(RingWriter {
            _map: map,
            view,
            path: path.to_path_buf(),
            schema: schema.clone(),
            open: HashMap::new(),
            head: 0,
            remove_on_drop: true,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
    pub fn schema(&self) -> &Schema {
        &self.schema
    }
    pub fn capacity(&self) -> u64 {
        self.view.layout.capacity
    }
    /// Steps ever appended.
    pub fn committed(&self) -> u64 {
        self.head
    }
    /// Keep the file when the writer is dropped (default: remove it).
    pub fn keep_file(&mut self, keep: bool) {
        self.remove_on_drop = !keep;
    }
    /// Episodes begun and not yet ended.
    pub fn open_episodes(&self) -> usize {
        self.open.len()
    }

    /// Appends consecutive steps of one episode (`episode` is a key unique
    /// to it, e.g. actor and episode number). The chunk is checked whole
    /// before anything is written: sizes, flags (a new episode starts with
    /// `is_first`; only its final step may be `is_last`) and finite rewards
    /// and discounts in [0, 1]. A rejected chunk leaves the ring untouched.
    pub fn append(&mut self, episode: u64, steps: &Steps<'_>) -> Result<(), RingError> {
        let bad = |what: String| RingError::BadChunk { what };
        steps.check(&self.schema)?;
        let n = steps.len;
        if n as u64 > self.capacity() {
            return Err(bad(format!("{n} steps exceed the ring's capacity {}", self.capacity())));
        }
        let ncols = steps.columns.len();
        let flags = steps.columns[ncols - 1];
        let mut is_open = self.open.contains_key(&episode);
        for (i, &f) in flags.iter().enumerate() {
            if f & !(FLAG_FIRST | FLAG_LAST | FLAG_TERMINAL) != 0 {
                return Err(bad(format!("step {i}: unknown flag bits {f:#04b}")));
            }
            if (f & FLAG_FIRST != 0) == is_open {
                return Err(bad(if is_open {
                    format!("step {i}: is_first inside episode {episode}")
                } else {
                    format!("step {i}: episode {episode} is not open and the step is not is_first")
                }));
            }
            if f & FLAG_TERMINAL != 0 && f & FLAG_LAST == 0 {
                return Err(bad(format!("step {i}: is_terminal without is_last")));
            }
            is_open = f & FLAG_LAST == 0;
            if !is_open && i + 1 != n {
                return Err(bad(format!("step {i}: is_last before the end of the chunk")));
            }
        }
        for (c, what, range) in
            [(ncols - 3, "reward", f32::MIN..=f32::MAX), (ncols - 2, "discount", 0.0..=1.0)]
        {
            if let Some(i) = steps.columns[c]
                .chunks_exact(4)
                .position(|b| !range.contains(&f32::from_le_bytes([b[0], b[1], b[2], b[3]])))
            {
                return Err(bad(format!(
                    "element {i} of the {what} is not {}",
                    if what == "discount" { "in [0, 1]" } else { "finite" }
                )));
            }
        }
        let data_cols = &steps.columns[..ncols - 1];
        let reserved = self.view.atomic_u64(H_RESERVED);
        let committed = self.view.atomic_u64(H_COMMITTED);
        let base = self.view.base;
        for (i, &f) in flags.iter().enumerate() {
            let g = self.head;
            // Announce the overwrite of slot g % cap before touching it.
            reserved.store(g + 1, Ordering::Relaxed);
            fence(Ordering::Release);
            let slot = (g % self.capacity()) as usize;
            for (c, data) in data_cols.iter().enumerate() {
                let s = self.view.layout.strides[c];
                let dst = self.view.layout.column_offsets[c] + slot * s;
                // SAFETY: dst..dst+s lies inside the column of the mapping
                // (slot < capacity), whose pages hold the words around it;
                // `data` holds n*s private bytes (checked). This thread is
                // the ring's only writer. Readers may be copying this slot
                // now: `reserved` was stored (and fenced) first, so each of
                // them finds its copy torn and redraws; both sides copy
                // through `racy`, so the race is one of atomics.
                unsafe { racy::store(base.add(dst), data.as_ptr().add(i * s), s) };
            }
            let prev = if f & FLAG_FIRST != 0 {
                NONE
            } else {
                self.open.get(&episode).copied().unwrap_or(NONE)
            };
            let live = prev != NONE && prev + self.capacity() > g;
            let pos = if live {
                self.view.meta(prev).pos.load(Ordering::Relaxed).wrapping_add(1)
            } else {
                0
            };
            let m = self.view.meta(g);
            m.step.store(g, Ordering::Relaxed);
            m.prev.store(prev, Ordering::Relaxed);
            m.next.store(NONE, Ordering::Relaxed);
            m.flags.store(u32::from(f), Ordering::Relaxed);
            m.pos.store(pos, Ordering::Relaxed);
            // Link the previous step to this one (if its slot still holds it).
            if live {
                self.view.meta(prev).next.store(g, Ordering::Release);
            }
            if f & FLAG_LAST != 0 {
                self.open.remove(&episode);
            } else {
                self.open.insert(episode, g);
            }
            self.head = g + 1;
            committed.store(self.head, Ordering::Release);
        }
        Ok(())
    }

    /// Ends an open episode as truncated (its actor died or stopped): its
    /// last written step becomes `is_last` (not terminal), so the step is
    /// bootstrapped from. Returns false when the episode is not open.
    pub fn truncate_episode(&mut self, episode: u64) -> bool {
        self.end_episode(episode, false)
    }

    /// Ends an open episode at its last written step: `is_last`, and
    /// `is_terminal` if `terminal`. Returns false when it is not open.
    pub fn end_episode(&mut self, episode: u64, terminal: bool) -> bool {
        match self.open.remove(&episode) {
            Some(last) => {
                if last + self.capacity() > self.head {
                    let f = FLAG_LAST | if terminal { FLAG_TERMINAL } else { 0 };
                    self.view.meta(last).flags.fetch_or(u32::from(f), Ordering::Release);
                }
                true
            }
            None => false,
        }
    }

    /// Whether an episode is open (begun, not ended).
    pub fn is_open(&self, episode: u64) -> bool {
        self.open.contains_key(&episode)
    }

    /// Bytes of shared memory the ring holds.
    pub fn shm_bytes(&self) -> u64 {
        self.view.layout.total_len as u64
    }
}

impl Drop for RingWriter {
    fn drop(&mut self) {
        if self.remove_on_drop {
            let _ = std::fs::remove_file(&self.path);
        }
    }
}

/// A reader of a ring, in any process.
pub struct RingReader {
    _map: MmapRaw,
    view: RingView,
    path: PathBuf,
    schema: Schema,
}

impl RingReader {
    /// Opens a ring file read-only, checking its header.
    pub fn open(path: &Path) -> Result<RingReader, RingError> {
        let inval = |what: String| RingError::Invalid { path: path.into(), what };
        let ioerr = |e| RingError::Io { path: path.into(), source: e };
        let file = OpenOptions::new()
            .read(true)
            .custom_flags(libc::O_NONBLOCK)
            .open(path)
            .map_err(ioerr)?;
        let md = file.metadata().map_err(ioerr)?;
        if !md.is_file() {
            return Err(inval("not a regular file".into()));
        }
        // Owner-only: a ring another user could plant or resize is refused.
        // SAFETY: geteuid has no preconditions.
        let me = unsafe { libc::geteuid() };
        if std::os::unix::fs::MetadataExt::uid(&md) != me || md.permissions().mode() & 0o077 != 0 {
            return Err(inval(format!(
                "must be owned by uid {me} and private to it (mode {:o})",
                md.permissions().mode() & 0o777
            )));
        }
        let len = md.len();
        if len < PAGE as u64 {
            return Err(inval(format!("file is {len} bytes, shorter than a ring header")));
        }
        // SAFETY: the ring file is fully allocated at creation and never
        // shrinks while its writer lives; shared words are read atomically
        // and data copies are validated after the fact.
        let map = MmapOptions::new().map_raw_read_only(&file).map_err(ioerr)?;
        let base = map.as_ptr() as *mut u8;
        let copy = |off: usize, n: usize| -> Vec<u8> {
            let mut v = vec![0u8; n];
            // SAFETY: callers keep off + n within the mapping (checked),
            // in the header's fixed part, written once before `ready`.
            unsafe { std::ptr::copy_nonoverlapping(base.add(off), v.as_mut_ptr(), n) };
            v
        };
        // The fixed fields only: the cursors after them are the writer's
        // live words, read atomically.
        let b = copy(0, H_RESERVED);
        if b[H_MAGIC..H_MAGIC + 8] != RING_MAGIC {
            return Err(inval("bad magic".into()));
        }
        // SAFETY: 4-aligned offset inside the first page.
        let ready = unsafe { &*(base.add(H_READY) as *const AtomicU32) }.load(Ordering::Acquire);
        if ready != READY {
            return Err(inval("the ring is not initialised (yet)".into()));
        }
        let version = u32_at(&b, H_VERSION);
        if version != RING_VERSION {
            return Err(inval(format!("ring version {version}, this build reads {RING_VERSION}")));
        }
        let capacity = u64_at(&b, H_CAPACITY);
        let total = u64_at(&b, H_TOTAL);
        let slen = u32_at(&b, H_SCHEMA_LEN) as usize;
        if (H_SCHEMA + slen) as u64 > len {
            return Err(inval("schema length out of range".into()));
        }
        let json = copy(H_SCHEMA, slen);
        let schema: Schema = serde_json::from_slice(&json)
            .map_err(|e| inval(format!("schema does not parse: {e}")))?;
        schema.validate()?;
        let layout = RingLayout::new(&schema, capacity, slen).map_err(|e| inval(e.to_string()))?;
        if layout.total_len as u64 != total || total > len {
            return Err(inval(format!(
                "ring is {len} bytes; its header says {total}, its layout needs {}",
                layout.total_len
            )));
        }
        let view = RingView { base, layout };
        Ok(RingReader { _map: map, view, path: path.to_path_buf(), schema })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
    pub fn schema(&self) -> &Schema {
        &self.schema
    }
    pub fn capacity(&self) -> u64 {
        self.view.layout.capacity
    }
    /// Steps ever committed.
    pub fn committed(&self) -> u64 {
        self.view.committed()
    }
    /// Steps currently held: `min(committed, capacity)`.
    pub fn len(&self) -> u64 {
        self.committed().min(self.capacity())
    }
    pub fn is_empty(&self) -> bool {
        self.committed() == 0
    }

    pub(crate) fn reserved(&self) -> u64 {
        self.view.reserved()
    }
    pub(crate) fn meta(&self, step: u64) -> &SlotMeta {
        self.view.meta(step)
    }
    pub(crate) fn data_ptr(&self, col: usize, step: u64) -> *const u8 {
        self.view.data(col, step)
    }
    pub(crate) fn strides(&self) -> &[usize] {
        &self.view.layout.strides
    }

    /// Prefetches the metadata of steps `t..=t+h` (contiguous slots: the
    /// common case of a chunk written by one actor).
    pub(crate) fn prefetch_meta(&self, t: u64, h: u64) {
        for k in 0..=h {
            crate::prefetch::prefetch(
                self.view.meta(t.wrapping_add(k)) as *const SlotMeta as *const u8
            );
        }
    }

    /// The cursors `(reserved, committed)`, checked for sanity. The writer
    /// stores `reserved = g + 1` before `committed = g + 1`, so loading
    /// `reserved` first gives `committed + 1 >= reserved`; a ring that
    /// breaks that, or claims 2^62 steps, is corrupt or foreign.
    pub(crate) fn cursors(&self) -> Result<(u64, u64), RingError> {
        let r = self.reserved();
        let c = self.committed();
        if c.saturating_add(1) < r || c > 1 << 62 {
            return Err(RingError::Invalid {
                path: self.path.clone(),
                what: format!("cursors reserved {r}, committed {c} are inconsistent"),
            });
        }
        Ok((r, c))
    }

    /// True when every step in `lo..` is still intact: none has been
    /// reserved for overwriting. Call after copying, behind an acquire
    /// fence.
    pub(crate) fn intact_from(&self, lo: u64) -> bool {
        fence(Ordering::Acquire);
        self.view.reserved() <= lo.saturating_add(self.capacity())
    }
}

// ---- Walking the slot links: what an item starting at a step reads.

/// One item, resolved: the steps it reads.
pub(crate) struct Resolved {
    /// Steps of the N-step window actually used (`chain[..history]` holds
    /// the frames before `t`, oldest first, clamped; then `t` and the
    /// following steps).
    pub(crate) n_eff: usize,
    pub(crate) terminal: bool,
}

/// Resolves an item starting at ring step `t`, following the episode links;
/// None when `t` starts no complete item (yet), or its history is gone.
pub(crate) fn resolve_ring(
    ring: &RingReader,
    kind: &ItemKind,
    history: usize,
    lo: u64,
    t: u64,
    chain: &mut Vec<u64>,
) -> Option<Resolved> {
    match ring_item(ring, kind, history, lo, t, chain) {
        RingItem::Ready(r) => Some(r),
        RingItem::NotYet | RingItem::Never => None,
    }
}

/// What a committed ring step `t` starts.
pub(crate) enum RingItem {
    /// A complete item.
    Ready(Resolved),
    /// An item whose window is not written yet.
    NotYet,
    /// No item, ever: it ends its episode, its window crosses an episode's
    /// end, or its history (or the step itself) was overwritten.
    Never,
}

/// Classifies the item starting at ring step `t` (see [`RingItem`]),
/// filling `chain` when it is ready.
pub(crate) fn ring_item(
    ring: &RingReader,
    kind: &ItemKind,
    history: usize,
    lo: u64,
    t: u64,
    chain: &mut Vec<u64>,
) -> RingItem {
    use RingItem::{Never, NotYet, Ready};
    chain.clear();
    let meta = |s: u64| ring.meta(s);
    if meta(t).step.load(Ordering::Acquire) != t {
        return Never;
    }
    let mut cur = t;
    for _ in 0..history {
        let m = meta(cur);
        let prev = m.prev.load(Ordering::Acquire);
        if m.flags.load(Ordering::Acquire) as u8 & FLAG_FIRST == 0 {
            if prev == NONE || prev < lo {
                return Never;
            }
            cur = prev;
        }
        chain.push(cur);
    }
    chain.reverse();
    chain.push(t);
    let steps = match *kind {
        ItemKind::NStep { n, .. } => n as usize,
        ItemKind::Sequence { len } => len as usize - 1,
    };
    let is_nstep = matches!(kind, ItemKind::NStep { .. });
    if is_nstep && meta(t).flags.load(Ordering::Acquire) as u8 & FLAG_LAST != 0 {
        return Never;
    }
    let mut s = t;
    for k in 1..=steps {
        if !is_nstep && meta(s).flags.load(Ordering::Acquire) as u8 & FLAG_LAST != 0 {
            return Never;
        }
        let next = meta(s).next.load(Ordering::Acquire);
        if next == NONE {
            return NotYet;
        }
        s = next;
        chain.push(s);
        let f = meta(s).flags.load(Ordering::Acquire) as u8;
        if is_nstep && f & FLAG_LAST != 0 {
            return Ready(Resolved { n_eff: k, terminal: f & FLAG_TERMINAL != 0 });
        }
    }
    // The window's final step must be known not to end its episode (a
    // later step exists); until then it might still turn out terminal,
    // which would change the discount (or the flags of a sequence).
    if meta(s).next.load(Ordering::Acquire) == NONE
        && meta(s).flags.load(Ordering::Acquire) as u8 & FLAG_LAST == 0
    {
        return NotYet;
    }
    Ready(Resolved { n_eff: steps.max(1), terminal: false })
}

impl RingReader {
    /// The flags of ring step `step`'s slot.
    pub(crate) fn flags_at(&self, step: u64) -> u8 {
        self.meta(step).flags.load(Ordering::Acquire) as u8
    }
    /// Whether `step`'s slot still holds that step.
    pub(crate) fn holds(&self, step: u64) -> bool {
        self.meta(step).step.load(Ordering::Acquire) == step
    }
}
