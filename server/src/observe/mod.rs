//! What the daemon shows of itself while it runs, off the data path: the
//! Prometheus endpoint (`metrics`), the live page (`http`, its page in
//! `page.html`) and the TensorBoard scalars (`tensorboard`). They all read
//! the same [`DaemonStatus`] that `raed status` prints: a thread that wants
//! one raises a flag, the control thread (which owns the status's
//! sources, and never gathers or ingests) builds it between requests and
//! hands it over. Nothing here touches a ring, an archive or a batch.

pub mod http;
pub mod metrics;
pub mod tensorboard;

use raed_client::status::DaemonStatus;
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

/// The hand-over of status snapshots from the control thread.
#[derive(Default)]
pub struct Snapshots {
    want: AtomicBool,
    latest: Mutex<Option<(Instant, Arc<DaemonStatus>)>>,
    ready: Condvar,
    /// The last status of each experiment closed since the TensorBoard
    /// thread last looked (only kept while that thread runs).
    closed: Mutex<Vec<raed_client::status::ExperimentStatus>>,
}

/// How long a face waits for the control thread's snapshot.
const WAIT: Duration = Duration::from_secs(2);

impl Snapshots {
    /// A status built after this call, or None if the control thread did
    /// not answer within 2 s (it is stopping, or stuck behind a request).
    pub fn fresh(&self) -> Option<Arc<DaemonStatus>> {
        let asked = Instant::now();
        self.want.store(true, Ordering::Release);
        let mut g = self.latest.lock().unwrap_or_else(|e| e.into_inner());
        loop {
            if let Some((_, s)) = g.as_ref().filter(|(at, _)| *at >= asked) {
                return Some(s.clone());
            }
            let left = WAIT.checked_sub(asked.elapsed())?;
            g = self.ready.wait_timeout(g, left).unwrap_or_else(|e| e.into_inner()).0;
            self.want.store(true, Ordering::Release);
        }
    }

    /// Whether a face waits for a snapshot (the flag is taken).
    pub(crate) fn wanted(&self) -> bool {
        self.want.load(Ordering::Acquire) && self.want.swap(false, Ordering::AcqRel)
    }

    /// The last status of an experiment that closes now, for its final
    /// TensorBoard interval (an experiment shorter than one interval gets
    /// its run from it).
    pub(crate) fn closing(&self, e: raed_client::status::ExperimentStatus) {
        self.closed.lock().unwrap_or_else(|e| e.into_inner()).push(e);
    }

    /// The experiments closed since the last call.
    pub(crate) fn take_closed(&self) -> Vec<raed_client::status::ExperimentStatus> {
        std::mem::take(&mut *self.closed.lock().unwrap_or_else(|e| e.into_inner()))
    }

    /// Hands over a status whose building began at `at`.
    pub(crate) fn publish(&self, at: Instant, s: DaemonStatus) {
        *self.latest.lock().unwrap_or_else(|e| e.into_inner()) = Some((at, Arc::new(s)));
        self.ready.notify_all();
    }
}

/// The role of a daemon thread, from its name (`raed-sampler-3` is a
/// sampler worker; the main thread, named after the binary, is control).
pub fn role(thread: &str) -> &'static str {
    match thread {
        t if t.starts_with("raed-ingest") => "ingest",
        t if t.starts_with("raed-streams") => "streams",
        t if t.starts_with("raed-sampler") => "sampler",
        t if t.starts_with("raed-archive") => "archive",
        t if t.starts_with("raed-gw") => "gateway",
        t if t.starts_with("raed-obs") => "observe",
        t if t.starts_with("raed-reseal") => "archive",
        "raed" => "control",
        // Zenoh's runtime (rx-0, tx-0, net-0, acc-0, app-0, ...).
        t if ["rx-", "tx-", "net-", "acc-", "app-"].iter().any(|p| t.starts_with(p)) => "zenoh",
        _ => "other",
    }
}

/// CPU seconds (user and system) each role's threads have used, from
/// `/proc/self/task/*/stat`, including threads still running only; empty
/// where /proc cannot be read.
pub fn thread_cpu() -> BTreeMap<&'static str, f64> {
    let mut out = BTreeMap::new();
    // SAFETY: sysconf reads a constant of the system; no memory is passed.
    let ticks = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    let ticks = if ticks > 0 { ticks as f64 } else { 100.0 };
    let Ok(tasks) = std::fs::read_dir("/proc/self/task") else { return out };
    for t in tasks.flatten() {
        let Ok(stat) = std::fs::read_to_string(t.path().join("stat")) else { continue };
        // `pid (comm) state ...`: comm may hold spaces and parentheses, so
        // it ends at the last `)`.
        let (Some(open), Some(close)) = (stat.find('('), stat.rfind(')')) else { continue };
        let name = &stat[open + 1..close];
        let rest: Vec<&str> = stat[close + 1..].split_whitespace().collect();
        // Fields 14 and 15 of stat(5) (utime, stime), counted from `state`
        // as field 3.
        let (Some(u), Some(s)) = (rest.get(11), rest.get(12)) else { continue };
        let (Ok(u), Ok(s)) = (u.parse::<u64>(), s.parse::<u64>()) else { continue };
        *out.entry(role(name)).or_insert(0.0) += (u + s) as f64 / ticks;
    }
    out
}

/// Starts the faces the settings ask for. Their threads end when `stop`
/// is set; an address that cannot be bound fails the start.
pub fn spawn(
    root: &std::path::Path,
    settings: &crate::settings::Settings,
    snapshots: &Arc<Snapshots>,
    stop: &Arc<AtomicBool>,
) -> anyhow::Result<Faces> {
    let mut faces = Faces::default();
    if let Some(addr) = settings.metrics {
        let s = http::Server::bind(addr, http::Routes::Metrics, root, snapshots.clone(), stop)?;
        faces.at.metrics = Some(s.addr);
        if !addr.ip().is_loopback() {
            eprintln!(
                "raed: the metrics endpoint listens past loopback, on {addr}: anyone who \
                reaches it reads the experiments' names and counters"
            );
        }
        faces.threads.push(s.thread);
    }
    if let Some(addr) = settings.http {
        let s = http::Server::bind(addr, http::Routes::Page, root, snapshots.clone(), stop)?;
        faces.at.http = Some(s.addr);
        faces.threads.push(s.thread);
    }
    if let Some((dir, every)) = &settings.tensorboard {
        let dir = if dir.as_os_str().is_empty() { root.join("tensorboard") } else { dir.clone() };
        faces.at.tensorboard = Some(dir.clone());
        faces.threads.push(tensorboard::spawn(dir, *every, snapshots.clone(), stop.clone())?);
    }
    Ok(faces)
}

/// Where the faces listen or write (what `raed status` says of them).
#[derive(Clone, Debug, Default)]
pub struct Where {
    pub metrics: Option<std::net::SocketAddr>,
    pub http: Option<std::net::SocketAddr>,
    pub tensorboard: Option<std::path::PathBuf>,
}

/// The faces started, and their threads.
#[derive(Default)]
pub struct Faces {
    pub at: Where,
    pub threads: Vec<std::thread::JoinHandle<()>>,
}

impl Faces {
    pub fn join(self) {
        for t in self.threads {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn roles_are_read_from_thread_names_and_this_threads_time_is_counted() {
        assert_eq!(role("raed-sampler-12"), "sampler");
        assert_eq!(role("raed-archive-exp"), "archive");
        assert_eq!(role("raed"), "control");
        assert_eq!(role("rx-3"), "zenoh");
        assert_eq!(role("cargo"), "other");
        let t0 = Instant::now();
        let mut x = 0u64;
        while t0.elapsed() < Duration::from_millis(300) {
            x = x.wrapping_mul(6364136223846793005).wrapping_add(1);
        }
        std::hint::black_box(x);
        let cpu = thread_cpu();
        assert!(cpu.values().sum::<f64>() >= 0.1, "{cpu:?}");
    }

    #[test]
    fn a_snapshot_is_one_built_after_the_ask() {
        let s = Arc::new(Snapshots::default());
        assert!(!s.wanted());
        let control = {
            let s = s.clone();
            std::thread::spawn(move || {
                for _ in 0..200 {
                    if s.wanted() {
                        let mut st: DaemonStatus =
                            serde_json::from_value(crate::observe::metrics::tests::sample())
                                .unwrap();
                        st.daemon.pid = 7;
                        s.publish(Instant::now(), st);
                        return;
                    }
                    std::thread::sleep(Duration::from_millis(5));
                }
            })
        };
        assert_eq!(s.fresh().map(|d| d.daemon.pid), Some(7));
        control.join().unwrap();
        // Nobody builds one now: the ask times out rather than hang, and
        // the old snapshot is not handed out as fresh.
        assert!(s.fresh().is_none());
    }
}
