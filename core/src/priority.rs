//! Selectors: how each side of a stream (the offline set, the online ring)
//! picks its items. `uniform` is the default; `prioritized` is prioritized
//! experience replay (Schaul et al., 2016): item i is drawn with
//! probability p_i^α / Σ p^α and carries the importance-sampling weight
//! (N·P(i))^-β, normalised by the batch's largest weight; `fifo` and `lifo`
//! serve each complete online item once, oldest or newest first.
//!
//! Priorities live in a sum tree (`SumTree`): leaves hold p^α as f32 (4 bytes per
//! item), and blocks of 16 leaves are summed in f64 in a binary tree, so a
//! draw and an update cost O(log n) and 1e8 items take about 535 MB
//! (`SumTree::bytes_for`).
//! Block sums are recomputed from their leaves on every update (no drift),
//! so a tree's state depends only on the sequence of updates.

use serde::{Deserialize, Serialize};
use std::fmt;
use thiserror::Error;

/// Priorities below this count as this, so every item stays reachable.
pub(crate) const MIN_PRIORITY: f32 = 1e-6;

/// How one side of a stream picks its items.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Selector {
    /// Every item equally likely (within each offline source's share).
    #[default]
    Uniform,
    /// Prioritized replay: P(i) ∝ p_i^alpha; IS weights with exponent
    /// beta, annealed linearly to `beta_final` over `beta_batches` batches
    /// (constant when `beta_batches` is 0).
    Prioritized {
        alpha: f32,
        beta: f32,
        #[serde(default)]
        beta_final: Option<f32>,
        #[serde(default)]
        beta_batches: u64,
    },
    /// Online only: each complete item once, oldest first (a queue).
    Fifo,
    /// Online only: each complete item once, newest first (a stack).
    Lifo,
}

impl Selector {
    /// Schaul et al.'s proportional variant: α = 0.6, β = 0.4.
    pub const PRIORITIZED: Selector =
        Selector::Prioritized { alpha: 0.6, beta: 0.4, beta_final: None, beta_batches: 0 };

    pub fn is_prioritized(&self) -> bool {
        matches!(self, Selector::Prioritized { .. })
    }

    /// β for batch `index` of the stream.
    pub fn beta_at(&self, index: u64) -> f32 {
        match *self {
            Selector::Prioritized { beta, beta_final, beta_batches, .. } => match beta_final {
                Some(end) if beta_batches > 0 => {
                    let f = (index as f64 / beta_batches as f64).min(1.0) as f32;
                    beta + (end - beta) * f
                }
                _ => beta,
            },
            _ => 0.0,
        }
    }

    pub fn validate(&self) -> Result<(), SelectorError> {
        if let Selector::Prioritized { alpha, beta, beta_final, .. } = *self {
            if !(alpha.is_finite() && (0.0..=10.0).contains(&alpha)) {
                return Err(SelectorError::OutOfRange {
                    name: "alpha",
                    value: alpha,
                    min: 0.0,
                    max: 10.0,
                });
            }
            for (name, b) in [("beta", Some(beta)), ("beta_final", beta_final)] {
                if let Some(b) = b {
                    if !(b.is_finite() && (0.0..=1.0).contains(&b)) {
                        return Err(SelectorError::OutOfRange {
                            name,
                            value: b,
                            min: 0.0,
                            max: 1.0,
                        });
                    }
                }
            }
        }
        Ok(())
    }
}

/// Why a selector's text or values are refused.
#[derive(Debug, Error, PartialEq)]
#[non_exhaustive]
pub enum SelectorError {
    #[error("prioritized: {name} = {value}; must be in [{min}, {max}]")]
    OutOfRange { name: &'static str, value: f32, min: f32, max: f32 },
    #[error("selector `{text}`: `{pair}` is not key=value")]
    NotKeyValue { text: String, pair: String },
    #[error("selector `{text}`: {key} = `{value}`: {reason}")]
    BadValue { text: String, key: String, value: String, reason: String },
    #[error(
        "selector `{text}`: unknown parameter `{key}` (alpha, beta, beta_final, beta_batches)"
    )]
    UnknownParameter { text: String, key: String },
    #[error("unknown selector `{name}` (uniform, prioritized[:alpha=..,beta=..], fifo, lifo)")]
    Unknown { name: String },
    #[error("selector `{name}` takes no parameters")]
    NoParameters { name: String },
    #[error("the offline side cannot be `{0}`: FIFO and LIFO apply to the online ring")]
    OfflineOrder(Selector),
}

impl fmt::Display for Selector {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            Selector::Uniform => write!(f, "uniform"),
            Selector::Fifo => write!(f, "fifo"),
            Selector::Lifo => write!(f, "lifo"),
            Selector::Prioritized { alpha, beta, beta_final, beta_batches } => {
                write!(f, "prioritized:alpha={alpha},beta={beta}")?;
                if let Some(e) = beta_final {
                    write!(f, ",beta_final={e},beta_batches={beta_batches}")?;
                }
                Ok(())
            }
        }
    }
}

impl std::str::FromStr for Selector {
    type Err = SelectorError;
    /// `uniform`, `fifo`, `lifo`, `prioritized` (α 0.6, β 0.4) or
    /// `prioritized:alpha=A,beta=B[,beta_final=C,beta_batches=N]`.
    fn from_str(s: &str) -> Result<Selector, SelectorError> {
        let (name, args) = s.trim().split_once(':').unwrap_or((s.trim(), ""));
        let sel = match name {
            "uniform" => Selector::Uniform,
            "fifo" => Selector::Fifo,
            "lifo" => Selector::Lifo,
            "prioritized" | "per" => {
                let Selector::Prioritized { mut alpha, mut beta, mut beta_final, mut beta_batches } =
                    Selector::PRIORITIZED
                else {
                    unreachable!()
                };
                for kv in args.split(',').map(str::trim).filter(|x| !x.is_empty()) {
                    let (k, v) = kv.split_once('=').ok_or_else(|| SelectorError::NotKeyValue {
                        text: s.into(),
                        pair: kv.into(),
                    })?;
                    let bad = |e: &dyn fmt::Display| SelectorError::BadValue {
                        text: s.into(),
                        key: k.trim().into(),
                        value: v.trim().into(),
                        reason: e.to_string(),
                    };
                    match k.trim() {
                        "alpha" => alpha = v.trim().parse().map_err(|e| bad(&e))?,
                        "beta" => beta = v.trim().parse().map_err(|e| bad(&e))?,
                        "beta_final" => beta_final = Some(v.trim().parse().map_err(|e| bad(&e))?),
                        "beta_batches" => beta_batches = v.trim().parse().map_err(|e| bad(&e))?,
                        other => {
                            return Err(SelectorError::UnknownParameter {
                                text: s.into(),
                                key: other.into(),
                            })
                        }
                    }
                }
                Selector::Prioritized { alpha, beta, beta_final, beta_batches }
            }
            other => return Err(SelectorError::Unknown { name: other.into() }),
        };
        if !args.is_empty() && !sel.is_prioritized() {
            return Err(SelectorError::NoParameters { name: name.into() });
        }
        sel.validate()?;
        Ok(sel)
    }
}

/// The selectors of a stream's two sides.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Selectors {
    #[serde(default)]
    pub offline: Selector,
    #[serde(default)]
    pub online: Selector,
}

impl Selectors {
    pub fn uniform() -> Selectors {
        Selectors::default()
    }
    /// The same selector on both sides (FIFO and LIFO apply to the ring
    /// only; the offline side then stays uniform).
    pub fn both(s: Selector) -> Selectors {
        let offline =
            if matches!(s, Selector::Fifo | Selector::Lifo) { Selector::Uniform } else { s };
        Selectors { offline, online: s }
    }
    /// Whether batches carry `weight` and `prob` arrays.
    pub fn weighted(&self) -> bool {
        self.offline.is_prioritized() || self.online.is_prioritized()
    }
    pub fn validate(&self) -> Result<(), SelectorError> {
        if matches!(self.offline, Selector::Fifo | Selector::Lifo) {
            return Err(SelectorError::OfflineOrder(self.offline));
        }
        self.offline.validate()?;
        self.online.validate()
    }
}

/// Leaves per block of a [`SumTree`].
const BLOCK: usize = 16;

/// A sum tree over `n` non-negative f32 leaves; see the module doc.
#[derive(Clone, Debug)]
pub(crate) struct SumTree {
    leaves: Vec<f32>,
    /// Heap layout: node 1 is the root, `nodes[nb + b]` block b's sum.
    nodes: Vec<f64>,
    nb: usize,
}

impl SumTree {
    /// `n` leaves, each `value`.
    pub fn new(n: usize, value: f32) -> SumTree {
        let nb = n.div_ceil(BLOCK).max(1).next_power_of_two();
        let mut t = SumTree { leaves: vec![value; n], nodes: vec![0.0; 2 * nb], nb };
        for b in 0..n.div_ceil(BLOCK) {
            t.nodes[nb + b] = t.block_sum(b);
        }
        for i in (1..nb).rev() {
            t.nodes[i] = t.nodes[2 * i] + t.nodes[2 * i + 1];
        }
        t
    }

    pub fn len(&self) -> usize {
        self.leaves.len()
    }
    /// Bytes held.
    pub fn bytes(&self) -> usize {
        self.leaves.len() * 4 + self.nodes.len() * 8
    }
    /// Bytes a tree of `n` leaves holds.
    #[cfg(test)]
    fn bytes_for(n: usize) -> usize {
        n * 4 + 2 * n.div_ceil(BLOCK).max(1).next_power_of_two() * 8
    }
    pub fn total(&self) -> f64 {
        self.nodes[1]
    }
    pub fn get(&self, i: usize) -> f32 {
        self.leaves[i]
    }
    /// The leaves, in order.
    pub fn leaves(&self) -> &[f32] {
        &self.leaves
    }

    fn block_sum(&self, b: usize) -> f64 {
        let end = ((b + 1) * BLOCK).min(self.leaves.len());
        self.leaves[b * BLOCK..end].iter().map(|&v| f64::from(v)).sum()
    }

    /// Sets leaf `i` to `v` (finite, >= 0).
    pub fn set(&mut self, i: usize, v: f32) {
        debug_assert!(v.is_finite() && v >= 0.0);
        self.leaves[i] = v;
        let b = i / BLOCK;
        let mut k = self.nb + b;
        self.nodes[k] = self.block_sum(b);
        while k > 1 {
            k /= 2;
            self.nodes[k] = self.nodes[2 * k] + self.nodes[2 * k + 1];
        }
    }

    /// Every leaf from `values` (as many as the tree has), sums rebuilt.
    pub(crate) fn set_all(&mut self, values: &[f32]) {
        self.leaves.copy_from_slice(values);
        for b in 0..self.leaves.len().div_ceil(BLOCK) {
            self.nodes[self.nb + b] = self.block_sum(b);
        }
        for i in (1..self.nb).rev() {
            self.nodes[i] = self.nodes[2 * i] + self.nodes[2 * i + 1];
        }
    }

    /// Every leaf to 0.
    pub fn clear(&mut self) {
        self.leaves.iter_mut().for_each(|v| *v = 0.0);
        self.nodes.iter_mut().for_each(|v| *v = 0.0);
    }

    /// The leaf whose cumulative range holds `u` (in `[0, total)`): leaf i
    /// with probability `leaf_i / total` for a uniform `u`. Never a zero
    /// leaf while the total is positive. `None` when the total is 0.
    #[cfg(test)]
    fn find(&self, u: f64) -> Option<usize> {
        if self.total() <= 0.0 {
            return None;
        }
        let mut u = u.max(0.0);
        let mut k = 1;
        while k < self.nb {
            let (l, r) = (self.nodes[2 * k], self.nodes[2 * k + 1]);
            if u < l || r <= 0.0 {
                // (Rounding can leave u at or past l with nothing right.)
                u = u.min(l);
                k *= 2;
            } else {
                u -= l;
                k = 2 * k + 1;
            }
        }
        self.scan_block(k - self.nb, u)
    }

    /// The leaf of block `b` whose cumulative range holds `u` (the block's
    /// last positive leaf if rounding left `u` past them).
    #[inline]
    fn scan_block(&self, b: usize, u: f64) -> Option<usize> {
        let end = ((b + 1) * BLOCK).min(self.leaves.len());
        let mut acc = 0.0f64;
        let mut last = None;
        for i in b * BLOCK..end {
            let v = self.leaves[i];
            if v > 0.0 {
                acc += f64::from(v);
                last = Some(i);
                if u < acc {
                    return Some(i);
                }
            }
        }
        last
    }

    /// [`SumTree::find`] of every `us[i]` into `out[i]`, the descents run
    /// level by level across all of them so that their cache misses
    /// overlap (a batch's draws from a large tree). The same leaves as
    /// `find`, one by one. False (and `out` untouched) when the total is 0.
    pub(crate) fn find_many(&self, us: &[f64], out: &mut [usize]) -> bool {
        if self.total() <= 0.0 {
            return false;
        }
        let n = us.len().min(out.len());
        let mut st: Vec<(usize, f64)> = us[..n].iter().map(|&u| (1usize, u.max(0.0))).collect();
        let mut k0 = 1;
        while k0 < self.nb {
            for (k, u) in st.iter_mut() {
                let (l, r) = (self.nodes[2 * *k], self.nodes[2 * *k + 1]);
                if *u < l || r <= 0.0 {
                    *u = u.min(l);
                    *k *= 2;
                } else {
                    *u -= l;
                    *k = 2 * *k + 1;
                }
                // The next level's pair, or the leaf block (wrapping_add:
                // a hint, never dereferenced here).
                let next = if *k < self.nb {
                    self.nodes.as_ptr().wrapping_add(2 * *k) as *const u8
                } else {
                    self.leaves.as_ptr().wrapping_add((*k - self.nb) * BLOCK) as *const u8
                };
                crate::prefetch::prefetch(next);
            }
            k0 *= 2;
        }
        for (o, &(k, u)) in out.iter_mut().zip(&st) {
            *o = self.scan_block(k - self.nb, u).expect("a positive total reaches a positive leaf");
        }
        true
    }
}

/// `p` as a leaf value: `max(p, MIN_PRIORITY)^alpha`.
pub(crate) fn leaf_value(p: f32, alpha: f32) -> f32 {
    (f64::from(p.max(MIN_PRIORITY)).powf(f64::from(alpha)) as f32).max(f32::MIN_POSITIVE)
}

/// What a stream's priority updates did, and what its selectors hold.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PriorityStats {
    /// Bytes of priority state (sum trees, FIFO/LIFO queues).
    pub bytes: u64,
    /// Updates applied.
    pub updates: u64,
    /// Updates for keys this stream no longer holds (ring slots overwritten)
    /// or never served: dropped.
    pub stale: u64,
    /// Updates for keys of no source of this stream (or of a side that is
    /// not prioritized): dropped.
    pub unknown: u64,
    /// Updates with a NaN, infinite or negative priority: dropped.
    pub invalid: u64,
    /// FIFO/LIFO items overwritten in the ring before they were served.
    pub skipped: u64,
    /// Largest priority seen per side (new items enter at it).
    pub max_offline: f32,
    pub max_online: f32,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tree_sums_and_finds() {
        let mut t = SumTree::new(1000, 1.0);
        assert_eq!(t.total(), 1000.0);
        assert_eq!(t.find(0.0), Some(0));
        assert_eq!(t.find(999.5), Some(999));
        assert_eq!(t.find(1e9), Some(999));
        t.set(999, 0.0);
        assert_eq!(t.find(1e9), Some(998));
        t.set(500, 101.0);
        assert_eq!(t.total(), 1000.0 - 1.0 + 100.0);
        assert_eq!(t.find(500.0), Some(500));
        assert_eq!(t.find(600.9), Some(500));
        assert_eq!(t.find(601.0), Some(501));
        t.clear();
        assert_eq!(t.find(0.5), None);
        t.set(3, 2.0);
        for u in [0.0, 1.0, 1.999, 5.0] {
            assert_eq!(t.find(u), Some(3));
        }
        let one = SumTree::new(1, 0.5);
        assert_eq!(one.find(0.2), Some(0));
        // find_many is find, item by item, on trees with zero leaves too.
        let mut rng = crate::rng::Rng::new(3);
        for n in [1usize, 5, 16, 17, 1000, 4099] {
            let mut t = SumTree::new(n, 0.0);
            for i in 0..n {
                if rng.below(3) > 0 {
                    t.set(i, (rng.unit() * 5.0) as f32);
                }
            }
            let mut out = vec![0; 300];
            if !t.find_many(&[0.5], &mut out[..1]) {
                assert_eq!(t.total(), 0.0);
                continue;
            }
            let us: Vec<f64> = (0..300).map(|_| rng.unit() * t.total() * 1.001).collect();
            assert!(t.find_many(&us, &mut out));
            for (u, o) in us.iter().zip(&out) {
                assert_eq!(t.find(*u), Some(*o), "n {n} u {u}");
            }
        }
        for n in [1, 15, 16, 17, 1000, 123_457] {
            assert_eq!(SumTree::new(n, 1.0).bytes(), SumTree::bytes_for(n));
        }
        assert!(
            SumTree::bytes_for(100_000_000) < 600 << 20,
            "1e8 items in {} bytes",
            SumTree::bytes_for(100_000_000)
        );
    }

    #[test]
    fn selectors_parse_and_validate() {
        assert_eq!("uniform".parse::<Selector>().unwrap(), Selector::Uniform);
        assert_eq!("per".parse::<Selector>().unwrap(), Selector::PRIORITIZED);
        let s: Selector =
            "prioritized:alpha=0.7,beta=0.5,beta_final=1,beta_batches=10".parse().unwrap();
        assert_eq!(s.beta_at(0), 0.5);
        assert_eq!(s.beta_at(5), 0.75);
        assert_eq!(s.beta_at(50), 1.0);
        assert_eq!(s.to_string().parse::<Selector>().unwrap(), s);
        for bad in [
            "prioritized:alpha=nan",
            "prioritized:beta=2",
            "fifo:alpha=1",
            "median",
            "prioritized:gamma=1",
            "prioritized:alpha",
        ] {
            assert!(bad.parse::<Selector>().is_err(), "{bad}");
        }
        assert!(Selectors { offline: Selector::Fifo, online: Selector::Uniform }
            .validate()
            .is_err());
        assert_eq!(Selectors::both(Selector::Lifo).offline, Selector::Uniform);
        let j = serde_json::to_string(&Selectors::both(Selector::PRIORITIZED)).unwrap();
        assert_eq!(
            serde_json::from_str::<Selectors>(&j).unwrap(),
            Selectors::both(Selector::PRIORITIZED)
        );
        assert!(serde_json::from_str::<Selector>(
            r#"{"kind":"prioritized","alpha":1,"beta":1,"x":1}"#
        )
        .is_err());
    }
}
