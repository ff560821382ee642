//! Checkpoint files shared by the agents: each network as a burnpack file
//! (`NAME.bpk`), each optimiser's state (`optim-NAME.bpk`), and
//! `agent.json` (algorithm, updates, config), checked on load.

use burn::module::Module;
use burn::optim::{AdamConfig, ModuleOptimizer};
use std::path::Path;

pub fn write(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    std::fs::write(path, bytes).map_err(|e| anyhow::anyhow!("write {}: {e}", path.display()))
}

pub fn read(path: &Path) -> anyhow::Result<Vec<u8>> {
    std::fs::read(path).map_err(|e| anyhow::anyhow!("read {}: {e}", path.display()))
}

pub fn save_module<M: Module>(m: &M, dir: &Path, name: &str) -> anyhow::Result<()> {
    m.clone().save_file(dir.join(format!("{name}.bpk"))).map_err(|e| anyhow::anyhow!("save {name}: {e:?}"))
}

pub fn load_module<M: Module>(m: &M, dir: &Path, name: &str) -> anyhow::Result<M> {
    m.clone().try_load_file(dir.join(format!("{name}.bpk"))).map_err(|e| anyhow::anyhow!("load {name}: {e:?}"))
}

pub fn save_optim(opt: &ModuleOptimizer, dir: &Path, name: &str) -> anyhow::Result<()> {
    let bytes = opt.into_bytes().map_err(|e| anyhow::anyhow!("optimiser {name}: {e:?}"))?;
    write(&dir.join(format!("optim-{name}.bpk")), &bytes)
}

pub fn load_optim(dir: &Path, name: &str) -> anyhow::Result<ModuleOptimizer> {
    let bytes = read(&dir.join(format!("optim-{name}.bpk")))?;
    AdamConfig::new()
        .init()
        .from_bytes(burn::tensor::Bytes::from_bytes_vec(bytes))
        .map_err(|e| anyhow::anyhow!("optimiser {name}: {e:?}"))
}

/// Reads `agent.json` and checks it is `algorithm`'s; returns the updates.
pub fn read_meta(dir: &Path, algorithm: &str) -> anyhow::Result<u64> {
    let meta: serde_json::Value = serde_json::from_slice(&read(&dir.join("agent.json"))?)?;
    if meta["algorithm"] != algorithm {
        anyhow::bail!("{} holds a {} checkpoint, not {algorithm}", dir.display(), meta["algorithm"]);
    }
    Ok(meta["updates"].as_u64().unwrap_or(0))
}

