//! Offline data selection: which archives (by id, name, tag or lineage) and
//! which of their episodes (all; first or last by position; a seeded
//! uniform subset; a return quantile range) a stream replays, and with what
//! weight. A resolved [`OfflineSet`] is a pure function of the selection and
//! the archives' contents.

use crate::archive::{Archive, ArchiveError, ArchiveMeta, EpisodeRecord, SealInfo};
use crate::rng::{derive_seed, Rng};
use serde::{Deserialize, Serialize};
use std::collections::HashSet;
use std::fmt;
use std::sync::Arc;
use thiserror::Error;

#[derive(Debug, Error)]
#[non_exhaustive]
pub enum SelectError {
    #[error("source {source_index}: {what}")]
    Invalid { source_index: usize, what: String },
    #[error("source {source_index}: no archive matches {selector}")]
    NoArchive { source_index: usize, selector: String },
    #[error("weights must be given for every source or for none")]
    MixedWeights,
    #[error(transparent)]
    Archive(#[from] ArchiveError),
}

/// Which archives a source takes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum ArchiveSelector {
    /// Every archive given.
    All,
    /// Archives by id (a unique prefix of an id also matches).
    Ids(Vec<String>),
    /// Archives by experiment name.
    Names(Vec<String>),
    /// Archives carrying any of these tags.
    Tags(Vec<String>),
    /// The archive with this id or name and every archive it replayed,
    /// transitively (its lineage of RaE iterations).
    Lineage(String),
}

impl fmt::Display for ArchiveSelector {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ArchiveSelector::All => write!(f, "all archives"),
            ArchiveSelector::Ids(v) => write!(f, "ids {v:?}"),
            ArchiveSelector::Names(v) => write!(f, "names {v:?}"),
            ArchiveSelector::Tags(v) => write!(f, "tags {v:?}"),
            ArchiveSelector::Lineage(v) => write!(f, "the lineage of {v:?}"),
        }
    }
}

/// An amount of episodes: a fraction of them or a count.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum Amount {
    Fraction(f64),
    Count(u64),
}

impl Amount {
    fn of(self, total: usize) -> usize {
        match self {
            Amount::Fraction(f) => ((f * total as f64).round() as usize).min(total),
            Amount::Count(c) => (c as usize).min(total),
        }
    }
}

/// Which episodes of each selected archive.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum EpisodeFilter {
    #[default]
    All,
    /// The earliest episodes by position (the paper's low-return regime).
    First(Amount),
    /// The latest episodes by position (the high-return regime).
    Last(Amount),
    /// A uniform random subset of `count` episodes, drawn with `seed`
    /// (the mixed regime).
    Uniform { count: u64, seed: u64 },
    /// Episodes whose return rank lies in the quantile range `[lo, hi)`
    /// (`hi = 1` includes the best).
    ReturnQuantile { lo: f64, hi: f64 },
}

impl fmt::Display for EpisodeFilter {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let amount = |a: &Amount| match a {
            Amount::Fraction(x) => format!("{}%", x * 100.0),
            Amount::Count(c) => format!("{c} episodes"),
        };
        match self {
            EpisodeFilter::All => write!(f, "all"),
            EpisodeFilter::First(a) => write!(f, "first {}", amount(a)),
            EpisodeFilter::Last(a) => write!(f, "last {}", amount(a)),
            EpisodeFilter::Uniform { count, seed } => write!(f, "uniform {count} (seed {seed})"),
            EpisodeFilter::ReturnQuantile { lo, hi } => write!(f, "return quantiles [{lo}, {hi})"),
        }
    }
}

/// One source of offline data.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SourceSpec {
    pub archives: ArchiveSelector,
    #[serde(default)]
    pub episodes: EpisodeFilter,
    /// Share of offline items (relative to the other sources). Default:
    /// proportional to the selected steps.
    #[serde(default)]
    pub weight: Option<f64>,
}

impl SourceSpec {
    pub fn all() -> SourceSpec {
        SourceSpec { archives: ArchiveSelector::All, episodes: EpisodeFilter::All, weight: None }
    }
}

/// A full offline selection: any number of sources.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Selection {
    pub sources: Vec<SourceSpec>,
}

/// One selected episode: where its steps are and how it ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct EpisodeSpan {
    /// Its first step in the archive's columns.
    pub first: u64,
    /// Its steps, the final observation included (>= 1).
    pub len: u64,
    pub terminal: bool,
}

impl EpisodeSpan {
    /// Index of its last step.
    pub fn last(&self) -> u64 {
        self.first + self.len - 1
    }
}

/// One selected archive with its chosen episodes.
#[derive(Debug)]
pub struct OfflineSource {
    /// Index into [`OfflineSet::archives`].
    pub archive: usize,
    /// Index of the [`SourceSpec`] that chose it.
    pub spec: usize,
    /// The chosen episodes, in position order.
    pub episodes: Vec<EpisodeSpan>,
    /// Steps in the chosen episodes.
    pub steps: u64,
    /// Normalised share of offline items.
    pub weight: f64,
}

/// The resolved offline data of a stream.
#[derive(Debug)]
pub struct OfflineSet {
    pub archives: Vec<Arc<Archive>>,
    pub sources: Vec<OfflineSource>,
}

/// What choosing archives looks at: an archive's id and metadata. Both an
/// open [`Archive`] and a [`Listing`] (its `meta.json` alone, nothing
/// mapped) have them, so that a daemon of many archives can choose first
/// and map only what it chose ([`chosen`]).
pub trait Listed: Clone {
    fn id(&self) -> &str;
    fn meta(&self) -> &ArchiveMeta;
}

impl Listed for Arc<Archive> {
    fn id(&self) -> &str {
        Archive::id(self)
    }
    fn meta(&self) -> &ArchiveMeta {
        Archive::meta(self)
    }
}

/// An archive as its `meta.json` and `seal.json` describe it, read
/// without mapping anything.
#[derive(Clone, Debug)]
pub struct Listing {
    pub dir: std::path::PathBuf,
    pub meta: Arc<ArchiveMeta>,
    pub seal: Option<SealInfo>,
}

impl Listing {
    /// Reads (and checks) the archive's `meta.json` and `seal.json`.
    pub fn read(dir: &std::path::Path) -> Result<Listing, ArchiveError> {
        let meta = crate::archive::read_meta(dir)?;
        let seal = crate::archive::read_seal(dir)?;
        Ok(Listing { dir: dir.to_path_buf(), meta: Arc::new(meta), seal })
    }
}

impl Listed for Listing {
    fn id(&self) -> &str {
        &self.meta.id
    }
    fn meta(&self) -> &ArchiveMeta {
        &self.meta
    }
}

/// Every archive some source of `selection` chooses among `candidates`
/// (their lineages included), each once, in id order: what must be open
/// to resolve the selection ([`OfflineSet::resolve`] over these gives what
/// it gives over every candidate).
pub fn chosen<A: Listed>(selection: &Selection, candidates: &[A]) -> Vec<A> {
    let mut out: Vec<A> =
        selection.sources.iter().flat_map(|s| select_archives(&s.archives, candidates)).collect();
    out.sort_by(|a, b| a.id().cmp(b.id()));
    out.dedup_by(|a, b| a.id() == b.id());
    out
}

/// The archives an id names: the one with exactly that id, else the one
/// whose id it is a prefix of, if exactly one is.
fn by_id<A: Listed>(candidates: &[A], id: &str) -> Vec<A> {
    if let Some(a) = candidates.iter().find(|a| a.id() == id) {
        return vec![a.clone()];
    }
    let p: Vec<A> = candidates.iter().filter(|a| a.id().starts_with(id)).cloned().collect();
    if p.len() == 1 {
        p
    } else {
        Vec::new()
    }
}

impl OfflineSet {
    /// Resolves a selection against candidate archives (typically every
    /// archive under a data root).
    pub fn resolve(
        selection: &Selection,
        candidates: &[Arc<Archive>],
    ) -> Result<OfflineSet, SelectError> {
        let weighted = selection.sources.iter().filter(|s| s.weight.is_some()).count();
        if weighted != 0 && weighted != selection.sources.len() {
            return Err(SelectError::MixedWeights);
        }
        // Candidates in id order, each once: the result does not depend on
        // the order the caller lists them in.
        let mut sorted: Vec<Arc<Archive>> = candidates.to_vec();
        sorted.sort_by(|a, b| a.id().cmp(b.id()));
        sorted.dedup_by(|a, b| a.id() == b.id());
        let candidates = &sorted[..];
        let mut archives: Vec<Arc<Archive>> = Vec::new();
        let mut sources = Vec::new();
        for (si, spec) in selection.sources.iter().enumerate() {
            let invalid = |what: String| SelectError::Invalid { source_index: si, what };
            if let Some(w) = spec.weight {
                if !(w.is_finite() && w >= 0.0) {
                    return Err(invalid(format!("weight {w} must be finite and >= 0")));
                }
            }
            let chosen = select_archives(&spec.archives, candidates);
            if chosen.is_empty() {
                return Err(SelectError::NoArchive {
                    source_index: si,
                    selector: spec.archives.to_string(),
                });
            }
            let first_new = sources.len();
            for a in chosen {
                let ai = match archives.iter().position(|x| x.id() == a.id()) {
                    Some(i) => i,
                    None => {
                        archives.push(a.clone());
                        archives.len() - 1
                    }
                };
                let records = a.records()?;
                let picked = filter_episodes(&spec.episodes, &records).map_err(invalid)?;
                if picked.is_empty() {
                    continue;
                }
                let episodes: Vec<EpisodeSpan> = picked
                    .iter()
                    .map(|r| EpisodeSpan {
                        first: r.first_step,
                        len: r.length,
                        terminal: r.end == crate::archive::EpisodeEnd::Terminal,
                    })
                    .collect();
                let steps = episodes.iter().map(|e| e.len).sum();
                sources.push(OfflineSource { archive: ai, spec: si, episodes, steps, weight: 0.0 });
            }
            // An explicit weight is split over the source's archives in
            // proportion to their selected steps.
            if let Some(w) = spec.weight {
                let steps: u64 = sources[first_new..].iter().map(|s| s.steps).sum();
                for s in &mut sources[first_new..] {
                    s.weight = if steps == 0 { 0.0 } else { w * s.steps as f64 / steps as f64 };
                }
            } else {
                for s in &mut sources[first_new..] {
                    s.weight = s.steps as f64;
                }
            }
        }
        sources.retain(|s| s.weight > 0.0);
        let total: f64 = sources.iter().map(|s| s.weight).sum();
        for s in &mut sources {
            s.weight /= total;
        }
        Ok(OfflineSet { archives, sources })
    }

    pub fn is_empty(&self) -> bool {
        self.sources.is_empty()
    }

    /// Selected steps over all sources.
    pub fn steps(&self) -> u64 {
        self.sources.iter().map(|s| s.steps).sum()
    }
}

fn select_archives<A: Listed>(sel: &ArchiveSelector, candidates: &[A]) -> Vec<A> {
    match sel {
        ArchiveSelector::All => candidates.to_vec(),
        ArchiveSelector::Ids(ids) => {
            let mut v: Vec<A> = ids.iter().flat_map(|i| by_id(candidates, i)).collect();
            v.sort_by(|a, b| a.id().cmp(b.id()));
            v.dedup_by(|a, b| a.id() == b.id());
            v
        }
        ArchiveSelector::Names(names) => candidates
            .iter()
            .filter(|a| names.contains(&a.meta().experiment.name))
            .cloned()
            .collect(),
        ArchiveSelector::Tags(tags) => candidates
            .iter()
            .filter(|a| a.meta().experiment.tags.iter().any(|t| tags.contains(t)))
            .cloned()
            .collect(),
        ArchiveSelector::Lineage(root) => {
            let mut out: Vec<A> = Vec::new();
            let mut seen = HashSet::new();
            let mut todo = by_id(candidates, root);
            if todo.is_empty() {
                todo = candidates
                    .iter()
                    .filter(|a| a.meta().experiment.name == *root)
                    .cloned()
                    .collect();
            }
            while let Some(a) = todo.pop() {
                if !seen.insert(a.id().to_string()) {
                    continue;
                }
                for s in &a.meta().experiment.sources {
                    if let Some(p) = candidates.iter().find(|c| c.id() == s.archive_id) {
                        todo.push(p.clone());
                    }
                }
                out.push(a);
            }
            out.sort_by(|a, b| a.id().cmp(b.id()));
            out
        }
    }
}

/// The chosen episodes, in position order.
fn filter_episodes(
    f: &EpisodeFilter,
    records: &[EpisodeRecord],
) -> Result<Vec<EpisodeRecord>, String> {
    let n = records.len();
    let check_fraction = |a: &Amount| match a {
        Amount::Fraction(x) if !(x.is_finite() && (0.0..=1.0).contains(x)) => {
            Err(format!("fraction {x} is not in [0, 1]"))
        }
        _ => Ok(()),
    };
    Ok(match f {
        EpisodeFilter::All => records.to_vec(),
        EpisodeFilter::First(a) => {
            check_fraction(a)?;
            records[..a.of(n)].to_vec()
        }
        EpisodeFilter::Last(a) => {
            check_fraction(a)?;
            records[n - a.of(n)..].to_vec()
        }
        EpisodeFilter::Uniform { count, seed } => {
            let k = (*count as usize).min(n);
            let mut idx: Vec<usize> = (0..n).collect();
            let mut rng = Rng::new(derive_seed(*seed, "episode-subset"));
            for i in 0..k {
                let j = i + rng.below((n - i) as u64) as usize;
                idx.swap(i, j);
            }
            let mut chosen = idx[..k].to_vec();
            chosen.sort_unstable();
            chosen.into_iter().map(|i| records[i]).collect()
        }
        EpisodeFilter::ReturnQuantile { lo, hi } => {
            if !(lo.is_finite() && hi.is_finite() && 0.0 <= *lo && lo <= hi && *hi <= 1.0) {
                return Err(format!("quantile range [{lo}, {hi}) must satisfy 0 <= lo <= hi <= 1"));
            }
            let mut by_return: Vec<usize> = (0..n).collect();
            by_return.sort_by(|&a, &b| {
                records[a].episode_return.total_cmp(&records[b].episode_return).then(a.cmp(&b))
            });
            let from = ((lo * n as f64).ceil() as usize).min(n);
            let to = ((hi * n as f64).ceil() as usize).min(n);
            let mut chosen = by_return[from.min(to)..to].to_vec();
            chosen.sort_unstable();
            chosen.into_iter().map(|i| records[i]).collect()
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::archive::EpisodeEnd;

    fn recs(returns: &[f64]) -> Vec<EpisodeRecord> {
        let mut first = 0;
        returns
            .iter()
            .enumerate()
            .map(|(i, &r)| {
                let rec = EpisodeRecord {
                    first_step: first,
                    length: 3,
                    position: i as u64,
                    episode_return: r,
                    commit_us: 0,
                    actor: 0,
                    end: EpisodeEnd::Truncated,
                    data_crc: 0,
                    origin: 0,
                };
                first += 3;
                rec
            })
            .collect()
    }

    fn positions(v: &[EpisodeRecord]) -> Vec<u64> {
        v.iter().map(|r| r.position).collect()
    }

    #[test]
    fn episode_filters() {
        let r = recs(&[5.0, 1.0, 4.0, 2.0, 3.0, 0.0, 9.0, 8.0, 7.0, 6.0]);
        assert_eq!(
            positions(&filter_episodes(&EpisodeFilter::First(Amount::Fraction(0.3)), &r).unwrap()),
            [0, 1, 2]
        );
        assert_eq!(
            positions(&filter_episodes(&EpisodeFilter::Last(Amount::Count(2)), &r).unwrap()),
            [8, 9]
        );
        assert_eq!(
            positions(&filter_episodes(&EpisodeFilter::Last(Amount::Count(20)), &r).unwrap()).len(),
            10
        );
        assert_eq!(
            positions(
                &filter_episodes(&EpisodeFilter::ReturnQuantile { lo: 0.8, hi: 1.0 }, &r).unwrap()
            ),
            [6, 7]
        );
        assert_eq!(
            positions(
                &filter_episodes(&EpisodeFilter::ReturnQuantile { lo: 0.0, hi: 0.2 }, &r).unwrap()
            ),
            [1, 5]
        );
        // Adjacent ranges partition the episodes; an empty range is empty.
        let r3 = recs(&[3.0, 1.0, 2.0]);
        let a = filter_episodes(&EpisodeFilter::ReturnQuantile { lo: 0.0, hi: 0.5 }, &r3).unwrap();
        let b = filter_episodes(&EpisodeFilter::ReturnQuantile { lo: 0.5, hi: 1.0 }, &r3).unwrap();
        assert_eq!(a.len() + b.len(), 3);
        assert!(filter_episodes(&EpisodeFilter::ReturnQuantile { lo: 0.4, hi: 0.4 }, &r3)
            .unwrap()
            .is_empty());
        let u1 = filter_episodes(&EpisodeFilter::Uniform { count: 4, seed: 3 }, &r).unwrap();
        let u2 = filter_episodes(&EpisodeFilter::Uniform { count: 4, seed: 3 }, &r).unwrap();
        assert_eq!(positions(&u1), positions(&u2));
        assert_eq!(u1.len(), 4);
        assert!(u1.windows(2).all(|w| w[0].position < w[1].position));
        assert!(filter_episodes(&EpisodeFilter::First(Amount::Fraction(1.5)), &r).is_err());
        assert!(filter_episodes(&EpisodeFilter::ReturnQuantile { lo: 0.5, hi: 0.2 }, &r).is_err());
    }
}
