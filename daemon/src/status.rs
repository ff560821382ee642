//! Status: what `raed status` shows, composed from the counters every
//! thread publishes (ingest, archive writers, streams, limiters), and the
//! `raed status` command that asks a daemon for it.

use crate::control::{Control, Entry};
use crate::dispatch::StreamShared;
use crate::experiment::lock;
use anyhow::{anyhow, Result};
use raed_client::ipc::control::ControlRequest;
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::path::Path;
use std::process::ExitCode;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Instant;

/// One experiment's status.
pub fn experiment(e: &Entry, streams: &BTreeMap<u64, Arc<StreamShared>>) -> Value {
    let x = &e.shared;
    let v = lock(&x.ingest).clone();
    let l = lock(&x.limiter).clone();
    let rate = |f: fn(&(Instant, u64, u64)) -> u64| -> f64 {
        match (e.history.front(), e.history.back()) {
            (Some(a), Some(b)) if b.0 > a.0 => (f(b) - f(a)) as f64 / (b.0 - a.0).as_secs_f64(),
            _ => 0.0,
        }
    };
    let streams: Vec<Value> = streams
        .values()
        .filter(|s| s.experiment == x.name() && !s.closed.load(Ordering::Acquire))
        .map(|s| json!({"id": s.id, "batches": s.served.load(Ordering::Relaxed), "errors": s.errors.load(Ordering::Relaxed), "learners": s.clients.load(Ordering::Relaxed), "waiting": s.waiting(), "stats": s.stats(), "selectors": {"offline": s.selectors.offline.to_string(), "online": s.selectors.online.to_string()}, "priorities": s.priorities()}))
        .collect();
    let items = l.offline_items + l.online_items;
    json!({
        "name": x.name(),
        "archive": x.archive_id,
        "age_s": x.created.elapsed().as_secs_f64(),
        "steps_ingested": v.stats.steps,
        "chunks": v.stats.chunks,
        "episodes": v.stats.episodes,
        "episodes_truncated_by_dead_actors": v.stats.episodes_truncated_by_dead_actors,
        "duplicates_skipped": v.stats.duplicates_skipped,
        "archived_episodes": x.archive.episodes.load(Ordering::Acquire),
        "archived_steps": x.archive.steps.load(Ordering::Acquire),
        "archive_backlog_bytes": x.archive.backlog.load(Ordering::Acquire),
        "archive_error": x.archive.error(),
        "archive_lost_episodes": x.archive.lost.load(Ordering::Acquire),
        "archive_last_loss": x.archive.last_loss(),
        "ring_capacity": x.ring_capacity,
        "ring_fill": v.ring_committed.min(x.ring_capacity) as f64 / x.ring_capacity as f64,
        "batches_served": l.batches,
        "offline_items": l.offline_items,
        "online_items": l.online_items,
        "realised_offline_share": if items == 0 { Value::Null } else { json!(l.offline_items as f64 / items as f64) },
        "insert_rate_steps_per_s": rate(|x| x.1),
        "sample_rate_items_per_s": rate(|x| x.2),
        "rejected_chunks": v.stats.rejected,
        "connected_actors": v.connected_actors,
        "active_actors": v.active_actors,
        "open_episodes": v.open_episodes,
        "last_chunk_by_actor": v.last_seq.iter().map(|(a, s)| (a.to_string(), *s)).collect::<BTreeMap<String, u64>>(),
        "streams": streams,
    })
}

/// The daemon's status: itself and every experiment.
pub fn daemon(c: &Control) -> Value {
    let rss = std::fs::read_to_string("/proc/self/statm")
        .ok()
        .and_then(|s| s.split_whitespace().nth(1).and_then(|x| x.parse::<u64>().ok()))
        .map_or(0, |p| p * 4096);
    let shm: u64 = c.experiments.values().map(|e| e.shared.ring_shm_bytes).sum();
    let (maps, fds) = crate::budget::Budget::in_use();
    let b = &c.settings.budget;
    json!({
        "daemon": {
            "pid": std::process::id(), "root": c.root.display().to_string(), "uptime_s": c.started.elapsed().as_secs_f64(), "rss_bytes": rss, "ring_shm_bytes": shm,
            "sampler_workers": c.settings.workers, "archives_mapped": c.catalog.len(), "archives_resident_bytes": c.catalog.resident_bytes(),
            "mappings": maps, "max_mappings": b.max_maps, "fds": fds, "max_fds": b.max_fds,
        },
        "experiments": c.experiments.values().map(|e| experiment(e, &c.streams)).collect::<Vec<_>>(),
        "unsealed": crate::experiment::lock(&c.unsealed).iter().map(|(name, (dir, why))| json!({ "name": name, "dir": dir.display().to_string(), "error": why })).collect::<Vec<_>>(),
    })
}

/// `raed status`: asks the daemon of a root.
pub fn status(root: &Path, as_json: bool) -> Result<ExitCode> {
    let c = raed_client::ipc::control::Control::connect(root).map_err(|e| anyhow!("{e}"))?;
    let v = c.call(&ControlRequest::Status).map_err(|e| anyhow!("{e}"))?;
    if as_json {
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(ExitCode::SUCCESS);
    }
    let d = &v["daemon"];
    println!(
        "daemon pid {} on {}: up {:.0} s, RSS {:.1} MB, ring shared memory {:.1} MB",
        d["pid"],
        d["root"].as_str().unwrap_or(""),
        d["uptime_s"].as_f64().unwrap_or(0.0),
        d["rss_bytes"].as_f64().unwrap_or(0.0) / 1e6,
        d["ring_shm_bytes"].as_f64().unwrap_or(0.0) / 1e6
    );
    for e in v["experiments"].as_array().into_iter().flatten() {
        println!(
            "experiment {} (archive {}): {} steps, {} episodes ({} archived), ring {:.0}% of {}, {} actors",
            e["name"].as_str().unwrap_or(""),
            e["archive"].as_str().unwrap_or(""),
            e["steps_ingested"],
            e["episodes"],
            e["archived_episodes"],
            100.0 * e["ring_fill"].as_f64().unwrap_or(0.0),
            e["ring_capacity"],
            e["connected_actors"]
        );
        println!(
            "  batches {}: offline {} / online {} items (offline share {}), insert {:.0} steps/s, sample {:.0} items/s",
            e["batches_served"],
            e["offline_items"],
            e["online_items"],
            e["realised_offline_share"].as_f64().map_or("-".into(), |x| format!("{x:.4}")),
            e["insert_rate_steps_per_s"].as_f64().unwrap_or(0.0),
            e["sample_rate_items_per_s"].as_f64().unwrap_or(0.0)
        );
        if let Some(err) = e["archive_error"].as_str() {
            println!(
                "  ARCHIVE FAILING: {err} ({} episode(s) lost so far)",
                e["archive_lost_episodes"]
            );
        } else if e["archive_lost_episodes"].as_u64().unwrap_or(0) > 0 {
            println!(
                "  archive: {} episode(s) lost earlier ({}); it takes episodes again",
                e["archive_lost_episodes"],
                e["archive_last_loss"].as_str().unwrap_or("")
            );
        }
        if let Some(r) = e["rejected_chunks"].as_object().filter(|r| !r.is_empty()) {
            println!(
                "  rejected chunks: {}",
                r.iter().map(|(k, v)| format!("{k} {v}")).collect::<Vec<_>>().join(", ")
            );
        }
        for s in e["streams"].as_array().into_iter().flatten() {
            println!(
                "  stream {}: {} batches, {} learner(s){}",
                s["id"],
                s["batches"],
                s["learners"],
                s["waiting"].as_str().map_or(String::new(), |w| format!(", waiting: {w}"))
            );
            let (off, on) = (
                s["selectors"]["offline"].as_str().unwrap_or("uniform"),
                s["selectors"]["online"].as_str().unwrap_or("uniform"),
            );
            if off != "uniform" || on != "uniform" {
                let p = &s["priorities"];
                println!(
                    "    selectors: offline {off}, online {on}; priority state {:.1} MiB; updates {} applied, {} stale, {} unknown, {} invalid; {} FIFO/LIFO items overwritten unserved",
                    p["bytes"].as_f64().unwrap_or(0.0) / (1u64 << 20) as f64,
                    p["updates"],
                    p["stale"],
                    p["unknown"],
                    p["invalid"],
                    p["skipped"]
                );
            }
        }
    }
    for u in v["unsealed"].as_array().into_iter().flatten() {
        println!(
            "closed, NOT SEALED: {} ({}): {}; `raed experiment close {}` again seals it",
            u["name"].as_str().unwrap_or(""),
            u["dir"].as_str().unwrap_or(""),
            u["error"].as_str().unwrap_or(""),
            u["name"].as_str().unwrap_or("")
        );
    }
    Ok(ExitCode::SUCCESS)
}
