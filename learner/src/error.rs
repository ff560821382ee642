//! Why an agent's settings are refused: what every agent's `new` and the
//! shared checks (`nets.rs`, `dist.rs`, `mixture.rs`, `encoder.rs`)
//! return.

use crate::dist::Atoms;

#[derive(Debug, thiserror::Error, PartialEq)]
#[non_exhaustive]
pub enum ConfigError {
    #[error("activation {0:?}: use relu, elu or tanh")]
    Activation(String),
    #[error("encoder: {channels} stages of channels, {blocks} of blocks")]
    EncoderStages { channels: usize, blocks: usize },
    #[error("encoder: channels {channels:?} and features {features} must be positive")]
    EncoderSize { channels: Vec<usize>, features: usize },
    #[error("atoms: need count ≥ 2 and finite v_min < v_max, have {0:?}")]
    Atoms(Atoms),
    /// A count below its minimum (`name` as the config spells it).
    #[error("{name} must be at least {min}, is {value}")]
    TooSmall { name: &'static str, min: u64, value: u64 },
    /// A number outside its range (`range` says which).
    #[error("{name} {value} must be {range}")]
    OutOfRange { name: &'static str, value: f64, range: &'static str },
}
