//! `raed bench --peers`: raed's side of the peer benchmark
//! (`bench/peers/run.sh`, which runs TorchRL, cpprb, Stable-Baselines3 and
//! Reverb on the same workloads and writes `docs/BENCHMARKS.md`).
//!
//! Per shape (state `f32[24]`, vision `u8[84,84,3]`; action `f32[6]`) and
//! repetition, on a fresh daemon:
//! - an offline archive of as many steps as are inserted, pre-filled in
//!   process (not timed);
//! - insert: 4 actor processes publish `--peer-*-steps` steps (1000-step
//!   episodes) through `ActorWriter` into a 50/50 experiment (ring and
//!   archive); wall time from spawning them until every `close` returned;
//! - sample: one learner process receives mixed 1/2 5-step batches of 256
//!   through `BatchStream` (timed over a fixed number of batches);
//! - memory: RSS of the daemon, the actors (peak) and the learner (peak),
//!   bytes on disk under the root, bytes in /dev/shm;
//! - the memcpy references of the same bytes: sequential for the inserted
//!   bytes, a random gather of a batch's bytes from the mapped archive.
//!
//! And the open time of a sealed `--open-steps` state archive: a fresh
//! process opens every archive of the root, resolves the selection, builds
//! the sampler and samples the first batch.
//!
//! Every result is one JSON line on stdout. Bytes are counted as what a
//! step and a batch carry logically: a step is observation, action, reward
//! and discount; a batch item is observation, bootstrap observation,
//! action, N-step return and discount. The peers use the same counts.

use anyhow::{anyhow, bail, Result};
use raed_client::archive::{Archive, ArchiveWriter, EpisodeEnd, ExperimentInfo, WriterOptions};
use raed_client::batch::{BatchBuf, ItemSpec};
use raed_client::ipc::actor::ActorWriter;
use raed_client::ipc::control::{Control, ControlRequest, ExperimentSpec, RateLimits, StreamSpec};
use raed_client::ipc::learner::BatchStream;
use raed_client::mix::{Ratio, Schedule};
use raed_client::rng::Rng;
use raed_client::sampler::{Sampler, SamplerConfig};
use raed_client::schema::{DType, Field, Schema};
use raed_client::select::{ArchiveSelector, EpisodeFilter, OfflineSet, Selection, SourceSpec};
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::process::{Child, ExitCode};
use std::time::{Duration, Instant};

const EPISODE: usize = 1000;
const B: usize = 256;
const PRODUCERS: usize = 4;

pub struct PeerArgs {
    pub dir: PathBuf,
    pub state_steps: u64,
    pub vision_steps: u64,
    pub state_batches: u64,
    pub vision_batches: u64,
    pub open_steps: u64,
    pub repeats: usize,
    /// Which of `state`, `vision`, `open` to run.
    pub workloads: Vec<String>,
    /// The daemon's sampler workers.
    pub workers: usize,
    /// The repetition number of the first result.
    pub first_rep: usize,
    /// With `$RAED_PYTHON`: Python/Rust learner rounds per repetition.
    pub python_rounds: usize,
}

fn schema(shape: &str) -> Schema {
    let obs = if shape == "vision" {
        Field::new("obs", DType::U8, &[84, 84, 3])
    } else {
        Field::new("obs", DType::F32, &[24])
    };
    Schema::new(vec![obs], (DType::F32, &[6])).expect("valid")
}

/// Logical bytes of one step (observation, action, reward, discount).
fn step_bytes(s: &Schema) -> usize {
    s.observations[0].stride() + 24 + 4 + 4
}
/// Logical bytes of one batch item (obs, bootstrap obs, action, return, discount).
fn item_bytes(s: &Schema) -> usize {
    2 * s.observations[0].stride() + 24 + 4 + 4
}

/// A field of /proc/PID/status in bytes (`VmRSS`, `VmHWM`).
pub fn proc_kb(pid: u32, key: &str) -> u64 {
    let text = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    text.lines()
        .find(|l| l.starts_with(key))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse::<u64>().ok())
        .unwrap_or(0)
        * 1024
}

/// Bytes allocated on disk under `p`.
fn du(p: &Path) -> u64 {
    use std::os::unix::fs::MetadataExt;
    let mut n = 0;
    if let Ok(rd) = std::fs::read_dir(p) {
        for e in rd.flatten() {
            if let Ok(m) = e.metadata() {
                n += if m.is_dir() { du(&e.path()) } else { m.blocks() * 512 };
            }
        }
    }
    n
}

/// Bytes used in /dev/shm (statvfs).
fn shm_used() -> u64 {
    // SAFETY: statvfs is plain C data (integers): all zeros is a valid value.
    let mut s: libc::statvfs = unsafe { std::mem::zeroed() };
    // SAFETY: a valid C string and an out-parameter of the right type.
    if unsafe { libc::statvfs(c"/dev/shm".as_ptr(), &mut s) } != 0 {
        return 0;
    }
    (s.f_blocks - s.f_bfree) * s.f_frsize
}

fn median(v: &[f64]) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// Random-gather memcpy of a batch's bytes from the mapped archive: per item
/// the observation at t and t+5, action, reward and discount at t (GB/s).
pub fn gather_gbps(a: &Archive, b: usize) -> f64 {
    let cols: Vec<(&[u8], usize)> =
        (0..4).map(|i| (a.column(i), a.schema().columns()[i].stride())).collect();
    let steps = a.steps() - 5;
    let per_item: usize = cols[0].1 * 2 + cols[1..].iter().map(|c| c.1).sum::<usize>();
    let mut out = vec![0u8; b * per_item];
    let mut rng = Rng::new(3);
    let reps = (64 << 20) / out.len() + 1;
    let r: Vec<f64> = (0..5)
        .map(|_| {
            let t = Instant::now();
            for _ in 0..reps {
                let mut o = 0;
                for _ in 0..b {
                    let s = rng.below(steps) as usize;
                    for (k, (col, st)) in cols.iter().enumerate() {
                        let mut put = |s: usize| {
                            out[o..o + st].copy_from_slice(&col[s * st..(s + 1) * st]);
                            o += st;
                        };
                        put(s);
                        if k == 0 {
                            put(s + 5);
                        }
                    }
                }
                std::hint::black_box(&out);
            }
            (reps * out.len()) as f64 / t.elapsed().as_secs_f64() / 1e9
        })
        .collect();
    median(&r)
}

/// Writes a sealed archive of `steps` steps (1000-step episodes) under `root`.
fn write_archive(root: &Path, name: &str, schema: &Schema, steps: u64) -> Result<String> {
    let mut w = ArchiveWriter::create(
        root,
        ExperimentInfo { name: name.into(), ..ExperimentInfo::default() },
        schema.clone(),
        WriterOptions::new(false),
    )?;
    let mut rng = Rng::new(11);
    let stride = schema.observations[0].stride();
    let obs: Vec<u8> = if schema.observations[0].dtype == DType::F32 {
        (0..EPISODE * 24).flat_map(|_| (rng.unit() as f32).to_le_bytes()).collect()
    } else {
        (0..EPISODE * stride).map(|_| rng.next_u64() as u8).collect()
    };
    let act: Vec<u8> = (0..EPISODE * 6).flat_map(|_| (rng.unit() as f32).to_le_bytes()).collect();
    let rew: Vec<u8> = (0..EPISODE).flat_map(|_| 0.5f32.to_le_bytes()).collect();
    let disc: Vec<u8> = (0..EPISODE).flat_map(|_| 1.0f32.to_le_bytes()).collect();
    let mut left = steps as usize;
    while left > 0 {
        let n = left.min(EPISODE);
        w.append_episode_with_end(
            &[&obs[..n * stride], &act[..n * 24], &rew[..n * 4], &disc[..n * 4]],
            n,
            EpisodeEnd::Truncated,
            0,
        )?;
        left -= n;
    }
    let id = w.dir().file_name().and_then(|x| x.to_str()).unwrap_or_default().to_string();
    w.seal()?;
    Ok(id)
}

use crate::benchipc::{memcpy_gbps, role_result, spawn_role, start_daemon};

/// The worker roles of [`role`].
pub(crate) const ROLES: &[&str] = &["peer-actor", "peer-learner", "peer-open"];

/// The hidden roles: `peer-actor ROOT EXP STEPS`, `peer-learner ROOT EXP
/// BATCHES`, `peer-open ROOT`.
pub fn role(args: &[String]) -> Result<ExitCode> {
    let root = PathBuf::from(args.get(1).ok_or_else(|| anyhow!("role ROOT ..."))?);
    match args[0].as_str() {
        "peer-actor" | "peer-learner" => {
            let exp = args.get(2).ok_or_else(|| anyhow!("role ROOT EXP N"))?;
            let n: u64 = args.get(3).and_then(|a| a.parse().ok()).unwrap_or(1000);
            let control = Control::connect(&root).map_err(|e| anyhow!("{e}"))?;
            if args[0] == "peer-actor" {
                let mut w = ActorWriter::connect(&control, exp).map_err(|e| anyhow!("{e}"))?;
                drop(control);
                let sch = w.schema().clone();
                let mut rng = Rng::new(std::process::id() as u64);
                // One episode's worth of distinct observations, cycled.
                let stride = sch.observations[0].stride();
                let obs: Vec<u8> = if sch.observations[0].dtype == DType::F32 {
                    (0..EPISODE * 24).flat_map(|_| (rng.unit() as f32).to_le_bytes()).collect()
                } else {
                    (0..EPISODE * stride).map(|_| rng.next_u64() as u8).collect()
                };
                let act: Vec<u8> = (0..6).flat_map(|_| (rng.unit() as f32).to_le_bytes()).collect();
                let (rew, disc) = (0.5f32.to_le_bytes(), 1.0f32.to_le_bytes());
                let t = Instant::now();
                for s in 0..n as usize {
                    let k = s % EPISODE;
                    w.append_step(&[&obs[k * stride..(k + 1) * stride], &act, &rew, &disc])
                        .map_err(|e| anyhow!("{e}"))?;
                    if (s + 1) % EPISODE == 0 || s + 1 == n as usize {
                        w.end_episode(EpisodeEnd::Truncated).map_err(|e| anyhow!("{e}"))?;
                    }
                }
                w.close().map_err(|e| anyhow!("{e}"))?;
                println!(
                    "{}",
                    json!({
                        "steps": n,
                        "seconds": t.elapsed().as_secs_f64(),
                        "hwm": proc_kb(std::process::id(), "VmHWM"),
                    })
                );
            } else {
                let spec = StreamSpec {
                    experiment: exp.clone(),
                    sampler: SamplerConfig {
                        batch_size: B,
                        item: ItemSpec::nstep(5, 0.99),
                        seed: 1,
                        ..SamplerConfig::default()
                    },
                    prefetch: 4,
                    priorities: None,
                    held: None,
                };
                let mut s = BatchStream::open(&control, spec, Duration::from_secs(60))
                    .map_err(|e| anyhow!("{e}"))?;
                for _ in 0..10 {
                    s.next().map_err(|e| anyhow!("{e}"))?;
                }
                let (mut offline, mut sum) = (0u64, 0f64);
                let t = Instant::now();
                for _ in 0..n {
                    let got = s.next().map_err(|e| anyhow!("{e}"))?;
                    offline += u64::from(got.offline);
                    // Touch what a learner reads: returns and discounts.
                    let b = got.batch().map_err(|e| anyhow!("{e}"))?;
                    sum += b.array::<f32>("reward").map_err(|e| anyhow!("{e}"))?.0[0] as f64
                        + b.array::<f32>("discount").map_err(|e| anyhow!("{e}"))?.0[B - 1] as f64;
                }
                let secs = t.elapsed().as_secs_f64();
                std::hint::black_box(sum);
                println!(
                    "{}",
                    json!({
                        "batches": n,
                        "seconds": secs,
                        "offline_share": offline as f64 / (n * B as u64) as f64,
                        "hwm": proc_kb(std::process::id(), "VmHWM"),
                    })
                );
            }
        }
        "peer-open" => {
            let t = Instant::now();
            let (all, _bad) = raed_client::archive::open_all(&root)?;
            let set = OfflineSet::resolve(&Selection { sources: vec![SourceSpec::all()] }, &all)?;
            let sch = all.first().ok_or_else(|| anyhow!("no archive"))?.schema().clone();
            let mut s = Sampler::new(
                SamplerConfig {
                    batch_size: B,
                    item: ItemSpec::nstep(5, 0.99),
                    schedule: Schedule::OfflineOnly,
                    seed: 0,
                    selectors: Default::default(),
                },
                &sch,
                Some(set),
                None,
            )?;
            let mut buf = BatchBuf::for_layout(s.layout());
            let b = s.sample(&mut buf)?;
            std::hint::black_box(b.array::<f32>("reward")?.0[0]);
            let secs = t.elapsed().as_secs_f64();
            println!(
                "{}",
                json!({
                    "seconds": secs,
                    "steps": all.iter().map(|a| a.steps()).sum::<u64>(),
                    "hwm": proc_kb(std::process::id(), "VmHWM"),
                })
            );
        }
        other => bail!("unknown role {other}"),
    }
    Ok(ExitCode::SUCCESS)
}

fn exp_spec(name: &str, schema: Schema, ring: u64, offline_id: &str) -> ExperimentSpec {
    ExperimentSpec {
        name: name.into(),
        task: "bench".into(),
        algorithm: "none".into(),
        seed: 0,
        tags: vec!["bench".into()],
        schema,
        ring_capacity: ring,
        selection: Selection {
            sources: vec![SourceSpec {
                archives: ArchiveSelector::Ids(vec![offline_id.into()]),
                episodes: EpisodeFilter::All,
                weight: None,
            }],
        },
        schedule: Schedule::Constant { ratio: Ratio::HALF },
        rate: RateLimits::default(),
        chunk_steps: 32,
        model_edits: Vec::new(),
        action_repeat: 1,
    }
}

fn shape_run(a: &PeerArgs, shape: &str) -> Result<Vec<Value>> {
    let sch = schema(shape);
    let (steps, batches) = if shape == "vision" {
        (a.vision_steps, a.vision_batches)
    } else {
        (a.state_steps, a.state_batches)
    };
    let root = a.dir.join(format!("raed-peers-{shape}-{}", std::process::id()));
    let _g = crate::ScratchDir::new(root.clone())?;
    let offline_id = write_archive(&root, "offline", &sch, steps)?;
    let offline = Archive::open(&raed_client::archive::archive_dir(&root, &offline_id))?;
    let ingest_bytes = steps as usize * step_bytes(&sch);
    let batch_bytes = B * item_bytes(&sch);
    let mut out = Vec::new();
    for rep in a.first_rep..a.first_rep + a.repeats {
        let shm0 = shm_used();
        let (daemon, c) = start_daemon(&root, a.workers)?;
        let name = format!("online-{rep}");
        let created = c
            .call(&ControlRequest::CreateExperiment(exp_spec(
                &name,
                sch.clone(),
                steps.max(8192),
                &offline_id,
            )))
            .map_err(|e| anyhow!("{e}"))?;
        let per = steps / PRODUCERS as u64;
        let t = Instant::now();
        let actors: Vec<Child> = (0..PRODUCERS)
            .map(|_| {
                spawn_role(&[
                    "peer-actor".into(),
                    root.display().to_string(),
                    name.clone(),
                    per.to_string(),
                ])
            })
            .collect::<Result<_>>()?;
        let mut actor_hwm = 0;
        for ac in actors {
            actor_hwm += role_result(ac)?["hwm"].as_u64().unwrap_or(0);
        }
        let insert_s = t.elapsed().as_secs_f64();
        let daemon_after_insert = proc_kb(daemon.child.id(), "VmRSS");
        let v = role_result(spawn_role(&[
            "peer-learner".into(),
            root.display().to_string(),
            name.clone(),
            batches.to_string(),
        ])?)?;
        let sample_s = v["seconds"].as_f64().unwrap_or(f64::INFINITY);
        // Rounds of the Python learner (holding each batch while it asks for
        // the next, as `for b in stream` does; then releasing it first, as
        // the Rust learner does), then the Rust learner once more: the
        // runs of a round meet the same warm page cache and daemon, so they
        // compare (the first Rust run is the raed row).
        let mut rounds = Vec::new();
        for _ in 0..a.python_rounds.max(1) {
            let Some(hold) = python_learner(&root, &name, batches, "hold")? else { break };
            let release = python_learner(&root, &name, batches, "release")?.unwrap_or(Value::Null);
            let v = role_result(spawn_role(&[
                "peer-learner".into(),
                root.display().to_string(),
                name.clone(),
                batches.to_string(),
            ])?)?;
            rounds.push((
                hold,
                release,
                batches as f64 / v["seconds"].as_f64().unwrap_or(f64::INFINITY),
            ));
        }
        let inproc = inprocess_bps(
            &root,
            &offline_id,
            created["ring"].as_str().unwrap_or_default(),
            &sch,
            batches,
        )?;
        let daemon_rss = proc_kb(daemon.child.id(), "VmRSS").max(daemon_after_insert);
        let shm = shm_used().saturating_sub(shm0);
        let disk = du(&root.join("archives"));
        let insert_ref = memcpy_gbps(ingest_bytes);
        let sample_ref = gather_gbps(&offline, B);
        let bps = batches as f64 / sample_s;
        out.push(json!({
            "system": "raed", "shape": shape, "rep": rep, "sampler_workers": a.workers,
            "insert_steps": per * PRODUCERS as u64, "insert_s": insert_s, "insert_steps_per_s": (per * PRODUCERS as u64) as f64 / insert_s,
            "insert_gbps": ingest_bytes as f64 / insert_s / 1e9, "insert_memcpy_gbps": insert_ref,
            "batches": batches, "batches_per_s": bps, "sample_gbps": bps * batch_bytes as f64 / 1e9, "sample_memcpy_gbps": sample_ref,
            "offline_share": v["offline_share"],
            "rss_bytes": daemon_rss + actor_hwm + v["hwm"].as_u64().unwrap_or(0),
            "rss_detail": {"daemon": daemon_rss, "actors_peak": actor_hwm, "learner_peak": v["hwm"]},
            "disk_bytes": disk, "shm_bytes": shm, "ring": created["ring"],
            "step_bytes": step_bytes(&sch), "item_bytes": item_bytes(&sch),
            "producers": "4 actor processes (ActorWriter, iceoryx2 zero-copy chunks of 32 steps) \
                -> daemon",
            "consumer": "1 learner process (BatchStream, prefetch 4; batch read in place in shared \
                memory)",
        }));
        out.push(json!({
            "system": "raed-lib", "shape": shape, "rep": rep, "batches": batches, "batches_per_s": inproc,
            "how": "raed_client's Sampler in the consumer's own process over the mapped offline \
                archive and the daemon's ring (RingReader), no daemon round trip; the same 50/50 \
                5-step batches",
        }));
        for (round, (p, r, rbps)) in rounds.into_iter().enumerate() {
            let bps_of =
                |v: &Value| batches as f64 / v["seconds"].as_f64().unwrap_or(f64::INFINITY);
            let (pbps, release_bps) = (bps_of(&p), bps_of(&r));
            out.push(json!({
                "system": "raed-python", "shape": shape, "rep": rep, "round": round, "batches": batches, "batches_per_s": pbps,
                "offline_share": p["offline_share"], "layer_us": p["layer_us"], "arrays": p["arrays"],
                "overhead_us": (1.0 / pbps - 1.0 / rbps) * 1e6, "rust_batches_per_s": rbps, "learner_peak": p["hwm"],
                "release_batches_per_s": release_bps, "release_overhead_us": (1.0 / release_bps - 1.0 / rbps) * 1e6,
                "how": "rounds of a Python learner process (the `raed` package: raed.Stream, \
                    prefetch 4) on the same experiment after the Rust learner: holding each batch \
                    while it receives the next (`for b in stream`), then releasing each before the \
                    next (`del b`, as the Rust learner's loop does), then the Rust learner again \
                    (the comparison: same warm state); each batch a raed.Batch whose arrays are \
                    numpy views of the shared memory",
            }));
        }
        c.call(&ControlRequest::CloseExperiment { name: name.clone() })
            .map_err(|e| anyhow!("{e}"))?;
        drop(c);
        drop(daemon);
        let _ = raed_client::ipc::remove_runtime_of(&root);
        let id = created["archive"].as_str().unwrap_or_default();
        if !id.is_empty() {
            let _ = std::fs::remove_dir_all(raed_client::archive::archive_dir(&root, id));
        }
    }
    Ok(out)
}

/// The Python learner (bench/peers/raed_python.py, compiled in) with the
/// interpreter `$RAED_PYTHON` (one that imports `raed`: .deps/venv/bin/python
/// after scripts/setup.sh); None when it is not set.
fn python_learner(root: &Path, exp: &str, batches: u64, mode: &str) -> Result<Option<Value>> {
    let Some(python) = std::env::var_os("RAED_PYTHON").filter(|p| !p.is_empty()) else {
        return Ok(None);
    };
    let child = std::process::Command::new(&python)
        .args(["-c", include_str!("../peers/raed_python.py")])
        .arg(root)
        .arg(exp)
        .arg(batches.to_string())
        .arg(mode)
        .stdout(std::process::Stdio::piped())
        .spawn()
        .map_err(|e| anyhow!("RAED_PYTHON={}: {e}", python.to_string_lossy()))?;
    role_result(child).map(Some)
}

/// The same mixed batches sampled in this process (the library path):
/// offline archive mapped, the daemon's ring read in place; batches/s.
fn inprocess_bps(
    root: &Path,
    offline_id: &str,
    ring: &str,
    sch: &Schema,
    batches: u64,
) -> Result<f64> {
    let a =
        std::sync::Arc::new(Archive::open(&raed_client::archive::archive_dir(root, offline_id))?);
    let set = OfflineSet::resolve(&Selection { sources: vec![SourceSpec::all()] }, &[a])?;
    let cfg = SamplerConfig {
        batch_size: B,
        item: ItemSpec::nstep(5, 0.99),
        schedule: Schedule::Constant { ratio: Ratio::HALF },
        seed: 2,
        selectors: Default::default(),
    };
    let mut s = Sampler::new(
        cfg,
        sch,
        Some(set),
        Some(raed_client::ring::RingReader::open(Path::new(ring))?),
    )?;
    let mut buf = BatchBuf::for_layout(s.layout());
    for _ in 0..10 {
        s.sample(&mut buf)?;
    }
    let t = Instant::now();
    for _ in 0..batches {
        std::hint::black_box(s.sample(&mut buf)?.array::<f32>("reward")?.0[0]);
    }
    Ok(batches as f64 / t.elapsed().as_secs_f64())
}

fn open_run(a: &PeerArgs) -> Result<Vec<Value>> {
    let root = a.dir.join(format!("raed-peers-open-{}", std::process::id()));
    let _g = crate::ScratchDir::new(root.clone())?;
    let t = Instant::now();
    write_archive(&root, "big", &schema("state"), a.open_steps)?;
    let write_s = t.elapsed().as_secs_f64();
    let disk = du(&root.join("archives"));
    let mut out = Vec::new();
    for rep in a.first_rep..a.first_rep + a.repeats {
        let v = role_result(spawn_role(&["peer-open".into(), root.display().to_string()])?)?;
        out.push(json!({"system": "raed", "shape": "open", "rep": rep, "steps": v["steps"], "open_first_batch_s": v["seconds"], "rss_bytes": v["hwm"], "disk_bytes": disk, "prepare_s": write_s,
            "how": "fresh process: open every archive of the root (mmap), resolve the selection, \
                build the sampler, sample one 5-step batch of 256"}));
    }
    Ok(out)
}

pub fn run(a: &PeerArgs) -> Result<ExitCode> {
    std::fs::create_dir_all(&a.dir)?;
    for w in &a.workloads {
        if !["state", "vision", "open"].contains(&w.as_str()) {
            bail!("--peer-workloads: `{w}` is not one of state, vision, open");
        }
    }
    for shape in ["state", "vision"] {
        if a.workloads.iter().any(|w| w == shape) {
            for v in shape_run(a, shape)? {
                println!("{v}");
            }
        }
    }
    if a.workloads.iter().any(|w| w == "open") {
        for v in open_run(a)? {
            println!("{v}");
        }
    }
    Ok(ExitCode::SUCCESS)
}
