//! What the training loop needs of an agent, and the agents by name.

use crate::bc::{Bc, BcConfig};
use crate::crr::{Crr, CrrConfig};
use crate::d4pg::{D4pg, D4pgConfig};
use crate::data::{Features, TrainBatch};
use crate::dmpo::{Dmpo, DmpoConfig};
use crate::sac::{Sac, SacConfig};
use burn::tensor::{Device, Tensor};
use raed_actors::policy::MlpPolicy;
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
    fn save(&self, dir: &Path) -> anyhow::Result<()>;
    /// Restores what `save` wrote.
    fn load(&mut self, dir: &Path) -> anyhow::Result<()>;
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
#[macro_export]
macro_rules! agent_common {
    ($ty:ident) => {
        fn update(&mut self, batch: &$crate::data::TrainBatch) -> serde_json::Value {
            serde_json::to_value($ty::update(self, batch)).expect("metrics serialise")
        }

        fn export_policy(&self) -> raed_actors::policy::MlpPolicy {
            $ty::export_policy(self)
        }

        fn updates(&self) -> u64 {
            self.updates
        }

        fn reset_weights(&mut self) {
            let fresh =
                $ty::new(self.config.clone(), self.features.clone(), &self.device).expect("the same config built before");
            let updates = self.updates;
            *self = fresh;
            self.updates = updates;
        }
    };
}

/// The agent names `make` knows.
pub const ALGORITHMS: &[&str] = &["sac", "d4pg", "dmpo", "crr", "bc"];

/// The network-size presets `with_preset` knows.
pub const PRESETS: &[&str] = &["rl-unplugged"];

/// The agent config `config` (TOML) with the sizes of `preset` filled in
/// where the config leaves them unset; what the config sets wins.
/// `rl-unplugged`: the paper's RL Unplugged sizes, policy 256-256-128 and
/// critic 512-512-256 (BC has no critic).
pub fn with_preset(algorithm: &str, preset: &str, config: &str) -> anyhow::Result<String> {
    let sizes: &[(&str, &[i64])] = match preset {
        "rl-unplugged" => &[("policy_hidden", &[256, 256, 128]), ("critic_hidden", &[512, 512, 256])],
        other => anyhow::bail!("unknown preset {other:?}; known: {}", PRESETS.join(", ")),
    };
    let mut table: toml::Table = toml::from_str(config)?;
    for (key, value) in sizes {
        if algorithm == "bc" && *key == "critic_hidden" {
            continue;
        }
        let value = toml::Value::Array(value.iter().map(|&v| toml::Value::Integer(v)).collect());
        table.entry(key.to_string()).or_insert(value);
    }
    Ok(toml::to_string(&table)?)
}

/// Builds an agent by name from its TOML config (empty: defaults).
pub fn make(name: &str, config: &str, features: Features, device: &Device) -> anyhow::Result<Box<dyn Agent>> {
    match name {
        "sac" => {
            let cfg: SacConfig = if config.trim().is_empty() { SacConfig::default() } else { toml::from_str(config)? };
            Ok(Box::new(Sac::new(cfg, features, device).map_err(anyhow::Error::msg)?))
        }
        "d4pg" => {
            let cfg: D4pgConfig = if config.trim().is_empty() { D4pgConfig::default() } else { toml::from_str(config)? };
            Ok(Box::new(D4pg::new(cfg, features, device).map_err(anyhow::Error::msg)?))
        }
        "dmpo" => {
            let cfg: DmpoConfig = if config.trim().is_empty() { DmpoConfig::default() } else { toml::from_str(config)? };
            Ok(Box::new(Dmpo::new(cfg, features, device).map_err(anyhow::Error::msg)?))
        }
        "crr" => {
            let cfg: CrrConfig = if config.trim().is_empty() { CrrConfig::default() } else { toml::from_str(config)? };
            Ok(Box::new(Crr::new(cfg, features, device).map_err(anyhow::Error::msg)?))
        }
        "bc" => {
            let cfg: BcConfig = if config.trim().is_empty() { BcConfig::default() } else { toml::from_str(config)? };
            Ok(Box::new(Bc::new(cfg, features, device).map_err(anyhow::Error::msg)?))
        }
        other => anyhow::bail!("unknown algorithm {other:?}; known: {}", ALGORITHMS.join(", ")),
    }
}
