//! Shared by the agents' tests.
#![allow(dead_code)]

/// burn's flex RNG is one process-wide state: tests in one binary run on
/// parallel threads, so each holds this lock for its whole run to keep its
/// draws (weight init, samples) its own and the results deterministic.
static RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// The lock, and the training device seeded with `seed`.
pub fn seeded(seed: u64) -> (std::sync::MutexGuard<'static, ()>, burn::tensor::Device) {
    let guard = RNG.lock().unwrap_or_else(|e| e.into_inner());
    (guard, raed_learner::cpu_device(1, seed))
}
