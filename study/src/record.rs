//! What a run leaves in its directory: `run.json`, written atomically, read
//! back by reruns (a complete run is skipped) and by the report.

use crate::plan::RunPlan;
use anyhow::Result;
use serde::{Deserialize, Serialize};
use serde_json::Value;
use std::path::{Path, PathBuf};

/// How a run ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RunStatus {
    /// It reached its budget; its archive is sealed and its results count.
    Complete,
    /// A process failed or a check after it did; a rerun retries it.
    Failed,
    /// Stopped by a signal; a rerun starts it again.
    Interrupted,
}

impl std::fmt::Display for RunStatus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            RunStatus::Complete => "complete",
            RunStatus::Failed => "failed",
            RunStatus::Interrupted => "interrupted",
        })
    }
}

/// What a run leaves in `run.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RunRecord {
    pub status: RunStatus,
    pub plan: RunPlan,
    pub archive: Option<String>,
    /// Archives it replayed.
    pub sources: Vec<String>,
    pub init_from: Option<PathBuf>,
    pub summary: Option<Value>,
    pub seal: Option<Value>,
    /// The daemon's counters of the experiment just before it was closed
    /// (steps, episodes, batches, offline and online items, the realised
    /// share).
    pub daemon_status: Option<Value>,
    /// Failed actor processes replaced during the run.
    #[serde(default)]
    pub actor_restarts: u64,
    pub wall_seconds: f64,
    pub error: Option<String>,
}

/// The record of the run in `dir`, if it has a readable one.
pub fn read_record(dir: &Path) -> Option<RunRecord> {
    serde_json::from_slice(&std::fs::read(dir.join("run.json")).ok()?).ok()
}

pub(crate) fn write_record(r: &RunRecord) -> Result<()> {
    let tmp = r.plan.dir.join("run.json.tmp");
    std::fs::write(&tmp, serde_json::to_vec_pretty(r)?)?;
    std::fs::rename(&tmp, r.plan.dir.join("run.json"))?;
    Ok(())
}
