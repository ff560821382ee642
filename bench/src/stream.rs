//! The remote benchmark's physical references: one TCP stream of the same
//! bytes on the same link, plain or under TLS 1.3 with client certificates
//! (rustls with ring's AES-GCM, what Zenoh's TLS link runs, and the
//! daemon's own credentials), in the figure's direction. Its two ends are
//! `raed bench-role link ...` processes, one in each namespace; the end in
//! the daemon's namespace listens (for TLS: it is the server), whichever
//! way the bytes go.

use crate::netns::Netns;
use anyhow::{anyhow, bail, Context, Result};
use rustls::pki_types::pem::PemObject;
use rustls::pki_types::{CertificateDer, PrivateKeyDer, ServerName};
use serde_json::{json, Value};
use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, ExitCode, Stdio};
use std::sync::Arc;
use std::time::Instant;

/// The worker role of [`role`].
pub(crate) const ROLES: &[&str] = &["link"];

/// The port the reference streams use in the daemon's namespace.
const PORT: u16 = 7446;

/// What the reference stream runs on.
#[derive(Clone, Copy, Debug)]
pub enum Layer<'a> {
    Tcp,
    /// TLS: the server's credentials (a root's `remote/`: `ca.pem`,
    /// `server.pem`, `server.key`) and a client's (`ca.pem`, `cert.pem`,
    /// `key.pem`, as `raed remote client` writes them).
    Tls {
        server: &'a Path,
        client: &'a Path,
    },
}

/// What one reference stream measured.
pub struct Measured {
    /// From the first byte the receiver reads to its last.
    pub gbps: f64,
    /// The TLS cipher suite negotiated (None for plain TCP).
    pub cipher_suite: Option<String>,
}

/// One stream of `bytes` across `net`, from namespace `a` (the daemon's)
/// to `b` if `a_sends`, else from `b` to `a`.
pub fn measure(net: &Netns, a_sends: bool, bytes: u64, layer: Layer) -> Result<Measured> {
    let addr = format!("{}:{PORT}", net.ip_a);
    let (way_a, way_b) = if a_sends { ("send", "receive") } else { ("receive", "send") };
    let args = |how: &str, way: &str, creds: Option<&Path>| {
        let mut v =
            vec!["link".to_string(), how.into(), addr.clone(), way.into(), bytes.to_string()];
        if let Some(d) = creds {
            v.push("tls".into());
            v.push(d.display().to_string());
        }
        v
    };
    let (creds_a, creds_b) = match layer {
        Layer::Tcp => (None, None),
        Layer::Tls { server, client } => (Some(server), Some(client)),
    };
    let mut listener = spawn_in(&net.a, &args("listen", way_a, creds_a))?;
    let mut out_a = listener.stdout.take().context("the listener's stdout")?;
    let mut ready = [0u8; 10];
    out_a.read_exact(&mut ready).context("the listener did not start")?;
    let connector = spawn_in(&net.b, &args("connect", way_b, creds_b))?;
    let out_b = connector.wait_with_output()?;
    if !out_b.status.success() {
        // It may have failed before the listener accepted it: the listener
        // would wait for it for ever.
        let _ = listener.kill();
        let _ = listener.wait();
        bail!("the {layer:?} reference stream failed on the connecting end");
    }
    let mut rest_a = String::new();
    out_a.read_to_string(&mut rest_a)?;
    if !listener.wait()?.success() {
        bail!("the {layer:?} reference stream failed on the listening end");
    }
    let text = if a_sends { String::from_utf8_lossy(&out_b.stdout).into_owned() } else { rest_a };
    let v: Value = serde_json::from_str(text.trim()).context("the receiver's result")?;
    let secs = v["seconds"].as_f64().unwrap_or(0.0).max(1e-9);
    Ok(Measured {
        gbps: v["bytes"].as_u64().unwrap_or(0) as f64 / secs / 1e9,
        cipher_suite: v["cipher_suite"].as_str().map(str::to_string),
    })
}

/// This binary in the worker role `args`, in namespace `ns`.
fn spawn_in(ns: &str, args: &[String]) -> Result<Child> {
    Ok(Netns::command(ns, std::env::current_exe()?)
        .arg("bench-role")
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()?)
}

/// `link listen|connect ADDR send|receive BYTES [tls DIR]`: one end of the
/// reference stream. The listening end prints `listening` once it is
/// bound; the receiving end reads BYTES and prints them with the seconds
/// from its first byte to its last; the sending end writes BYTES in 1 MiB
/// writes.
pub fn role(args: &[String]) -> Result<ExitCode> {
    let usage = || anyhow!("link listen|connect ADDR send|receive BYTES [tls DIR]");
    let [_, how, addr, way, bytes, rest @ ..] = args else { return Err(usage()) };
    let bytes: u64 = bytes.parse().map_err(|_| usage())?;
    let tls = match rest {
        [] => None,
        [t, dir] if t == "tls" => Some(PathBuf::from(dir)),
        _ => return Err(usage()),
    };
    let tcp = match how.as_str() {
        "listen" => {
            let l = TcpListener::bind(addr)?;
            println!("listening");
            std::io::stdout().flush()?;
            l.accept()?.0
        }
        "connect" => TcpStream::connect(addr)?,
        _ => return Err(usage()),
    };
    let (got, suite) = match (&tls, how.as_str()) {
        (None, _) => (transfer(&mut { tcp }, way, bytes)?, None),
        (Some(d), "listen") => {
            let c = rustls::ServerConnection::new(server_config(d)?)?;
            let mut s = rustls::StreamOwned::new(c, tcp);
            (transfer(&mut s, way, bytes)?, s.conn.negotiated_cipher_suite())
        }
        (Some(d), _) => {
            let host = addr.rsplit_once(':').map_or(addr.as_str(), |(h, _)| h);
            let name = ServerName::try_from(host.to_string())?;
            let c = rustls::ClientConnection::new(client_config(d)?, name)?;
            let mut s = rustls::StreamOwned::new(c, tcp);
            (transfer(&mut s, way, bytes)?, s.conn.negotiated_cipher_suite())
        }
    };
    if let Some(seconds) = got {
        let suite = suite.map(|s| format!("{:?}", s.suite()));
        println!("{}", json!({ "bytes": bytes, "seconds": seconds, "cipher_suite": suite }));
    }
    Ok(ExitCode::SUCCESS)
}

/// Sends or receives `bytes` on `s`; the receiver's seconds from its first
/// byte to its last. The receiver answers one byte once it has them all,
/// and the sender waits for it before it goes.
fn transfer<S: Read + Write>(s: &mut S, way: &str, bytes: u64) -> Result<Option<f64>> {
    let mut buf = vec![7u8; 1 << 20];
    match way {
        "send" => {
            let mut left = bytes;
            while left > 0 {
                let k = left.min(buf.len() as u64) as usize;
                s.write_all(&buf[..k])?;
                left -= k as u64;
            }
            s.flush()?;
            let mut done = [0u8; 1];
            let _ = s.read(&mut done);
            Ok(None)
        }
        "receive" => {
            let mut got = s.read(&mut buf)? as u64;
            let t = Instant::now();
            while got < bytes {
                match s.read(&mut buf)? {
                    0 => bail!("the stream ended after {got} of {bytes} bytes"),
                    k => got += k as u64,
                }
            }
            let seconds = t.elapsed().as_secs_f64();
            s.write_all(b"k")?;
            s.flush()?;
            Ok(Some(seconds))
        }
        other => bail!("link: `{other}` is neither send nor receive"),
    }
}

/// ring's provider, as Zenoh's TLS link (third_party/zenoh-link-tls) has
/// it: deprecated in rustls for its lack of post-quantum key exchange,
/// which changes the handshake, not the bulk cipher measured here.
#[allow(deprecated)]
fn provider() -> Arc<rustls::crypto::CryptoProvider> {
    Arc::new(rustls::crypto::ring::default_provider())
}

fn certs(path: &Path) -> Result<Vec<CertificateDer<'static>>> {
    CertificateDer::pem_file_iter(path)
        .and_then(|i| i.collect::<Result<Vec<_>, _>>())
        .map_err(|e| anyhow!("{}: {e}", path.display()))
}

fn key(path: &Path) -> Result<PrivateKeyDer<'static>> {
    PrivateKeyDer::from_pem_file(path).map_err(|e| anyhow!("{}: {e}", path.display()))
}

fn roots(dir: &Path) -> Result<rustls::RootCertStore> {
    let mut r = rustls::RootCertStore::empty();
    for c in certs(&dir.join("ca.pem"))? {
        r.add(c)?;
    }
    Ok(r)
}

/// TLS 1.3, client certificates of the CA required, as the daemon.
fn server_config(dir: &Path) -> Result<Arc<rustls::ServerConfig>> {
    let verifier =
        rustls::server::WebPkiClientVerifier::builder_with_provider(roots(dir)?.into(), provider())
            .build()?;
    let c = rustls::ServerConfig::builder_with_provider(provider())
        .with_protocol_versions(&[&rustls::version::TLS13])?
        .with_client_cert_verifier(verifier)
        .with_single_cert(certs(&dir.join("server.pem"))?, key(&dir.join("server.key"))?)?;
    Ok(Arc::new(c))
}

fn client_config(dir: &Path) -> Result<Arc<rustls::ClientConfig>> {
    let c = rustls::ClientConfig::builder_with_provider(provider())
        .with_protocol_versions(&[&rustls::version::TLS13])?
        .with_root_certificates(roots(dir)?)
        .with_client_auth_cert(certs(&dir.join("cert.pem"))?, key(&dir.join("key.pem"))?)?;
    Ok(Arc::new(c))
}
