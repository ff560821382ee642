//! The root's archives as the daemon holds them. Choosing archives reads
//! only their `meta.json` and `seal.json` (a [`Listing`], cached for sealed
//! archives, which never change); only the archives a selection chooses
//! are opened (memory-mapped), once, and shared by every stream and
//! experiment that selects them. Mappings no stream holds any more are let
//! go at the next selection. So the daemon's mappings grow with the
//! archives in use, not with the archives on disk nor with archives ×
//! streams, and a root of 10 000 archives (some 80 000 files, above the
//! kernel's default `vm.max_map_count` if all were mapped) serves streams
//! that select some of them. Unsealed archives (experiments in progress)
//! are opened anew each time: their committed prefix grows.

use raed_client::archive::{list_archive_dirs, Archive, ArchiveError};
use raed_client::select::{chosen, Listing, Selection};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;

pub struct Catalog {
    root: PathBuf,
    /// Listings of sealed archives.
    listed: BTreeMap<PathBuf, Listing>,
    /// Sealed archives open now.
    sealed: BTreeMap<PathBuf, Arc<Archive>>,
}

impl Catalog {
    pub fn new(root: PathBuf) -> Catalog {
        Catalog { root, listed: BTreeMap::new(), sealed: BTreeMap::new() }
    }

    /// Every archive of the root as a listing (nothing mapped), and the
    /// errors of those whose metadata cannot be read. Archives gone from
    /// disk leave the catalog (streams that use them keep their maps).
    pub fn listings(&mut self) -> Result<(Vec<Listing>, Vec<ArchiveError>), ArchiveError> {
        let dirs = list_archive_dirs(&self.root)?;
        self.listed.retain(|d, _| dirs.binary_search(d).is_ok());
        self.sealed.retain(|d, _| dirs.binary_search(d).is_ok());
        let (mut ok, mut bad) = (Vec::with_capacity(dirs.len()), Vec::new());
        for dir in dirs {
            if let Some(l) = self.listed.get(&dir) {
                ok.push(l.clone());
                continue;
            }
            match Listing::read(&dir) {
                Ok(l) => {
                    if l.seal.is_some() {
                        self.listed.insert(dir, l.clone());
                    }
                    ok.push(l);
                }
                Err(e) => bad.push(e),
            }
        }
        Ok((ok, bad))
    }

    /// Opens the archives `selection` chooses (but `exclude`, an archive
    /// id: an experiment's own), from the catalog when sealed and open
    /// already. Sealed archives that nobody holds any more are let go.
    pub fn open_chosen(&mut self, selection: &Selection, exclude: Option<&str>) -> Result<Vec<Arc<Archive>>, ArchiveError> {
        let (list, _bad) = self.listings()?;
        let list: Vec<Listing> = list.into_iter().filter(|l| Some(l.meta.id.as_str()) != exclude).collect();
        self.sealed.retain(|_, a| Arc::strong_count(a) > 1);
        let mut out = Vec::new();
        for l in chosen(selection, &list) {
            if let Some(a) = self.sealed.get(&l.dir) {
                out.push(a.clone());
                continue;
            }
            // One that cannot be opened is left out, as damaged archives
            // are of every selection.
            let Ok(a) = Archive::open(&l.dir).map(Arc::new) else { continue };
            if a.is_sealed() {
                self.sealed.insert(l.dir.clone(), a.clone());
            }
            out.push(a);
        }
        Ok(out)
    }

    /// Sealed archives open (mapped) now.
    pub fn len(&self) -> usize {
        self.sealed.len()
    }
    pub fn is_empty(&self) -> bool {
        self.sealed.is_empty()
    }
}
