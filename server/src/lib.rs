//! The raed server (`raed start`): a daemon that archives every
//! experiment's steps as they arrive, keeps the current experiment's online
//! ring in shared memory, and serves learners batches mixed at an exact
//! ratio from the ring and the memory-mapped archives of earlier
//! experiments. One thread per role, each in its own module:
//!
//! - [`control`]: the control service (experiments, streams, barriers,
//!   status), on the main thread; it never waits behind data work;
//! - [`ingest`]: one thread validating actors' chunks ([`validate`], a pure
//!   function the fuzz target calls too) and copying them into the rings,
//!   staging episodes;
//! - [`archiver`]: one thread per experiment appending its finished
//!   episodes to its archive, off the ingest path;
//! - [`dispatch`]: one thread taking learners' batch requests, asking the
//!   [`limiter`], planning each batch (its draw decisions, in a
//!   deterministic order) and sending it once gathered;
//! - [`workers`]: the sampler workers that gather every stream's batches in
//!   parallel;
//!
//! with [`settings`] (a plain [`Config`] the CLI or an embedding program
//! fills, checked into [`settings::Settings`]), [`budget`] (the kernel's
//! mapping and descriptor limits), [`root`] (the lock, recovery, stale
//! resources), [`catalog`] (sealed archives mapped once, shared by every
//! stream), [`experiment`] (what the threads share about an experiment),
//! [`live`] (the records that let a restarted daemon resume) and
//! [`status`]; and, with `--listen`, the [`gateway`] that relays clients on
//! other hosts (over Zenoh) into the same services, a local client of its
//! own daemon. It links neither burn nor MuJoCo, nor any command-line,
//! plotting or progress-bar crate.
#![deny(unsafe_op_in_unsafe_fn)]

pub mod archiver;
pub mod budget;
pub mod catalog;
pub mod control;
pub mod credentials;
pub mod dispatch;
pub mod experiment;
pub mod gateway;
pub mod ingest;
pub mod limiter;
pub mod live;
pub mod observe;
pub mod root;
pub mod settings;
pub mod status;
pub mod validate;
pub mod workers;

use anyhow::{anyhow, Result};
pub use settings::Config;

/// This daemon's life: a random nonce of its start, in the names of the
/// experiments' steps and rejects services (`names::steps`). Before, the
/// names were the same in every life, and a daemon started after a kill
/// opened the killed one's steps service, which its writers' publishers
/// still held: chunks they sent before they noticed the kill reached the
/// new daemon, which archived them, and then came again in the writers'
/// resend (an episode archived twice, about 1 restart in 10).
pub(crate) fn life() -> u64 {
    static LIFE: std::sync::OnceLock<u64> = std::sync::OnceLock::new();
    *LIFE.get_or_init(|| match raed_client::rng::os_random::<8>() {
        Ok(b) => u64::from_le_bytes(b),
        // No random source: the pid and the clock still differ between
        // lives.
        Err(_) => {
            let t = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_nanos() as u64);
            t ^ (u64::from(std::process::id()) << 32)
        }
    })
}
use settings::Settings;
use std::path::Path;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// `raed start`: runs the daemon of `root` in the foreground until a
/// shutdown request or SIGINT/SIGTERM; then open episodes end truncated
/// and every experiment's archive is sealed.
pub fn start(root: &Path, config: &Config) -> Result<ExitCode> {
    let mut settings = Settings::from_config(config)?;
    let _lock = root::lock_root(root)?;
    // A mapped archive file cut short under a stream faults its reads
    // (SIGBUS): caught, the archive found damaged, the daemon unharmed.
    raed_client::archive::guard::install()
        .map_err(|e| anyhow!("cannot install the SIGBUS handler: {e}"))?;
    let runtime = raed_client::ipc::create_runtime(root)
        .map_err(|e| anyhow!("cannot set up the root's runtime directory: {e}"))?;
    if settings.shm_dir.as_os_str().is_empty() {
        settings.shm_dir = runtime.dir.clone();
    }
    // Experiments a crashed daemon left open are resumed (their archives
    // reopened, not sealed) unless `--no-resume`; every other open archive
    // is recovered and sealed.
    let mut resumable = live::open_records(root);
    if !settings.resume {
        resumable.iter().for_each(|r| live::remove(root, &r.archive_id));
        resumable.clear();
    }
    let keep: Vec<&str> = resumable.iter().map(|r| r.archive_id.as_str()).collect();
    root::recover_archives(root, &keep)?;
    root::remove_dead_rings(&settings.shm_dir);
    let stop = Arc::new(AtomicBool::new(false));
    let (ingest, ingest_thread) = ingest::spawn(root, settings.clone(), stop.clone())
        .map_err(|e| anyhow!("cannot start the ingest thread: {e}"))?;
    let (dispatch, dispatch_thread) = dispatch::spawn(root, settings.clone(), stop.clone())
        .map_err(|e| anyhow!("cannot start the streams thread: {e}"))?;
    let control = control::Control::new(root, settings.clone(), ingest, dispatch);
    let mut control = match control {
        Ok(c) => c,
        Err(e) => {
            stop.store(true, Ordering::Release);
            let _ = ingest_thread.join();
            let _ = dispatch_thread.join();
            return Err(e);
        }
    };
    for rec in &resumable {
        if let Err(e) = control.resume(rec) {
            eprintln!(
                "raed: cannot resume experiment {} (archive {}): {e:#}; sealing its archive",
                rec.spec.name, rec.archive_id
            );
            root::recover_one(&raed_client::archive::archive_dir(root, &rec.archive_id));
            live::remove(root, &rec.archive_id);
        }
    }
    let gateway = match settings.listen.is_empty() {
        true => None,
        false => match gateway::spawn(root, &settings.listen, stop.clone()) {
            Ok(g) => Some(g),
            Err(e) => {
                stop.store(true, Ordering::Release);
                let _ = ingest_thread.join();
                let _ = dispatch_thread.join();
                return Err(e);
            }
        },
    };
    if let Some(g) = &gateway {
        control.remote = Some(g.counters.clone());
    }
    let faces = match observe::spawn(root, &settings, &control.snapshots, &stop) {
        Ok(f) => f,
        Err(e) => {
            stop.store(true, Ordering::Release);
            if let Some(g) = gateway {
                g.join();
            }
            let _ = ingest_thread.join();
            let _ = dispatch_thread.join();
            return Err(e);
        }
    };
    control.faces = faces.at.clone();
    eprintln!(
        "raed: daemon {} on {} (control service {}, {} sampler workers{})",
        std::process::id(),
        root.display(),
        raed_client::ipc::names::CONTROL,
        settings.workers,
        match &gateway {
            Some(g) => format!(
                ", remote clients on {}",
                g.listen.iter().map(|l| l.as_str()).collect::<Vec<_>>().join(", ")
            ),
            None => String::new(),
        }
    );
    control.run();
    stop.store(true, Ordering::Release);
    faces.join();
    if let Some(g) = gateway {
        g.join();
    }
    let _ = dispatch_thread.join();
    match ingest_thread.join() {
        Ok(seals) => {
            for (name, r) in seals {
                let id = control
                    .experiments
                    .get(&name)
                    .map(|e| e.shared.archive_id.clone())
                    .unwrap_or_default();
                // A clean stop closes: nothing is resumed after it.
                live::remove(root, &id);
                match r {
                    Ok(seal) => eprintln!(
                        "raed: {name}: archive {id} sealed ({} episodes, {} \
                        steps)",
                        seal.episodes, seal.steps
                    ),
                    Err(err) => eprintln!(
                        "raed: {name}: archive {id} not sealed: {err} (recovered \
                        at the next start)"
                    ),
                }
            }
        }
        Err(_) => eprintln!(
            "raed: the ingest thread failed; open archives are recovered at the next start"
        ),
    }
    let config = control.node.config().clone();
    drop(control);
    root::remove_runtime_if_unused(&runtime, &config);
    eprintln!("raed: stopped");
    Ok(ExitCode::SUCCESS)
}
