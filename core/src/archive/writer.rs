//! The archive writer: creates an archive atomically, appends whole episodes
//! crash-safely (column data first, then the index record that commits it),
//! recovers an archive whose writer died, and seals.

use super::format::{
    decode_table_header, encode_table_header, ColumnHeader, EpisodeEnd, EpisodeRecord, HEADER_LEN,
    INDEX_MAGIC, RECORD_LEN, SUMS_MAGIC,
};
use super::meta::{ArchiveMeta, ExperimentInfo, ReturnStats, SealInfo};
use super::{
    decode_sums, now_unix_ms, read_meta, read_seal, scan_files, sums_entry, ArchiveError,
    META_FILE, SEAL_FILE,
};
use crate::schema::{Schema, FLAG_FIRST, FLAG_LAST, FLAG_TERMINAL};
use crate::steps::Steps;
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::os::unix::fs::{DirBuilderExt, FileExt, OpenOptionsExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;

/// A crash at a chosen point of the write path, for crash tests: once
/// `budget` bytes have been written through the writer, the write in
/// progress lands only its prefix and every later operation fails, exactly
/// as if the process had died there.
#[derive(Debug)]
pub struct FaultPlan {
    remaining: AtomicU64,
    tripped: AtomicBool,
}

impl FaultPlan {
    #[cfg(any(test, feature = "testing"))]
    pub fn after_bytes(budget: u64) -> Arc<FaultPlan> {
        Arc::new(FaultPlan { remaining: AtomicU64::new(budget), tripped: AtomicBool::new(false) })
    }

    pub fn tripped(&self) -> bool {
        self.tripped.load(Ordering::SeqCst)
    }

    /// How many of `n` bytes may still be written.
    fn take(&self, n: u64) -> u64 {
        if self.tripped() {
            return 0;
        }
        let left = self.remaining.load(Ordering::SeqCst);
        if n <= left {
            self.remaining.store(left - n, Ordering::SeqCst);
            n
        } else {
            self.remaining.store(0, Ordering::SeqCst);
            self.tripped.store(true, Ordering::SeqCst);
            left
        }
    }
}

/// Settings of a writer.
#[derive(Clone, Debug)]
pub struct WriterOptions {
    /// fdatasync the columns before writing a record, and the index after
    /// (survives power loss, not only process death). Default true.
    pub sync: bool,
    /// Crash injection: set only by [`WriterOptions::with_fault`], which
    /// the `testing` feature provides.
    fault: Option<Arc<FaultPlan>>,
}

impl WriterOptions {
    /// A writer that fdatasyncs (`sync`) or leaves flushing to the kernel.
    pub fn new(sync: bool) -> WriterOptions {
        WriterOptions { sync, fault: None }
    }

    /// The same settings, with every write going through `plan` (a crash
    /// at a chosen byte): for crash tests only.
    #[cfg(any(test, feature = "testing"))]
    pub fn with_fault(mut self, plan: Arc<FaultPlan>) -> WriterOptions {
        self.fault = Some(plan);
        self
    }
}

impl Default for WriterOptions {
    fn default() -> Self {
        WriterOptions::new(true)
    }
}

/// One file of the archive, written through the fault injector if any.
struct Io {
    file: File,
    path: PathBuf,
    fault: Option<Arc<FaultPlan>>,
}

impl Io {
    fn write_at(&self, buf: &[u8], off: u64) -> Result<(), ArchiveError> {
        let allowed = match &self.fault {
            Some(f) => f.take(buf.len() as u64) as usize,
            None => buf.len(),
        };
        self.file
            .write_all_at(&buf[..allowed], off)
            .map_err(|e| ArchiveError::io(&self.path, e))?;
        if allowed < buf.len() {
            return Err(ArchiveError::InjectedFault { path: self.path.clone() });
        }
        Ok(())
    }

    fn check_alive(&self) -> Result<(), ArchiveError> {
        match &self.fault {
            Some(f) if f.tripped() => Err(ArchiveError::InjectedFault { path: self.path.clone() }),
            _ => Ok(()),
        }
    }

    fn sync(&self) -> Result<(), ArchiveError> {
        self.check_alive()?;
        self.file.sync_data().map_err(|e| ArchiveError::io(&self.path, e))
    }

    fn len(&self) -> Result<u64, ArchiveError> {
        Ok(self.file.metadata().map_err(|e| ArchiveError::io(&self.path, e))?.len())
    }

    fn set_len(&self, len: u64) -> Result<(), ArchiveError> {
        self.check_alive()?;
        self.file.set_len(len).map_err(|e| ArchiveError::io(&self.path, e))
    }
}

/// What reopening an archive whose writer died found and cut.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Recovery {
    pub episodes: u64,
    pub steps: u64,
    /// Bytes cut from the end of the files (uncommitted tail), in total.
    pub bytes_cut: u64,
    /// Why the index scan stopped early, if it did (offset, reason).
    pub index_stopped: Option<(u64, String)>,
}

/// Appends episodes to one archive. See the module doc and docs/FORMAT.md.
pub struct ArchiveWriter {
    dir: PathBuf,
    meta: ArchiveMeta,
    tag: u64,
    columns: Vec<Io>,
    strides: Vec<u64>,
    index: Io,
    sums: Io,
    sums_len: usize,
    steps: u64,
    episodes: u64,
    opts: WriterOptions,
    flags_scratch: Vec<u8>,
    /// Set when an append failed after it began writing: the files may hold
    /// a record that is valid on disk but not counted here, so the writer
    /// refuses further appends until reopened (which recovers).
    poisoned: bool,
    /// The episode being written in parts, if one is
    /// ([`ArchiveWriter::append_episode_part`]).
    partial: Option<Partial>,
}

/// An episode written in parts: its steps so far, after the committed ones,
/// and the running checksums of its columns. Nothing of it is committed
/// until its last part.
struct Partial {
    len: u64,
    sums: Vec<u32>,
    ret: f64,
    actor: u32,
    origin: u64,
}

fn open_rw(path: &Path, fault: &Option<Arc<FaultPlan>>, create: bool) -> Result<Io, ArchiveError> {
    let mut o = OpenOptions::new();
    o.read(true).write(true).mode(0o600);
    if create {
        o.create_new(true);
    }
    let file = o.open(path).map_err(|e| ArchiveError::io(path, e))?;
    if !file.metadata().map_err(|e| ArchiveError::io(path, e))?.is_file() {
        return Err(ArchiveError::corrupted(path, 0, "not a regular file"));
    }
    Ok(Io { file, path: path.to_path_buf(), fault: fault.clone() })
}

fn sync_dir(path: &Path) -> Result<(), ArchiveError> {
    File::open(path).and_then(|d| d.sync_all()).map_err(|e| ArchiveError::io(path, e))
}

/// Writes `bytes` to `dir/name` atomically: a temporary file, fsync, rename,
/// fsync of the directory.
fn write_atomic(dir: &Path, name: &str, bytes: &[u8]) -> Result<(), ArchiveError> {
    let tmp = dir.join(format!(".{name}.tmp"));
    let path = dir.join(name);
    let mut f = OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(true)
        .mode(0o600)
        .open(&tmp)
        .map_err(|e| ArchiveError::io(&tmp, e))?;
    f.write_all(bytes).and_then(|_| f.sync_all()).map_err(|e| ArchiveError::io(&tmp, e))?;
    std::fs::rename(&tmp, &path).map_err(|e| ArchiveError::io(&path, e))?;
    sync_dir(dir)
}

/// Random 64-bit value from the standard library's per-process random keys,
/// the clock and a counter.
pub(crate) fn random_u64() -> u64 {
    use std::hash::{BuildHasher, Hasher};
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u64(COUNTER.fetch_add(1, Ordering::Relaxed));
    h.write_u128(
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos())
            .unwrap_or(0),
    );
    h.write_u32(std::process::id());
    h.finish()
}

/// `YYYYMMDD-HHMMSS` (UTC) of a Unix time in milliseconds.
pub(super) fn utc_stamp(ms: u64) -> String {
    // Past year 9999 (`time`'s range) the stamp stays at its last second.
    let t = i64::try_from(ms / 1000)
        .ok()
        .and_then(|s| time::OffsetDateTime::from_unix_timestamp(s).ok())
        .unwrap_or(time::PrimitiveDateTime::MAX.assume_utc());
    format!(
        "{:04}{:02}{:02}-{:02}{:02}{:02}",
        t.year(),
        u8::from(t.month()),
        t.day(),
        t.hour(),
        t.minute(),
        t.second()
    )
}

fn sanitize(name: &str) -> String {
    let s: String = name
        .chars()
        .map(
            |c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.' { c } else { '_' },
        )
        .take(48)
        .collect();
    if s.is_empty() {
        "experiment".into()
    } else {
        s
    }
}

impl ArchiveWriter {
    /// Creates a new archive under `root/archives/`. The archive appears
    /// atomically: it is built in a hidden directory and renamed into place.
    pub fn create(
        root: &Path,
        info: ExperimentInfo,
        schema: Schema,
        opts: WriterOptions,
    ) -> Result<ArchiveWriter, ArchiveError> {
        ArchiveWriter::create_from(root, info, schema, opts, None)
    }

    /// [`ArchiveWriter::create`] for data imported from another format,
    /// recording where it came from in `meta.json`.
    pub fn create_from(
        root: &Path,
        info: ExperimentInfo,
        schema: Schema,
        opts: WriterOptions,
        source: Option<super::meta::DataSource>,
    ) -> Result<ArchiveWriter, ArchiveError> {
        schema.validate()?;
        let archives = root.join("archives");
        // Owner-only: the names of experiments are nobody else's business.
        std::os::unix::fs::DirBuilderExt::mode(std::fs::DirBuilder::new().recursive(true), 0o700)
            .create(&archives)
            .map_err(|e| ArchiveError::io(&archives, e))?;
        let now = now_unix_ms();
        let tag = random_u64();
        let id = format!("{}-{}-{:04x}", utc_stamp(now), sanitize(&info.name), tag & 0xffff);
        let mut meta = ArchiveMeta::new(id.clone(), tag, info, schema, now);
        meta.source = source;
        let tmp = archives.join(format!(".tmp-{id}"));
        std::fs::DirBuilder::new()
            .mode(0o700)
            .create(&tmp)
            .map_err(|e| ArchiveError::io(&tmp, e))?;
        // A create that fails part way (a full disk) leaves nothing behind:
        // the half-made folder would never be listed, nor ever removed.
        let made = Self::fill_new(&archives, &tmp, &id, tag, &meta, &opts);
        if made.is_err() {
            let _ = std::fs::remove_dir_all(&tmp);
        }
        let dir = made?;
        ArchiveWriter::open_files(dir, meta, opts, false).map(|(w, _)| w)
    }

    /// Writes a new archive's files into `tmp` and renames it to its id.
    fn fill_new(
        archives: &Path,
        tmp: &Path,
        id: &str,
        tag: u64,
        meta: &ArchiveMeta,
        opts: &WriterOptions,
    ) -> Result<PathBuf, ArchiveError> {
        let fields = meta.schema.columns();
        for (f, c) in fields.iter().zip(&meta.columns) {
            let io = open_rw(&tmp.join(&c.file), &opts.fault, true)?;
            io.write_at(&ColumnHeader::for_field(f, tag).encode(), 0)?;
            io.sync()?;
        }
        let index = open_rw(&tmp.join(&meta.index.file), &opts.fault, true)?;
        index.write_at(&encode_table_header(INDEX_MAGIC, RECORD_LEN as u32, tag), 0)?;
        index.sync()?;
        let sums = open_rw(&tmp.join(&meta.index.sums_file), &opts.fault, true)?;
        sums.write_at(&encode_table_header(SUMS_MAGIC, meta.index.sums_record_len as u32, tag), 0)?;
        sums.sync()?;
        let text = serde_json::to_vec_pretty(&meta)
            .map_err(|e| ArchiveError::InvalidEpisode { what: e.to_string() })?;
        write_atomic(tmp, META_FILE, &text)?;
        let dir = archives.join(id);
        std::fs::rename(tmp, &dir).map_err(|e| ArchiveError::io(&dir, e))?;
        sync_dir(archives)?;
        Ok(dir)
    }

    /// Reopens an unsealed archive for appending, after its writer died or
    /// was closed: everything past the last committed record is cut off.
    pub fn reopen(
        dir: &Path,
        opts: WriterOptions,
    ) -> Result<(ArchiveWriter, Recovery), ArchiveError> {
        let meta = read_meta(dir)?;
        if read_seal(dir)?.is_some() {
            return Err(ArchiveError::Sealed { path: dir.to_path_buf() });
        }
        ArchiveWriter::open_files(dir.to_path_buf(), meta, opts, true)
    }

    fn open_files(
        dir: PathBuf,
        meta: ArchiveMeta,
        opts: WriterOptions,
        recover: bool,
    ) -> Result<(ArchiveWriter, Recovery), ArchiveError> {
        let tag = meta
            .tag_value()
            .ok_or_else(|| ArchiveError::corrupted(&dir.join(META_FILE), 0, "tag is not hex"))?;
        let fields = meta.schema.columns();
        let mut columns = Vec::with_capacity(fields.len());
        let mut strides = Vec::with_capacity(fields.len());
        for (f, c) in fields.iter().zip(&meta.columns) {
            let io = open_rw(&dir.join(&c.file), &opts.fault, false)?;
            check_column_header(&io, &ColumnHeader::for_field(f, tag))?;
            columns.push(io);
            strides.push(f.stride() as u64);
        }
        let index = open_rw(&dir.join(&meta.index.file), &opts.fault, false)?;
        lock_writer(&index, &dir)?;
        let sums = open_rw(&dir.join(&meta.index.sums_file), &opts.fault, false)?;
        let sums_len = meta.index.sums_record_len;
        let mut w = ArchiveWriter {
            dir,
            meta,
            tag,
            columns,
            strides,
            index,
            sums,
            sums_len,
            steps: 0,
            episodes: 0,
            opts,
            flags_scratch: Vec::new(),
            poisoned: false,
            partial: None,
        };
        let rec = if recover {
            w.recover()?
        } else {
            Recovery { episodes: 0, steps: 0, bytes_cut: 0, index_stopped: None }
        };
        Ok((w, rec))
    }

    /// Finds the committed prefix and cuts everything after it.
    fn recover(&mut self) -> Result<Recovery, ArchiveError> {
        let mut hdr = [0u8; HEADER_LEN];
        for (io, magic, rl) in [
            (&self.index, INDEX_MAGIC, RECORD_LEN as u32),
            (&self.sums, SUMS_MAGIC, self.sums_len as u32),
        ] {
            io.file.read_exact_at(&mut hdr, 0).map_err(|e| {
                ArchiveError::corrupted(&io.path, 0, format!("cannot read the header: {e}"))
            })?;
            decode_table_header(&hdr, magic, rl)
                .map_err(|(o, what)| ArchiveError::corrupted(&io.path, o as u64, what))?;
        }
        let (index_len, sums_len_bytes) = (self.index.len()?, self.sums.len()?);
        let mut scan = scan_files(
            &self.index.file,
            &self.index.path,
            &self.sums.file,
            &self.sums.path,
            self.tag,
            self.sums_len,
        )?;
        let mut col_steps = u64::MAX;
        let mut col_lens = Vec::new();
        for (io, &s) in self.columns.iter().zip(&self.strides) {
            let len = io.len()?;
            col_lens.push(len);
            col_steps = col_steps.min(len.saturating_sub(HEADER_LEN as u64) / s);
        }
        scan.trim(col_steps);
        // With `sync` the data of a record is durable before the record; a
        // writer without it can leave a record whose data never reached the
        // disk. Drop trailing records whose data fails its checksums.
        let mut entry = vec![0u8; self.sums_len];
        while let Some(last) = scan.records.last().copied() {
            let i = scan.records.len() - 1;
            self.sums
                .file
                .read_exact_at(&mut entry, (HEADER_LEN + i * self.sums_len) as u64)
                .map_err(|e| ArchiveError::io(&self.sums.path, e))?;
            let want = decode_sums(&entry);
            let mut ok = true;
            for ((io, &s), &w) in self.columns.iter().zip(&self.strides).zip(&want) {
                ok &= crc_of_range(io, HEADER_LEN as u64 + last.first_step * s, last.length * s)?
                    == w;
            }
            if ok {
                break;
            }
            scan.records.pop();
            scan.steps -= last.length;
            scan.stopped = Some((
                (HEADER_LEN + scan.records.len() * RECORD_LEN) as u64,
                "the episode's data fails its checksums (data not durable)".into(),
            ));
        }
        let n = scan.records.len() as u64;
        let mut cut = 0u64;
        let idx_len = HEADER_LEN as u64 + n * RECORD_LEN as u64;
        cut += index_len.saturating_sub(idx_len);
        self.index.set_len(idx_len)?;
        let sums_len = HEADER_LEN as u64 + n * self.sums_len as u64;
        cut += sums_len_bytes.saturating_sub(sums_len);
        self.sums.set_len(sums_len)?;
        for ((io, &s), &len) in self.columns.iter().zip(&self.strides).zip(&col_lens) {
            let want = HEADER_LEN as u64 + scan.steps * s;
            cut += len.saturating_sub(want);
            io.set_len(want)?;
        }
        if self.opts.sync {
            for io in self.files() {
                io.sync()?;
            }
        }
        self.steps = scan.steps;
        self.episodes = n;
        Ok(Recovery {
            episodes: self.episodes,
            steps: self.steps,
            bytes_cut: cut,
            index_stopped: scan.stopped,
        })
    }

    fn files(&self) -> impl Iterator<Item = &Io> {
        self.columns.iter().chain([&self.sums, &self.index])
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
    /// Committed steps.
    pub fn steps(&self) -> u64 {
        self.steps
    }
    /// Committed episodes.
    pub fn episodes(&self) -> u64 {
        self.episodes
    }

    /// Appends one whole episode and commits it. `actor` names its producer.
    /// An invalid episode is rejected before anything is written. After an
    /// I/O error the episode may or may not be committed (its record can
    /// reach the disk before a failing sync); earlier episodes are untouched
    /// and the writer refuses further appends until reopened with
    /// [`ArchiveWriter::reopen`], which settles the question.
    pub fn append_episode(
        &mut self,
        steps: &Steps<'_>,
        actor: u32,
    ) -> Result<EpisodeRecord, ArchiveError> {
        self.append_episode_from(steps, actor, 0)
    }

    /// [`ArchiveWriter::append_episode`], recording the episode's `origin`
    /// key in its record (see [`EpisodeRecord::origin`]).
    pub fn append_episode_from(
        &mut self,
        steps: &Steps<'_>,
        actor: u32,
        origin: u64,
    ) -> Result<EpisodeRecord, ArchiveError> {
        if self.poisoned {
            return Err(ArchiveError::Poisoned { path: self.dir.clone() });
        }
        self.refuse_partial()?;
        let (end, ret) = check_episode(&self.meta.schema, steps)?;
        self.poisoned = true;
        let mut sums = vec![0; self.columns.len()];
        self.write_columns(steps, 0, &mut sums)?;
        let rec = self.commit(steps.len as u64, &sums, actor, origin, end, ret)?;
        self.poisoned = false;
        Ok(rec)
    }

    /// Appends part of an episode too large to hold whole (an import): its
    /// steps go to disk now, and the episode is committed with its part
    /// whose last step is `is_last`, which returns its record (the others
    /// return `None`). Each part is checked as [`Self::append_episode`]
    /// checks a whole episode: only the episode's first step is_first.
    /// Until the last part, other appends and [`Self::seal`] are refused,
    /// and a crash or [`Self::reopen`] drops the parts (nothing of the
    /// episode was committed). `actor` and `origin` are the first part's.
    pub fn append_episode_part(
        &mut self,
        steps: &Steps<'_>,
        actor: u32,
        origin: u64,
    ) -> Result<Option<EpisodeRecord>, ArchiveError> {
        if self.poisoned {
            return Err(ArchiveError::Poisoned { path: self.dir.clone() });
        }
        let (at, ret) = self.partial.as_ref().map_or((0, 0.0), |p| (p.len, p.ret));
        let (end, ret) = check_part(&self.meta.schema, steps, at, ret)?;
        let mut p = self.partial.take().unwrap_or(Partial {
            len: 0,
            sums: vec![0; self.columns.len()],
            ret: 0.0,
            actor,
            origin,
        });
        self.poisoned = true;
        self.write_columns(steps, p.len, &mut p.sums)?;
        p.len += steps.len as u64;
        p.ret = ret;
        let rec = match end {
            Some(end) => Some(self.commit(p.len, &p.sums, p.actor, p.origin, end, p.ret)?),
            None => {
                self.partial = Some(p);
                None
            }
        };
        self.poisoned = false;
        Ok(rec)
    }

    /// Steps of the episode being written in parts so far (0: none is).
    pub fn partial_steps(&self) -> u64 {
        self.partial.as_ref().map_or(0, |p| p.len)
    }

    fn refuse_partial(&self) -> Result<(), ArchiveError> {
        match &self.partial {
            Some(p) => Err(ArchiveError::InvalidEpisode {
                what: format!(
                    "an episode written in parts is unfinished ({} steps so far): its last part \
                     (a last step is_last) comes first",
                    p.len
                ),
            }),
            None => Ok(()),
        }
    }

    /// Writes the columns of `steps` after the committed steps and the
    /// `at` steps of the episode already written, folding them into the
    /// episode's running column checksums.
    fn write_columns(
        &mut self,
        steps: &Steps<'_>,
        at: u64,
        sums: &mut [u32],
    ) -> Result<(), ArchiveError> {
        let first = self.steps + at;
        for (((io, &s), data), sum) in
            self.columns.iter().zip(&self.strides).zip(&steps.columns).zip(sums.iter_mut())
        {
            io.write_at(data, HEADER_LEN as u64 + first * s)?;
            *sum = crc32c::crc32c_append(*sum, data);
        }
        Ok(())
    }

    /// Commits the episode of `n` steps whose columns are written after
    /// the committed steps: its checksums, then its index record.
    fn commit(
        &mut self,
        n: u64,
        sums: &[u32],
        actor: u32,
        origin: u64,
        end: EpisodeEnd,
        ret: f64,
    ) -> Result<EpisodeRecord, ArchiveError> {
        let first = self.steps;
        let entry = sums_entry(sums);
        self.sums.write_at(&entry, HEADER_LEN as u64 + self.episodes * self.sums_len as u64)?;
        if self.opts.sync {
            for io in self.columns.iter().chain([&self.sums]) {
                io.sync()?;
            }
        }
        let rec = EpisodeRecord {
            first_step: first,
            length: n,
            position: self.episodes,
            episode_return: ret,
            commit_us: super::now_unix_us(),
            actor,
            end,
            data_crc: crc32c::crc32c(&entry),
            origin,
        };
        self.index.write_at(
            &rec.encode(self.tag),
            (HEADER_LEN + self.episodes as usize * RECORD_LEN) as u64,
        )?;
        if self.opts.sync {
            self.index.sync()?;
        }
        self.steps += n;
        self.episodes += 1;
        Ok(rec)
    }

    /// Convenience for writers that know their episode's end separately:
    /// fills the flags column for `steps` (all columns but flags) and appends.
    pub fn append_episode_with_end(
        &mut self,
        columns: &[&[u8]],
        len: usize,
        end: EpisodeEnd,
        actor: u32,
    ) -> Result<EpisodeRecord, ArchiveError> {
        let mut flags = std::mem::take(&mut self.flags_scratch);
        crate::steps::episode_flags(&mut flags, len, end);
        let mut cols: Vec<&[u8]> = columns.to_vec();
        cols.push(&flags);
        let r = self.append_episode(&Steps { len, columns: cols }, actor);
        self.flags_scratch = flags;
        r
    }

    /// Seals the archive: writes `seal.json` with the final counts and
    /// return statistics and makes every file read-only (0400).
    pub fn seal(self) -> Result<SealInfo, ArchiveError> {
        self.seal_as(false)
    }

    pub(crate) fn seal_as(self, recovered: bool) -> Result<SealInfo, ArchiveError> {
        if self.poisoned {
            return Err(ArchiveError::Poisoned { path: self.dir.clone() });
        }
        self.refuse_partial()?;
        // Exactly the committed bytes, nothing after them.
        for (io, &s) in self.columns.iter().zip(&self.strides) {
            io.set_len(HEADER_LEN as u64 + self.steps * s)?;
        }
        self.index.set_len(HEADER_LEN as u64 + self.episodes * RECORD_LEN as u64)?;
        self.sums.set_len(HEADER_LEN as u64 + self.episodes * self.sums_len as u64)?;
        for io in self.files() {
            io.sync()?;
        }
        let mut scan = scan_files(
            &self.index.file,
            &self.index.path,
            &self.sums.file,
            &self.sums.path,
            self.tag,
            self.sums_len,
        )?;
        scan.trim(self.steps);
        if scan.records.len() as u64 != self.episodes || scan.steps != self.steps {
            let (off, what) = scan.stopped.unwrap_or((0, "index disagrees with the writer".into()));
            return Err(ArchiveError::corrupted(&self.index.path, off, what));
        }
        let info = SealInfo {
            sealed_unix_ms: now_unix_ms(),
            steps: self.steps,
            episodes: self.episodes,
            terminal_episodes: scan.records.iter().filter(|r| r.end == EpisodeEnd::Terminal).count()
                as u64,
            returns: ReturnStats::from_records(&scan.records),
            recovered,
        };
        let text = serde_json::to_vec_pretty(&info)
            .map_err(|e| ArchiveError::InvalidEpisode { what: e.to_string() })?;
        if let Some(f) = &self.opts.fault {
            if f.take(text.len() as u64) < text.len() as u64 {
                return Err(ArchiveError::InjectedFault { path: self.dir.join(SEAL_FILE) });
            }
        }
        write_atomic(&self.dir, SEAL_FILE, &text)?;
        let ro = std::fs::Permissions::from_mode(0o400);
        for io in self.files() {
            std::fs::set_permissions(&io.path, ro.clone())
                .map_err(|e| ArchiveError::io(&io.path, e))?;
        }
        for name in [META_FILE, SEAL_FILE] {
            let p = self.dir.join(name);
            std::fs::set_permissions(&p, ro.clone()).map_err(|e| ArchiveError::io(&p, e))?;
        }
        Ok(info)
    }

    /// Recovers an archive whose writer died and seals it (flagged as
    /// recovered), so it can serve as offline data.
    pub fn recover_and_seal(dir: &Path) -> Result<(Recovery, SealInfo), ArchiveError> {
        let (w, rec) = ArchiveWriter::reopen(dir, WriterOptions::default())?;
        let seal = w.seal_as(true)?;
        Ok((rec, seal))
    }
}

/// CRC-32C of `len` bytes of a file from `off`, read in 1 MiB pieces.
fn crc_of_range(io: &Io, off: u64, len: u64) -> Result<u32, ArchiveError> {
    let mut buf = vec![0u8; len.min(1 << 20) as usize];
    let mut crc = 0u32;
    let mut done = 0u64;
    while done < len {
        let n = (len - done).min(buf.len() as u64) as usize;
        io.file
            .read_exact_at(&mut buf[..n], off + done)
            .map_err(|e| ArchiveError::io(&io.path, e))?;
        crc = crc32c::crc32c_append(crc, &buf[..n]);
        done += n as u64;
    }
    Ok(crc)
}

/// Whether some process holds the writer lock of the archive whose index is
/// `index` (a writer lives). Read from /proc/locks, which takes no lock and
/// so never makes a writer's open fail; where it cannot be read, the
/// answer is a shared lock tried and dropped at once.
pub(crate) fn writer_holds_lock(index: &Path) -> bool {
    use std::os::unix::fs::MetadataExt;
    use std::os::unix::io::AsRawFd;
    let Ok(md) = std::fs::metadata(index) else { return false };
    if let Ok(locks) = std::fs::read_to_string("/proc/locks") {
        // "1: FLOCK  ADVISORY  WRITE 1234 08:01:5678 0 EOF": device
        // major:minor (hex) and inode of the locked file.
        let (major, minor) = (libc::major(md.dev()), libc::minor(md.dev()));
        let want = format!("{major:02x}:{minor:02x}:{}", md.ino());
        return locks
            .lines()
            .any(|l| l.contains("FLOCK") && l.split_whitespace().any(|w| w == want));
    }
    let Ok(f) = std::fs::File::open(index) else { return false };
    // SAFETY: a valid open fd; the lock goes with the file.
    unsafe { libc::flock(f.as_raw_fd(), libc::LOCK_SH | libc::LOCK_NB) != 0 }
}

/// Takes the archive's writer lock (an exclusive `flock` on its index,
/// held as long as the file is open): one writer per archive, across
/// processes.
fn lock_writer(io: &Io, dir: &Path) -> Result<(), ArchiveError> {
    use std::os::unix::io::AsRawFd;
    // SAFETY: a valid open fd.
    let rc = unsafe { libc::flock(io.file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
    if rc != 0 {
        let e = std::io::Error::last_os_error();
        if e.raw_os_error() == Some(libc::EWOULDBLOCK) {
            return Err(ArchiveError::Locked { path: dir.to_path_buf() });
        }
        return Err(ArchiveError::io(&io.path, e));
    }
    Ok(())
}

fn check_column_header(io: &Io, want: &ColumnHeader) -> Result<(), ArchiveError> {
    let mut b = [0u8; HEADER_LEN];
    let len = io.len()?;
    if len < HEADER_LEN as u64 {
        return Err(ArchiveError::corrupted(&io.path, len, "file is shorter than its header"));
    }
    io.file.read_exact_at(&mut b, 0).map_err(|e| ArchiveError::io(&io.path, e))?;
    let got = ColumnHeader::decode(&b)
        .map_err(|(o, what)| ArchiveError::corrupted(&io.path, o as u64, what))?;
    if &got != want {
        return Err(ArchiveError::corrupted(
            &io.path,
            0,
            format!("header {got:?} disagrees with meta.json ({want:?})"),
        ));
    }
    Ok(())
}

/// Checks an episode against the schema and the RLDS flag rules; returns
/// how it ended and its undiscounted return.
pub(crate) fn check_episode(
    schema: &Schema,
    steps: &Steps<'_>,
) -> Result<(EpisodeEnd, f64), ArchiveError> {
    match check_part(schema, steps, 0, 0.0)? {
        (Some(end), ret) => Ok((end, ret)),
        (None, _) => Err(ArchiveError::InvalidEpisode {
            what: format!(
                "step {}: flags {:#04b}: only step 0 is_first, only the last step is_last",
                steps.len - 1,
                steps.columns[steps.columns.len() - 1][steps.len - 1]
            ),
        }),
    }
}

/// Checks `steps` as the part of an episode after its first `at` steps:
/// the schema, the values, and the flags (only the episode's first step
/// is_first; is_last, and is_terminal with it, only on the part's last
/// step, which then ends the episode: its end is returned). Also returns
/// the episode's return so far: `ret`, the return of its first `at`
/// steps, plus the first reward element of each step of the part but the
/// episode's last (added in step order, so that the sum is the same
/// however the episode is cut).
pub(crate) fn check_part(
    schema: &Schema,
    steps: &Steps<'_>,
    at: u64,
    ret: f64,
) -> Result<(Option<EpisodeEnd>, f64), ArchiveError> {
    let bad = |what: String| ArchiveError::InvalidEpisode { what };
    steps.check(schema).map_err(|e| bad(e.to_string()))?;
    let n = steps.len;
    if n == 0 {
        return Err(bad(if at == 0 {
            "an episode has at least one step".into()
        } else {
            "a part of an episode has at least one step".into()
        }));
    }
    let flags = steps.columns[steps.columns.len() - 1];
    for (i, &f) in flags.iter().enumerate() {
        let step = at + i as u64;
        let want_first = step == 0;
        let may_last = i == n - 1;
        let last = f & FLAG_LAST != 0;
        if (f & FLAG_FIRST != 0) != want_first || (last && !may_last) {
            return Err(bad(format!(
                "step {step}: flags {f:#04b}: only step 0 is_first, only the last step is_last"
            )));
        }
        if f & FLAG_TERMINAL != 0 && !last {
            return Err(bad(format!("step {step}: is_terminal on a step that is not the last")));
        }
        if f & !(FLAG_FIRST | FLAG_LAST | FLAG_TERMINAL) != 0 {
            return Err(bad(format!("step {step}: unknown flag bits {f:#04b}")));
        }
    }
    let end = match flags[n - 1] {
        f if f & FLAG_LAST == 0 => None,
        f if f & FLAG_TERMINAL != 0 => Some(EpisodeEnd::Terminal),
        _ => Some(EpisodeEnd::Truncated),
    };
    // The episode's last step's reward is not part of its return.
    let counted = if end.is_some() { n - 1 } else { n };
    let ncols = steps.columns.len();
    let reward = steps.columns[ncols - 3];
    let discount = steps.columns[ncols - 2];
    let per = schema.reward.elements();
    let mut ret = ret;
    for (i, chunk) in reward.chunks_exact(4).enumerate() {
        let r = f32::from_le_bytes([chunk[0], chunk[1], chunk[2], chunk[3]]);
        if !r.is_finite() {
            return Err(bad(format!("step {}: reward {r} is not finite", at + (i / per) as u64)));
        }
        if i % per == 0 && i / per < counted {
            ret += f64::from(r);
        }
    }
    for (i, chunk) in discount.chunks_exact(4).enumerate() {
        let d = f32::from_le_bytes([chunk[0], chunk[1], chunk[2], chunk[3]]);
        if !(0.0..=1.0).contains(&d) {
            return Err(bad(format!("step {}: discount {d} is not in [0, 1]", at + i as u64)));
        }
    }
    Ok((end, ret))
}
