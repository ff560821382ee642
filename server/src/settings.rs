//! The daemon's settings: a plain [`Config`] (what `raed start`'s flags and
//! TOML file say, every key optional) checked into [`Settings`].

use anyhow::{bail, Result};
use raed_client::remote::Locator;
use serde::Deserialize;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

/// The daemon's configuration, as `raed start`'s flags and its TOML file
/// (`raed start --config`) give it: every key optional, its default and
/// range in [`Settings::from_config`]; unknown keys are refused.
#[derive(Debug, Default, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Sleep of an idle loop turn, in microseconds (default 100; 1..=100000).
    pub poll_us: Option<u64>,
    /// Interval of dead-actor and dead-learner checks, in ms (default 200;
    /// 10..=60000).
    pub liveness_ms: Option<u64>,
    /// Directory of the online rings (default: the root's owner-only
    /// runtime directory under /dev/shm).
    pub shm_dir: Option<PathBuf>,
    /// fdatasync every archive append (default true).
    pub sync: Option<bool>,
    /// Most chunks taken from one experiment per ingest turn (default 16).
    pub ingest_burst: Option<usize>,
    /// Sampler worker threads that gather batches for every stream
    /// (default: the cores left after ingest, at least 1).
    pub sampler_workers: Option<usize>,
    /// Most MiB of finished episodes waiting for one experiment's archive
    /// writer before ingest waits for the disk (default 1024).
    pub archive_backlog_mib: Option<u64>,
    /// Most memory mappings the daemon holds before it refuses new
    /// experiments and streams (default: the kernel's vm.max_map_count).
    pub max_mappings: Option<usize>,
    /// Most KiB of an archive's smallest files read into memory rather
    /// than mapped (default 1024; 0 maps every file; at most 1048576).
    pub archive_resident_kib: Option<u64>,
    /// Resume the experiments a crashed daemon left open (default true).
    pub resume: Option<bool>,
    /// Zenoh endpoints (`tcp/HOST:PORT`) where remote clients reach the
    /// daemon (default: none; nothing listens on the network).
    pub listen: Option<Vec<String>>,
    /// Serve remote clients without TLS (only on loopback; default false).
    pub insecure: Option<bool>,
    /// Most streams open at once on the root (default 32; 1..=1024).
    pub max_streams: Option<usize>,
    /// Serve the daemon's gauges and counters in the OpenMetrics text
    /// format (Prometheus) at `http://ADDR:PORT/metrics` (default: not
    /// served; a bare PORT binds loopback).
    pub metrics: Option<String>,
    /// Serve the live page at `http://ADDR:PORT/` (loopback only; default:
    /// not served; a bare PORT binds loopback).
    pub http: Option<String>,
    /// Write per-experiment replay scalars as TensorBoard event files
    /// (default true).
    pub tensorboard: Option<bool>,
    /// Where (default: `<root>/tensorboard`), one run per experiment.
    pub tensorboard_dir: Option<PathBuf>,
    /// Interval of the TensorBoard scalars, in ms (default 10000;
    /// 100..=3600000).
    pub tensorboard_every_ms: Option<u64>,
}

impl Config {
    /// `self` with every key that `over` sets taken from `over`.
    pub fn overlay(self, over: Config) -> Config {
        Config {
            poll_us: over.poll_us.or(self.poll_us),
            liveness_ms: over.liveness_ms.or(self.liveness_ms),
            shm_dir: over.shm_dir.or(self.shm_dir),
            sync: over.sync.or(self.sync),
            ingest_burst: over.ingest_burst.or(self.ingest_burst),
            sampler_workers: over.sampler_workers.or(self.sampler_workers),
            archive_backlog_mib: over.archive_backlog_mib.or(self.archive_backlog_mib),
            max_mappings: over.max_mappings.or(self.max_mappings),
            archive_resident_kib: over.archive_resident_kib.or(self.archive_resident_kib),
            resume: over.resume.or(self.resume),
            listen: over.listen.or(self.listen),
            insecure: over.insecure.or(self.insecure),
            max_streams: over.max_streams.or(self.max_streams),
            metrics: over.metrics.or(self.metrics),
            http: over.http.or(self.http),
            tensorboard: over.tensorboard.or(self.tensorboard),
            tensorboard_dir: over.tensorboard_dir.or(self.tensorboard_dir),
            tensorboard_every_ms: over.tensorboard_every_ms.or(self.tensorboard_every_ms),
        }
    }
}

#[derive(Debug, Clone)]
pub struct Settings {
    pub poll: Duration,
    pub liveness: Duration,
    /// Where the online rings live; empty until `start` resolves the
    /// default, the root's runtime directory.
    pub shm_dir: PathBuf,
    pub sync: bool,
    pub burst: usize,
    pub workers: usize,
    pub archive_backlog: u64,
    pub budget: crate::budget::Budget,
    /// Bytes of each archive read into memory rather than mapped.
    pub archive_resident: u64,
    /// Resume the experiments a crashed daemon left open (`--no-resume`:
    /// seal them).
    pub resume: bool,
    /// Where remote clients reach the gateway (empty: no gateway).
    pub listen: Vec<Locator>,
    /// Most streams open at once.
    pub max_streams: usize,
    /// Where the Prometheus endpoint and the live page bind, if anywhere.
    pub metrics: Option<SocketAddr>,
    pub http: Option<SocketAddr>,
    /// TensorBoard event files: their directory (empty: `<root>/tensorboard`,
    /// resolved by `start`) and interval; None: not written.
    pub tensorboard: Option<(PathBuf, Duration)>,
}

/// An HTTP face's address: `ADDR:PORT`, or a bare `PORT` on loopback.
pub fn http_addr(key: &str, text: &str) -> Result<SocketAddr> {
    if let Ok(port) = text.parse::<u16>() {
        return Ok(SocketAddr::from(([127, 0, 0, 1], port)));
    }
    text.parse::<SocketAddr>().map_err(|_| {
        anyhow::anyhow!("{key} {text:?}: not ADDR:PORT (e.g. 127.0.0.1:9464) or a PORT")
    })
}

/// Most streams a daemon may be told to serve at once.
pub const MAX_STREAMS: usize = 1024;

/// Most sampler workers (more gain nothing on any machine this runs on).
pub const MAX_WORKERS: usize = 256;

/// The default worker count: the cores left after the ingest thread.
pub fn default_workers() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get()).saturating_sub(1).max(1)
}

impl Settings {
    /// The settings of `config`, each key checked against its range.
    pub fn from_config(config: &Config) -> Result<Settings> {
        let workers = config.sampler_workers.unwrap_or_else(default_workers);
        if workers == 0 || workers > MAX_WORKERS {
            bail!("sampler_workers {workers}: must be in 1..={MAX_WORKERS}");
        }
        // A poll or liveness interval this long would leave requests or dead
        // peers unanswered for good: refused, with the range.
        let poll_us = config.poll_us.unwrap_or(100);
        if !(1..=100_000).contains(&poll_us) {
            bail!("poll_us {poll_us}: must be in 1..=100000 (at most 0.1 s)");
        }
        let liveness_ms = config.liveness_ms.unwrap_or(200);
        if !(10..=60_000).contains(&liveness_ms) {
            bail!("liveness_ms {liveness_ms}: must be in 10..=60000");
        }
        let backlog = config.archive_backlog_mib.unwrap_or(1024);
        if backlog == 0 || backlog > 1 << 20 {
            bail!("archive_backlog_mib {backlog}: must be in 1..=1048576");
        }
        let max_mappings = config.max_mappings;
        if let Some(m) = max_mappings.filter(|&m| m <= crate::budget::RESERVE_MAPS) {
            bail!(
                "max_mappings {m}: must be above {}, the reserve kept free for one experiment or \
                stream",
                crate::budget::RESERVE_MAPS
            );
        }
        let resident_kib = config.archive_resident_kib.unwrap_or(1024);
        if resident_kib > 1 << 20 {
            bail!("archive_resident_kib {resident_kib}: must be in 0..=1048576 (1 GiB)");
        }
        let burst = config.ingest_burst.unwrap_or(16);
        if !(1..=4096).contains(&burst) {
            bail!("ingest_burst {burst}: must be in 1..=4096");
        }
        let max_streams = config.max_streams.unwrap_or(raed_client::ipc::MAX_STREAMS);
        if !(1..=MAX_STREAMS).contains(&max_streams) {
            bail!("max_streams {max_streams}: must be in 1..={MAX_STREAMS}");
        }
        let listen = listen_endpoints(config)?;
        let metrics = config.metrics.as_deref().map(|m| http_addr("metrics", m)).transpose()?;
        let http = config.http.as_deref().map(|m| http_addr("http", m)).transpose()?;
        if let Some(a) = http.filter(|a| !a.ip().is_loopback()) {
            bail!(
                "http {a}: the live page binds loopback only (it has no credentials yet); reach \
                it from another host through an SSH tunnel"
            );
        }
        let every = config.tensorboard_every_ms.unwrap_or(10_000);
        if !(100..=3_600_000).contains(&every) {
            bail!("tensorboard_every_ms {every}: must be in 100..=3600000");
        }
        let tensorboard = config.tensorboard.unwrap_or(true).then(|| {
            (config.tensorboard_dir.clone().unwrap_or_default(), Duration::from_millis(every))
        });
        Ok(Settings {
            metrics,
            http,
            tensorboard,
            listen,
            poll: Duration::from_micros(poll_us),
            liveness: Duration::from_millis(liveness_ms),
            shm_dir: config.shm_dir.clone().unwrap_or_default(),
            sync: config.sync.unwrap_or(true),
            burst,
            max_streams,
            workers,
            archive_backlog: backlog << 20,
            budget: crate::budget::Budget::at_start(max_mappings),
            archive_resident: resident_kib << 10,
            resume: config.resume.unwrap_or(true),
        })
    }
}

/// The endpoints of `listen`, checked: each a `tls/HOST:PORT` (TLS with
/// client certificates), or a `tcp/HOST:PORT` on loopback when
/// `insecure` says so.
fn listen_endpoints(config: &Config) -> Result<Vec<Locator>> {
    let mut out = Vec::new();
    for l in config.listen.iter().flatten() {
        let at = Locator::parse(l).map_err(|e| anyhow::anyhow!("listen: {e}"))?;
        if at.is_tls() {
            out.push(at);
            continue;
        }
        if !at.is_loopback() {
            bail!(
                "listen {l}: a daemon open past loopback must use TLS with client certificates: \
                listen on tls/{} (after `raed remote init`)",
                l.trim_start_matches("tcp/")
            );
        }
        if config.insecure != Some(true) {
            bail!(
                "listen {l}: serving remote clients without TLS needs --insecure (on loopback \
                only: every local user can connect)"
            );
        }
        out.push(at);
    }
    if config.insecure == Some(true) && !out.iter().any(|l| !l.is_tls()) {
        bail!("--insecure without --listen: there is nothing to serve insecurely");
    }
    Ok(out)
}

/// An adaptive idle wait: no pause while there is work, the short poll for
/// a while after it, then ten times less often (at most 2 ms), so an idle
/// daemon costs next to no CPU and any work brings the short poll back.
pub struct Idle {
    turns: u32,
    poll: Duration,
}

impl Idle {
    pub fn new(poll: Duration) -> Idle {
        Idle { turns: 0, poll }
    }

    /// The pause after a turn that did `work` units.
    pub fn pause(&mut self, work: usize) -> Duration {
        self.turns = if work == 0 { self.turns.saturating_add(1) } else { 0 };
        match self.turns {
            0 => Duration::ZERO,
            1..=1000 => self.poll,
            _ => (self.poll * 10).min(Duration::from_millis(2)).max(self.poll),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn settings(c: Config) -> Result<Settings> {
        Settings::from_config(&c)
    }

    #[test]
    fn overlays_win_and_bad_values_are_refused() {
        let file: Config = toml::from_str("sampler_workers = 3\nsync = false\n").unwrap();
        let s = settings(file.clone()).unwrap();
        assert_eq!((s.workers, s.sync), (3, false));
        let s = settings(file.overlay(Config { sampler_workers: Some(5), ..Config::default() }))
            .unwrap();
        assert_eq!((s.workers, s.sync), (5, false));
        assert!(settings(Config { sampler_workers: Some(0), ..Config::default() }).is_err());
        // A daemon that would never answer is refused at start.
        assert!(settings(Config { max_mappings: Some(0), ..Config::default() }).is_err());
        assert!(
            settings(Config { archive_resident_kib: Some(1 << 21), ..Config::default() }).is_err()
        );
        let s = settings(Config { archive_resident_kib: Some(0), ..Config::default() }).unwrap();
        assert_eq!(s.archive_resident, 0);
        let e = settings(Config { poll_us: Some(60_000_000), ..Config::default() }).unwrap_err();
        assert!(format!("{e}").contains("poll_us"), "{e}");
        assert!(settings(Config { liveness_ms: Some(0), ..Config::default() }).is_err());
        // Before, `--ingest-burst 0` was taken silently (as 1).
        let e = settings(Config { ingest_burst: Some(0), ..Config::default() }).unwrap_err();
        assert!(e.to_string().contains("1..=4096"), "{e}");
        for bad in [0, 2000] {
            assert!(settings(Config { max_streams: Some(bad), ..Config::default() }).is_err());
        }
        let s = settings(Config { max_streams: Some(64), ..Config::default() }).unwrap();
        assert_eq!(s.max_streams, 64);
        let e = toml::from_str::<Config>("workers = 3\n").unwrap_err();
        assert!(format!("{e}").contains("unknown field"), "{e}");
    }

    #[test]
    fn remote_clients_are_served_on_loopback_with_insecure_only() {
        let listen = |l: &str, insecure: Option<bool>| Config {
            listen: Some(vec![l.to_string()]),
            insecure,
            ..Config::default()
        };
        let s = settings(listen("tcp/127.0.0.1:7447", Some(true))).unwrap();
        assert_eq!(s.listen.len(), 1);
        assert_eq!(settings(listen("tls/0.0.0.0:7447", None)).unwrap().listen.len(), 1);
        assert!(settings(Config::default()).unwrap().listen.is_empty());
        for (l, insecure, says) in [
            ("tcp/10.0.0.2:7447", Some(true), "tls/10.0.0.2:7447"),
            ("tcp/0.0.0.0:7447", Some(true), "TLS"),
            ("tcp/127.0.0.1:7447", None, "--insecure"),
            ("udp/127.0.0.1:7447", Some(true), "tcp/HOST:PORT"),
        ] {
            let e = settings(listen(l, insecure)).unwrap_err().to_string();
            assert!(e.contains(says), "{l}: {e}");
        }
        let e = settings(Config { insecure: Some(true), ..Config::default() }).unwrap_err();
        assert!(e.to_string().contains("without --listen"), "{e}");
    }
}
