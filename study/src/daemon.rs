//! The daemon a study runs on: the root's own, or one it starts and stops.

use crate::child::{terminate, wait_for};
use anyhow::{bail, Context, Result};
use raed_client::ipc::control::{Control, ControlRequest};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The daemon a study uses: one already running on the root, or one it
/// starts (and stops at the end).
pub(crate) struct DaemonHandle {
    child: Option<Child>,
    root: PathBuf,
}

impl DaemonHandle {
    /// `http`: the live page's address for a daemon it starts (`raed start
    /// --http`); a daemon already running keeps its own, said so.
    pub(crate) fn ensure(root: &Path, log: &Path, http: Option<&str>) -> Result<DaemonHandle> {
        if status_ok(root) {
            if let Some(h) = http {
                eprintln!(
                    "raed run: a daemon already runs on {}: --http {h} is not used (its own \
                    page, if any, shows the study)",
                    root.display()
                );
            }
            return Ok(DaemonHandle { child: None, root: root.to_path_buf() });
        }
        std::fs::create_dir_all(root)?;
        let mut cmd = Command::new(std::env::current_exe()?);
        cmd.arg("start").arg("--root").arg(root);
        if let Some(h) = http {
            cmd.arg("--http").arg(h);
        }
        let mut child = cmd
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(log)?)
            .process_group(0)
            .spawn()
            .context("cannot start the daemon")?;
        let deadline = Instant::now() + Duration::from_secs(30);
        while !status_ok(root) {
            if let Some(st) = child.try_wait()? {
                bail!("the daemon exited ({st}) at start; see {}", log.display());
            }
            if Instant::now() > deadline {
                let _ = child.kill();
                bail!("the daemon did not answer within 30 s; see {}", log.display());
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        Ok(DaemonHandle { child: Some(child), root: root.to_path_buf() })
    }

    /// Where the daemon's live page is, if it serves one.
    pub(crate) fn page(&self) -> Option<String> {
        Control::connect(&self.root).and_then(|c| c.status()).ok()?.daemon.http
    }

    pub(crate) fn stop(&mut self) {
        if let Some(mut c) = self.child.take() {
            if let Ok(ctl) = Control::connect(&self.root) {
                let _ = ctl.call(&ControlRequest::Shutdown);
            }
            if wait_for(&mut c, Duration::from_secs(30)).is_none() {
                terminate(&mut c, Duration::from_secs(10));
            }
        }
    }
}

impl Drop for DaemonHandle {
    fn drop(&mut self) {
        self.stop();
    }
}

fn status_ok(root: &Path) -> bool {
    Control::connect(root).and_then(|c| c.status()).is_ok()
}
