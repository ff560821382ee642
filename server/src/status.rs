//! Status: the answer to the control service's `Status` request
//! ([`raed_client::status::DaemonStatus`]), composed from the counters
//! every thread publishes (ingest, archive writers, streams, limiters).

use crate::control::{Control, Entry};
use crate::dispatch::StreamShared;
use crate::experiment::lock;
use raed_client::status::{
    DaemonInfo, DaemonStatus, ExperimentStatus, RemoteStatus, SelectorNames, StreamStatus, Unsealed,
};
use std::collections::BTreeMap;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Instant;

/// One experiment's status.
pub fn experiment(e: &Entry, streams: &BTreeMap<u64, Arc<StreamShared>>) -> ExperimentStatus {
    let x = &e.shared;
    let v = lock(&x.ingest).clone();
    let l = lock(&x.limiter).clone();
    let rate = |f: fn(&(Instant, u64, u64)) -> u64| -> f64 {
        match (e.history.front(), e.history.back()) {
            (Some(a), Some(b)) if b.0 > a.0 => (f(b) - f(a)) as f64 / (b.0 - a.0).as_secs_f64(),
            _ => 0.0,
        }
    };
    let streams = streams
        .values()
        .filter(|s| s.experiment == x.name() && !s.closed.load(Ordering::Acquire))
        .map(|s| StreamStatus {
            id: s.id,
            batches: s.served.load(Ordering::Relaxed),
            errors: s.errors.load(Ordering::Relaxed),
            learners: s.clients.load(Ordering::Relaxed) as u64,
            waiting: s.waiting(),
            stats: s.stats(),
            selectors: SelectorNames {
                offline: s.selectors.offline.to_string(),
                online: s.selectors.online.to_string(),
            },
            priorities: s.priorities(),
            priorities_set: s.histograms().0,
            is_weights: s.histograms().1,
        })
        .collect();
    let items = l.offline_items + l.online_items;
    ExperimentStatus {
        name: x.name().to_string(),
        archive: x.archive_id.clone(),
        age_s: x.created.elapsed().as_secs_f64(),
        steps_ingested: v.stats.steps,
        chunks: v.stats.chunks,
        episodes: v.stats.episodes,
        episodes_truncated_by_dead_actors: v.stats.episodes_truncated_by_dead_actors,
        duplicates_skipped: v.stats.duplicates_skipped,
        archived_episodes: x.archive.episodes.load(Ordering::Acquire),
        archived_steps: x.archive.steps.load(Ordering::Acquire),
        archive_backlog_bytes: x.archive.backlog.load(Ordering::Acquire),
        archive_error: x.archive.error(),
        archive_lost_episodes: x.archive.lost.load(Ordering::Acquire),
        archive_last_loss: x.archive.last_loss(),
        ring_capacity: x.ring_capacity,
        step_bytes: x.spec.schema.step_bytes() as u64,
        ring_fill: v.ring_committed.min(x.ring_capacity) as f64 / x.ring_capacity as f64,
        batches_served: l.batches,
        offline_items: l.offline_items,
        online_items: l.online_items,
        realised_offline_share: (items > 0).then(|| l.offline_items as f64 / items as f64),
        insert_rate_steps_per_s: rate(|x| x.1),
        sample_rate_items_per_s: rate(|x| x.2),
        rejected_chunks: v.stats.rejected,
        connected_actors: v.connected_actors,
        active_actors: v.active_actors,
        open_episodes: v.open_episodes,
        last_chunk_by_actor: v.last_seq.iter().map(|(a, s)| (a.to_string(), *s)).collect(),
        policy: v.policy,
        streams,
    }
}

/// The daemon's status: itself and every experiment.
pub fn daemon(c: &Control) -> DaemonStatus {
    let rss = std::fs::read_to_string("/proc/self/statm")
        .ok()
        .and_then(|s| s.split_whitespace().nth(1).and_then(|x| x.parse::<u64>().ok()))
        .map_or(0, |p| p * 4096);
    let (mappings, fds) = crate::budget::Budget::in_use();
    let b = &c.settings.budget;
    DaemonStatus {
        daemon: DaemonInfo {
            pid: std::process::id(),
            metrics: c.faces.metrics.map(|a| format!("http://{a}/metrics")),
            http: c.faces.http.map(|a| format!("http://{a}/")),
            tensorboard: c.faces.tensorboard.as_ref().map(|d| d.display().to_string()),
            root: c.root.display().to_string(),
            uptime_s: c.started.elapsed().as_secs_f64(),
            rss_bytes: rss,
            ring_shm_bytes: c.experiments.values().map(|e| e.shared.ring_shm_bytes).sum(),
            sampler_workers: c.settings.workers,
            archives_mapped: c.catalog.len(),
            archives_resident_bytes: c.catalog.resident_bytes(),
            mappings,
            max_mappings: b.max_maps,
            fds,
            max_fds: b.max_fds,
        },
        experiments: c.experiments.values().map(|e| experiment(e, &c.streams)).collect(),
        unsealed: crate::experiment::lock(&c.unsealed)
            .iter()
            .map(|(name, u)| Unsealed {
                name: name.clone(),
                dir: u.dir.display().to_string(),
                error: u.why.clone(),
            })
            .collect(),
        damaged_archives: c.catalog.faulted(),
        remote: c.remote.as_ref().map(|g| {
            let n = |a: &std::sync::atomic::AtomicU64| a.load(Ordering::Relaxed);
            RemoteStatus {
                listen: c.settings.listen.iter().map(|l| l.as_str().to_string()).collect(),
                control_calls: n(&g.control_calls),
                chunks: n(&g.chunks),
                chunks_duplicate: n(&g.chunks_duplicate),
                chunks_after_gap: n(&g.chunks_after_gap),
                chunks_unopened: n(&g.chunks_unopened),
                writers_gone: n(&g.writers_gone),
                streams_opened: n(&g.streams_opened),
                batches: n(&g.batches),
                refused: n(&g.refused),
            }
        }),
    }
}
