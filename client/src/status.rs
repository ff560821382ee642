//! The daemon's status, as the control service's `Status` request answers
//! it: one serde type per level, shared by the daemon that fills it, `raed
//! status` that prints it and the Python package that hands it on. A key
//! renamed on one side fails to parse on the other, loudly, rather than
//! reading as a blank.

use raed_core::priority::PriorityStats;
use raed_core::sampler::SamplerStats;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// The answer to `ControlRequest::Status`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DaemonStatus {
    pub daemon: DaemonInfo,
    pub experiments: Vec<ExperimentStatus>,
    /// Experiments closed whose archive could not be sealed.
    pub unsealed: Vec<Unsealed>,
    /// Archives found damaged while in use: a mapped file was cut short
    /// under the daemon (its reads faulted). Streams selecting one fail
    /// their batches, naming it.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub damaged_archives: Vec<String>,
    /// The gateway to remote clients, when the daemon listens (`--listen`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub remote: Option<RemoteStatus>,
}

/// What the gateway to remote clients has relayed and refused.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RemoteStatus {
    /// The endpoints it listens on.
    pub listen: Vec<String>,
    /// Control requests answered.
    pub control_calls: u64,
    /// Remote writers' chunks relayed to ingest.
    pub chunks: u64,
    /// Chunks dropped as already relayed (a writer's resend after a cut).
    pub chunks_duplicate: u64,
    /// Chunks dropped because an earlier one was missing (sent again by
    /// their writer).
    pub chunks_after_gap: u64,
    /// Chunks dropped because their writer had not opened the experiment
    /// through this daemon, or because they were sent before it did (to a
    /// daemon now gone, delivered late): it had not yet seen the daemon's
    /// restart, and sends what this daemon lacks once it has.
    #[serde(default)]
    pub chunks_unopened: u64,
    /// Remote writers whose liveliness ended (their open episode ends
    /// truncated).
    pub writers_gone: u64,
    /// Remote streams opened, and batches sent to them.
    pub streams_opened: u64,
    pub batches: u64,
    /// Messages refused: unreadable, or not served to remote clients.
    pub refused: u64,
}

/// The daemon process itself.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DaemonInfo {
    pub pid: u32,
    /// Where the Prometheus endpoint and the live page listen
    /// (`http://ADDR:PORT`), and where TensorBoard files go, if anywhere.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub metrics: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub http: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tensorboard: Option<String>,
    pub root: String,
    pub uptime_s: f64,
    pub rss_bytes: u64,
    /// Shared memory of every experiment's online ring.
    pub ring_shm_bytes: u64,
    pub sampler_workers: usize,
    /// Sealed archives in the catalog (mapped once, shared by streams).
    pub archives_mapped: usize,
    /// Bytes of the catalog's archives read into memory rather than mapped.
    pub archives_resident_bytes: u64,
    pub mappings: usize,
    pub max_mappings: usize,
    pub fds: usize,
    pub max_fds: usize,
}

/// One open experiment.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExperimentStatus {
    pub name: String,
    /// Its archive's id.
    pub archive: String,
    pub age_s: f64,
    pub steps_ingested: u64,
    pub chunks: u64,
    pub episodes: u64,
    pub episodes_truncated_by_dead_actors: u64,
    /// Chunks an actor sent again (after a reconnect) that were skipped.
    pub duplicates_skipped: u64,
    pub archived_episodes: u64,
    pub archived_steps: u64,
    /// Bytes of finished episodes waiting for the archive writer.
    pub archive_backlog_bytes: u64,
    /// Why the archive writer is failing now, if it is.
    pub archive_error: Option<String>,
    pub archive_lost_episodes: u64,
    /// Why the last episode was lost, if one was.
    pub archive_last_loss: Option<String>,
    pub ring_capacity: u64,
    /// Bytes of one step (every column), so that steps/s read as bytes/s.
    #[serde(default)]
    pub step_bytes: u64,
    /// Committed steps over capacity, at most 1.
    pub ring_fill: f64,
    pub batches_served: u64,
    pub offline_items: u64,
    pub online_items: u64,
    /// Offline items over all items served; None before the first batch.
    pub realised_offline_share: Option<f64>,
    pub insert_rate_steps_per_s: f64,
    pub sample_rate_items_per_s: f64,
    /// Rejected chunks by reason.
    pub rejected_chunks: BTreeMap<String, u64>,
    pub connected_actors: usize,
    pub active_actors: usize,
    pub open_episodes: usize,
    /// The last chunk sequence number taken from each actor (by its id).
    pub last_chunk_by_actor: BTreeMap<String, u64>,
    /// How far the actors' policies lag the newest a learner published.
    #[serde(default)]
    pub policy: PolicyLag,
    pub streams: Vec<StreamStatus>,
}

/// The policy lag of an experiment's actors: how many params versions the
/// policy each acts with is behind the newest a learner published (the
/// daemon reads the params channel; actors name their version in every
/// chunk, `ActorWriter::set_policy_version`). Sample Factory calls it
/// `version_diff`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyLag {
    /// The newest params version published (None: none yet).
    pub newest: Option<u64>,
    /// Actors of the last minute whose chunks name their version.
    pub actors: u64,
    /// Their lag in versions: the most and the mean (0 without actors).
    pub lag_max: u64,
    pub lag_mean: f64,
}

impl PolicyLag {
    /// The lag of actors acting with `versions` (low 32 bits, as chunks
    /// carry them) behind `newest`; an actor ahead of what the daemon has
    /// read (a publish in between) lags 0.
    pub fn of(newest: Option<u64>, versions: impl IntoIterator<Item = u32>) -> PolicyLag {
        let mut l = PolicyLag { newest, ..PolicyLag::default() };
        let Some(n) = newest else { return l };
        let mut sum = 0u64;
        for v in versions {
            let d = (n as u32).wrapping_sub(v);
            let lag = if d > u32::MAX / 2 { 0 } else { u64::from(d) };
            l.actors += 1;
            l.lag_max = l.lag_max.max(lag);
            sum += lag;
        }
        if l.actors > 0 {
            l.lag_mean = sum as f64 / l.actors as f64;
        }
        l
    }
}

/// One open batch stream of an experiment.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StreamStatus {
    pub id: u64,
    pub batches: u64,
    pub errors: u64,
    /// Learner clients connected to it.
    pub learners: u64,
    /// What the stream waits for (the rate limiter, more data), if it does.
    pub waiting: Option<String>,
    pub stats: SamplerStats,
    pub selectors: SelectorNames,
    pub priorities: PriorityStats,
    /// The priorities the stream's learners set (every update applied or
    /// not), and the IS weights of its prioritized batches' items.
    #[serde(default)]
    pub priorities_set: Log2Histogram,
    #[serde(default)]
    pub is_weights: Log2Histogram,
}

/// Non-negative values counted in power-of-two buckets: `buckets[e]`
/// counts the values in `[2^e, 2^(e+1))`, `zero` the zeros; with their
/// count and sum. NaN, infinite and negative values are not counted.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Log2Histogram {
    pub zero: u64,
    pub buckets: BTreeMap<i32, u64>,
    pub count: u64,
    pub sum: f64,
}

impl Log2Histogram {
    pub fn add(&mut self, x: f32) {
        if !x.is_finite() || x < 0.0 {
            return;
        }
        self.count += 1;
        self.sum += f64::from(x);
        if x == 0.0 {
            self.zero += 1;
        } else {
            *self.buckets.entry(f64::from(x).log2().floor() as i32).or_default() += 1;
        }
    }

    /// What was counted since `before` (an earlier reading of the same
    /// histogram).
    pub fn since(&self, before: &Log2Histogram) -> Log2Histogram {
        let mut d = Log2Histogram {
            zero: self.zero.saturating_sub(before.zero),
            buckets: BTreeMap::new(),
            count: self.count.saturating_sub(before.count),
            sum: (self.sum - before.sum).max(0.0),
        };
        for (e, n) in &self.buckets {
            let m = n.saturating_sub(before.buckets.get(e).copied().unwrap_or(0));
            if m > 0 {
                d.buckets.insert(*e, m);
            }
        }
        d
    }

    /// Adds another histogram's counts.
    pub fn merge(&mut self, other: &Log2Histogram) {
        self.zero += other.zero;
        self.count += other.count;
        self.sum += other.sum;
        for (e, n) in &other.buckets {
            *self.buckets.entry(*e).or_default() += n;
        }
    }
}

/// The selectors of a stream's two sides, by name (`uniform`,
/// `prioritized`, ...).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SelectorNames {
    pub offline: String,
    pub online: String,
}

/// A closed experiment whose archive is not sealed yet.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Unsealed {
    pub name: String,
    pub dir: String,
    pub error: String,
}

/// Where a study's progress file lives: `ROOT/studies/NAME-HASH.json`,
/// written by `raed run` as it goes, read by the daemon's live page
/// (`/api/studies`). HASH tells apart studies of one name in different
/// directories.
pub const STUDIES_DIR: &str = "studies";

/// A study's progress, as `raed run` writes it (whole, each time).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StudyProgress {
    pub name: String,
    /// The study's directory.
    pub out: String,
    /// The `raed run` process writing it.
    pub pid: u32,
    pub started_unix_ms: u64,
    pub updated_unix_ms: u64,
    /// `running`, `complete`, `failed` (some runs failed) or `interrupted`.
    pub state: String,
    /// Whether the runner is alive: filled in by the daemon when it
    /// serves the file (a runner killed leaves `running` in it).
    #[serde(default)]
    pub live: bool,
    pub runs: Vec<RunProgress>,
}

/// One run of a study.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunProgress {
    /// `label/seedN`: the run's TensorBoard name and directory.
    pub run: String,
    /// Its experiment on the daemon (while running, and after).
    pub experiment: String,
    /// `online` (budget in env steps) or `offline` (budget in updates).
    pub phase: String,
    /// `queued`, `running`, `complete`, `failed` or `interrupted`.
    pub state: String,
    pub budget: u64,
    /// Env steps (online) or updates (offline) so far.
    pub progress: u64,
    pub updates: u64,
    pub offline_share: Option<f64>,
    /// Its evaluations: (env steps, return), the final one last.
    pub curve: Vec<(u64, f64)>,
    pub error: Option<String>,
}

#[cfg(test)]
mod tests {
    use super::PolicyLag;

    #[test]
    fn policy_lag_counts_versions_behind_the_newest() {
        let l = PolicyLag::of(Some(10), [10, 7, 9]);
        assert_eq!((l.actors, l.lag_max), (3, 3));
        assert!((l.lag_mean - 4.0 / 3.0).abs() < 1e-12);
        // Ahead of what the daemon read: 0, not 2^32 - 1.
        assert_eq!(PolicyLag::of(Some(10), [11]).lag_max, 0);
        // Across the 32 bits chunks carry.
        assert_eq!(PolicyLag::of(Some(1 << 32 | 2), [u32::MAX]).lag_max, 3);
        assert_eq!(PolicyLag::of(None, [1]), PolicyLag::default());
    }
}
