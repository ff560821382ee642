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
//!
//! An archive's smallest files are read into memory rather than mapped
//! (up to `--archive-resident-kib` each, and an eighth of the machine's
//! memory in all), so the archive of a short run costs no mapping or one:
//! a stream can select all of 10 000 such archives. Before each archive
//! it opens, the catalog counts the mappings the daemon would hold, and
//! refuses the selection, naming the limit, rather than let a mapping fail.

use crate::budget::{Budget, RESERVE_MAPS};
use anyhow::{anyhow, bail, Result};
use raed_client::archive::{list_archive_dirs, Archive, ArchiveError};
use raed_client::select::{chosen, Listing, Selection};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;

pub struct Catalog {
    root: PathBuf,
    /// Bytes of each archive read rather than mapped, and of all of them.
    resident_per_archive: u64,
    resident_total: u64,
    /// Listings of sealed archives.
    listed: BTreeMap<PathBuf, Listing>,
    /// Sealed archives open now.
    sealed: BTreeMap<PathBuf, Arc<Archive>>,
}

impl Catalog {
    pub fn new(root: PathBuf, resident_per_archive: u64) -> Catalog {
        // SAFETY: sysconf has no memory effects.
        let (pages, page) =
            unsafe { (libc::sysconf(libc::_SC_PHYS_PAGES), libc::sysconf(libc::_SC_PAGESIZE)) };
        let memory =
            u64::try_from(pages).unwrap_or(0).saturating_mul(u64::try_from(page).unwrap_or(0));
        Catalog {
            root,
            resident_per_archive,
            resident_total: memory / 8,
            listed: BTreeMap::new(),
            sealed: BTreeMap::new(),
        }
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
    /// Refused, naming the limit, where the mappings the daemon would hold
    /// leave less than the reserve of `budget`, or where the kernel refuses
    /// a mapping or a descriptor; a refused selection keeps none of the
    /// archives it opened (those no stream holds are let go at once, not
    /// at the next selection that succeeds).
    ///
    /// Archives left out are named with why, beside the ones opened: those
    /// chosen that cannot be opened (a damaged index or column), and those
    /// whose metadata cannot be read (no selection can choose them).
    pub fn open_chosen(
        &mut self,
        selection: &Selection,
        exclude: Option<&str>,
        budget: &Budget,
    ) -> Result<(Vec<Arc<Archive>>, Vec<String>)> {
        let mut skipped = Vec::new();
        let got = self.open_each(selection, exclude, budget, &mut skipped);
        if got.is_err() {
            self.sealed.retain(|_, a| Arc::strong_count(a) > 1);
        }
        got.map(|a| (a, skipped))
    }

    fn open_each(
        &mut self,
        selection: &Selection,
        exclude: Option<&str>,
        budget: &Budget,
        skipped: &mut Vec<String>,
    ) -> Result<Vec<Arc<Archive>>> {
        let (list, bad) = self.listings()?;
        skipped.extend(bad.iter().map(|e| format!("unreadable, so never chosen: {e}")));
        let list: Vec<Listing> =
            list.into_iter().filter(|l| Some(l.meta.id.as_str()) != exclude).collect();
        self.sealed.retain(|_, a| Arc::strong_count(a) > 1);
        let mut resident = self.resident_bytes();
        let (mut maps, _) = Budget::in_use();
        let mut out = Vec::new();
        let picked = chosen(selection, &list);
        for (k, l) in picked.iter().enumerate() {
            if let Some(a) = self.sealed.get(&l.dir) {
                out.push(a.clone());
                continue;
            }
            let allowance =
                self.resident_per_archive.min(self.resident_total.saturating_sub(resident));
            let a = match Archive::open_resident(&l.dir, allowance) {
                Ok(a) => Arc::new(a),
                Err(e) if out_of_resources(&e) => {
                    bail!(
                        "cannot open archive {} of the {} selected: {e} (the daemon holds {maps} \
                        memory mappings; vm.max_map_count and RLIMIT_NOFILE bound them)",
                        k + 1,
                        picked.len()
                    )
                }
                // One that cannot be opened is left out, as damaged
                // archives are of every selection.
                Err(e) => {
                    skipped.push(format!("archive {} is left out: {e}", l.meta.id));
                    continue;
                }
            };
            maps += a.mappings();
            if maps + RESERVE_MAPS > budget.max_maps {
                return Err(anyhow!(budget.refusal_maps(
                    &format!("a selection of {} archives (at archive {})", picked.len(), k + 1),
                    maps
                )));
            }
            resident += a.resident_bytes() as u64;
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
    /// The bytes of those archives' files held in memory, not mapped.
    pub fn resident_bytes(&self) -> u64 {
        self.sealed.values().map(|a| a.resident_bytes() as u64).sum()
    }
    /// The open archives whose mapped files were cut short under them
    /// (`Archive::faulted`), by id.
    pub fn faulted(&self) -> Vec<String> {
        self.sealed.values().filter(|a| a.faulted()).map(|a| a.id().to_string()).collect()
    }

    pub fn is_empty(&self) -> bool {
        self.sealed.is_empty()
    }
}

/// Whether opening an archive failed for want of mappings, memory or
/// descriptors (the daemon's limits), not for damage.
fn out_of_resources(e: &ArchiveError) -> bool {
    match e {
        ArchiveError::Io { source, .. } => {
            matches!(source.raw_os_error(), Some(libc::ENOMEM | libc::EMFILE | libc::ENFILE))
        }
        _ => false,
    }
}
