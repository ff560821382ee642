//! `raed bench --remote`: the daemon in one network namespace and its
//! clients in another, over a veth pair, with TLS and client certificates
//! as a lab runs it (root and iproute2 needed). One JSON object per figure
//! (with --json), each beside the physical reference measured in the same
//! run on the same link: `tcp_gbps`, the same bytes over one plain TCP
//! stream, in the figure's direction.
//! - `remote_vision`, `remote_state`: mixed 50/50 5-step batches of 256 x
//!   `u8[84,84,3]` or `f32[24]` to a learner process on the other host;
//! - `remote_ingest_vision`: 4 actor processes on the other host
//!   publishing `u8[84,84,3]` steps into ring and archive.
//!
//! The archives and rings are filled by local actors (shared memory), so
//! only the figure under test crosses the link. Reverb across the same
//! link is not measured yet (docs/REMOTE.md).

use crate::benchipc::{mixed, pixels, prior, role_result, spec, state};
use crate::netns::Netns;
use anyhow::{anyhow, bail, Context, Result};
use raed_client::ipc::control::{Control, ControlRequest};
use raed_client::mix::Schedule;
use raed_client::select::Selection;
use raed_study::child::ChildGuard;
use serde_json::{json, Value};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitCode, Stdio};
use std::time::{Duration, Instant};

/// What `raed bench --remote` measures.
pub struct RemoteArgs {
    pub dir: PathBuf,
    /// `u8[84,84,3]` steps of the offline archive and the ring each, and
    /// the steps the remote actors publish.
    pub vision_steps: u64,
    /// `f32[24]` steps of the offline archive and the ring each.
    pub state_steps: u64,
    /// Timed runs of each learner figure (the median is reported).
    pub repeats: usize,
    pub json: bool,
}

/// The worker roles of [`role`]: the plain TCP stream's two ends.
pub(crate) const ROLES: &[&str] = &["tcp-sink", "tcp-source"];

/// `tcp-sink ADDR`: accepts one connection on ADDR and reads it to its
/// end; prints the bytes and the seconds from the first byte to the last.
/// `tcp-source ADDR BYTES`: connects and writes BYTES in 1 MiB writes.
pub fn role(args: &[String]) -> Result<ExitCode> {
    let addr = args.get(1).ok_or_else(|| anyhow!("{} ADDR ...", args[0]))?;
    match args[0].as_str() {
        "tcp-sink" => {
            let l = std::net::TcpListener::bind(addr)?;
            // Ready: the driver starts the source once this line is read.
            println!("listening");
            std::io::stdout().flush()?;
            let (mut s, _) = l.accept()?;
            let mut buf = vec![0u8; 1 << 20];
            let n = s.read(&mut buf)?;
            let t = Instant::now();
            let mut bytes = n as u64;
            loop {
                match s.read(&mut buf)? {
                    0 => break,
                    k => bytes += k as u64,
                }
            }
            println!("{}", json!({ "bytes": bytes, "seconds": t.elapsed().as_secs_f64() }));
        }
        "tcp-source" => {
            let bytes: u64 = args.get(2).and_then(|b| b.parse().ok()).unwrap_or(1 << 30);
            let mut s = std::net::TcpStream::connect(addr)?;
            let buf = vec![7u8; 1 << 20];
            let mut left = bytes;
            while left > 0 {
                let k = left.min(buf.len() as u64) as usize;
                s.write_all(&buf[..k])?;
                left -= k as u64;
            }
        }
        other => bail!("unknown role {other}"),
    }
    Ok(ExitCode::SUCCESS)
}

/// This binary in a worker role, in namespace `ns`, with `env`.
fn spawn_in(ns: &str, args: &[String], env: &[(&str, &str)]) -> Result<Child> {
    Ok(Netns::command(ns, std::env::current_exe()?)
        .arg("bench-role")
        .args(args)
        .envs(env.iter().copied())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()?)
}

/// One plain TCP stream of `bytes` from namespace `from` to a sink at
/// `to_ip` in namespace `to`: GB/s.
fn tcp_gbps(from: &str, to: &str, to_ip: &str, bytes: u64) -> Result<f64> {
    let addr = format!("{to_ip}:7448");
    let mut sink = spawn_in(to, &["tcp-sink".into(), addr.clone()], &[])?;
    let mut out = sink.stdout.take().context("the sink's stdout")?;
    let mut ready = [0u8; 10];
    out.read_exact(&mut ready)?;
    let source = spawn_in(from, &["tcp-source".into(), addr, bytes.to_string()], &[])?;
    let src = source.wait_with_output()?;
    if !src.status.success() {
        bail!("the TCP reference's source failed");
    }
    let mut rest = String::new();
    out.read_to_string(&mut rest)?;
    if !sink.wait()?.success() {
        bail!("the TCP reference's sink failed");
    }
    let v: Value = serde_json::from_str(rest.trim()).context("the sink's result")?;
    let secs = v["seconds"].as_f64().unwrap_or(0.0).max(1e-9);
    Ok(v["bytes"].as_u64().unwrap_or(0) as f64 / secs / 1e9)
}

fn run_ok(c: &mut Command) -> Result<()> {
    let out = c.output()?;
    if !out.status.success() {
        bail!("{c:?}: {}", String::from_utf8_lossy(&out.stderr));
    }
    Ok(())
}

/// How long the daemon may take to stop before it is killed.
const DAEMON_GRACE: Duration = Duration::from_secs(30);

pub fn run(a: &RemoteArgs) -> Result<ExitCode> {
    let net = Netns::new("bench").map_err(|e| anyhow!("raed bench --remote: {e}"))?;
    let root = a.dir.join(format!("raed-bench-remote-{}", std::process::id()));
    let _cleanup = crate::ScratchDir::new(root.clone())?;
    let exe = std::env::current_exe()?;
    let r = root.to_str().ok_or_else(|| anyhow!("the scratch path is not UTF-8"))?;
    let creds = root.join("creds");
    let cr = creds.to_str().expect("under the root");
    run_ok(Command::new(&exe).args(["remote", "init", "--root", r, "--host", &net.ip_a]))?;
    run_ok(
        Command::new(&exe)
            .args(["remote", "client", "bench", "--role", "admin", "--out", cr, "--root", r]),
    )?;
    let at = format!("tls/{}:7447", net.ip_a);
    let _daemon = ChildGuard::new(
        Netns::command(&net.a, &exe)
            .args(["start", "--root", r, "--sync", "false", "--poll-us", "20"])
            .args(["--sampler-workers", "2", "--listen", &at])
            .stderr(Stdio::null())
            .spawn()
            .context("cannot start the daemon")?,
        DAEMON_GRACE,
    );
    let c = wait_for_daemon(&root)?;
    let env = [("RAED_CONNECT", at.as_str()), ("RAED_CREDENTIALS", cr)];
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    let emit = |v: Value| {
        if a.json {
            println!("{v}");
        } else {
            eprintln!("{v}");
        }
    };
    let link = format!("veth between two network namespaces, TLS with client certificates ({at})");
    for (tag, schema, steps, batches) in
        [("vision", pixels(), a.vision_steps, 200u64), ("state", state(), a.state_steps, 2000)]
    {
        let (id, _, _) = prior(&c, &root, &format!("{tag}-prior"), schema.clone(), steps)?;
        let name = format!("{tag}-remote");
        mixed(&c, &root, &name, schema.clone(), &id, steps)?;
        let args: Vec<String> = ["learner", r, &name, &batches.to_string(), "256"]
            .iter()
            .map(|s| s.to_string())
            .chain([a.repeats.max(1).to_string()])
            .collect();
        let v = role_result(spawn_in(&net.b, &args, &env)?)?;
        let bps = crate::benchipc::rates_median(&v);
        let stride = schema.observations[0].stride();
        let batch_bytes = (2 * stride * 256) as u64;
        let gbps = bps * batch_bytes as f64 / 1e9;
        // The reference carries the same bytes, the way batches go.
        let tcp = tcp_gbps(&net.a, &net.b, &net.ip_b, batches * batch_bytes)?;
        emit(
            json!({"workload": format!("remote_{tag}"), "batches_per_s": bps, "gbps": gbps, "p50_us": v["p50_us"], "p99_us": v["p99_us"],
                    "tcp_gbps": tcp, "ratio_to_tcp": gbps / tcp, "offline_share": v["offline_share"], "remote_copies": v["remote_copies"],
                    "batches": v["batches"], "link": link, "cores": cores,
                    "how": "a learner process on the other host: raed BatchStream over Zenoh, 5-step items, prefetch 4; GB/s counts the observation and next observation of each item, as raed bench --ipc does"}),
        );
    }
    // Ingest: 4 actor processes on the other host into a fresh experiment.
    let exp = "ingest-remote";
    c.call(&ControlRequest::CreateExperiment(spec(
        exp,
        pixels(),
        8192,
        Selection::default(),
        Schedule::OnlineOnly,
    )))
    .map_err(|e| anyhow!("{e}"))?;
    let per = a.vision_steps.div_ceil(4);
    let kids: Vec<Child> = (0..4)
        .map(|_| {
            let args: Vec<String> =
                ["actor", r, exp, &per.to_string()].iter().map(|s| s.to_string()).collect();
            spawn_in(&net.b, &args, &env)
        })
        .collect::<Result<_>>()?;
    let (mut bytes, mut slowest) = (0u64, 0f64);
    for k in kids {
        let v = role_result(k)?;
        bytes += v["bytes"].as_u64().unwrap_or(0);
        slowest = slowest.max(v["seconds"].as_f64().unwrap_or(0.0));
    }
    let gbps = bytes as f64 / slowest.max(1e-9) / 1e9;
    let tcp = tcp_gbps(&net.b, &net.a, &net.ip_a, bytes)?;
    emit(
        json!({"workload": "remote_ingest_vision", "actors": 4, "steps_per_s": (per * 4) as f64 / slowest.max(1e-9), "bytes": bytes, "gbps": gbps,
                "tcp_gbps": tcp, "ratio_to_tcp": gbps / tcp, "link": link, "cores": cores,
                "how": "4 actor processes on the other host: ActorWriter over Zenoh (chunks of 32 steps, reliable puts, blocking congestion control) until the daemon has every step (close)"}),
    );
    Ok(ExitCode::SUCCESS)
}

/// The daemon of `root`, once its control service answers locally.
fn wait_for_daemon(root: &Path) -> Result<Control> {
    let until = Instant::now() + Duration::from_secs(30);
    loop {
        if let Ok(c) = Control::connect_to(&raed_client::remote::Endpoint::Local(root.into())) {
            return Ok(c);
        }
        if Instant::now() > until {
            bail!("the daemon did not come up");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}
