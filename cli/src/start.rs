//! `raed start`: its flags, over the TOML file `--config` names, make the
//! server's plain [`Config`]; then the daemon runs in the foreground.

use anyhow::{Context, Result};
use raed_server::Config;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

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
    /// Open the daemon to clients on other hosts at this Zenoh endpoint
    /// (repeatable): tls/HOST:PORT (TLS with client certificates, after
    /// `raed remote init`), or tcp/HOST:PORT on loopback with --insecure.
    /// Without it nothing listens on the network. Clients reach it with
    /// RAED_CONNECT=tls/HOST:PORT and RAED_CREDENTIALS.
    #[arg(long, value_name = "tls/HOST:PORT")]
    pub listen: Vec<String>,
    /// Serve remote clients without TLS: allowed on loopback only.
    #[arg(long)]
    pub insecure: bool,
    /// Most streams (learners) open at once on the root (default 32;
    /// 1..=1024). A stream closes when its client closes or drops it, or
    /// within the liveness interval of its process's death.
    #[arg(long)]
    pub max_streams: Option<usize>,
    /// Serve the daemon's gauges and counters for Prometheus, in the
    /// OpenMetrics text format, at http://ADDR:PORT/metrics (a bare PORT
    /// binds loopback; port 0 picks one, shown by `raed status`).
    #[arg(long, value_name = "ADDR:PORT")]
    pub metrics: Option<String>,
    /// Serve the live page (experiments, rates, archives, lineage) at
    /// http://ADDR:PORT/, on loopback only (a bare PORT binds loopback).
    #[arg(long, value_name = "ADDR:PORT")]
    pub http: Option<String>,
    /// Write the experiments' replay scalars as TensorBoard event files
    /// here, one run per experiment (default: ROOT/tensorboard).
    #[arg(long, value_name = "DIR")]
    pub tb: Option<PathBuf>,
    /// Write no TensorBoard event files.
    #[arg(long, conflicts_with = "tb")]
    pub no_tb: bool,
    /// Interval of the TensorBoard scalars, in ms (default 10000).
    #[arg(long, value_name = "MS")]
    pub tb_every_ms: Option<u64>,
}

impl StartArgs {
    /// The server's configuration: the file's keys, then the flags'.
    pub fn config(&self) -> Result<Config> {
        let file = match &self.config {
            Some(p) => {
                let text = std::fs::read_to_string(p)
                    .with_context(|| format!("cannot read config {}", p.display()))?;
                toml::from_str::<Config>(&text)
                    .with_context(|| format!("config {}", p.display()))?
            }
            None => Config::default(),
        };
        Ok(file.overlay(Config {
            poll_us: self.poll_us,
            liveness_ms: self.liveness_ms,
            shm_dir: self.shm_dir.clone(),
            sync: self.sync,
            ingest_burst: self.ingest_burst,
            sampler_workers: self.sampler_workers,
            archive_backlog_mib: self.archive_backlog_mib,
            max_mappings: self.max_mappings,
            archive_resident_kib: self.archive_resident_kib,
            resume: self.no_resume.then_some(false),
            listen: (!self.listen.is_empty()).then(|| self.listen.clone()),
            insecure: self.insecure.then_some(true),
            max_streams: self.max_streams,
            metrics: self.metrics.clone(),
            http: self.http.clone(),
            tensorboard: self.no_tb.then_some(false),
            tensorboard_dir: self.tb.clone(),
            tensorboard_every_ms: self.tb_every_ms,
        }))
    }
}

/// Runs the daemon of `root` until it is stopped.
pub fn run(root: &Path, args: &StartArgs) -> Result<ExitCode> {
    raed_server::start(root, &args.config()?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flags_override_the_file_whose_unknown_keys_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("raed.toml");
        std::fs::write(&p, "sampler_workers = 3\nsync = false\n").unwrap();
        let c = StartArgs { config: Some(p.clone()), ..StartArgs::default() }.config().unwrap();
        assert_eq!((c.sampler_workers, c.sync), (Some(3), Some(false)));
        let args = StartArgs {
            config: Some(p.clone()),
            sampler_workers: Some(5),
            no_resume: true,
            ..StartArgs::default()
        };
        let c = args.config().unwrap();
        assert_eq!((c.sampler_workers, c.sync, c.resume), (Some(5), Some(false), Some(false)));
        std::fs::write(&p, "workers = 3\n").unwrap();
        let e = StartArgs { config: Some(p), ..StartArgs::default() }.config().unwrap_err();
        assert!(format!("{e:#}").contains("unknown field"), "{e:#}");
    }
}
