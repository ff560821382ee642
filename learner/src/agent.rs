//! What the training loop needs of an agent (the agents by name: `factory.rs`).

use crate::checkpoint::CheckpointError;
use crate::data::TrainBatch;
use burn::tensor::Tensor;
use raed_policy::MlpPolicy;
use std::path::Path;

pub trait Agent {
    /// One update from a batch; returns the update's metrics.
    fn update(&mut self, batch: &TrainBatch) -> serde_json::Value;
    /// The current policy in the actors' portable format.
    fn export_policy(&self) -> MlpPolicy;
    /// What that policy does in evaluation, computed here: the
    /// deterministic action in [-1, 1] for states `[B, S]` (the state
    /// fields, concatenated) and frames `[B, 3, H, W]` in [0, 1].
    fn deterministic_action(&self, state: Tensor<2>, pixels: Option<Tensor<4>>) -> Tensor<2>;
    /// Updates so far.
    fn updates(&self) -> u64;
    /// Saves networks and optimiser state under `dir`.
    fn save(&self, dir: &Path) -> Result<(), CheckpointError>;
    /// Restores what `save` wrote.
    fn load(&mut self, dir: &Path) -> Result<(), CheckpointError>;
    /// Random weight reset: fresh networks and optimiser state (the
    /// paper's reset baseline). The update count continues.
    fn reset_weights(&mut self);
    /// The last update's per-item priorities for prioritized replay, if it
    /// had IS weights and the agent computes them (SAC: the mean absolute
    /// TD error of its twin critics; D4PG: the distributional loss), taken.
    fn take_priorities(&mut self) -> Option<Vec<f32>> {
        None
    }
}

/// A 1-D tensor's values, for priorities.
pub(crate) fn values(t: Tensor<1>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_to_vec::<f32>().expect("f32 values")
}

/// The parts of an `Agent` impl every agent shares: metrics of its own
/// `update` as JSON, its own `export_policy`, the update count, and weight
/// resets by rebuilding from the same config (the count continues). Each
/// agent has `config`, `features`, `device` and `updates` fields and a
/// `new(config, features, &device)`.
macro_rules! agent_common {
    ($ty:ident) => {
        fn update(&mut self, batch: &$crate::data::TrainBatch) -> serde_json::Value {
            serde_json::to_value($ty::update(self, batch)).expect("metrics serialise")
        }

        fn export_policy(&self) -> raed_policy::MlpPolicy {
            $ty::export_policy(self)
        }

        fn updates(&self) -> u64 {
            self.updates
        }

        fn reset_weights(&mut self) {
            let fresh = $ty::new(self.config.clone(), self.features.clone(), &self.device)
                .expect("the same config built before");
            let updates = self.updates;
            *self = fresh;
            self.updates = updates;
        }
    };
}
pub(crate) use agent_common;

/// `save` and `load` of an actor-critic agent with target networks: its
/// `policy`, `critic`, their targets and their two optimisers, under the
/// checkpoint kind `$kind`.
macro_rules! actor_critic_checkpoint {
    ($kind:literal) => {
        fn save(&self, dir: &Path) -> Result<(), CheckpointError> {
            create_dir(dir)?;
            save_module(&self.policy, dir, "policy")?;
            save_module(&self.critic, dir, "critic")?;
            save_module(&self.target_policy, dir, "target-policy")?;
            save_module(&self.target_critic, dir, "target-critic")?;
            save_optim(&self.opt_policy, dir, "policy")?;
            save_optim(&self.opt_critic, dir, "critic")?;
            write_meta(dir, $kind, self.updates, &self.config)
        }

        fn load(&mut self, dir: &Path) -> Result<(), CheckpointError> {
            let updates = read_meta(dir, $kind)?;
            self.policy = load_module(&self.policy, dir, "policy")?;
            self.critic = load_module(&self.critic, dir, "critic")?;
            self.target_policy = load_module(&self.target_policy, dir, "target-policy")?;
            self.target_critic = load_module(&self.target_critic, dir, "target-critic")?;
            self.opt_policy = load_optim(dir, "policy")?;
            self.opt_critic = load_optim(dir, "critic")?;
            self.updates = updates;
            Ok(())
        }
    };
}
pub(crate) use actor_critic_checkpoint;
