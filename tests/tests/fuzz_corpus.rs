//! Every input the fuzzers kept (`fuzz/corpus/<target>/`) and every crash
//! they found (`fuzz/regressions/<target>/`) runs through its target in
//! CI: a fixed crash stays fixed, and the parsers answer the corpus
//! without a panic. The fuzzers themselves run outside CI (`fuzz/README.md`).

use raed_tests::fuzz;
use std::path::{Path, PathBuf};

fn inputs(target: &str) -> Vec<PathBuf> {
    let base = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz");
    let mut out = Vec::new();
    for kind in ["corpus", "regressions"] {
        if let Ok(rd) = std::fs::read_dir(base.join(kind).join(target)) {
            out.extend(rd.flatten().map(|e| e.path()).filter(|p| {
                p.is_file() && !p.file_name().is_some_and(|n| n.to_string_lossy().starts_with('.'))
            }));
        }
    }
    out.sort();
    out
}

#[test]
fn every_kept_fuzz_input_runs_through_its_target() {
    for target in fuzz::TARGETS {
        let files = inputs(target);
        assert!(!files.is_empty(), "no corpus for fuzz target {target}");
        for f in &files {
            let data = std::fs::read(f).unwrap();
            let r = std::panic::catch_unwind(|| fuzz::run(target, &data));
            assert!(r.is_ok(), "fuzz target {target} panicked on {}", f.display());
        }
        eprintln!("{target}: {} inputs", files.len());
    }
}

/// Writes the seed inputs of each target into `fuzz/corpus/` (run once by
/// hand: `cargo test -p raed-tests --test fuzz_corpus -- --ignored`).
#[test]
#[ignore]
fn write_the_seed_corpus() {
    use raed_client::testing::{self, small_schema};
    use raed_client::wire::{
        schema_hash, ChunkEnd, ChunkHeader, ChunkKind, ChunkLayout, CHUNK_HEADER_LEN,
    };
    let base = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz/corpus");
    let put = |target: &str, name: &str, bytes: &[u8]| {
        std::fs::create_dir_all(base.join(target)).unwrap();
        std::fs::write(base.join(target).join(name), bytes).unwrap();
    };
    // Archives: every file of both templates, each way of damaging it.
    for file in 0..10u8 {
        for template in 0..2u8 {
            for mode in 0..4u8 {
                put(
                    "archive",
                    &format!("seed-{template}-{file}-{mode}"),
                    &[file << 1 | template, mode, 40, 0, 0xff, 0, 0x13, 0x37],
                );
            }
        }
    }
    // Chunks: real ones of 1, 3 and 16 steps, an end marker.
    let schema = small_schema();
    let mut vals = Vec::new();
    for (i, (n, capacity, first)) in
        [(1u32, 1u32, 0u32), (3, 4, 0), (16, 16, 5)].into_iter().enumerate()
    {
        let layout = ChunkLayout::new(&schema, capacity).unwrap();
        let mut b = vec![0u8; layout.total_len];
        for s in 0..n as usize {
            testing::step_values(&schema, 1, u64::from(first) + s as u64, &mut vals);
            for (c, v) in vals.iter().enumerate() {
                let at = layout.offsets[c] + s * layout.strides[c];
                b[at..at + v.len()].copy_from_slice(v);
            }
            let flags = layout.offsets[layout.offsets.len() - 1] + s;
            b[flags] = if first == 0 && s == 0 { raed_client::schema::FLAG_FIRST } else { 0 };
        }
        let h = ChunkHeader {
            kind: ChunkKind::Steps,
            schema_hash: schema_hash(&schema),
            actor: 9,
            episode: 1,
            first_pos: first,
            steps: n,
            capacity,
            end: ChunkEnd::Open,
            seq: 0,
            pid: 1,
            policy: None,
        };
        h.encode(&mut b[..CHUNK_HEADER_LEN]);
        put("chunk", &format!("seed-steps-{i}"), &b);
    }
    let mut b = vec![0u8; CHUNK_HEADER_LEN];
    ChunkHeader {
        kind: ChunkKind::End,
        schema_hash: schema_hash(&schema),
        actor: 9,
        episode: 1,
        first_pos: 3,
        steps: 0,
        capacity: 4,
        end: ChunkEnd::Terminal,
        seq: 1,
        pid: 1,
        policy: None,
    }
    .encode(&mut b);
    put("chunk", "seed-end", &b);
    // Schemas and words of the command line.
    for (i, t) in [
        "obs:f32[24];action:f32[6]",
        "proprio:f32[24],camera:u8[64,64,3];action:f32[6];reward:f32[2]",
        "x:f64[];action:i32[1]",
        "a:u8[1,1,1,1];action:f32[1]",
        "uniform",
        "prioritized:alpha=0.6,beta=0.4",
        "1/2",
        "0.25",
    ]
    .iter()
    .enumerate()
    {
        put("schema", &format!("seed-{i}"), t.as_bytes());
    }
    // Remote messages, behind the byte that picks their kind: control
    // requests, a chunk's relay (its opening and last seq in 9 bytes, then
    // the chunk), a batch request, a params message, a batch response.
    for (i, t) in [
        r#"{"op":"status"}"#,
        r#"{"op":"shutdown"}"#,
        r#"{"op":"open_writer","experiment":"e1","actor":7,"seq":3}"#,
        r#"{"op":"barrier","experiment":"e1","actor":7,"seq":9,"losses":false}"#,
        r#"{"op":"close_experiment","name":"e1"}"#,
        r#"{"op":"save_priorities","stream":1,"path":"/etc/passwd"}"#,
    ]
    .iter()
    .enumerate()
    {
        put("remote", &format!("seed-control-{i}"), &[&[0u8][..], t.as_bytes()].concat());
    }
    let relay = std::fs::read(base.join("chunk").join("seed-steps-1")).unwrap();
    put("remote", "seed-relay", &[&[1u8, 0, 1, 1, 0, 0, 0, 0, 0, 0][..], &relay].concat());
    let mut updates = raed_client::wire::PriorityUpdates::default();
    updates.sources.extend([0, 1]);
    updates.keys.extend([5, 6]);
    updates.priorities.extend([0.5, 2.0]);
    let mut request = Vec::new();
    updates.encode_request(&mut request);
    put("remote", "seed-request", &[&[2u8][..], &request].concat());
    put("remote", "seed-params", &[&[3u8][..], &7u64.to_le_bytes(), b"weights"].concat());
    let mut response = vec![0u8; raed_client::wire::RESPONSE_HEADER_LEN];
    let why = "no data yet";
    raed_client::wire::ResponseHeader::refusal(raed_client::wire::BatchStatus::Busy, why)
        .encode(&mut response);
    response.extend_from_slice(why.as_bytes());
    put("remote", "seed-response", &[&[4u8][..], &response].concat());
}
