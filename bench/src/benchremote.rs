//! `raed bench --remote`: the daemon in one network namespace and its
//! clients in another, over a veth pair, with TLS and client certificates
//! as a lab runs it (root and iproute2 needed). One JSON object per figure
//! (with --json), each beside the physical reference measured in the same
//! run on the same link, in the figure's direction: `tcp_gbps`, the same
//! bytes over one plain TCP stream, and `tls_gbps`, over one TLS 1.3
//! stream with the daemon's credentials (module [`stream`]).
//! - `remote_vision`, `remote_state`: mixed 50/50 5-step batches of 256 x
//!   `u8[84,84,3]` or `f32[24]` to a learner process on the other host;
//! - `remote_ingest_vision`: 4 actor processes on the other host
//!   publishing `u8[84,84,3]` steps into ring and archive.
//!
//! The archives and rings are filled by local actors (shared memory), so
//! only the figure under test crosses the link. With `$RAED_REVERB_PYTHON`
//! (bench/peers/.venv-reverb/bin/python), Reverb's own server and client
//! run the same workloads across the same link, alternately with raed in
//! each repetition (bench/peers/peers.py, `reverb-remote`).

use crate::benchipc::{median, mixed, pixels, prior, role_result, spec, state};
use crate::netns::Netns;
use crate::stream::{self, Layer};
use anyhow::{anyhow, bail, Context, Result};
use raed_client::ipc::control::{Control, ControlRequest};
use raed_client::mix::Schedule;
use raed_client::select::Selection;
use raed_study::child::ChildGuard;
use serde_json::{json, Value};
use std::io::Read;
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

/// Reverb's server and clients (bench/peers/peers.py, compiled in and
/// written beside the scratch root: its producers are `spawn`ed processes,
/// which need a script file) under `$RAED_REVERB_PYTHON`.
struct Reverb {
    python: std::ffi::OsString,
    script: PathBuf,
}

/// Reverb's table sizes: its insert path (a gRPC message per step and
/// item, about 2 700 vision and 7 000 state steps/s on this machine) makes
/// the raed figure's sizes too slow to fill; its sampling rate does not
/// depend on them.
const REVERB_FILL: [u64; 2] = [10_000, 20_000];
/// The ports of Reverb's servers (vision, state: the vision one stays up
/// for the ingest figure; gRPC binds with SO_REUSEPORT, so a second server
/// on one port would share its clients).
const REVERB_PORTS: [&str; 2] = ["7449", "7450"];

impl Reverb {
    fn from_env(root: &Path) -> Result<Option<Reverb>> {
        let Some(python) = std::env::var_os("RAED_REVERB_PYTHON").filter(|p| !p.is_empty()) else {
            return Ok(None);
        };
        let script = root.join("peers.py");
        std::fs::write(&script, include_str!("../peers/peers.py"))?;
        Ok(Some(Reverb { python, script }))
    }

    fn part(&self, ns: &str, args: &[&str]) -> Command {
        let mut c = Netns::command(ns, &self.python);
        c.arg(&self.script).arg("reverb-remote").args(args).stderr(Stdio::null());
        c
    }

    /// The server in `ns`, its two tables filled with `steps` each, once it
    /// says it is ready; it stops when the returned child's stdin closes.
    fn serve(&self, ns: &str, shape: &str, steps: u64, port: &str) -> Result<Child> {
        let mut c = self
            .part(ns, &["serve", shape, &steps.to_string(), port])
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .context("cannot start Reverb's server")?;
        let mut line = String::new();
        let out = c.stdout.as_mut().context("the server's stdout")?;
        let mut byte = [0u8; 1];
        while out.read(&mut byte)? == 1 && byte[0] != b'\n' {
            line.push(byte[0] as char);
        }
        if line != "ready" {
            let _ = c.kill();
            bail!("Reverb's server did not start: {:?}", c.wait()?);
        }
        Ok(c)
    }

    /// One client part in `ns` against the server at `addr`: its JSON.
    fn client(&self, ns: &str, what: &str, shape: &str, n: u64, addr: &str) -> Result<Value> {
        let o = self.part(ns, &[what, shape, &n.to_string(), addr]).output()?;
        let text = String::from_utf8_lossy(&o.stdout);
        match text.lines().last().and_then(|l| serde_json::from_str::<Value>(l).ok()) {
            Some(v) if o.status.success() => Ok(v),
            _ => bail!("Reverb's {what} failed ({:?})", o.status),
        }
    }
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

/// The two references of a figure, measured once per repetition beside
/// it: one plain TCP stream and one TLS stream of the same bytes, in the
/// figure's direction.
#[derive(Default)]
struct References {
    tcp: Vec<f64>,
    tls: Vec<f64>,
    suite: Option<String>,
}

impl References {
    fn measure(&mut self, net: &Netns, a_sends: bool, bytes: u64, tls: Layer) -> Result<()> {
        self.tcp.push(stream::measure(net, a_sends, bytes, Layer::Tcp)?.gbps);
        let t = stream::measure(net, a_sends, bytes, tls)?;
        self.tls.push(t.gbps);
        self.suite = t.cipher_suite;
        Ok(())
    }

    /// Their medians, and a figure of `gbps` as shares of them, as JSON.
    fn fields(&mut self, gbps: f64) -> Value {
        let (tcp, tls) = (median(&mut self.tcp), median(&mut self.tls));
        json!({"tcp_gbps": tcp, "ratio_to_tcp": gbps / tcp, "tls_gbps": tls, "ratio_to_tls": gbps / tls,
            "tls_cipher_suite": self.suite})
    }
}

/// `line` with the fields of `more`.
fn with(mut line: Value, more: &Value) -> Value {
    if let (Some(l), Some(m)) = (line.as_object_mut(), more.as_object()) {
        l.extend(m.iter().map(|(k, v)| (k.clone(), v.clone())));
    }
    line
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
    // The daemon's own credentials, where `raed remote init` wrote them.
    let server_creds = root.join("remote");
    let tls = Layer::Tls { server: &server_creds, client: &creds };
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    let emit = |v: Value| {
        if a.json {
            println!("{v}");
        } else {
            eprintln!("{v}");
        }
    };
    let link = format!("veth between two network namespaces, TLS with client certificates ({at})");
    let reverb = Reverb::from_env(&root)?;
    let reps = a.repeats.max(1);
    // Reverb's vision server serves the ingest figure too.
    let mut reverb_vision: Option<Child> = None;
    for (k, (tag, schema, steps, batches)) in
        [("vision", pixels(), a.vision_steps, 200u64), ("state", state(), a.state_steps, 2000)]
            .into_iter()
            .enumerate()
    {
        let (id, _, _) = prior(&c, &root, &format!("{tag}-prior"), schema.clone(), steps)?;
        let name = format!("{tag}-remote");
        mixed(&c, &root, &name, schema.clone(), &id, steps)?;
        let server = match &reverb {
            Some(r) => Some(r.serve(&net.a, tag, REVERB_FILL[k].min(steps), REVERB_PORTS[k])?),
            None => None,
        };
        let stride = schema.observations[0].stride();
        let batch_bytes = (2 * stride * 256) as u64;
        let reverb_at = format!("{}:{}", net.ip_a, REVERB_PORTS[k]);
        let (mut ours, mut p50, mut p99, mut theirs) = (vec![], vec![], vec![], vec![]);
        let mut last = Value::Null;
        let mut refs = References::default();
        for _ in 0..reps {
            let args: Vec<String> = ["learner", r, &name, &batches.to_string(), "256", "1"]
                .iter()
                .map(|s| s.to_string())
                .collect();
            let v = role_result(spawn_in(&net.b, &args, &env)?)?;
            ours.push(crate::benchipc::rates_median(&v));
            p50.push(v["p50_us"].as_f64().unwrap_or(0.0));
            p99.push(v["p99_us"].as_f64().unwrap_or(0.0));
            last = v;
            // The references carry the same bytes, the way batches go.
            refs.measure(&net, true, batches * batch_bytes, tls)?;
            if let Some(r) = &reverb {
                let v = r.client(&net.b, "sample", tag, (batches / 4).max(20), &reverb_at)?;
                theirs.push(v["batches_per_s"].as_f64().unwrap_or(0.0));
            }
        }
        let bps = median(&mut ours);
        let gbps = bps * batch_bytes as f64 / 1e9;
        let refs = refs.fields(gbps);
        let mut line = json!({"workload": format!("remote_{tag}"), "system": "raed", "batches_per_s": bps, "gbps": gbps,
                "p50_us": median(&mut p50), "p99_us": median(&mut p99), "offline_share": last["offline_share"], "remote_copies": last["remote_copies"],
                "batches": batches, "repeats": reps, "link": link, "cores": cores,
                "how": "a learner process on the other host per repetition: raed BatchStream over \
                    Zenoh, 5-step items, prefetch 4; GB/s counts the observation and next \
                    observation of each item, as raed bench --ipc does; the medians of the \
                    repetitions"});
        line = with(line, &refs);
        if !theirs.is_empty() {
            let rb = median(&mut theirs);
            line["raed_over_reverb"] = json!(bps / rb);
            emit(line);
            let rgbps = rb * batch_bytes as f64 / 1e9;
            emit(
                json!({"workload": format!("remote_{tag}"), "system": "reverb", "batches_per_s": rb, "gbps": rgbps,
                        "tcp_gbps": refs["tcp_gbps"], "ratio_to_tcp": rgbps / refs["tcp_gbps"].as_f64().unwrap_or(f64::NAN), "table_steps": REVERB_FILL[k].min(steps), "repeats": reps, "link": link,
                        "how": "dm-reverb's server on the daemon's host (two uniform tables, \
                            offline and online), a consumer on the other host sampling 128 from \
                            each with reverb.TrajectoryDataset, as bench/peers does; its gRPC over \
                            the same veth, without TLS"}),
            );
        } else {
            emit(line);
        }
        match (tag, server) {
            ("vision", s) => reverb_vision = s,
            (_, Some(mut s)) => {
                drop(s.stdin.take());
                s.wait()?;
            }
            _ => {}
        }
    }
    // Ingest: 4 actor processes on the other host into a fresh experiment
    // per repetition, and as many of Reverb's producers into its server.
    let per = a.vision_steps.div_ceil(4);
    let (mut ours, mut theirs, mut bytes_all) = (vec![], vec![], 0u64);
    let mut refs = References::default();
    for rep in 0..reps {
        let exp = format!("ingest-remote-{rep}");
        c.call(&ControlRequest::CreateExperiment(spec(
            &exp,
            pixels(),
            8192,
            Selection::default(),
            Schedule::OnlineOnly,
        )))
        .map_err(|e| anyhow!("{e}"))?;
        let kids: Vec<Child> = (0..4)
            .map(|_| {
                let args: Vec<String> =
                    ["actor", r, &exp, &per.to_string()].iter().map(|s| s.to_string()).collect();
                spawn_in(&net.b, &args, &env)
            })
            .collect::<Result<_>>()?;
        let (bytes, slowest) = crate::benchipc::actors_result(kids)?;
        c.call(&ControlRequest::CloseExperiment { name: exp }).map_err(|e| anyhow!("{e}"))?;
        ours.push(bytes as f64 / slowest.max(1e-9) / 1e9);
        bytes_all = bytes;
        refs.measure(&net, false, bytes, tls)?;
        if let Some(r) = &reverb {
            let at = format!("{}:{}", net.ip_a, REVERB_PORTS[0]);
            let v = r.client(&net.b, "insert", "vision", per * 4, &at)?;
            let secs = v["seconds"].as_f64().unwrap_or(0.0).max(1e-9);
            theirs.push(v["bytes"].as_u64().unwrap_or(0) as f64 / secs / 1e9);
        }
    }
    let gbps = median(&mut ours);
    let refs = refs.fields(gbps);
    let tcp = refs["tcp_gbps"].as_f64().unwrap_or(f64::NAN);
    let step_bytes = pixels().step_bytes() as f64;
    let mut line = json!({"workload": "remote_ingest_vision", "system": "raed", "actors": 4, "steps_per_s": gbps * 1e9 / step_bytes, "bytes": bytes_all, "gbps": gbps,
            "repeats": reps, "link": link, "cores": cores,
            "how": "4 actor processes on the other host: ActorWriter over Zenoh (chunks of 32 \
                steps, reliable puts, blocking congestion control) until the daemon has every step \
                (close); the median of the repetitions"});
    line = with(line, &refs);
    if !theirs.is_empty() {
        let rg = median(&mut theirs);
        line["raed_over_reverb"] = json!(gbps / rg);
        emit(line);
        emit(
            json!({"workload": "remote_ingest_vision", "system": "reverb", "actors": 4, "steps_per_s": rg * 1e9 / step_bytes, "gbps": rg,
                    "tcp_gbps": tcp, "ratio_to_tcp": rg / tcp, "repeats": reps, "link": link,
                    "how": "4 producer processes on the other host, each a TrajectoryWriter \
                        writing one 5-step item per step into Reverb's online table, as \
                        bench/peers does; GB/s counts each step's bytes once"}),
        );
    } else {
        emit(line);
    }
    if let Some(mut s) = reverb_vision {
        drop(s.stdin.take());
        s.wait()?;
    }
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
