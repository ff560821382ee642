//! `raed bench --ipc`: the daemon with real processes. It starts `raed
//! start` on a temporary root and measures, each beside this machine's
//! memcpy of the same bytes in the same run:
//! - ingest from 4 actor processes of `u8[84,84,3]` steps into ring and
//!   archive (GB/s);
//! - mixed 50/50 5-step batches of `u8[84,84,3]` and of `f32[24]` to one
//!   learner process (batches/s, GB/s, p50/p99 latency of a prefetched
//!   batch);
//! - in-process sampling from 1e5 and `--big-steps` stored offline steps
//!   (it must not fall with size).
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
use raed_client::rng::Rng;
use raed_client::sampler::{Sampler, SamplerConfig};
use raed_client::schema::{DType, Field, Schema};
use raed_client::select::{ArchiveSelector, EpisodeFilter, OfflineSet, Selection, SourceSpec};
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitCode, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

fn pixels() -> Schema {
    Schema::new(vec![Field::new("camera", DType::U8, &[84, 84, 3])], (DType::F32, &[6])).expect("valid")
}
fn state() -> Schema {
    Schema::new(vec![Field::new("proprio", DType::F32, &[24])], (DType::F32, &[6])).expect("valid")
}

fn median(v: &mut [f64]) -> f64 {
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

/// Random-gather memcpy of `2·b` steps of `stride` bytes from `col` (GB/s).
fn gather_gbps(col: &[u8], stride: usize, b: usize) -> f64 {
    let steps = (col.len() / stride) as u64;
    let mut out = vec![0u8; 2 * b * stride];
    let mut rng = Rng::new(3);
    let mut r = Vec::new();
    for _ in 0..5 {
        let t = Instant::now();
        for _ in 0..20 {
            for i in 0..2 * b {
                let s = rng.below(steps) as usize;
                out[i * stride..(i + 1) * stride].copy_from_slice(&col[s * stride..(s + 1) * stride]);
            }
            std::hint::black_box(&out);
        }
        r.push((20 * out.len()) as f64 / t.elapsed().as_secs_f64() / 1e9);
    }
    median(&mut r)
}

pub(crate) fn spawn_role(args: &[String]) -> Result<Child> {
    Ok(Command::new(std::env::current_exe()?).arg("bench-role").args(args).stdout(Stdio::piped()).stderr(Stdio::inherit()).spawn()?)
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

fn spec(name: &str, schema: Schema, ring: u64, selection: Selection, schedule: Schedule) -> ExperimentSpec {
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
    }
}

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
                    _ if f.dtype == DType::F32 => (0..f.elements()).flat_map(|_| (rng.unit() as f32).to_le_bytes()).collect(),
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
            println!("{}", json!({ "steps": n, "bytes": n as usize * schema.step_bytes(), "seconds": secs }));
        }
        "learner" => {
            let b: usize = args.get(4).and_then(|a| a.parse().ok()).unwrap_or(256);
            let spec = StreamSpec { experiment: exp.clone(), sampler: SamplerConfig { batch_size: b, item: ItemSpec::nstep(5, 0.99), seed: 1, ..SamplerConfig::default() }, prefetch: 4 };
            let mut s = BatchStream::open(&control, spec, Duration::from_secs(60)).map_err(|e| anyhow!("{e}"))?;
            for _ in 0..10 {
                s.next().map_err(|e| anyhow!("{e}"))?;
            }
            let mut lat = Vec::with_capacity(n as usize);
            let t = Instant::now();
            let mut offline = 0u64;
            for _ in 0..n {
                let t1 = Instant::now();
                let got = s.next().map_err(|e| anyhow!("{e}"))?;
                lat.push(t1.elapsed().as_secs_f64() * 1e6);
                offline += u64::from(got.offline);
                std::hint::black_box(got.batch().map_err(|e| anyhow!("{e}"))?.bytes("reward").map_err(|e| anyhow!("{e}"))?[0]);
            }
            let secs = t.elapsed().as_secs_f64();
            lat.sort_by(|a, b| a.total_cmp(b));
            println!(
                "{}",
                json!({ "batches": n, "seconds": secs, "p50_us": lat[lat.len() / 2], "p99_us": lat[(lat.len() * 99 / 100).min(lat.len() - 1)], "offline_share": offline as f64 / (n as f64 * b as f64) })
            );
        }
        other => bail!("unknown role {other}"),
    }
    Ok(ExitCode::SUCCESS)
}

struct DaemonChild(Child);
impl Drop for DaemonChild {
    fn drop(&mut self) {
        // SAFETY: signalling our own child.
        unsafe { libc::kill(self.0.id() as i32, libc::SIGTERM) };
        let _ = self.0.wait();
    }
}

/// One workload: an archive of `offline_steps` (written by actors through
/// the daemon), then a 50/50 experiment whose ring an actor fills, then a
/// learner process timing `batches` batches.
fn batches_through_daemon(c: &Control, root: &Path, tag: &str, schema: Schema, offline_steps: u64, batches: u64, b: usize) -> Result<(Value, f64, usize)> {
    c.call(&ControlRequest::CreateExperiment(spec(&format!("{tag}-prior"), schema.clone(), 4096, Selection::default(), Schedule::OnlineOnly))).map_err(|e| anyhow!("{e}"))?;
    role_result(spawn_role(&["actor".into(), root.display().to_string(), format!("{tag}-prior"), offline_steps.to_string()])?)?;
    let closed = c.call(&ControlRequest::CloseExperiment { name: format!("{tag}-prior") }).map_err(|e| anyhow!("{e}"))?;
    let id = closed["archive"].as_str().unwrap_or_default().to_string();
    let sel = Selection { sources: vec![SourceSpec { archives: ArchiveSelector::Ids(vec![id.clone()]), episodes: EpisodeFilter::All, weight: None }] };
    let name = format!("{tag}-mixed");
    c.call(&ControlRequest::CreateExperiment(spec(&name, schema.clone(), 8192, sel, Schedule::Constant { ratio: Ratio::HALF }))).map_err(|e| anyhow!("{e}"))?;
    role_result(spawn_role(&["actor".into(), root.display().to_string(), name.clone(), "4000".into()])?)?;
    let v = role_result(spawn_role(&["learner".into(), root.display().to_string(), name.clone(), batches.to_string(), b.to_string()])?)?;
    c.call(&ControlRequest::CloseExperiment { name }).map_err(|e| anyhow!("{e}"))?;
    let a = Archive::open(&raed_client::archive::archive_dir(root, &id))?;
    let stride = schema.observations[0].stride();
    Ok((v, gather_gbps(a.column(0), stride, b), stride))
}

pub fn run(dir: &Path, big_steps: u64, ingest_steps: u64, json_out: bool) -> Result<ExitCode> {
    let root = dir.join(format!("raed-bench-ipc-{}", std::process::id()));
    std::fs::create_dir_all(&root)?;
    let _cleanup = scopeguard(root.clone());
    let daemon = DaemonChild(
        Command::new(std::env::current_exe()?)
            .args(["start", "--root"])
            .arg(&root)
            .args(["--sync", "false", "--poll-us", "20"])
            .stderr(Stdio::null())
            .spawn()
            .context("cannot start the daemon")?,
    );
    let until = Instant::now() + Duration::from_secs(30);
    let c = loop {
        if let Ok(c) = Control::connect(&root) {
            break c;
        }
        if Instant::now() > until {
            bail!("the daemon did not come up");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let mut results = Vec::new();
    // Ingest: 4 actor processes of pixel steps.
    c.call(&ControlRequest::CreateExperiment(spec("ingest", pixels(), 4096, Selection::default(), Schedule::OnlineOnly))).map_err(|e| anyhow!("{e}"))?;
    let per = ingest_steps.max(1);
    let t = Instant::now();
    let actors: Vec<Child> = (0..4).map(|_| spawn_role(&["actor".into(), root.display().to_string(), "ingest".into(), per.to_string()])).collect::<Result<_>>()?;
    let mut bytes = 0u64;
    let mut slowest = 0f64;
    for a in actors {
        let v = role_result(a)?;
        bytes += v["bytes"].as_u64().unwrap_or(0);
        slowest = slowest.max(v["seconds"].as_f64().unwrap_or(0.0));
    }
    let wall = t.elapsed().as_secs_f64();
    c.call(&ControlRequest::CloseExperiment { name: "ingest".into() }).map_err(|e| anyhow!("{e}"))?;
    let ingest_gbps = bytes as f64 / slowest / 1e9;
    let mc = memcpy_gbps(bytes as usize);
    let disk = disk_write_gbps(&root, bytes as usize)?;
    results.push(json!({"workload": "ingest u8[84,84,3] from 4 actor processes into ring and archive", "bytes": bytes, "ingest_gbps": ingest_gbps, "wall_s": wall, "ingest_memcpy_gbps": mc, "ingest_ratio_to_memcpy": ingest_gbps / mc, "ingest_disk_write_gbps": disk, "ingest_ratio_to_disk_write": ingest_gbps / disk}));
    // Batches to a learner process.
    for (tag, schema, steps, batches) in [("px", pixels(), 6000u64, 200u64), ("st", state(), 100_000, 2000)] {
        let (v, gather, stride) = batches_through_daemon(&c, &root, tag, schema.clone(), steps, batches, 256)?;
        let bps = v["batches"].as_f64().unwrap_or(0.0) / v["seconds"].as_f64().unwrap_or(f64::INFINITY);
        let gbps = bps * (2 * stride * 256) as f64 / 1e9;
        results.push(json!({
            "workload": format!("mixed 1/2 5-step batches of 256 x {} to one learner process", schema.observations[0]),
            "batches_per_s": bps, "batch_gbps": gbps, "p50_us": v["p50_us"], "p99_us": v["p99_us"], "offline_share": v["offline_share"],
            "batch_memcpy_gbps": gather, "batch_ratio_to_memcpy": gbps / gather,
        }));
    }
    drop(c);
    drop(daemon);
    let _ = raed_client::ipc::remove_shm_of(&root);
    // Sampling speed against stored offline steps (in process).
    let mut per_size = Vec::new();
    for steps in [100_000u64, big_steps] {
        let dirp = root.join(format!("size-{steps}"));
        let mut w = ArchiveWriter::create(&dirp, ExperimentInfo { name: "size".into(), ..ExperimentInfo::default() }, state(), WriterOptions { sync: false, fault: None })?;
        let len = 1000usize;
        let obs: Vec<u8> = (0..len * 96).map(|i| (i % 251) as u8).collect();
        let act = vec![0u8; len * 24];
        let rew: Vec<u8> = (0..len).flat_map(|_| 0.5f32.to_le_bytes()).collect();
        let disc: Vec<u8> = (0..len).flat_map(|_| 1.0f32.to_le_bytes()).collect();
        for _ in 0..steps / len as u64 {
            w.append_episode_with_end(&[&obs, &act, &rew, &disc], len, EpisodeEnd::Truncated, 0)?;
        }
        let d = w.dir().to_path_buf();
        w.seal()?;
        let a = Arc::new(Archive::open(&d)?);
        let set = OfflineSet::resolve(&Selection { sources: vec![SourceSpec::all()] }, &[a])?;
        let mut s = Sampler::new(SamplerConfig { batch_size: 256, item: ItemSpec::nstep(5, 0.99), schedule: Schedule::OfflineOnly, seed: 0 }, &state(), Some(set), None)?;
        let mut buf = BatchBuf::for_layout(s.layout());
        let mut r = Vec::new();
        for _ in 0..5 {
            let t = Instant::now();
            for _ in 0..500 {
                s.sample(&mut buf)?;
            }
            r.push(500.0 / t.elapsed().as_secs_f64());
        }
        per_size.push((steps, median(&mut r)));
        let _ = std::fs::remove_dir_all(&dirp);
    }
    results.push(json!({"workload": "offline-only 5-step batches of 256 x f32[24], in process, by stored steps",
        "stored_steps": per_size.iter().map(|x| x.0).collect::<Vec<_>>(), "batches_per_s": per_size.iter().map(|x| x.1).collect::<Vec<_>>(),
        "ratio_large_to_small": per_size[1].1 / per_size[0].1}));
    if json_out {
        for r in &results {
            println!("{r}");
        }
    } else {
        println!("raed bench --ipc: the daemon with real actor and learner processes ({} cores)", std::thread::available_parallelism().map_or(0, |n| n.get()));
        let r = &results[0];
        println!("ingest, 4 actor processes, u8[84,84,3]: {:.2} GB/s into ring and archive ({:.0} MB in {:.2} s); memcpy of the same bytes {:.2} GB/s: {:.0}%; buffered write of the same bytes to the archive's disk {:.2} GB/s: {:.0}%",
            r["ingest_gbps"].as_f64().unwrap_or(0.0), r["bytes"].as_f64().unwrap_or(0.0) / 1e6, r["wall_s"].as_f64().unwrap_or(0.0), r["ingest_memcpy_gbps"].as_f64().unwrap_or(0.0), 100.0 * r["ingest_ratio_to_memcpy"].as_f64().unwrap_or(0.0),
            r["ingest_disk_write_gbps"].as_f64().unwrap_or(0.0), 100.0 * r["ingest_ratio_to_disk_write"].as_f64().unwrap_or(0.0));
        for r in &results[1..3] {
            println!("{}: {:.0} batches/s, {:.2} GB/s, p50 {:.0} us, p99 {:.0} us, offline share {:.3}; random-gather memcpy {:.2} GB/s: {:.0}%",
                r["workload"].as_str().unwrap_or(""), r["batches_per_s"].as_f64().unwrap_or(0.0), r["batch_gbps"].as_f64().unwrap_or(0.0), r["p50_us"].as_f64().unwrap_or(0.0), r["p99_us"].as_f64().unwrap_or(0.0), r["offline_share"].as_f64().unwrap_or(0.0), r["batch_memcpy_gbps"].as_f64().unwrap_or(0.0), 100.0 * r["batch_ratio_to_memcpy"].as_f64().unwrap_or(0.0));
        }
        let r = &results[3];
        println!("sampling by stored offline steps {:?}: {:?} batches/s (large/small {:.2})", r["stored_steps"], r["batches_per_s"].as_array().map(|v| v.iter().map(|x| x.as_f64().unwrap_or(0.0).round()).collect::<Vec<_>>()), r["ratio_large_to_small"].as_f64().unwrap_or(0.0));
    }
    Ok(ExitCode::SUCCESS)
}

/// Removes the benchmark root on the way out.
fn scopeguard(p: PathBuf) -> impl Drop {
    struct G(PathBuf);
    impl Drop for G {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
    G(p)
}
