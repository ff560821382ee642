//! Checkpoint files shared by the agents: each network as a burnpack file
//! (`NAME.bpk`), each optimiser's state (`optim-NAME.bpk`), and
//! `agent.json` (algorithm, updates, config), checked on load.

use burn::module::Module;
use burn::optim::{AdamConfig, ModuleOptimizer};
use std::path::{Path, PathBuf};

/// Why a checkpoint cannot be written or read back.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CheckpointError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// burn's recorder refused a network's file (`what`: its reason).
    #[error("{path}: {what}")]
    Module { path: PathBuf, what: String },
    #[error("{path}: optimiser state: {what}")]
    Optimizer { path: PathBuf, what: String },
    #[error("{path}: {source}")]
    Meta {
        path: PathBuf,
        #[source]
        source: serde_json::Error,
    },
    #[error("{dir} holds a {found} checkpoint, not {algorithm}")]
    OtherAlgorithm { dir: PathBuf, found: String, algorithm: String },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Io { path: path.into(), source }
}

pub fn write(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    std::fs::write(path, bytes).map_err(io(path))
}

pub fn read(path: &Path) -> Result<Vec<u8>, CheckpointError> {
    std::fs::read(path).map_err(io(path))
}

/// Creates the checkpoint directory (and its parents).
pub fn create_dir(dir: &Path) -> Result<(), CheckpointError> {
    std::fs::create_dir_all(dir).map_err(io(dir))
}

pub fn save_module<M: Module>(m: &M, dir: &Path, name: &str) -> Result<(), CheckpointError> {
    let path = dir.join(format!("{name}.bpk"));
    m.clone().save_file(&path).map_err(|e| CheckpointError::Module { what: format!("{e:?}"), path })
}

pub fn load_module<M: Module>(m: &M, dir: &Path, name: &str) -> Result<M, CheckpointError> {
    let path = dir.join(format!("{name}.bpk"));
    m.clone()
        .try_load_file(&path)
        .map_err(|e| CheckpointError::Module { what: format!("{e:?}"), path })
}

pub fn save_optim(opt: &ModuleOptimizer, dir: &Path, name: &str) -> Result<(), CheckpointError> {
    let path = dir.join(format!("optim-{name}.bpk"));
    let bytes = opt
        .into_bytes()
        .map_err(|e| CheckpointError::Optimizer { path: path.clone(), what: format!("{e:?}") })?;
    write(&path, &bytes)
}

pub fn load_optim(dir: &Path, name: &str) -> Result<ModuleOptimizer, CheckpointError> {
    let path = dir.join(format!("optim-{name}.bpk"));
    let bytes = read(&path)?;
    AdamConfig::new()
        .init()
        .from_bytes(burn::tensor::Bytes::from_bytes_vec(bytes))
        .map_err(|e| CheckpointError::Optimizer { path, what: format!("{e:?}") })
}

/// Writes `agent.json`: the algorithm, its update count and its config.
pub fn write_meta(
    dir: &Path,
    algorithm: &str,
    updates: u64,
    config: &impl serde::Serialize,
) -> Result<(), CheckpointError> {
    let path = dir.join("agent.json");
    let meta = serde_json::json!({ "algorithm": algorithm, "updates": updates, "config": config });
    let text = serde_json::to_string_pretty(&meta)
        .map_err(|source| CheckpointError::Meta { path: path.clone(), source })?;
    write(&path, text.as_bytes())
}

/// Reads `agent.json` and checks it is `algorithm`'s; returns the updates.
pub fn read_meta(dir: &Path, algorithm: &str) -> Result<u64, CheckpointError> {
    let path = dir.join("agent.json");
    let meta: serde_json::Value = serde_json::from_slice(&read(&path)?)
        .map_err(|source| CheckpointError::Meta { path, source })?;
    if meta["algorithm"] != algorithm {
        return Err(CheckpointError::OtherAlgorithm {
            dir: dir.into(),
            found: meta["algorithm"].to_string(),
            algorithm: algorithm.into(),
        });
    }
    Ok(meta["updates"].as_u64().unwrap_or(0))
}
