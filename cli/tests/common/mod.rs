//! Test support shared by the daemon's multi-process tests: a daemon
//! process, per-test data roots, child processes (this test binary re-run
//! in a role) and a watchdog on every wait.
#![allow(dead_code)]

use raed_client::ipc::control::Control;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

pub const WATCHDOG: Duration = Duration::from_secs(120);

/// A running daemon, killed on drop.
pub struct Daemon {
    pub child: Child,
    pub root: PathBuf,
    pub log: PathBuf,
}

impl Daemon {
    pub fn start(root: &Path) -> Daemon {
        Daemon::start_with(root, &[])
    }

    /// A daemon with more `raed start` flags.
    pub fn start_with(root: &Path, flags: &[&str]) -> Daemon {
        Daemon::start_logging_to(root, &root.join("daemon.log"), flags)
    }

    /// A daemon whose log goes to `log_path`.
    pub fn start_logging_to(root: &Path, log_path: &Path, flags: &[&str]) -> Daemon {
        Daemon::spawn(root, log_path, flags, None)
    }

    /// A daemon started with soft and hard `RLIMIT_NOFILE` of `nofile`
    /// (as `ulimit -n` sets them).
    pub fn start_with_nofile(root: &Path, nofile: u64) -> Daemon {
        Daemon::spawn(root, &root.join("daemon.log"), &[], Some(nofile))
    }

    /// A daemon in network namespace `ns`.
    pub fn start_in(ns: &str, root: &Path, flags: &[&str]) -> Daemon {
        Daemon::spawn_in(Some(ns), root, &root.join("daemon.log"), flags, None)
    }

    fn spawn(root: &Path, log_path: &Path, flags: &[&str], nofile: Option<u64>) -> Daemon {
        Daemon::spawn_in(None, root, log_path, flags, nofile)
    }

    fn spawn_in(
        ns: Option<&str>,
        root: &Path,
        log_path: &Path,
        flags: &[&str],
        nofile: Option<u64>,
    ) -> Daemon {
        use std::os::unix::process::CommandExt;
        // The log goes to a file: a pipe nobody drains could fill and block it.
        let log = std::fs::OpenOptions::new().create(true).append(true).open(log_path).unwrap();
        let mut cmd = match ns {
            Some(ns) => {
                let mut c = Command::new("ip");
                c.args(["netns", "exec", ns, env!("CARGO_BIN_EXE_raed")]);
                c
            }
            None => Command::new(env!("CARGO_BIN_EXE_raed")),
        };
        cmd.args(["start", "--root"])
            .arg(root)
            .args(["--sync", "false", "--liveness-ms", "50"])
            .args(flags)
            .stderr(Stdio::from(log));
        if let Some(n) = nofile {
            // SAFETY: setrlimit is async-signal-safe; nothing else runs in
            // the child before exec.
            unsafe {
                cmd.pre_exec(move || {
                    let r = libc::rlimit { rlim_cur: n, rlim_max: n };
                    if libc::setrlimit(libc::RLIMIT_NOFILE, &r) == 0 {
                        Ok(())
                    } else {
                        Err(std::io::Error::last_os_error())
                    }
                });
            }
        }
        let mut child = cmd.spawn().unwrap();
        let until = Instant::now() + WATCHDOG;
        // Up once this daemon answers (a killed one's service may linger).
        let me = u64::from(child.id());
        let answers = || {
            Control::connect(root)
                .ok()
                .and_then(|c| c.call(&raed_client::ipc::control::ControlRequest::Status).ok())
                .is_some_and(|s| s["daemon"]["pid"].as_u64() == Some(me))
        };
        while !answers() {
            if let Some(status) = child.try_wait().unwrap() {
                panic!(
                    "the daemon exited with {status}: {}",
                    std::fs::read_to_string(log_path).unwrap_or_default()
                );
            }
            assert!(Instant::now() < until, "the daemon did not come up");
            std::thread::sleep(Duration::from_millis(20));
        }
        Daemon { child, root: root.to_path_buf(), log: log_path.to_path_buf() }
    }

    pub fn control(&self) -> Control {
        Control::connect(&self.root).unwrap()
    }

    /// Stops it with SIGTERM and returns its log.
    pub fn stop(mut self) -> String {
        raed_study::child::sigterm(&mut self.child);
        let status = wait_with_watchdog(&mut self.child);
        let log = std::fs::read_to_string(&self.log).unwrap_or_default();
        assert!(status.success(), "daemon exited with {status}: {log}");
        log
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        if std::thread::panicking() {
            eprintln!("daemon log:\n{}", std::fs::read_to_string(&self.log).unwrap_or_default());
        }
        raed_study::child::terminate(&mut self.child, Duration::ZERO);
    }
}

/// A test's data root; on drop, after every process of it is gone, its
/// iceoryx2 segments are removed from /dev/shm (killed processes leave
/// theirs behind).
pub struct Root(pub tempfile::TempDir);

impl Root {
    pub fn new() -> Root {
        Root(tempfile::tempdir().unwrap())
    }
    pub fn path(&self) -> &Path {
        self.0.path()
    }
}

impl Drop for Root {
    fn drop(&mut self) {
        let _ = raed_client::ipc::remove_runtime_of(self.0.path());
    }
}

pub fn wait_with_watchdog(c: &mut Child) -> std::process::ExitStatus {
    wait_within(c, WATCHDOG)
}

/// Waits for `c`, killing it (and failing) after `limit`.
pub fn wait_within(c: &mut Child, limit: Duration) -> std::process::ExitStatus {
    let until = Instant::now() + limit;
    loop {
        if let Some(s) = c.try_wait().unwrap() {
            return s;
        }
        if Instant::now() > until {
            let _ = c.kill();
            panic!("a child process ran past the watchdog");
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Re-runs this test binary as a child in a role.
pub fn child(role: &str, root: &Path, args: &[String]) -> Child {
    child_with_env(role, root, args, &[])
}

/// `child`, with environment variables set for it.
pub fn child_with_env(role: &str, root: &Path, args: &[String], env: &[(&str, &str)]) -> Child {
    child_in(None, role, root, args, env)
}

/// `child_with_env`, in network namespace `ns` when given.
pub fn child_in(
    ns: Option<&str>,
    role: &str,
    root: &Path,
    args: &[String],
    env: &[(&str, &str)],
) -> Child {
    let exe = std::env::current_exe().unwrap();
    let mut cmd = match ns {
        Some(ns) => {
            let mut c = Command::new("ip");
            c.args(["netns", "exec", ns]).arg(exe);
            c
        }
        None => Command::new(exe),
    };
    cmd.args(["--ignored", "--exact", "child_role", "--nocapture", "--test-threads", "1"])
        .envs(env.iter().copied())
        .env("RAED_TEST_ROLE", role)
        .env("RAED_TEST_ROOT", root)
        .env("RAED_TEST_ARGS", args.join(" "))
        .stdout(Stdio::piped())
        .spawn()
        .unwrap()
}

/// The line a child printed after `RESULT `.
pub fn result_of(c: Child) -> serde_json::Value {
    result_within(c, WATCHDOG)
}

/// `result_of` with its own watchdog (learning runs take minutes).
pub fn result_within(mut c: Child, limit: Duration) -> serde_json::Value {
    let status = wait_within(&mut c, limit);
    let mut out = String::new();
    for l in BufReader::new(c.stdout.take().unwrap()).lines() {
        out.push_str(&l.unwrap_or_default());
        out.push('\n');
    }
    assert!(status.success(), "child failed ({status}): {out}");
    let line = out
        .lines()
        .find_map(|l| l.split_once("RESULT ").map(|x| x.1))
        .unwrap_or_else(|| panic!("no RESULT in {out}"));
    serde_json::from_str(line).unwrap()
}

/// Makes sure `rae-actor` and `rae-learner` sit beside the `raed` binary
/// (where `raed run` looks for them). `cargo test --workspace` builds them
/// there; a test run of this package alone builds them once here.
pub fn ensure_programs() {
    let dir = Path::new(env!("CARGO_BIN_EXE_raed")).parent().unwrap().to_path_buf();
    if ["rae-actor", "rae-learner"].iter().all(|p| dir.join(p).is_file()) {
        return;
    }
    let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
    let st = Command::new(cargo)
        .args(["build", "--profile", "test", "-p", "raed-actors", "-p", "raed-learner", "--bins"])
        .status()
        .unwrap();
    assert!(st.success(), "cannot build rae-actor and rae-learner");
}

/// Two network namespaces joined by a veth pair, as two hosts: `a` at
/// `10.77.N.1`, `b` at `10.77.N.2` (N from the test's pid); removed on
/// drop (`raed_bench::netns::Netns`). Needs root and iproute2: `None`
/// without them, unless `RAED_TEST_NETNS_REQUIRED=1` (CI), where their
/// absence fails.
pub struct Netns(raed_bench::netns::Netns);

impl std::ops::Deref for Netns {
    type Target = raed_bench::netns::Netns;
    fn deref(&self) -> &Self::Target {
        &self.0
    }
}

impl Netns {
    pub fn new(tag: &str) -> Option<Netns> {
        match raed_bench::netns::Netns::new(tag) {
            Ok(n) => Some(Netns(n)),
            Err(why) => {
                assert!(
                    std::env::var("RAED_TEST_NETNS_REQUIRED").as_deref() != Ok("1"),
                    "{why}, and RAED_TEST_NETNS_REQUIRED=1"
                );
                eprintln!("skipped: {why}");
                None
            }
        }
    }

    /// Takes the link down (a cut cable) or up again.
    pub fn link(&self, up: bool) {
        assert!(self.0.link(up));
    }
}

/// A TensorBoard run's scalars and histograms (`{"scalars": {tag: [[step,
/// value], ...]}, "histograms": {tag: [[step, count], ...]}}`), read by
/// TensorBoard's own `EventAccumulator` (python/tests/tb_scalars.py, in the
/// project's venv or `$RAED_PYTHON`).
pub fn tensorboard_run(run: &Path) -> serde_json::Value {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let python = std::env::var_os("RAED_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo.join(".deps/venv/bin/python"));
    let out = Command::new(&python)
        .arg(repo.join("python/tests/tb_scalars.py"))
        .arg(run)
        .output()
        .unwrap_or_else(|e| {
            panic!("{}: {e} (./scripts/setup.sh --test makes the venv)", python.display())
        });
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

/// A GET of `path` from an HTTP server on loopback `port`: the status code
/// and the body (None when nothing answers).
pub fn http_get(port: u16, path: &str) -> Option<(u16, String)> {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).ok()?;
    s.set_read_timeout(Some(Duration::from_secs(10))).ok()?;
    write!(s, "GET {path} HTTP/1.0\r\nHost: 127.0.0.1:{port}\r\n\r\n").ok()?;
    let mut text = String::new();
    s.read_to_string(&mut text).ok()?;
    let (head, body) = text.split_once("\r\n\r\n")?;
    let code = head.split_whitespace().nth(1)?.parse().ok()?;
    Some((code, body.to_string()))
}

/// The DOM of a page after its scripts ran, in headless Chromium (which
/// `./scripts/setup.sh --test` installs).
pub fn chromium_dom(url: &str) -> String {
    let exe = ["chromium", "chromium-browser"]
        .into_iter()
        .find(|e| Command::new(e).arg("--version").output().is_ok_and(|o| o.status.success()))
        .expect("chromium is missing: ./scripts/setup.sh --test installs it");
    let out = Command::new(exe)
        .args(["--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage"])
        .args(["--virtual-time-budget=4000", "--dump-dom", url])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned()
}
