//! Whole-system tests of the storage layer: a writer process killed with
//! SIGKILL mid-append, damaged archives of every kind, numpy reading a
//! column from the documented format alone, and sampling from a
//! million-step archive without reading it whole.

use raed_client::archive::{
    self, Archive, ArchiveError, ArchiveWriter, EpisodeEnd, EpisodeRecord, ExperimentInfo,
    WriterOptions, HEADER_LEN, RECORD_LEN,
};
use raed_client::batch::{BatchBuf, ItemSpec};
use raed_client::mix::Schedule;
use raed_client::sampler::{Sampler, SamplerConfig};
use raed_client::schema::{DType, Field, Schema};
use raed_client::select::{OfflineSet, Selection, SourceSpec};
use raed_client::testing::{episode, small_schema};
use raed_tests::{check_synthetic, episode_end, episode_len};
use std::io::{BufRead, BufReader};
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// Longest any child-process step may take before the test fails (a
/// watchdog, not a timing assertion).
const WATCHDOG: Duration = Duration::from_secs(60);

#[test]
fn writer_killed_mid_append_loses_nothing_committed() {
    let root = tempfile::tempdir().unwrap();
    let mut rng = raed_client::rng::Rng::new(11);
    for round in 0..6u64 {
        let target = 1 + rng.below(30);
        let sync = if round % 2 == 0 { "sync" } else { "nosync" };
        let mut child = Command::new(env!("CARGO_BIN_EXE_raed-test-writer"))
            .arg(root.path())
            .arg("1000000")
            .arg(sync)
            .stdout(Stdio::piped())
            .spawn()
            .unwrap();
        let stdout = child.stdout.take().unwrap();
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                if tx.send(line.unwrap_or_default()).is_err() {
                    break;
                }
            }
        });
        let mut dir = PathBuf::new();
        let mut acked = 0u64;
        while acked < target {
            let line = rx.recv_timeout(WATCHDOG).expect("writer child went silent");
            if let Some(d) = line.strip_prefix("dir ") {
                dir = PathBuf::from(d);
            } else if let Some(n) = line.strip_prefix("committed ") {
                acked = n.parse().unwrap();
            }
        }
        // Let it get a random way into its next append, then kill it.
        let until = Instant::now() + Duration::from_micros(rng.below(3000));
        while Instant::now() < until {
            std::hint::spin_loop();
        }
        child.kill().unwrap();
        let status = child.wait().unwrap();
        assert!(!status.success());
        while let Ok(line) = rx.try_recv() {
            if let Some(n) = line.strip_prefix("committed ") {
                acked = n.parse().unwrap();
            }
        }
        // Readable as it was left: every acknowledged episode, intact.
        let a = Archive::open(&dir).unwrap();
        let seen = check_synthetic(&a).unwrap();
        assert!(
            seen == acked || seen == acked + 1,
            "round {round}: acked {acked}, archive holds {seen}"
        );
        drop(a);
        // Recovery cuts the torn tail; the archive seals and verifies.
        let (rec, seal) = ArchiveWriter::recover_and_seal(&dir).unwrap();
        assert_eq!(rec.episodes, seen);
        assert!(seal.recovered);
        let a = Archive::open(&dir).unwrap();
        assert_eq!(check_synthetic(&a).unwrap(), seen);
        let rep = archive::verify(&dir);
        assert!(rep.ok(), "{:?}", rep.damage);
    }
}

/// A sealed archive of 10 synthetic episodes; returns its directory.
fn sealed_archive(root: &Path) -> PathBuf {
    let schema = small_schema();
    let info = ExperimentInfo { name: "damage".into(), ..ExperimentInfo::default() };
    let mut w =
        ArchiveWriter::create(root, info, schema.clone(), WriterOptions::default()).unwrap();
    for i in 0..10 {
        w.append_episode(&episode(&schema, i, episode_len(i), episode_end(i)).as_steps(), 0)
            .unwrap();
    }
    let dir = w.dir().to_path_buf();
    w.seal().unwrap();
    dir
}

/// A writable copy of an archive directory under a fresh root.
fn copy_of(src: &Path) -> (tempfile::TempDir, PathBuf) {
    let root = tempfile::tempdir().unwrap();
    let dst = root.path().join("archives").join(src.file_name().unwrap());
    std::fs::create_dir_all(&dst).unwrap();
    for e in std::fs::read_dir(src).unwrap() {
        let p = e.unwrap().path();
        let to = dst.join(p.file_name().unwrap());
        std::fs::copy(&p, &to).unwrap();
        std::fs::set_permissions(&to, std::fs::Permissions::from_mode(0o600)).unwrap();
    }
    (root, dst)
}

fn col_file(dir: &Path, field: &str) -> PathBuf {
    let meta: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("meta.json")).unwrap()).unwrap();
    let cols = meta["columns"].as_array().unwrap();
    let c = cols.iter().find(|c| c["field"] == field).unwrap();
    dir.join(c["file"].as_str().unwrap())
}

fn corrupted(e: ArchiveError) -> (PathBuf, u64, String) {
    match e {
        ArchiveError::Corrupted { path, offset, what } => (path, offset, what),
        other => panic!("expected Corrupted, got {other:?}"),
    }
}

fn patch(path: &Path, offset: u64, bytes: &[u8]) {
    use std::os::unix::fs::FileExt;
    let f = std::fs::OpenOptions::new().write(true).open(path).unwrap();
    f.write_all_at(bytes, offset).unwrap();
}

#[test]
fn damaged_archives_yield_the_documented_errors() {
    let base = tempfile::tempdir().unwrap();
    let good = sealed_archive(base.path());
    assert!(archive::verify(&good).ok());

    // Truncated column.
    let (_r, dir) = copy_of(&good);
    let img = col_file(&dir, "img");
    let len = std::fs::metadata(&img).unwrap().len();
    std::fs::OpenOptions::new().write(true).open(&img).unwrap().set_len(len - 10).unwrap();
    let (path, offset, what) = corrupted(Archive::open(&dir).unwrap_err());
    assert_eq!((path.as_path(), offset), (img.as_path(), len - 10), "{what}");
    let rep = archive::verify(&dir);
    assert_eq!(rep.damage[0].path, img);

    // Flipped bytes inside column data: opens, verify pinpoints the range.
    let (_r, dir) = copy_of(&good);
    let x = col_file(&dir, "x");
    let at = HEADER_LEN as u64 + 12 * 500 + 3;
    patch(&x, at, &[0xFF, 0x00, 0xFF]);
    let a = Archive::open(&dir).unwrap();
    drop(a);
    let rep = archive::verify(&dir);
    assert_eq!(rep.damage.len(), 1, "{:?}", rep.damage);
    let d = &rep.damage[0];
    assert_eq!(d.path, x);
    assert!(d.offset <= at, "{d}");
    assert!(d.what.contains("fail their checksum"), "{d}");
    let end: u64 = d.what.split("..").nth(1).unwrap().split(' ').next().unwrap().parse().unwrap();
    assert!(at < end, "{d}");

    // Wrong magic.
    let (_r, dir) = copy_of(&good);
    let id = col_file(&dir, "id");
    patch(&id, 0, b"XAEDCOL\0");
    let (path, offset, what) = corrupted(Archive::open(&dir).unwrap_err());
    assert_eq!((path, offset), (id, 0));
    assert!(what.contains("magic"), "{what}");

    // Foreign files: random bytes for the index, text for meta.json.
    let (_r, dir) = copy_of(&good);
    let mut rng = raed_client::rng::Rng::new(3);
    let junk: Vec<u8> = (0..4096).map(|_| rng.next_u64() as u8).collect();
    std::fs::write(dir.join("index.bin"), &junk).unwrap();
    let (path, offset, _) = corrupted(Archive::open(&dir).unwrap_err());
    assert_eq!((path, offset), (dir.join("index.bin"), 0));
    std::fs::write(dir.join("meta.json"), b"hello, not json").unwrap();
    assert!(matches!(Archive::open(&dir), Err(ArchiveError::Foreign { .. })));
    assert!(!archive::verify(&dir).ok());

    // A header whose checksum fails (one bit of the stride).
    let (_r, dir) = copy_of(&good);
    let act = col_file(&dir, "action");
    patch(&act, 16, &[9]);
    let (path, offset, _) = corrupted(Archive::open(&dir).unwrap_err());
    assert_eq!((path, offset), (act, 60));

    // A missing file.
    let (_r, dir) = copy_of(&good);
    std::fs::remove_file(dir.join("sums.bin")).unwrap();
    match Archive::open(&dir).unwrap_err() {
        ArchiveError::Missing { path } => assert_eq!(path, dir.join("sums.bin")),
        other => panic!("expected Missing, got {other:?}"),
    }
    assert!(!archive::verify(&dir).ok());

    // An index record, with a valid checksum, that points past the end of
    // the columns.
    let (_r, dir) = copy_of(&good);
    let a = Archive::open(&dir).unwrap();
    let tag = a.meta().tag_value().unwrap();
    let mut rec: EpisodeRecord = a.record(9).unwrap();
    rec.first_step = a.steps() + 100;
    drop(a);
    let off = (HEADER_LEN + 9 * RECORD_LEN) as u64;
    patch(&dir.join("index.bin"), off, &rec.encode(tag));
    let a = std::sync::Arc::new(Archive::open(&dir).unwrap());
    let (path, offset, what) = corrupted(a.record(9).unwrap_err());
    assert_eq!((path, offset), (dir.join("index.bin"), off));
    assert!(what.contains("past the end"), "{what}");
    assert!(OfflineSet::resolve(&Selection { sources: vec![SourceSpec::all()] }, &[a]).is_err());
    let rep = archive::verify(&dir);
    assert!(
        rep.damage.iter().any(|d| d.path == dir.join("index.bin") && d.offset == off),
        "{:?}",
        rep.damage
    );

    // A flipped byte in an index record: its checksum fails.
    let (_r, dir) = copy_of(&good);
    let off = (HEADER_LEN + 4 * RECORD_LEN + 9) as u64;
    patch(&dir.join("index.bin"), off, &[0x55]);
    let rep = archive::verify(&dir);
    assert_eq!(rep.damage.len(), 1, "{:?}", rep.damage);
    assert_eq!(
        (rep.damage[0].path.clone(), rep.damage[0].offset),
        (dir.join("index.bin"), (HEADER_LEN + 4 * RECORD_LEN + 60) as u64)
    );

    // A garbled seal.
    let (_r, dir) = copy_of(&good);
    std::fs::write(dir.join("seal.json"), b"{ \"steps\": ").unwrap();
    let (path, _, _) = corrupted(Archive::open(&dir).unwrap_err());
    assert_eq!(path, dir.join("seal.json"));

    // The damaged copies never touched the original.
    assert!(archive::verify(&good).ok());
}

#[test]
fn numpy_reads_a_column_from_the_documented_format() {
    let python = match Command::new("python3").arg("--version").output() {
        Ok(o) if o.status.success() => "python3",
        _ => {
            eprintln!("SKIPPED: python3 is not installed; the numpy format test did not run");
            return;
        }
    };
    let root = tempfile::tempdir().unwrap();
    let schema = small_schema();
    let info = ExperimentInfo { name: "np".into(), ..ExperimentInfo::default() };
    let mut w =
        ArchiveWriter::create(root.path(), info, schema.clone(), WriterOptions::default()).unwrap();
    for i in 0..6 {
        w.append_episode(
            &episode(&schema, i, episode_len(i) % 17 + 1, episode_end(i)).as_steps(),
            0,
        )
        .unwrap();
    }
    let dir = w.dir().to_path_buf();
    // Unsealed first (steps from the index), then sealed (steps from the seal).
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("python/read_archive.py");
    for sealed in [false, true] {
        let out = Command::new(python).arg(&script).arg(&dir).output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            out.status.success(),
            "read_archive.py failed (numpy installed by scripts/setup.sh?): {stderr}"
        );
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        let a = Archive::open(&dir).unwrap();
        assert_eq!(v["steps"].as_u64().unwrap(), a.steps());
        // id: (episode, step) for every step, exactly.
        let ids = v["id"].as_array().unwrap();
        let mut k = 0;
        for r in a.records().unwrap() {
            for s in 0..r.length {
                assert_eq!(
                    ids[k],
                    serde_json::json!([r.position, s]),
                    "step {k} (sealed: {sealed})"
                );
                k += 1;
            }
        }
        // Byte and float columns: exact sums.
        let img: u64 = a.column_by_name("img").unwrap().iter().map(|&b| u64::from(b)).sum();
        assert_eq!(v["img_sum"].as_u64().unwrap(), img);
        let xs: Vec<f32> = a
            .column_by_name("x")
            .unwrap()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        let got: Vec<f32> =
            v["x_first"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect();
        assert_eq!(got, xs[..3]);
        assert_eq!(v["flags"].as_array().unwrap().len() as u64, a.steps());
        if !sealed {
            w.seal().map(|_| ()).unwrap();
            break;
        }
    }
    // The loop above breaks after sealing; run once more sealed.
    let out = Command::new(python).arg(&script).arg(&dir).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["sealed"], true);
    assert_eq!(v["steps"].as_u64().unwrap(), Archive::open(&dir).unwrap().steps());
}

/// Resident fraction of a file's pages in the page cache.
fn resident_fraction(path: &Path) -> f64 {
    let f = std::fs::File::open(path).unwrap();
    let len = f.metadata().unwrap().len() as usize;
    // SAFETY: read-only map of a sealed file nobody modifies.
    let map = unsafe { memmap_for_test(&f, len) };
    let page = 4096usize;
    let pages = len.div_ceil(page);
    let mut vec = vec![0u8; pages];
    // SAFETY: `map` is a valid mapping of `len` bytes; `vec` has a byte per page.
    let rc = unsafe { libc::mincore(map as *mut libc::c_void, len, vec.as_mut_ptr()) };
    assert_eq!(rc, 0, "mincore: {}", std::io::Error::last_os_error());
    // SAFETY: unmapping what we mapped.
    unsafe { libc::munmap(map as *mut libc::c_void, len) };
    vec.iter().filter(|&&b| b & 1 != 0).count() as f64 / pages as f64
}

unsafe fn memmap_for_test(f: &std::fs::File, len: usize) -> *mut u8 {
    use std::os::unix::io::AsRawFd;
    // SAFETY: the caller passes an open file and its length.
    let p = unsafe {
        libc::mmap(std::ptr::null_mut(), len, libc::PROT_READ, libc::MAP_SHARED, f.as_raw_fd(), 0)
    };
    assert_ne!(p, libc::MAP_FAILED);
    p as *mut u8
}

fn drop_from_page_cache(path: &Path) {
    use std::os::unix::io::AsRawFd;
    let f = std::fs::File::open(path).unwrap();
    f.sync_all().unwrap();
    // SAFETY: valid fd.
    unsafe { libc::posix_fadvise(f.as_raw_fd(), 0, 0, libc::POSIX_FADV_DONTNEED) };
}

fn rss_bytes() -> u64 {
    let s = std::fs::read_to_string("/proc/self/statm").unwrap();
    s.split_whitespace().nth(1).unwrap().parse::<u64>().unwrap() * 4096
}

#[test]
fn sampling_a_million_step_archive_does_not_read_it_whole() {
    // On disk (not tmpfs), so that pages can leave the page cache.
    let root = tempfile::tempdir_in(env!("CARGO_TARGET_TMPDIR")).unwrap();
    let schema =
        Schema::new(vec![Field::new("proprio", DType::F32, &[24])], (DType::F32, &[6])).unwrap();
    let info = ExperimentInfo { name: "big".into(), ..ExperimentInfo::default() };
    let mut w = ArchiveWriter::create(root.path(), info, schema.clone(), WriterOptions::new(false))
        .unwrap();
    let len = 1000usize;
    let obs: Vec<u8> = (0..len * 96).map(|i| (i % 251) as u8).collect();
    let act = vec![0u8; len * 24];
    let rew: Vec<u8> = (0..len).flat_map(|i| ((i % 3) as f32).to_le_bytes()).collect();
    let disc: Vec<u8> = (0..len).flat_map(|_| 1.0f32.to_le_bytes()).collect();
    for _ in 0..1000 {
        w.append_episode_with_end(&[&obs, &act, &rew, &disc], len, EpisodeEnd::Truncated, 0)
            .unwrap();
    }
    let dir = w.dir().to_path_buf();
    w.seal().unwrap();
    let column = dir.join("col-00-proprio.bin");
    for e in std::fs::read_dir(&dir).unwrap() {
        drop_from_page_cache(&e.unwrap().path());
    }
    let r0 = resident_fraction(&column);
    assert!(
        r0 < 0.2,
        "the page cache kept {r0:.2} of the column after DONTNEED; this file system \
        cannot run the test"
    );
    let rss0 = rss_bytes();
    let a = std::sync::Arc::new(Archive::open(&dir).unwrap());
    assert_eq!(a.steps(), 1_000_000);
    let r1 = resident_fraction(&column);
    assert!(r1 - r0 < 0.01, "opening read {:.3} of the column", r1 - r0);
    let set = OfflineSet::resolve(&Selection { sources: vec![SourceSpec::all()] }, &[a]).unwrap();
    let cfg = SamplerConfig {
        batch_size: 256,
        item: ItemSpec::nstep(5, 0.99),
        schedule: Schedule::OfflineOnly,
        seed: 0,
        selectors: Default::default(),
    };
    let mut s = Sampler::new(cfg, &schema, Some(set), None).unwrap();
    let mut buf = BatchBuf::for_layout(s.layout());
    for _ in 0..4 {
        s.sample(&mut buf).unwrap();
    }
    let r2 = resident_fraction(&column);
    let rss = rss_bytes().saturating_sub(rss0);
    let size = std::fs::metadata(&column).unwrap().len();
    eprintln!(
        "column {size} bytes: resident {r0:.3} before, {r1:.3} after open, {r2:.3} after \
        1024 items; RSS grew {rss} bytes"
    );
    assert!(r2 < 0.3, "sampling 1024 items brought {r2:.2} of the column into memory");
    assert!(rss < size / 2, "RSS grew by {rss} bytes for a {size}-byte column");
}

/// The sample archive of format version 1 (tests/data/v1) still opens,
/// verifies, and holds exactly what its writer wrote. Set
/// RAED_WRITE_FIXTURES=1 to write it anew (only when a format version is
/// released).
#[test]
fn the_version_1_sample_archive_still_opens() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("data/v1");
    if std::env::var_os("RAED_WRITE_FIXTURES").is_some() {
        let _ = std::fs::remove_dir_all(&root);
        let schema = small_schema();
        let info = ExperimentInfo {
            name: "fixture-v1".into(),
            task: "synthetic".into(),
            algorithm: "none".into(),
            seed: 1,
            tags: vec!["fixture".into()],
            sources: vec![],
            ..ExperimentInfo::default()
        };
        let mut w =
            ArchiveWriter::create(&root, info, schema.clone(), WriterOptions::default()).unwrap();
        for i in 0..4 {
            w.append_episode(&episode(&schema, i, episode_len(i), episode_end(i)).as_steps(), 0)
                .unwrap();
        }
        w.seal().unwrap();
    }
    let dirs = archive::list_archive_dirs(&root).unwrap();
    assert_eq!(dirs.len(), 1, "one sample archive under {}", root.display());
    let a = Archive::open(&dirs[0]).unwrap();
    assert!(a.is_sealed());
    assert_eq!(a.meta().format_version, 1);
    assert_eq!(check_synthetic(&a).unwrap(), 4);
    let rep = archive::verify(&dirs[0]);
    assert!(rep.ok(), "{:?}", rep.damage);
}

/// Random damage of every kind to a sealed archive (bytes flipped in any
/// file, files cut short or grown, files swapped): opening, verifying,
/// selecting and sampling never panic, and anything that opens and
/// verifies clean samples items whose frames are the archive's own.
#[test]
fn random_damage_never_panics() {
    let base = tempfile::tempdir().unwrap();
    let good = sealed_archive(base.path());
    let files: Vec<PathBuf> = {
        let mut v: Vec<PathBuf> =
            std::fs::read_dir(&good).unwrap().map(|e| e.unwrap().path()).collect();
        v.sort();
        v
    };
    let mut rng = raed_client::rng::Rng::new(2024);
    let schema = small_schema();
    for round in 0..300 {
        let (_r, dir) = copy_of(&good);
        for _ in 0..1 + rng.below(3) {
            let f = dir.join(files[rng.below(files.len() as u64) as usize].file_name().unwrap());
            let len = std::fs::metadata(&f).unwrap().len();
            match rng.below(4) {
                0 if len > 0 => {
                    let at = rng.below(len);
                    patch(&f, at, &[rng.next_u64() as u8]);
                }
                1 => {
                    let to = rng.below(len + 1);
                    std::fs::OpenOptions::new().write(true).open(&f).unwrap().set_len(to).unwrap();
                }
                2 => {
                    let extra: Vec<u8> =
                        (0..rng.below(200)).map(|_| rng.next_u64() as u8).collect();
                    patch(&f, len, &extra);
                }
                _ => {
                    let g = dir
                        .join(files[rng.below(files.len() as u64) as usize].file_name().unwrap());
                    std::fs::copy(&g, &f).unwrap();
                }
            }
        }
        let rep = archive::verify(&dir);
        let Ok(a) = Archive::open(&dir) else {
            assert!(!rep.ok(), "round {round}: open failed but verify is clean");
            continue;
        };
        let a = std::sync::Arc::new(a);
        let _ = a.records();
        let _ = a.return_stats();
        let Ok(set) = OfflineSet::resolve(
            &Selection { sources: vec![SourceSpec::all()] },
            std::slice::from_ref(&a),
        ) else {
            continue;
        };
        for spec in [ItemSpec::nstep(5, 0.9).with_frames("img", 3), ItemSpec::sequence(3)] {
            let set = OfflineSet::resolve(
                &Selection { sources: vec![SourceSpec::all()] },
                std::slice::from_ref(&a),
            )
            .unwrap();
            let cfg = SamplerConfig {
                batch_size: 16,
                item: spec,
                schedule: Schedule::OfflineOnly,
                seed: round,
                selectors: Default::default(),
            };
            if let Ok(mut s) = Sampler::new(cfg, &schema, Some(set), None) {
                let mut buf = BatchBuf::for_layout(s.layout());
                for _ in 0..3 {
                    if s.sample(&mut buf).is_err() {
                        break;
                    }
                }
            }
        }
        drop(set);
        if rep.ok() {
            // A clean verify vouches for every byte an item reads.
            assert_eq!(check_synthetic(&a).map_err(|e| format!("round {round}: {e}")).unwrap(), 10);
        }
    }
}
