//! `raed start`: the daemon. One thread runs a loop over the control
//! service, every experiment's ingest and every learner's stream; it never
//! waits on one peer (sends to actors and learners are bounded, requests
//! are answered or failed in order). SIGINT/SIGTERM end it cleanly: open
//! episodes end truncated and every experiment's archive is sealed.

use crate::experiment::Experiment;
use crate::limiter::Limiter;
use crate::stream::Stream;
use anyhow::{anyhow, bail, Context, Result};
use iceoryx2::port::server::Server;
use iceoryx2::prelude::*;
use raed_client::archive::{self, ArchiveWriter, SourceRef};
use raed_client::ipc::control::{ControlRequest, ExperimentSpec, StreamInfo, StreamSpec, WriterInfo};
use raed_client::ipc::{names, valid_experiment_name, Svc};
use raed_client::ring::RingReader;
use raed_client::sampler::{Sampler, SamplerConfig};
use raed_client::select::OfflineSet;
use serde::Deserialize;
use serde_json::{json, Value};
use std::collections::{BTreeMap, VecDeque};
use std::os::unix::io::AsRawFd;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::{Duration, Instant};

#[derive(clap::Args, Debug, Default)]
pub struct StartArgs {
    /// TOML config file; unknown keys are an error. Flags override it.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Sleep of an idle loop turn, in microseconds (default 100).
    #[arg(long)]
    poll_us: Option<u64>,
    /// Interval of dead-actor and dead-learner checks, in ms (default 200).
    #[arg(long)]
    liveness_ms: Option<u64>,
    /// Directory of the online rings (default /dev/shm).
    #[arg(long)]
    shm_dir: Option<PathBuf>,
    /// fdatasync every archive append (default true).
    #[arg(long)]
    sync: Option<bool>,
    /// Most chunks taken from one experiment per loop turn (default 16).
    #[arg(long)]
    ingest_burst: Option<usize>,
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
}

#[derive(Debug, Clone)]
struct Settings {
    poll: Duration,
    liveness: Duration,
    shm_dir: PathBuf,
    sync: bool,
    burst: usize,
}

fn settings(args: &StartArgs) -> Result<Settings> {
    let file = match &args.config {
        Some(p) => {
            let text = std::fs::read_to_string(p).with_context(|| format!("cannot read config {}", p.display()))?;
            toml::from_str::<FileConfig>(&text).with_context(|| format!("config {}", p.display()))?
        }
        None => FileConfig::default(),
    };
    Ok(Settings {
        poll: Duration::from_micros(args.poll_us.or(file.poll_us).unwrap_or(100)),
        liveness: Duration::from_millis(args.liveness_ms.or(file.liveness_ms).unwrap_or(200)),
        shm_dir: args.shm_dir.clone().or(file.shm_dir).unwrap_or_else(|| PathBuf::from("/dev/shm")),
        sync: args.sync.or(file.sync).unwrap_or(true),
        burst: args.ingest_burst.or(file.ingest_burst).unwrap_or(16).max(1),
    })
}

/// Takes `<root>/daemon.lock` (flock): one daemon per root.
fn lock_root(root: &Path) -> Result<std::fs::File> {
    std::fs::create_dir_all(root).with_context(|| format!("cannot create the data root {}", root.display()))?;
    let path = root.join("daemon.lock");
    let f = std::fs::OpenOptions::new().read(true).write(true).create(true).truncate(false).open(&path).with_context(|| format!("cannot open {}", path.display()))?;
    // SAFETY: a valid fd.
    if unsafe { libc::flock(f.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
        let pid = std::fs::read_to_string(&path).unwrap_or_default();
        bail!("another raed daemon runs on {} (pid {})", root.display(), pid.trim());
    }
    f.set_len(0)?;
    use std::io::Write;
    (&f).write_all(std::process::id().to_string().as_bytes())?;
    Ok(f)
}

struct Entry {
    exp: Experiment,
    limiter: Limiter,
    /// (time, steps inserted, items sampled) snapshots for rates.
    history: VecDeque<(Instant, u64, u64)>,
}

struct Daemon {
    root: PathBuf,
    settings: Settings,
    node: Node<Svc>,
    control: Server<Svc, [u8], (), [u8], ()>,
    experiments: BTreeMap<String, Entry>,
    streams: BTreeMap<u64, Stream>,
    next_stream: u64,
    started: Instant,
    stop: bool,
    /// Flush barriers not yet reached: (request, experiment, actor, seq, since).
    barriers: Vec<(ControlReq, String, u64, u64, Instant)>,
}

type ControlReq = iceoryx2::active_request::ActiveRequest<Svc, [u8], (), [u8], ()>;

/// Control clients at once (each actor, learner and CLI call holds one).
/// iceoryx2's server scans its client slots when clients come and go, at a
/// cost that grows with this number: keep it modest.
const CONTROL_CLIENTS: usize = 40;

/// How long a flush barrier may wait.
/// A flush barrier not reached by then is answered `pending` with what
/// was taken so far; the writer asks again while the daemon makes progress
/// (a rate-limited experiment takes chunks only as fast as its learners
/// sample).
const BARRIER_PARTIAL: Duration = Duration::from_secs(5);

fn answer(req: ControlReq, v: Result<Value>) {
    let body = match v {
        Ok(v) => json!({ "ok": v }),
        Err(e) => json!({ "error": format!("{e:#}") }),
    }
    .to_string();
    if let Ok(r) = req.loan_slice_uninit(body.len()) {
        let _ = r.write_from_slice(body.as_bytes()).send();
    }
}

pub fn run(root: &Path, args: &StartArgs) -> Result<ExitCode> {
    let settings = settings(args)?;
    let _lock = lock_root(root)?;
    // Recover the archives of experiments a crashed daemon left open.
    for dir in archive::list_archive_dirs(root)? {
        if dir.join(archive::SEAL_FILE).exists() {
            continue;
        }
        match ArchiveWriter::recover_and_seal(&dir) {
            Ok((rec, seal)) => eprintln!(
                "raed: recovered {}: {} episodes, {} steps kept, {} uncommitted bytes cut",
                dir.display(),
                seal.episodes,
                seal.steps,
                rec.bytes_cut
            ),
            Err(e) => eprintln!("raed: cannot recover {}: {e}", dir.display()),
        }
    }
    // Rings of daemons that died without cleaning up.
    if let Ok(rd) = std::fs::read_dir(&settings.shm_dir) {
        for e in rd.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            let pid = name.strip_prefix("raed-").and_then(|r| r.split('-').next()).and_then(|p| p.parse::<u32>().ok());
            if let Some(pid) = pid.filter(|&p| p != std::process::id() && !crate::experiment::pid_alive(p)) {
                let _ = std::fs::remove_file(e.path());
                eprintln!("raed: removed the ring {name} of dead daemon {pid}");
            }
        }
    }
    let node = raed_client::ipc::node(root, "raed-daemon").map_err(|e| anyhow!("{e}"))?;
    let control_name = ServiceName::new(names::CONTROL).map_err(|e| anyhow!("{e:?}"))?;
    let svc = crate::experiment::create_cleaning_stale(&node, || {
        node.service_builder(&control_name)
            .request_response::<[u8], [u8]>()
            .max_clients(CONTROL_CLIENTS)
            .max_nodes(2 * CONTROL_CLIENTS)
            .max_active_requests_per_client(2)
            .max_response_buffer_size(2)
            .create()
    })
    .map_err(|e| anyhow!("cannot create the control service (is another daemon running on this root?): {e:?}"))?;
    let control = svc
        .server_builder()
        .initial_max_slice_len(4096)
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .create()
        .map_err(|e| anyhow!("control server: {e:?}"))?;
    eprintln!("raed: daemon {} on {} (control service {})", std::process::id(), root.display(), names::CONTROL);
    let mut d = Daemon {
        root: root.to_path_buf(),
        settings,
        node,
        control,
        experiments: BTreeMap::new(),
        streams: BTreeMap::new(),
        // Stream ids differ across daemon restarts, so a learner of an old
        // daemon never holds the name of a new stream.
        next_stream: (u64::from(std::process::id()) << 20) + 1,
        started: Instant::now(),
        stop: false,
        barriers: Vec::new(),
    };
    d.run();
    let _ = svc;
    d.shutdown();
    Ok(ExitCode::SUCCESS)
}

impl Daemon {
    fn run(&mut self) {
        let mut idle = 0u32;
        let mut last_tick = Instant::now();
        let mut last_control = Instant::now();
        while !self.stop {
            // Control requests are few; polling their server costs a scan of
            // its client slots, so it runs every millisecond, not every turn.
            let mut work = 0;
            if last_control.elapsed() >= Duration::from_millis(1) {
                last_control = Instant::now();
                work += self.control_turn();
                work += self.barrier_turn();
            }
            for e in self.experiments.values_mut() {
                e.limiter.inserted = e.exp.ring.committed();
                let b = self.streams.values().find(|s| s.experiment == e.exp.spec.name).map_or(0, |s| s.sampler.config().batch_size as u64);
                let allow = e.limiter.insert_allowance(b);
                work += e.exp.ingest(self.settings.burst, allow);
                e.limiter.inserted = e.exp.ring.committed();
            }
            for s in self.streams.values_mut() {
                if let Some(e) = self.experiments.get_mut(&s.experiment) {
                    let wait = Duration::from_millis(e.exp.spec.rate.max_wait_ms);
                    let env_steps = e.exp.stats.steps.saturating_sub(e.exp.stats.episodes);
                    work += s.serve(&mut e.limiter, wait, env_steps);
                }
            }
            if last_tick.elapsed() >= self.settings.liveness {
                last_tick = Instant::now();
                self.tick();
            }
            // Idle for long (about 0.1 s at the default poll): wake ten times
            // less often, so an idle daemon costs next to no CPU; any work
            // brings back the short poll at once.
            idle = if work == 0 { idle.saturating_add(1) } else { 0 };
            let pause = match idle {
                0 => Duration::ZERO,
                1..=1000 => self.settings.poll,
                _ => (self.settings.poll * 10).min(Duration::from_millis(2)).max(self.settings.poll),
            };
            if self.node.wait(pause).is_err() {
                eprintln!("raed: termination requested");
                self.stop = true;
            }
        }
    }

    /// Periodic work: dead actors, dead learners, rates.
    fn tick(&mut self) {
        let now = Instant::now();
        for e in self.experiments.values_mut() {
            e.exp.reacknowledge();
            let n = e.exp.reap_dead_actors();
            if n > 0 {
                eprintln!("raed: experiment {}: {n} episode(s) of dead actors closed as truncated", e.exp.spec.name);
            }
            e.history.push_back((now, e.exp.stats.steps, e.limiter.sampled));
            while e.history.len() > 25 {
                e.history.pop_front();
            }
            e.exp.actors.retain(|_, t| t.elapsed() < Duration::from_secs(60));
            let actors = &e.exp.actors;
            e.exp.last_seq.retain(|a, _| actors.contains_key(a));
        }
        let _ = self.node.try_cleanup_dead_nodes();
        // A stream whose learner is gone (no client for 5 s) is closed.
        let gone: Vec<u64> = self.streams.values().filter(|s| s.clients() == 0 && s.last_client.elapsed() > Duration::from_secs(5)).map(|s| s.id).collect();
        for id in gone {
            eprintln!("raed: stream {id}: its learner is gone; closed");
            self.streams.remove(&id);
        }
    }

    fn control_turn(&mut self) -> usize {
        let mut n = 0;
        loop {
            let req = match self.control.receive() {
                Ok(Some(r)) => r,
                _ => break,
            };
            n += 1;
            match serde_json::from_slice::<ControlRequest>(req.payload()) {
                Ok(ControlRequest::Barrier { experiment, actor, seq }) => self.barriers.push((req, experiment, actor, seq, Instant::now())),
                Ok(r) => {
                    let v = self.handle(r);
                    answer(req, v);
                }
                Err(e) => answer(req, Err(anyhow!("malformed control request: {e}"))),
            }
        }
        n
    }

    /// Answers the flush barriers that are reached (or hopeless).
    fn barrier_turn(&mut self) -> usize {
        let mut n = 0;
        let mut i = 0;
        while i < self.barriers.len() {
            let (_, exp, actor, seq, since) = &self.barriers[i];
            let verdict = match self.experiments.get(exp) {
                None => Some(Err(anyhow!("no experiment `{exp}`"))),
                Some(e) if e.exp.archive_error.is_some() => Some(Err(anyhow!("the archive cannot take episodes: {}", e.exp.archive_error.clone().unwrap_or_default()))),
                Some(e) if e.exp.last_seq.get(actor).is_some_and(|s| s >= seq) => Some(Ok(json!({ "taken": e.exp.last_seq[actor] }))),
                Some(e) if since.elapsed() > BARRIER_PARTIAL => Some(Ok(json!({ "taken": e.exp.last_seq.get(actor).copied(), "pending": true }))),
                Some(_) => None,
            };
            match verdict {
                Some(v) => {
                    let (req, ..) = self.barriers.swap_remove(i);
                    answer(req, v);
                    n += 1;
                }
                None => i += 1,
            }
        }
        n
    }

    fn handle(&mut self, req: ControlRequest) -> Result<Value> {
        match req {
            ControlRequest::CreateExperiment(spec) => self.create(spec),
            ControlRequest::CloseExperiment { name } => {
                let e = self.experiments.remove(&name).ok_or_else(|| anyhow!("no experiment `{name}`"))?;
                self.streams.retain(|_, s| s.experiment != name);
                let id = e.exp.archive_id.clone();
                let seal = e.exp.close().map_err(|e| anyhow!(e))?;
                eprintln!("raed: experiment {name} closed: archive {id} sealed ({} episodes, {} steps)", seal.episodes, seal.steps);
                Ok(json!({ "archive": id, "seal": seal }))
            }
            ControlRequest::OpenWriter { experiment } => {
                let e = self.experiments.get(&experiment).ok_or_else(|| anyhow!("no experiment `{experiment}`"))?;
                let info = WriterInfo { schema: e.exp.schema.clone(), chunk_steps: e.exp.spec.chunk_steps, service: names::steps(&experiment), rejects: names::rejects(&experiment) };
                Ok(serde_json::to_value(info)?)
            }
            ControlRequest::OpenStream(spec) => self.open_stream(spec),
            ControlRequest::CloseStream { id } => {
                self.streams.remove(&id).ok_or_else(|| anyhow!("no stream {id}"))?;
                Ok(json!({ "closed": id }))
            }
            ControlRequest::ListExperiments => Ok(Value::Array(self.experiments.values().map(|e| self.exp_status(e)).collect())),
            ControlRequest::ListArchives => {
                let (ok, bad) = archive::open_all(&self.root)?;
                Ok(json!({
                    "archives": ok.iter().map(|a| json!({"id": a.id(), "name": a.meta().experiment.name, "steps": a.steps(), "episodes": a.episodes(), "sealed": a.is_sealed()})).collect::<Vec<_>>(),
                    "damaged": bad.iter().map(|e| e.to_string()).collect::<Vec<_>>(),
                }))
            }
            ControlRequest::Status => Ok(self.status()),
            ControlRequest::Barrier { .. } => Err(anyhow!("barriers are answered by the loop")),
            ControlRequest::Shutdown => {
                self.stop = true;
                Ok(json!({ "stopping": true }))
            }
        }
    }

    fn create(&mut self, spec: ExperimentSpec) -> Result<Value> {
        if !valid_experiment_name(&spec.name) {
            bail!("experiment name `{}`: 1-64 characters of [A-Za-z0-9_.-]", spec.name);
        }
        if self.experiments.contains_key(&spec.name) {
            bail!("experiment `{}` exists", spec.name);
        }
        // Offline data is resolved now, to check it and record the lineage.
        let mut sources = Vec::new();
        if !spec.selection.sources.is_empty() {
            let (all, _bad) = archive::open_all(&self.root)?;
            let set = OfflineSet::resolve(&spec.selection, &all)?;
            for s in &set.sources {
                let a = &set.archives[s.archive];
                spec.schema.check_compatible(a.schema()).with_context(|| format!("archive {}", a.id()))?;
                let f = &spec.selection.sources[s.spec];
                sources.push(SourceRef { archive_id: a.id().to_string(), name: a.meta().experiment.name.clone(), episodes: f.episodes.to_string(), weight: s.weight });
            }
        }
        if spec.schedule.uses_offline() && sources.is_empty() {
            bail!("the schedule needs offline data but the selection names none");
        }
        crate::limiter::validate(&spec.rate).map_err(|e| anyhow!("rate limits: {e}"))?;
        let needs_online = spec.schedule.uses_online();
        let limits = spec.rate.clone();
        let exp = Experiment::create(&self.node, &self.root, &self.settings.shm_dir, spec, sources, self.settings.sync).map_err(|e| anyhow!(e))?;
        let v = json!({ "name": exp.spec.name, "archive": exp.archive_id, "ring": exp.ring_path().display().to_string() });
        eprintln!("raed: experiment {} created (archive {})", exp.spec.name, exp.archive_id);
        self.experiments.insert(exp.spec.name.clone(), Entry { exp, limiter: Limiter::new(limits, needs_online), history: VecDeque::new() });
        Ok(v)
    }

    fn open_stream(&mut self, spec: StreamSpec) -> Result<Value> {
        if self.streams.len() >= raed_client::ipc::MAX_STREAMS {
            bail!("{} streams are open; close one first", self.streams.len());
        }
        let e = self.experiments.get(&spec.experiment).ok_or_else(|| anyhow!("no experiment `{}`", spec.experiment))?;
        crate::limiter::validate_stream(&e.exp.spec.rate, spec.sampler.batch_size as u64, u64::from(e.exp.spec.chunk_steps)).map_err(|e| anyhow!("rate limits: {e}"))?;
        let offline = if e.exp.spec.selection.sources.is_empty() {
            None
        } else {
            let (all, _bad) = archive::open_all(&self.root)?;
            let own = e.exp.archive_id.clone();
            let all: Vec<_> = all.into_iter().filter(|a| a.id() != own).collect();
            Some(OfflineSet::resolve(&e.exp.spec.selection, &all)?)
        };
        let ring = RingReader::open(e.exp.ring_path())?;
        let cfg = SamplerConfig { schedule: e.exp.spec.schedule, ..spec.sampler.clone() };
        let sampler = Sampler::new(cfg, &e.exp.schema, offline, Some(ring))?;
        // A response buffer is shared memory the daemon loans per batch: keep
        // it to what a learner can use (and what /dev/shm can hold).
        let bytes = sampler.layout().total_len as u64;
        if bytes > 1 << 31 {
            bail!("a batch of this stream would take {bytes} bytes; the most is 2 GiB");
        }
        let id = self.next_stream;
        self.next_stream += 1;
        let stream = Stream::create(&self.node, id, &spec.experiment, sampler, spec.prefetch).map_err(|e| anyhow!(e))?;
        let archives = stream.sampler.offline().map(|o| o.archives.iter().map(|a| a.id().to_string()).collect()).unwrap_or_default();
        let info = StreamInfo { id, service: stream.service(), layout: stream.layout().clone(), schema: e.exp.schema.clone(), archives };
        self.streams.insert(id, stream);
        Ok(serde_json::to_value(info)?)
    }

    fn exp_status(&self, e: &Entry) -> Value {
        let (archived_episodes, archived_steps) = e.exp.archived();
        let rate = |f: fn(&(Instant, u64, u64)) -> u64| -> f64 {
            match (e.history.front(), e.history.back()) {
                (Some(a), Some(b)) if b.0 > a.0 => (f(b) - f(a)) as f64 / (b.0 - a.0).as_secs_f64(),
                _ => 0.0,
            }
        };
        let streams: Vec<Value> = self
            .streams
            .values()
            .filter(|s| s.experiment == e.exp.spec.name)
            .map(|s| json!({"id": s.id, "batches": s.served, "errors": s.errors, "learners": s.clients(), "waiting": s.waiting, "stats": s.sampler.stats()}))
            .collect();
        let items = e.limiter.offline_items + e.limiter.online_items;
        json!({
            "name": e.exp.spec.name,
            "archive": e.exp.archive_id,
            "age_s": e.exp.created.elapsed().as_secs_f64(),
            "steps_ingested": e.exp.stats.steps,
            "chunks": e.exp.stats.chunks,
            "episodes": e.exp.stats.episodes,
            "episodes_truncated_by_dead_actors": e.exp.stats.episodes_truncated_by_dead_actors,
            "archived_episodes": archived_episodes,
            "archived_steps": archived_steps,
            "ring_capacity": e.exp.ring.capacity(),
            "ring_fill": e.exp.ring.committed().min(e.exp.ring.capacity()) as f64 / e.exp.ring.capacity() as f64,
            "batches_served": e.limiter.batches,
            "offline_items": e.limiter.offline_items,
            "online_items": e.limiter.online_items,
            "realised_offline_share": if items == 0 { Value::Null } else { json!(e.limiter.offline_items as f64 / items as f64) },
            "insert_rate_steps_per_s": rate(|x| x.1),
            "sample_rate_items_per_s": rate(|x| x.2),
            "rejected_chunks": e.exp.stats.rejected,
            "connected_actors": e.exp.connected_actors(),
            "active_actors": e.exp.actors.len(),
            "open_episodes": e.exp.episodes_open(),
            "last_chunk_by_actor": e.exp.last_seq.iter().map(|(a, s)| (a.to_string(), *s)).collect::<BTreeMap<String, u64>>(),
            "streams": streams,
        })
    }

    fn status(&self) -> Value {
        let rss = std::fs::read_to_string("/proc/self/statm")
            .ok()
            .and_then(|s| s.split_whitespace().nth(1).and_then(|x| x.parse::<u64>().ok()))
            .map_or(0, |p| p * 4096);
        let shm: u64 = self.experiments.values().map(|e| e.exp.ring.shm_bytes()).sum();
        json!({
            "daemon": { "pid": std::process::id(), "root": self.root.display().to_string(), "uptime_s": self.started.elapsed().as_secs_f64(), "rss_bytes": rss, "ring_shm_bytes": shm },
            "experiments": self.experiments.values().map(|e| self.exp_status(e)).collect::<Vec<_>>(),
        })
    }

    fn shutdown(&mut self) {
        self.streams.clear();
        let names: Vec<String> = self.experiments.keys().cloned().collect();
        for name in names {
            if let Some(e) = self.experiments.remove(&name) {
                let id = e.exp.archive_id.clone();
                match e.exp.close() {
                    Ok(seal) => eprintln!("raed: {name}: archive {id} sealed ({} episodes, {} steps)", seal.episodes, seal.steps),
                    Err(err) => eprintln!("raed: {name}: archive {id} not sealed: {err} (recovered at the next start)"),
                }
            }
        }
        eprintln!("raed: stopped");
    }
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
        if let Some(r) = e["rejected_chunks"].as_object().filter(|r| !r.is_empty()) {
            println!("  rejected chunks: {}", r.iter().map(|(k, v)| format!("{k} {v}")).collect::<Vec<_>>().join(", "));
        }
        for s in e["streams"].as_array().into_iter().flatten() {
            println!("  stream {}: {} batches, {} learner(s){}", s["id"], s["batches"], s["learners"], s["waiting"].as_str().map_or(String::new(), |w| format!(", waiting: {w}")));
        }
    }
    Ok(ExitCode::SUCCESS)
}
