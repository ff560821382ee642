//! The mixed sampler: fills struct-of-arrays batches with offline items
//! (gathered straight from memory-mapped archives) and online items (from
//! the shared-memory ring), exactly `quota` of the former per batch.
//!
//! Offline draws use their own random stream, which depends only on the
//! seed, the selection and the archives' contents; online draws and the
//! shared-pool coin flips use two others. Hence the offline index stream is
//! reproducible whatever the online side does.

use crate::batch::{check_buffer, Batch, BatchBuf, BatchError, BatchLayout, ItemKind, ItemSpec};
use crate::mix::{Mixer, Schedule};
use crate::ring::{RingReader, NONE};
use crate::rng::{derive_seed, Rng};
use crate::schema::{Schema, SchemaError, FLAG_FIRST, FLAG_LAST, FLAG_TERMINAL};
use crate::select::{EpisodeSpan, OfflineSet};
use serde::{Deserialize, Serialize};
use std::sync::atomic::Ordering;
use thiserror::Error;

#[derive(Debug, Error)]
#[non_exhaustive]
pub enum SampleError {
    #[error(transparent)]
    Batch(#[from] BatchError),
    #[error("archive {archive}: {source}")]
    Schema {
        archive: String,
        #[source]
        source: SchemaError,
    },
    #[error("the online ring: {0}")]
    RingSchema(#[source] SchemaError),
    #[error("the schedule needs offline data but the selection is empty")]
    NoOffline,
    #[error("the schedule needs online data but there is no ring")]
    NoOnline,
    #[error("the offline selection holds no item of this kind (episodes too short?)")]
    NoOfflineItems,
    #[error("no sampleable online item after {attempts} draws ({committed} steps committed); wait for more data")]
    OnlineStarved { attempts: u32, committed: u64 },
    #[error("{0}")]
    Config(String),
    #[error(transparent)]
    Ring(#[from] crate::ring::RingError),
}

/// Settings of one batch stream.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SamplerConfig {
    pub batch_size: usize,
    #[serde(default)]
    pub item: ItemSpec,
    #[serde(default)]
    pub schedule: Schedule,
    #[serde(default)]
    pub seed: u64,
}

impl Default for SamplerConfig {
    fn default() -> Self {
        SamplerConfig { batch_size: 256, item: ItemSpec::default(), schedule: Schedule::default(), seed: 0 }
    }
}

/// What one call produced.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BatchInfo {
    /// Index of the batch in the stream.
    pub index: u64,
    pub offline: usize,
    pub online: usize,
}

/// Running totals of a stream.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize)]
pub struct SamplerStats {
    pub batches: u64,
    pub offline_items: u64,
    pub online_items: u64,
    /// Offline items per archive of the offline set.
    pub per_archive: Vec<u64>,
    /// Online draws rejected (not yet complete, or overwritten while read).
    pub online_redraws: u64,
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
                    prefetch(unsafe { self.ptr(c, th).add(s - 1) });
                }
            }
        }
    }

    #[inline]
    fn f32_at(&self, col: usize, step: u64, k: usize) -> f32 {
        // SAFETY: as for `ptr`; element k < the field's element count.
        unsafe { std::ptr::read_unaligned((self.ptr(col, step) as *const f32).add(k)) }
    }
}

/// Hints the CPU to load the cache line at `p` (no effect on other targets;
/// never faults).
#[inline(always)]
pub(crate) fn prefetch(p: *const u8) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: prefetch never faults, whatever the address.
    unsafe {
        std::arch::x86_64::_mm_prefetch(p as *const i8, std::arch::x86_64::_MM_HINT_T0)
    };
    #[cfg(not(target_arch = "x86_64"))]
    let _ = p;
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

/// One item, resolved: the steps it reads.
struct Resolved {
    /// `chain[..history]` the frames before `t` (oldest first, clamped),
    /// then `t` and the following steps.
    n_eff: usize,
    terminal: bool,
}

/// Item starts of one offline source: `prefix[e]` items before episode e.
struct SourceItems {
    source: usize,
    prefix: Vec<u64>,
    /// Cumulative normalised weight up to and including this source.
    cum: f64,
}

/// A batch stream over an offline set and an online ring.
pub struct Sampler {
    cfg: SamplerConfig,
    layout: BatchLayout,
    plan: Plan,
    offline: Option<OfflineSet>,
    offline_cols: Vec<Columns>,
    /// The offline sources that hold items of this kind.
    item_index: Vec<SourceItems>,
    online: Option<RingReader>,
    online_cols: Option<Columns>,
    mixer: Mixer,
    rng_offline: Rng,
    rng_online: Rng,
    rng_mix: Rng,
    chain: Vec<u64>,
    /// Offline draws of the batch in progress: (archive, step, episode).
    draws: Vec<(usize, u64, EpisodeSpan)>,
    /// Online draws of the batch in progress: (lowest intact step, step).
    online_draws: Vec<Option<(u64, u64)>>,
    stats: SamplerStats,
}

// SAFETY: the raw pointers point into maps owned by the Arc<Archive>s and
// the RingReader that the sampler owns; they are only read.
unsafe impl Send for Sampler {}

/// Draws before giving up on one item.
const MAX_DRAWS: u32 = 10_000;

fn map_columns(consumer: &Schema, provider: &Schema) -> Vec<usize> {
    let pcols = provider.columns();
    let find = |name: &str| pcols.iter().position(|f| f.name == name).unwrap_or(usize::MAX);
    let mut m: Vec<usize> = consumer.observations.iter().map(|f| find(&f.name)).collect();
    m.push(find("action"));
    m.push(find("reward"));
    m.push(find("discount"));
    m
}

impl Sampler {
    /// A stream of batches of `schema` items. `schema` is what the learner
    /// sees; every archive and the ring must be compatible with it
    /// ([`Schema::check_compatible`]).
    pub fn new(cfg: SamplerConfig, schema: &Schema, offline: Option<OfflineSet>, online: Option<RingReader>) -> Result<Sampler, SampleError> {
        let layout = BatchLayout::new(schema, &cfg.item, cfg.batch_size)?;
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
                schema
                    .check_compatible(a.schema())
                    .map_err(|source| SampleError::Schema { archive: a.id().to_string(), source })?;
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
                    item_index.push(SourceItems { source: si, prefix, cum });
                }
            }
            if let Some(last) = item_index.last_mut() {
                let total = last.cum;
                item_index.iter_mut().for_each(|x| x.cum /= total);
            }
            if cfg.schedule.uses_offline() && offline_items == 0 {
                return Err(SampleError::NoOfflineItems);
            }
        }
        let online_cols = match &online {
            Some(r) => {
                schema.check_compatible(r.schema()).map_err(SampleError::RingSchema)?;
                let m = map_columns(schema, r.schema());
                let mut cols = Columns { base: Vec::new(), stride: Vec::new(), wrap: Some(r.capacity()) };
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
        Ok(Sampler {
            rng_offline: Rng::new(derive_seed(cfg.seed, "offline")),
            rng_online: Rng::new(derive_seed(cfg.seed, "online")),
            rng_mix: Rng::new(derive_seed(cfg.seed, "mix")),
            mixer: Mixer::new(cfg.schedule),
            cfg,
            layout,
            plan,
            offline,
            offline_cols,
            item_index,
            online,
            online_cols,
            chain: Vec::with_capacity(64),
            draws: Vec::new(),
            online_draws: Vec::new(),
            stats: SamplerStats { per_archive: vec![0; n_archives], ..SamplerStats::default() },
        })
    }

    pub fn layout(&self) -> &BatchLayout {
        &self.layout
    }
    pub fn config(&self) -> &SamplerConfig {
        &self.cfg
    }
    /// Whether the next batch holds offline items only (see
    /// [`Mixer::next_is_offline_only`]).
    pub fn next_is_offline_only(&self) -> bool {
        self.mixer.next_is_offline_only()
    }
    pub fn stats(&self) -> &SamplerStats {
        &self.stats
    }
    pub fn offline(&self) -> Option<&OfflineSet> {
        self.offline.as_ref()
    }
    pub fn online(&self) -> Option<&RingReader> {
        self.online.as_ref()
    }

    /// Samples the next batch into `buf` and returns a view of it.
    pub fn sample<'a>(&'a mut self, buf: &'a mut BatchBuf) -> Result<Batch<'a>, SampleError> {
        self.sample_into(buf.as_bytes_mut())?;
        Ok(Batch::new(&self.layout, buf.as_bytes())?)
    }

    /// Samples the next batch into `out` (64-byte aligned, at least
    /// `layout().total_len` bytes): offline items first, then online ones.
    pub fn sample_into(&mut self, out: &mut [u8]) -> Result<BatchInfo, SampleError> {
        check_buffer(&self.layout, out.as_ptr(), out.len())?;
        let b = self.cfg.batch_size;
        // The shared pool weighs steps against steps.
        let offline_steps = self.offline.as_ref().map_or(0, |o| o.steps());
        let online_pool = self.online.as_ref().map_or(0, |r| r.len());
        // The quota is taken only if the batch succeeds, so a batch that
        // fails (no online data yet) does not shift the realised ratio.
        let snapshot = (self.mixer.clone(), self.rng_mix.clone(), self.rng_offline.clone(), self.rng_online.clone(), self.stats.clone());
        let q = self.mixer.next_quota(b, (offline_steps, online_pool), &mut self.rng_mix);
        let filled = if q < b && self.online.is_none() {
            Err(SampleError::NoOnline)
        } else {
            self.offline_items_into(out, q).and_then(|_| self.online_items_into(out, q, b))
        };
        if let Err(e) = filled {
            (self.mixer, self.rng_mix, self.rng_offline, self.rng_online, self.stats) = snapshot;
            return Err(e);
        }
        let index = self.stats.batches;
        self.stats.batches += 1;
        self.stats.offline_items += q as u64;
        self.stats.online_items += (b - q) as u64;
        Ok(BatchInfo { index, offline: q, online: b - q })
    }

    /// One offline draw: a source by weight, then an item uniformly among
    /// its item starts. A pure function of the offline stream.
    fn draw_offline(&mut self) -> (usize, u64, EpisodeSpan) {
        let o = self.offline.as_ref().expect("checked by the caller");
        let u = self.rng_offline.unit();
        let k = self.item_index.partition_point(|x| x.cum <= u).min(self.item_index.len() - 1);
        let si = &self.item_index[k];
        let src = &o.sources[si.source];
        let v = self.rng_offline.below(si.prefix[si.prefix.len() - 1]);
        let e = si.prefix.partition_point(|&p| p <= v) - 1;
        let span = src.episodes[e];
        (src.archive, span.first + (v - si.prefix[e]), span)
    }

    /// Offline items `0..q`: all draws first, with their cache lines
    /// prefetched, then each resolved and copied.
    fn offline_items_into(&mut self, out: &mut [u8], q: usize) -> Result<(), SampleError> {
        if q == 0 {
            return Ok(());
        }
        if self.offline.is_none() || self.item_index.is_empty() {
            return Err(SampleError::NoOfflineItems);
        }
        let horizon = self.plan.horizon;
        self.draws.clear();
        for _ in 0..q {
            let (archive, t, span) = self.draw_offline();
            self.offline_cols[archive].prefetch_item(t, horizon.min(span.last() - t));
            self.draws.push((archive, t, span));
        }
        for i in 0..q {
            let (archive, t, span) = self.draws[i];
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
            let r = resolve_archive(&self.cfg.item.kind, self.plan.history, span, t, &mut self.chain);
            write_item(&self.plan, &self.cfg.item.kind, out, i, cols, &self.chain, &r, &flags, archive as i32 + 1, t);
            self.stats.per_archive[archive] += 1;
        }
        Ok(())
    }

    /// Online items `from..to`, drawn and prefetched first like the offline
    /// ones, each validated after its copy and redrawn if the writer
    /// overwrote any step it read.
    fn online_items_into(&mut self, out: &mut [u8], from: usize, to: usize) -> Result<(), SampleError> {
        if from == to {
            return Ok(());
        }
        let ring = self.online.as_ref().ok_or(SampleError::NoOnline)?;
        let cols = self.online_cols.as_ref().ok_or(SampleError::NoOnline)?;
        let cap = ring.capacity();
        let horizon = self.plan.horizon;
        let draw = |rng: &mut Rng| -> Result<Option<(u64, u64)>, SampleError> {
            let (reserved, committed) = ring.cursors().map_err(SampleError::Ring)?;
            let lo = reserved.saturating_sub(cap);
            Ok((committed > lo).then(|| (lo, lo + rng.below(committed - lo))))
        };
        self.online_draws.clear();
        for _ in from..to {
            let d = draw(&mut self.rng_online)?;
            if let Some((_, t)) = d {
                ring.prefetch_meta(t, horizon);
                cols.prefetch_item(t, horizon);
            }
            self.online_draws.push(d);
        }
        for i in from..to {
            let mut d = self.online_draws[i - from];
            let mut tries = 0;
            loop {
                if let Some((lo, t)) = d {
                    let flags = |step: u64| -> u8 { ring.meta(step).flags.load(Ordering::Acquire) as u8 };
                    if let Some(r) = resolve_ring(ring, &self.cfg.item.kind, self.plan.history, lo, t, &mut self.chain) {
                        write_item(&self.plan, &self.cfg.item.kind, out, i, cols, &self.chain, &r, &flags, 0, t);
                        let min = self.chain.iter().copied().min().unwrap_or(t);
                        if ring.intact_from(min) && self.chain.iter().all(|&s| ring.meta(s).step.load(Ordering::Acquire) == s) {
                            break;
                        }
                    }
                    self.stats.online_redraws += 1;
                }
                tries += 1;
                if tries >= MAX_DRAWS {
                    return Err(SampleError::OnlineStarved { attempts: MAX_DRAWS, committed: ring.committed() });
                }
                d = draw(&mut self.rng_online)?;
            }
        }
        Ok(())
    }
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
fn resolve_archive(kind: &ItemKind, history: usize, span: EpisodeSpan, t: u64, chain: &mut Vec<u64>) -> Resolved {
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

/// Resolves an item starting at ring step `t`, following the episode links;
/// None when `t` starts no complete item (yet), or its history is gone.
fn resolve_ring(ring: &RingReader, kind: &ItemKind, history: usize, lo: u64, t: u64, chain: &mut Vec<u64>) -> Option<Resolved> {
    chain.clear();
    let meta = |s: u64| ring.meta(s);
    if meta(t).step.load(Ordering::Acquire) != t {
        return None;
    }
    let mut cur = t;
    for _ in 0..history {
        let m = meta(cur);
        let prev = m.prev.load(Ordering::Acquire);
        if m.flags.load(Ordering::Acquire) as u8 & FLAG_FIRST == 0 {
            if prev == NONE || prev < lo {
                return None;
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
        return None;
    }
    let mut s = t;
    for k in 1..=steps {
        if !is_nstep && meta(s).flags.load(Ordering::Acquire) as u8 & FLAG_LAST != 0 {
            return None;
        }
        let next = meta(s).next.load(Ordering::Acquire);
        if next == NONE {
            return None;
        }
        s = next;
        chain.push(s);
        let f = meta(s).flags.load(Ordering::Acquire) as u8;
        if is_nstep && f & FLAG_LAST != 0 {
            return Some(Resolved { n_eff: k, terminal: f & FLAG_TERMINAL != 0 });
        }
    }
    // The window's final step must be known not to end its episode (a
    // later step exists); until then it might still turn out terminal,
    // which would change the discount (or the flags of a sequence).
    if meta(s).next.load(Ordering::Acquire) == NONE && meta(s).flags.load(Ordering::Acquire) as u8 & FLAG_LAST == 0 {
        return None;
    }
    Some(Resolved { n_eff: steps.max(1), terminal: false })
}

#[inline]
fn copy_from(out: &mut [u8], dst: usize, src: *const u8, n: usize) {
    let d = &mut out[dst..dst + n];
    // SAFETY: `src` points at `n` readable bytes of a mapped column (see
    // Columns::ptr); `d` is a distinct, writable buffer.
    unsafe { std::ptr::copy_nonoverlapping(src, d.as_mut_ptr(), n) };
}

/// Writes item `i` of the batch from its resolved chain.
#[allow(clippy::too_many_arguments)]
fn write_item(plan: &Plan, kind: &ItemKind, out: &mut [u8], i: usize, cols: &Columns, chain: &[u64], r: &Resolved, flags: &impl Fn(u64) -> u8, source: i32, key: u64) {
    let h = plan.history;
    let ncols = plan.obs.len();
    let (act_col, rew_col, disc_col) = (ncols, ncols + 1, ncols + 2);
    let frames_into = |out: &mut [u8], o: &ObsPlan, dst: usize, at: usize| {
        // Frames at chain[at - (frames-1) ..= at], oldest first.
        for f in 0..o.frames {
            let s = chain[at + 1 + f - o.frames];
            copy_from(out, dst + f * o.stride, cols.ptr(o.col, s), o.stride);
        }
    };
    match *kind {
        ItemKind::NStep { gamma, .. } => {
            for o in &plan.obs {
                frames_into(out, o, o.obs.0 + i * o.obs.1, h);
                if let Some(next) = o.next {
                    frames_into(out, o, next.0 + i * next.1, h + r.n_eff);
                }
            }
            let t = chain[h];
            copy_from(out, plan.action.0 + i * plan.action.1, cols.ptr(act_col, t), plan.action.1);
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
                out[rb + 4 * e..rb + 4 * e + 4].copy_from_slice(&v.to_le_bytes());
            }
            out[plan.discount + 4 * i..plan.discount + 4 * i + 4].copy_from_slice(&disc.to_le_bytes());
            if let Some(so) = plan.steps {
                out[so + 4 * i..so + 4 * i + 4].copy_from_slice(&(r.n_eff as i32).to_le_bytes());
            }
        }
        ItemKind::Sequence { len } => {
            let l = len as usize;
            for o in &plan.obs {
                let per = o.frames * o.stride;
                for j in 0..l {
                    frames_into(out, o, o.obs.0 + i * o.obs.1 + j * per, h + j);
                }
            }
            let (astride, rstride) = (plan.action.1 / l, plan.reward.1 / l);
            for j in 0..l {
                let s = chain[h + j];
                copy_from(out, plan.action.0 + i * plan.action.1 + j * astride, cols.ptr(act_col, s), astride);
                copy_from(out, plan.reward.0 + i * plan.reward.1 + j * rstride, cols.ptr(rew_col, s), rstride);
                let d = plan.discount + 4 * (i * l + j);
                copy_from(out, d, cols.ptr(disc_col, s), 4);
                if let Some(fo) = plan.flags {
                    out[fo + i * l + j] = flags(s);
                }
            }
        }
    }
    out[plan.source + 4 * i..plan.source + 4 * i + 4].copy_from_slice(&source.to_le_bytes());
    out[plan.key + 8 * i..plan.key + 8 * i + 8].copy_from_slice(&(key as i64).to_le_bytes());
}

#[cfg(test)]
#[path = "sampler_tests.rs"]
mod tests;
