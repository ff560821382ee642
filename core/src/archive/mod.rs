//! Experiment archives: one directory per experiment holding a column file
//! per field, an episode index and JSON metadata. See docs/FORMAT.md.
//!
//! [`ArchiveWriter`] appends episodes crash-safely and seals; [`Archive`]
//! maps an archive read-only in time independent of its size; [`verify`]
//! checks every checksum and reports the file and byte offset of damage.

mod format;
pub mod guard;
mod meta;
mod reader;
mod verify;
mod writer;

#[cfg(test)]
#[path = "archive_tests.rs"]
mod tests;

pub use format::{EpisodeEnd, EpisodeRecord, FORMAT_VERSION, HEADER_LEN, RECORD_LEN};
pub use meta::{
    check_action_repeat, default_action_repeat, is_default_action_repeat, ArchiveMeta, ColumnMeta,
    DataSource, ExperimentInfo, ReturnStats, SealInfo, SourceRef, MAX_ACTION_REPEAT,
};
pub use reader::{Archive, RESIDENT_PER_ARCHIVE};
pub use verify::{verify, Damage, VerifyReport};
pub(crate) use writer::writer_holds_lock;
#[cfg(any(test, feature = "testing"))]
pub use writer::FaultPlan;
pub use writer::{ArchiveWriter, Recovery, WriterOptions};

use std::path::{Path, PathBuf};
use thiserror::Error;

/// Errors of archive reading, writing and verification.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum ArchiveError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: missing (an archive needs it)")]
    Missing { path: PathBuf },
    #[error("{path}: corrupted at byte offset {offset}: {what}")]
    Corrupted { path: PathBuf, offset: u64, what: String },
    #[error("{path}: not a raed archive: {what}")]
    Foreign { path: PathBuf, what: String },
    #[error("{path}: the archive is sealed; it cannot be written")]
    Sealed { path: PathBuf },
    #[error("{path}: another process is writing this archive")]
    Locked { path: PathBuf },
    #[error(
        "{path}: an earlier append failed mid-write; reopen the archive (recovery) before \
        writing or sealing"
    )]
    Poisoned { path: PathBuf },
    #[error("invalid episode: {what}")]
    InvalidEpisode { what: String },
    #[error("{path}: injected fault (crash test): the writer is dead")]
    InjectedFault { path: PathBuf },
    #[error(transparent)]
    Schema(#[from] crate::schema::SchemaError),
}

impl ArchiveError {
    /// Whether the archive could not be read for lack of permission (it is
    /// another user's), as opposed to damage.
    pub fn is_permission_denied(&self) -> bool {
        matches!(self, ArchiveError::Io { source, .. } if source.kind() == std::io::ErrorKind::PermissionDenied)
    }

    pub(crate) fn io(path: &Path, source: std::io::Error) -> ArchiveError {
        if source.kind() == std::io::ErrorKind::NotFound {
            ArchiveError::Missing { path: path.to_path_buf() }
        } else {
            ArchiveError::Io { path: path.to_path_buf(), source }
        }
    }

    pub(crate) fn corrupted(path: &Path, offset: u64, what: impl Into<String>) -> ArchiveError {
        ArchiveError::Corrupted { path: path.to_path_buf(), offset, what: what.into() }
    }
}

/// File names inside an archive directory.
pub const META_FILE: &str = "meta.json";
pub const SEAL_FILE: &str = "seal.json";

/// Reads and checks `meta.json` of an archive directory.
pub(crate) fn read_meta(dir: &Path) -> Result<ArchiveMeta, ArchiveError> {
    let path = dir.join(META_FILE);
    let text = read_small(&path, 16 << 20)?;
    // The format name and version first, so that a newer archive gets a
    // clear version error rather than "unknown field".
    let loose: serde_json::Value = serde_json::from_slice(&text).map_err(|e| {
        ArchiveError::Foreign { path: path.clone(), what: format!("meta.json does not parse: {e}") }
    })?;
    if loose.get("format").and_then(|f| f.as_str()) != Some(format::FORMAT_NAME) {
        return Err(ArchiveError::Foreign {
            path,
            what: "meta.json does not name the raed-archive format".into(),
        });
    }
    let version = loose.get("format_version").and_then(|v| v.as_u64());
    if version != Some(u64::from(FORMAT_VERSION)) {
        return Err(ArchiveError::Foreign {
            path,
            what: format!("format version {version:?}; this build reads version {FORMAT_VERSION}"),
        });
    }
    let meta: ArchiveMeta = serde_json::from_slice(&text).map_err(|e| ArchiveError::Foreign {
        path: path.clone(),
        what: format!("meta.json does not parse: {e}"),
    })?;
    meta.consistent().map_err(|what| ArchiveError::Foreign { path, what })?;
    Ok(meta)
}

/// Reads `seal.json` if the archive is sealed.
pub(crate) fn read_seal(dir: &Path) -> Result<Option<SealInfo>, ArchiveError> {
    let path = dir.join(SEAL_FILE);
    match std::fs::symlink_metadata(&path) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        _ => {}
    }
    let text = read_small(&path, 1 << 20)?;
    serde_json::from_slice(&text)
        .map(Some)
        .map_err(|e| ArchiveError::corrupted(&path, 0, format!("seal.json does not parse: {e}")))
}

/// Opens a file for reading, refusing anything but a regular file (a FIFO
/// or device would block or lie). Returns the file and its length.
pub(crate) fn open_regular(path: &Path) -> Result<(std::fs::File, u64), ArchiveError> {
    use std::os::unix::fs::OpenOptionsExt;
    let f = std::fs::OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NONBLOCK)
        .open(path)
        .map_err(|e| ArchiveError::io(path, e))?;
    let m = f.metadata().map_err(|e| ArchiveError::io(path, e))?;
    if !m.is_file() {
        return Err(ArchiveError::corrupted(path, 0, "not a regular file"));
    }
    Ok((f, m.len()))
}

/// Reads a small regular file whole, refusing one longer than `max`.
fn read_small(path: &Path, max: u64) -> Result<Vec<u8>, ArchiveError> {
    use std::io::Read;
    let (mut f, len) = open_regular(path)?;
    if len > max {
        return Err(ArchiveError::corrupted(
            path,
            max,
            format!("{len} bytes: larger than any valid file of its kind ({max})"),
        ));
    }
    let mut text = Vec::with_capacity(len as usize);
    f.read_to_end(&mut text).map_err(|e| ArchiveError::io(path, e))?;
    Ok(text)
}

/// Per-column checksums of one episode: CRC-32C of its bytes in each
/// column. `columns[i]` is column i's data (after the header).
pub(crate) fn episode_sums(
    columns: &[&[u8]],
    strides: &[u64],
    first: u64,
    len: u64,
) -> Option<Vec<u32>> {
    columns
        .iter()
        .zip(strides)
        .map(|(c, &s)| {
            let a = usize::try_from(first.checked_mul(s)?).ok()?;
            let b = usize::try_from(first.checked_add(len)?.checked_mul(s)?).ok()?;
            Some(crc32c::crc32c(c.get(a..b)?))
        })
        .collect()
}

/// Encodes per-column checksums as a `sums.bin` entry.
pub(crate) fn sums_entry(sums: &[u32]) -> Vec<u8> {
    sums.iter().flat_map(|s| s.to_le_bytes()).collect()
}

/// Decodes a `sums.bin` entry.
pub(crate) fn decode_sums(entry: &[u8]) -> Vec<u32> {
    entry.chunks_exact(4).map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
}

/// Outcome of scanning an index for its committed prefix.
pub(crate) struct Scan {
    pub records: Vec<EpisodeRecord>,
    pub steps: u64,
    /// Why the scan stopped before the end of the index file, if it did:
    /// byte offset in the index file and the reason.
    pub stopped: Option<(u64, String)>,
}

/// Records read per `pread` while scanning.
const SCAN_BLOCK: usize = 1024;

/// Finds the committed prefix of an index: the records, in order, whose
/// checksum holds, that continue the previous one (first step, position)
/// and whose `sums.bin` entry exists and matches the record. Reads both
/// files with `pread` in blocks (never through a map, so a concurrent
/// truncation of the tail is harmless, and never more than it needs).
pub(crate) fn scan_files(
    index: &std::fs::File,
    ipath: &Path,
    sums: &std::fs::File,
    spath: &Path,
    tag: u64,
    sums_len: usize,
) -> Result<Scan, ArchiveError> {
    use std::os::unix::fs::FileExt;
    let mut records = Vec::new();
    let mut steps = 0u64;
    let mut ibuf = vec![0u8; SCAN_BLOCK * RECORD_LEN];
    let mut sbuf = vec![0u8; SCAN_BLOCK * sums_len];
    let read =
        |f: &std::fs::File, p: &Path, buf: &mut [u8], off: u64| -> Result<usize, ArchiveError> {
            let mut n = 0;
            while n < buf.len() {
                match f.read_at(&mut buf[n..], off + n as u64) {
                    Ok(0) => break,
                    Ok(k) => n += k,
                    Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                    Err(e) => return Err(ArchiveError::io(p, e)),
                }
            }
            Ok(n)
        };
    loop {
        let i0 = records.len();
        let ioff = (HEADER_LEN + i0 * RECORD_LEN) as u64;
        let got = read(index, ipath, &mut ibuf, ioff)?;
        let sgot = read(sums, spath, &mut sbuf, (HEADER_LEN + i0 * sums_len) as u64)?;
        let whole = got / RECORD_LEN;
        for k in 0..whole {
            let i = i0 + k;
            let off = ioff + (k * RECORD_LEN) as u64;
            let rec = match EpisodeRecord::decode(&ibuf[k * RECORD_LEN..(k + 1) * RECORD_LEN], tag)
            {
                Ok(r) => r,
                Err((o, what)) => {
                    return Ok(Scan { records, steps, stopped: Some((off + o as u64, what)) })
                }
            };
            let entry =
                sbuf.get(k * sums_len..(k + 1) * sums_len).filter(|_| (k + 1) * sums_len <= sgot);
            let what = if rec.first_step != steps {
                Some(format!("record starts at step {}, expected {steps}", rec.first_step))
            } else if rec.position != i as u64 {
                Some(format!("record has position {}, expected {i}", rec.position))
            } else if rec.length == 0 || rec.first_step.checked_add(rec.length).is_none() {
                Some(format!("record has length {}", rec.length))
            } else if entry.is_none_or(|e| crc32c::crc32c(e) != rec.data_crc) {
                Some("the record's checksum entry in sums.bin is missing or differs".to_string())
            } else {
                None
            };
            if let Some(what) = what {
                return Ok(Scan { records, steps, stopped: Some((off, what)) });
            }
            steps += rec.length;
            records.push(rec);
        }
        if whole < SCAN_BLOCK {
            let stopped = (got % RECORD_LEN != 0).then(|| {
                (ioff + (whole * RECORD_LEN) as u64, "a torn record ends the index".to_string())
            });
            return Ok(Scan { records, steps, stopped });
        }
    }
}

impl Scan {
    /// Drops records (from the end) that reach past `col_steps`, the
    /// shortest column's length in whole steps.
    pub(crate) fn trim(&mut self, col_steps: u64) {
        while let Some(last) = self.records.last() {
            if last.first_step + last.length <= col_steps {
                break;
            }
            let off = (HEADER_LEN + (self.records.len() - 1) * RECORD_LEN) as u64;
            self.stopped = Some((
                off,
                format!(
                    "record covers steps {}..{} but the columns hold {col_steps} steps",
                    last.first_step,
                    last.first_step + last.length
                ),
            ));
            self.steps -= last.length;
            self.records.pop();
        }
    }
}

/// Offset of the first intact record after `after` records in an index
/// file (looking at most 65536 records further), if any: evidence that the
/// committed prefix stops at damage, not at a torn tail.
pub(crate) fn intact_record_after(index: &std::fs::File, tag: u64, after: u64) -> Option<u64> {
    use std::os::unix::fs::FileExt;
    let mut buf = vec![0u8; SCAN_BLOCK * RECORD_LEN];
    let mut at = after + 1;
    for _ in 0..64 {
        let off = HEADER_LEN as u64 + at * RECORD_LEN as u64;
        let got = index.read_at(&mut buf, off).ok()?;
        for k in 0..got / RECORD_LEN {
            if EpisodeRecord::decode(&buf[k * RECORD_LEN..(k + 1) * RECORD_LEN], tag).is_ok() {
                return Some(off + (k * RECORD_LEN) as u64);
            }
        }
        if got < buf.len() {
            return None;
        }
        at += SCAN_BLOCK as u64;
    }
    None
}

/// Now, in microseconds since the Unix epoch (the archives' timestamps).
pub fn now_unix_us() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_micros() as u64)
        .unwrap_or(0)
}

pub(crate) fn now_unix_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(0)
}

/// The archive directory of `id` under a data root.
pub fn archive_dir(root: &Path, id: &str) -> PathBuf {
    root.join("archives").join(id)
}

/// Lists the archive directories under a data root, oldest first. Entries
/// that are not directories, or whose names start with `.` (archives being
/// created), are skipped.
pub fn list_archive_dirs(root: &Path) -> Result<Vec<PathBuf>, ArchiveError> {
    let dir = root.join("archives");
    let rd = match std::fs::read_dir(&dir) {
        Ok(rd) => rd,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(ArchiveError::io(&dir, e)),
    };
    let mut out = Vec::new();
    for entry in rd {
        let entry = entry.map_err(|e| ArchiveError::io(&dir, e))?;
        let name = entry.file_name();
        if name.to_string_lossy().starts_with('.') {
            continue;
        }
        if entry.file_type().map(|t| t.is_dir()).unwrap_or(false) {
            out.push(entry.path());
        }
    }
    out.sort();
    Ok(out)
}

/// Opens every archive under a data root. Archives that fail to open are
/// returned beside the others with their errors (a damaged archive never
/// hides the healthy ones).
pub fn open_all(
    root: &Path,
) -> Result<(Vec<std::sync::Arc<Archive>>, Vec<ArchiveError>), ArchiveError> {
    let mut ok = Vec::new();
    let mut bad = Vec::new();
    for dir in list_archive_dirs(root)? {
        match Archive::open(&dir) {
            Ok(a) => ok.push(std::sync::Arc::new(a)),
            Err(e) => bad.push(e),
        }
    }
    Ok((ok, bad))
}
