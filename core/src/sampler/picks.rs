//! The plan-time half of the non-uniform selectors ([`crate::priority`]):
//! a [`Picker`] holds a stream's priorities (one sum tree per offline
//! source, one over the ring's slots) and FIFO/LIFO queues, applies
//! priority updates, and picks the items of prioritized, FIFO and LIFO
//! sides when a batch is planned, in order, on one thread. What it picks
//! travels in the batch's [`Ticket`] as [`Picks`]; the gathering threads
//! only copy. So a stream's batches depend on the seed, the data, and the
//! priority updates applied before each batch, not on timing.
//!
//! Ring items enter when complete (their whole window written) at the
//! running maximum priority, and leave, with their priorities, a margin
//! before the writer overwrites them.

use crate::priority::{leaf_value, PriorityStats, Selector, SumTree, MIN_PRIORITY};
use crate::ring::{ring_item, RingItem};
use crate::rng::{derive_seed, Rng};
use crate::sampler::gather::{SamplerCore, Ticket};
use crate::sampler::SampleError;
use crate::select::EpisodeSpan;
use serde::{Deserialize, Serialize};
use std::collections::BTreeSet;
use std::path::PathBuf;

/// What the picker chose for one batch.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Picks {
    /// Offline items (archive, step, episode), when that side is
    /// prioritized; else empty (the gatherers draw uniformly).
    pub offline: Vec<(usize, u64, EpisodeSpan)>,
    /// Online items' ring steps, when that side is not uniform.
    pub online: Vec<u64>,
    /// Per item of the batch, when a side is prioritized: the probability
    /// of its draw within its side and its normalised IS weight (items of
    /// a uniform side: NaN here, filled in by the gatherer).
    pub prob: Vec<f32>,
    pub weight: Vec<f32>,
    /// The normalised weight of an item of a non-prioritized side.
    pub uniform_weight: f32,
}

struct OfflineSide {
    alpha: f32,
    sel: Selector,
    max_p: f32,
    /// One per sampler item source (`SamplerCore::item_sources`).
    trees: Vec<SumTree>,
    /// Per archive of the offline set: (episode's first step, item source,
    /// episode index), sorted, for updates by key.
    by_archive: Vec<Vec<(u64, u32, u32)>>,
}

#[derive(Clone, Copy, PartialEq)]
enum OnlineKind {
    Prioritized { alpha: f32 },
    Fifo,
    Lifo,
}

struct OnlineSide {
    kind: OnlineKind,
    sel: Selector,
    max_p: f32,
    /// Prioritized: leaf per ring slot.
    tree: Option<SumTree>,
    /// Items in the tree.
    live: u64,
    /// FIFO/LIFO: complete items not served yet.
    unserved: BTreeSet<u64>,
    /// Steps below `seen` have been looked at.
    seen: u64,
    /// Items below `evict_to` have left.
    evict_to: u64,
    /// Steps whose items were not complete yet, oldest first.
    pending: Vec<u64>,
    chain: Vec<u64>,
}

/// A stream's non-uniform selection state; see the module doc.
pub(crate) struct Picker {
    offline: Option<OfflineSide>,
    online: Option<OnlineSide>,
    seed: u64,
    stats: PriorityStats,
}

/// Generator of pick `k` of a side of a stream (independent per item).
fn pick_rng(seed: u64, k: u64) -> Rng {
    let mut s = k;
    Rng::new(seed ^ crate::rng::splitmix64(&mut s))
}

impl Picker {
    pub(crate) fn new(core: &SamplerCore) -> Picker {
        let sel = core.config().selectors;
        let offline = match sel.offline {
            Selector::Prioritized { alpha, .. } if core.has_offline_items() => {
                let init = leaf_value(1.0, alpha);
                let mut trees = Vec::new();
                let n_archives = core.offline().map_or(0, |o| o.archives.len());
                let mut by_archive = vec![Vec::new(); n_archives];
                for (k, (archive, prefix, episodes)) in core.item_sources().enumerate() {
                    let items = *prefix.last().expect("a prefix per source") as usize;
                    trees.push(SumTree::new(items, init));
                    for (e, span) in episodes.iter().enumerate() {
                        if prefix[e + 1] > prefix[e] {
                            by_archive[archive].push((span.first, k as u32, e as u32));
                        }
                    }
                }
                by_archive.iter_mut().for_each(|v| v.sort_unstable());
                Some(OfflineSide { alpha, sel: sel.offline, max_p: 1.0, trees, by_archive })
            }
            _ => None,
        };
        let online = core.online().and_then(|ring| {
            let kind = match sel.online {
                Selector::Prioritized { alpha, .. } => OnlineKind::Prioritized { alpha },
                Selector::Fifo => OnlineKind::Fifo,
                Selector::Lifo => OnlineKind::Lifo,
                Selector::Uniform => return None,
            };
            let tree = matches!(kind, OnlineKind::Prioritized { .. })
                .then(|| SumTree::new(ring.capacity() as usize, 0.0));
            Some(OnlineSide {
                kind,
                sel: sel.online,
                max_p: 1.0,
                tree,
                live: 0,
                unserved: BTreeSet::new(),
                seen: 0,
                evict_to: 0,
                pending: Vec::new(),
                chain: Vec::with_capacity(64),
            })
        });
        let mut p = Picker {
            offline,
            online,
            seed: derive_seed(core.config().seed, "picks"),
            stats: PriorityStats::default(),
        };
        p.refresh_stats();
        p
    }

    /// Whether a side is picked here (not uniform).
    pub fn picks_online(&self) -> bool {
        self.online.is_some()
    }

    pub fn stats(&self) -> PriorityStats {
        self.stats.clone()
    }

    fn refresh_stats(&mut self) {
        let off = self.offline.as_ref().map_or(0, |o| {
            o.trees.iter().map(SumTree::bytes).sum::<usize>()
                + o.by_archive.iter().map(|v| v.len() * 16).sum::<usize>()
        });
        let on = self.online.as_ref().map_or(0, |o| {
            o.tree.as_ref().map_or(0, SumTree::bytes) + o.unserved.len() * 16 + o.pending.len() * 8
        });
        self.stats.bytes = (off + on) as u64;
        self.stats.max_offline = self.offline.as_ref().map_or(0.0, |o| o.max_p);
        self.stats.max_online = self.online.as_ref().map_or(0.0, |o| o.max_p);
    }

    /// Applies priority updates by item: `sources[i]` and `keys[i]` as a
    /// batch's `source` and `key` arrays give them, `priorities[i]` the new
    /// priority (e.g. |TD error|). Dropped updates are counted in
    /// [`PriorityStats`]. Returns how many were applied.
    pub fn update(
        &mut self,
        core: &SamplerCore,
        sources: &[i32],
        keys: &[i64],
        priorities: &[f32],
    ) -> u64 {
        let mut applied = 0;
        for ((&s, &k), &p) in sources.iter().zip(keys).zip(priorities) {
            if !(p.is_finite() && p >= 0.0) {
                self.stats.invalid += 1;
                continue;
            }
            let ok = match s {
                0 => self.update_online(k, p),
                s if s > 0 => self.update_offline(core, s as usize - 1, k, p),
                _ => Err(false),
            };
            match ok {
                Ok(()) => applied += 1,
                Err(true) => self.stats.stale += 1,
                Err(false) => self.stats.unknown += 1,
            }
        }
        self.stats.updates += applied;
        self.refresh_stats();
        applied
    }

    /// Err(true): stale; Err(false): unknown.
    fn update_offline(
        &mut self,
        core: &SamplerCore,
        archive: usize,
        key: i64,
        p: f32,
    ) -> Result<(), bool> {
        let o = self.offline.as_mut().ok_or(false)?;
        let t = u64::try_from(key).map_err(|_| false)?;
        let eps = o.by_archive.get(archive).ok_or(false)?;
        let j = eps.partition_point(|e| e.0 <= t);
        if j == 0 {
            return Err(false);
        }
        let first = eps[j - 1].0;
        let mut hit = false;
        for &(f, k, e) in eps[..j].iter().rev().take_while(|e| e.0 == first) {
            let prefix = core.item_prefix(k as usize);
            let (e, off) = (e as usize, t - f);
            if off < prefix[e + 1] - prefix[e] {
                o.trees[k as usize].set((prefix[e] + off) as usize, leaf_value(p, o.alpha));
                hit = true;
            }
        }
        if hit {
            o.max_p = o.max_p.max(p.max(MIN_PRIORITY));
            Ok(())
        } else {
            Err(false)
        }
    }

    fn update_online(&mut self, key: i64, p: f32) -> Result<(), bool> {
        let o = self.online.as_mut().ok_or(false)?;
        let OnlineKind::Prioritized { alpha } = o.kind else { return Err(false) };
        let t = u64::try_from(key).map_err(|_| false)?;
        let tree = o.tree.as_mut().expect("a prioritized ring side has a tree");
        if t < o.evict_to || t >= o.seen {
            return Err(true);
        }
        let slot = (t % tree.len() as u64) as usize;
        if tree.get(slot) <= 0.0 {
            return Err(true);
        }
        tree.set(slot, leaf_value(p, alpha));
        o.max_p = o.max_p.max(p.max(MIN_PRIORITY));
        Ok(())
    }

    /// Brings the ring side up to the ring: complete items enter, items
    /// about to be overwritten leave.
    fn sync(&mut self, core: &SamplerCore) -> Result<(), SampleError> {
        let (Some(o), Some(ring)) = (self.online.as_mut(), core.online()) else { return Ok(()) };
        let (reserved, committed) = ring.cursors()?;
        let cap = ring.capacity();
        let (kind, history) = (&core.config().item.kind, core.history());
        let margin = history as u64 + cap / 16;
        let ring_lo = reserved.saturating_sub(cap);
        let lo = (reserved + history as u64 + margin).saturating_sub(cap);
        if lo > o.evict_to {
            if let Some(tree) = o.tree.as_mut() {
                let (from, to) = (o.evict_to.max(o.seen.saturating_sub(cap)), lo.min(o.seen));
                if to > from && to - from >= cap {
                    tree.clear();
                    o.live = 0;
                } else {
                    for t in from..to {
                        let slot = (t % cap) as usize;
                        if tree.get(slot) > 0.0 {
                            tree.set(slot, 0.0);
                            o.live -= 1;
                        }
                    }
                }
            }
            while o.unserved.first().is_some_and(|&t| t < lo) {
                o.unserved.pop_first();
                self.stats.skipped += 1;
            }
            o.pending.retain(|&t| t >= lo);
            o.evict_to = lo;
        }
        o.seen = o.seen.max(lo);
        let enter = |o: &mut OnlineSide, t: u64| match o.kind {
            OnlineKind::Prioritized { alpha } => {
                let tree = o.tree.as_mut().expect("a prioritized ring side has a tree");
                let slot = (t % cap) as usize;
                if tree.get(slot) <= 0.0 {
                    o.live += 1;
                }
                tree.set(slot, leaf_value(o.max_p, alpha));
            }
            OnlineKind::Fifo | OnlineKind::Lifo => {
                o.unserved.insert(t);
            }
        };
        let mut pending = std::mem::take(&mut o.pending);
        pending.retain(|&t| match ring_item(ring, kind, history, ring_lo, t, &mut o.chain) {
            RingItem::Ready(_) => {
                enter(o, t);
                false
            }
            RingItem::NotYet => true,
            RingItem::Never => false,
        });
        for t in o.seen..committed {
            match ring_item(ring, kind, history, ring_lo, t, &mut o.chain) {
                RingItem::Ready(_) => enter(o, t),
                RingItem::NotYet => pending.push(t),
                RingItem::Never => {}
            }
        }
        o.pending = pending;
        o.seen = o.seen.max(committed);
        Ok(())
    }

    /// Picks the non-uniform sides' items of the batch `t` (its quota and
    /// stream positions set). Takes nothing when it fails; a side that has
    /// too few items yet is [`SampleError::Waiting`].
    pub(crate) fn pick(
        &mut self,
        core: &SamplerCore,
        t: &Ticket,
    ) -> Result<Option<Picks>, SampleError> {
        let weighted = core.config().selectors.weighted();
        if self.offline.is_none() && self.online.is_none() && !weighted {
            return Ok(None);
        }
        let b = t.items();
        let mut picks = Picks {
            prob: if weighted { vec![f32::NAN; b] } else { Vec::new() },
            weight: if weighted { vec![f32::NAN; b] } else { Vec::new() },
            ..Picks::default()
        };
        // Raw IS weights of prioritized items; 1 for the others.
        let mut raw = vec![1.0f64; b];
        let mut plain = false;
        if t.offline > 0 {
            match self.offline.as_ref() {
                Some(o) => {
                    let beta = f64::from(o.sel.beta_at(t.index));
                    // Each item's source and point, then every source's
                    // descents at once (find_many), then the items.
                    let (mut ks, mut us) =
                        (Vec::with_capacity(t.offline), Vec::with_capacity(t.offline));
                    for i in 0..t.offline {
                        let mut rng = pick_rng(self.seed, 2 * (t.offline_base + i as u64));
                        let k = core.pick_source(rng.unit());
                        ks.push(k);
                        us.push(rng.unit() * o.trees[k].total());
                    }
                    let mut vs = vec![0usize; t.offline];
                    if ks.iter().all(|&k| k == ks[0]) {
                        o.trees[ks[0]].find_many(&us, &mut vs);
                    } else {
                        let mut order: Vec<usize> = (0..t.offline).collect();
                        order.sort_by_key(|&i| ks[i]);
                        for group in order.chunk_by(|&a, &b| ks[a] == ks[b]) {
                            let sub: Vec<f64> = group.iter().map(|&i| us[i]).collect();
                            let mut got = vec![0usize; group.len()];
                            o.trees[ks[group[0]]].find_many(&sub, &mut got);
                            group.iter().zip(got).for_each(|(&i, v)| vs[i] = v);
                        }
                    }
                    for (i, (r, p)) in
                        raw.iter_mut().zip(picks.prob.iter_mut()).enumerate().take(t.offline)
                    {
                        let (a, step, span, prob, rel) = core.resolve_pick(&o.trees, ks[i], vs[i]);
                        picks.offline.push((a, step, span));
                        *p = prob as f32;
                        *r = rel.powf(-beta);
                    }
                }
                None => plain = true,
            }
        }
        if t.online > 0 {
            self.sync(core)?;
            let q = t.offline;
            match self.online.as_mut() {
                Some(o) => match o.kind {
                    OnlineKind::Prioritized { .. } => {
                        let tree = o.tree.as_ref().expect("a prioritized ring side has a tree");
                        if o.live == 0 {
                            return Err(SampleError::Waiting("no complete online item yet".into()));
                        }
                        let cap = tree.len() as u64;
                        let beta = f64::from(o.sel.beta_at(t.index));
                        let total = tree.total();
                        let us: Vec<f64> = (0..t.online)
                            .map(|j| {
                                pick_rng(self.seed, 2 * (t.online_base + j as u64) + 1).unit()
                                    * total
                            })
                            .collect();
                        let mut slots = vec![0usize; t.online];
                        tree.find_many(&us, &mut slots);
                        for (j, &slot) in slots.iter().enumerate() {
                            let slot = slot as u64;
                            // The step in the window [evict_to, evict_to + cap) at this slot.
                            let step = o.evict_to + (slot + cap - o.evict_to % cap) % cap;
                            picks.online.push(step);
                            let prob = f64::from(tree.get(slot as usize)) / total;
                            picks.prob[q + j] = prob as f32;
                            raw[q + j] = (o.live as f64 * prob).powf(-beta);
                        }
                    }
                    OnlineKind::Fifo | OnlineKind::Lifo => {
                        if (o.unserved.len() as u64) < t.online as u64 {
                            let order = if o.kind == OnlineKind::Fifo { "FIFO" } else { "LIFO" };
                            return Err(SampleError::Waiting(format!(
                                "{order}: {} complete online \
                                items not yet served; the batch needs {}",
                                o.unserved.len(),
                                t.online
                            )));
                        }
                        for _ in 0..t.online {
                            let s = if o.kind == OnlineKind::Fifo {
                                o.unserved.pop_first()
                            } else {
                                o.unserved.pop_last()
                            };
                            picks.online.push(s.expect("counted above"));
                        }
                        plain = true;
                    }
                },
                None => plain = true,
            }
        }
        if weighted {
            let max = raw
                .iter()
                .copied()
                .fold(if plain { 1.0 } else { 0.0 }, f64::max)
                .max(f64::MIN_POSITIVE);
            picks.uniform_weight = (1.0 / max) as f32;
            for (i, w) in raw.iter().enumerate() {
                if !picks.prob[i].is_nan() {
                    picks.weight[i] = (w / max) as f32;
                }
            }
        }
        self.refresh_stats();
        Ok(Some(picks))
    }

    /// Takes back the picks of a batch that is not served (FIFO/LIFO items
    /// go back to their queue).
    pub(crate) fn unpick(&mut self, picks: &Picks) {
        if let Some(o) = self.online.as_mut() {
            if matches!(o.kind, OnlineKind::Fifo | OnlineKind::Lifo) {
                for &s in &picks.online {
                    if s >= o.evict_to {
                        o.unserved.insert(s);
                    }
                }
            }
        }
    }
}

/// The first bytes of a saved priority state.
pub(crate) const PRIORITY_MAGIC: [u8; 8] = *b"RAEDPRI1";

/// An offline source as a saved state names it: (archive id, items, a
/// digest of its episode spans).
type SavedSource = (String, u64, u64);

/// Why a saved priority state cannot be restored onto a stream.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PriorityStateError {
    #[error("not a raed priority state (bad magic or too short)")]
    NotPriorityState,
    #[error("damaged: {0}")]
    Damaged(&'static str),
    #[error("damaged header: {0}")]
    Header(#[source] serde_json::Error),
    /// Sound, but saved for another stream (selection, alpha or sides).
    #[error("{0}")]
    OtherStream(String),
}

/// What a saved priority state's header records (JSON), before the leaves.
#[derive(Serialize, Deserialize)]
struct SavedHeader {
    /// Alpha, the largest priority, and the offline sources the trees
    /// belong to, in order.
    offline: Option<(f32, f32, Vec<SavedSource>)>,
    /// The ring side: kind, alpha, max priority, ring path, capacity,
    /// seen, evict_to, live, pending, unserved.
    online: Option<SavedRing>,
    stats: PriorityStats,
}

#[derive(Serialize, Deserialize)]
struct SavedRing {
    kind: String,
    alpha: f32,
    max_p: f32,
    ring: PathBuf,
    capacity: u64,
    seen: u64,
    evict_to: u64,
    live: u64,
    pending: u64,
    unserved: u64,
}

/// What a restore did.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RestoreReport {
    pub offline_items: u64,
    /// "restored", "none" or why the ring side starts over.
    pub online: String,
}

fn spans_digest(archive: &str, episodes: &[EpisodeSpan]) -> u64 {
    let mut h = crc32c::crc32c(archive.as_bytes()) as u64;
    for e in episodes {
        h = h.wrapping_mul(0x100_0000_01b3) ^ e.first.wrapping_mul(31).wrapping_add(e.len);
    }
    h
}

fn kind_name(k: OnlineKind) -> &'static str {
    match k {
        OnlineKind::Prioritized { .. } => "prioritized",
        OnlineKind::Fifo => "fifo",
        OnlineKind::Lifo => "lifo",
    }
}

impl Picker {
    /// The stream's priority state as bytes: magic, header length (u32),
    /// the JSON header, the offline trees' leaves (f32), the ring tree's
    /// leaves, the pending and unserved ring steps (u64), a CRC32C of all
    /// of it.
    pub(crate) fn save(&self, core: &SamplerCore) -> Vec<u8> {
        let ids: Vec<String> = core
            .offline()
            .map(|o| o.archives.iter().map(|a| a.id().to_string()).collect())
            .unwrap_or_default();
        let header = SavedHeader {
            offline: self.offline.as_ref().map(|o| {
                let sources = core
                    .item_sources()
                    .zip(&o.trees)
                    .map(|((a, _, eps), t)| {
                        (ids[a].clone(), t.len() as u64, spans_digest(&ids[a], eps))
                    })
                    .collect();
                (o.alpha, o.max_p, sources)
            }),
            online: self.online.as_ref().zip(core.online()).map(|(o, ring)| SavedRing {
                kind: kind_name(o.kind).into(),
                alpha: if let OnlineKind::Prioritized { alpha } = o.kind { alpha } else { 0.0 },
                max_p: o.max_p,
                ring: ring.path().to_path_buf(),
                capacity: ring.capacity(),
                seen: o.seen,
                evict_to: o.evict_to,
                live: o.live,
                pending: o.pending.len() as u64,
                unserved: o.unserved.len() as u64,
            }),
            stats: self.stats.clone(),
        };
        let json = serde_json::to_vec(&header).expect("the header serialises");
        let mut out = Vec::with_capacity(16 + json.len() + self.stats.bytes as usize);
        out.extend_from_slice(&PRIORITY_MAGIC);
        out.extend_from_slice(&(json.len() as u32).to_le_bytes());
        out.extend_from_slice(&json);
        let leaves = |out: &mut Vec<u8>, t: &SumTree| {
            t.leaves().iter().for_each(|v| out.extend_from_slice(&v.to_le_bytes()))
        };
        if let Some(o) = &self.offline {
            o.trees.iter().for_each(|t| leaves(&mut out, t));
        }
        if let Some(o) = &self.online {
            if let Some(t) = &o.tree {
                leaves(&mut out, t);
            }
            o.pending
                .iter()
                .chain(o.unserved.iter())
                .for_each(|s| out.extend_from_slice(&s.to_le_bytes()));
        }
        let crc = crc32c::crc32c(&out);
        out.extend_from_slice(&crc.to_le_bytes());
        out
    }

    /// Restores what [`Picker::save`] wrote, for the same offline
    /// selection (else a clear error, and nothing changes). The ring side
    /// is restored only onto the same live ring (same file and capacity,
    /// not behind what was saved); otherwise it starts over, empty, new
    /// items entering at the initial priority (the report says why).
    pub(crate) fn restore(
        &mut self,
        core: &SamplerCore,
        b: &[u8],
    ) -> Result<RestoreReport, PriorityStateError> {
        if b.len() < 16 || b[..8] != PRIORITY_MAGIC {
            return Err(PriorityStateError::NotPriorityState);
        }
        let (body, crc) = b.split_at(b.len() - 4);
        if crc32c::crc32c(body) != u32::from_le_bytes(crc.try_into().expect("4 bytes")) {
            return Err(PriorityStateError::Damaged("its checksum does not match"));
        }
        let hl = u32::from_le_bytes(body[8..12].try_into().expect("4 bytes")) as usize;
        let json = body
            .get(12..12 + hl)
            .ok_or(PriorityStateError::Damaged("the header runs past the end"))?;
        let h: SavedHeader = serde_json::from_slice(json).map_err(PriorityStateError::Header)?;
        let mut rest = &body[12 + hl..];
        let mut take = |n: usize| -> Result<&[u8], PriorityStateError> {
            if rest.len() < n {
                return Err(PriorityStateError::Damaged("shorter than its header says"));
            }
            let (a, r) = rest.split_at(n);
            rest = r;
            Ok(a)
        };
        let f32s = |x: &[u8]| -> Vec<f32> {
            x.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes"))).collect()
        };
        let u64s = |x: &[u8]| -> Vec<u64> {
            x.chunks_exact(8).map(|c| u64::from_le_bytes(c.try_into().expect("8 bytes"))).collect()
        };
        // Offline: the same sources, or an error.
        let ids: Vec<String> = core
            .offline()
            .map(|o| o.archives.iter().map(|a| a.id().to_string()).collect())
            .unwrap_or_default();
        let mut new_trees = Vec::new();
        let mut offline_items = 0;
        match (&self.offline, &h.offline) {
            (None, None) => {}
            (Some(o), Some((alpha, _, sources))) => {
                if *alpha != o.alpha {
                    return Err(PriorityStateError::OtherStream(format!(
                        "saved with offline alpha {alpha}; this stream's is {}",
                        o.alpha
                    )));
                }
                let ours: Vec<SavedSource> = core
                    .item_sources()
                    .zip(&o.trees)
                    .map(|((a, _, eps), t)| {
                        (ids[a].clone(), t.len() as u64, spans_digest(&ids[a], eps))
                    })
                    .collect();
                if &ours != sources {
                    return Err(PriorityStateError::OtherStream(format!(
                        "saved for another offline selection ({} sources, first {:?}); this stream \
                            has {} (first {:?})",
                        sources.len(),
                        sources.first().map(|s| (&s.0, s.1)),
                        ours.len(),
                        ours.first().map(|s| (&s.0, s.1))
                    )));
                }
                for (_, n, _) in sources {
                    let v = f32s(take(*n as usize * 4)?);
                    if v.iter().any(|x| !(x.is_finite() && *x > 0.0)) {
                        return Err(PriorityStateError::Damaged(
                            "an offline priority is not a positive number",
                        ));
                    }
                    offline_items += v.len() as u64;
                    let mut t = SumTree::new(v.len(), 0.0);
                    t.set_all(&v);
                    new_trees.push(t);
                }
            }
            (Some(_), None) => {
                return Err(PriorityStateError::OtherStream(
                    "saved by a stream whose offline side was not prioritized".into(),
                ))
            }
            (None, Some(_)) => {
                return Err(PriorityStateError::OtherStream(
                    "saved by a stream with a prioritized offline side; this one's is not".into(),
                ))
            }
        }
        // The ring side.
        let mut online = "none".to_string();
        let mut new_online = None;
        if let (Some(o), Some(r), Some(ring)) = (&self.online, &h.online, core.online()) {
            let committed = ring.committed();
            let why = if r.kind != kind_name(o.kind) {
                Some(format!(
                    "saved as {}, this stream's ring side is {}",
                    r.kind,
                    kind_name(o.kind)
                ))
            } else if r.ring != ring.path() || r.capacity != ring.capacity() {
                Some("saved for another ring".to_string())
            } else if r.seen > committed {
                Some(format!(
                    "the ring holds {committed} steps, fewer than the {} saved (a new ring)",
                    r.seen
                ))
            } else if matches!(o.kind, OnlineKind::Prioritized { alpha } if alpha != r.alpha) {
                Some(format!("saved with online alpha {}", r.alpha))
            } else {
                None
            };
            let tree = match (&o.tree, why.is_none()) {
                (Some(_), true) => {
                    let v = f32s(take(r.capacity as usize * 4)?);
                    if v.iter().any(|x| !(x.is_finite() && *x >= 0.0)) {
                        return Err(PriorityStateError::Damaged(
                            "a ring priority is not a number >= 0",
                        ));
                    }
                    let mut t = SumTree::new(v.len(), 0.0);
                    t.set_all(&v);
                    Some(t)
                }
                _ => None,
            };
            match why {
                Some(w) => online = format!("started over: {w}"),
                None => {
                    let pending = u64s(take(r.pending as usize * 8)?);
                    let unserved = u64s(take(r.unserved as usize * 8)?);
                    new_online =
                        Some((tree, r.max_p, r.seen, r.evict_to, r.live, pending, unserved));
                    online = "restored".into();
                }
            }
        }
        // Everything checked: apply.
        if let Some(o) = self.offline.as_mut() {
            o.trees = new_trees;
            o.max_p = h.offline.as_ref().map_or(o.max_p, |x| x.1);
        }
        if let (Some(o), Some((tree, max_p, seen, evict_to, live, pending, unserved))) =
            (self.online.as_mut(), new_online)
        {
            if tree.is_some() {
                o.tree = tree;
            }
            (o.max_p, o.seen, o.evict_to, o.live, o.pending) =
                (max_p, seen, evict_to, live, pending);
            o.unserved = unserved.into_iter().collect();
        }
        self.stats = PriorityStats { bytes: 0, ..h.stats };
        self.refresh_stats();
        Ok(RestoreReport { offline_items, online })
    }
}

#[cfg(test)]
#[path = "picks_tests.rs"]
mod tests;
