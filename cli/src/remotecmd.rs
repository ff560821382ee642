//! `raed remote`: the daemon's TLS credentials (`init`) and a client's
//! (`client`), for daemons that listen on `tls/HOST:PORT`.

use anyhow::{anyhow, Result};
use raed_client::remote::Role;
use raed_server::credentials;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

#[derive(clap::Subcommand, Debug)]
pub enum RemoteCommand {
    /// Create the root's CA and the daemon's certificate (under
    /// ROOT/remote, owner-only), for `raed start --listen tls/HOST:PORT`.
    Init {
        /// A host name or address clients reach the daemon by (repeatable;
        /// default: localhost, loopback, the host name and every IPv4
        /// address of this host's interfaces).
        #[arg(long = "host")]
        hosts: Vec<String>,
        /// Replace existing credentials (every client issued by them stops
        /// working).
        #[arg(long)]
        force: bool,
    },
    /// Issue a client's credentials (one role each) into DIR.
    Client {
        /// The client's name (1-64 of [A-Za-z0-9_.-]).
        name: String,
        /// actor (publish steps, read params), learner (open streams,
        /// publish params) or admin (control: create, close, status).
        #[arg(long)]
        role: String,
        /// The directory to write them into (created owner-only).
        #[arg(long)]
        out: PathBuf,
        /// Days the certificate is valid (default 365).
        #[arg(long, default_value_t = 365)]
        days: u32,
    },
}

pub fn run(root: &Path, command: &RemoteCommand) -> Result<ExitCode> {
    match command {
        RemoteCommand::Init { hosts, force } => {
            let hosts = if hosts.is_empty() { credentials::default_hosts() } else { hosts.clone() };
            let d = credentials::init(root, &hosts, *force)?;
            println!("raed: a CA and the daemon's certificate in {}", d.display());
            println!("  the certificate covers: {}", hosts.join(", "));
            println!(
                "  start the daemon with: raed start --root {} --listen tls/HOST:7447",
                root.display()
            );
            println!(
                "  then issue each client's: raed remote client NAME --role \
                actor|learner|admin --out DIR --root {}",
                root.display()
            );
        }
        RemoteCommand::Client { name, role, out, days } => {
            let r = Role::parse(role)
                .ok_or_else(|| anyhow!("--role {role}: one of actor, learner, admin"))?;
            let c = credentials::issue(root, name, r, out, *days)?;
            println!(
                "raed: credentials of `{}` (role {}, common name {}) in {}",
                c.name,
                r.name(),
                c.cn,
                out.display()
            );
            println!("  give them to the client's host, owner-only, e.g.:");
            println!(
                "    scp -r {} CLIENT-HOST:.raed-credentials && ssh CLIENT-HOST chmod -R \
                go-rwx .raed-credentials",
                out.display()
            );
            println!(
                "  and there: export RAED_CREDENTIALS=~/.raed-credentials \
                RAED_CONNECT=tls/DAEMON-HOST:7447"
            );
            println!(
                "  a running daemon takes a new client at its next start (it reads the \
                register then)"
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}
