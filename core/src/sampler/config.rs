//! The settings of one batch stream: a leaf that the control messages and
//! the study files name without pulling in the sampler itself.

use crate::batch::ItemSpec;
use crate::mix::Schedule;
use crate::priority::Selectors;
use serde::{Deserialize, Serialize};

/// Settings of one batch stream.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SamplerConfig {
    pub batch_size: usize,
    #[serde(default)]
    pub item: ItemSpec,
    #[serde(default)]
    pub schedule: Schedule,
    #[serde(default)]
    pub seed: u64,
    /// How each side picks its items (uniform unless said).
    #[serde(default)]
    pub selectors: Selectors,
}

impl Default for SamplerConfig {
    fn default() -> Self {
        SamplerConfig {
            batch_size: 256,
            item: ItemSpec::default(),
            schedule: Schedule::default(),
            seed: 0,
            selectors: Selectors::default(),
        }
    }
}
