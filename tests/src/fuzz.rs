//! The fuzz targets' bodies, shared by the AFL++ harnesses in `fuzz/`
//! (run outside CI, `fuzz/README.md`) and by the test that replays every
//! corpus and crash file in CI (`tests/tests/fuzz_corpus.rs`). Each takes
//! arbitrary bytes and drives one parser of untrusted input the way raed
//! does; any panic (or a signal) is a finding. Errors are the expected
//! answer to bad input.

use raed_client::archive::{
    self, Archive, ArchiveWriter, EpisodeEnd, EpisodeRecord, WriterOptions,
};
use raed_client::ring::RingWriter;
use raed_client::schema::Schema;
use raed_client::testing::{self, small_schema};
use raed_client::wire::{schema_hash, ChunkHeader, CHUNK_HEADER_LEN};
use raed_server::validate::{validate, Layouts, Stable, Valid};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// The targets, by name (the harness binaries and corpus folders).
pub const TARGETS: &[&str] = &["archive", "chunk", "schema", "remote"];

/// Runs target `name` on `data`.
pub fn run(name: &str, data: &[u8]) {
    match name {
        "archive" => archive(data),
        "chunk" => chunk(data),
        "schema" => schema(data),
        "remote" => remote(data),
        other => panic!("no fuzz target {other}"),
    }
}

/// A scratch directory of this process (removed by nobody: fuzzing runs
/// leave one per process under the system's temporary directory).
fn scratch(what: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("raed-fuzz-{what}-{}", std::process::id()));
    std::fs::create_dir_all(&d).expect("a scratch directory");
    d
}

/// Two template archives of the small schema, three episodes each: one
/// sealed, one unsealed (as a crashed writer leaves it).
fn templates() -> &'static [PathBuf; 2] {
    static T: OnceLock<[PathBuf; 2]> = OnceLock::new();
    T.get_or_init(|| {
        let root = scratch("templates");
        let _ = std::fs::remove_dir_all(root.join("archives"));
        let make = |name: &str, seal: bool| {
            let info = archive::ExperimentInfo { name: name.into(), ..Default::default() };
            let mut w =
                ArchiveWriter::create(&root, info, small_schema(), WriterOptions::new(false))
                    .expect("a template archive");
            for (ep, len, end) in [
                (1u64, 4u64, EpisodeEnd::Terminal),
                (2, 1, EpisodeEnd::Truncated),
                (3, 7, EpisodeEnd::Truncated),
            ] {
                let steps = testing::episode(&small_schema(), ep, len, end);
                w.append_episode_from(&steps.as_steps(), 7, ep).expect("an episode");
            }
            let dir = w.dir().to_path_buf();
            if seal {
                w.seal().expect("a seal");
            }
            dir
        };
        [make("sealed", true), make("open", false)]
    })
}

fn copy_dir(from: &Path, to: &Path) {
    use std::os::unix::fs::PermissionsExt;
    let _ = std::fs::remove_dir_all(to);
    std::fs::create_dir_all(to).expect("a copy");
    for e in std::fs::read_dir(from).expect("the template").flatten() {
        let dst = to.join(e.file_name());
        std::fs::copy(e.path(), &dst).expect("a file copy");
        std::fs::set_permissions(&dst, std::fs::Permissions::from_mode(0o600)).expect("writable");
    }
}

/// Archive parsing, verification and recovery of a damaged archive: the
/// first byte picks the template (sealed or not) and one of its files, the
/// second how the rest of the input damages it (replaces it, overwrites it
/// at an offset, or cuts it). Then `Archive::open` and its records,
/// `verify`, and (unsealed) `ArchiveWriter::reopen` and a second open must
/// answer, never panic. The archive opened with every file mapped, with
/// some read into memory and with all read must agree: the same error, or
/// the same records and bytes.
pub fn archive(data: &[u8]) {
    if data.len() < 4 {
        return;
    }
    let t = &templates()[usize::from(data[0] & 1)];
    let dir = scratch("archive").join("archives").join(t.file_name().expect("an id"));
    copy_dir(t, &dir);
    let mut files: Vec<PathBuf> =
        std::fs::read_dir(&dir).expect("the copy").flatten().map(|e| e.path()).collect();
    files.sort();
    let file = &files[usize::from(data[0] >> 1) % files.len()];
    let rest = &data[4..];
    let at = usize::from(u16::from_le_bytes([data[2], data[3]]));
    let mut bytes = std::fs::read(file).expect("a template file");
    match data[1] % 4 {
        0 => bytes = rest.to_vec(),
        1 => {
            let end = (at + rest.len()).min(1 << 20);
            if bytes.len() < end {
                bytes.resize(end, 0);
            }
            bytes[at.min(end)..end].copy_from_slice(&rest[..end - at.min(end)]);
        }
        2 => bytes.truncate(at),
        _ => {
            let n = bytes.len().max(1);
            for (k, b) in rest.iter().enumerate() {
                if let Some(x) = bytes.get_mut((at + k * 7) % n) {
                    *x ^= b;
                }
            }
        }
    }
    std::fs::write(file, &bytes).expect("the damaged file");
    let ways = [0, 4096, archive::RESIDENT_PER_ARCHIVE].map(|r| Archive::open_resident(&dir, r));
    for w in &ways[1..] {
        match (&ways[0], w) {
            (Ok(a), Ok(b)) => {
                assert_eq!(
                    a.records().map_err(|e| e.to_string()),
                    b.records().map_err(|e| e.to_string()),
                    "records differ mapped and read"
                );
                assert_eq!((a.steps(), a.episodes()), (b.steps(), b.episodes()));
                for c in 0..a.schema().columns().len() {
                    assert!(a.column(c) == b.column(c), "column {c} differs mapped and read");
                }
            }
            (Err(a), Err(b)) => assert_eq!(a.to_string(), b.to_string()),
            (a, b) => {
                panic!("mapped: {:?}; read: {:?}", a.as_ref().map(|_| ()), b.as_ref().map(|_| ()))
            }
        }
    }
    if let Ok(a) = Archive::open(&dir) {
        if let Ok(records) = a.records() {
            for r in records.iter().take(16) {
                for c in 0..a.schema().columns().len() {
                    let stride = a.schema().columns()[c].stride() as u64;
                    let col = a.column(c);
                    let _ = col.get(
                        (r.first_step * stride) as usize
                            ..((r.first_step + r.length) * stride) as usize,
                    );
                }
            }
        }
        let _ = a.return_stats();
    }
    let _ = archive::verify(&dir);
    if ArchiveWriter::reopen(&dir, WriterOptions::new(false)).is_ok() {
        let _ = Archive::open(&dir).map(|a| a.records());
    }
    // Records decode on their own too (any 64 bytes, any tag).
    if rest.len() >= 64 {
        let _ = EpisodeRecord::decode(
            &rest[..64],
            u64::from_le_bytes(rest[..8].try_into().expect("8 bytes")),
        );
    }
}

/// The daemon's validation of an actor's chunk: `raed_server::validate`
/// (the header, the schema hash, which the harness writes right when the
/// first byte is even so that the fuzzer gets past it, the column layout,
/// the steps' sizes, finite values), then the ring's flag and position
/// rules (`RingWriter::append`), the same code the ingest thread runs.
pub fn chunk(data: &[u8]) {
    static RING: OnceLock<std::sync::Mutex<RingWriter>> = OnceLock::new();
    let schema = small_schema();
    let mut bytes = data.to_vec();
    if bytes.len() >= CHUNK_HEADER_LEN && bytes[0] % 2 == 0 {
        bytes[0..4].copy_from_slice(&raed_client::wire::CHUNK_MAGIC.to_le_bytes());
        bytes[4..6].copy_from_slice(&raed_client::wire::CHUNK_VERSION.to_le_bytes());
        bytes[8..16].copy_from_slice(&schema_hash(&schema).to_le_bytes());
    }
    // The daemon's own check, as its ingest thread calls it.
    let hash = schema_hash(&schema);
    let mut layouts = Layouts::default();
    let mut stable = Stable::default();
    let header = ChunkHeader::decode(&bytes);
    let valid = validate(&schema, hash, &mut layouts, header, &bytes, &mut stable);
    let Ok(Valid::Steps { header: h, steps }) = valid else { return };
    let ring = RING.get_or_init(|| {
        let path = scratch("chunk").join("ring");
        let _ = std::fs::remove_file(&path);
        std::sync::Mutex::new(RingWriter::create(&path, &schema, 4096).expect("a ring"))
    });
    let mut ring = ring.lock().unwrap_or_else(|p| p.into_inner());
    // Two episode keys: the chunk continues episode 1 or begins episode 2.
    let _ = ring.append(1 + h.episode % 2, &steps);
}

/// Schema strings (`raed experiment create --schema`) and the other words
/// the command line parses: a schema that parses prints back to the same
/// schema; selectors and ratios parse or refuse.
pub fn schema(data: &[u8]) {
    let text = String::from_utf8_lossy(data);
    if let Ok(s) = Schema::parse(&text) {
        let again = Schema::parse(&s.to_string())
            .unwrap_or_else(|e| panic!("{s} does not parse back: {e}"));
        assert_eq!(again, s, "a schema changed on its way through text");
        let _ = s.validate();
    }
    let _ = text.parse::<raed_client::priority::Selector>();
    let _ = text.parse::<raed_client::mix::Ratio>();
    let _ = raed_client::schema::Field::parse(&text);
}

/// What the daemon's gateway reads from remote clients, and what a remote
/// client reads back, by the gateway's and the client's own functions.
/// The first byte picks the message: a control request (parsed and
/// checked against each role: nothing outside a role, and no request
/// served to local clients only, gets through), a chunk's relay verdict
/// (then the daemon's validation of what is relayed, as `chunk`), a batch
/// request's priority updates and alignment hint, a params message, or a
/// batch response's header.
pub fn remote(data: &[u8]) {
    use raed_client::ipc::control::ControlRequest;
    use raed_client::remote::Role;
    use raed_server::gateway::{self, Opening, Verdict};
    let Some((&pick, rest)) = data.split_first() else { return };
    match pick % 5 {
        0 => {
            for role in Role::ALL {
                let Ok(req) = gateway::control_request(role, Some(rest)) else { continue };
                assert!(
                    !matches!(
                        req,
                        ControlRequest::Shutdown | ControlRequest::SavePriorities { .. }
                    ),
                    "a remote client may not stop the daemon or name its files"
                );
                if role != Role::Admin {
                    assert!(
                        !matches!(
                            req,
                            ControlRequest::CreateExperiment(_)
                                | ControlRequest::CloseExperiment { .. }
                        ),
                        "{role:?} got {req:?} through"
                    );
                }
                // What passes is what the client meant: it reads back.
                let again = serde_json::to_vec(&req).expect("a request serialises");
                assert_eq!(gateway::control_request(role, Some(&again)), Ok(req));
            }
        }
        1 => {
            // The opening and the last seq relayed come from the input too.
            let Some((state, bytes)) = rest.split_first_chunk::<9>() else { return };
            let first = u64::from(state[0] % 4);
            let opening = (state[1] % 5 != 0).then_some(Opening { first, len: 4096 });
            let last = (state[2] % 3 != 0).then(|| u64::from(state[3] % 8));
            let header = ChunkHeader::decode(bytes);
            let actor = header.as_ref().map_or(9, |h| h.actor ^ u64::from(state[4] % 2));
            let v = gateway::chunk_verdict(actor, opening, last, bytes.len(), header.as_ref());
            if v == Verdict::Relay {
                assert!(opening.is_some() && bytes.len() <= 4096);
                if let Ok(h) = &header {
                    assert!(h.seq >= first && h.actor == actor);
                }
                chunk(bytes);
            }
        }
        2 => {
            if let Ok(u) = raed_client::wire::PriorityUpdates::decode_request(rest) {
                assert!(u.sources.len() == u.keys.len() && u.keys.len() == u.priorities.len());
            }
            let text = String::from_utf8_lossy(rest);
            assert!(gateway::residue_param(Some(&text)) < 64);
        }
        3 => {
            if let Some((_, bytes)) = gateway::params_message(rest) {
                assert_eq!(bytes.len() + 8, rest.len());
            }
        }
        _ => {
            if let Ok(h) = raed_client::wire::ResponseHeader::decode(rest) {
                let _ = h.reason(rest);
            }
        }
    }
}
