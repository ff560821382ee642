//! The daemon's TLS credentials and the client credentials it issues
//! (`raed remote init`, `raed remote client`). Everything lives under
//! `<root>/remote/` (owner-only): the CA (`ca.pem`, `ca.key`, `ca.json`
//! with its name), the daemon's certificate for its hosts (`server.pem`,
//! `server.key`) and the register of issued clients (`clients.json`:
//! name, role, certificate common name, expiry), from which the daemon
//! builds Zenoh's access control at start. A client's certificate names
//! its role in its common name (`raed-<role>-<name>`); removing a client
//! from the register and restarting the daemon revokes it.

use anyhow::{anyhow, bail, Context, Result};
use raed_client::remote::{ClientFile, Role, ServerTls};
use rcgen::{
    BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair,
    KeyUsagePurpose,
};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The credentials directory of a root.
pub fn dir(root: &Path) -> PathBuf {
    root.join("remote")
}

/// One issued client, as the register keeps it.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Client {
    pub name: String,
    pub role: Role,
    /// The certificate's common name (what the access control matches).
    pub cn: String,
    /// Expiry, in seconds since the Unix epoch.
    pub not_after: i64,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct CaFile {
    /// The CA's common name (its certificate is rebuilt from it to sign).
    cn: String,
}

fn write_private(path: &Path, text: &str) -> Result<()> {
    use std::io::Write;
    use std::os::unix::fs::OpenOptionsExt;
    let tmp = path.with_extension("tmp");
    let _ = std::fs::remove_file(&tmp);
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o600)
        .open(&tmp)
        .with_context(|| format!("cannot write {}", tmp.display()))?;
    f.write_all(text.as_bytes())?;
    f.sync_all()?;
    std::fs::rename(&tmp, path).with_context(|| format!("cannot write {}", path.display()))?;
    Ok(())
}

fn private_dir(d: &Path) -> Result<()> {
    use std::os::unix::fs::DirBuilderExt;
    std::fs::DirBuilder::new()
        .recursive(true)
        .mode(0o700)
        .create(d)
        .with_context(|| format!("cannot create {}", d.display()))
}

fn ca_params(cn: &str) -> CertificateParams {
    let mut p = CertificateParams::default();
    p.distinguished_name.push(DnType::CommonName, cn);
    p.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    p.key_usages = vec![
        KeyUsagePurpose::KeyCertSign,
        KeyUsagePurpose::CrlSign,
        KeyUsagePurpose::DigitalSignature,
    ];
    p
}

fn random_hex() -> Result<String> {
    let raw = raed_client::rng::os_random::<8>()?;
    Ok(raw.iter().map(|b| format!("{b:02x}")).collect())
}

/// The host names and addresses a daemon's certificate covers by default:
/// loopback, the host name, and every IPv4 address of its interfaces.
pub fn default_hosts() -> Vec<String> {
    let mut hosts = vec!["localhost".to_string(), "127.0.0.1".into(), "::1".into()];
    if let Ok(h) = std::fs::read_to_string("/proc/sys/kernel/hostname") {
        let h = h.trim();
        if !h.is_empty() {
            hosts.push(h.to_string());
        }
    }
    for a in interface_addresses() {
        if !hosts.contains(&a) {
            hosts.push(a);
        }
    }
    hosts
}

/// The IPv4 addresses of this host's interfaces.
fn interface_addresses() -> Vec<String> {
    let mut out = Vec::new();
    let mut head: *mut libc::ifaddrs = std::ptr::null_mut();
    // SAFETY: getifaddrs fills `head` with a list freed below.
    if unsafe { libc::getifaddrs(&mut head) } != 0 {
        return out;
    }
    let mut at = head;
    while !at.is_null() {
        // SAFETY: `at` is a node of the list getifaddrs returned.
        let ifa = unsafe { &*at };
        if !ifa.ifa_addr.is_null() {
            // SAFETY: ifa_addr points to a sockaddr of its family.
            let family = unsafe { (*ifa.ifa_addr).sa_family };
            if i32::from(family) == libc::AF_INET {
                // SAFETY: an AF_INET address is a sockaddr_in.
                let sin = unsafe { &*(ifa.ifa_addr as *const libc::sockaddr_in) };
                let ip = std::net::Ipv4Addr::from(u32::from_be(sin.sin_addr.s_addr));
                out.push(ip.to_string());
            }
        }
        at = ifa.ifa_next;
    }
    // SAFETY: `head` came from getifaddrs and is freed once.
    unsafe { libc::freeifaddrs(head) };
    out
}

/// `raed remote init`: a new CA and the daemon's certificate for `hosts`,
/// under `<root>/remote/`. Refuses to replace existing credentials (every
/// client issued by them would stop working) unless `force`.
pub fn init(root: &Path, hosts: &[String], force: bool) -> Result<PathBuf> {
    let d = dir(root);
    if d.join("ca.key").exists() && !force {
        bail!(
            "{} already holds a CA: every client issued by it would stop working if it were \
            replaced (pass --force to do it)",
            d.display()
        );
    }
    if hosts.is_empty() {
        bail!("the daemon's certificate needs at least one host name or address");
    }
    private_dir(root)?;
    private_dir(&d)?;
    let cn = format!("raed CA {}", random_hex()?);
    let ca_key = KeyPair::generate()?;
    let ca = ca_params(&cn).self_signed(&ca_key)?;
    let mut sp = CertificateParams::new(hosts.to_vec())
        .map_err(|e| anyhow!("the daemon's hosts {hosts:?}: {e}"))?;
    sp.distinguished_name.push(DnType::CommonName, "raed-daemon");
    sp.extended_key_usages = vec![ExtendedKeyUsagePurpose::ServerAuth];
    let server_key = KeyPair::generate()?;
    let issuer = Issuer::new(ca_params(&cn), &ca_key);
    let server = sp.signed_by(&server_key, &issuer)?;
    write_private(&d.join("ca.key"), &ca_key.serialize_pem())?;
    write_private(&d.join("ca.pem"), &ca.pem())?;
    write_private(&d.join("ca.json"), &serde_json::to_string(&CaFile { cn })?)?;
    write_private(&d.join("server.key"), &server_key.serialize_pem())?;
    write_private(&d.join("server.pem"), &server.pem())?;
    write_private(&d.join("clients.json"), "[]")?;
    Ok(d)
}

fn clients(root: &Path) -> Result<Vec<Client>> {
    let p = dir(root).join("clients.json");
    let text =
        std::fs::read_to_string(&p).with_context(|| format!("cannot read {}", p.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{} is damaged", p.display()))
}

/// Client names: 1-64 characters of [A-Za-z0-9_.-].
fn valid_name(name: &str) -> bool {
    raed_client::ipc::valid_experiment_name(name)
}

/// `raed remote client`: a certificate of `role` for client `name`, valid
/// for `days`, written with the CA's certificate into `out` (created
/// owner-only); recorded in the register. Issuing a name again replaces
/// its certificate and role.
pub fn issue(root: &Path, name: &str, role: Role, out: &Path, days: u32) -> Result<Client> {
    if days == 0 || days > 36_500 {
        bail!("--days {days}: must be in 1..=36500");
    }
    let now = time::OffsetDateTime::now_utc().unix_timestamp();
    issue_valid(root, name, role, out, now - 5 * 60, now + i64::from(days) * 86_400)
}

/// `issue`, valid from `not_before` to `not_after` (unix seconds; a
/// certificate that has expired, or is not valid yet, is what a test of
/// the refusals needs).
pub fn issue_valid(
    root: &Path,
    name: &str,
    role: Role,
    out: &Path,
    not_before: i64,
    not_after: i64,
) -> Result<Client> {
    let at = |t: i64| {
        time::OffsetDateTime::from_unix_timestamp(t)
            .with_context(|| format!("{t} is no time a certificate can hold"))
    };
    let (not_before, not_after) = (at(not_before)?, at(not_after)?);
    if !valid_name(name) {
        bail!("client name `{name}`: 1-64 characters of A-Z a-z 0-9 _ . -");
    }
    let d = dir(root);
    let (key, ca, meta) = (d.join("ca.key"), d.join("ca.pem"), d.join("ca.json"));
    if !key.exists() {
        bail!("{} has no CA: run `raed remote init --root {}` first", d.display(), root.display());
    }
    let ca_key = KeyPair::from_pem(&std::fs::read_to_string(&key)?)
        .with_context(|| format!("{} is damaged", key.display()))?;
    let ca_meta: CaFile = serde_json::from_str(&std::fs::read_to_string(&meta)?)
        .with_context(|| format!("{} is damaged", meta.display()))?;
    let cn = format!("raed-{}-{name}", role.name());
    let mut p = CertificateParams::default();
    p.distinguished_name.push(DnType::CommonName, cn.as_str());
    p.extended_key_usages = vec![ExtendedKeyUsagePurpose::ClientAuth];
    p.not_before = not_before;
    p.not_after = not_after;
    let client_key = KeyPair::generate()?;
    let cert = p.signed_by(&client_key, &Issuer::new(ca_params(&ca_meta.cn), &ca_key))?;
    private_dir(out)?;
    write_private(&out.join("key.pem"), &client_key.serialize_pem())?;
    write_private(&out.join("cert.pem"), &cert.pem())?;
    write_private(&out.join("ca.pem"), &std::fs::read_to_string(&ca)?)?;
    write_private(
        &out.join("client.json"),
        &serde_json::to_string(&ClientFile { name: name.to_string(), role })?,
    )?;
    let client =
        Client { name: name.to_string(), role, cn, not_after: p.not_after.unix_timestamp() };
    let mut all = clients(root)?;
    all.retain(|c| c.name != name);
    all.push(client.clone());
    write_private(&d.join("clients.json"), &serde_json::to_string_pretty(&all)?)?;
    Ok(client)
}

/// The daemon's TLS, for a `tls/` endpoint: refused without `raed remote
/// init`. Clients whose certificates have expired are left out of the
/// access control (TLS refuses them anyway).
pub fn server_tls(root: &Path) -> Result<ServerTls> {
    let d = dir(root);
    for f in ["ca.pem", "server.pem", "server.key", "clients.json"] {
        if !d.join(f).is_file() {
            bail!(
                "a tls/ endpoint needs the daemon's credentials, and {} has no {f}: run `raed \
                remote init --root {}`",
                d.display(),
                root.display()
            );
        }
    }
    let now = time::OffsetDateTime::now_utc().unix_timestamp();
    Ok(ServerTls {
        ca: d.join("ca.pem"),
        cert: d.join("server.pem"),
        key: d.join("server.key"),
        clients: clients(root)?
            .into_iter()
            .filter(|c| c.not_after > now)
            .map(|c| (c.cn, c.role))
            .collect(),
    })
}
