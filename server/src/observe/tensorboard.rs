//! The daemon's TensorBoard scalars: every interval, each open
//! experiment's replay figures from the status snapshot, written to its
//! own run (`<dir>/<experiment>`, so `tensorboard --logdir <dir>` shows one
//! run per experiment) at the experiment's env steps. Rates and shares are
//! given twice: over the last interval (what the replay does now) and
//! since the experiment began.

use super::Snapshots;
use raed_client::sampler::AgeStats;
use raed_client::status::{ExperimentStatus, Log2Histogram};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// A run's directory name for an experiment: its name with anything but
/// letters, digits, `-`, `_`, `.` and `=` replaced by `_` (and never `.`
/// or `..`).
pub fn run_name(experiment: &str) -> String {
    let s: String = experiment
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() || "-_.=".contains(c) { c } else { '_' })
        .collect();
    match s.as_str() {
        "" | "." | ".." => format!("_{s}"),
        _ => s,
    }
}

/// What the last interval's figures are measured against.
pub struct Last {
    at: Instant,
    steps: u64,
    items: u64,
    offline: u64,
    /// Each stream's item ages (online, offline) at the last interval.
    ages: BTreeMap<u64, (AgeStats, AgeStats)>,
    /// Each stream's priorities set and IS weights at the last interval.
    hists: BTreeMap<u64, (Log2Histogram, Log2Histogram)>,
}

/// The priorities an experiment's learners set and the IS weights its
/// streams planned since `last`.
fn interval_hists(e: &ExperimentStatus, last: &Last) -> (Log2Histogram, Log2Histogram) {
    let (mut set, mut weights) = (Log2Histogram::default(), Log2Histogram::default());
    let none = (Log2Histogram::default(), Log2Histogram::default());
    for s in &e.streams {
        let prev = last.hists.get(&s.id).unwrap_or(&none);
        set.merge(&s.priorities_set.since(&prev.0));
        weights.merge(&s.is_weights.since(&prev.1));
    }
    (set, weights)
}

/// A power-of-two histogram as TensorBoard's: each bucket's count at 1.5
/// times its lower bound (the zeros at 0).
fn log2_histogram(h: &Log2Histogram) -> raed_tb::Histogram {
    let mut t = raed_tb::Histogram::default();
    t.add_n(0.0, h.zero);
    for (e, n) in &h.buckets {
        t.add_n(1.5 * 2f64.powi(*e), *n);
    }
    t
}

fn add(into: &mut AgeStats, a: &AgeStats) {
    if into.buckets.len() < a.buckets.len() {
        into.buckets.resize(a.buckets.len(), 0);
    }
    into.buckets.iter_mut().zip(&a.buckets).for_each(|(x, y)| *x += y);
    into.sum += a.sum;
}

/// The ages of the items an experiment's streams gathered since `last`
/// (every item of a stream that was not there then): (online, offline).
pub fn interval_ages(e: &ExperimentStatus, last: &Last) -> (AgeStats, AgeStats) {
    let (mut on, mut off) = (AgeStats::default(), AgeStats::default());
    let none = (AgeStats::default(), AgeStats::default());
    for s in &e.streams {
        let prev = last.ages.get(&s.id).unwrap_or(&none);
        add(&mut on, &s.stats.online_age.since(&prev.0));
        add(&mut off, &s.stats.offline_age.since(&prev.1));
    }
    (on, off)
}

/// An age histogram as TensorBoard's: each bucket's count at the middle of
/// its range.
fn age_histogram(a: &AgeStats) -> raed_tb::Histogram {
    let mut h = raed_tb::Histogram::default();
    for (k, &n) in a.buckets.iter().enumerate() {
        let lo = if k == 0 { 0 } else { AgeStats::upper(k - 1) + 1 };
        let hi = AgeStats::upper(k).min(lo.saturating_mul(2));
        h.add_n((lo as f64 + hi as f64) / 2.0, n);
    }
    h
}

struct Run {
    archive: String,
    writer: raed_tb::EventWriter,
    last: Last,
    /// When a snapshot last listed its experiment.
    seen: Instant,
}

/// How long a run outlives its experiment's last snapshot, waiting for
/// the final interval its close hands over.
const KEEP: Duration = Duration::from_secs(60);

/// The scalars of one experiment at one interval.
pub fn scalars(e: &ExperimentStatus, last: Option<(&Last, Instant)>) -> Vec<(String, f64)> {
    let items = e.offline_items + e.online_items;
    let mut v: Vec<(String, f64)> = vec![
        ("ingest/steps".into(), e.steps_ingested as f64),
        ("ingest/episodes".into(), e.episodes as f64),
        ("archive/steps".into(), e.archived_steps as f64),
        ("archive/episodes".into(), e.archived_episodes as f64),
        ("archive/backlog_bytes".into(), e.archive_backlog_bytes as f64),
        ("archive/lost_episodes".into(), e.archive_lost_episodes as f64),
        ("ring/fill".into(), e.ring_fill),
        ("replay/batches".into(), e.batches_served as f64),
        ("replay/items".into(), items as f64),
        ("actors/connected".into(), e.connected_actors as f64),
    ];
    if let Some(s) = e.realised_offline_share {
        v.push(("replay/offline_share".into(), s));
    }
    if e.steps_ingested > 0 {
        v.push(("replay/samples_per_insert".into(), items as f64 / e.steps_ingested as f64));
    }
    if let Some(newest) = e.policy.newest {
        v.push(("policy/newest_version".into(), newest as f64));
        if e.policy.actors > 0 {
            v.push(("policy/lag_max".into(), e.policy.lag_max as f64));
            v.push(("policy/lag_mean".into(), e.policy.lag_mean));
        }
    }
    for (reason, n) in &e.rejected_chunks {
        v.push((format!("ingest/rejected_chunks/{reason}"), *n as f64));
    }
    if let Some((l, now)) = last {
        let dt = now.duration_since(l.at).as_secs_f64();
        let steps = e.steps_ingested.saturating_sub(l.steps);
        let got = items.saturating_sub(l.items);
        if dt > 0.0 {
            v.push(("ingest/steps_per_s".into(), steps as f64 / dt));
            v.push(("ingest/bytes_per_s".into(), (steps * e.step_bytes) as f64 / dt));
            v.push(("replay/items_per_s".into(), got as f64 / dt));
        }
        if steps > 0 {
            v.push(("replay/samples_per_insert_interval".into(), got as f64 / steps as f64));
        }
        if got > 0 {
            let off = e.offline_items.saturating_sub(l.offline);
            v.push(("replay/offline_share_interval".into(), off as f64 / got as f64));
        }
    }
    v
}

/// The interval's age scalars: the exact mean, and the largest age of the
/// bucket holding the median and the 99th percentile.
fn age_scalars(v: &mut Vec<(String, f64)>, side: &str, a: &AgeStats) {
    if a.count() > 0 {
        v.push((format!("age/{side}_mean"), a.sum as f64 / a.count() as f64));
        for (q, name) in [(0.5, "p50"), (0.99, "p99")] {
            if let Some(u) = a.quantile_upper(q) {
                v.push((format!("age/{side}_{name}_at_most"), u as f64));
            }
        }
    }
}

fn write(
    runs: &mut BTreeMap<String, Run>,
    dir: &Path,
    e: &ExperimentStatus,
    now: Instant,
) -> std::io::Result<()> {
    let fresh = runs.get(&e.name).is_none_or(|r| r.archive != e.archive);
    if fresh {
        // A new experiment of an old name gets its own run.
        let mut name = run_name(&e.name);
        if runs.contains_key(&e.name) || dir.join(&name).exists() {
            name = format!("{name}.{}", e.archive.get(..8).unwrap_or(&e.archive));
        }
        let writer = raed_tb::EventWriter::create(&dir.join(name))?;
        let last = Last {
            at: now,
            steps: 0,
            items: 0,
            offline: 0,
            ages: BTreeMap::new(),
            hists: BTreeMap::new(),
        };
        runs.insert(e.name.clone(), Run { archive: e.archive.clone(), writer, last, seen: now });
    }
    let run = runs.get_mut(&e.name).expect("inserted above");
    run.seen = now;
    let mut v = scalars(e, (!fresh).then_some((&run.last, now)));
    // A new run's first interval holds every item gathered so far.
    let (on, off) = interval_ages(e, &run.last);
    age_scalars(&mut v, "online", &on);
    age_scalars(&mut v, "offline", &off);
    let named: Vec<(&str, f64)> = v.iter().map(|(t, x)| (t.as_str(), *x)).collect();
    let step = e.steps_ingested as i64;
    run.writer.scalars(step, &named)?;
    run.writer.histogram("age/online", step, &age_histogram(&on))?;
    run.writer.histogram("age/offline", step, &age_histogram(&off))?;
    let (set, weights) = interval_hists(e, &run.last);
    run.writer.histogram("priorities/set", step, &log2_histogram(&set))?;
    run.writer.histogram("priorities/is_weights", step, &log2_histogram(&weights))?;
    run.writer.flush()?;
    run.last = Last {
        at: now,
        steps: e.steps_ingested,
        items: e.offline_items + e.online_items,
        offline: e.offline_items,
        ages: e
            .streams
            .iter()
            .map(|s| (s.id, (s.stats.online_age.clone(), s.stats.offline_age.clone())))
            .collect(),
        hists: e
            .streams
            .iter()
            .map(|s| (s.id, (s.priorities_set.clone(), s.is_weights.clone())))
            .collect(),
    };
    Ok(())
}

/// The writer thread: a snapshot every `every` until `stop`.
pub fn spawn(
    dir: PathBuf,
    every: Duration,
    snapshots: Arc<Snapshots>,
    stop: Arc<AtomicBool>,
) -> anyhow::Result<std::thread::JoinHandle<()>> {
    raed_tb::create_private_dir(&dir)
        .map_err(|e| anyhow::anyhow!("tensorboard {}: {e}", dir.display()))?;
    let h = std::thread::Builder::new().name("raed-obs-tb".into()).spawn(move || {
        let mut runs: BTreeMap<String, Run> = BTreeMap::new();
        let mut failing = false;
        let mut next = Instant::now() + every;
        while !stop.load(Ordering::Acquire) {
            // Each experiment closed: its final interval, and its run is
            // done with.
            let mut err = None;
            for e in snapshots.take_closed() {
                if let Err(x) = write(&mut runs, &dir, &e, Instant::now()) {
                    err = Some(format!("{}: {x}", e.name));
                }
                runs.remove(&e.name);
            }
            if Instant::now() < next && err.is_none() {
                std::thread::sleep((next - Instant::now()).min(Duration::from_millis(100)));
                continue;
            }
            if Instant::now() >= next {
                next += every;
                let Some(st) = snapshots.fresh() else { continue };
                let now = Instant::now();
                for e in &st.experiments {
                    if let Err(x) = write(&mut runs, &dir, e, now) {
                        err = Some(format!("{}: {x}", e.name));
                    }
                }
                // Runs of experiments gone without a final interval (the
                // daemon stopping) are let go after a while.
                runs.retain(|_, r| now.duration_since(r.seen) < KEEP);
            }
            // Said once when it starts failing (a full disk), once when it
            // recovers: the data path never waits on it.
            match (err, failing) {
                (Some(e), false) => {
                    eprintln!(
                        "raed: tensorboard {}: {e}; scalars are skipped until it can be written",
                        dir.display()
                    );
                    failing = true;
                }
                (None, true) => {
                    eprintln!("raed: tensorboard {}: written again", dir.display());
                    failing = false;
                }
                _ => {}
            }
        }
    });
    h.map_err(|e| anyhow::anyhow!("cannot start the tensorboard thread: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn run_names_stay_inside_the_directory() {
        assert_eq!(run_name("rae-seed1"), "rae-seed1");
        assert_eq!(run_name("a/b c"), "a_b_c");
        assert_eq!(run_name(".."), "_..");
        assert_eq!(run_name(""), "_");
    }
}
