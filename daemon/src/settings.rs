//! The daemon's settings: `raed start` flags over a TOML file whose unknown
//! keys are refused.

use anyhow::{bail, Context, Result};
use serde::Deserialize;
use std::path::PathBuf;
use std::time::Duration;

#[derive(clap::Args, Debug, Default, Clone)]
pub struct StartArgs {
    /// TOML config file; unknown keys are an error. Flags override it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Sleep of an idle loop turn, in microseconds (default 100; 1..=100000).
    #[arg(long)]
    pub poll_us: Option<u64>,
    /// Interval of dead-actor and dead-learner checks, in ms (default 200;
    /// 10..=60000).
    #[arg(long)]
    pub liveness_ms: Option<u64>,
    /// Directory of the online rings (default: the root's owner-only
    /// runtime directory under /dev/shm).
    #[arg(long)]
    pub shm_dir: Option<PathBuf>,
    /// fdatasync every archive append (default true).
    #[arg(long)]
    pub sync: Option<bool>,
    /// Most chunks taken from one experiment per ingest turn (default 16).
    #[arg(long)]
    pub ingest_burst: Option<usize>,
    /// Sampler worker threads that gather batches for every stream
    /// (default: the cores left after ingest, at least 1).
    #[arg(long)]
    pub sampler_workers: Option<usize>,
    /// Most bytes of finished episodes waiting for the archive writer of
    /// one experiment, in MiB, before ingest waits for the disk (default 1024).
    #[arg(long)]
    pub archive_backlog_mib: Option<u64>,
    /// Most memory mappings the daemon holds before it refuses new
    /// experiments and streams (default: the kernel's vm.max_map_count).
    #[arg(long)]
    pub max_mappings: Option<usize>,
    /// Most KiB of an archive's smallest files the daemon reads into memory
    /// rather than maps, so that many small archives stay within the
    /// mapping limit (default 1024; 0 maps every file; at most 1048576).
    #[arg(long)]
    pub archive_resident_kib: Option<u64>,
    /// Seal the archives of experiments a crashed daemon left open instead
    /// of resuming those experiments (by default a start after a crash
    /// resumes them, so their actors and learners reconnect).
    #[arg(long)]
    pub no_resume: bool,
}

/// The config file: every key is also a flag.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileConfig {
    poll_us: Option<u64>,
    liveness_ms: Option<u64>,
    shm_dir: Option<PathBuf>,
    sync: Option<bool>,
    ingest_burst: Option<usize>,
    sampler_workers: Option<usize>,
    archive_backlog_mib: Option<u64>,
    max_mappings: Option<usize>,
    archive_resident_kib: Option<u64>,
    resume: Option<bool>,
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
}

/// Most sampler workers (more gain nothing on any machine this runs on).
pub const MAX_WORKERS: usize = 256;

/// The default worker count: the cores left after the ingest thread.
pub fn default_workers() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get()).saturating_sub(1).max(1)
}

impl Settings {
    pub fn from_args(args: &StartArgs) -> Result<Settings> {
        let file = match &args.config {
            Some(p) => {
                let text = std::fs::read_to_string(p)
                    .with_context(|| format!("cannot read config {}", p.display()))?;
                toml::from_str::<FileConfig>(&text)
                    .with_context(|| format!("config {}", p.display()))?
            }
            None => FileConfig::default(),
        };
        let workers = args.sampler_workers.or(file.sampler_workers).unwrap_or_else(default_workers);
        if workers == 0 || workers > MAX_WORKERS {
            bail!("sampler_workers {workers}: must be in 1..={MAX_WORKERS}");
        }
        // A poll or liveness interval this long would leave requests or dead
        // peers unanswered for good: refused, with the range.
        let poll_us = args.poll_us.or(file.poll_us).unwrap_or(100);
        if !(1..=100_000).contains(&poll_us) {
            bail!("poll_us {poll_us}: must be in 1..=100000 (at most 0.1 s)");
        }
        let liveness_ms = args.liveness_ms.or(file.liveness_ms).unwrap_or(200);
        if !(10..=60_000).contains(&liveness_ms) {
            bail!("liveness_ms {liveness_ms}: must be in 10..=60000");
        }
        let backlog = args.archive_backlog_mib.or(file.archive_backlog_mib).unwrap_or(1024);
        if backlog == 0 || backlog > 1 << 20 {
            bail!("archive_backlog_mib {backlog}: must be in 1..=1048576");
        }
        let max_mappings = args.max_mappings.or(file.max_mappings);
        if let Some(m) = max_mappings.filter(|&m| m <= crate::budget::RESERVE_MAPS) {
            bail!("max_mappings {m}: must be above {}, the reserve kept free for one experiment or stream", crate::budget::RESERVE_MAPS);
        }
        let resident_kib = args.archive_resident_kib.or(file.archive_resident_kib).unwrap_or(1024);
        if resident_kib > 1 << 20 {
            bail!("archive_resident_kib {resident_kib}: must be in 0..=1048576 (1 GiB)");
        }
        Ok(Settings {
            poll: Duration::from_micros(poll_us),
            liveness: Duration::from_millis(liveness_ms),
            shm_dir: args.shm_dir.clone().or(file.shm_dir).unwrap_or_default(),
            sync: args.sync.or(file.sync).unwrap_or(true),
            burst: args.ingest_burst.or(file.ingest_burst).unwrap_or(16).max(1),
            workers,
            archive_backlog: backlog << 20,
            budget: crate::budget::Budget::at_start(max_mappings),
            archive_resident: resident_kib << 10,
            resume: !args.no_resume && file.resume.unwrap_or(true),
        })
    }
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

    #[test]
    fn flags_override_the_file_and_bad_values_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("raed.toml");
        std::fs::write(&p, "sampler_workers = 3\nsync = false\n").unwrap();
        let s = Settings::from_args(&StartArgs { config: Some(p.clone()), ..StartArgs::default() })
            .unwrap();
        assert_eq!((s.workers, s.sync), (3, false));
        let s = Settings::from_args(&StartArgs {
            config: Some(p.clone()),
            sampler_workers: Some(5),
            ..StartArgs::default()
        })
        .unwrap();
        assert_eq!(s.workers, 5);
        assert!(Settings::from_args(&StartArgs {
            sampler_workers: Some(0),
            ..StartArgs::default()
        })
        .is_err());
        // A daemon that would never answer is refused at start.
        assert!(Settings::from_args(&StartArgs { max_mappings: Some(0), ..StartArgs::default() })
            .is_err());
        assert!(Settings::from_args(&StartArgs {
            archive_resident_kib: Some(1 << 21),
            ..StartArgs::default()
        })
        .is_err());
        assert_eq!(
            Settings::from_args(&StartArgs {
                archive_resident_kib: Some(0),
                ..StartArgs::default()
            })
            .unwrap()
            .archive_resident,
            0
        );
        let e =
            Settings::from_args(&StartArgs { poll_us: Some(60_000_000), ..StartArgs::default() })
                .unwrap_err();
        assert!(format!("{e}").contains("poll_us"), "{e}");
        assert!(Settings::from_args(&StartArgs { liveness_ms: Some(0), ..StartArgs::default() })
            .is_err());
        std::fs::write(&p, "workers = 3\n").unwrap();
        let e = Settings::from_args(&StartArgs { config: Some(p), ..StartArgs::default() })
            .unwrap_err();
        assert!(format!("{e:#}").contains("unknown field"), "{e:#}");
    }
}
