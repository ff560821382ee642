//! `verify`: checks an archive's structure and every checksum, and reports
//! each piece of damage with its file and byte offset.

use super::format::{EpisodeEnd, HEADER_LEN, RECORD_LEN};
use super::meta::ReturnStats;
use super::reader::Archive;
use super::{episode_sums, ArchiveError};
use crate::schema::{FLAG_FIRST, FLAG_LAST, FLAG_TERMINAL};
use serde::Serialize;
use std::path::{Path, PathBuf};

/// One finding of `verify`.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Damage {
    pub path: PathBuf,
    pub offset: u64,
    pub what: String,
}

impl std::fmt::Display for Damage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: byte offset {}: {}", self.path.display(), self.offset, self.what)
    }
}

/// What `verify` found.
#[derive(Clone, Debug, Serialize)]
pub struct VerifyReport {
    pub dir: PathBuf,
    pub id: Option<String>,
    pub sealed: bool,
    pub steps: u64,
    pub episodes: u64,
    /// Episodes whose data checksum was recomputed and matched.
    pub episodes_checked: u64,
    /// A writer had the archive open (its lock was held): what was checked
    /// is the committed prefix as of the open, and the tail past it is in
    /// progress, not damage.
    pub live: bool,
    /// The archive could not be read for lack of permission (not damage).
    pub unreadable: Option<String>,
    pub damage: Vec<Damage>,
}

impl VerifyReport {
    pub fn ok(&self) -> bool {
        self.damage.is_empty() && self.unreadable.is_none()
    }
}

/// Most findings reported per archive.
const MAX_DAMAGE: usize = 100;

impl From<ArchiveError> for Damage {
    fn from(e: ArchiveError) -> Damage {
        match e {
            ArchiveError::Corrupted { path, offset, what } => Damage { path, offset, what },
            ArchiveError::Missing { ref path } => {
                Damage { path: path.clone(), offset: 0, what: "file is missing".into() }
            }
            ArchiveError::Io { ref path, ref source } => {
                Damage { path: path.clone(), offset: 0, what: format!("cannot read: {source}") }
            }
            ArchiveError::Foreign { path, what } => {
                Damage { path, offset: 0, what: format!("not a raed archive: {what}") }
            }
            other => Damage { path: PathBuf::new(), offset: 0, what: other.to_string() },
        }
    }
}

/// Verifies the archive in `dir`: headers, every index record's checksum
/// and continuity, every episode's data checksum and flags, and the seal's
/// counts and statistics.
pub fn verify(dir: &Path) -> VerifyReport {
    let mut report = VerifyReport {
        dir: dir.to_path_buf(),
        id: None,
        sealed: false,
        steps: 0,
        episodes: 0,
        episodes_checked: 0,
        live: false,
        unreadable: None,
        damage: Vec::new(),
    };
    let archive = match Archive::open(dir) {
        Ok(a) => a,
        Err(e) if e.is_permission_denied() => {
            report.unreadable = Some(e.to_string());
            return report;
        }
        Err(e) => {
            report.damage.push(e.into());
            return report;
        }
    };
    report.id = Some(archive.id().to_string());
    report.sealed = archive.is_sealed();
    report.steps = archive.steps();
    report.episodes = archive.episodes();
    let ncols = archive.schema().columns().len();
    let cols: Vec<&[u8]> = (0..ncols).map(|i| archive.column(i)).collect();
    let flags = cols[ncols - 1];
    let mut next = 0u64;
    // After a record that cannot be read, continuity is checked afresh from
    // the next readable one (one damaged record is one finding).
    let mut resync = false;
    let mut good = Vec::new();
    for i in 0..archive.episodes() {
        if report.damage.len() >= MAX_DAMAGE {
            break;
        }
        let off = HEADER_LEN as u64 + i * RECORD_LEN as u64;
        let r = match archive.record(i) {
            Ok(r) => r,
            Err(e) => {
                report.damage.push(e.into());
                resync = true;
                continue;
            }
        };
        if std::mem::take(&mut resync) {
            next = r.first_step;
        }
        let ipath = archive.index_path().to_path_buf();
        if r.first_step != next || r.position != i {
            report.damage.push(Damage {
                path: ipath.clone(),
                offset: off,
                what: format!(
                    "record {i} starts at step {} (expected {next}), position {}",
                    r.first_step, r.position
                ),
            });
        }
        next = r.first_step + r.length;
        let (want, entry_crc) = match archive.episode_sums(i) {
            Ok(x) => x,
            Err(e) => {
                report.damage.push(e.into());
                continue;
            }
        };
        if entry_crc != r.data_crc {
            report.damage.push(Damage {
                path: archive.sums_path().to_path_buf(),
                offset: HEADER_LEN as u64 + i * want.len() as u64 * 4,
                what: format!("checksum entry of episode {i} does not match its index record"),
            });
            continue;
        }
        let got =
            episode_sums(&cols, archive.strides(), r.first_step, r.length).unwrap_or_default();
        let mut clean = true;
        for (c, (&g, &w)) in got.iter().zip(&want).enumerate() {
            if g != w {
                clean = false;
                let s = archive.strides()[c];
                let a = HEADER_LEN as u64 + r.first_step * s;
                report.damage.push(Damage {
                    path: archive.column_path(c).to_path_buf(),
                    offset: a,
                    what: format!(
                        "bytes {a}..{} (episode {i}, steps {}..{next}) fail their checksum \
                            ({g:#010x}, expected {w:#010x})",
                        a + r.length * s,
                        r.first_step
                    ),
                });
            }
        }
        if !clean {
            continue;
        }
        report.episodes_checked += 1;
        let f = &flags[r.first_step as usize..next as usize];
        let n = f.len();
        let terminal = r.end == EpisodeEnd::Terminal;
        let ok = f.iter().enumerate().all(|(k, &b)| {
            (b & FLAG_FIRST != 0) == (k == 0)
                && (b & FLAG_LAST != 0) == (k == n - 1)
                && (b & FLAG_TERMINAL != 0) == (k == n - 1 && terminal)
        });
        if !ok {
            report.damage.push(Damage {
                path: archive.column_path(ncols - 1).to_path_buf(),
                offset: HEADER_LEN as u64 + r.first_step,
                what: format!("episode {i}: step flags disagree with its record"),
            });
        }
        good.push(r);
    }
    if next != archive.steps() && report.damage.is_empty() {
        // (Only reported when nothing else was: damage above explains it.)
        report.damage.push(Damage {
            path: archive.index_path().to_path_buf(),
            offset: archive.index_bytes().len() as u64,
            what: format!("records cover {next} steps, the archive holds {}", archive.steps()),
        });
    }
    if let Some(seal) = archive.seal() {
        let stats = ReturnStats::from_records(&good);
        let terminal = good.iter().filter(|r| r.end == EpisodeEnd::Terminal).count() as u64;
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-9 * (1.0 + a.abs().max(b.abs()));
        let r = &seal.returns;
        let same = r.episodes == stats.episodes
            && close(r.mean, stats.mean)
            && close(r.std, stats.std)
            && close(r.min, stats.min)
            && close(r.max, stats.max)
            && seal.terminal_episodes == terminal;
        if report.damage.is_empty() && !same {
            report.damage.push(Damage {
                path: dir.join(super::SEAL_FILE),
                offset: 0,
                what: "seal statistics disagree with the index".into(),
            });
        }
    }
    // An unsealed archive's uncommitted tail is the normal state after a
    // writer died; recovery cuts it. It is not damage, unless an intact
    // record follows the point where the committed prefix stops: then a
    // record in the middle was damaged, and recovery would cut good data.
    // While a writer lives, the tail is the episodes it appended since the
    // open (the prefix was fixed then) or the one it is writing now: in
    // progress, and not looked at.
    report.live = !report.sealed && super::writer_holds_lock(archive.index_path());
    if report.live {
        return report;
    }
    if let Some(at) = archive.intact_record_past_prefix() {
        // The lock can be missed (/proc/locks is read in pieces, and locks
        // taken and dropped meanwhile can skip an entry). A writer appends
        // in order, so an intact record past the prefix that a reopen takes
        // into its prefix is growth, not damage; damage never heals.
        if Archive::open(dir).is_ok_and(|again| again.episodes() > archive.episodes()) {
            report.live = true;
            return report;
        }
        let stop = HEADER_LEN as u64 + archive.episodes() * RECORD_LEN as u64;
        report.damage.push(Damage {
            path: archive.index_path().to_path_buf(),
            offset: stop,
            what: format!(
                "the committed prefix ends at record {} but the record at byte {at} after it is \
                    intact: a record in the middle is damaged",
                archive.episodes()
            ),
        });
    }
    report
}
