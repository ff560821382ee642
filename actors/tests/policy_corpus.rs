//! Every input the policy fuzzer kept (`fuzz/corpus/policy/`) and every
//! crash it found (`fuzz/regressions/policy/`) runs through the decoder
//! in CI (`raed_policy::fuzz_decode`); see `fuzz/README.md`.

use raed_policy::{fuzz_decode, Activation, Head, MlpPolicy};
use std::path::{Path, PathBuf};

fn inputs() -> Vec<PathBuf> {
    let base = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz");
    let mut out: Vec<PathBuf> = ["corpus", "regressions"]
        .iter()
        .filter_map(|k| std::fs::read_dir(base.join(k).join("policy")).ok())
        .flat_map(|rd| rd.flatten().map(|e| e.path()))
        .filter(|p| {
            p.is_file() && !p.file_name().is_some_and(|n| n.to_string_lossy().starts_with('.'))
        })
        .collect();
    out.sort();
    out
}

#[test]
fn every_kept_policy_input_runs_through_the_decoder() {
    let files = inputs();
    assert!(!files.is_empty(), "no corpus for the policy fuzz target");
    for f in &files {
        let data = std::fs::read(f).unwrap();
        assert!(
            std::panic::catch_unwind(|| fuzz_decode(&data)).is_ok(),
            "the policy decoder panicked on {}",
            f.display()
        );
    }
}

/// Writes the seeds (run once by hand, `-- --ignored`).
#[test]
#[ignore]
fn write_the_seed_corpus() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz/corpus/policy");
    std::fs::create_dir_all(&dir).unwrap();
    let linear = MlpPolicy::linear(&["position", "velocity"], vec![0.5; 10], vec![0.1; 2]).unwrap();
    std::fs::write(dir.join("seed-linear"), linear.encode()).unwrap();
    let deep = MlpPolicy::new(
        &["obs"],
        vec![
            (vec![0.1; 12], vec![0.0; 4], Activation::Tanh),
            (vec![-0.2; 8], vec![0.3; 2], Activation::Linear),
        ],
        Head::Tanh,
    )
    .unwrap();
    std::fs::write(dir.join("seed-tanh"), deep.encode()).unwrap();
}
