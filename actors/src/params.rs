//! [`ParamsPolicy`]: a policy that follows the newest parameters a learner
//! publishes on an experiment's params channel.

use raed_client::ipc::params::ParamsReader;
use raed_policy::{ActionSpec, Decoder, Observation, Policy, PolicyError};

/// Follows the newest parameters on an experiment's params channel; acts
/// with `fallback` (e.g. uniform random) until the first arrive. A blob
/// that does not decode is reported and the previous policy stays.
pub struct ParamsPolicy<'d> {
    reader: ParamsReader,
    decode: &'d Decoder,
    current: Box<dyn Policy>,
    version: Option<u64>,
    obs: Observation,
    spec: ActionSpec,
    seed: u64,
}

impl<'d> ParamsPolicy<'d> {
    pub fn new(
        reader: ParamsReader,
        decode: &'d Decoder,
        fallback: Box<dyn Policy>,
        obs: &Observation,
        spec: &ActionSpec,
        seed: u64,
    ) -> ParamsPolicy<'d> {
        ParamsPolicy {
            reader,
            decode,
            current: fallback,
            version: None,
            obs: obs.clone(),
            spec: spec.clone(),
            seed,
        }
    }
}

impl Policy for ParamsPolicy<'_> {
    fn act(&mut self, obs: &Observation, explore: bool, action: &mut [f32]) {
        self.current.act(obs, explore, action);
    }

    fn refresh(&mut self) -> Result<Option<u64>, PolicyError> {
        let latest = self.reader.latest().map_err(|e| PolicyError::Channel(e.to_string()))?;
        if let Some((version, blob)) = latest {
            if Some(version) != self.version {
                let seed = raed_client::rng::derive_seed(self.seed, &format!("policy-{version}"));
                self.current = (self.decode)(&blob, &self.obs, &self.spec, seed)?;
                self.version = Some(version);
            }
        }
        Ok(self.version)
    }
}
