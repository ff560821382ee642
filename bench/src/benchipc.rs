//! `raed bench --ipc`: the daemon with real processes. It starts `raed
//! start` on a temporary root and prints one JSON object per figure (with
//! --json), each beside this machine's memcpy of the same bytes in the same
//! run:
//! - `ingest_vision`: 4 actor processes publishing `u8[84,84,3]` steps into
//!   ring and archive (steps/s, GB/s; memcpy and a buffered write of the
//!   same bytes), alone and while a learner samples;
//! - `vision_mixed`, `state_mixed`: mixed 50/50 5-step batches of 256 x
//!   `u8[84,84,3]` or `f32[24]` to a learner process, for each sampler
//!   worker count, beside a random gather of the same bytes on as many
//!   threads;
//! - `state_latency`: p50/p99 of a prefetched state batch, with and without
//!   4 actor processes ingesting at full speed into the same experiment;
//! - `sampling_by_size`: in-process offline sampling from archives of each
//!   stored size (the cost per item must not grow with size);
//! - `per_state`, `per_vision`: prioritized (α 0.6, β 0.4) mixed 50/50
//!   5-step batches of 256 to a learner process that sends 256 priority
//!   updates per batch, beside the uniform stream on the same data (the
//!   cost of PER), the sum trees' update throughput in process, and, when
//!   `RAED_PEERS_PYTHON` names the peers' interpreter (bench/peers/.venv),
//!   cpprb's PrioritizedReplayBuffer and TorchRL's PrioritizedSampler on
//!   the same shapes and sizes in the same run.
//!
//! Actors and learners are this binary re-run in a hidden role
//! (`raed bench-role ...`).

use anyhow::{anyhow, bail, Context, Result};
use raed_client::archive::{Archive, ArchiveWriter, EpisodeEnd, ExperimentInfo, WriterOptions};
use raed_client::batch::{BatchBuf, ItemSpec};
use raed_client::ipc::actor::ActorWriter;
use raed_client::ipc::control::{Control, ControlRequest, ExperimentSpec, RateLimits, StreamSpec};
use raed_client::ipc::learner::BatchStream;
use raed_client::mix::{Ratio, Schedule};
use raed_client::priority::{Selector, Selectors};
use raed_client::rng::Rng;
use raed_client::sampler::{Sampler, SamplerConfig};
use raed_client::schema::{DType, Field, Schema};
use raed_client::select::{ArchiveSelector, EpisodeFilter, OfflineSet, Selection, SourceSpec};
use raed_study::child::ChildGuard;
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitCode, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

pub(crate) fn pixels() -> Schema {
    Schema::new(vec![Field::new("camera", DType::U8, &[84, 84, 3])], (DType::F32, &[6]))
        .expect("valid")
}
pub(crate) fn state() -> Schema {
    Schema::new(vec![Field::new("proprio", DType::F32, &[24])], (DType::F32, &[6])).expect("valid")
}

pub(crate) fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// Sequential memcpy bandwidth over `bytes` (GB/s), median of 5.
pub(crate) fn memcpy_gbps(bytes: usize) -> f64 {
    let src = vec![7u8; bytes];
    let mut dst = vec![0u8; bytes];
    let mut r = Vec::new();
    for _ in 0..5 {
        let t = Instant::now();
        dst.copy_from_slice(&src);
        std::hint::black_box(&dst);
        r.push(bytes as f64 / t.elapsed().as_secs_f64() / 1e9);
    }
    median(&mut r)
}

/// Buffered write of `bytes` to a file in `dir` in 1 MiB pieces, as the
/// archive writes (no sync; the daemon ran with --sync false): GB/s.
fn disk_write_gbps(dir: &Path, bytes: usize) -> Result<f64> {
    use std::io::Write;
    let p = dir.join("disk-reference.bin");
    let buf = vec![5u8; 1 << 20];
    let t = Instant::now();
    let mut f = std::fs::File::create(&p)?;
    let mut left = bytes;
    while left > 0 {
        let n = left.min(buf.len());
        f.write_all(&buf[..n])?;
        left -= n;
    }
    let secs = t.elapsed().as_secs_f64();
    drop(f);
    let _ = std::fs::remove_file(&p);
    Ok(bytes as f64 / secs / 1e9)
}

/// Random-gather memcpy of `2·b` steps of `stride` bytes from `col` per
/// batch, on `threads` threads sharing each batch (GB/s, median of 5).
fn gather_gbps(col: &[u8], stride: usize, b: usize, threads: usize) -> f64 {
    let steps = (col.len() / stride) as u64;
    let threads = threads.max(1);
    let per = (2 * b).div_ceil(threads);
    let mut outs: Vec<Vec<u8>> = (0..threads).map(|_| vec![0u8; per * stride]).collect();
    let mut r = Vec::new();
    for rep in 0..5 {
        let t = Instant::now();
        std::thread::scope(|sc| {
            for (k, out) in outs.iter_mut().enumerate() {
                sc.spawn(move || {
                    let mut rng = Rng::new(3 + 97 * rep + k as u64);
                    for _ in 0..20 {
                        for i in 0..per {
                            let s = rng.below(steps) as usize;
                            out[i * stride..(i + 1) * stride]
                                .copy_from_slice(&col[s * stride..(s + 1) * stride]);
                        }
                        std::hint::black_box(&out);
                    }
                });
            }
        });
        r.push((20 * threads * per * stride) as f64 / t.elapsed().as_secs_f64() / 1e9);
    }
    median(&mut r)
}

pub(crate) fn spawn_role(args: &[String]) -> Result<Child> {
    Ok(Command::new(std::env::current_exe()?)
        .arg("bench-role")
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()?)
}

pub(crate) fn role_result(c: Child) -> Result<Value> {
    let out = c.wait_with_output()?;
    if !out.status.success() {
        bail!("a benchmark process failed: {}", String::from_utf8_lossy(&out.stdout));
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text.lines().last().ok_or_else(|| anyhow!("no result"))?;
    Ok(serde_json::from_str(line)?)
}

pub(crate) fn spec(
    name: &str,
    schema: Schema,
    ring: u64,
    selection: Selection,
    schedule: Schedule,
) -> ExperimentSpec {
    ExperimentSpec {
        name: name.into(),
        task: "bench".into(),
        algorithm: "none".into(),
        seed: 0,
        tags: vec!["bench".into()],
        schema,
        ring_capacity: ring,
        selection,
        schedule,
        rate: RateLimits::default(),
        chunk_steps: 32,
        model_edits: Vec::new(),
        action_repeat: 1,
    }
}

/// The worker roles of [`role`].
pub(crate) const ROLES: &[&str] = &["actor", "learner", "sampler"];

/// The hidden worker roles.
pub fn role(args: &[String]) -> Result<ExitCode> {
    let root = PathBuf::from(args.get(1).ok_or_else(|| anyhow!("role ROOT EXP ..."))?);
    let exp = args.get(2).ok_or_else(|| anyhow!("role ROOT EXP ..."))?;
    let n: u64 = args.get(3).and_then(|a| a.parse().ok()).unwrap_or(1000);
    let control = Control::connect(&root).map_err(|e| anyhow!("{e}"))?;
    match args[0].as_str() {
        "actor" => {
            let mut w = ActorWriter::connect(&control, exp).map_err(|e| anyhow!("{e}"))?;
            drop(control);
            let schema = w.schema().clone();
            let mut rng = Rng::new(std::process::id() as u64);
            let cols: Vec<Vec<u8>> = schema.columns()[..schema.columns().len() - 1]
                .iter()
                .map(|f| match f.name.as_str() {
                    "reward" => 0.5f32.to_le_bytes().to_vec(),
                    "discount" => 1.0f32.to_le_bytes().to_vec(),
                    _ if f.dtype == DType::F32 => {
                        (0..f.elements()).flat_map(|_| (rng.unit() as f32).to_le_bytes()).collect()
                    }
                    _ => (0..f.stride()).map(|_| rng.next_u64() as u8).collect(),
                })
                .collect();
            let refs: Vec<&[u8]> = cols.iter().map(Vec::as_slice).collect();
            let t = Instant::now();
            for s in 0..n {
                w.append_step(&refs).map_err(|e| anyhow!("{e}"))?;
                if (s + 1) % 1000 == 0 || s + 1 == n {
                    w.end_episode(EpisodeEnd::Truncated).map_err(|e| anyhow!("{e}"))?;
                }
            }
            w.close().map_err(|e| anyhow!("{e}"))?;
            let secs = t.elapsed().as_secs_f64();
            println!(
                "{}",
                json!({ "steps": n, "bytes": n as usize * schema.step_bytes(), "seconds": secs })
            );
        }
        "learner" => {
            // n batches per repetition; `reps` repetitions (rates per
            // repetition, latencies over all).
            let b: usize = args.get(4).and_then(|a| a.parse().ok()).unwrap_or(256);
            let reps: usize = args.get(5).and_then(|a| a.parse().ok()).unwrap_or(1);
            // `per`: prioritized on both sides, 256 priority updates per batch.
            let per = args.get(6).is_some_and(|a| a == "per");
            let selectors =
                if per { Selectors::both(Selector::PRIORITIZED) } else { Selectors::default() };
            let spec = StreamSpec {
                experiment: exp.clone(),
                sampler: SamplerConfig {
                    batch_size: b,
                    item: ItemSpec::nstep(5, 0.99),
                    seed: 1,
                    selectors,
                    ..SamplerConfig::default()
                },
                prefetch: 4,
                priorities: None,
                held: None,
            };
            let mut s = BatchStream::open(&control, spec, Duration::from_secs(60))
                .map_err(|e| anyhow!("{e}"))?;
            let mut prng = Rng::new(11);
            let mut update = |s: &mut BatchStream,
                              got: &raed_client::ipc::learner::ReceivedBatch|
             -> Result<()> {
                if per {
                    let batch = got.batch().map_err(|e| anyhow!("{e}"))?;
                    let src = batch.array::<i32>("source").map_err(|e| anyhow!("{e}"))?.0.to_vec();
                    let keys = batch.array::<i64>("key").map_err(|e| anyhow!("{e}"))?.0.to_vec();
                    let p: Vec<f32> = (0..b).map(|_| prng.unit() as f32 + 0.01).collect();
                    s.update_priorities(&src, &keys, &p).map_err(|e| anyhow!("{e}"))?;
                }
                Ok(())
            };
            for _ in 0..10 {
                let got = s.next().map_err(|e| anyhow!("{e}"))?;
                update(&mut s, &got)?;
            }
            let mut lat = Vec::with_capacity(n as usize * reps);
            let mut rates = Vec::new();
            let mut offline = 0u64;
            for _ in 0..reps.max(1) {
                let t = Instant::now();
                for _ in 0..n {
                    let t1 = Instant::now();
                    let got = s.next().map_err(|e| anyhow!("{e}"))?;
                    lat.push(t1.elapsed().as_secs_f64() * 1e6);
                    offline += u64::from(got.offline);
                    std::hint::black_box(
                        got.batch()
                            .map_err(|e| anyhow!("{e}"))?
                            .bytes("reward")
                            .map_err(|e| anyhow!("{e}"))?[0],
                    );
                    update(&mut s, &got)?;
                }
                rates.push(n as f64 / t.elapsed().as_secs_f64());
            }
            lat.sort_by(|a, b| a.total_cmp(b));
            println!(
                "{}",
                json!({
                    "batches": n * reps as u64,
                    "rates": rates,
                    "p50_us": lat[lat.len() / 2],
                    "p99_us": lat[(lat.len() * 99 / 100).min(lat.len() - 1)],
                    "offline_share": offline as f64 / (n as f64 * reps as f64 * b as f64),
                    "remote_copies": s.remote_copies,
                })
            );
        }
        "sampler" => {
            // Samples until killed (load beside another figure).
            let spec = StreamSpec {
                experiment: exp.clone(),
                sampler: SamplerConfig {
                    batch_size: 256,
                    item: ItemSpec::nstep(5, 0.99),
                    seed: 2,
                    ..SamplerConfig::default()
                },
                prefetch: 4,
                priorities: None,
                held: None,
            };
            let mut s = BatchStream::open(&control, spec, Duration::from_secs(60))
                .map_err(|e| anyhow!("{e}"))?;
            loop {
                let got = s.next().map_err(|e| anyhow!("{e}"))?;
                std::hint::black_box(
                    got.batch()
                        .map_err(|e| anyhow!("{e}"))?
                        .bytes("reward")
                        .map_err(|e| anyhow!("{e}"))?[0],
                );
            }
        }
        other => bail!("unknown role {other}"),
    }
    Ok(ExitCode::SUCCESS)
}

/// The benchmark's daemon: stopped cleanly (SIGTERM) when dropped.
pub(crate) type DaemonChild = ChildGuard;
/// How long the daemon may take to stop before it is killed.
const DAEMON_GRACE: Duration = Duration::from_secs(30);

/// What `raed bench --ipc` measures.
pub struct IpcArgs {
    pub dir: PathBuf,
    pub workers: Vec<usize>,
    pub vision_steps: u64,
    pub state_steps: u64,
    pub repeats: usize,
    pub sizes: Vec<u64>,
    pub json: bool,
    /// Which figures: ingest, mixed, latency, per, size.
    pub workloads: Vec<String>,
}

/// Starts a daemon on `root` with `workers` sampler workers, and the flags
/// `$RAED_BENCH_DAEMON_ARGS` adds (split at spaces: e.g. `--no-tb`, or
/// `--metrics 127.0.0.1:9464 --http 127.0.0.1:8080`, to measure what the
/// daemon's faces cost).
pub(crate) fn start_daemon(root: &Path, workers: usize) -> Result<(DaemonChild, Control)> {
    let extra = std::env::var("RAED_BENCH_DAEMON_ARGS").unwrap_or_default();
    let daemon = ChildGuard::new(
        Command::new(std::env::current_exe()?)
            .args(["start", "--root"])
            .arg(root)
            .args(["--sync", "false", "--poll-us", "20", "--sampler-workers", &workers.to_string()])
            .args(extra.split_whitespace())
            .stderr(Stdio::null())
            .spawn()
            .context("cannot start the daemon")?,
        DAEMON_GRACE,
    );
    let until = Instant::now() + Duration::from_secs(30);
    loop {
        if let Ok(c) = Control::connect(root) {
            return Ok((daemon, c));
        }
        if Instant::now() > until {
            bail!("the daemon did not come up");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn call(c: &Control, r: &ControlRequest) -> Result<Value> {
    c.call(r).map_err(|e| anyhow!("{e}"))
}

/// `actors` actor processes publishing `steps` steps in all to `exp`;
/// returns (bytes, seconds of the slowest).
fn publish(root: &Path, exp: &str, steps: u64, actors: u64) -> Result<(u64, f64)> {
    let per = steps.div_ceil(actors);
    let kids: Vec<Child> = (0..actors)
        .map(|_| {
            spawn_role(&["actor".into(), root.display().to_string(), exp.into(), per.to_string()])
        })
        .collect::<Result<_>>()?;
    actors_result(kids)
}

/// Actor processes' results: the bytes they sent in all, and the seconds
/// of the slowest.
pub(crate) fn actors_result(kids: Vec<Child>) -> Result<(u64, f64)> {
    let (mut bytes, mut slowest) = (0u64, 0f64);
    for k in kids {
        let v = role_result(k)?;
        bytes += v["bytes"].as_u64().unwrap_or(0);
        slowest = slowest.max(v["seconds"].as_f64().unwrap_or(0.0));
    }
    Ok((bytes, slowest))
}

/// An archive of `steps` steps written through the daemon by 4 actors;
/// returns its id and the ingest figure (bytes, seconds).
pub(crate) fn prior(
    c: &Control,
    root: &Path,
    name: &str,
    schema: Schema,
    steps: u64,
) -> Result<(String, u64, f64)> {
    call(
        c,
        &ControlRequest::CreateExperiment(spec(
            name,
            schema,
            8192,
            Selection::default(),
            Schedule::OnlineOnly,
        )),
    )?;
    let (bytes, secs) = publish(root, name, steps, 4)?;
    let closed = call(c, &ControlRequest::CloseExperiment { name: name.into() })?;
    Ok((closed["archive"].as_str().unwrap_or_default().to_string(), bytes, secs))
}

/// A 50/50 experiment replaying archive `id`, its ring filled with `steps`.
pub(crate) fn mixed(
    c: &Control,
    root: &Path,
    name: &str,
    schema: Schema,
    id: &str,
    steps: u64,
) -> Result<()> {
    let sel = Selection {
        sources: vec![SourceSpec {
            archives: ArchiveSelector::Ids(vec![id.into()]),
            episodes: EpisodeFilter::All,
            weight: None,
        }],
    };
    call(
        c,
        &ControlRequest::CreateExperiment(spec(
            name,
            schema,
            steps,
            sel,
            Schedule::Constant { ratio: Ratio::HALF },
        )),
    )?;
    publish(root, name, steps, 4)?;
    Ok(())
}

fn learner(root: &Path, exp: &str, batches: u64, reps: usize) -> Result<Value> {
    role_result(spawn_role(&[
        "learner".into(),
        root.display().to_string(),
        exp.into(),
        batches.to_string(),
        "256".into(),
        reps.to_string(),
    ])?)
}

fn per_learner(root: &Path, exp: &str, batches: u64, reps: usize) -> Result<Value> {
    role_result(spawn_role(&[
        "learner".into(),
        root.display().to_string(),
        exp.into(),
        batches.to_string(),
        "256".into(),
        reps.to_string(),
        "per".into(),
    ])?)
}

/// Priority updates per second of a prioritized sampler over `arc` (one
/// offline source of its steps), 256 random keys per call: the daemon's
/// sum-tree cost, in process.
fn update_rate(arc: &Arc<Archive>) -> Result<f64> {
    let set = OfflineSet::resolve(
        &Selection { sources: vec![SourceSpec::all()] },
        std::slice::from_ref(arc),
    )?;
    let sel = Selectors { offline: Selector::PRIORITIZED, online: Selector::Uniform };
    let mut s = Sampler::new(
        SamplerConfig {
            batch_size: 256,
            item: ItemSpec::nstep(5, 0.99),
            schedule: Schedule::OfflineOnly,
            seed: 0,
            selectors: sel,
        },
        arc.schema(),
        Some(set),
        None,
    )?;
    let n = arc.steps();
    let mut rng = Rng::new(5);
    let calls: Vec<(Vec<i64>, Vec<f32>)> = (0..64)
        .map(|_| {
            (
                (0..256).map(|_| rng.below(n) as i64).collect(),
                (0..256).map(|_| rng.unit() as f32 + 0.01).collect(),
            )
        })
        .collect();
    let src = vec![1i32; 256];
    let mut r = Vec::new();
    for _ in 0..5 {
        let t = Instant::now();
        for _ in 0..20 {
            for (k, p) in &calls {
                s.update_priorities(&src, k, p);
            }
        }
        r.push((20 * 64 * 256) as f64 / t.elapsed().as_secs_f64());
    }
    Ok(median(&mut r))
}

/// The peers' prioritized buffers on `shape` (bench/peers/peers.py, compiled
/// in) with `$RAED_PEERS_PYTHON`; none when it is not set.
fn per_peers(shape: &str, steps: u64, batches: u64) -> Result<Vec<Value>> {
    let Some(py) = std::env::var_os("RAED_PEERS_PYTHON").filter(|p| !p.is_empty()) else {
        return Ok(Vec::new());
    };
    let mut out = Vec::new();
    for sys in ["cpprb-per", "torchrl-per"] {
        let o = Command::new(&py)
            .args([
                "-c",
                include_str!("../peers/peers.py"),
                sys,
                shape,
                "--steps",
                &steps.to_string(),
                "--batches",
                &batches.to_string(),
                "--repeats",
                "1",
            ])
            .stderr(Stdio::null())
            .output()
            .with_context(|| format!("cannot run {}", Path::new(&py).display()))?;
        let text = String::from_utf8_lossy(&o.stdout);
        match text.lines().last().and_then(|l| serde_json::from_str::<Value>(l).ok()) {
            Some(v) if o.status.success() => out.push(v),
            _ => out.push(json!({
                "workload": format!("per_{shape}"),
                "system": sys.trim_end_matches("-per"),
                "error": format!("exit {:?}: {}", o.status.code(), text.lines().last().unwrap_or("")),
            })),
        }
    }
    Ok(out)
}

pub(crate) fn rates_median(v: &Value) -> f64 {
    let mut r: Vec<f64> = v["rates"]
        .as_array()
        .map(|a| a.iter().filter_map(Value::as_f64).collect())
        .unwrap_or_default();
    if r.is_empty() {
        return 0.0;
    }
    median(&mut r)
}

/// The figures of one run, as they are measured: printed at once as JSON
/// lines with `--json`, and kept for the table printed at the end.
struct Figures {
    json: bool,
    out: Vec<Value>,
}

impl Figures {
    fn emit(&mut self, v: Value) {
        if self.json {
            println!("{v}");
        }
        self.out.push(v);
    }
}

/// The figures `--ipc-workloads` names.
const WORKLOADS: [&str; 6] = ["all", "ingest", "mixed", "latency", "per", "size"];

/// What one run measures, and where.
struct Run<'a> {
    a: &'a IpcArgs,
    root: PathBuf,
    cores: usize,
    workers: Vec<usize>,
}

impl Run<'_> {
    fn want(&self, w: &str) -> bool {
        self.a.workloads.is_empty() || self.a.workloads.iter().any(|x| x == w || x == "all")
    }
}

/// One sampled shape's experiment and what its figures need of it.
struct Shape<'a> {
    tag: &'static str,
    schema: Schema,
    id: &'a str,
    arc: &'a Arc<Archive>,
    steps: u64,
    batches: u64,
}

pub fn run(a: &IpcArgs) -> Result<ExitCode> {
    if let Some(bad) = a.workloads.iter().find(|w| !WORKLOADS.contains(&w.as_str())) {
        bail!("--ipc-workloads: unknown figure `{bad}` (known: {})", WORKLOADS.join(", "));
    }
    let root = a.dir.join(format!("raed-bench-ipc-{}", std::process::id()));
    let _cleanup = crate::ScratchDir::new(root.clone())?;
    let r = Run {
        a,
        root,
        cores: std::thread::available_parallelism().map_or(0, |n| n.get()),
        workers: if a.workers.is_empty() { vec![1] } else { a.workers.clone() },
    };
    let mut f = Figures { json: a.json, out: Vec::new() };
    let (vision_id, state_id) = priors(&r, &mut f)?;
    let archive = |id: &str| Archive::open(&raed_client::archive::archive_dir(&r.root, id));
    let varc = Arc::new(archive(&vision_id)?);
    let sarc = Arc::new(archive(&state_id)?);
    for (k, &w) in r.workers.iter().enumerate() {
        let (_d, c) = start_daemon(&r.root, w)?;
        let shapes = [
            Shape {
                tag: "vision",
                schema: pixels(),
                id: &vision_id,
                arc: &varc,
                steps: a.vision_steps,
                batches: 500,
            },
            Shape {
                tag: "state",
                schema: state(),
                id: &state_id,
                arc: &sarc,
                steps: a.state_steps,
                batches: 5000,
            },
        ];
        for shape in &shapes {
            daemon_figures(&r, &mut f, &c, shape, k, w)?;
        }
        drop(c);
    }
    let _ = raed_client::ipc::remove_runtime_of(&r.root);
    if r.want("size") {
        size_figures(&r, &mut f)?;
    }
    if !a.json {
        print_table(&f.out, r.cores);
    }
    Ok(ExitCode::SUCCESS)
}

/// The offline archives every figure samples, the vision one written by 4
/// actor processes (the ingest figure, beside a memcpy and a buffered
/// write of the same bytes): their ids.
fn priors(r: &Run, f: &mut Figures) -> Result<(String, String)> {
    let a = r.a;
    let (_d, c) = start_daemon(&r.root, *r.workers.iter().max().unwrap_or(&1))?;
    let (vid, bytes, secs) = prior(&c, &r.root, "vision-prior", pixels(), a.vision_steps)?;
    if r.want("ingest") {
        let mc = memcpy_gbps((bytes as usize).min(1 << 30));
        let disk = disk_write_gbps(&r.root, (bytes as usize).min(2 << 30))?;
        let gbps = bytes as f64 / secs / 1e9;
        f.emit(json!({"workload": "ingest_vision", "threads": 1, "actors": 4, "concurrent_sampling": false, "steps_per_s": a.vision_steps as f64 / secs, "bytes": bytes, "gbps": gbps,
                   "memcpy_gbps": mc, "ratio_to_memcpy": gbps / mc, "disk_write_gbps": disk, "ratio_to_disk_write": gbps / disk}));
    }
    let (sid, _, _) = prior(&c, &r.root, "state-prior", state(), a.state_steps)?;
    Ok((vid, sid))
}

/// The figures of one shape through a daemon of `w` sampler workers (the
/// `k`-th count of `--workers`): mixed batches, prioritized ones, the
/// state latency, and on the last count ingest while a learner samples.
fn daemon_figures(
    r: &Run,
    f: &mut Figures,
    c: &Control,
    shape: &Shape,
    k: usize,
    w: usize,
) -> Result<()> {
    let (a, root, cores) = (r.a, &r.root, r.cores);
    let Shape { tag, ref schema, id, arc, steps, batches } = *shape;
    let last = k + 1 == r.workers.len();
    let name = format!("{tag}-mixed-{w}");
    mixed(c, root, &name, schema.clone(), id, steps)?;
    let v = learner(root, &name, batches, a.repeats)?;
    let stride = schema.observations[0].stride();
    let gather = gather_gbps(arc.column(0), stride, 256, w);
    let bps = rates_median(&v);
    let gbps = bps * (2 * stride * 256) as f64 / 1e9;
    if r.want("mixed") {
        f.emit(json!({"workload": format!("{tag}_mixed"), "threads": w, "batches_per_s": bps, "gbps": gbps, "memcpy_gbps": gather, "ratio_to_memcpy": gbps / gather,
                   "memcpy": "random gather of the same blocks from the archive column on as many \
                       threads", "p50_us": v["p50_us"], "p99_us": v["p99_us"], "offline_share": v["offline_share"], "cores": cores}));
    }
    if r.want("per") {
        // The same data, prioritized on both sides, 256 updates a batch.
        let p = per_learner(root, &name, batches, a.repeats)?;
        let pbps = rates_median(&p);
        let pgbps = pbps * (2 * stride * 256) as f64 / 1e9;
        let ups = if k == 0 { Some(update_rate(arc)?) } else { None };
        let mut line = json!({"workload": format!("per_{tag}"), "system": "raed", "threads": w, "batches_per_s": pbps, "gbps": pgbps, "memcpy_gbps": gather, "ratio_to_memcpy": pgbps / gather,
               "uniform_batches_per_s": bps, "per_cost": bps / pbps, "updates_per_batch": 256, "p50_us": p["p50_us"], "p99_us": p["p99_us"], "offline_share": p["offline_share"],
               "steps_per_side": steps, "updates_per_s_inprocess": ups, "cores": cores,
               "how": "a learner process: raed BatchStream, prioritized (alpha 0.6, beta 0.4) on \
                   both sides, prefetch 4; after each batch 256 priority updates by the batch's \
                   keys (sent with the next request, applied by the daemon before it plans that \
                   batch)"});
        let peers = if last { per_peers(tag, steps, batches)? } else { Vec::new() };
        let best = peers.iter().filter_map(|v| v["batches_per_s"].as_f64()).fold(0.0, f64::max);
        if best > 0.0 {
            line["ratio_to_best_peer"] = json!(pbps / best);
        }
        f.emit(line);
        for pv in peers {
            f.emit(pv);
        }
    }
    if tag == "state" && r.want("latency") {
        let latency = |concurrent_ingest: bool, v: &Value, bps: f64, gbps: f64| {
            json!({
                "workload": "state_latency",
                "threads": w,
                "concurrent_ingest": concurrent_ingest,
                "p50_us": v["p50_us"],
                "p99_us": v["p99_us"],
                "batches_per_s": bps,
                "gbps": gbps,
                "memcpy_gbps": gather,
                "ratio_to_memcpy": gbps / gather,
            })
        };
        f.emit(latency(false, &v, bps, gbps));
        // The same while 4 actors ingest into the experiment at full speed.
        let per = (4 * steps).max(400_000);
        let actors: Vec<ChildGuard> = (0..4)
            .map(|_| {
                spawn_role(&[
                    "actor".into(),
                    root.display().to_string(),
                    name.clone(),
                    per.to_string(),
                ])
                .map(|c| ChildGuard::new(c, Duration::ZERO))
            })
            .collect::<Result<_>>()?;
        std::thread::sleep(Duration::from_millis(300));
        let v = learner(root, &name, batches, a.repeats)?;
        drop(actors);
        let bps = rates_median(&v);
        let gbps = bps * (2 * stride * 256) as f64 / 1e9;
        f.emit(latency(true, &v, bps, gbps));
    }
    if tag == "vision" && last && r.want("ingest") {
        // Ingest while a learner samples the same experiment.
        let load = ChildGuard::new(
            spawn_role(&["sampler".into(), root.display().to_string(), name.clone()])?,
            Duration::ZERO,
        );
        std::thread::sleep(Duration::from_millis(300));
        let (bytes, secs) = publish(root, &name, a.vision_steps, 4)?;
        drop(load);
        let mc = memcpy_gbps((bytes as usize).min(1 << 30));
        let gbps = bytes as f64 / secs / 1e9;
        f.emit(json!({
            "workload": "ingest_vision",
            "threads": w,
            "actors": 4,
            "concurrent_sampling": true,
            "steps_per_s": a.vision_steps as f64 / secs,
            "bytes": bytes,
            "gbps": gbps,
            "memcpy_gbps": mc,
            "ratio_to_memcpy": gbps / mc,
        }));
    }
    call(c, &ControlRequest::CloseExperiment { name })?;
    Ok(())
}

/// Sampling speed against stored offline steps, in process, at each of
/// `--sizes`.
fn size_figures(r: &Run, f: &mut Figures) -> Result<()> {
    for &steps in &r.a.sizes {
        let dirp = r.root.join(format!("size-{steps}"));
        let mut w = ArchiveWriter::create(
            &dirp,
            ExperimentInfo { name: "size".into(), ..ExperimentInfo::default() },
            state(),
            WriterOptions::new(false),
        )?;
        let len = 1000usize;
        let obs: Vec<u8> = (0..len * 96).map(|i| (i % 251) as u8).collect();
        let act = vec![0u8; len * 24];
        let rew: Vec<u8> = (0..len).flat_map(|_| 0.5f32.to_le_bytes()).collect();
        let disc: Vec<u8> = (0..len).flat_map(|_| 1.0f32.to_le_bytes()).collect();
        for _ in 0..steps.div_ceil(len as u64) {
            w.append_episode_with_end(&[&obs, &act, &rew, &disc], len, EpisodeEnd::Truncated, 0)?;
        }
        let d = w.dir().to_path_buf();
        w.seal()?;
        let arc = Arc::new(Archive::open(&d)?);
        let set = OfflineSet::resolve(
            &Selection { sources: vec![SourceSpec::all()] },
            std::slice::from_ref(&arc),
        )?;
        let mut s = Sampler::new(
            SamplerConfig {
                batch_size: 256,
                item: ItemSpec::nstep(5, 0.99),
                schedule: Schedule::OfflineOnly,
                seed: 0,
                selectors: Default::default(),
            },
            &state(),
            Some(set),
            None,
        )?;
        let mut buf = BatchBuf::for_layout(s.layout());
        let mut rates = Vec::new();
        for _ in 0..r.a.repeats.max(3) {
            let t = Instant::now();
            for _ in 0..500 {
                s.sample(&mut buf)?;
            }
            rates.push(500.0 / t.elapsed().as_secs_f64());
        }
        let bps = median(&mut rates);
        let gather = gather_gbps(arc.column(0), 96, 256, 1);
        let gbps = bps * (2 * 96 * 256) as f64 / 1e9;
        f.emit(json!({
            "workload": "sampling_by_size",
            "threads": 1,
            "stored_steps": steps,
            "batches_per_s": bps,
            "ns_per_item": 1e9 / (bps * 256.0),
            "gbps": gbps,
            "memcpy_gbps": gather,
            "ratio_to_memcpy": gbps / gather,
        }));
        drop(s);
        let _ = std::fs::remove_dir_all(&dirp);
    }
    Ok(())
}

/// The figures as a table, for a reader (without `--json`).
fn print_table(out: &[Value], cores: usize) {
    println!("raed bench --ipc: the daemon with real actor and learner processes ({cores} cores)");
    for v in out {
        let f = |k: &str| v[k].as_f64().unwrap_or(f64::NAN);
        match v["workload"].as_str().unwrap_or("") {
            "ingest_vision" => println!(
                "ingest_vision (4 actors, u8[84,84,3]{}): {:.0} steps/s, {:.2} GB/s into ring and \
                    archive; memcpy {:.2} GB/s ({:.0}%){}",
                if v["concurrent_sampling"] == true { ", a learner sampling" } else { "" },
                f("steps_per_s"),
                f("gbps"),
                f("memcpy_gbps"),
                100.0 * f("ratio_to_memcpy"),
                if v["disk_write_gbps"].is_f64() {
                    format!(
                        "; buffered write of the same bytes \
                    {:.2} GB/s ({:.0}%)",
                        f("disk_write_gbps"),
                        100.0 * f("ratio_to_disk_write")
                    )
                } else {
                    String::new()
                }
            ),
            "state_latency" => println!(
                "state_latency ({} workers, ingest {}): p50 {:.0} us, p99 \
                {:.0} us at {:.0} batches/s",
                v["threads"],
                v["concurrent_ingest"],
                f("p50_us"),
                f("p99_us"),
                f("batches_per_s")
            ),
            "sampling_by_size" => println!(
                "sampling_by_size ({} steps): {:.0} batches/s, {:.0} ns \
                per item",
                v["stored_steps"],
                f("batches_per_s"),
                f("ns_per_item")
            ),
            w if w.starts_with("per_") && v["system"] != "raed" => println!(
                "{w} {}: {}",
                v["system"].as_str().unwrap_or("?"),
                match v["error"].as_str() {
                    Some(e) => format!("failed: {e}"),
                    None => format!(
                        "{:.0} batches/s (sample + 256 updates), updates alone {:.0}/s",
                        f("batches_per_s"),
                        f("updates_per_s")
                    ),
                }
            ),
            w if w.starts_with("per_") => println!(
                "{w} raed ({} workers): {:.0} batches/s with 256 updates each; uniform {:.0} (PER \
                    costs {:.2}x); {:.2} GB/s, gather {:.2} GB/s ({:.0}%){}{}",
                v["threads"],
                f("batches_per_s"),
                f("uniform_batches_per_s"),
                f("per_cost"),
                f("gbps"),
                f("memcpy_gbps"),
                100.0 * f("ratio_to_memcpy"),
                v["updates_per_s_inprocess"]
                    .as_f64()
                    .map_or(String::new(), |u| format!("; sum-tree updates {u:.0}/s in process")),
                v["ratio_to_best_peer"]
                    .as_f64()
                    .map_or(String::new(), |r| format!("; {r:.2}x the faster peer"))
            ),
            w => println!(
                "{w} ({} workers): {:.0} batches/s, {:.2} GB/s; random gather on as many \
                threads {:.2} GB/s ({:.0}%)",
                v["threads"],
                f("batches_per_s"),
                f("gbps"),
                f("memcpy_gbps"),
                100.0 * f("ratio_to_memcpy")
            ),
        }
    }
}
