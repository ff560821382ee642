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

/// The Python that has the package `raed`, h5py and Minari: `$RAED_PYTHON`,
/// else the project's virtual environment (scripts/setup.sh), else
/// `python3`.
fn python() -> PathBuf {
    if let Some(p) = std::env::var_os("RAED_PYTHON") {
        return PathBuf::from(p);
    }
    let venv = Path::new(env!("CARGO_MANIFEST_DIR")).join("../.deps/venv/bin/python");
    if venv.is_file() {
        return venv;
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
            "raed {command} needs the Python package raed with h5py and Minari, which {} lacks ({}); scripts/setup.sh installs them into .deps/venv, or set RAED_PYTHON",
            py.display(),
            String::from_utf8_lossy(&o.stderr).trim().lines().last().unwrap_or_default()
        ),
        Err(e) => bail!("raed {command}: cannot run {} ({e}); scripts/setup.sh makes .deps/venv, or set RAED_PYTHON", py.display()),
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
