//! Live experiments on disk: for every experiment the daemon serves, a
//! record in `<root>/live/<archive id>.json` (owner-only, written
//! atomically at create, removed at its close or a clean stop) with what a
//! new daemon needs to resume it after a crash: the spec as created and
//! the offline sources as resolved then. A record whose archive is
//! sealed, or gone, means nothing and is removed at the next start.

use raed_client::archive::SourceRef;
use raed_client::ipc::control::ExperimentSpec;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::os::unix::fs::{DirBuilderExt, OpenOptionsExt};
use std::path::{Path, PathBuf};

/// The directory of a root's live records.
pub const LIVE_DIR: &str = "live";

/// What resuming an experiment needs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LiveRecord {
    pub archive_id: String,
    pub spec: ExperimentSpec,
    pub sources: Vec<SourceRef>,
}

fn path_of(root: &Path, archive_id: &str) -> PathBuf {
    root.join(LIVE_DIR).join(format!("{archive_id}.json"))
}

/// Writes the record of a new experiment: whole under a temporary name,
/// synced, renamed into place, and the directory synced, so that a crash
/// leaves either no record or the whole one.
pub fn save(root: &Path, rec: &LiveRecord) -> std::io::Result<()> {
    let dir = root.join(LIVE_DIR);
    std::fs::DirBuilder::new().recursive(true).mode(0o700).create(&dir)?;
    let body = serde_json::to_vec_pretty(rec).map_err(std::io::Error::other)?;
    let tmp = dir.join(format!(".{}.tmp", rec.archive_id));
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(true)
        .mode(0o600)
        .open(&tmp)?;
    f.write_all(&body)?;
    f.sync_all()?;
    std::fs::rename(&tmp, path_of(root, &rec.archive_id))?;
    std::fs::File::open(&dir)?.sync_all()
}

/// Removes the record of a closed experiment (its archive is sealed, or
/// is recovered and sealed at the next start).
pub fn remove(root: &Path, archive_id: &str) {
    let _ = std::fs::remove_file(path_of(root, archive_id));
}

/// The records of experiments whose archive is still open (unsealed),
/// oldest first; records of sealed or missing archives are removed, and
/// records that cannot be read are reported and left alone.
pub fn open_records(root: &Path) -> Vec<LiveRecord> {
    let Ok(rd) = std::fs::read_dir(root.join(LIVE_DIR)) else { return Vec::new() };
    let mut out = Vec::new();
    for e in rd.flatten() {
        let p = e.path();
        let Some(name) = p.file_name().and_then(|n| n.to_str()) else { continue };
        if name.starts_with('.') || !name.ends_with(".json") {
            continue;
        }
        let rec: LiveRecord = match std::fs::read(&p)
            .map_err(|e| e.to_string())
            .and_then(|b| serde_json::from_slice(&b).map_err(|e| e.to_string()))
        {
            Ok(r) => r,
            Err(e) => {
                eprintln!(
                    "raed: cannot read the live record {}: {e}; its experiment is not resumed",
                    p.display()
                );
                continue;
            }
        };
        let archive = raed_client::archive::archive_dir(root, &rec.archive_id);
        if !archive.is_dir()
            || archive.join(raed_client::archive::SEAL_FILE).exists()
            || format!("{}.json", rec.archive_id) != name
        {
            let _ = std::fs::remove_file(&p);
            continue;
        }
        out.push(rec);
    }
    out.sort_by(|a, b| a.archive_id.cmp(&b.archive_id));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn records_of_open_archives_are_kept_others_removed() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        let spec: ExperimentSpec = serde_json::from_value(serde_json::json!({
            "name": "a", "schema": {"observations": [{"name": "obs", "dtype": "f32", "shape": [3]}],
            "action": {"name": "action", "dtype": "f32", "shape": [1]}, "reward": {"name": "reward", "dtype": "f32", "shape": []}}
        }))
        .unwrap();
        for id in ["open-1", "sealed-2", "gone-3"] {
            save(
                root,
                &LiveRecord { archive_id: id.into(), spec: spec.clone(), sources: Vec::new() },
            )
            .unwrap();
        }
        std::fs::create_dir_all(root.join("archives/open-1")).unwrap();
        std::fs::create_dir_all(root.join("archives/sealed-2")).unwrap();
        std::fs::write(root.join("archives/sealed-2").join(raed_client::archive::SEAL_FILE), "{}")
            .unwrap();
        let recs = open_records(root);
        assert_eq!(recs.len(), 1);
        assert_eq!((recs[0].archive_id.as_str(), &recs[0].spec), ("open-1", &spec));
        assert!(path_of(root, "open-1").exists());
        assert!(!path_of(root, "sealed-2").exists() && !path_of(root, "gone-3").exists());
        use std::os::unix::fs::PermissionsExt;
        assert_eq!(
            std::fs::metadata(path_of(root, "open-1")).unwrap().permissions().mode() & 0o777,
            0o600
        );
    }
}
