//! raed's learners: off-policy agents in burn (CPU, the flex backend) that
//! train from the daemon's mixed batches, publish their policies for the
//! actors, and evaluate them.

pub mod agent;
pub mod bc;
pub mod checkpoint;
pub mod cli;
pub mod crr;
pub mod d4pg;
pub mod data;
pub mod device;
pub mod dist;
pub mod dmpo;
pub mod encoder;
pub mod error;
pub mod factory;
pub mod mixture;
pub mod nets;
pub mod sac;
pub mod train;

use burn::tensor::Device;

/// The training device: burn's flex CPU backend with autodiff, on `threads`
/// threads (set once per process, before the first tensor operation),
/// seeded.
pub fn cpu_device(threads: usize, seed: u64) -> Device {
    static POOL: std::sync::Once = std::sync::Once::new();
    POOL.call_once(|| {
        let _ = rayon::ThreadPoolBuilder::new().num_threads(threads.max(1)).build_global();
    });
    let device = Device::flex().autodiff();
    device.seed(seed);
    device
}
