//! The agents by name: `make` builds one from its TOML config, presets
//! fill in network sizes.

use crate::agent::Agent;
use crate::bc::{Bc, BcConfig};
use crate::crr::{Crr, CrrConfig};
use crate::d4pg::{D4pg, D4pgConfig};
use crate::data::Features;
use crate::dmpo::{Dmpo, DmpoConfig};
use crate::sac::{Sac, SacConfig};
use burn::tensor::Device;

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
