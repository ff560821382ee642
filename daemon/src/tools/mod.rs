//! The `raed` commands beside the server: archives, experiments, the
//! storage demo, benchmarks, the study runner and its report. None links
//! burn or MuJoCo: the study runner starts `rae-actor` and `rae-learner`
//! as processes.

pub mod archives;
pub mod bench;
pub mod benchipc;
pub mod benchpeers;
pub mod datasets;
pub mod demo;
pub mod expcmd;
pub mod report;
pub mod soak;
pub mod stats;
pub use raed::study;

/// A benchmark's scratch directory, removed with its contents (read-only
/// files in it included) on the way out, error or not.
pub(crate) struct ScratchDir(pub std::path::PathBuf);

impl ScratchDir {
    /// Creates `path` afresh: whatever an earlier run left there goes first.
    pub(crate) fn new(path: std::path::PathBuf) -> std::io::Result<ScratchDir> {
        let _ = std::fs::remove_dir_all(&path);
        std::fs::create_dir_all(&path)?;
        Ok(ScratchDir(path))
    }
}

impl Drop for ScratchDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}
