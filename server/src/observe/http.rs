//! The HTTP faces: `/metrics` (OpenMetrics) on `--metrics`, and the live
//! page on `--http` (`/`, with what it polls: `/api/status`, the daemon's
//! status as `raed status --json` prints it; `/api/lineage`, the root's
//! archives and replays; `/api/lineage.svg`, the same drawn;
//! `/api/studies`, the progress of the studies `raed run` runs on the
//! root; and `/metrics`). Read-only: only GET and HEAD are served, request bodies
//! are never read, and a request whose `Host` is not the address served
//! (a page of another site rebinding a name to loopback) is refused.
//! One thread per face serves its requests in turn (tiny_http parses
//! them).

use super::Snapshots;
use raed_client::ipc::control::{ControlRequest, LineageAnswer};
use raed_client::status::{DaemonStatus, StudyProgress};
use std::net::SocketAddr;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;
use tiny_http::{Header, Method, Request, Response};

/// The live page, built into the binary: no CDN, no assets elsewhere.
pub const PAGE: &str = include_str!("page.html");

/// Which routes a face serves.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Routes {
    Metrics,
    Page,
}

pub struct Server {
    /// Where it listens (the port resolved when 0 was asked).
    pub addr: SocketAddr,
    pub thread: std::thread::JoinHandle<()>,
}

impl Server {
    pub fn bind(
        addr: SocketAddr,
        routes: Routes,
        root: &Path,
        snapshots: Arc<Snapshots>,
        stop: &Arc<AtomicBool>,
    ) -> anyhow::Result<Server> {
        let what = match routes {
            Routes::Metrics => "metrics",
            Routes::Page => "http",
        };
        let (server, bound) = listen(what, addr)?;
        let source = Daemon { root: root.to_path_buf(), snapshots };
        let stop = stop.clone();
        let thread = std::thread::Builder::new()
            .name(format!("raed-obs-{what}"))
            .spawn(move || serve_until(&server, routes, bound, &source, &stop))
            .map_err(|e| anyhow::anyhow!("cannot start the {what} thread: {e}"))?;
        eprintln!(
            "raed: {what} on http://{bound}/{}",
            if routes == Routes::Metrics { "metrics" } else { "" }
        );
        Ok(Server { addr: bound, thread })
    }
}

/// Listens on `addr` for face `what`; returns the server and the address
/// it listens on (the port resolved when 0 was asked).
fn listen(what: &str, addr: SocketAddr) -> anyhow::Result<(tiny_http::Server, SocketAddr)> {
    let server = tiny_http::Server::http(addr)
        .map_err(|e| anyhow::anyhow!("{what} {addr}: cannot listen: {e}"))?;
    let bound = server
        .server_addr()
        .to_ip()
        .ok_or_else(|| anyhow::anyhow!("{what} {addr}: not an IP address"))?;
    Ok((server, bound))
}

/// Serves `routes` from `source`, one request at a time, until `stop`.
fn serve_until(
    server: &tiny_http::Server,
    routes: Routes,
    bound: SocketAddr,
    source: &dyn Source,
    stop: &AtomicBool,
) {
    while !stop.load(Ordering::Acquire) {
        match server.recv_timeout(Duration::from_millis(200)) {
            Ok(Some(req)) => serve(req, routes, bound, source),
            Ok(None) => {}
            Err(e) => {
                eprintln!("raed: {bound}: {e}");
                std::thread::sleep(Duration::from_millis(200));
            }
        }
    }
}

fn header(k: &str, v: &str) -> Header {
    Header::from_bytes(k.as_bytes(), v.as_bytes()).expect("a valid header")
}

/// Whether a `Host` header names the address served (or loopback by name).
fn host_allowed(host: &str, bound: SocketAddr) -> bool {
    let name = match host.rsplit_once(':') {
        Some((h, p)) if p.chars().all(|c| c.is_ascii_digit()) => h,
        _ => host,
    };
    let name = name.trim_start_matches('[').trim_end_matches(']');
    if name.eq_ignore_ascii_case("localhost") {
        return bound.ip().is_loopback();
    }
    match name.parse::<std::net::IpAddr>() {
        Ok(ip) => {
            ip == bound.ip()
                || (bound.ip().is_unspecified())
                || (ip.is_loopback() && bound.ip().is_loopback())
        }
        // A name other than localhost is a name someone else controls;
        // allowed only where the face listens past loopback on purpose.
        Err(_) => !bound.ip().is_loopback(),
    }
}

/// Where a face's answers come from: the daemon itself, or (`raed page`)
/// a daemon's control service, local or remote.
pub trait Source {
    /// The status (`/api/status`; `None`: the daemon did not answer).
    fn status(&self) -> Result<Arc<DaemonStatus>, String>;
    /// `/metrics` (`None`: not served by this face).
    fn metrics(&self) -> Option<Result<String, String>>;
    fn lineage(&self) -> Result<LineageAnswer, String>;
    fn studies(&self) -> Result<Vec<StudyProgress>, String>;
}

/// The daemon's own faces: its status snapshots and its root's files.
struct Daemon {
    root: std::path::PathBuf,
    snapshots: Arc<Snapshots>,
}

const NO_ANSWER: &str = "the daemon's control thread did not answer";

impl Source for Daemon {
    fn status(&self) -> Result<Arc<DaemonStatus>, String> {
        self.snapshots.fresh().ok_or_else(|| NO_ANSWER.to_string())
    }
    fn metrics(&self) -> Option<Result<String, String>> {
        Some(
            self.snapshots
                .fresh()
                .map(|st| super::metrics::render(&st, &super::thread_cpu()))
                .ok_or_else(|| NO_ANSWER.to_string()),
        )
    }
    fn lineage(&self) -> Result<LineageAnswer, String> {
        lineage(&self.root).map_err(|e| e.to_string())
    }
    fn studies(&self) -> Result<Vec<StudyProgress>, String> {
        Ok(read_studies(&self.root))
    }
}

/// A daemon's page through its control service (`raed page`): the same
/// routes, but `/metrics`, for a client with the daemon's credentials.
impl Source for raed_client::ipc::control::Control {
    fn status(&self) -> Result<Arc<DaemonStatus>, String> {
        raed_client::ipc::control::Control::status(self).map(Arc::new).map_err(|e| e.to_string())
    }
    fn metrics(&self) -> Option<Result<String, String>> {
        None
    }
    fn lineage(&self) -> Result<LineageAnswer, String> {
        self.call_as(&ControlRequest::Lineage).map_err(|e| e.to_string())
    }
    fn studies(&self) -> Result<Vec<StudyProgress>, String> {
        self.call_as(&ControlRequest::Studies).map_err(|e| e.to_string())
    }
}

/// The root's lineage as the page shows it, drawn too.
pub fn lineage(root: &Path) -> anyhow::Result<LineageAnswer> {
    let l = raed_client::lineage::Lineage::read(root)?;
    let link = |n: &raed_client::lineage::Node| format!("#archive-row-{}", n.id);
    Ok(LineageAnswer { svg: l.svg(Some(&link)), lineage: serde_json::to_value(&l)? })
}

/// Serves the live page on `addr` (loopback only: the page has no
/// credentials of its own) from `source` until `stop` is set, on this
/// thread: `raed page`.
pub fn serve_page(addr: SocketAddr, source: &dyn Source, stop: &AtomicBool) -> anyhow::Result<()> {
    if !addr.ip().is_loopback() {
        anyhow::bail!(
            "--http {addr}: the page binds loopback only (it has no credentials of its \
            own; reach it through an SSH tunnel)"
        );
    }
    let (server, bound) = listen("http", addr)?;
    eprintln!("raed: page on http://{bound}/");
    serve_until(&server, Routes::Page, bound, source, stop);
    Ok(())
}

fn serve(req: Request, routes: Routes, bound: SocketAddr, source: &dyn Source) {
    let text = |code: u16, body: String| {
        Response::from_string(body)
            .with_status_code(code)
            .with_header(header("Content-Type", "text/plain; charset=utf-8"))
    };
    if !matches!(req.method(), Method::Get | Method::Head) {
        let _ = req.respond(
            text(405, "read-only: GET only\n".into()).with_header(header("Allow", "GET, HEAD")),
        );
        return;
    }
    let host =
        req.headers().iter().find(|h| h.field.equiv("Host")).map(|h| h.value.as_str().to_string());
    if let Some(h) = host.filter(|h| !host_allowed(h, bound)) {
        let _ = req.respond(text(403, format!("Host {h} is not this daemon's address\n")));
        return;
    }
    let path = req.url().split('?').next().unwrap_or("").to_string();
    let response = match (routes, path.as_str()) {
        (_, "/metrics") => match source.metrics() {
            Some(Ok(text)) => Response::from_string(text)
                .with_header(header("Content-Type", super::metrics::CONTENT_TYPE)),
            Some(Err(e)) => text(503, format!("{e}\n")),
            None => text(404, "no /metrics here: scrape the daemon's --metrics\n".into()),
        },
        (Routes::Page, "/") => Response::from_string(PAGE)
            .with_header(header("Content-Type", "text/html; charset=utf-8"))
            .with_header(header(
                "Content-Security-Policy",
                "default-src 'self'; script-src \
                'unsafe-inline'; style-src 'unsafe-inline'; img-src 'self' data:",
            )),
        (Routes::Page, "/api/status") => match source.status() {
            Ok(st) => json(&*st),
            Err(e) => text(503, format!("{e}\n")),
        },
        (Routes::Page, "/api/studies") => match source.studies() {
            Ok(s) => json(&s),
            Err(e) => text(503, format!("{e}\n")),
        },
        (Routes::Page, "/api/lineage") => match source.lineage() {
            Ok(l) => json(&l.lineage),
            Err(e) => text(500, format!("{e}\n")),
        },
        (Routes::Page, "/api/lineage.svg") => match source.lineage() {
            Ok(l) => {
                Response::from_string(l.svg).with_header(header("Content-Type", "image/svg+xml"))
            }
            Err(e) => text(500, format!("{e}\n")),
        },
        _ => text(404, format!("no {path} here\n")),
    };
    let _ = req.respond(response.with_header(header("Cache-Control", "no-store")));
}

/// The most studies the page is shown (the newest), and the largest
/// progress file read.
const STUDIES: usize = 20;
const STUDY_BYTES: u64 = 8 << 20;

/// The studies whose progress files are under the root (`raed run`
/// writes them), the newest first; `live` where the runner is alive and
/// wrote in the last minute. Files that cannot be read or parsed are left
/// out (a runner renames each over the last whole).
pub fn read_studies(root: &Path) -> Vec<StudyProgress> {
    let dir = root.join(raed_client::status::STUDIES_DIR);
    let Ok(rd) = std::fs::read_dir(&dir) else { return Vec::new() };
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64);
    // The newest files by their time of writing, read whole.
    let mut files: Vec<(std::time::SystemTime, std::path::PathBuf)> = rd
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().ends_with(".json"))
        .filter_map(|e| {
            let m = e.metadata().ok().filter(|m| m.is_file() && m.len() <= STUDY_BYTES)?;
            Some((m.modified().ok()?, e.path()))
        })
        .collect();
    files.sort_by_key(|f| std::cmp::Reverse(f.0));
    files.truncate(STUDIES);
    let mut studies: Vec<StudyProgress> = files
        .iter()
        .filter_map(|(_, p)| serde_json::from_slice(&std::fs::read(p).ok()?).ok())
        .collect();
    for s in &mut studies {
        s.live = s.state == "running"
            && raed_client::ipc::process_alive(s.pid)
            && now.saturating_sub(s.updated_unix_ms) < 60_000;
    }
    studies.sort_by_key(|s| std::cmp::Reverse(s.started_unix_ms));
    studies
}

fn json<T: serde::Serialize>(v: &T) -> Response<std::io::Cursor<Vec<u8>>> {
    let body = serde_json::to_vec(v).unwrap_or_default();
    Response::from_data(body).with_header(header("Content-Type", "application/json"))
}

#[cfg(test)]
mod tests {
    use super::host_allowed;

    #[test]
    fn a_rebound_name_is_refused_on_loopback() {
        let lo = "127.0.0.1:9464".parse().unwrap();
        assert!(host_allowed("127.0.0.1:9464", lo));
        assert!(host_allowed("localhost:9464", lo));
        assert!(host_allowed("[::1]:9464", lo));
        assert!(!host_allowed("evil.example:9464", lo));
        assert!(!host_allowed("10.0.0.1", lo));
        let any = "0.0.0.0:9464".parse().unwrap();
        assert!(host_allowed("monitoring.lab:9464", any));
    }
}
