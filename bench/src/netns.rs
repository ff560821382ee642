//! Two network namespaces joined by a veth pair: two hosts on one machine,
//! for the remote benchmark and the fault tests across hosts (root and
//! iproute2 needed). Removed on drop.

use std::process::{Command, Stdio};

/// Namespaces `a` (address `ip_a`) and `b` (`ip_b`), one /24 on a veth pair.
pub struct Netns {
    pub a: String,
    pub b: String,
    pub ip_a: String,
    pub ip_b: String,
    veth_a: String,
}

fn ip(args: &[&str]) -> bool {
    Command::new("ip").args(args).stderr(Stdio::null()).status().is_ok_and(|s| s.success())
}

impl Netns {
    /// Makes the pair, named after `tag` and this process (what a run
    /// killed midway left under the same names goes first). Err: why it
    /// cannot be made here.
    pub fn new(tag: &str) -> Result<Netns, String> {
        let n = (std::process::id() % 200) + 20;
        let (a, b) = (format!("raed-{tag}-a{n}"), format!("raed-{tag}-b{n}"));
        let t = tag.get(..1).unwrap_or("x");
        let (veth_a, veth_b) = (format!("rv{n}{t}a"), format!("rv{n}{t}b"));
        let (ip_a, ip_b) = (format!("10.77.{n}.1"), format!("10.77.{n}.2"));
        let _ =
            (ip(&["netns", "del", &a]), ip(&["netns", "del", &b]), ip(&["link", "del", &veth_a]));
        let ok = ip(&["netns", "add", &a])
            && ip(&["netns", "add", &b])
            && ip(&["link", "add", &veth_a, "type", "veth", "peer", "name", &veth_b])
            && ip(&["link", "set", &veth_a, "netns", &a])
            && ip(&["link", "set", &veth_b, "netns", &b])
            && ip(&["-n", &a, "addr", "add", &format!("{ip_a}/24"), "dev", &veth_a])
            && ip(&["-n", &b, "addr", "add", &format!("{ip_b}/24"), "dev", &veth_b])
            && ip(&["-n", &a, "link", "set", &veth_a, "up"])
            && ip(&["-n", &b, "link", "set", &veth_b, "up"])
            && ip(&["-n", &a, "link", "set", "lo", "up"])
            && ip(&["-n", &b, "link", "set", "lo", "up"]);
        let ns = Netns { a, b, ip_a, ip_b, veth_a };
        if !ok {
            return Err(
                "network namespaces cannot be made here (root and iproute2 are needed)".into()
            );
        }
        Ok(ns)
    }

    /// Takes the link down (a cut cable) or up again.
    pub fn link(&self, up: bool) -> bool {
        ip(&["-n", &self.a, "link", "set", &self.veth_a, if up { "up" } else { "down" }])
    }

    /// A command that runs `program` in namespace `ns`.
    pub fn command(ns: &str, program: impl AsRef<std::ffi::OsStr>) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", ns]).arg(program);
        c
    }
}

impl Drop for Netns {
    fn drop(&mut self) {
        let _ = ip(&["netns", "del", &self.a]);
        let _ = ip(&["netns", "del", &self.b]);
    }
}
