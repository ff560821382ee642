//! `raed import FORMAT SOURCE` and `raed export FORMAT ARCHIVE DEST`: the
//! field's datasets into raed archives and back, through the formats' own
//! libraries (h5py for D4RL's HDF5 layout, Minari for Minari datasets,
//! TensorFlow Datasets for RLDS),
//! which the Python package `raed` drives (`python/raed/datasets.py`; the
//! archive itself is written by this crate's archive writer, linked into
//! that package). This command runs that module with the project's Python.

use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};
use std::process::{Command, ExitCode};

/// The Python that has the package `raed`, h5py and Minari, by this rule
/// (docs/DATASETS.md): `$RAED_PYTHON` when set; else the virtual
/// environment beside the running binary, `venv/bin/python` in its folder
/// or in the folder above it (an install's `PREFIX/bin/raed` beside
/// `PREFIX/venv`); else `python3` from `PATH`. Never the build tree's.
fn python() -> PathBuf {
    let exe = std::env::current_exe().ok();
    python_by_rule(std::env::var_os("RAED_PYTHON"), exe.as_deref(), |p| p.is_file())
}

fn python_by_rule(
    var: Option<std::ffi::OsString>,
    exe: Option<&Path>,
    exists: impl Fn(&Path) -> bool,
) -> PathBuf {
    if let Some(p) = var.filter(|p| !p.is_empty()) {
        return PathBuf::from(p);
    }
    let dir = exe.and_then(Path::parent);
    let beside = dir.into_iter().flat_map(|d| [Some(d), d.parent()]).flatten();
    for d in beside {
        let venv = d.join("venv/bin/python");
        if exists(&venv) {
            return venv;
        }
    }
    PathBuf::from("python3")
}

/// Runs `raed.datasets` with `command` (`import` or `export`) and `args`.
pub fn run(root: &Path, command: &str, args: &[String]) -> Result<ExitCode> {
    let py = python();
    let check = Command::new(&py).args(["-c", "import raed.datasets, h5py, minari"]).output();
    match check {
        Ok(o) if o.status.success() => {}
        Ok(o) => bail!(
            "raed {command} needs the Python package raed with h5py and Minari, which {} lacks \
                ({}); scripts/setup.sh installs them into .deps/venv, or set RAED_PYTHON",
            py.display(),
            String::from_utf8_lossy(&o.stderr).trim().lines().last().unwrap_or_default()
        ),
        Err(e) => bail!(
            "raed {command}: cannot run {} ({e}); scripts/setup.sh makes .deps/venv, \
            or set RAED_PYTHON",
            py.display()
        ),
    }
    let status = Command::new(&py)
        .args(["-m", "raed.datasets", "--root"])
        .arg(root)
        .arg(command)
        .args(args)
        .status()
        .with_context(|| format!("cannot run {}", py.display()))?;
    Ok(match status.code() {
        Some(0) => ExitCode::SUCCESS,
        Some(c) => ExitCode::from(c.clamp(1, 255) as u8),
        None => ExitCode::from(2),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_python_is_found_by_the_rule() {
        let exe = Path::new("/opt/raed/bin/raed");
        let none = |_: &Path| false;
        let var = Some("/usr/bin/python3.12".into());
        assert_eq!(python_by_rule(var, Some(exe), |_| true), Path::new("/usr/bin/python3.12"));
        let beside = |p: &Path| p == Path::new("/opt/raed/bin/venv/bin/python");
        assert_eq!(
            python_by_rule(None, Some(exe), beside),
            Path::new("/opt/raed/bin/venv/bin/python")
        );
        let above = |p: &Path| p == Path::new("/opt/raed/venv/bin/python");
        assert_eq!(python_by_rule(None, Some(exe), above), Path::new("/opt/raed/venv/bin/python"));
        assert_eq!(python_by_rule(Some("".into()), Some(exe), none), Path::new("python3"));
        assert_eq!(python_by_rule(None, None, none), Path::new("python3"));
    }
}
