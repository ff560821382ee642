//! The archive reader: maps an archive read-only. Opening reads the JSON
//! metadata and the file headers only (for a sealed archive), so it takes
//! the same time for a kilobyte as for a terabyte; data pages are touched
//! only where a sampler reads them.
//!
//! Each mapping counts against the kernel's `vm.max_map_count` (65 530 by
//! default), and an archive has a file per column besides its index and
//! checksums: mapped whole, 10 000 small archives would need 80 000. So
//! the smallest files of an archive, up to [`RESIDENT_PER_ARCHIVE`] bytes
//! in all, are read into one block of memory instead, and only the rest
//! are mapped: an archive of a short run takes one mapping or none, and a
//! large one a mapping per large column.

use super::format::{
    decode_table_header, ColumnHeader, EpisodeRecord, HEADER_LEN, INDEX_MAGIC, RECORD_LEN,
    SUMS_MAGIC,
};
use super::meta::{ArchiveMeta, ReturnStats, SealInfo};
use super::{decode_sums, open_regular, read_meta, read_seal, scan_files, ArchiveError};
use crate::schema::Schema;
use memmap2::{Advice, Mmap, MmapOptions};
use std::fs::File;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};

/// Maps the first `len` bytes of a file read-only.
///
/// # Safety
/// The caller promises that none of these bytes is changed, and that the
/// file is not truncated below `len`, while the map lives. raed upholds this
/// by mapping only sealed (read-only) files and the committed prefix of
/// unsealed ones, which the writer never rewrites and recovery never cuts.
unsafe fn map_file(file: &File, path: &Path, len: u64) -> Result<Mmap, ArchiveError> {
    let len = usize::try_from(len)
        .map_err(|_| ArchiveError::corrupted(path, 0, "file too large for this machine"))?;
    // SAFETY: forwarded to the caller's promise above.
    let map =
        unsafe { MmapOptions::new().len(len).map(file) }.map_err(|e| ArchiveError::io(path, e))?;
    // Sampling reads are random: no readahead.
    let _ = map.advise(Advice::Random);
    Ok(map)
}

/// The bytes of an archive's files [`Archive::open`] reads into memory
/// rather than maps, at most: its smallest files, while they fit.
pub const RESIDENT_PER_ARCHIVE: u64 = 1 << 20;

/// glibc serves allocations from this size up with a mapping of their
/// own (`M_MMAP_THRESHOLD`'s default), below it from the heap.
const MALLOC_MMAP_THRESHOLD: usize = 128 << 10;

/// Where a file's committed bytes are.
enum Backing {
    /// The guard first: it unregisters before the mapping goes.
    Mapped(super::guard::Guard, Mmap),
    /// A range of the archive's resident block.
    Resident(std::ops::Range<usize>),
}

/// One opened file of an archive: its path, length and bytes.
struct Mapped {
    path: PathBuf,
    len: u64,
    backing: Backing,
}

fn open_file(path: &Path) -> Result<(File, u64), ArchiveError> {
    open_regular(path)
}

fn read_header(f: &File, path: &Path, len: u64) -> Result<[u8; HEADER_LEN], ArchiveError> {
    if len < HEADER_LEN as u64 {
        return Err(ArchiveError::corrupted(
            path,
            len,
            format!("file is {len} bytes, shorter than its {HEADER_LEN}-byte header"),
        ));
    }
    let mut b = [0u8; HEADER_LEN];
    f.read_exact_at(&mut b, 0).map_err(|e| ArchiveError::io(path, e))?;
    Ok(b)
}

/// A read-only, memory-mapped archive.
pub struct Archive {
    dir: PathBuf,
    meta: ArchiveMeta,
    seal: Option<SealInfo>,
    tag: u64,
    columns: Vec<Mapped>,
    strides: Vec<u64>,
    index: Mapped,
    sums: Mapped,
    sums_len: usize,
    steps: u64,
    episodes: u64,
    /// The files read rather than mapped, one after another.
    resident: Box<[u8]>,
}

impl std::fmt::Debug for Archive {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Archive")
            .field("dir", &self.dir)
            .field("id", &self.meta.id)
            .field("steps", &self.steps)
            .field("episodes", &self.episodes)
            .field("sealed", &self.seal.is_some())
            .finish()
    }
}

impl Archive {
    /// Opens an archive directory. A sealed archive must be exactly as its
    /// seal describes; an unsealed one (being written, or whose writer died)
    /// shows its committed prefix. Any damage found on the way is an error
    /// naming the file and byte offset.
    pub fn open(dir: &Path) -> Result<Archive, ArchiveError> {
        Archive::open_resident(dir, RESIDENT_PER_ARCHIVE)
    }

    /// [`Archive::open`], reading at most `resident` bytes of the smallest
    /// files into memory instead of mapping them (0: map every file).
    pub fn open_resident(dir: &Path, resident: u64) -> Result<Archive, ArchiveError> {
        let meta = read_meta(dir)?;
        let seal = read_seal(dir)?;
        let tag = meta.tag_value().unwrap_or(0);
        let fields = meta.schema.columns();

        let mut files: Vec<(File, PathBuf, u64)> = Vec::with_capacity(fields.len());
        let mut strides = Vec::with_capacity(fields.len());
        for (f, c) in fields.iter().zip(&meta.columns) {
            let path = dir.join(&c.file);
            let (file, len) = open_file(&path)?;
            let b = read_header(&file, &path, len)?;
            let got = ColumnHeader::decode(&b)
                .map_err(|(o, what)| ArchiveError::corrupted(&path, o as u64, what))?;
            let want = ColumnHeader::for_field(f, tag);
            if got.tag != tag {
                return Err(ArchiveError::corrupted(
                    &path,
                    super::format::COL_TAG as u64,
                    format!(
                        "file belongs to another archive (tag {:016x}, expected {tag:016x})",
                        got.tag
                    ),
                ));
            }
            if got != want {
                return Err(ArchiveError::corrupted(
                    &path,
                    0,
                    format!("header {got:?} disagrees with meta.json ({want:?})"),
                ));
            }
            files.push((file, path, len));
            strides.push(f.stride() as u64);
        }
        let sums_len = meta.index.sums_record_len;
        let open_table = |name: &str,
                          magic: [u8; 8],
                          record_len: usize|
         -> Result<(File, PathBuf, u64), ArchiveError> {
            let path = dir.join(name);
            let (file, len) = open_file(&path)?;
            let b = read_header(&file, &path, len)?;
            let t = decode_table_header(&b, magic, record_len as u32)
                .map_err(|(o, what)| ArchiveError::corrupted(&path, o as u64, what))?;
            if t != tag {
                return Err(ArchiveError::corrupted(
                    &path,
                    super::format::IDX_TAG as u64,
                    format!("file belongs to another archive (tag {t:016x}, expected {tag:016x})"),
                ));
            }
            Ok((file, path, len))
        };
        let (ifile, ipath, ilen) = open_table(&meta.index.file, INDEX_MAGIC, RECORD_LEN)?;
        let (sfile, spath, slen) = open_table(&meta.index.sums_file, SUMS_MAGIC, sums_len)?;

        let bad_len = |path: &Path, len: u64, want: Option<u64>, what: String| {
            ArchiveError::corrupted(
                path,
                len.min(want.unwrap_or(u64::MAX)),
                format!(
                    "{what} is {len} bytes; {}",
                    want.map_or("the seal's counts overflow".into(), |w| format!(
                        "the seal needs {w}"
                    ))
                ),
            )
        };
        let (steps, episodes) = match &seal {
            Some(s) => {
                let want = s
                    .episodes
                    .checked_mul(RECORD_LEN as u64)
                    .and_then(|b| b.checked_add(HEADER_LEN as u64));
                if want != Some(ilen) {
                    return Err(bad_len(&ipath, ilen, want, "the index".into()));
                }
                let want = s
                    .episodes
                    .checked_mul(sums_len as u64)
                    .and_then(|b| b.checked_add(HEADER_LEN as u64));
                if want != Some(slen) {
                    return Err(bad_len(&spath, slen, want, "the checksum file".into()));
                }
                for ((_, path, len), &stride) in files.iter().zip(&strides) {
                    let want =
                        s.steps.checked_mul(stride).and_then(|b| b.checked_add(HEADER_LEN as u64));
                    if want != Some(*len) {
                        return Err(bad_len(path, *len, want, "the column".into()));
                    }
                }
                (s.steps, s.episodes)
            }
            None => {
                // The committed prefix: the index first, then the column
                // lengths (which only grow), so every record found has its
                // data in place.
                let mut scan = scan_files(&ifile, &ipath, &sfile, &spath, tag, sums_len)?;
                let mut col_steps = u64::MAX;
                for ((f, path, len), s) in files.iter_mut().zip(&strides) {
                    *len = f.metadata().map_err(|e| ArchiveError::io(path, e))?.len();
                    col_steps = col_steps.min(len.saturating_sub(HEADER_LEN as u64) / s);
                }
                scan.trim(col_steps);
                (scan.steps, scan.records.len() as u64)
            }
        };

        // Exactly the committed bytes (the whole file when sealed): the
        // index, the checksums, then the columns.
        let mut opened = vec![
            (ifile, ipath, ilen, HEADER_LEN as u64 + episodes * RECORD_LEN as u64),
            (sfile, spath, slen, HEADER_LEN as u64 + episodes * sums_len as u64),
        ];
        opened.extend(files.into_iter().zip(&strides).map(|((file, path, len), &stride)| {
            (file, path, len, HEADER_LEN as u64 + steps * stride)
        }));
        // The smallest files, while they fit in `resident` bytes, are read.
        let mut order: Vec<usize> = (0..opened.len()).collect();
        order.sort_by_key(|&i| opened[i].3);
        let mut reads = vec![None; opened.len()];
        let mut total = 0usize;
        for i in order {
            let n = opened[i].3;
            if total as u64 + n > resident {
                break;
            }
            reads[i] = Some(total..total + n as usize);
            total += n as usize;
        }
        let mut block = vec![0u8; total].into_boxed_slice();
        let mut out = Vec::with_capacity(opened.len());
        for ((file, path, len, clen), read) in opened.into_iter().zip(reads) {
            let backing = match read {
                Some(r) => {
                    file.read_exact_at(&mut block[r.clone()], 0)
                        .map_err(|e| ArchiveError::io(&path, e))?;
                    Backing::Resident(r)
                }
                None => {
                    // SAFETY: a sealed file is read-only and never changes;
                    // an unsealed one is only appended to past its committed
                    // prefix, which is all we map (`clen <= len`, checked
                    // above). One cut short under the map faults its reads,
                    // which the daemon's guard catches (`guard.rs`).
                    let map = unsafe { map_file(&file, &path, clen) }?;
                    Backing::Mapped(super::guard::Guard::register(map.as_ptr(), map.len()), map)
                }
            };
            out.push(Mapped { path, len, backing });
        }
        let mut out = out.into_iter();
        let (index, sums) = (out.next().expect("the index"), out.next().expect("the checksums"));
        let columns: Vec<Mapped> = out.collect();
        Ok(Archive {
            dir: dir.to_path_buf(),
            meta,
            seal,
            tag,
            columns,
            strides,
            index,
            sums,
            sums_len,
            steps,
            episodes,
            resident: block,
        })
    }

    /// The committed bytes of one of this archive's files.
    fn bytes<'a>(&'a self, m: &'a Mapped) -> &'a [u8] {
        match &m.backing {
            Backing::Mapped(_, map) => map,
            Backing::Resident(r) => &self.resident[r.clone()],
        }
    }

    /// The memory mappings this archive holds: one per mapped file, and
    /// one for its resident block where the allocator maps it.
    pub fn mappings(&self) -> usize {
        let files = [&self.index, &self.sums].into_iter().chain(&self.columns);
        files.filter(|m| matches!(m.backing, Backing::Mapped(..))).count()
            + usize::from(self.resident.len() >= MALLOC_MMAP_THRESHOLD)
    }

    /// Whether a read of one of its mapped files faulted since it was
    /// opened: the file was cut short under the mapping (see
    /// [`crate::archive::guard`]), the bytes read there were zeros, and
    /// the archive is damaged. Cheap; ask when [`crate::archive::guard::epoch`]
    /// moved.
    pub fn faulted(&self) -> bool {
        let files = [&self.index, &self.sums].into_iter().chain(&self.columns);
        files
            .filter_map(|m| match &m.backing {
                Backing::Mapped(g, _) => Some(g.faults()),
                Backing::Resident(_) => None,
            })
            .any(|n| n > 0)
    }

    /// The bytes of its files this archive holds in memory (not mapped).
    pub fn resident_bytes(&self) -> usize {
        self.resident.len()
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }
    pub fn id(&self) -> &str {
        &self.meta.id
    }
    pub fn meta(&self) -> &ArchiveMeta {
        &self.meta
    }
    pub fn schema(&self) -> &Schema {
        &self.meta.schema
    }
    pub fn seal(&self) -> Option<&SealInfo> {
        self.seal.as_ref()
    }
    pub fn is_sealed(&self) -> bool {
        self.seal.is_some()
    }
    /// Committed steps.
    pub fn steps(&self) -> u64 {
        self.steps
    }
    /// Committed episodes.
    pub fn episodes(&self) -> u64 {
        self.episodes
    }
    pub(crate) fn strides(&self) -> &[u64] {
        &self.strides
    }
    pub(crate) fn column_path(&self, i: usize) -> &Path {
        &self.columns[i].path
    }
    pub(crate) fn index_path(&self) -> &Path {
        &self.index.path
    }
    pub(crate) fn index_bytes(&self) -> &[u8] {
        self.bytes(&self.index)
    }
    /// The offset of an intact index record past the committed prefix of
    /// an unsealed archive, if there is one (see `verify`).
    pub(crate) fn intact_record_past_prefix(&self) -> Option<u64> {
        if self.seal.is_some() {
            return None;
        }
        let f = File::open(&self.index.path).ok()?;
        super::intact_record_after(&f, self.tag, self.episodes)
    }

    pub(crate) fn sums_path(&self) -> &Path {
        &self.sums.path
    }

    /// The per-column checksums of episode `i` and the CRC of their entry
    /// (which its record must carry).
    pub(crate) fn episode_sums(&self, i: u64) -> Result<(Vec<u32>, u32), ArchiveError> {
        let off = HEADER_LEN + i as usize * self.sums_len;
        let entry = self.bytes(&self.sums).get(off..off + self.sums_len).ok_or_else(|| {
            ArchiveError::corrupted(
                &self.sums.path,
                self.sums.len,
                format!("no checksum entry for episode {i}"),
            )
        })?;
        Ok((decode_sums(entry), crc32c::crc32c(entry)))
    }

    /// The committed data of column `i` (in [`Schema::columns`] order):
    /// `steps * stride` bytes.
    pub fn column(&self, i: usize) -> &[u8] {
        let n = (self.steps * self.strides[i]) as usize;
        let b = self.bytes(&self.columns[i]);
        b.get(HEADER_LEN..HEADER_LEN + n).unwrap_or(&[])
    }

    /// The committed data of a column by field name.
    pub fn column_by_name(&self, name: &str) -> Option<&[u8]> {
        self.meta.schema.column_index(name).map(|i| self.column(i))
    }

    /// Index record `i`, checked (checksum, and that it lies inside the
    /// columns).
    pub fn record(&self, i: u64) -> Result<EpisodeRecord, ArchiveError> {
        if i >= self.episodes {
            let off = (HEADER_LEN as u64).saturating_add(i.saturating_mul(RECORD_LEN as u64));
            return Err(ArchiveError::corrupted(
                &self.index.path,
                off,
                format!("episode {i} does not exist ({} episodes)", self.episodes),
            ));
        }
        let off = HEADER_LEN as u64 + i * RECORD_LEN as u64;
        let b = self.bytes(&self.index);
        let chunk = b.get(off as usize..off as usize + RECORD_LEN).ok_or_else(|| {
            ArchiveError::corrupted(&self.index.path, b.len() as u64, "index ends inside a record")
        })?;
        let r = EpisodeRecord::decode(chunk, self.tag)
            .map_err(|(o, what)| ArchiveError::corrupted(&self.index.path, off + o as u64, what))?;
        if r.length == 0 || r.first_step.checked_add(r.length).is_none_or(|e| e > self.steps) {
            return Err(ArchiveError::corrupted(
                &self.index.path,
                off,
                format!(
                    "record points at steps {}..{} past the end of the columns ({} steps)",
                    r.first_step,
                    r.first_step.saturating_add(r.length),
                    self.steps
                ),
            ));
        }
        Ok(r)
    }

    /// Every index record, checked one by one and for continuity.
    pub fn records(&self) -> Result<Vec<EpisodeRecord>, ArchiveError> {
        let mut out = Vec::with_capacity(self.episodes.min(1 << 16) as usize);
        let mut next = 0u64;
        for i in 0..self.episodes {
            let r = self.record(i)?;
            if r.first_step != next || r.position != i {
                let off = HEADER_LEN as u64 + i * RECORD_LEN as u64;
                return Err(ArchiveError::corrupted(
                    &self.index.path,
                    off,
                    format!(
                        "record {i} starts at step {} (expected {next}) with position {}",
                        r.first_step, r.position
                    ),
                ));
            }
            next += r.length;
            out.push(r);
        }
        if next != self.steps {
            return Err(ArchiveError::corrupted(
                &self.index.path,
                self.index.len,
                format!("records cover {next} steps, the archive holds {}", self.steps),
            ));
        }
        Ok(out)
    }

    /// Return statistics: the seal's, or computed from the index.
    pub fn return_stats(&self) -> Result<ReturnStats, ArchiveError> {
        match &self.seal {
            Some(s) => Ok(s.returns.clone()),
            None => Ok(ReturnStats::from_records(&self.records()?)),
        }
    }
}
