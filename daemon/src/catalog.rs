//! The root's archives as the daemon holds them: every sealed archive is
//! opened (memory-mapped) once and shared by every stream and experiment
//! that selects it, so the daemon's mappings grow with the archives, not
//! with archives × streams. Unsealed archives (experiments in progress)
//! are opened anew each time: their committed prefix grows.

use raed_client::archive::{list_archive_dirs, Archive, ArchiveError};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;

pub struct Catalog {
    root: PathBuf,
    sealed: BTreeMap<PathBuf, Arc<Archive>>,
}

impl Catalog {
    pub fn new(root: PathBuf) -> Catalog {
        Catalog { root, sealed: BTreeMap::new() }
    }

    /// Every archive of the root (the sealed ones from the catalog), and
    /// the errors of those that cannot be opened. Archives gone from disk
    /// leave the catalog (streams that use them keep their maps).
    pub fn all(&mut self) -> Result<(Vec<Arc<Archive>>, Vec<ArchiveError>), ArchiveError> {
        let dirs = list_archive_dirs(&self.root)?;
        self.sealed.retain(|d, _| dirs.binary_search(d).is_ok());
        let (mut ok, mut bad) = (Vec::with_capacity(dirs.len()), Vec::new());
        for dir in dirs {
            if let Some(a) = self.sealed.get(&dir) {
                ok.push(a.clone());
                continue;
            }
            match Archive::open(&dir) {
                Ok(a) => {
                    let a = Arc::new(a);
                    if a.is_sealed() {
                        self.sealed.insert(dir, a.clone());
                    }
                    ok.push(a);
                }
                Err(e) => bad.push(e),
            }
        }
        Ok((ok, bad))
    }

    /// Sealed archives held.
    pub fn len(&self) -> usize {
        self.sealed.len()
    }
    pub fn is_empty(&self) -> bool {
        self.sealed.is_empty()
    }
}
