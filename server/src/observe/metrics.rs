//! The daemon's status in the OpenMetrics text format (what Prometheus
//! scrapes): the figures of `raed status`, per experiment and per stream,
//! the process's memory, descriptors and mappings against their budgets,
//! and CPU time per thread role. Counters are the status's running totals,
//! so they only rise while an experiment lives; gauges are its levels and
//! rates. Every family is named `raed_...`; a counter's sample ends in
//! `_total`, as the format requires.

use raed_client::sampler::{AgeStats, AGE_BUCKETS};
use raed_client::status::{DaemonStatus, Log2Histogram};
use std::collections::BTreeMap;
use std::fmt::Write;

/// The content type of the OpenMetrics text format.
pub const CONTENT_TYPE: &str = "application/openmetrics-text; version=1.0.0; charset=utf-8";

#[derive(Clone, Copy, PartialEq)]
enum Kind {
    Counter,
    Gauge,
    Histogram,
}

/// One metric family: its samples by label set, in the order added.
struct Family {
    kind: Kind,
    help: &'static str,
    samples: Vec<(String, f64)>,
}

/// Families by name, written in name order, each whole.
#[derive(Default)]
struct Families(BTreeMap<&'static str, Family>);

impl Families {
    fn add(
        &mut self,
        name: &'static str,
        kind: Kind,
        help: &'static str,
        labels: &[(&str, &str)],
        v: f64,
    ) {
        let f = self.0.entry(name).or_insert(Family { kind, help, samples: Vec::new() });
        let mut l = String::new();
        for (i, (k, v)) in labels.iter().enumerate() {
            let _ = write!(l, "{}{k}=\"{}\"", if i == 0 { "" } else { "," }, escape(v));
        }
        f.samples.push((l, v));
    }

    fn counter(&mut self, name: &'static str, help: &'static str, labels: &[(&str, &str)], v: f64) {
        self.add(name, Kind::Counter, help, labels, v)
    }

    fn gauge(&mut self, name: &'static str, help: &'static str, labels: &[(&str, &str)], v: f64) {
        self.add(name, Kind::Gauge, help, labels, v)
    }

    /// A histogram of item ages: cumulative buckets (`le` their largest
    /// age, `+Inf` last), then `_count` and `_sum`. A sample's own suffix
    /// is kept before a `|` in its label text.
    fn ages(
        &mut self,
        name: &'static str,
        help: &'static str,
        labels: &[(&str, &str)],
        a: &AgeStats,
    ) {
        let upper: Vec<(String, u64)> = a
            .buckets
            .iter()
            .enumerate()
            .take(AGE_BUCKETS - 1)
            .map(|(k, n)| (AgeStats::upper(k).to_string(), *n))
            .collect();
        self.histogram(name, help, labels, &upper, a.count(), a.sum as f64)
    }

    /// A power-of-two histogram: `le` 0 for the zeros, then 2^(e+1) for
    /// each bucket `e`.
    fn log2(
        &mut self,
        name: &'static str,
        help: &'static str,
        labels: &[(&str, &str)],
        h: &Log2Histogram,
    ) {
        let mut upper = vec![("0".to_string(), h.zero)];
        upper.extend(h.buckets.iter().map(|(e, n)| (number(2f64.powi(e + 1)), *n)));
        self.histogram(name, help, labels, &upper, h.count, h.sum)
    }

    /// A histogram family's samples: cumulative buckets with their `le`
    /// (increasing), `+Inf`, `_count` and `_sum`. A sample's own suffix is
    /// kept before a `|` in its label text.
    fn histogram(
        &mut self,
        name: &'static str,
        help: &'static str,
        labels: &[(&str, &str)],
        buckets: &[(String, u64)],
        count: u64,
        sum: f64,
    ) {
        let f = self.0.entry(name).or_insert(Family {
            kind: Kind::Histogram,
            help,
            samples: Vec::new(),
        });
        let mut l = String::new();
        for (k, v) in labels {
            let _ = write!(l, "{k}=\"{}\",", escape(v));
        }
        let mut seen = 0u64;
        for (le, n) in buckets {
            seen += n;
            f.samples.push((format!("_bucket|{l}le=\"{le}\""), seen as f64));
        }
        f.samples.push((format!("_bucket|{l}le=\"+Inf\""), count as f64));
        let bare = l.trim_end_matches(',');
        f.samples.push((format!("_count|{bare}"), count as f64));
        f.samples.push((format!("_sum|{bare}"), sum));
    }

    fn render(&self) -> String {
        let mut s = String::new();
        for (name, f) in &self.0 {
            let (kind, suffix) = match f.kind {
                Kind::Counter => ("counter", "_total"),
                Kind::Gauge => ("gauge", ""),
                // Its samples carry their own suffix (`_bucket`, ...).
                Kind::Histogram => ("histogram", ""),
            };
            let _ = writeln!(s, "# TYPE {name} {kind}");
            let _ = writeln!(s, "# HELP {name} {}", escape(f.help));
            for (labels, v) in &f.samples {
                let (own, labels) = match labels.split_once('|') {
                    Some((own, l)) => (own, l),
                    None => ("", labels.as_str()),
                };
                let braces =
                    if labels.is_empty() { String::new() } else { format!("{{{labels}}}") };
                let _ = writeln!(s, "{name}{suffix}{own}{braces} {}", number(*v));
            }
        }
        s.push_str("# EOF\n");
        s
    }
}

/// A label value or help text escaped as the format asks (backslash,
/// double quote, line feed).
fn escape(s: &str) -> String {
    s.replace('\\', "\\\\").replace('"', "\\\"").replace('\n', "\\n")
}

fn number(v: f64) -> String {
    if v.is_nan() {
        "NaN".into()
    } else if v.is_infinite() {
        if v > 0.0 { "+Inf" } else { "-Inf" }.into()
    } else if v == v.trunc() && v.abs() < 9e15 {
        format!("{}", v as i64)
    } else {
        format!("{v}")
    }
}

/// The exposition of a status and the threads' CPU time by role.
pub fn render(st: &DaemonStatus, cpu: &BTreeMap<&'static str, f64>) -> String {
    use Kind::{Counter, Gauge};
    let mut f = Families::default();
    let d = &st.daemon;
    f.gauge("raed_uptime_seconds", "Seconds since the daemon started.", &[], d.uptime_s);
    f.gauge(
        "raed_resident_memory_bytes",
        "Resident set of the daemon process.",
        &[],
        d.rss_bytes as f64,
    );
    f.gauge(
        "raed_ring_shm_bytes",
        "Shared memory of every experiment's online ring.",
        &[],
        d.ring_shm_bytes as f64,
    );
    f.gauge("raed_sampler_workers", "Sampler worker threads.", &[], d.sampler_workers as f64);
    f.gauge(
        "raed_archives_mapped",
        "Sealed archives in the catalog, shared by the streams that select them.",
        &[],
        d.archives_mapped as f64,
    );
    f.gauge(
        "raed_archives_resident_bytes",
        "Bytes of catalog archives read into memory rather than mapped.",
        &[],
        d.archives_resident_bytes as f64,
    );
    f.gauge("raed_mappings", "Memory mappings the daemon holds.", &[], d.mappings as f64);
    f.gauge(
        "raed_mappings_budget",
        "Most mappings before new experiments and streams are refused.",
        &[],
        d.max_mappings as f64,
    );
    f.gauge("raed_open_fds", "File descriptors the daemon holds.", &[], d.fds as f64);
    f.gauge("raed_open_fds_budget", "The descriptor limit (RLIMIT_NOFILE).", &[], d.max_fds as f64);
    f.gauge("raed_experiments_open", "Open experiments.", &[], st.experiments.len() as f64);
    f.gauge(
        "raed_archives_unsealed",
        "Closed experiments whose archive could not be sealed.",
        &[],
        st.unsealed.len() as f64,
    );
    f.gauge(
        "raed_archives_damaged",
        "Archives found damaged while in use.",
        &[],
        st.damaged_archives.len() as f64,
    );
    for (role, s) in cpu {
        f.counter(
            "raed_thread_cpu_seconds",
            "CPU time (user and system) of the daemon's threads, by role.",
            &[("role", role)],
            *s,
        );
    }
    for e in &st.experiments {
        let x: &[(&str, &str)] = &[("experiment", &e.name)];
        let c = |f: &mut Families, n, h, v: u64| f.add(n, Counter, h, x, v as f64);
        c(
            &mut f,
            "raed_steps_ingested",
            "Steps taken into the ring and the archive.",
            e.steps_ingested,
        );
        c(&mut f, "raed_chunks", "Chunks taken from writers.", e.chunks);
        c(&mut f, "raed_episodes", "Episodes ended.", e.episodes);
        c(
            &mut f,
            "raed_episodes_truncated_by_dead_actors",
            "Episodes ended truncated because their writer died.",
            e.episodes_truncated_by_dead_actors,
        );
        c(
            &mut f,
            "raed_duplicate_chunks_skipped",
            "Chunks a writer sent again after a reconnect, skipped.",
            e.duplicates_skipped,
        );
        c(
            &mut f,
            "raed_archived_episodes",
            "Episodes appended to the archive.",
            e.archived_episodes,
        );
        c(&mut f, "raed_archived_steps", "Steps appended to the archive.", e.archived_steps);
        c(
            &mut f,
            "raed_archive_lost_episodes",
            "Episodes the archive writer could not keep (a full disk, an I/O error).",
            e.archive_lost_episodes,
        );
        c(
            &mut f,
            "raed_batches_served",
            "Batches served to the experiment's streams.",
            e.batches_served,
        );
        for (side, n) in [("offline", e.offline_items), ("online", e.online_items)] {
            f.add(
                "raed_items_served",
                Counter,
                "Items served, by side.",
                &[("experiment", &e.name), ("side", side)],
                n as f64,
            );
        }
        for (reason, n) in &e.rejected_chunks {
            f.add(
                "raed_rejected_chunks",
                Counter,
                "Chunks refused, by reason.",
                &[("experiment", &e.name), ("reason", reason)],
                *n as f64,
            );
        }
        let g = |f: &mut Families, n, h, v: f64| f.add(n, Gauge, h, x, v);
        g(
            &mut f,
            "raed_experiment_age_seconds",
            "Seconds since the experiment was created.",
            e.age_s,
        );
        g(
            &mut f,
            "raed_archive_backlog_bytes",
            "Bytes of finished episodes waiting for the archive writer.",
            e.archive_backlog_bytes as f64,
        );
        g(
            &mut f,
            "raed_archive_failing",
            "1 while the archive writer is failing.",
            f64::from(u8::from(e.archive_error.is_some())),
        );
        g(
            &mut f,
            "raed_ring_capacity_steps",
            "Steps the online ring holds.",
            e.ring_capacity as f64,
        );
        g(&mut f, "raed_ring_fill_ratio", "Committed ring steps over its capacity.", e.ring_fill);
        if let Some(share) = e.realised_offline_share {
            g(&mut f, "raed_realised_offline_share", "Offline items over all items served.", share);
        }
        if e.steps_ingested > 0 {
            let items = (e.offline_items + e.online_items) as f64;
            g(
                &mut f,
                "raed_samples_per_insert",
                "Items served per step ingested, since the experiment began.",
                items / e.steps_ingested as f64,
            );
        }
        g(
            &mut f,
            "raed_insert_rate_steps_per_second",
            "Steps ingested per second, over the last seconds.",
            e.insert_rate_steps_per_s,
        );
        g(
            &mut f,
            "raed_sample_rate_items_per_second",
            "Items served per second, over the last seconds.",
            e.sample_rate_items_per_s,
        );
        g(&mut f, "raed_actors_connected", "Writers connected.", e.connected_actors as f64);
        g(
            &mut f,
            "raed_actors_active",
            "Writers that sent a chunk lately.",
            e.active_actors as f64,
        );
        g(&mut f, "raed_open_episodes", "Episodes begun and not ended.", e.open_episodes as f64);
        if let Some(newest) = e.policy.newest {
            g(
                &mut f,
                "raed_policy_newest_version",
                "The newest params version a learner published.",
                newest as f64,
            );
            g(
                &mut f,
                "raed_policy_actors",
                "Actors of the last minute whose chunks name the params version they act with.",
                e.policy.actors as f64,
            );
            g(
                &mut f,
                "raed_policy_lag_max_versions",
                "The most params versions an actor's policy is behind the newest.",
                e.policy.lag_max as f64,
            );
            g(
                &mut f,
                "raed_policy_lag_mean_versions",
                "The mean params versions the actors' policies are behind the newest.",
                e.policy.lag_mean,
            );
        }
        g(&mut f, "raed_streams_open", "Batch streams open.", e.streams.len() as f64);
        for s in &e.streams {
            let id = s.id.to_string();
            let l: &[(&str, &str)] = &[("experiment", &e.name), ("stream", &id)];
            let c = |f: &mut Families, n, h, v: u64| f.add(n, Counter, h, l, v as f64);
            c(&mut f, "raed_stream_batches", "Batches the stream sent.", s.batches);
            c(&mut f, "raed_stream_errors", "Batches the stream could not serve.", s.errors);
            c(
                &mut f,
                "raed_stream_online_redraws",
                "Online draws redrawn (incomplete, or overwritten while read).",
                s.stats.online_redraws,
            );
            c(
                &mut f,
                "raed_stream_priority_updates",
                "Priority updates applied.",
                s.priorities.updates,
            );
            c(
                &mut f,
                "raed_stream_priority_updates_dropped",
                "Priority updates dropped: stale, unknown or invalid.",
                s.priorities.stale + s.priorities.unknown + s.priorities.invalid,
            );
            let g = |f: &mut Families, n, h, v: f64| f.add(n, Gauge, h, l, v);
            g(
                &mut f,
                "raed_stream_learners",
                "Learner clients connected to the stream.",
                s.learners as f64,
            );
            g(
                &mut f,
                "raed_stream_waiting",
                "1 while the stream waits (the rate limiter, more data).",
                f64::from(u8::from(s.waiting.is_some())),
            );
            g(
                &mut f,
                "raed_stream_priority_state_bytes",
                "Bytes of priority state (sum trees, queues).",
                s.priorities.bytes as f64,
            );
            let sl: &[(&str, &str)] = &[("experiment", &e.name), ("stream", &id)];
            if s.priorities_set.count > 0 {
                f.log2(
                    "raed_stream_priorities_set",
                    "Priorities the stream's learners set, in power-of-two buckets.",
                    sl,
                    &s.priorities_set,
                );
            }
            if s.is_weights.count > 0 {
                f.log2(
                    "raed_stream_is_weights",
                    "Normalised IS weights of the items of the stream's prioritized batches.",
                    sl,
                    &s.is_weights,
                );
            }
            for (side, a) in [("offline", &s.stats.offline_age), ("online", &s.stats.online_age)] {
                f.ages(
                    "raed_stream_item_age_steps",
                    "Ages of the items gathered, in env steps: \
                    online, steps the ring committed after the item; offline, steps its archive \
                    holds after it.",
                    &[("experiment", &e.name), ("stream", &id), ("side", side)],
                    a,
                );
            }
            for (side, m) in
                [("offline", s.priorities.max_offline), ("online", s.priorities.max_online)]
            {
                f.add(
                    "raed_stream_priority_max",
                    Gauge,
                    "Largest priority seen, by side.",
                    &[("experiment", &e.name), ("stream", &id), ("side", side)],
                    f64::from(m),
                );
            }
        }
    }
    if let Some(r) = &st.remote {
        let c = |f: &mut Families, n, h, v: u64| f.add(n, Counter, h, &[], v as f64);
        c(
            &mut f,
            "raed_remote_control_calls",
            "Remote control requests answered.",
            r.control_calls,
        );
        c(&mut f, "raed_remote_chunks", "Remote writers' chunks relayed to ingest.", r.chunks);
        c(
            &mut f,
            "raed_remote_chunks_duplicate",
            "Remote chunks dropped as already relayed.",
            r.chunks_duplicate,
        );
        c(
            &mut f,
            "raed_remote_chunks_after_gap",
            "Remote chunks dropped after a missing one (sent again).",
            r.chunks_after_gap,
        );
        c(
            &mut f,
            "raed_remote_chunks_unopened",
            "Remote chunks of writers that had not opened the experiment here.",
            r.chunks_unopened,
        );
        c(
            &mut f,
            "raed_remote_writers_gone",
            "Remote writers whose liveliness ended.",
            r.writers_gone,
        );
        c(&mut f, "raed_remote_streams_opened", "Remote streams opened.", r.streams_opened);
        c(&mut f, "raed_remote_batches", "Batches sent to remote streams.", r.batches);
        c(&mut f, "raed_remote_refused", "Remote messages refused.", r.refused);
    }
    f.render()
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A status with one experiment and one stream.
    pub(crate) fn sample() -> serde_json::Value {
        serde_json::from_str(
            r#"{
            "daemon": { "pid": 1, "root": "/r", "uptime_s": 2.5, "rss_bytes": 4096,
                "ring_shm_bytes": 0, "sampler_workers": 1, "archives_mapped": 0,
                "archives_resident_bytes": 0, "mappings": 10, "max_mappings": 65530,
                "fds": 5, "max_fds": 1024 },
            "experiments": [{ "name": "a \"quoted\"\nname", "archive": "x", "age_s": 1.0,
                "steps_ingested": 100, "chunks": 4, "episodes": 2,
                "episodes_truncated_by_dead_actors": 0, "duplicates_skipped": 0,
                "archived_episodes": 2, "archived_steps": 100, "archive_backlog_bytes": 0,
                "archive_error": null, "archive_lost_episodes": 0, "archive_last_loss": null,
                "ring_capacity": 1000, "ring_fill": 0.1, "batches_served": 3,
                "offline_items": 30, "online_items": 90, "realised_offline_share": 0.25,
                "insert_rate_steps_per_s": 0.0, "sample_rate_items_per_s": 1.5,
                "rejected_chunks": { "schema": 1 }, "connected_actors": 0,
                "active_actors": 0, "open_episodes": 0, "last_chunk_by_actor": {},
                "streams": [{ "id": 9, "batches": 3, "errors": 0, "learners": 1,
                    "waiting": null,
                    "stats": { "batches": 3, "offline_items": 30, "online_items": 90,
                        "per_archive": [30], "online_redraws": 0 },
                    "selectors": { "offline": "uniform", "online": "uniform" },
                    "priorities": { "bytes": 0, "updates": 0, "stale": 0, "unknown": 0,
                        "invalid": 0, "skipped": 0, "max_offline": 1.0, "max_online": 1.0 } }] }],
            "unsealed": []
        }"#,
        )
        .unwrap()
    }

    #[test]
    fn families_are_whole_counters_end_in_total_and_labels_are_escaped() {
        let st: DaemonStatus = serde_json::from_value(sample()).unwrap();
        let mut cpu = BTreeMap::new();
        cpu.insert("ingest", 0.25);
        let text = render(&st, &cpu);
        assert!(text.ends_with("# EOF\n"));
        assert!(
            text.contains(
                "raed_steps_ingested_total{experiment=\"a \\\"quoted\\\"\\nname\"} 100\n"
            ),
            "{text}"
        );
        assert!(
            text.contains("raed_samples_per_insert{experiment=\"a \\\"quoted\\\"\\nname\"} 1.2\n"),
            "{text}"
        );
        assert!(text.contains("raed_thread_cpu_seconds_total{role=\"ingest\"} 0.25\n"));
        assert!(text.contains("# TYPE raed_ring_fill_ratio gauge\n"));
        // Each family's TYPE line once, its samples right after it.
        let mut seen = std::collections::BTreeSet::new();
        let mut current = String::new();
        for line in text.lines() {
            if let Some(rest) = line.strip_prefix("# TYPE ") {
                current = rest.split(' ').next().unwrap().to_string();
                assert!(seen.insert(current.clone()), "{current} twice");
            } else if !line.starts_with('#') {
                assert!(line.starts_with(&current), "{line} outside its family {current}");
            }
        }
        assert_eq!(number(f64::NAN), "NaN");
        assert_eq!(number(3.0), "3");
    }
}
