//! `raed status`: asks the daemon of a root for its typed status and
//! prints it, as text or as JSON.

use anyhow::{anyhow, Result};
use raed_client::ipc::control::Control;
use raed_client::status::{DaemonStatus, ExperimentStatus, StreamStatus};
use std::path::Path;
use std::process::ExitCode;

pub fn run(root: &Path, as_json: bool) -> Result<ExitCode> {
    let c = Control::connect(root).map_err(|e| anyhow!("{e}"))?;
    let status = c.status().map_err(|e| anyhow!("{e}"))?;
    if as_json {
        // Through a JSON value, whose maps keep their keys sorted.
        println!("{}", serde_json::to_string_pretty(&serde_json::to_value(&status)?)?);
    } else {
        print!("{}", text(&status));
    }
    Ok(ExitCode::SUCCESS)
}

/// The status as text, one block per experiment.
fn text(v: &DaemonStatus) -> String {
    let d = &v.daemon;
    let mut out = format!(
        "daemon pid {} on {}: up {:.0} s, RSS {:.1} MB, ring shared memory {:.1} MB\n",
        d.pid,
        d.root,
        d.uptime_s,
        d.rss_bytes as f64 / 1e6,
        d.ring_shm_bytes as f64 / 1e6
    );
    let faces: Vec<String> = [
        d.metrics.as_ref().map(|m| format!("metrics {m}")),
        d.http.as_ref().map(|h| format!("live page {h}")),
        d.tensorboard.as_ref().map(|t| format!("TensorBoard files in {t}")),
    ]
    .into_iter()
    .flatten()
    .collect();
    if !faces.is_empty() {
        out += &format!("{}\n", faces.join(", "));
    }
    if let Some(r) = &v.remote {
        out += &format!(
            "remote clients on {}: {} control calls, {} chunks relayed ({} duplicates and {} after \
                a gap dropped), {} writers gone, {} streams, {} batches, {} refused\n",
            r.listen.join(", "),
            r.control_calls,
            r.chunks,
            r.chunks_duplicate,
            r.chunks_after_gap,
            r.writers_gone,
            r.streams_opened,
            r.batches,
            r.refused
        );
    }
    for e in &v.experiments {
        experiment(&mut out, e);
    }
    for a in &v.damaged_archives {
        out += &format!(
            "DAMAGED ARCHIVE: {a}: a file was cut short while mapped; streams selecting it fail \
                (`raed archives verify` says where)\n"
        );
    }
    for u in &v.unsealed {
        out += &format!(
            "closed, NOT SEALED: {} ({}): {}; `raed experiment close {}` again seals it\n",
            u.name, u.dir, u.error, u.name
        );
    }
    out
}

fn experiment(out: &mut String, e: &ExperimentStatus) {
    *out += &format!(
        "experiment {} (archive {}): {} steps, {} episodes ({} archived), ring {:.0}% of {}, {} \
            actors\n",
        e.name,
        e.archive,
        e.steps_ingested,
        e.episodes,
        e.archived_episodes,
        100.0 * e.ring_fill,
        e.ring_capacity,
        e.connected_actors
    );
    *out += &format!(
        "  batches {}: offline {} / online {} items (offline share {}), insert {:.0} steps/s, \
            sample {:.0} items/s\n",
        e.batches_served,
        e.offline_items,
        e.online_items,
        e.realised_offline_share.map_or("-".into(), |x| format!("{x:.4}")),
        e.insert_rate_steps_per_s,
        e.sample_rate_items_per_s
    );
    if let Some(newest) = e.policy.newest {
        *out += &format!(
            "  policy: newest params version {newest}; {} actor(s) naming theirs lag {} at most, \
                {:.1} on average\n",
            e.policy.actors, e.policy.lag_max, e.policy.lag_mean
        );
    }
    if let Some(err) = &e.archive_error {
        *out += &format!(
            "  ARCHIVE FAILING: {err} ({} episode(s) lost so far)\n",
            e.archive_lost_episodes
        );
    } else if e.archive_lost_episodes > 0 {
        *out += &format!(
            "  archive: {} episode(s) lost earlier ({}); it takes episodes again\n",
            e.archive_lost_episodes,
            e.archive_last_loss.as_deref().unwrap_or("")
        );
    }
    if !e.rejected_chunks.is_empty() {
        let r: Vec<String> = e.rejected_chunks.iter().map(|(k, v)| format!("{k} {v}")).collect();
        *out += &format!("  rejected chunks: {}\n", r.join(", "));
    }
    for s in &e.streams {
        stream(out, s);
    }
}

fn stream(out: &mut String, s: &StreamStatus) {
    *out += &format!(
        "  stream {}: {} batches, {} learner(s){}\n",
        s.id,
        s.batches,
        s.learners,
        s.waiting.as_ref().map_or(String::new(), |w| format!(", waiting: {w}"))
    );
    let (off, on) = (&s.selectors.offline, &s.selectors.online);
    if off != "uniform" || on != "uniform" {
        let p = &s.priorities;
        *out += &format!(
            "    selectors: offline {off}, online {on}; priority state {:.1} MiB; updates {} \
                applied, {} stale, {} unknown, {} invalid; {} FIFO/LIFO items overwritten \
                unserved\n",
            p.bytes as f64 / (1u64 << 20) as f64,
            p.updates,
            p.stale,
            p.unknown,
            p.invalid,
            p.skipped
        );
    }
}
