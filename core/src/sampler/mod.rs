//! The mixed sampler: fills struct-of-arrays batches with offline items
//! (gathered straight from memory-mapped archives) and online items (from
//! the shared-memory ring), exactly `quota` of the former per batch.
//!
//! A [`Sampler`] makes the draw decisions of each batch in order (its
//! quota, its index, where its items sit in the offline and online item
//! streams: a [`Ticket`]); its [`SamplerCore`] gathers the items, on any
//! number of threads. Offline item k of a stream is drawn by a generator
//! seeded from (seed, k) alone, so the offline stream depends only on the
//! seed, the selection and the archives' contents, whatever the online side
//! does and however the gathering is split; online items and the
//! shared-pool coin flips use streams of their own.

use crate::batch::{check_buffer, Batch, BatchBuf, BatchError, BatchLayout};
use crate::mix::Mixer;
use crate::priority::PriorityStats;
use crate::ring::RingReader;
use crate::rng::{derive_seed, Rng};
use crate::schema::{Schema, SchemaError};
use crate::select::OfflineSet;
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use thiserror::Error;

mod config;
mod gather;
mod picks;

pub use config::SamplerConfig;
pub use gather::{AgeStats, BatchOut, SamplerCore, Ticket, AGE_BUCKETS};
pub(crate) use picks::Picker;
pub use picks::{Picks, PriorityStateError, RestoreReport};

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
    #[error(
        "no sampleable online item after {attempts} draws ({committed} steps committed); wait \
        for more data"
    )]
    OnlineStarved { attempts: u32, committed: u64 },
    #[error("{0}")]
    Config(String),
    /// A FIFO, LIFO or prioritized side has too few items yet: wait.
    #[error("{0}; wait for more data")]
    Waiting(String),
    #[error(transparent)]
    Ring(#[from] crate::ring::RingError),
    #[error("selectors: {0}")]
    Selectors(#[from] crate::priority::SelectorError),
    #[error("priority state {path}: {source}")]
    PriorityIo {
        path: std::path::PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("priority state {path}: {source}")]
    PriorityState {
        path: std::path::PathBuf,
        #[source]
        source: PriorityStateError,
    },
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
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct SamplerStats {
    pub batches: u64,
    pub offline_items: u64,
    pub online_items: u64,
    /// Offline items per archive of the offline set.
    pub per_archive: Vec<u64>,
    /// Online draws rejected (not yet complete, or overwritten while read).
    pub online_redraws: u64,
    /// The ages of the items gathered, per side (env steps).
    #[serde(default)]
    pub online_age: AgeStats,
    #[serde(default)]
    pub offline_age: AgeStats,
}

/// A batch stream over an offline set and an online ring: the draw
/// decisions (quota, batch index, item positions), made in order, and a
/// shared [`SamplerCore`] that gathers the items, on this thread
/// ([`Sampler::sample_into`]) or on many ([`Sampler::plan`], then
/// [`SamplerCore::fill`] of disjoint item ranges anywhere).
pub struct Sampler {
    core: Arc<SamplerCore>,
    picker: Picker,
    mixer: Mixer,
    rng_mix: Rng,
    counts: Counts,
}

/// What the planned batches have taken so far.
#[derive(Clone, Copy, Debug, Default)]
struct Counts {
    batches: u64,
    offline_items: u64,
    online_items: u64,
}

impl Sampler {
    /// A stream of batches of `schema` items. `schema` is what the learner
    /// sees; every archive and the ring must be compatible with it
    /// ([`Schema::check_compatible`]).
    pub fn new(
        cfg: SamplerConfig,
        schema: &Schema,
        offline: Option<OfflineSet>,
        online: Option<RingReader>,
    ) -> Result<Sampler, SampleError> {
        let seeds = (derive_seed(cfg.seed, "offline"), derive_seed(cfg.seed, "online"));
        let rng_mix = Rng::new(derive_seed(cfg.seed, "mix"));
        let mixer = Mixer::new(cfg.schedule);
        let core = SamplerCore::new(cfg, schema, offline, online, seeds)?;
        let picker = Picker::new(&core);
        Ok(Sampler { core: Arc::new(core), picker, mixer, rng_mix, counts: Counts::default() })
    }

    /// The gathering half, to fill planned batches on other threads.
    pub fn core(&self) -> &Arc<SamplerCore> {
        &self.core
    }
    pub fn layout(&self) -> &BatchLayout {
        self.core.layout()
    }
    pub fn config(&self) -> &SamplerConfig {
        self.core.config()
    }
    /// Whether the next batch holds offline items only (see
    /// [`Mixer::next_is_offline_only`]).
    pub fn next_is_offline_only(&self) -> bool {
        self.mixer.next_is_offline_only()
    }
    /// Running totals (batches and items planned so far; per-archive
    /// counts and redraws of the items gathered so far).
    pub fn stats(&self) -> SamplerStats {
        SamplerStats {
            batches: self.counts.batches,
            offline_items: self.counts.offline_items,
            online_items: self.counts.online_items,
            per_archive: self.core.per_archive(),
            online_redraws: self.core.online_redraws(),
            online_age: self.core.ages().0,
            offline_age: self.core.ages().1,
        }
    }
    pub fn offline(&self) -> Option<&OfflineSet> {
        self.core.offline()
    }
    /// Whether the online side is picked at plan time (not uniform): then
    /// [`Sampler::plan`] itself says when the ring has too little yet.
    pub fn picks_online(&self) -> bool {
        self.picker.picks_online()
    }
    /// What the selectors hold and what priority updates did.
    pub fn priority_stats(&self) -> PriorityStats {
        self.picker.stats()
    }
    /// The stream's priority state (sum trees, FIFO/LIFO queues, counts),
    /// written to `path` atomically (a temporary file, synced, renamed);
    /// returns its bytes.
    pub fn save_priorities(&self, path: &std::path::Path) -> Result<u64, SampleError> {
        let bytes = self.picker.save(&self.core);
        let io = |source: std::io::Error| SampleError::PriorityIo { path: path.into(), source };
        let tmp = path.with_extension("tmp");
        {
            use std::io::Write;
            use std::os::unix::fs::OpenOptionsExt;
            let mut f = std::fs::OpenOptions::new()
                .write(true)
                .create(true)
                .truncate(true)
                .mode(0o600)
                .open(&tmp)
                .map_err(io)?;
            f.write_all(&bytes).map_err(io)?;
            f.sync_all().map_err(io)?;
        }
        std::fs::rename(&tmp, path).map_err(io)?;
        Ok(bytes.len() as u64)
    }

    /// Restores a priority state [`Sampler::save_priorities`] wrote, for
    /// the same offline selection; a damaged, foreign or missing file is a
    /// clear error and changes nothing (see `Picker::restore` for the
    /// ring side).
    pub fn restore_priorities(
        &mut self,
        path: &std::path::Path,
    ) -> Result<RestoreReport, SampleError> {
        let bytes = std::fs::read(path)
            .map_err(|source| SampleError::PriorityIo { path: path.into(), source })?;
        self.picker
            .restore(&self.core, &bytes)
            .map_err(|source| SampleError::PriorityState { path: path.into(), source })
    }

    /// Applies priority updates by item (`source` and `key` as a batch
    /// gives them); see `Picker::update`. Returns how many applied.
    pub fn update_priorities(&mut self, sources: &[i32], keys: &[i64], priorities: &[f32]) -> u64 {
        self.picker.update(&self.core, sources, keys, priorities)
    }
    pub fn online(&self) -> Option<&RingReader> {
        self.core.online()
    }

    /// Decides the next batch: its offline quota (exact, see [`Mixer`])
    /// and where its items sit in the offline and online streams. Cheap:
    /// nothing is drawn or read here. Fails, taking nothing, when the
    /// batch needs a side the stream does not have.
    pub fn plan(&mut self) -> Result<Ticket, SampleError> {
        let b = self.core.config().batch_size;
        // The shared pool weighs steps against steps.
        let offline_steps = self.core.offline().map_or(0, |o| o.steps());
        let online_pool = self.core.online().map_or(0, |r| r.len());
        let (mixer, rng_mix) = (self.mixer.clone(), self.rng_mix.clone());
        let q = self.mixer.next_quota(b, (offline_steps, online_pool), &mut self.rng_mix);
        let missing = if q < b && self.core.online().is_none() {
            Some(SampleError::NoOnline)
        } else if q > 0 && !self.core.has_offline_items() {
            Some(SampleError::NoOfflineItems)
        } else {
            None
        };
        if let Some(e) = missing {
            (self.mixer, self.rng_mix) = (mixer, rng_mix);
            return Err(e);
        }
        let mut t = Ticket {
            index: self.counts.batches,
            offline: q,
            online: b - q,
            offline_base: self.counts.offline_items,
            online_base: self.counts.online_items,
            picks: None,
        };
        match self.picker.pick(&self.core, &t) {
            Ok(p) => t.picks = p.map(Arc::new),
            Err(e) => {
                (self.mixer, self.rng_mix) = (mixer, rng_mix);
                return Err(e);
            }
        }
        self.counts.batches += 1;
        self.counts.offline_items += q as u64;
        self.counts.online_items += (b - q) as u64;
        Ok(t)
    }

    /// Takes back the last planned batch (its ticket `t`), as if it had
    /// never been planned: for a batch that could not be served, so that
    /// it does not shift the realised ratio or the streams.
    pub fn unplan(&mut self, t: &Ticket, mixer: Mixer, rng_mix: Rng) {
        debug_assert_eq!(t.index + 1, self.counts.batches);
        if let Some(p) = &t.picks {
            self.picker.unpick(p);
        }
        self.counts =
            Counts { batches: t.index, offline_items: t.offline_base, online_items: t.online_base };
        (self.mixer, self.rng_mix) = (mixer, rng_mix);
    }

    /// The mixing state, to pass to [`Sampler::unplan`].
    pub fn mix_state(&self) -> (Mixer, Rng) {
        (self.mixer.clone(), self.rng_mix.clone())
    }

    /// Samples the next batch into `buf` and returns a view of it.
    pub fn sample<'a>(&'a mut self, buf: &'a mut BatchBuf) -> Result<Batch<'a>, SampleError> {
        self.sample_into(buf.as_bytes_mut())?;
        Ok(Batch::new(self.core.layout(), buf.as_bytes())?)
    }

    /// Samples the next batch into `out` (64-byte aligned, at least
    /// `layout().total_len` bytes) on this thread: offline items first,
    /// then online ones. A batch that fails (no online item yet) is taken
    /// back, so it does not shift the realised ratio.
    pub fn sample_into(&mut self, out: &mut [u8]) -> Result<BatchInfo, SampleError> {
        check_buffer(self.core.layout(), out.as_ptr(), out.len())?;
        let (mixer, rng_mix) = self.mix_state();
        let t = self.plan()?;
        if let Err(e) = self.core.fill_all(&t, out) {
            self.unplan(&t, mixer, rng_mix);
            return Err(e);
        }
        Ok(BatchInfo { index: t.index, offline: t.offline, online: t.online })
    }
}

#[cfg(test)]
mod tests;
