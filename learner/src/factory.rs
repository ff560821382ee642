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

/// An agent's config from TOML (empty: its defaults).
fn config<C: Default + serde::de::DeserializeOwned>(text: &str) -> anyhow::Result<C> {
    Ok(if text.trim().is_empty() { C::default() } else { toml::from_str(text)? })
}

/// Builds an agent by name from its TOML config (empty: defaults).
pub fn make(name: &str, text: &str, features: Features, device: &Device) -> anyhow::Result<Box<dyn Agent>> {
    let boxed = |a: Result<Box<dyn Agent>, String>| a.map_err(anyhow::Error::msg);
    match name {
        "sac" => boxed(Sac::new(config::<SacConfig>(text)?, features, device).map(|a| Box::new(a) as Box<dyn Agent>)),
        "d4pg" => boxed(D4pg::new(config::<D4pgConfig>(text)?, features, device).map(|a| Box::new(a) as Box<dyn Agent>)),
        "dmpo" => boxed(Dmpo::new(config::<DmpoConfig>(text)?, features, device).map(|a| Box::new(a) as Box<dyn Agent>)),
        "crr" => boxed(Crr::new(config::<CrrConfig>(text)?, features, device).map(|a| Box::new(a) as Box<dyn Agent>)),
        "bc" => boxed(Bc::new(config::<BcConfig>(text)?, features, device).map(|a| Box::new(a) as Box<dyn Agent>)),
        other => anyhow::bail!("unknown algorithm {other:?}; known: {}", ALGORITHMS.join(", ")),
    }
}
