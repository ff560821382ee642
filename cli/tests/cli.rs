//! The `raed` command line against real and damaged data roots: every
//! command reports and exits with a code (0 ok, 1 damage found, 2 error),
//! never a panic or a signal.

use std::os::unix::fs::PermissionsExt;
use std::path::Path;
use std::process::{Command, Output};

fn raed(root: &Path, args: &[&str]) -> Output {
    let out = Command::new(env!("CARGO_BIN_EXE_raed"))
        .arg("--root")
        .arg(root)
        .args(args)
        .output()
        .unwrap();
    assert!(out.status.code().is_some(), "raed {args:?} died of a signal: {out:?}");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "raed {args:?} panicked: {stderr}");
    out
}

fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

fn first_column(root: &Path, name: &str) -> std::path::PathBuf {
    let dir = std::fs::read_dir(root.join("archives"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.file_name().unwrap().to_string_lossy().contains(name))
        .unwrap();
    let f = dir.join("col-02-camera.bin");
    std::fs::set_permissions(&f, std::fs::Permissions::from_mode(0o600)).unwrap();
    f
}

#[test]
fn demo_then_archive_commands() {
    let root = tempfile::tempdir().unwrap();
    let out = raed(root.path(), &["demo", "--episodes-a", "12", "--episodes-b", "12"]);
    let t = text(&out);
    assert_eq!(out.status.code(), Some(0), "{t}");
    assert!(t.contains("realised offline share 0.5000"), "{t}");
    assert!(t.contains("verify: ok"), "{t}");

    let out = raed(root.path(), &["archives", "list"]);
    assert_eq!(out.status.code(), Some(0));
    assert!(text(&out).contains("demo-a") && text(&out).contains("demo-b"));
    let out = raed(root.path(), &["archives", "list", "--json"]);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v.as_array().unwrap().len(), 2);

    let out = raed(root.path(), &["archives", "inspect", "demo-b", "--json"]);
    assert_eq!(out.status.code(), Some(0), "{}", text(&out));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["meta"]["experiment"]["sources"][0]["name"], "demo-a", "lineage recorded");
    let out = raed(root.path(), &["archives", "inspect", "demo-b"]);
    assert!(text(&out).contains("replayed"));
    assert_eq!(raed(root.path(), &["archives", "verify"]).status.code(), Some(0));
    let out = raed(root.path(), &["archives", "inspect", "no-such-archive"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(text(&out).contains("no archive"));

    // Flipped bytes: verify names the file and offset, exit code 1.
    let cam = first_column(root.path(), "demo-a");
    {
        use std::os::unix::fs::FileExt;
        let f = std::fs::OpenOptions::new().write(true).open(&cam).unwrap();
        f.write_all_at(&[1, 2, 3, 4], 5000).unwrap();
    }
    let out = raed(root.path(), &["archives", "verify"]);
    assert_eq!(out.status.code(), Some(1));
    let t = text(&out);
    assert!(
        t.contains("DAMAGED") && t.contains("col-02-camera.bin") && t.contains("byte offset"),
        "{t}"
    );
    let out = raed(root.path(), &["archives", "verify", "demo-b"]);
    assert_eq!(out.status.code(), Some(0), "{}", text(&out));

    // Truncated: listing reports it, and still lists the healthy one.
    let len = std::fs::metadata(&cam).unwrap().len();
    std::fs::OpenOptions::new().write(true).open(&cam).unwrap().set_len(len / 2).unwrap();
    let out = raed(root.path(), &["archives", "list"]);
    assert_eq!(out.status.code(), Some(1));
    let t = text(&out);
    assert!(t.contains("damaged") && t.contains("demo-b"), "{t}");
    assert_eq!(raed(root.path(), &["archives", "inspect", "demo-a"]).status.code(), Some(2));
    assert_eq!(raed(root.path(), &["archives", "verify"]).status.code(), Some(1));
}

#[test]
fn a_broken_root_is_an_error_not_a_crash() {
    let root = tempfile::tempdir().unwrap();
    // Empty root: nothing to list.
    let out = raed(root.path(), &["archives", "list"]);
    assert_eq!(out.status.code(), Some(0));
    assert!(text(&out).contains("no archives"));
    // `archives` is a file, not a directory.
    std::fs::write(root.path().join("archives"), b"junk").unwrap();
    for args in [&["archives", "list"][..], &["archives", "verify"], &["archives", "inspect", "x"]]
    {
        let out = raed(root.path(), args);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {}", text(&out));
        assert!(text(&out).contains("raed: error"), "{}", text(&out));
    }
    // An archive directory holding garbage.
    std::fs::remove_file(root.path().join("archives")).unwrap();
    let junk = root.path().join("archives/20260101-000000-junk-0000");
    std::fs::create_dir_all(&junk).unwrap();
    std::fs::write(junk.join("meta.json"), [0xff, 0xfe, 0x00]).unwrap();
    std::fs::write(junk.join("col-00-x.bin"), vec![0u8; 100]).unwrap();
    assert_eq!(raed(root.path(), &["archives", "list"]).status.code(), Some(1));
    let out = raed(root.path(), &["archives", "verify"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(text(&out).contains("meta.json"), "{}", text(&out));
}

#[test]
fn bench_runs_on_small_shapes() {
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_raed"))
        .args([
            "bench",
            "--pixel-steps",
            "3000",
            "--state-steps",
            "5000",
            "--batches",
            "3",
            "--repeats",
            "1",
            "--batch-size",
            "32",
            "--dir",
        ])
        .arg(dir.path())
        .output()
        .unwrap();
    let t = text(&out);
    assert_eq!(out.status.code(), Some(0), "{t}");
    for want in ["pixels u8[84,84,3]", "state f32[24]", "memcpy gather", "mixed 1/2"] {
        assert!(t.contains(want), "missing {want}: {t}");
    }
    // The temporary archives are gone.
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
}

/// `raed bench --ipc --json` on tiny sizes: one JSON object per figure,
/// each with the keys the benchmark documents, every figure beside its
/// memcpy reference, for each worker count asked.
#[test]
fn ipc_bench_prints_every_figure_as_json() {
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_raed"))
        .args([
            "bench",
            "--ipc",
            "--json",
            "--workers",
            "1,2",
            "--ipc-vision-steps",
            "4000",
            "--ipc-state-steps",
            "20000",
            "--sizes",
            "20000",
            "--repeats",
            "1",
            "--dir",
        ])
        .arg(dir.path())
        .output()
        .unwrap();
    let t = text(&out);
    assert_eq!(out.status.code(), Some(0), "{t}");
    let lines: Vec<serde_json::Value> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{e}: {l}")))
        .collect();
    let count = |w: &str| lines.iter().filter(|v| v["workload"] == w).count();
    assert_eq!(
        (
            count("ingest_vision"),
            count("vision_mixed"),
            count("state_mixed"),
            count("state_latency"),
            count("sampling_by_size")
        ),
        (2, 2, 2, 4, 1),
        "{t}"
    );
    for v in &lines {
        for k in ["threads", "gbps", "memcpy_gbps", "ratio_to_memcpy"] {
            assert!(v[k].is_number(), "{k} missing: {v}");
        }
        assert!(
            v["batches_per_s"].as_f64().or(v["steps_per_s"].as_f64()).is_some_and(|x| x > 0.0),
            "{v}"
        );
        if v["workload"] == "state_latency" {
            assert!(
                v["p50_us"].is_number()
                    && v["p99_us"].is_number()
                    && v["concurrent_ingest"].is_boolean(),
                "{v}"
            );
        }
    }
    let threads: Vec<u64> = lines
        .iter()
        .filter(|v| v["workload"] == "vision_mixed")
        .map(|v| v["threads"].as_u64().unwrap())
        .collect();
    assert_eq!(threads, [1, 2]);
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0, "the temporary root is gone");
}

/// Bad values get a clear refusal: NaN and infinite rates (JSON would
/// carry them as "no limit"), and a client on a mistyped root leaves
/// nothing behind.
#[test]
fn bad_values_are_refused_and_a_mistyped_root_stays_untouched() {
    let base = tempfile::tempdir().unwrap();
    let root = base.path().join("no-such-root");
    for v in ["nan", "inf", "-inf", "-1", "0"] {
        let flag = format!("--samples-per-insert={v}");
        let out = raed(
            &root,
            &["experiment", "create", "x", "--schema", "obs:f32[2];action:f32[1]", &flag],
        );
        assert_eq!(out.status.code(), Some(2), "{v}: {}", text(&out));
        assert!(
            text(&out).contains("finite number above 0") || text(&out).contains("invalid"),
            "{v}: {}",
            text(&out)
        );
    }
    for args in
        [&["status"][..], &["experiment", "create", "x", "--schema", "obs:f32[2];action:f32[1]"]]
    {
        let out = raed(&root, args);
        assert_ne!(out.status.code(), Some(0), "{args:?}: {}", text(&out));
        assert!(text(&out).contains("no raed daemon"), "{args:?}: {}", text(&out));
    }
    assert!(!root.exists(), "a client made {}", root.display());
}

/// A reader that stops early (`raed status | head -1`) ends a printing
/// command by SIGPIPE, as it ends `cat`, not by a panic (before: rc 101,
/// "failed printing to stdout: Broken pipe").
#[test]
fn a_closed_pipe_ends_a_printing_command_without_a_panic() {
    use std::os::unix::process::ExitStatusExt;
    let root = tempfile::tempdir().unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_raed"))
        .arg("--root")
        .arg(root.path())
        .args(["archives", "list"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // Closed before the command writes its line.
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!err.contains("panicked"), "{:?}: {err}", out.status);
    assert!(
        out.status.signal() == Some(libc::SIGPIPE) || out.status.success(),
        "{:?}: {err}",
        out.status
    );
}
