//! Child processes that raed's commands (the study runner, the benchmarks)
//! and its tests start, stopped so that none outlives its parent's use of
//! it: one definition of "stop a child" for all of them.

use std::process::{Child, ExitStatus};
use std::time::{Duration, Instant};

/// Waits up to `limit` for `c` to exit; `None` if it is still running (or
/// cannot be waited for).
pub fn wait_for(c: &mut Child, limit: Duration) -> Option<ExitStatus> {
    let deadline = Instant::now() + limit;
    loop {
        match c.try_wait() {
            Ok(Some(s)) => return Some(s),
            Ok(None) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(20)),
            _ => return None,
        }
    }
}

/// Sends `c` SIGTERM (its clean stop) unless it has exited already.
pub fn sigterm(c: &mut Child) {
    if let Ok(None) = c.try_wait() {
        // SAFETY: kill(2) with our own child's pid; it has not been reaped
        // (try_wait above), so the pid cannot name another process.
        unsafe { libc::kill(c.id() as libc::pid_t, libc::SIGTERM) };
    }
}

/// Stops `c`: SIGTERM (its clean stop), then SIGKILL once `grace` has
/// passed (at once for a zero grace); reaps it.
pub fn terminate(c: &mut Child, grace: Duration) {
    if let Ok(Some(_)) = c.try_wait() {
        return;
    }
    if !grace.is_zero() {
        sigterm(c);
        if wait_for(c, grace).is_some() {
            return;
        }
    }
    let _ = c.kill();
    let _ = c.wait();
}

/// A child stopped by [`terminate`] when dropped.
pub struct ChildGuard {
    pub child: Child,
    grace: Duration,
}

impl ChildGuard {
    /// `grace`: how long a SIGTERM may take before SIGKILL (zero: SIGKILL).
    pub fn new(child: Child, grace: Duration) -> ChildGuard {
        ChildGuard { child, grace }
    }
}

impl Drop for ChildGuard {
    fn drop(&mut self) {
        terminate(&mut self.child, self.grace);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::process::ExitStatusExt;
    use std::process::Command;

    /// Whether process `pid` ignores SIGTERM (its `SigIgn` mask in /proc).
    fn ignores_sigterm(pid: u32) -> bool {
        let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
        let mask =
            status.lines().find_map(|l| l.strip_prefix("SigIgn:")).map(str::trim).unwrap_or("0");
        u64::from_str_radix(mask, 16).unwrap_or(0) & (1 << (libc::SIGTERM - 1)) != 0
    }

    #[test]
    fn children_stop_with_sigterm_or_else_sigkill() {
        // A child that stops on SIGTERM gets SIGTERM.
        let mut c = Command::new("sleep").arg("30").spawn().unwrap();
        terminate(&mut c, Duration::from_secs(30));
        assert_eq!(c.wait().unwrap().signal(), Some(libc::SIGTERM));
        // One that ignores it is killed once the grace has passed.
        let mut c = Command::new("sh").args(["-c", "trap '' TERM; exec sleep 30"]).spawn().unwrap();
        let until = Instant::now() + Duration::from_secs(10);
        while !ignores_sigterm(c.id()) && Instant::now() < until {
            std::thread::sleep(Duration::from_millis(5));
        }
        assert!(ignores_sigterm(c.id()), "the child never ignored SIGTERM");
        terminate(&mut c, Duration::from_millis(200));
        assert_eq!(c.wait().unwrap().signal(), Some(libc::SIGKILL));
        // A guard with no grace kills at once when dropped; its child is reaped.
        let g = ChildGuard::new(Command::new("sleep").arg("30").spawn().unwrap(), Duration::ZERO);
        let pid = g.child.id();
        drop(g);
        assert!(
            !std::path::Path::new(&format!("/proc/{pid}")).exists(),
            "the child was not reaped"
        );
    }
}
