//! `raed soak`: the reliability soak (not in CI). Actors and learners run
//! against a daemon on a scratch root for a while, and every so often a
//! fault strikes:
//!
//! - one process (the daemon included) is killed with SIGKILL and started
//!   again (every other daemon at once, the killed one not waited for);
//! - an actor forks mid-episode, and its child tries to write with the
//!   parent's writer (it must be refused) and exits normally (dropping its
//!   copy of the writer must leave the parent's episode alone);
//! - an archive of its own, replayed by an experiment of its own, has a
//!   mapped column cut to 0 under a stream (the daemon must live, report
//!   it damaged, and fail that stream naming it);
//! - with `--disk-mib`, the root (a tmpfs of that size) is filled to the
//!   last page for a few seconds (episodes are lost, and the actors that
//!   sync are told so).
//!
//! At the end the actors stop cleanly, the experiment is closed, and the
//! soak checks what raed promises:
//!
//! - every episode an actor was told is archived is in the archive, once,
//!   whole, with the values the actor wrote (so is every other episode
//!   there: a killed actor's open episode is archived truncated, never
//!   garbled);
//! - no file of the root is left in /dev/shm once the daemon stops
//!   cleanly (its runtime directory, where every one of them lives, is
//!   gone),
//!
//! and it reports the daemon's footprint in each of its lives (RSS, open
//! descriptors and mappings, sampled every 5 s).
//!
//! Actors write synthetic episodes whose every byte is a function of the
//! episode's id and the step (`raed_client::testing`), so the archive can
//! be checked byte for byte; learners check the ids and n-step returns of
//! every item they receive.

use crate::ScratchDir;
use anyhow::{anyhow, bail, Context, Result};
use raed_client::archive::{self, Archive, EpisodeEnd};
use raed_client::batch::ItemSpec;
use raed_client::ipc::actor::ActorWriter;
use raed_client::ipc::control::{Control, ControlRequest, ExperimentSpec, RateLimits, StreamSpec};
use raed_client::ipc::learner::BatchStream;
use raed_client::ipc::IpcError;
use raed_client::mix::{Ratio, Schedule};
use raed_client::rng::Rng;
use raed_client::sampler::SamplerConfig;
use raed_client::select::{ArchiveSelector, EpisodeFilter, Selection, SourceSpec};
use raed_client::testing::{self, small_schema};
use serde_json::{json, Value};
use std::collections::{BTreeMap, HashMap, VecDeque};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitCode, Stdio};
use std::time::{Duration, Instant};

#[derive(clap::Args, Debug)]
pub struct SoakArgs {
    /// How long the processes run under kills, in minutes.
    #[arg(long, default_value_t = 30.0)]
    pub minutes: f64,
    #[arg(long, default_value_t = 8)]
    pub actors: usize,
    #[arg(long, default_value_t = 4)]
    pub learners: usize,
    /// Mean time between two faults (kills and the others), in seconds
    /// (each wait is drawn uniformly from half to one and a half times it).
    #[arg(long, default_value_t = 20.0)]
    pub kill_every_s: f64,
    // (The faults are drawn by weight: each actor and learner 1, the
    // daemon 2, a fork 2, a truncation 1, a full disk 2.)
    /// Never kill the daemon (kill only actors and learners): one daemon
    /// life, to see its footprint over the whole run.
    #[arg(long)]
    pub spare_daemon: bool,
    /// Seed of the fault schedule.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Mount a tmpfs of this many MiB as the root (needs root) and fill it
    /// now and then: a full disk for 1 to 5 s. Size it for the run: the
    /// archive takes some 0.6 MiB a second with 8 actors.
    #[arg(long)]
    pub disk_mib: Option<u64>,
    /// Scratch directory (the root and the logs); removed at the end
    /// unless `--keep`. Default: /var/tmp/raed-soak-PID.
    #[arg(long)]
    pub dir: Option<PathBuf>,
    #[arg(long)]
    pub keep: bool,
    /// Write the report (JSON) here too.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

const EXP: &str = "soak";
/// An actor's pause between episodes.
const PACE: Duration = Duration::from_millis(40);

/// The id of episode `e` of generation `g` (restart count) of actor `k`.
fn ep_id(k: u64, g: u64, e: u64) -> u64 {
    k * 1_000_000_000 + g * 1_000_000 + e
}
fn len_of(ep: u64) -> u64 {
    2 + (ep.wrapping_mul(2_654_435_761) >> 7) % 60
}
fn end_of(ep: u64) -> EpisodeEnd {
    if ep % 3 == 0 {
        EpisodeEnd::Terminal
    } else {
        EpisodeEnd::Truncated
    }
}

fn spec(name: &str, selection: Selection, schedule: Schedule) -> ExperimentSpec {
    ExperimentSpec {
        name: name.into(),
        task: "soak".into(),
        algorithm: "none".into(),
        seed: 0,
        tags: vec!["soak".into()],
        schema: small_schema(),
        ring_capacity: 20_000,
        selection,
        schedule,
        rate: RateLimits::default(),
        chunk_steps: 16,
        model_edits: Vec::new(),
        action_repeat: 1,
    }
}

fn ipc(e: IpcError) -> anyhow::Error {
    anyhow!("{e}")
}

/// Waits (up to a minute) for a daemon on `root` that answers.
fn connect(root: &Path) -> Result<Control> {
    let until = Instant::now() + Duration::from_secs(60);
    loop {
        match Control::connect(root).and_then(|c| c.call(&ControlRequest::Status).map(|_| c)) {
            Ok(c) => return Ok(c),
            Err(e) if Instant::now() > until => return Err(ipc(e)),
            Err(_) => std::thread::sleep(Duration::from_millis(100)),
        }
    }
}

/// The worker roles of [`role`].
pub(crate) const ROLES: &[&str] = &["soak-actor", "soak-learner"];

/// The hidden roles: `soak-actor ROOT K G LOG STOP` and `soak-learner ROOT J G STOP`.
pub fn role(args: &[String]) -> Result<ExitCode> {
    let arg = |i: usize| args.get(i).ok_or_else(|| anyhow!("soak role: argument {i} missing"));
    let root = PathBuf::from(arg(1)?);
    match args[0].as_str() {
        "soak-actor" => {
            actor(&root, arg(2)?.parse()?, arg(3)?.parse()?, Path::new(arg(4)?), Path::new(arg(5)?))
        }
        "soak-learner" => learner(&root, arg(2)?.parse()?, arg(3)?.parse()?, Path::new(arg(4)?)),
        r => bail!("unknown soak role {r}"),
    }
}

/// Whether an error says episodes of the writer were lost (a full disk).
fn lost(e: &IpcError) -> bool {
    e.to_string().contains("the archive lost")
}

/// Forks a child that tries to act for the parent's writer and exits
/// normally; fails unless the child was refused and exited 0.
fn fork_child(w: &mut ActorWriter, step: &[&[u8]]) -> Result<()> {
    // SAFETY: fork in a process with threads; the child calls only the
    // writer's methods that check its owner first (an atomic load), drops
    // its copy of the writer (which lets go of nothing the parent owns)
    // and exits.
    match unsafe { libc::fork() } {
        -1 => bail!("fork: {}", std::io::Error::last_os_error()),
        0 => {
            let refused = matches!(w.append_step(step), Err(IpcError::Forked { .. }))
                && matches!(w.sync(), Err(IpcError::Forked { .. }));
            // SAFETY: the child's own copy of the writer, read out of its
            // copy of the parent's memory and dropped; `w` is never used
            // again, the child exits next.
            drop(unsafe { std::ptr::read(w) });
            std::process::exit(if refused { 0 } else { 3 });
        }
        pid => {
            let until = Instant::now() + Duration::from_secs(30);
            let mut status = 0;
            loop {
                // SAFETY: waits for the child just made, without blocking.
                match unsafe { libc::waitpid(pid, &mut status, libc::WNOHANG) } {
                    0 if Instant::now() < until => std::thread::sleep(Duration::from_millis(5)),
                    0 => {
                        // SAFETY: the child is ours and not yet reaped.
                        unsafe { libc::kill(pid, libc::SIGKILL) };
                        bail!("the forked child did not exit within 30 s");
                    }
                    r if r == pid => break,
                    _ => bail!("waitpid: {}", std::io::Error::last_os_error()),
                }
            }
            match (libc::WIFEXITED(status), libc::WEXITSTATUS(status)) {
                (true, 0) => Ok(()),
                (true, 3) => bail!("a forked child could act for its parent's writer"),
                _ => bail!("the forked child ended with wait status {status}"),
            }
        }
    }
}

/// Writes episodes until the stop file appears, then closes (all its
/// episodes archived); appends to `log` each episode the daemon has said
/// is archived. Syncs every 50 episodes: a sync that says episodes were
/// lost (a full disk) leaves the episodes not yet said archived out of
/// the log. Forks mid-episode when its fork file appears (see
/// [`fork_child`]), and notes each fork in the `forks` file.
fn actor(root: &Path, k: u64, g: u64, log: &Path, stop: &Path) -> Result<ExitCode> {
    let fork_flag = stop.with_file_name(format!("fork-{k}"));
    let forks_log = stop.with_file_name("forks");
    let mut w = {
        let c = connect(root)?;
        ActorWriter::connect(&c, EXP).map_err(ipc)?
    };
    let mut log = std::fs::OpenOptions::new().create(true).append(true).open(log)?;
    let schema = w.schema().clone();
    let mut vals = Vec::new();
    // (writer episode, e) of ended episodes not yet said archived.
    let mut ended: VecDeque<(u64, u64)> = VecDeque::new();
    let mut note = |ended: &mut VecDeque<(u64, u64)>, through: Option<u64>| -> Result<()> {
        let Some(a) = through else { return Ok(()) };
        let mut text = String::new();
        while let Some(&(we, e)) = ended.front().filter(|(we, _)| *we <= a) {
            let _ = we;
            text.push_str(&format!("{e}\n"));
            ended.pop_front();
        }
        log.write_all(text.as_bytes())?;
        Ok(())
    };
    let (mut forks, mut losses) = (0u64, 0u64);
    for e in 0.. {
        let ep = ep_id(k, g, e);
        let len = len_of(ep);
        for s in 0..len {
            testing::step_values(&schema, ep, s, &mut vals);
            let refs: Vec<&[u8]> = vals.iter().map(Vec::as_slice).collect();
            if s == len / 2 && std::fs::remove_file(&fork_flag).is_ok() {
                fork_child(&mut w, &refs)?;
                forks += 1;
                let mut f =
                    std::fs::OpenOptions::new().create(true).append(true).open(&forks_log)?;
                f.write_all(format!("{k}\n").as_bytes())?;
            }
            w.append_step(&refs).map_err(ipc)?;
        }
        let we = w.episode();
        w.end_episode(end_of(ep)).map_err(ipc)?;
        ended.push_back((we, e));
        note(&mut ended, w.archived_through())?;
        if stop.exists() {
            break;
        }
        if e % 50 == 49 {
            match w.sync() {
                Err(e) if lost(&e) => (losses, ended) = (losses + 1, VecDeque::new()),
                r => r.map_err(ipc)?,
            }
            note(&mut ended, w.archived_through())?;
        }
        std::thread::sleep(PACE);
    }
    let reconnects = w.reconnects;
    match w.sync() {
        Err(e) if lost(&e) => (losses, ended) = (losses + 1, VecDeque::new()),
        r => r.map_err(ipc)?,
    }
    note(&mut ended, w.archived_through())?;
    // (A close after a sync that reported a loss reports it again.)
    match w.close() {
        Err(e) if lost(&e) => {}
        r => r.map_err(ipc)?,
    }
    println!("{}", json!({ "reconnects": reconnects, "forks": forks, "losses_reported": losses }));
    Ok(ExitCode::SUCCESS)
}

/// Receives batches until the stop file appears, checking every item's
/// ids and n-step return against the episodes the actors write.
fn learner(root: &Path, j: u64, g: u64, stop: &Path) -> Result<ExitCode> {
    let mut stream = {
        let c = connect(root)?;
        let spec = StreamSpec {
            experiment: EXP.into(),
            sampler: SamplerConfig {
                batch_size: 32,
                item: ItemSpec::nstep(3, 0.9),
                seed: 1000 * j + g,
                ..SamplerConfig::default()
            },
            prefetch: 2,
            priorities: None,
            held: None,
        };
        BatchStream::open(&c, spec, Duration::from_secs(60)).map_err(ipc)?
    };
    let (mut batches, mut items) = (0u64, 0u64);
    while !stop.exists() {
        let got = match stream.next() {
            Ok(b) => b,
            Err(IpcError::NoBatch { status, .. }) if status.is_transient() => {
                std::thread::sleep(Duration::from_millis(20));
                continue;
            }
            Err(e) => return Err(ipc(e)),
        };
        let batch = got.batch().map_err(ipc)?;
        let (ids, _) = batch.array::<i64>("obs/id").map_err(|e| anyhow!("{e}"))?;
        let (nids, _) = batch.array::<i64>("next_obs/id").map_err(|e| anyhow!("{e}"))?;
        let (rew, _) = batch.array::<f32>("reward").map_err(|e| anyhow!("{e}"))?;
        let (used, _) = batch.array::<i32>("steps").map_err(|e| anyhow!("{e}"))?;
        for i in 0..used.len() {
            let (ep, t) = (ids[2 * i] as u64, ids[2 * i + 1] as u64);
            let (r, _, n) = testing::nstep_reference(ep, t, len_of(ep), end_of(ep), 3, 0.9, 1);
            if used[i] as u64 != n
                || (rew[i] - r[0]).abs() > 1e-4
                || (nids[2 * i] as u64, nids[2 * i + 1] as u64) != (ep, t + n)
            {
                bail!(
                    "batch {batches}, item {i}: episode {ep} step {t} does not match the data \
                    the actors wrote"
                );
            }
        }
        items += used.len() as u64;
        batches += 1;
        drop(got);
        std::thread::sleep(Duration::from_millis(5));
    }
    println!("{}", json!({ "batches": batches, "items": items, "reconnects": stream.reconnects }));
    Ok(ExitCode::SUCCESS)
}

/// A process of the soak and how to start it again.
struct Proc {
    kind: &'static str,
    index: u64,
    generation: u64,
    child: Child,
}

struct Soak {
    dir: PathBuf,
    root: PathBuf,
    exe: PathBuf,
    stop: PathBuf,
    daemons: u64,
}

impl Soak {
    fn log(&self, name: &str) -> Result<std::fs::File> {
        Ok(std::fs::File::create(self.dir.join("logs").join(name))?)
    }

    fn start_daemon(&mut self) -> Result<Proc> {
        let n = self.daemons;
        self.daemons += 1;
        let child = Command::new(&self.exe)
            .args(["start", "--root"])
            .arg(&self.root)
            // Every archive file mapped, none read into memory: a cut
            // column faults (the truncation fault).
            .args(["--archive-resident-kib", "0"])
            .stdout(Stdio::null())
            .stderr(self.log(&format!("daemon-{n}.log"))?)
            .spawn()?;
        // Up once this daemon answers (one killed a moment ago cannot).
        let until = Instant::now() + Duration::from_secs(60);
        let me = u64::from(child.id());
        while connect(&self.root)?
            .call(&ControlRequest::Status)
            .map_or(true, |st| st["daemon"]["pid"].as_u64() != Some(me))
        {
            if Instant::now() > until {
                bail!("daemon {n} did not answer within 60 s");
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        Ok(Proc { kind: "daemon", index: 0, generation: n, child })
    }

    fn start(&self, kind: &'static str, index: u64, generation: u64) -> Result<Proc> {
        let name = format!("{kind}-{index}-{generation}");
        let mut cmd = Command::new(&self.exe);
        cmd.arg("bench-role")
            .arg(format!("soak-{kind}"))
            .arg(&self.root)
            .arg(index.to_string())
            .arg(generation.to_string());
        if kind == "actor" {
            cmd.arg(self.dir.join("acked").join(&name));
        }
        let child = cmd
            .arg(&self.stop)
            .stdout(self.log(&format!("{name}.out"))?)
            .stderr(self.log(&format!("{name}.log"))?)
            .spawn()?;
        Ok(Proc { kind, index, generation, child })
    }
}

/// A sample of the daemon's footprint: seconds into its life, RSS in kB,
/// open descriptors, mappings.
type Sample = (f64, u64, usize, usize);

/// The daemon's footprint now: RSS in kB, open descriptors, mappings.
fn footprint(pid: u32) -> Option<(u64, usize, usize)> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let rss = status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next()?.parse::<u64>().ok())?;
    let fds = std::fs::read_dir(format!("/proc/{pid}/fd")).ok()?.count();
    let maps = std::fs::read_to_string(format!("/proc/{pid}/maps")).ok()?.lines().count();
    Some((rss, fds, maps))
}

/// A fault of the soak.
enum Fault {
    /// SIGKILL actor or learner `i` of the soak's processes.
    Kill(usize),
    KillDaemon,
    /// A fork in a random actor.
    Fork,
    Truncate,
    FillDisk,
}

impl Fault {
    /// Draws a fault by weight: each process 1, the daemon 2 (0 when
    /// spared), a fork 2, a truncation 1, a full disk 2 (0 without a disk).
    fn draw(rng: &mut Rng, procs: usize, spare_daemon: bool, disk: bool) -> Fault {
        let weights =
            [procs as u64, if spare_daemon { 0 } else { 2 }, 2, 1, if disk { 2 } else { 0 }];
        let mut x = rng.below(weights.iter().sum());
        for (kind, w) in weights.into_iter().enumerate() {
            if x >= w {
                x -= w;
                continue;
            }
            return match kind {
                0 => Fault::Kill(x as usize),
                1 => Fault::KillDaemon,
                2 => Fault::Fork,
                3 => Fault::Truncate,
                _ => Fault::FillDisk,
            };
        }
        unreachable!("x is below the weights' sum")
    }
}

/// A tmpfs mounted for the soak's root, unmounted when dropped.
struct Mounted(PathBuf);

impl Mounted {
    fn tmpfs(at: &Path, mib: u64) -> Result<Mounted> {
        std::fs::create_dir_all(at)?;
        let st = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={mib}m,mode=0700"), "tmpfs"])
            .arg(at)
            .status()
            .context("cannot run mount")?;
        if !st.success() {
            bail!("--disk-mib: mounting a tmpfs on {} failed ({st}); it needs root", at.display());
        }
        Ok(Mounted(at.to_path_buf()))
    }
}

impl Drop for Mounted {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.0).status();
    }
}

/// Fills the filesystem of `root` to the last page with one file; returns
/// its bytes.
fn fill(file: &Path) -> Result<u64> {
    let mut f = std::fs::File::create(file)?;
    let mut written = 0u64;
    for chunk in [1 << 20, 4096, 512] {
        let buf = vec![7u8; chunk];
        while f.write_all(&buf).is_ok() {
            written += chunk as u64;
        }
    }
    Ok(written)
}

/// The truncation fault, the `n`th: an archive of its own (40 episodes
/// of a writer here), replayed by an experiment of its own, has its
/// largest column cut to 0 under a stream. The stream must fail naming
/// the archive damaged (serving only the archive's own items until
/// then), and status must list it among the damaged archives.
fn truncate(root: &Path, n: u64) -> Result<()> {
    let c = connect(root)?;
    let prior = format!("victim-{n}");
    c.call(&ControlRequest::CreateExperiment(spec(
        &prior,
        Selection::default(),
        Schedule::OnlineOnly,
    )))
    .map_err(ipc)?;
    write_episodes(&c, &prior, 98, n, 40)?;
    let closed = c.call(&ControlRequest::CloseExperiment { name: prior.clone() }).map_err(ipc)?;
    let id = closed["archive"].as_str().unwrap_or_default().to_string();
    let run = format!("victimrun-{n}");
    let sel = Selection {
        sources: vec![SourceSpec {
            archives: ArchiveSelector::Names(vec![prior]),
            episodes: EpisodeFilter::All,
            weight: None,
        }],
    };
    c.call(&ControlRequest::CreateExperiment(spec(&run, sel, Schedule::OfflineOnly)))
        .map_err(ipc)?;
    let stream_spec = StreamSpec {
        experiment: run.clone(),
        sampler: SamplerConfig {
            batch_size: 32,
            item: ItemSpec::nstep(3, 0.9),
            seed: n,
            ..SamplerConfig::default()
        },
        prefetch: 2,
        priorities: None,
        held: None,
    };
    let mut stream = BatchStream::open(&c, stream_spec, Duration::from_secs(60)).map_err(ipc)?;
    let check = |got: &raed_client::ipc::learner::ReceivedBatch| -> Result<()> {
        let batch = got.batch().map_err(ipc)?;
        let (ids, _) = batch.array::<i64>("obs/id").map_err(|e| anyhow!("{e}"))?;
        if let Some(p) = ids.chunks(2).find(|p| p[0] as u64 / 1_000_000_000 != 98) {
            bail!("a batch of archive {id} holds episode {} of another", p[0]);
        }
        Ok(())
    };
    check(&stream.next().map_err(ipc)?)?;
    let dir = archive::archive_dir(root, &id);
    let column = std::fs::read_dir(&dir)?
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with("col-"))
        .max_by_key(|e| e.metadata().map_or(0, |m| m.len()))
        .ok_or_else(|| anyhow!("archive {id} has no column file"))?;
    std::fs::OpenOptions::new().write(true).open(column.path())?.set_len(0)?;
    let until = Instant::now() + Duration::from_secs(30);
    let refused = loop {
        match stream.next() {
            Ok(got) => check(&got)?,
            Err(e) => break e.to_string(),
        }
        if Instant::now() > until {
            bail!("the stream of archive {id} kept serving batches 30 s after its column was cut");
        }
    };
    if !(refused.contains("damaged") && refused.contains(&id)) {
        bail!("the stream of the cut archive {id} failed with: {refused}");
    }
    drop(stream);
    let st = c.call(&ControlRequest::Status).map_err(ipc)?;
    if !st["damaged_archives"].as_array().is_some_and(|a| a.iter().any(|x| *x == id.as_str())) {
        bail!("status does not list the cut archive {id} as damaged: {}", st["damaged_archives"]);
    }
    c.call(&ControlRequest::CloseExperiment { name: run }).map_err(ipc)?;
    Ok(())
}

/// Writes episodes `0..n` of actor id `k`, generation `g`, and closes.
fn write_episodes(c: &Control, experiment: &str, k: u64, g: u64, n: u64) -> Result<()> {
    let mut w = ActorWriter::connect(c, experiment).map_err(ipc)?;
    let schema = w.schema().clone();
    let mut vals = Vec::new();
    for e in 0..n {
        let ep = ep_id(k, g, e);
        for s in 0..len_of(ep) {
            testing::step_values(&schema, ep, s, &mut vals);
            let refs: Vec<&[u8]> = vals.iter().map(Vec::as_slice).collect();
            w.append_step(&refs).map_err(ipc)?;
        }
        w.end_episode(end_of(ep)).map_err(ipc)?;
    }
    w.close().map_err(ipc)
}

/// The soak's experiment, replaying a prior one at 1/2; returns its
/// archive's id.
fn prepare(root: &Path) -> Result<String> {
    let c = connect(root)?;
    let create = |name: &str, sel, schedule| {
        c.call(&ControlRequest::CreateExperiment(spec(name, sel, schedule))).map_err(ipc)
    };
    create("prior", Selection::default(), Schedule::OnlineOnly)?;
    write_episodes(&c, "prior", 99, 0, 200)?;
    c.call(&ControlRequest::CloseExperiment { name: "prior".into() }).map_err(ipc)?;
    let sel = Selection {
        sources: vec![SourceSpec {
            archives: ArchiveSelector::Lineage("prior".into()),
            episodes: EpisodeFilter::All,
            weight: None,
        }],
    };
    let created = create(EXP, sel, Schedule::Constant { ratio: Ratio::HALF })?;
    Ok(created["archive"].as_str().unwrap_or_default().to_string())
}

/// The soak under way: its processes and what has struck them.
struct Soaking {
    soak: Soak,
    daemon: Proc,
    procs: Vec<Proc>,
    rng: Rng,
    kills: BTreeMap<&'static str, u64>,
    faults: BTreeMap<&'static str, u64>,
    /// What went wrong besides the faults (the soak fails).
    unexpected: Vec<String>,
    /// Per daemon life: its generation and samples.
    lives: Vec<(u64, Vec<Sample>)>,
    life_start: Instant,
    /// While the disk is full: till when (no other fault meanwhile).
    disk_full: Option<Instant>,
    filler: PathBuf,
}

impl Soaking {
    /// Samples the daemon's footprint into its life.
    fn sample(&mut self) {
        if let Some((rss, fds, maps)) = footprint(self.daemon.child.id()) {
            let t = self.life_start.elapsed().as_secs_f64();
            self.lives.last_mut().expect("a life").1.push((t, rss, fds, maps));
        }
    }

    fn new_life(&mut self) {
        self.lives.push((self.daemon.generation, Vec::new()));
        self.life_start = Instant::now();
    }

    /// A process that ended by itself is a failure of the soak: noted, and
    /// started again.
    fn restart_ended(&mut self) -> Result<()> {
        for p in self.procs.iter_mut() {
            if let Some(st) = p.child.try_wait()? {
                let name = format!("{}-{}-{}", p.kind, p.index, p.generation);
                self.unexpected.push(format!("{name} exited {st} (see logs/{name}.log)"));
                *p = self.soak.start(p.kind, p.index, p.generation + 1)?;
            }
        }
        if let Some(st) = self.daemon.child.try_wait()? {
            let g = self.daemon.generation;
            self.unexpected.push(format!("daemon {g} exited {st} (see logs/daemon-{g}.log)"));
            self.daemon = self.soak.start_daemon()?;
            self.new_life();
        }
        Ok(())
    }

    fn strike(&mut self, fault: Fault, actors: usize) -> Result<()> {
        match fault {
            Fault::Fork => {
                let k = self.rng.below(actors as u64);
                std::fs::write(self.soak.dir.join(format!("fork-{k}")), b"")?;
                *self.faults.entry("forks_asked").or_default() += 1;
            }
            Fault::Truncate => {
                let n = self.faults.get("truncations").copied().unwrap_or(0);
                *self.faults.entry("truncations").or_default() += 1;
                if let Err(e) = truncate(&self.soak.root, n) {
                    self.unexpected.push(format!("truncation {n}: {e:#}"));
                }
            }
            Fault::FillDisk => {
                let bytes = fill(&self.filler)?;
                let hold = Duration::from_secs_f64(1.0 + 4.0 * self.rng.unit());
                self.disk_full = Some(Instant::now() + hold);
                *self.faults.entry("disk_full").or_default() += 1;
                *self.faults.entry("disk_full_ms").or_default() += hold.as_millis() as u64;
                let secs = hold.as_secs_f64();
                eprintln!("raed soak: disk full for {secs:.1} s ({} MiB of filler)", bytes >> 20);
            }
            Fault::KillDaemon => {
                self.daemon.child.kill()?;
                // Every other daemon kill is followed by a start at once,
                // the killed one not waited for (`kill -9 $D; raed start`):
                // the new daemon waits for its lock to go.
                if self.rng.unit() < 0.5 {
                    *self.kills.entry("daemon_restarted_at_once").or_default() += 1;
                } else {
                    self.daemon.child.wait()?;
                    *self.kills.entry("daemon").or_default() += 1;
                    std::thread::sleep(Duration::from_millis(500));
                }
                let new = self.soak.start_daemon()?;
                // (Reaped now, if not before.)
                std::mem::replace(&mut self.daemon, new).child.wait()?;
                self.new_life();
            }
            Fault::Kill(victim) => {
                let p = &mut self.procs[victim];
                p.child.kill()?;
                p.child.wait()?;
                *self.kills.entry(p.kind).or_default() += 1;
                *p = self.soak.start(p.kind, p.index, p.generation + 1)?;
            }
        }
        Ok(())
    }

    /// Runs the faults until `end`.
    fn until(&mut self, end: Instant, args: &SoakArgs) -> Result<()> {
        let every = |rng: &mut Rng| Duration::from_secs_f64(args.kill_every_s * (0.5 + rng.unit()));
        let mut next = Instant::now() + every(&mut self.rng);
        let mut last_sample = Instant::now() - Duration::from_secs(10);
        while Instant::now() < end {
            std::thread::sleep(Duration::from_millis(100));
            if last_sample.elapsed() >= Duration::from_secs(5) {
                last_sample = Instant::now();
                self.sample();
            }
            self.restart_ended()?;
            if let Some(until) = self.disk_full {
                if Instant::now() < until {
                    continue;
                }
                std::fs::remove_file(&self.filler)?;
                self.disk_full = None;
            }
            if Instant::now() < next {
                continue;
            }
            next = Instant::now() + every(&mut self.rng);
            let disk = args.disk_mib.is_some();
            let fault = Fault::draw(&mut self.rng, self.procs.len(), args.spare_daemon, disk);
            self.strike(fault, args.actors)?;
        }
        if self.disk_full.take().is_some() {
            std::fs::remove_file(&self.filler)?;
        }
        // Forks asked of an actor that had not yet taken them are not done.
        for k in 0..args.actors {
            let _ = std::fs::remove_file(self.soak.dir.join(format!("fork-{k}")));
        }
        Ok(())
    }

    /// The end: actors and learners stop cleanly (their last lines, each
    /// a JSON object, are returned), the experiment closes, the daemon
    /// stops. Returns the processes' last lines, the daemon's last status
    /// and whether it stopped cleanly.
    fn stop(mut self, archive_id: &str) -> Result<Stopped> {
        std::fs::write(&self.soak.stop, b"")?;
        let mut finals = Vec::new();
        for mut p in std::mem::take(&mut self.procs) {
            let name = format!("{}-{}-{}", p.kind, p.index, p.generation);
            match raed_study::child::wait_for(&mut p.child, Duration::from_secs(120)) {
                Some(s) if s.success() => {
                    let out = self.soak.dir.join("logs").join(format!("{name}.out"));
                    let text = std::fs::read_to_string(out).unwrap_or_default();
                    finals.extend(serde_json::from_str::<Value>(text.trim()).ok());
                }
                other => {
                    self.unexpected.push(format!("{name} did not stop cleanly: {other:?}"));
                    raed_study::child::terminate(&mut p.child, Duration::ZERO);
                }
            }
        }
        let c = connect(&self.soak.root)?;
        let last_status = c.call(&ControlRequest::Status).map_err(ipc)?;
        let closed = c.call(&ControlRequest::CloseExperiment { name: EXP.into() }).map_err(ipc)?;
        drop(c);
        raed_study::child::sigterm(&mut self.daemon.child);
        let exit = raed_study::child::wait_for(&mut self.daemon.child, Duration::from_secs(60));
        if closed["archive"].as_str() != Some(archive_id) {
            self.unexpected.push(format!(
                "the experiment's archive changed: {archive_id} became {}",
                closed["archive"]
            ));
        }
        let last_exp = last_status["experiments"]
            .as_array()
            .and_then(|x| x.iter().find(|e| e["name"] == EXP))
            .cloned()
            .unwrap_or_default();
        Ok(Stopped {
            finals,
            last_exp,
            daemon_clean: exit.is_some_and(|s| s.success()),
            soaking: self,
        })
    }
}

/// What [`Soaking::stop`] leaves.
struct Stopped {
    finals: Vec<Value>,
    /// The soak's experiment in the last daemon's last status.
    last_exp: Value,
    daemon_clean: bool,
    soaking: Soaking,
}

/// What the archive holds against what the actors were told.
struct Checked {
    episodes: usize,
    steps: u64,
    acked: u64,
    missing: Vec<String>,
    /// Acknowledged episodes archived shorter, or with another end.
    cut: Vec<String>,
    twice: u64,
    wrong: u64,
}

/// Every acknowledged episode once and whole, every episode's bytes.
fn check(root: &Path, archive_id: &str, acked_dir: &Path) -> Result<Checked> {
    let a = Archive::open(&archive::archive_dir(root, archive_id))?;
    let schema = small_schema();
    let ids = a.column_by_name("id").ok_or_else(|| anyhow!("no id column"))?;
    // Each archived episode's length and end.
    let (mut seen, mut twice, mut wrong) = (HashMap::new(), 0u64, 0u64);
    for r in a.records()? {
        let first = &ids[(r.first_step * 16) as usize..(r.first_step * 16 + 8) as usize];
        let ep = i64::from_le_bytes(first.try_into()?) as u64;
        if seen.insert(ep, (r.length, r.end)).is_some() {
            twice += 1;
        }
        let want = testing::episode(&schema, ep, r.length, r.end);
        for (c, f) in schema.columns().iter().enumerate() {
            let s = f.stride() as u64;
            if a.column(c)[(r.first_step * s) as usize..((r.first_step + r.length) * s) as usize]
                != *want.column(c)
            {
                wrong += 1;
                break;
            }
        }
    }
    let (mut acked, mut missing, mut cut) = (0u64, Vec::new(), Vec::new());
    for e in std::fs::read_dir(acked_dir)?.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let parts: Vec<u64> = name.split('-').skip(1).filter_map(|x| x.parse().ok()).collect();
        let [k, g] = parts[..] else { continue };
        for line in std::fs::read_to_string(e.path())?.lines() {
            let Ok(ep) = line.trim().parse::<u64>() else { continue };
            acked += 1;
            let id = ep_id(k, g, ep);
            let written = (len_of(id), end_of(id));
            match seen.get(&id) {
                None => missing.push(format!("episode {ep} of actor {k} generation {g}")),
                Some(&had) if had != written => cut.push(format!(
                    "episode {ep} of actor {k} generation {g}: {had:?}, written {written:?}"
                )),
                Some(_) => {}
            }
        }
    }
    Ok(Checked { episodes: seen.len(), steps: a.steps(), acked, missing, cut, twice, wrong })
}

/// What the root left in /dev/shm: every file of the root lives in its
/// runtime directory (other roots' directories, of other processes, are
/// not the soak's), which a clean stop removes.
fn leaked(root: &Path) -> Vec<String> {
    let key = std::fs::read_to_string(root.join(raed_client::ipc::KEY_FILE)).unwrap_or_default();
    let runtime = PathBuf::from(format!("/dev/shm/raed-{}", key.trim()));
    if !runtime.exists() {
        return Vec::new();
    }
    let files: Vec<String> = std::fs::read_dir(&runtime)
        .map(|rd| rd.flatten().map(|e| e.path().display().to_string()).collect())
        .unwrap_or_default();
    if files.is_empty() {
        vec![runtime.display().to_string()]
    } else {
        files
    }
}

/// The daemon's footprint per life, for the report.
fn lives_report(lives: &[(u64, Vec<Sample>)]) -> Vec<Value> {
    lives
        .iter()
        .filter(|(_, s)| !s.is_empty())
        .map(|(g, s)| {
            let (first, last) = (s[0], s[s.len() - 1]);
            let peak = s.iter().map(|x| x.1).max().unwrap_or(0);
            json!({ "daemon": g, "samples": s.len(), "seconds": last.0,
                    "rss_kb_every_minute": s.iter().step_by(12).map(|x| x.1).collect::<Vec<_>>(),
                    "rss_kb_first": first.1, "rss_kb_last": last.1, "rss_kb_peak": peak,
                    "fds_first": first.2, "fds_last": last.2, "maps_first": first.3, "maps_last": last.3 })
        })
        .collect()
}

fn check_args(args: &SoakArgs) -> Result<()> {
    if args.actors == 0 || args.actors > 32 || args.learners > 16 {
        bail!("--actors must be in 1..=32 and --learners at most 16");
    }
    // (Durations from NaN, negative or huge seconds would panic.)
    if !(args.minutes.is_finite() && args.minutes > 0.0 && args.minutes <= 7.0 * 24.0 * 60.0) {
        bail!("--minutes {}: must be a number in (0, 10080]", args.minutes);
    }
    if !(args.kill_every_s.is_finite() && args.kill_every_s >= 1.0 && args.kill_every_s <= 86_400.0)
    {
        bail!("--kill-every-s {}: must be a number in [1, 86400]", args.kill_every_s);
    }
    if let Some(mib) = args.disk_mib.filter(|&m| m < 16) {
        bail!("--disk-mib {mib}: at least 16");
    }
    Ok(())
}

pub fn run(args: &SoakArgs) -> Result<ExitCode> {
    check_args(args)?;
    let dir = args
        .dir
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("/var/tmp/raed-soak-{}", std::process::id())));
    let scratch =
        ScratchDir::new(dir.clone()).with_context(|| format!("cannot make {}", dir.display()))?;
    for sub in ["logs", "acked"] {
        std::fs::create_dir_all(dir.join(sub))?;
    }
    let mut soak = Soak {
        root: dir.join("root"),
        stop: dir.join("stop"),
        exe: std::env::current_exe()?,
        dir: dir.clone(),
        daemons: 0,
    };
    // (Dropped after the check, which reads the archive on it.)
    let mounted = args.disk_mib.map(|mib| Mounted::tmpfs(&soak.root, mib)).transpose()?;
    let daemon = soak.start_daemon()?;
    let archive_id = prepare(&soak.root)?;
    let mut procs: Vec<Proc> = Vec::new();
    for k in 0..args.actors as u64 {
        procs.push(soak.start("actor", k, 0)?);
    }
    for j in 0..args.learners as u64 {
        procs.push(soak.start("learner", j, 0)?);
    }
    let started = Instant::now();
    eprintln!(
        "raed soak: {} actors, {} learners, {:.1} min, a fault every ~{} s, in {}",
        args.actors,
        args.learners,
        args.minutes,
        args.kill_every_s,
        dir.display()
    );
    let mut soaking = Soaking {
        filler: soak.root.join("soak-filler"),
        lives: vec![(daemon.generation, Vec::new())],
        soak,
        daemon,
        procs,
        rng: Rng::new(args.seed),
        kills: BTreeMap::new(),
        faults: BTreeMap::new(),
        unexpected: Vec::new(),
        life_start: Instant::now(),
        disk_full: None,
    };
    soaking.until(started + Duration::from_secs_f64(args.minutes * 60.0), args)?;
    let Stopped { finals, last_exp, daemon_clean, soaking } = soaking.stop(&archive_id)?;
    let root = &soaking.soak.root;
    let c = check(root, &archive_id, &dir.join("acked"))?;
    let leaked = leaked(root);
    let forks_done = std::fs::read_to_string(dir.join("forks")).map_or(0, |t| t.lines().count());
    let losses_reported: u64 = finals.iter().filter_map(|v| v["losses_reported"].as_u64()).sum();
    let ok = c.missing.is_empty()
        && c.cut.is_empty()
        && c.twice == 0
        && c.wrong == 0
        && leaked.is_empty()
        && soaking.unexpected.is_empty()
        && daemon_clean;
    let report = json!({
        "ok": ok,
        "minutes": started.elapsed().as_secs_f64() / 60.0,
        "actors": args.actors, "learners": args.learners, "kill_every_s": args.kill_every_s, "seed": args.seed, "spare_daemon": args.spare_daemon,
        "kills": soaking.kills, "faults": soaking.faults, "forks_done": forks_done, "daemon_starts": soaking.soak.daemons,
        "disk_mib": args.disk_mib,
        "archive": archive_id, "episodes_archived": c.episodes, "steps_archived": c.steps,
        "episodes_acknowledged": c.acked, "acknowledged_missing": c.missing.len(), "missing_examples": c.missing.iter().take(5).collect::<Vec<_>>(),
        "acknowledged_cut": c.cut.len(), "cut_examples": c.cut.iter().take(5).collect::<Vec<_>>(),
        // Syncs of the actors that stopped cleanly that were told of a
        // loss; episodes the last daemon lost (each counts from its start).
        "syncs_told_of_a_loss": losses_reported,
        "episodes_lost_by_the_last_daemon": last_exp["archive_lost_episodes"],
        "episodes_twice": c.twice, "episodes_with_wrong_bytes": c.wrong,
        // The last daemon's count (each daemon counts from its start).
        "duplicates_skipped_by_the_last_daemon": last_exp["duplicates_skipped"],
        "shm_leaked": leaked, "unexpected": soaking.unexpected, "daemon_lives": lives_report(&soaking.lives),
        "final_processes": finals,
    });
    let text = serde_json::to_string_pretty(&report)?;
    println!("{text}");
    if let Some(out) = &args.out {
        std::fs::write(out, &text)?;
    }
    if args.keep || !ok {
        eprintln!("raed soak: kept {}", dir.display());
        if let Some(m) = mounted {
            eprintln!("raed soak: its root is still a tmpfs; umount {} when done", m.0.display());
            std::mem::forget(m);
        }
        std::mem::forget(scratch);
    }
    Ok(if ok { ExitCode::SUCCESS } else { ExitCode::from(1) })
}
