//! The gathering half of a batch stream: [`SamplerCore`] holds what a stream
//! reads (the mapped archives, the ring, the item plan) and fills any range
//! of a batch's items from a [`Ticket`], the draw decisions a
//! [`Sampler`](crate::sampler::Sampler) made. It is immutable and `Sync`:
//! any number of threads fill disjoint item ranges of one batch, or of
//! different batches, at once.
//!
//! Every item's draws come from its own generator, seeded by the item's
//! position in its stream (offline items count the offline stream, online
//! items the online one). So a batch's bytes do not depend on how its items
//! are split among threads, nor on the order the parts run.

use crate::batch::{BatchLayout, ItemKind, ItemSpec};
use crate::prefetch::prefetch;
use crate::priority::SumTree;
use crate::racy;
use crate::ring::{resolve_ring, Resolved, RingReader};
use crate::rng::Rng;
use crate::sampler::picks::Picks;
use crate::sampler::{SampleError, SamplerConfig};
use crate::schema::{Schema, FLAG_FIRST, FLAG_LAST, FLAG_TERMINAL};
use crate::select::{EpisodeSpan, OfflineSet};
use std::marker::PhantomData;
use std::ops::Range;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

/// The draw decisions of one batch: its index and where its items sit in
/// the offline and online item streams. Items `0..offline` are offline.
#[derive(Clone, Debug, PartialEq)]
pub struct Ticket {
    /// Index of the batch in its stream.
    pub index: u64,
    pub offline: usize,
    pub online: usize,
    /// Offline items drawn by earlier batches.
    pub offline_base: u64,
    /// Online items drawn by earlier batches.
    pub online_base: u64,
    /// The items of non-uniform sides, and the IS weights (see
    /// [`Picks`]); None when both sides are uniform.
    pub picks: Option<Arc<Picks>>,
}

impl Ticket {
    pub fn items(&self) -> usize {
        self.offline + self.online
    }
}

/// A batch buffer that several threads fill at once, each its own items.
/// Item ranges map to disjoint bytes of the struct-of-arrays layout, so
/// writers of disjoint ranges never touch the same byte.
pub struct BatchOut<'a> {
    ptr: *mut u8,
    len: usize,
    _buf: PhantomData<&'a mut [u8]>,
}

// SAFETY: a BatchOut only hands out writes through `SamplerCore::fill`,
// whose callers promise disjoint item ranges (see there).
unsafe impl Send for BatchOut<'_> {}
// SAFETY: as for Send: shared use writes disjoint item ranges only.
unsafe impl Sync for BatchOut<'_> {}

impl<'a> BatchOut<'a> {
    /// A view of `buf` for filling.
    pub fn new(buf: &'a mut [u8]) -> BatchOut<'a> {
        BatchOut { ptr: buf.as_mut_ptr(), len: buf.len(), _buf: PhantomData }
    }

    /// A view of `len` bytes at `ptr`.
    ///
    /// # Safety
    /// `ptr..ptr + len` must be writable and stay valid, and untouched by
    /// anything but fills through this view, for `'a`.
    pub unsafe fn from_raw(ptr: *mut u8, len: usize) -> BatchOut<'a> {
        BatchOut { ptr, len, _buf: PhantomData }
    }

    pub fn as_ptr(&self) -> *const u8 {
        self.ptr
    }
    pub fn len(&self) -> usize {
        self.len
    }
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Checks that `dst..dst + n` lies inside the batch buffer.
    #[inline]
    fn check(&self, dst: usize, n: usize) {
        assert!(
            dst.checked_add(n).is_some_and(|end| end <= self.len),
            "write past the batch buffer"
        );
    }

    /// Copies `n` bytes from memory nobody writes meanwhile (a sealed
    /// archive's mapped column, or a local) to `dst`.
    #[inline]
    fn copy(&self, dst: usize, src: *const u8, n: usize) {
        self.check(dst, n);
        // SAFETY: `dst..dst + n` is inside the batch buffer (checked), and
        // the fill contract keeps other writers off those bytes; `src`
        // points at `n` readable bytes of a mapped column (`Columns::ptr`)
        // or of a local, never overlapping the buffer, and not written
        // while they are read.
        unsafe { std::ptr::copy_nonoverlapping(src, self.ptr.add(dst), n) };
    }

    /// Copies `n` bytes of the online ring at `src` to `dst`, while the
    /// ring's writer (the ingest thread) may be overwriting them (the
    /// seqlock pattern). A torn copy is caught after the fact
    /// (`RingReader::intact_from`, behind an acquire fence, and each
    /// slot's atomic step stamp, `RingReader::holds`) and the item
    /// redrawn, so a torn item is never served; its bytes are never read
    /// as a value before that check. The copy itself is atomic word by
    /// word on both sides (`racy`), so the race is not a data race in
    /// Rust's memory model.
    #[inline]
    fn copy_shared(&self, dst: usize, src: *const u8, n: usize) {
        self.check(dst, n);
        // SAFETY: `dst..dst + n` is inside the batch buffer (checked), kept
        // from other writers by the fill contract, and never inside the
        // ring; `src` points at `n` bytes of one of the ring's column
        // pages (`Columns::ptr`), which both the writer and readers touch
        // only through `racy`.
        unsafe { racy::load(self.ptr.add(dst), src, n) };
    }

    #[inline]
    fn put(&self, dst: usize, bytes: &[u8]) {
        self.copy(dst, bytes.as_ptr(), bytes.len());
    }
}

/// Base pointers of the columns a sampler reads, in its own column order:
/// observations, action, reward, discount.
struct Columns {
    base: Vec<*const u8>,
    stride: Vec<usize>,
    /// The ring's capacity (steps wrap), or None for an archive.
    wrap: Option<u64>,
}

impl Columns {
    #[inline]
    fn ptr(&self, col: usize, step: u64) -> *const u8 {
        let slot = match self.wrap {
            Some(c) => step % c,
            None => step,
        };
        // SAFETY: callers pass steps inside the archive's committed range
        // (runs come from checked index records) or ring steps (reduced
        // modulo the capacity): the result lies inside the mapping.
        unsafe { self.base[col].add(slot as usize * self.stride[col]) }
    }

    /// Prefetches the cache lines an item at `t` reading `h` steps ahead
    /// will touch first: small columns at t and t+h, the flags between.
    #[inline]
    fn prefetch_item(&self, t: u64, h: u64) {
        for c in 0..self.base.len() {
            let s = self.stride[c];
            let th = t.wrapping_add(h);
            prefetch(self.ptr(c, t));
            if s <= 512 {
                prefetch(self.ptr(c, th));
                if s > 64 {
                    // SAFETY: inside the same step's bytes.
                    prefetch(unsafe { self.ptr(c, t).add(s - 1) });
                    // SAFETY: as above, for step t + h.
                    prefetch(unsafe { self.ptr(c, th).add(s - 1) });
                }
            }
        }
    }

    /// Copies `n` bytes of column `col` at `step` to the batch at `dst`.
    #[inline]
    fn copy_to(&self, out: &BatchOut<'_>, dst: usize, col: usize, step: u64, n: usize) {
        match self.wrap {
            Some(_) => out.copy_shared(dst, self.ptr(col, step), n),
            None => out.copy(dst, self.ptr(col, step), n),
        }
    }

    #[inline]
    fn f32_at(&self, col: usize, step: u64, k: usize) -> f32 {
        // SAFETY: as for `ptr`; element k < the field's element count.
        let src = unsafe { self.ptr(col, step).add(4 * k) };
        match self.wrap {
            Some(_) => {
                // On the ring the writer may be overwriting it: copied as
                // in `BatchOut::copy_shared`, the value is used only once
                // the item is validated.
                // SAFETY: 4 bytes of a ring column page.
                f32::from_le_bytes(unsafe { racy::load_u32(src) })
            }
            // SAFETY: 4 readable bytes of a sealed, mapped column.
            None => unsafe { std::ptr::read_unaligned(src as *const f32) },
        }
    }
}

/// Where each output array goes and what it holds.
struct Plan {
    obs: Vec<ObsPlan>,
    action: (usize, usize),
    reward: (usize, usize),
    discount: usize,
    steps: Option<usize>,
    flags: Option<usize>,
    source: usize,
    key: usize,
    /// `weight` and `prob` (prioritized streams).
    weights: Option<(usize, usize)>,
    reward_elems: usize,
    history: usize,
    /// Steps after `t` an item reads at most (n, or the sequence length - 1).
    horizon: u64,
}

struct ObsPlan {
    col: usize,
    frames: usize,
    stride: usize,
    obs: (usize, usize),
    next: Option<(usize, usize)>,
}

/// Item starts of one offline source: `prefix[e]` items before episode e.
struct SourceItems {
    source: usize,
    prefix: Vec<u64>,
    /// Cumulative normalised weight up to and including this source.
    cum: f64,
    /// This source's normalised weight.
    share: f64,
}

/// Draws before giving up on one online item.
pub(crate) const MAX_DRAWS: u32 = 10_000;

/// How many items ahead of the one being copied a fill prefetches.
const AHEAD: usize = 12;

/// What a stream reads and how; see the module doc.
pub struct SamplerCore {
    cfg: SamplerConfig,
    layout: BatchLayout,
    plan: Plan,
    offline: Option<OfflineSet>,
    offline_cols: Vec<Columns>,
    /// The offline sources that hold items of this kind.
    item_index: Vec<SourceItems>,
    online: Option<RingReader>,
    online_cols: Option<Columns>,
    seed_offline: u64,
    seed_online: u64,
    /// Offline items per archive of the offline set.
    per_archive: Vec<AtomicU64>,
    /// Online draws rejected (not yet complete, or overwritten while read).
    online_redraws: AtomicU64,
    /// Readiness probes made (each draws from a generator of its own).
    probes: AtomicU64,
    /// Ages of the items gathered, per side (see [`AgeStats`]).
    online_ages: AgeCounters,
    offline_ages: AgeCounters,
}

/// Buckets of item ages: bucket 0 counts age 0, bucket k ≥ 1 the ages in
/// `[2^(k-1), 2^k)` env steps; the last takes everything older.
pub const AGE_BUCKETS: usize = 48;

/// The ages of the items a stream gathered, in env steps: for an online
/// item, how many steps the ring committed after the item's first step
/// when it was gathered; for an offline item, how many steps its archive
/// holds after it (its age within the experiment that made it). Counts in
/// log2 buckets ([`AGE_BUCKETS`]; only up to the last non-empty one) and the
/// exact sum, so that an interval's mean is exact and its quantiles are
/// known to a factor of 2.
#[derive(Clone, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct AgeStats {
    pub buckets: Vec<u64>,
    pub sum: u64,
}

impl AgeStats {
    /// The bucket an age falls in.
    pub fn bucket(age: u64) -> usize {
        ((64 - age.leading_zeros()) as usize).min(AGE_BUCKETS - 1)
    }
    /// The largest age of bucket `k` (`u64::MAX` for the last).
    pub fn upper(k: usize) -> u64 {
        match k {
            0 => 0,
            k if k >= AGE_BUCKETS - 1 => u64::MAX,
            k => (1u64 << k) - 1,
        }
    }
    pub fn count(&self) -> u64 {
        self.buckets.iter().sum()
    }
    /// What was gathered since `before` (an earlier reading of the same
    /// stream).
    pub fn since(&self, before: &AgeStats) -> AgeStats {
        let b = |k: usize| before.buckets.get(k).copied().unwrap_or(0);
        AgeStats {
            buckets: self.buckets.iter().enumerate().map(|(k, n)| n.saturating_sub(b(k))).collect(),
            sum: self.sum.saturating_sub(before.sum),
        }
    }
    /// The upper bound of the bucket holding quantile `q` (None if empty).
    pub fn quantile_upper(&self, q: f64) -> Option<u64> {
        let n = self.count();
        if n == 0 {
            return None;
        }
        let rank = ((q * n as f64).ceil() as u64).clamp(1, n);
        let mut seen = 0;
        for (k, c) in self.buckets.iter().enumerate() {
            seen += c;
            if seen >= rank {
                return Some(Self::upper(k));
            }
        }
        None
    }
}

/// A side's age counters, shared by every thread gathering for a stream.
struct AgeCounters {
    buckets: [AtomicU64; AGE_BUCKETS],
    sum: AtomicU64,
}

impl Default for AgeCounters {
    fn default() -> AgeCounters {
        AgeCounters { buckets: std::array::from_fn(|_| AtomicU64::new(0)), sum: AtomicU64::new(0) }
    }
}

impl AgeCounters {
    fn read(&self) -> AgeStats {
        let mut buckets: Vec<u64> =
            self.buckets.iter().map(|b| b.load(Ordering::Relaxed)).collect();
        while buckets.last() == Some(&0) {
            buckets.pop();
        }
        AgeStats { buckets, sum: self.sum.load(Ordering::Relaxed) }
    }
}

/// The ages of one fill's items, counted on the gathering thread's stack
/// and added to the shared counters once, at its end: no lock, no copy and
/// no shared write per item.
struct LocalAges {
    buckets: [u64; AGE_BUCKETS],
    sum: u64,
}

impl LocalAges {
    fn new() -> LocalAges {
        LocalAges { buckets: [0; AGE_BUCKETS], sum: 0 }
    }
    #[inline]
    fn add(&mut self, age: u64) {
        self.buckets[AgeStats::bucket(age)] += 1;
        self.sum = self.sum.wrapping_add(age);
    }
    fn flush(&self, shared: &AgeCounters) {
        for (k, &n) in self.buckets.iter().enumerate().filter(|(_, n)| **n > 0) {
            shared.buckets[k].fetch_add(n, Ordering::Relaxed);
        }
        shared.sum.fetch_add(self.sum, Ordering::Relaxed);
    }
}

// SAFETY: the raw pointers point into maps owned by the Arc<Archive>s and
// the RingReader that the core owns; they are only read (ring data through
// copies validated afterwards). Counters are atomics.
unsafe impl Send for SamplerCore {}
// SAFETY: as for Send: shared use only reads the maps and updates atomics.
unsafe impl Sync for SamplerCore {}

fn map_columns(consumer: &Schema, provider: &Schema) -> Vec<usize> {
    let pcols = provider.columns();
    let find = |name: &str| pcols.iter().position(|f| f.name == name).unwrap_or(usize::MAX);
    let mut m: Vec<usize> = consumer.observations.iter().map(|f| find(&f.name)).collect();
    m.push(find("action"));
    m.push(find("reward"));
    m.push(find("discount"));
    m
}

/// The generator of item `k` of a stream seeded `seed`: independent of
/// every other item's (SplitMix64's finaliser spreads the counter).
#[inline]
fn item_rng(seed: u64, k: u64) -> Rng {
    let mut s = k;
    let h = crate::rng::splitmix64(&mut s);
    Rng::new(seed ^ h)
}

impl SamplerCore {
    pub(crate) fn new(
        cfg: SamplerConfig,
        schema: &Schema,
        offline: Option<OfflineSet>,
        online: Option<RingReader>,
        seeds: (u64, u64),
    ) -> Result<SamplerCore, SampleError> {
        cfg.selectors.validate()?;
        let mut layout = BatchLayout::new(schema, &cfg.item, cfg.batch_size)?;
        if cfg.selectors.weighted() {
            layout = layout.with_weights();
        }
        let offline = offline.filter(|o| !o.is_empty());
        if cfg.schedule.uses_offline() && offline.is_none() {
            return Err(SampleError::NoOffline);
        }
        if cfg.schedule.uses_online() && online.is_none() {
            return Err(SampleError::NoOnline);
        }
        let seq_len = match cfg.item.kind {
            ItemKind::Sequence { len } => Some(u64::from(len)),
            ItemKind::NStep { .. } => None,
        };
        let mut offline_cols = Vec::new();
        let mut offline_items = 0;
        let mut item_index: Vec<SourceItems> = Vec::new();
        if let Some(o) = &offline {
            for a in &o.archives {
                schema.check_compatible(a.schema()).map_err(|source| SampleError::Schema {
                    archive: a.id().to_string(),
                    source,
                })?;
                let m = map_columns(schema, a.schema());
                let strides = a.strides();
                let mut cols = Columns { base: Vec::new(), stride: Vec::new(), wrap: None };
                for &c in &m {
                    cols.base.push(a.column(c).as_ptr());
                    cols.stride.push(strides[c] as usize);
                }
                offline_cols.push(cols);
            }
            // Per source, the item starts of each episode (prefix sums):
            // an item is drawn uniformly among them, with no rejection.
            let mut cum = 0.0;
            for (si, src) in o.sources.iter().enumerate() {
                let mut prefix = Vec::with_capacity(src.episodes.len() + 1);
                prefix.push(0u64);
                for e in &src.episodes {
                    let items = match seq_len {
                        None => e.len - 1,
                        Some(l) => (e.len + 1).saturating_sub(l),
                    };
                    prefix.push(prefix[prefix.len() - 1] + items);
                }
                let items = prefix[prefix.len() - 1];
                offline_items += items;
                if items > 0 {
                    cum += src.weight;
                    item_index.push(SourceItems { source: si, prefix, cum, share: src.weight });
                }
            }
            if let Some(last) = item_index.last_mut() {
                let total = last.cum;
                item_index.iter_mut().for_each(|x| {
                    x.cum /= total;
                    x.share /= total;
                });
            }
            if cfg.schedule.uses_offline() && offline_items == 0 {
                return Err(SampleError::NoOfflineItems);
            }
        }
        let online_cols = match &online {
            Some(r) => {
                schema.check_compatible(r.schema()).map_err(SampleError::RingSchema)?;
                let m = map_columns(schema, r.schema());
                let mut cols =
                    Columns { base: Vec::new(), stride: Vec::new(), wrap: Some(r.capacity()) };
                for &c in &m {
                    cols.base.push(r.data_ptr(c, 0));
                    cols.stride.push(r.strides()[c]);
                }
                Some(cols)
            }
            None => None,
        };
        let plan = make_plan(schema, &cfg.item, &layout);
        let n_archives = offline.as_ref().map_or(0, |o| o.archives.len());
        Ok(SamplerCore {
            cfg,
            layout,
            plan,
            offline,
            offline_cols,
            item_index,
            online,
            online_cols,
            seed_offline: seeds.0,
            seed_online: seeds.1,
            per_archive: (0..n_archives).map(|_| AtomicU64::new(0)).collect(),
            online_redraws: AtomicU64::new(0),
            probes: AtomicU64::new(0),
            online_ages: AgeCounters::default(),
            offline_ages: AgeCounters::default(),
        })
    }

    pub fn layout(&self) -> &BatchLayout {
        &self.layout
    }
    pub fn config(&self) -> &SamplerConfig {
        &self.cfg
    }
    pub fn offline(&self) -> Option<&OfflineSet> {
        self.offline.as_ref()
    }
    pub fn online(&self) -> Option<&RingReader> {
        self.online.as_ref()
    }
    /// Whether the offline set holds at least one item of this kind.
    pub(crate) fn has_offline_items(&self) -> bool {
        !self.item_index.is_empty()
    }
    /// Offline items per archive so far.
    pub fn per_archive(&self) -> Vec<u64> {
        self.per_archive.iter().map(|c| c.load(Ordering::Relaxed)).collect()
    }
    /// Online draws rejected so far.
    pub fn online_redraws(&self) -> u64 {
        self.online_redraws.load(Ordering::Relaxed)
    }
    /// The ages of the items gathered so far: (online, offline).
    pub fn ages(&self) -> (AgeStats, AgeStats) {
        (self.online_ages.read(), self.offline_ages.read())
    }

    /// Per offline source holding items: (archive, item prefix sums per
    /// episode, episodes).
    pub(crate) fn item_sources(&self) -> impl Iterator<Item = (usize, &[u64], &[EpisodeSpan])> {
        let o = self.offline.as_ref();
        self.item_index.iter().map(move |si| {
            let src = &o.expect("item sources come from the offline set").sources[si.source];
            (src.archive, &si.prefix[..], &src.episodes[..])
        })
    }
    pub(crate) fn item_prefix(&self, k: usize) -> &[u64] {
        &self.item_index[k].prefix
    }
    /// Frames before `t` an item reads.
    pub(crate) fn history(&self) -> usize {
        self.plan.history
    }

    /// The offline source (of the sources holding items) a uniform `u` picks by weight.
    pub(crate) fn pick_source(&self, u: f64) -> usize {
        self.item_index.partition_point(|x| x.cum <= u).min(self.item_index.len() - 1)
    }

    /// Item `v` of source `k`'s tree as (archive, step, episode, probability
    /// of its draw, items of the source × its share of the source's
    /// priority).
    pub(crate) fn resolve_pick(
        &self,
        trees: &[SumTree],
        k: usize,
        v: usize,
    ) -> (usize, u64, EpisodeSpan, f64, f64) {
        let o = self.offline.as_ref().expect("checked by the caller");
        let si = &self.item_index[k];
        let tree = &trees[k];
        let rel = f64::from(tree.get(v)) / tree.total();
        let src = &o.sources[si.source];
        let v = v as u64;
        let e = si.prefix.partition_point(|&p| p <= v) - 1;
        let span = src.episodes[e];
        let items = si.prefix[si.prefix.len() - 1] as f64;
        (src.archive, span.first + (v - si.prefix[e]), span, si.share * rel, items * rel)
    }

    /// Whether the ring holds a complete online item now: up to `tries`
    /// random draws, from a generator of the probe's own (no stream
    /// moves; each probe draws differently, so a ring that does not change
    /// is not judged on the same draws twice).
    pub fn online_ready(&self, tries: u32) -> bool {
        let (Some(ring), Some(_)) = (self.online.as_ref(), self.online_cols.as_ref()) else {
            return false;
        };
        let mut rng = item_rng(
            self.seed_online ^ 0x5052_4f42_4553,
            self.probes.fetch_add(1, Ordering::Relaxed),
        );
        let mut chain = Vec::with_capacity(64);
        for _ in 0..tries {
            let Ok(Some((lo, t))) = draw_online(ring, &mut rng) else { return false };
            if resolve_ring(ring, &self.cfg.item.kind, self.plan.history, lo, t, &mut chain)
                .is_some()
            {
                return true;
            }
        }
        false
    }

    /// Fills items `items` of the batch of `ticket` into `out` (the whole
    /// batch's buffer, 64-byte aligned, at least `layout().total_len`
    /// bytes). The bytes of an item depend only on the ticket, the item's
    /// index and the data (and, for online items, on whether the writer
    /// overwrote what was drawn: then the item is redrawn).
    ///
    /// # Safety
    /// No other thread may fill an overlapping item range of the same
    /// buffer at the same time (disjoint ranges may run concurrently).
    pub unsafe fn fill(
        &self,
        ticket: &Ticket,
        items: Range<usize>,
        out: &BatchOut<'_>,
    ) -> Result<(), SampleError> {
        crate::batch::check_buffer(&self.layout, out.as_ptr(), out.len())?;
        if items.end > ticket.items() || ticket.items() != self.cfg.batch_size {
            return Err(SampleError::Config(format!(
                "items {items:?} of a ticket of {} (batch {})",
                ticket.items(),
                self.cfg.batch_size
            )));
        }
        let q = ticket.offline;
        let off = items.start.min(q)..items.end.min(q);
        let on = items.start.max(q)..items.end.max(q);
        let mut chain = Vec::with_capacity(64);
        if !off.is_empty() {
            self.offline_into(ticket, off, out, &mut chain)?;
        }
        if !on.is_empty() {
            self.online_into(ticket, on, out, &mut chain)?;
        }
        Ok(())
    }

    /// Fills the whole batch of `ticket` on this thread.
    pub(crate) fn fill_all(&self, ticket: &Ticket, out: &mut [u8]) -> Result<(), SampleError> {
        let out = BatchOut::new(out);
        // SAFETY: `out` borrows the buffer exclusively; one fill runs.
        unsafe { self.fill(ticket, 0..ticket.items(), &out) }
    }

    /// One offline draw: a source by weight, then an item uniformly among
    /// its item starts. Returns (archive, step, episode, probability).
    fn draw_offline(&self, rng: &mut Rng) -> (usize, u64, EpisodeSpan, f32) {
        let o = self.offline.as_ref().expect("checked by the caller");
        let u = rng.unit();
        let k = self.item_index.partition_point(|x| x.cum <= u).min(self.item_index.len() - 1);
        let si = &self.item_index[k];
        let src = &o.sources[si.source];
        let v = rng.below(si.prefix[si.prefix.len() - 1]);
        let e = si.prefix.partition_point(|&p| p <= v) - 1;
        let span = src.episodes[e];
        let prob = (si.share / si.prefix[si.prefix.len() - 1] as f64) as f32;
        (src.archive, span.first + (v - si.prefix[e]), span, prob)
    }

    /// Offline items `range` (< the ticket's quota): all draws first, with
    /// their cache lines prefetched, then each resolved and copied.
    fn offline_into(
        &self,
        ticket: &Ticket,
        range: Range<usize>,
        out: &BatchOut<'_>,
        chain: &mut Vec<u64>,
    ) -> Result<(), SampleError> {
        if self.offline.is_none() || self.item_index.is_empty() {
            return Err(SampleError::NoOfflineItems);
        }
        let horizon = self.plan.horizon;
        let picks = ticket.picks.as_deref();
        let picked = picks.filter(|p| !p.offline.is_empty());
        let mut draws = Vec::with_capacity(range.len());
        for i in range.clone() {
            match picked {
                Some(p) => {
                    let (a, t, span) = *p.offline.get(i).ok_or_else(|| {
                        SampleError::Config("picks shorter than the quota".into())
                    })?;
                    draws.push((a, t, span, p.prob[i]));
                }
                None => {
                    let mut rng = item_rng(self.seed_offline, ticket.offline_base + i as u64);
                    draws.push(self.draw_offline(&mut rng));
                }
            }
        }
        // Software pipelining: the lines of item k + AHEAD are requested
        // while item k is copied, so a bounded number of misses is in
        // flight and each line is still in L1 when its item is copied.
        let prefetch = |k: usize| {
            if let Some(&(archive, t, span, _)) = draws.get(k) {
                self.offline_cols[archive].prefetch_item(t, horizon.min(span.last() - t));
            }
        };
        (0..AHEAD).for_each(prefetch);
        let mut counts = LocalCounts::default();
        let mut ages = LocalAges::new();
        let archives = &self.offline.as_ref().expect("checked above").archives;
        for (k, (i, &(archive, t, span, prob))) in range.zip(&draws).enumerate() {
            prefetch(k + AHEAD);
            let cols = &self.offline_cols[archive];
            let flags = |step: u64| -> u8 {
                let mut f = 0;
                if step == span.first {
                    f |= FLAG_FIRST;
                }
                if step == span.last() {
                    f |= FLAG_LAST | if span.terminal { FLAG_TERMINAL } else { 0 };
                }
                f
            };
            let r = resolve_archive(&self.cfg.item.kind, self.plan.history, span, t, chain);
            write_item(
                &self.plan,
                &self.cfg.item.kind,
                out,
                i,
                cols,
                chain,
                &r,
                &flags,
                archive as i32 + 1,
                t,
            );
            if let (Some((wo, po)), Some(p)) = (self.plan.weights, picks) {
                let w = if picked.is_some() { p.weight[i] } else { p.uniform_weight };
                out.put(wo + 4 * i, &w.to_le_bytes());
                out.put(po + 4 * i, &prob.to_le_bytes());
            }
            counts.add(archive, &self.per_archive);
            ages.add(archives[archive].steps().saturating_sub(t + 1));
        }
        counts.flush(&self.per_archive);
        ages.flush(&self.offline_ages);
        Ok(())
    }

    /// Online items `range` (>= the ticket's quota), drawn and prefetched
    /// first like the offline ones, each validated after its copy and
    /// redrawn if the writer overwrote any step it read.
    fn online_into(
        &self,
        ticket: &Ticket,
        range: Range<usize>,
        out: &BatchOut<'_>,
        chain: &mut Vec<u64>,
    ) -> Result<(), SampleError> {
        let ring = self.online.as_ref().ok_or(SampleError::NoOnline)?;
        let cols = self.online_cols.as_ref().ok_or(SampleError::NoOnline)?;
        let horizon = self.plan.horizon;
        let q = ticket.offline;
        let picks = ticket.picks.as_deref();
        let picked = picks.filter(|p| !p.online.is_empty());
        let mut draws = Vec::with_capacity(range.len());
        for i in range.clone() {
            let mut rng = item_rng(self.seed_online, ticket.online_base + (i - q) as u64);
            let d = match picked {
                Some(p) => {
                    let t = *p.online.get(i - q).ok_or_else(|| {
                        SampleError::Config("picks shorter than the online share".into())
                    })?;
                    let (reserved, _) = ring.cursors().map_err(SampleError::Ring)?;
                    Some((reserved.saturating_sub(ring.capacity()), t))
                }
                None => draw_online(ring, &mut rng)?,
            };
            draws.push((d, rng));
        }
        let prefetch = |k: usize| {
            if let Some((Some((_, t)), _)) = draws.get(k) {
                ring.prefetch_meta(*t, horizon);
                cols.prefetch_item(*t, horizon);
            }
        };
        (0..AHEAD).for_each(prefetch);
        let mut redraws = 0;
        let mut ages = LocalAges::new();
        for (k, (d, rng)) in draws.iter().enumerate() {
            prefetch(k + AHEAD);
            let i = range.start + k;
            let (mut d, mut rng) = (*d, rng.clone());
            let mut tries = 0;
            // A picked item is the pick, unless the writer overwrote it
            // since: then a uniform draw replaces it (and says so in its
            // weight and probability).
            let mut is_pick = picked.is_some();
            loop {
                if let Some((lo, t)) = d {
                    let flags = |step: u64| -> u8 { ring.flags_at(step) };
                    if let Some(r) =
                        resolve_ring(ring, &self.cfg.item.kind, self.plan.history, lo, t, chain)
                    {
                        write_item(
                            &self.plan,
                            &self.cfg.item.kind,
                            out,
                            i,
                            cols,
                            chain,
                            &r,
                            &flags,
                            0,
                            t,
                        );
                        let min = chain.iter().copied().min().unwrap_or(t);
                        if ring.intact_from(min) && chain.iter().all(|&s| ring.holds(s)) {
                            ages.add(ring.committed().saturating_sub(t + 1));
                            if let (Some((wo, po)), Some(p)) = (self.plan.weights, picks) {
                                let (w, prob) = if is_pick && !p.prob[i].is_nan() {
                                    (p.weight[i], p.prob[i])
                                } else {
                                    let (reserved, committed) =
                                        ring.cursors().map_err(SampleError::Ring)?;
                                    (
                                        p.uniform_weight,
                                        1.0 / committed
                                            .saturating_sub(
                                                reserved.saturating_sub(ring.capacity()),
                                            )
                                            .max(1)
                                            as f32,
                                    )
                                };
                                out.put(wo + 4 * i, &w.to_le_bytes());
                                out.put(po + 4 * i, &prob.to_le_bytes());
                            }
                            break;
                        }
                    }
                    redraws += 1;
                }
                is_pick = false;
                tries += 1;
                if tries >= MAX_DRAWS {
                    self.online_redraws.fetch_add(redraws, Ordering::Relaxed);
                    return Err(SampleError::OnlineStarved {
                        attempts: MAX_DRAWS,
                        committed: ring.committed(),
                    });
                }
                d = draw_online(ring, &mut rng)?;
            }
        }
        if redraws > 0 {
            self.online_redraws.fetch_add(redraws, Ordering::Relaxed);
        }
        ages.flush(&self.online_ages);
        Ok(())
    }
}

/// Per-archive item counts of one fill, added to the shared counters in a
/// few atomic operations rather than one per item.
#[derive(Default)]
struct LocalCounts {
    slots: Vec<(usize, u64)>,
}

impl LocalCounts {
    #[inline]
    fn add(&mut self, archive: usize, shared: &[AtomicU64]) {
        if let Some(s) = self.slots.iter_mut().find(|s| s.0 == archive) {
            s.1 += 1;
            return;
        }
        if self.slots.len() == 16 {
            self.flush(shared);
        }
        self.slots.push((archive, 1));
    }

    fn flush(&mut self, shared: &[AtomicU64]) {
        for (a, n) in self.slots.drain(..) {
            shared[a].fetch_add(n, Ordering::Relaxed);
        }
    }
}

/// A uniform draw among the ring's intact committed steps: (lowest intact
/// step, step), or None while the ring is empty.
fn draw_online(ring: &RingReader, rng: &mut Rng) -> Result<Option<(u64, u64)>, SampleError> {
    let (reserved, committed) = ring.cursors().map_err(SampleError::Ring)?;
    let lo = reserved.saturating_sub(ring.capacity());
    Ok((committed > lo).then(|| (lo, lo + rng.below(committed - lo))))
}

fn make_plan(schema: &Schema, spec: &ItemSpec, layout: &BatchLayout) -> Plan {
    let at = |name: &str| {
        let a = layout.array(name).expect("layout built from the same schema");
        (a.offset, a.item_bytes())
    };
    let nstep = matches!(spec.kind, ItemKind::NStep { .. });
    let obs = schema
        .observations
        .iter()
        .enumerate()
        .map(|(col, f)| ObsPlan {
            col,
            frames: spec.frames(&f.name) as usize,
            stride: f.stride(),
            obs: at(&format!("obs/{}", f.name)),
            next: nstep.then(|| at(&format!("next_obs/{}", f.name))),
        })
        .collect();
    Plan {
        obs,
        action: at("action"),
        reward: at("reward"),
        discount: layout.array("discount").map_or(0, |a| a.offset),
        steps: layout.array("steps").map(|a| a.offset),
        flags: layout.array("flags").map(|a| a.offset),
        source: at("source").0,
        key: at("key").0,
        weights: layout
            .array("weight")
            .zip(layout.array("prob"))
            .map(|(w, p)| (w.offset, p.offset)),
        reward_elems: schema.reward.elements(),
        history: spec.max_frames() as usize - 1,
        horizon: match spec.kind {
            ItemKind::NStep { n, .. } => u64::from(n),
            ItemKind::Sequence { len } => u64::from(len) - 1,
        },
    }
}

/// Resolves the item starting at archive step `t` of episode `span` (a
/// valid item start by construction). Fills `chain`.
fn resolve_archive(
    kind: &ItemKind,
    history: usize,
    span: EpisodeSpan,
    t: u64,
    chain: &mut Vec<u64>,
) -> Resolved {
    chain.clear();
    for k in (1..=history as u64).rev() {
        chain.push(t.saturating_sub(k).max(span.first));
    }
    let n = match *kind {
        ItemKind::NStep { n, .. } => u64::from(n).min(span.last() - t),
        ItemKind::Sequence { len } => u64::from(len) - 1,
    };
    chain.extend(t..=t + n);
    let terminal = matches!(kind, ItemKind::NStep { .. }) && t + n == span.last() && span.terminal;
    Resolved { n_eff: n.max(1) as usize, terminal }
}

/// Writes item `i` of the batch from its resolved chain.
#[allow(clippy::too_many_arguments)]
fn write_item(
    plan: &Plan,
    kind: &ItemKind,
    out: &BatchOut<'_>,
    i: usize,
    cols: &Columns,
    chain: &[u64],
    r: &Resolved,
    flags: &impl Fn(u64) -> u8,
    source: i32,
    key: u64,
) {
    let h = plan.history;
    let ncols = plan.obs.len();
    let (act_col, rew_col, disc_col) = (ncols, ncols + 1, ncols + 2);
    let frames_into = |o: &ObsPlan, dst: usize, at: usize| {
        // Frames at chain[at - (frames-1) ..= at], oldest first.
        for f in 0..o.frames {
            let s = chain[at + 1 + f - o.frames];
            cols.copy_to(out, dst + f * o.stride, o.col, s, o.stride);
        }
    };
    match *kind {
        ItemKind::NStep { gamma, .. } => {
            for o in &plan.obs {
                frames_into(o, o.obs.0 + i * o.obs.1, h);
                if let Some(next) = o.next {
                    frames_into(o, next.0 + i * next.1, h + r.n_eff);
                }
            }
            let t = chain[h];
            cols.copy_to(out, plan.action.0 + i * plan.action.1, act_col, t, plan.action.1);
            let mut ret = [0f32; 64];
            let mut ret_big = Vec::new();
            let ret: &mut [f32] = if plan.reward_elems <= 64 {
                &mut ret[..plan.reward_elems]
            } else {
                ret_big.resize(plan.reward_elems, 0.0);
                &mut ret_big
            };
            let mut scale = 1.0f32;
            for k in 0..r.n_eff {
                let s = chain[h + k];
                for (e, v) in ret.iter_mut().enumerate() {
                    *v += scale * cols.f32_at(rew_col, s, e);
                }
                scale *= gamma * cols.f32_at(disc_col, s, 0);
            }
            let disc = if r.terminal { 0.0 } else { scale };
            let rb = plan.reward.0 + i * plan.reward.1;
            for (e, v) in ret.iter().enumerate() {
                out.put(rb + 4 * e, &v.to_le_bytes());
            }
            out.put(plan.discount + 4 * i, &disc.to_le_bytes());
            if let Some(so) = plan.steps {
                out.put(so + 4 * i, &(r.n_eff as i32).to_le_bytes());
            }
        }
        ItemKind::Sequence { len } => {
            let l = len as usize;
            for o in &plan.obs {
                let per = o.frames * o.stride;
                for j in 0..l {
                    frames_into(o, o.obs.0 + i * o.obs.1 + j * per, h + j);
                }
            }
            let (astride, rstride) = (plan.action.1 / l, plan.reward.1 / l);
            for j in 0..l {
                let s = chain[h + j];
                cols.copy_to(
                    out,
                    plan.action.0 + i * plan.action.1 + j * astride,
                    act_col,
                    s,
                    astride,
                );
                cols.copy_to(
                    out,
                    plan.reward.0 + i * plan.reward.1 + j * rstride,
                    rew_col,
                    s,
                    rstride,
                );
                cols.copy_to(out, plan.discount + 4 * (i * l + j), disc_col, s, 4);
                if let Some(fo) = plan.flags {
                    out.put(fo + i * l + j, &[flags(s)]);
                }
            }
        }
    }
    out.put(plan.source + 4 * i, &source.to_le_bytes());
    out.put(plan.key + 8 * i, &(key as i64).to_le_bytes());
}

#[cfg(test)]
mod age_tests {
    use super::{AgeCounters, AgeStats, LocalAges, AGE_BUCKETS};

    #[test]
    fn ages_fall_in_log2_buckets_and_quantiles_bound_them() {
        assert_eq!(
            [0, 1, 2, 3, 4, 7, 8, u64::MAX].map(AgeStats::bucket),
            [0, 1, 2, 2, 3, 3, 4, AGE_BUCKETS - 1]
        );
        for age in [0u64, 1, 5, 1000, 1 << 40] {
            let k = AgeStats::bucket(age);
            assert!(age <= AgeStats::upper(k) && (k == 0 || age > AgeStats::upper(k - 1)));
        }
        let shared = AgeCounters::default();
        let mut local = LocalAges::new();
        (0..100u64).for_each(|a| local.add(a));
        local.flush(&shared);
        let a = shared.read();
        assert_eq!((a.count(), a.sum), (100, 4950));
        assert_eq!(a.buckets.len(), 8, "trimmed after the last non-empty bucket (64..=127)");
        // The median, 49.5, lies in 32..=63; the 99th percentile in 64..=127.
        assert_eq!((a.quantile_upper(0.5), a.quantile_upper(0.99)), (Some(63), Some(127)));
        let mut more = LocalAges::new();
        more.add(3);
        more.flush(&shared);
        let d = shared.read().since(&a);
        assert_eq!((d.count(), d.sum, d.quantile_upper(0.5)), (1, 3, Some(3)));
        assert_eq!(AgeStats::default().quantile_upper(0.5), None);
    }
}
