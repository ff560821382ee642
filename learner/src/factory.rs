//! The agents by name: `make` builds one from its TOML config, presets
//! fill in network sizes.

use crate::agent::Agent;
use crate::bc::{Bc, BcConfig};
use crate::crr::{Crr, CrrConfig};
use crate::d4pg::{D4pg, D4pgConfig};
use crate::data::Features;
use crate::dmpo::{Dmpo, DmpoConfig};
use crate::error::ConfigError;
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
pub fn with_preset(algorithm: &str, preset: &str, config: &str) -> Result<String, AgentError> {
    let sizes: &[(&str, &[i64])] = match preset {
        "rl-unplugged" => {
            &[("policy_hidden", &[256, 256, 128]), ("critic_hidden", &[512, 512, 256])]
        }
        other => return Err(AgentError::UnknownPreset(other.into())),
    };
    let mut table: toml::Table = toml::from_str(config)
        .map_err(|source| AgentError::Toml { algorithm: algorithm.into(), source })?;
    for (key, value) in sizes {
        if algorithm == "bc" && *key == "critic_hidden" {
            continue;
        }
        let value = toml::Value::Array(value.iter().map(|&v| toml::Value::Integer(v)).collect());
        table.entry(key.to_string()).or_insert(value);
    }
    toml::to_string(&table)
        .map_err(|source| AgentError::TomlWrite { algorithm: algorithm.into(), source })
}

/// Why an agent cannot be built.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum AgentError {
    #[error("unknown algorithm {0:?}; known: {known}", known = ALGORITHMS.join(", "))]
    UnknownAlgorithm(String),
    #[error("unknown preset {0:?}; known: {known}", known = PRESETS.join(", "))]
    UnknownPreset(String),
    #[error("{algorithm} config: {source}")]
    Toml {
        algorithm: String,
        #[source]
        source: toml::de::Error,
    },
    #[error("{algorithm} config with its preset: {source}")]
    TomlWrite {
        algorithm: String,
        #[source]
        source: toml::ser::Error,
    },
    #[error("{algorithm}: {source}")]
    Config {
        algorithm: String,
        #[source]
        source: ConfigError,
    },
}

/// An agent's config from TOML (empty: its defaults).
fn config<C: Default + serde::de::DeserializeOwned>(
    algorithm: &str,
    text: &str,
) -> Result<C, AgentError> {
    if text.trim().is_empty() {
        return Ok(C::default());
    }
    toml::from_str(text).map_err(|source| AgentError::Toml { algorithm: algorithm.into(), source })
}

/// Builds an agent by name from its TOML config (empty: defaults).
pub fn make(
    name: &str,
    text: &str,
    features: Features,
    device: &Device,
) -> Result<Box<dyn Agent>, AgentError> {
    fn boxed<A: Agent + 'static>(
        name: &str,
        a: Result<A, ConfigError>,
    ) -> Result<Box<dyn Agent>, AgentError> {
        a.map(|a| Box::new(a) as Box<dyn Agent>)
            .map_err(|source| AgentError::Config { algorithm: name.into(), source })
    }
    match name {
        "sac" => boxed(name, Sac::new(config::<SacConfig>(name, text)?, features, device)),
        "d4pg" => boxed(name, D4pg::new(config::<D4pgConfig>(name, text)?, features, device)),
        "dmpo" => boxed(name, Dmpo::new(config::<DmpoConfig>(name, text)?, features, device)),
        "crr" => boxed(name, Crr::new(config::<CrrConfig>(name, text)?, features, device)),
        "bc" => boxed(name, Bc::new(config::<BcConfig>(name, text)?, features, device)),
        other => Err(AgentError::UnknownAlgorithm(other.into())),
    }
}
