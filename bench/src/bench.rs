//! `raed bench`: sampling throughput of 5-step batches from an archive, a
//! ring and a 50/50 mix of both, for pixel (`u8[84,84,3]`) and state
//! (`f32[24]`) observations, printed beside a random-gather memcpy of the
//! same bytes from the same mapped column in the same run. Medians over
//! repeats; a benchmark, never a test.

use anyhow::{bail, Result};
use raed_client::archive::{Archive, ArchiveWriter, EpisodeEnd, ExperimentInfo, WriterOptions};
use raed_client::batch::{BatchBuf, ItemSpec};
use raed_client::mix::{Ratio, Schedule};
use raed_client::ring::{RingReader, RingWriter};
use raed_client::rng::Rng;
use raed_client::sampler::{Sampler, SamplerConfig};
use raed_client::schema::{DType, Field, Schema};
use raed_client::select::{OfflineSet, Selection, SourceSpec};
use raed_client::steps::episode_flags;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Instant;

#[derive(clap::Args, Debug)]
pub struct BenchArgs {
    /// Steps stored (archive and ring each) for the pixel shape.
    #[arg(long, default_value_t = 20_000)]
    pixel_steps: u64,
    /// Steps stored (archive and ring each) for the state shape.
    #[arg(long, default_value_t = 1_000_000)]
    state_steps: u64,
    /// Batches per timed run.
    #[arg(long, default_value_t = 100)]
    batches: usize,
    /// Timed runs per figure (the median is reported).
    #[arg(long, default_value_t = 5)]
    repeats: usize,
    #[arg(long, default_value_t = 256)]
    batch_size: usize,
    /// Only one shape: `pixels` or `state`.
    #[arg(long)]
    shape: Option<String>,
    /// Directory for the temporary archives (default: the system temp dir).
    #[arg(long)]
    dir: Option<PathBuf>,
    /// Print JSON lines instead of a table.
    #[arg(long)]
    json: bool,
    /// Measure the daemon with real actor and learner processes instead
    /// (ingest GB/s, batches to a learner process, sampling by size).
    #[arg(long)]
    ipc: bool,
    /// With --ipc: sampler worker counts to measure (a daemon each).
    #[arg(long, value_delimiter = ',', default_value = "1,2")]
    workers: Vec<usize>,
    /// With --ipc: `u8[84,84,3]` steps of the offline archive and of the
    /// online ring each (the peer benchmark's size); the archive is written
    /// by 4 actor processes (the ingest figure).
    #[arg(long, default_value_t = 100_000)]
    ipc_vision_steps: u64,
    /// With --ipc: `f32[24]` steps of the offline archive and the ring each.
    #[arg(long, default_value_t = 1_000_000)]
    ipc_state_steps: u64,
    /// With --ipc: stored offline steps of the sampling-by-size figure.
    #[arg(long, value_delimiter = ',', default_value = "100000,1000000,10000000")]
    sizes: Vec<u64>,
    /// With --ipc: which figures (ingest, mixed, latency, per, size; all by
    /// default). `per` runs cpprb's and TorchRL's prioritized buffers too
    /// when RAED_PEERS_PYTHON names bench/peers' interpreter.
    #[arg(long, value_delimiter = ',', default_value = "all")]
    ipc_workloads: Vec<String>,
    /// Measure clients on another host instead: the daemon in one network
    /// namespace, a learner and 4 actors in another, over a veth pair and
    /// TLS, beside a plain TCP stream and a TLS stream (the daemon's
    /// credentials) of the same bytes on the same link (needs root), and
    /// Reverb's server and client across the same link when
    /// RAED_REVERB_PYTHON names bench/peers' Reverb interpreter.
    #[arg(long)]
    remote: bool,
    /// With --remote: `u8[84,84,3]` steps of the offline archive and the
    /// ring each, and the steps the remote actors publish.
    #[arg(long, default_value_t = 20_000)]
    remote_vision_steps: u64,
    /// With --remote: `f32[24]` steps of the offline archive and the ring each.
    #[arg(long, default_value_t = 200_000)]
    remote_state_steps: u64,
    /// raed's side of the peer benchmark (`bench/peers/run.sh`): insert from
    /// 4 actor processes, mixed batches to a learner process, memory, and
    /// the open time of a large archive; JSON lines, `--repeats` times.
    #[arg(long)]
    peers: bool,
    /// With --peers: state `f32[24]` steps inserted (and pre-filled offline).
    #[arg(long, default_value_t = 1_000_000)]
    peer_state_steps: u64,
    /// With --peers: vision `u8[84,84,3]` steps inserted (and pre-filled offline).
    #[arg(long, default_value_t = 100_000)]
    peer_vision_steps: u64,
    /// With --peers: state batches sampled per repetition.
    #[arg(long, default_value_t = 2000)]
    peer_state_batches: u64,
    /// With --peers: vision batches sampled per repetition.
    #[arg(long, default_value_t = 200)]
    peer_vision_batches: u64,
    /// With --peers: steps of the state archive whose open time is measured.
    #[arg(long, default_value_t = 10_000_000)]
    peer_open_steps: u64,
    /// With --peers: only these workloads (`state`, `vision`, `open`), so a
    /// driver can alternate raed and the peers.
    #[arg(long, value_delimiter = ',', default_value = "state,vision,open")]
    peer_workloads: Vec<String>,
    /// With --peers: the daemon's sampler workers.
    #[arg(long, default_value_t = 2)]
    peer_workers: usize,
    /// With --peers: the repetition number the first result line carries.
    #[arg(long, default_value_t = 0)]
    peer_first_rep: usize,
    /// With --peers and `$RAED_PYTHON`: rounds of the Python learner and
    /// the Rust learner after it, per repetition.
    #[arg(long, default_value_t = 1)]
    peer_python_rounds: usize,
}

struct Shape {
    name: &'static str,
    schema: Schema,
    steps: u64,
}

fn shapes(args: &BenchArgs) -> Result<Vec<Shape>> {
    let act = (DType::F32, &[6usize][..]);
    let all = vec![
        Shape {
            name: "pixels u8[84,84,3]",
            schema: Schema::new(vec![Field::new("camera", DType::U8, &[84, 84, 3])], act)?,
            steps: args.pixel_steps,
        },
        Shape {
            name: "state f32[24]",
            schema: Schema::new(vec![Field::new("proprio", DType::F32, &[24])], act)?,
            steps: args.state_steps,
        },
    ];
    Ok(match args.shape.as_deref() {
        None => all,
        Some("pixels") => all.into_iter().take(1).collect(),
        Some("state") => all.into_iter().skip(1).collect(),
        Some(other) => bail!("unknown shape `{other}`: use pixels or state"),
    })
}

/// Episodes of this length fill the stores.
const EPISODE: u64 = 1000;

/// Fills an archive and a ring with `steps` steps of patterned data.
fn build(dir: &Path, shm: &Path, s: &Shape) -> Result<(Arc<Archive>, RingWriter)> {
    let cols = s.schema.columns();
    let mut rng = Rng::new(1);
    let pattern: Vec<u8> = (0..(4 << 20)).map(|_| rng.next_u64() as u8).collect();
    let info = ExperimentInfo { name: "bench".into(), ..ExperimentInfo::default() };
    let mut w = ArchiveWriter::create(dir, info, s.schema.clone(), WriterOptions::new(false))?;
    let ring_path = shm.join(format!("raed-bench-{}", std::process::id()));
    let _ = std::fs::remove_file(&ring_path);
    let mut ring = RingWriter::create(&ring_path, &s.schema, s.steps.max(EPISODE))?;
    let mut flags = Vec::new();
    let mut data: Vec<Vec<u8>> = vec![Vec::new(); cols.len() - 1];
    let mut written = 0u64;
    let mut ep = 0u64;
    while written < s.steps {
        let len = EPISODE.min(s.steps - written).max(2) as usize;
        for (c, f) in cols[..cols.len() - 1].iter().enumerate() {
            let d = &mut data[c];
            d.clear();
            match f.name.as_str() {
                "reward" => (0..len)
                    .for_each(|i| d.extend_from_slice(&((i % 7) as f32 * 0.1).to_le_bytes())),
                "discount" => (0..len).for_each(|_| d.extend_from_slice(&1.0f32.to_le_bytes())),
                _ if f.dtype == DType::F32 => (0..len * f.elements()).for_each(|i| {
                    d.extend_from_slice(&(pattern[i % pattern.len()] as f32).to_le_bytes())
                }),
                _ => {
                    for i in 0..len {
                        let off = ((written as usize + i) * 4099) % (pattern.len() - f.stride());
                        d.extend_from_slice(&pattern[off..off + f.stride()]);
                    }
                }
            }
        }
        let refs: Vec<&[u8]> = data.iter().map(Vec::as_slice).collect();
        w.append_episode_with_end(&refs, len, EpisodeEnd::Truncated, 0)?;
        episode_flags(&mut flags, len, EpisodeEnd::Truncated);
        let mut all = refs.clone();
        all.push(&flags);
        ring.append(ep, &raed_client::steps::Steps { len, columns: all })?;
        written += len as u64;
        ep += 1;
    }
    let d = w.dir().to_path_buf();
    w.seal()?;
    Ok((Arc::new(Archive::open(&d)?), ring))
}

struct Figure {
    batches_per_s: f64,
    gbps: f64,
    p50_us: f64,
    p99_us: f64,
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// Times `batches` calls of `f` per repeat; `bytes` moved per call.
fn time(args: &BenchArgs, bytes: usize, mut f: impl FnMut() -> Result<()>) -> Result<Figure> {
    for _ in 0..5.min(args.batches) {
        f()?;
    }
    let mut rates = Vec::new();
    let mut lat = Vec::new();
    for _ in 0..args.repeats.max(1) {
        let t0 = Instant::now();
        for _ in 0..args.batches.max(1) {
            let t = Instant::now();
            f()?;
            lat.push(t.elapsed().as_secs_f64() * 1e6);
        }
        rates.push(args.batches.max(1) as f64 / t0.elapsed().as_secs_f64());
    }
    let bps = median(&mut rates);
    lat.sort_by(|a, b| a.total_cmp(b));
    Ok(Figure {
        batches_per_s: bps,
        gbps: bps * bytes as f64 / 1e9,
        p50_us: lat[lat.len() / 2],
        p99_us: lat[(lat.len() * 99 / 100).min(lat.len() - 1)],
    })
}

pub fn run(args: &BenchArgs) -> Result<ExitCode> {
    let base = args.dir.clone().unwrap_or_else(std::env::temp_dir);
    if args.peers {
        return crate::benchpeers::run(&crate::benchpeers::PeerArgs {
            dir: base,
            state_steps: args.peer_state_steps,
            vision_steps: args.peer_vision_steps,
            state_batches: args.peer_state_batches,
            vision_batches: args.peer_vision_batches,
            open_steps: args.peer_open_steps,
            repeats: args.repeats.max(1),
            workloads: args.peer_workloads.clone(),
            workers: args.peer_workers.max(1),
            first_rep: args.peer_first_rep,
            python_rounds: args.peer_python_rounds,
        });
    }
    if args.remote {
        return crate::benchremote::run(&crate::benchremote::RemoteArgs {
            dir: base,
            vision_steps: args.remote_vision_steps.max(4000),
            state_steps: args.remote_state_steps.max(4000),
            repeats: args.repeats.max(1),
            json: args.json,
        });
    }
    if args.ipc {
        return crate::benchipc::run(&crate::benchipc::IpcArgs {
            dir: base,
            workers: args.workers.clone(),
            vision_steps: args.ipc_vision_steps.max(4000),
            state_steps: args.ipc_state_steps.max(4000),
            repeats: args.repeats.max(1),
            sizes: args.sizes.clone(),
            json: args.json,
            workloads: args.ipc_workloads.clone(),
        });
    }
    let shm = if Path::new("/dev/shm").is_dir() {
        PathBuf::from("/dev/shm")
    } else {
        std::env::temp_dir()
    };
    let b = args.batch_size;
    if !args.json {
        println!(
            "raed bench: {b}-item 5-step batches (obs and next obs: two frames per item), median \
                of {} runs of {} batches, one thread, {} cores",
            args.repeats,
            args.batches,
            std::thread::available_parallelism().map_or(0, |n| n.get())
        );
        println!(
            "{:<20} {:<16} {:>10} {:>9} {:>9} {:>8} {:>12} {:>9}",
            "shape", "source", "batches/s", "p50 us", "p99 us", "GB/s", "memcpy GB/s", "% memcpy"
        );
    }
    if args.pixel_steps < 2
        || args.state_steps < 2
        || args.batches == 0
        || args.repeats == 0
        || b == 0
    {
        bail!(
            "--pixel-steps and --state-steps must be at least 2, --batches, --repeats and \
            --batch-size at least 1"
        );
    }
    for s in shapes(args)? {
        let tmp = crate::ScratchDir::new(base.join(format!(
                "raed-bench-{}-{:016x}",
                std::process::id(),
                raed_client::rng::derive_seed(
                    std::time::SystemTime::now()
                        .duration_since(std::time::UNIX_EPOCH)
                        .map_or(0, |d| d.as_nanos() as u64),
                    "tmp"
                )
            )))?;
        let (archive, ring) = build(&tmp.0, &shm, &s)?;
        let obs = &s.schema.observations[0];
        let stride = obs.stride();
        // Observation bytes gathered per batch: two frames per item.
        let obs_bytes = 2 * stride * b;
        // The physical reference: the same copies, from random steps of the
        // same mapped column, into a buffer of the same size.
        let col = archive.column(0);
        let steps = archive.steps();
        let mut out = BatchBuf::new(obs_bytes);
        let mut rng = Rng::new(9);
        let reference = time(args, obs_bytes, || {
            let o = out.as_bytes_mut();
            for i in 0..2 * b {
                let t = rng.below(steps) as usize;
                o[i * stride..(i + 1) * stride].copy_from_slice(&col[t * stride..(t + 1) * stride]);
            }
            std::hint::black_box(&o[0]);
            Ok(())
        })?;
        let sel = Selection { sources: vec![SourceSpec::all()] };
        for (label, schedule, offline, online) in [
            ("archive", Schedule::OfflineOnly, true, false),
            ("ring", Schedule::OnlineOnly, false, true),
            ("mixed 1/2", Schedule::Constant { ratio: Ratio::HALF }, true, true),
        ] {
            let off = if offline {
                Some(OfflineSet::resolve(&sel, std::slice::from_ref(&archive))?)
            } else {
                None
            };
            let on = if online { Some(RingReader::open(ring.path())?) } else { None };
            let cfg = SamplerConfig {
                batch_size: b,
                item: ItemSpec::nstep(5, 0.99),
                schedule,
                seed: 0,
                selectors: Default::default(),
            };
            let mut sampler = Sampler::new(cfg, &s.schema, off, on)?;
            let mut buf = BatchBuf::for_layout(sampler.layout());
            let fig = time(args, obs_bytes, || {
                sampler.sample_into(buf.as_bytes_mut())?;
                Ok(())
            })?;
            let pct = 100.0 * fig.gbps / reference.gbps;
            if args.json {
                println!(
                    "{}",
                    serde_json::json!({"shape": s.name, "source": label, "batch_size": b, "stored_steps": steps,
                        "batches_per_s": fig.batches_per_s, "p50_us": fig.p50_us, "p99_us": fig.p99_us, "gbps": fig.gbps,
                        "memcpy_gbps": reference.gbps, "percent_of_memcpy": pct})
                );
            } else {
                println!(
                    "{:<20} {:<16} {:>10.0} {:>9.1} {:>9.1} {:>8.2} {:>12.2} {:>8.0}%",
                    s.name,
                    label,
                    fig.batches_per_s,
                    fig.p50_us,
                    fig.p99_us,
                    fig.gbps,
                    reference.gbps,
                    pct
                );
            }
        }
        if !args.json {
            println!(
                "{:<20} {:<16} {:>10.0} {:>9.1} {:>9.1} {:>8.2}   ({} stored steps, {} MB per \
                column)",
                s.name,
                "memcpy gather",
                reference.batches_per_s,
                reference.p50_us,
                reference.p99_us,
                reference.gbps,
                steps,
                steps as usize * stride / 1_000_000
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}
