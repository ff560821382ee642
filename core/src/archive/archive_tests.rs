//! Tests of the archive writer, reader, recovery and verify.

use super::*;
use crate::schema::Schema;
use crate::steps::{StepBuf, Steps};
use crate::testing::{episode, small_schema};
use proptest::prelude::{any, prop_assert, prop_assert_eq, proptest, ProptestConfig};
use std::os::unix::fs::PermissionsExt;

fn info(name: &str) -> ExperimentInfo {
    ExperimentInfo {
        name: name.into(),
        task: "synthetic".into(),
        algorithm: "none".into(),
        seed: 1,
        tags: vec!["t".into()],
        sources: vec![],
        ..ExperimentInfo::default()
    }
}

fn end_of(i: u64) -> EpisodeEnd {
    if i % 3 == 0 {
        EpisodeEnd::Terminal
    } else {
        EpisodeEnd::Truncated
    }
}

fn len_of(i: u64) -> u64 {
    1 + (i * 7 + 3) % 13
}

/// Checks that `a` holds exactly episodes 0..n of the synthetic pattern.
fn check_content(a: &Archive, schema: &Schema, n: u64) {
    assert_eq!(a.episodes(), n);
    let records = a.records().unwrap();
    let mut first = 0;
    for (i, r) in records.iter().enumerate() {
        let i = i as u64;
        assert_eq!((r.first_step, r.length, r.position, r.end), (first, len_of(i), i, end_of(i)));
        let want = episode(schema, i, len_of(i), end_of(i));
        for c in 0..schema.columns().len() {
            let s = schema.columns()[c].stride() as u64;
            assert_eq!(
                &a.column(c)[(first * s) as usize..((first + r.length) * s) as usize],
                want.column(c),
                "episode {i} column {c}"
            );
        }
        first += r.length;
    }
    assert_eq!(a.steps(), first);
}

#[test]
fn write_reopen_seal_verify() {
    let dir = tempfile::tempdir().unwrap();
    let schema = small_schema();
    let mut w =
        ArchiveWriter::create(dir.path(), info("exp"), schema.clone(), WriterOptions::default())
            .unwrap();
    for i in 0..10 {
        let ep = episode(&schema, i, len_of(i), end_of(i));
        let r = w.append_episode(&ep.as_steps(), 7).unwrap();
        assert_eq!(r.actor, 7);
    }
    let path = w.dir().to_path_buf();
    // Readable while unsealed.
    let a = Archive::open(&path).unwrap();
    assert!(!a.is_sealed());
    check_content(&a, &schema, 10);
    let seal = w.seal().unwrap();
    assert_eq!(seal.episodes, 10);
    assert!(!seal.recovered);
    let a = Archive::open(&path).unwrap();
    assert!(a.is_sealed());
    check_content(&a, &schema, 10);
    assert_eq!(a.return_stats().unwrap().episodes, 10);
    let rep = verify(&path);
    assert!(rep.ok(), "{:?}", rep.damage);
    assert_eq!(rep.episodes_checked, 10);
    for e in std::fs::read_dir(&path).unwrap() {
        let m = e.unwrap().metadata().unwrap();
        assert_eq!(m.permissions().mode() & 0o777, 0o400);
    }
    assert!(matches!(
        ArchiveWriter::reopen(&path, WriterOptions::default()),
        Err(ArchiveError::Sealed { .. })
    ));
    // Listing sees exactly this archive.
    let dirs = list_archive_dirs(dir.path()).unwrap();
    assert_eq!(dirs, vec![path]);
}

/// An archive's smallest files are read into memory up to the resident
/// allowance and the rest mapped; the bytes are the same either way, for
/// an archive being written and a sealed one.
#[test]
fn small_files_are_read_large_ones_mapped_with_the_same_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let schema = small_schema();
    let mut w =
        ArchiveWriter::create(dir.path(), info("exp"), schema.clone(), WriterOptions::default())
            .unwrap();
    for i in 0..10 {
        w.append_episode(&episode(&schema, i, len_of(i), end_of(i)).as_steps(), 0).unwrap();
    }
    let path = w.dir().to_path_buf();
    let mut w = Some(w);
    let files = 2 + schema.columns().len();
    let sizes = |a: &Archive| {
        let mut v: Vec<u64> =
            (0..schema.columns().len()).map(|c| 64 + a.column(c).len() as u64).collect();
        v.push(64 + a.episodes() * 64);
        v.sort();
        v
    };
    for sealed in [false, true] {
        if sealed {
            w.take().unwrap().seal().unwrap();
        }
        let all_mapped = Archive::open_resident(&path, 0).unwrap();
        assert_eq!((all_mapped.mappings(), all_mapped.resident_bytes()), (files, 0));
        check_content(&all_mapped, &schema, 10);
        let all_read = Archive::open(&path).unwrap();
        assert_eq!(all_read.mappings(), 0, "a small archive is read whole");
        check_content(&all_read, &schema, 10);
        // Room for the two smallest files only: the others are mapped.
        let s = sizes(&all_mapped);
        let two = Archive::open_resident(&path, s[0] + s[1]).unwrap();
        assert!(
            two.mappings() >= files - 3 && two.mappings() <= files - 2,
            "{} mappings",
            two.mappings()
        );
        assert!(two.resident_bytes() as u64 <= s[0] + s[1] && two.resident_bytes() > 0);
        check_content(&two, &schema, 10);
        assert_eq!(two.records().unwrap(), all_read.records().unwrap());
    }
}

#[test]
fn invalid_episodes_are_rejected_and_change_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let schema = small_schema();
    let mut w =
        ArchiveWriter::create(dir.path(), info("bad"), schema.clone(), WriterOptions::default())
            .unwrap();
    w.append_episode(&episode(&schema, 0, 4, EpisodeEnd::Terminal).as_steps(), 0).unwrap();
    // Flags: is_last in the middle.
    let mut ep = episode(&schema, 1, 4, EpisodeEnd::Truncated);
    let mut cols: Vec<Vec<u8>> =
        (0..schema.columns().len()).map(|c| ep.column(c).to_vec()).collect();
    cols.last_mut().unwrap()[1] = crate::schema::FLAG_LAST;
    let steps = crate::steps::Steps { len: 4, columns: cols.iter().map(Vec::as_slice).collect() };
    assert!(matches!(w.append_episode(&steps, 0), Err(ArchiveError::InvalidEpisode { .. })));
    // Non-finite reward.
    let rc = schema.column_index("reward").unwrap();
    let mut cols2 = cols.clone();
    cols2.last_mut().unwrap().copy_from_slice(ep.column(schema.columns().len() - 1));
    cols2[rc][0..4].copy_from_slice(&f32::NAN.to_le_bytes());
    let steps = crate::steps::Steps { len: 4, columns: cols2.iter().map(Vec::as_slice).collect() };
    let e = w.append_episode(&steps, 0).unwrap_err().to_string();
    assert!(e.contains("not finite"), "{e}");
    // Wrong size.
    let steps = crate::steps::Steps { len: 5, columns: cols2.iter().map(Vec::as_slice).collect() };
    assert!(w.append_episode(&steps, 0).is_err());
    // Empty.
    ep.clear();
    assert!(w.append_episode(&ep.as_steps(), 0).is_err());
    assert_eq!((w.episodes(), w.steps()), (1, 4));
    let path = w.dir().to_path_buf();
    w.seal().unwrap();
    assert!(verify(&path).ok());
}

#[test]
fn reopen_cuts_an_uncommitted_tail() {
    let dir = tempfile::tempdir().unwrap();
    let schema = small_schema();
    let mut w =
        ArchiveWriter::create(dir.path(), info("tail"), schema.clone(), WriterOptions::default())
            .unwrap();
    for i in 0..3 {
        w.append_episode(&episode(&schema, i, len_of(i), end_of(i)).as_steps(), 0).unwrap();
    }
    let path = w.dir().to_path_buf();
    drop(w);
    // A torn tail: garbage after every column and half a record.
    for e in std::fs::read_dir(&path).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "bin") {
            use std::io::Write;
            let mut f = std::fs::OpenOptions::new().append(true).open(&p).unwrap();
            f.write_all(&[0xAB; 37]).unwrap();
        }
    }
    let a = Archive::open(&path).unwrap();
    check_content(&a, &schema, 3);
    drop(a);
    let (mut w, rec) = ArchiveWriter::reopen(&path, WriterOptions::default()).unwrap();
    assert_eq!((rec.episodes, rec.steps), (3, w.steps()));
    assert_eq!(rec.bytes_cut, 37 * (schema.columns().len() as u64 + 2));
    assert!(rec.index_stopped.is_some());
    w.append_episode(&episode(&schema, 3, len_of(3), end_of(3)).as_steps(), 0).unwrap();
    w.seal().unwrap();
    let a = Archive::open(&path).unwrap();
    check_content(&a, &schema, 4);
    assert!(verify(&path).ok());
}

#[test]
fn recover_and_seal_marks_recovered() {
    let dir = tempfile::tempdir().unwrap();
    let schema = small_schema();
    let mut w =
        ArchiveWriter::create(dir.path(), info("r"), schema.clone(), WriterOptions::default())
            .unwrap();
    w.append_episode(&episode(&schema, 0, 5, EpisodeEnd::Terminal).as_steps(), 0).unwrap();
    let path = w.dir().to_path_buf();
    drop(w);
    let (rec, seal) = ArchiveWriter::recover_and_seal(&path).unwrap();
    assert_eq!(rec.episodes, 1);
    assert!(seal.recovered);
    assert!(Archive::open(&path).unwrap().is_sealed());
}

/// A create that fails at any byte of its files (a full disk) leaves
/// nothing under `archives/`: before, its `.tmp-<id>` folder stayed for
/// good.
#[test]
fn a_failed_create_leaves_no_folder() {
    let dir = tempfile::tempdir().unwrap();
    let mut failed = 0;
    for budget in 0..4096 {
        let opts = WriterOptions::new(true).with_fault(FaultPlan::after_bytes(budget));
        if ArchiveWriter::create(dir.path(), info("full"), small_schema(), opts).is_ok() {
            break;
        }
        failed += 1;
        let left: Vec<_> = std::fs::read_dir(dir.path().join("archives"))
            .unwrap()
            .flatten()
            .map(|e| e.file_name())
            .collect();
        assert!(left.is_empty(), "budget {budget}: {left:?}");
    }
    assert!(failed > 0 && failed < 4096, "{failed} failed creates");
}

/// Total bytes a writer puts through its files for `n` episodes, after
/// creation.
fn run_with_fault(
    root: &std::path::Path,
    budget: u64,
    sync: bool,
    n: u64,
) -> (std::path::PathBuf, u64, bool) {
    let schema = small_schema();
    let fault = FaultPlan::after_bytes(budget);
    let opts = WriterOptions::new(sync).with_fault(fault.clone());
    let mut w = match ArchiveWriter::create(root, info("crash"), schema.clone(), opts) {
        Ok(w) => w,
        Err(_) => return (std::path::PathBuf::new(), 0, false),
    };
    let path = w.dir().to_path_buf();
    let mut ok = 0;
    for i in 0..n {
        match w.append_episode(&episode(&schema, i, len_of(i), end_of(i)).as_steps(), 0) {
            Ok(_) => ok += 1,
            Err(ArchiveError::InjectedFault { .. }) => return (path, ok, true),
            Err(e) => panic!("unexpected error {e}"),
        }
    }
    let sealed = w.seal().is_ok();
    (path, ok, !sealed)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]
    /// A writer that dies at any byte of its write path leaves an archive
    /// that reopens with every acknowledged episode intact and nothing
    /// past the last committed one.
    #[test]
    fn crash_at_any_byte_keeps_every_committed_episode(budget in 0u64..12_000, sync in any::<bool>()) {
        let dir = tempfile::tempdir().unwrap();
        let schema = small_schema();
        let (path, acked, crashed) = run_with_fault(dir.path(), budget, sync, 12);
        if path.as_os_str().is_empty() {
            // Died while creating: no archive may appear, nor the half-made
            // folder (issue 36, item 14: it was left for good).
            prop_assert!(list_archive_dirs(dir.path()).unwrap().is_empty());
            let left: Vec<_> = std::fs::read_dir(dir.path().join("archives")).unwrap().flatten().map(|e| e.file_name()).collect();
            prop_assert!(left.is_empty(), "{:?}", left);
            return Ok(());
        }
        if !crashed {
            let a = Archive::open(&path).unwrap();
            prop_assert!(a.is_sealed());
            check_content(&a, &schema, 12);
            return Ok(());
        }
        if read_seal(&path).unwrap().is_some() {
            // The crash hit after seal.json was in place.
            let a = Archive::open(&path).unwrap();
            check_content(&a, &schema, acked);
            return Ok(());
        }
        // Readable as is, before recovery.
        let a = Archive::open(&path).unwrap();
        let seen = a.episodes();
        // The episode in flight may have been committed before its final
        // sync failed; never more.
        prop_assert!(seen == acked || seen == acked + 1, "acked {} seen {}", acked, seen);
        check_content(&a, &schema, seen);
        drop(a);
        let (w, rec) = ArchiveWriter::reopen(&path, WriterOptions::default()).unwrap();
        prop_assert_eq!(rec.episodes, seen);
        w.seal().unwrap();
        let a = Archive::open(&path).unwrap();
        check_content(&a, &schema, seen);
        let rep = verify(&path);
        prop_assert!(rep.ok(), "{:?}", rep.damage);
    }
}

#[test]
fn verify_finds_a_damaged_record_in_the_middle_of_an_unsealed_index() {
    let dir = tempfile::tempdir().unwrap();
    let schema = small_schema();
    let mut w =
        ArchiveWriter::create(dir.path(), info("mid"), schema.clone(), WriterOptions::default())
            .unwrap();
    for i in 0..5 {
        w.append_episode(&episode(&schema, i, len_of(i), end_of(i)).as_steps(), 0).unwrap();
    }
    let path = w.dir().to_path_buf();
    drop(w);
    assert!(verify(&path).ok());
    let off = (HEADER_LEN + 2 * RECORD_LEN + 5) as u64;
    {
        use std::os::unix::fs::FileExt;
        let f = std::fs::OpenOptions::new().write(true).open(path.join("index.bin")).unwrap();
        f.write_all_at(&[0xEE], off).unwrap();
    }
    let a = Archive::open(&path).unwrap();
    assert_eq!(a.episodes(), 2, "the committed prefix stops at the damaged record");
    let rep = verify(&path);
    assert_eq!(rep.damage.len(), 1, "{:?}", rep.damage);
    assert_eq!(rep.damage[0].offset, (HEADER_LEN + 2 * RECORD_LEN) as u64);
    assert!(rep.damage[0].what.contains("in the middle"));
}

#[test]
fn hostile_files_are_errors_not_hangs_or_aborts() {
    let dir = tempfile::tempdir().unwrap();
    let schema = small_schema();
    let mut w = ArchiveWriter::create(
        dir.path(),
        info("hostile"),
        schema.clone(),
        WriterOptions::default(),
    )
    .unwrap();
    w.append_episode(&episode(&schema, 0, 5, EpisodeEnd::Terminal).as_steps(), 0).unwrap();
    let path = w.dir().to_path_buf();
    // One writer per archive, across processes (flock).
    assert!(matches!(
        ArchiveWriter::reopen(&path, WriterOptions::default()),
        Err(ArchiveError::Locked { .. })
    ));
    drop(w);
    // A sparse terabyte index: the scan reads what it needs, allocates nothing big.
    let idx = path.join("index.bin");
    std::fs::OpenOptions::new().write(true).open(&idx).unwrap().set_len(1 << 40).unwrap();
    let a = Archive::open(&path).unwrap();
    assert_eq!(a.episodes(), 1);
    drop(a);
    let (w, rec) = ArchiveWriter::reopen(&path, WriterOptions::default()).unwrap();
    assert_eq!(rec.episodes, 1);
    drop(w);
    assert_eq!(std::fs::metadata(&idx).unwrap().len(), (HEADER_LEN + RECORD_LEN) as u64);
    // A FIFO in place of meta.json: an error, not a hang.
    std::fs::remove_file(path.join(META_FILE)).unwrap();
    let c = std::ffi::CString::new(path.join(META_FILE).as_os_str().as_encoded_bytes()).unwrap();
    // SAFETY: valid C string.
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
    let e = Archive::open(&path).unwrap_err();
    assert!(e.to_string().contains("not a regular file"), "{e}");
    assert!(!verify(&path).ok());
}

/// `verify` while a writer appends (a live archive) checks the committed
/// prefix and never calls the growing tail damage; once the writer is gone
/// the whole archive verifies, and the lock is seen exactly while held.
#[test]
fn verify_during_appends_never_reports_damage() {
    let dir = tempfile::tempdir().unwrap();
    let schema = small_schema();
    let mut w =
        ArchiveWriter::create(dir.path(), info("live"), schema.clone(), WriterOptions::new(false))
            .unwrap();
    w.append_episode(&episode(&schema, 0, 3, EpisodeEnd::Terminal).as_steps(), 0).unwrap();
    let path = w.dir().to_path_buf();
    assert!(writer_holds_lock(&path.join("index.bin")), "the writer's lock is not seen");
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let writer = {
        let (stop, schema) = (stop.clone(), schema.clone());
        std::thread::spawn(move || {
            let mut i = 1;
            while !stop.load(std::sync::atomic::Ordering::Relaxed) && i < 20_000 {
                w.append_episode(&episode(&schema, i, len_of(i), end_of(i)).as_steps(), 0).unwrap();
                i += 1;
            }
            w
        })
    };
    let mut live = 0;
    for _ in 0..300 {
        let rep = verify(&path);
        assert!(rep.ok(), "a live archive reported damaged: {:?}", rep.damage);
        live += usize::from(rep.live);
    }
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let w = writer.join().unwrap();
    assert!(live > 0, "no verify saw the writer");
    drop(w);
    assert!(!writer_holds_lock(&path.join("index.bin")), "the lock outlived its writer");
    let rep = verify(&path);
    assert!(rep.ok() && !rep.live, "{:?}", rep.damage);
}

#[test]
fn archive_ids_carry_the_utc_time_of_creation() {
    use super::writer::utc_stamp;
    assert_eq!(utc_stamp(0), "19700101-000000");
    assert_eq!(utc_stamp(951_782_400_000 + 999), "20000229-000000"); // a leap day; milliseconds dropped
    assert_eq!(utc_stamp(1_700_000_000_000), "20231114-221320");
    assert_eq!(utc_stamp(u64::MAX), "99991231-235959");
}

/// `ep`'s steps `a..b` as a part of it.
fn part<'a>(schema: &Schema, ep: &'a StepBuf, a: usize, b: usize) -> Steps<'a> {
    let columns = (0..schema.columns().len())
        .map(|c| {
            let s = schema.columns()[c].stride();
            &ep.column(c)[a * s..b * s]
        })
        .collect();
    Steps { len: b - a, columns }
}

/// Episodes written in parts are the same archive, byte for byte in its
/// columns and return statistics, as those written whole; an unfinished
/// one blocks other appends and the seal, and a crash drops it.
#[test]
fn episodes_written_in_parts_equal_whole_ones() {
    let dir = tempfile::tempdir().unwrap();
    let schema = small_schema();
    let mut whole =
        ArchiveWriter::create(dir.path(), info("whole"), schema.clone(), WriterOptions::default())
            .unwrap();
    let mut parts =
        ArchiveWriter::create(dir.path(), info("parts"), schema.clone(), WriterOptions::default())
            .unwrap();
    for i in 0..12 {
        let ep = episode(&schema, i, len_of(i), end_of(i));
        let want = whole.append_episode(&ep.as_steps(), 3).unwrap();
        let n = len_of(i) as usize;
        // Parts of 1, 2, 3, ... steps, the last one shorter.
        let (mut a, mut k, mut got) = (0, 1, None);
        while a < n {
            let b = (a + k).min(n);
            assert!(got.is_none(), "committed before its last part");
            got = parts.append_episode_part(&part(&schema, &ep, a, b), 3, 0).unwrap();
            assert_eq!(parts.partial_steps(), if b < n { b as u64 } else { 0 });
            (a, k) = (b, k + 1);
        }
        let got = got.expect("the last part commits");
        assert_eq!(
            (got.first_step, got.length, got.end, got.episode_return, got.data_crc),
            (want.first_step, want.length, want.end, want.episode_return, want.data_crc),
            "episode {i}"
        );
    }
    // An unfinished episode refuses a whole one and the seal; a part that
    // is_first again is refused and changes nothing.
    let ep = episode(&schema, 12, len_of(12), end_of(12));
    assert!(len_of(12) > 2);
    parts.append_episode_part(&part(&schema, &ep, 0, 1), 3, 0).unwrap();
    let refused = parts.append_episode(&ep.as_steps(), 3).unwrap_err().to_string();
    assert!(refused.contains("unfinished (1 steps so far)"), "{refused}");
    let again = parts.append_episode_part(&part(&schema, &ep, 0, 1), 3, 0).unwrap_err();
    assert!(again.to_string().contains("step 1: flags"), "{again}");
    assert_eq!(parts.partial_steps(), 1);
    let path = parts.dir().to_path_buf();
    // A crash with the episode unfinished: reopening drops its part.
    drop(parts);
    let (parts, rec) = ArchiveWriter::reopen(&path, WriterOptions::default()).unwrap();
    assert_eq!((rec.episodes, parts.partial_steps()), (12, 0));
    assert!(rec.bytes_cut > 0);
    parts.seal().unwrap();
    whole.seal().unwrap();
    let a = Archive::open(&path).unwrap();
    check_content(&a, &schema, 12);
    assert!(verify(&path).ok());
    let mut refused = ArchiveWriter::create(
        dir.path(),
        info("unfinished"),
        schema.clone(),
        WriterOptions::default(),
    )
    .unwrap();
    refused.append_episode_part(&part(&schema, &ep, 0, 2), 3, 0).unwrap();
    assert!(refused.seal().unwrap_err().to_string().contains("unfinished (2 steps so far)"));
}
