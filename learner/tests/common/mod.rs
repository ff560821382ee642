//! Shared by the agents' tests.
#![allow(dead_code)]

use raed_client::schema::{DType, Field, Schema};
use raed_learner::data::{Features, HostBatch};

/// `position: f32[3], velocity: f32[2]` states, two actions in the bounds.
pub fn features(min: &[f64], max: &[f64]) -> Features {
    let schema = Schema::new(
        vec![Field::new("position", DType::F32, &[3]), Field::new("velocity", DType::F32, &[2])],
        (DType::F32, &[2]),
    )
    .unwrap();
    Features::new(&schema, None, min, max).unwrap()
}

/// A tiny MDP of 8 distinct (state, action) pairs with terminal N-step
/// windows (discount 0): a critic's target is the return itself.
pub fn terminal_batch() -> HostBatch {
    let b = 8;
    let mut h = HostBatch { size: b, ..Default::default() };
    for i in 0..b {
        let x = i as f32 / 8.0;
        h.obs.extend([x, -x, 0.5 * x, 1.0 - x, 0.2]);
        h.next_obs.extend([0.1 * x; 5]);
        h.action.extend([x - 0.5, 0.5 - x]);
        h.reward.push(2.0 * x - 0.3);
        h.discount.push(0.0);
    }
    h
}

/// burn's flex RNG is one process-wide state: tests in one binary run on
/// parallel threads, so each holds this lock for its whole run to keep its
/// draws (weight init, samples) its own and the results deterministic.
static RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// The lock, and the training device seeded with `seed`.
pub fn seeded(seed: u64) -> (std::sync::MutexGuard<'static, ()>, burn::tensor::Device) {
    let guard = RNG.lock().unwrap_or_else(|e| e.into_inner());
    (guard, raed_learner::cpu_device(1, seed))
}
