//! Behaviour cloning: the policy family of CRR (mixture.rs: a Gaussian
//! mixture, `mixture_components`, 5 by default; 1 gives a diagonal
//! Gaussian around a tanh mean) trained to maximise `mean log π(a|s)` on
//! the batch's `(s, a)`; no critic. The batch's rewards, discounts and next
//! states are unused.
//!
//! Defaults: Adam 1e-4, policy 256-256, elu.
//!
//! Export as CRR's (mixture.rs): the mixture with the actors' mixture head.

use crate::checkpoint::{
    create_dir, load_module, load_optim, read_meta, save_module, save_optim, write_meta,
    CheckpointError,
};
use crate::data::{Features, TrainBatch};
use crate::encoder::{EncoderConfig, Torso};
use crate::error::ConfigError;
use crate::mixture::{check_mixture, export_mixture, output_size, Mixture};
use crate::nets::{activation_code, sizes, Mlp};
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor};
use raed_policy::MlpPolicy;
use serde::{Deserialize, Serialize};
use std::path::Path;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BcConfig {
    pub policy_hidden: Vec<usize>,
    /// Hidden activation: relu, elu or tanh.
    pub activation: String,
    pub policy_lr: f64,
    /// Gaussian components of the policy (K).
    pub mixture_components: usize,
    /// The pixel encoder (used when the task has pixels; trained by the
    /// likelihood with the policy).
    pub encoder: EncoderConfig,
}

impl Default for BcConfig {
    fn default() -> Self {
        BcConfig {
            policy_hidden: vec![256, 256],
            activation: "elu".into(),
            policy_lr: 1e-4,
            mixture_components: 5,
            encoder: EncoderConfig::default(),
        }
    }
}

/// What one update measured.
#[derive(Clone, Debug, Default, Serialize)]
pub struct BcMetrics {
    /// `−mean log π(a|s)`.
    pub policy_loss: f32,
}

pub struct Bc {
    pub config: BcConfig,
    pub features: Features,
    device: Device,
    pub torso: Torso,
    pub policy: Mlp,
    opt_torso: ModuleOptimizer,
    opt_policy: ModuleOptimizer,
    pub updates: u64,
}

impl Bc {
    /// A fresh network; `device` must have autodiff.
    pub fn new(config: BcConfig, features: Features, device: &Device) -> Result<Bc, ConfigError> {
        check_mixture(config.mixture_components)?;
        config.encoder.check()?;
        let act = activation_code(&config.activation)?;
        let torso = Torso::new(&config.encoder, features.pixel_input(), device);
        let (d, a) = (torso.output_size(features.state_dim()), features.action_dim);
        let policy = Mlp::new(
            &sizes(d, &config.policy_hidden, output_size(config.mixture_components, a)),
            act,
            device,
        );
        Ok(Bc {
            torso,
            policy,
            opt_torso: AdamConfig::new().init(),
            opt_policy: AdamConfig::new().init(),
            config,
            features,
            device: device.clone(),
            updates: 0,
        })
    }

    /// The policy at `obs`.
    pub fn distribution(&self, obs: Tensor<2>) -> Mixture {
        Mixture::from_output(
            self.policy.forward(obs),
            self.config.mixture_components,
            self.features.action_dim,
        )
    }

    /// What the exported policy does in evaluation: the mean of the most
    /// likely component, in [-1, 1].
    pub fn act(&self, obs: Tensor<2>) -> Tensor<2> {
        self.distribution(obs).mode_mean()
    }

    /// One maximum-likelihood step on the batch's `(s, a)` (through the
    /// encoder too, when there are pixels).
    pub fn update(&mut self, b: &TrainBatch) -> BcMetrics {
        let obs = self.torso.forward(b.obs.clone(), b.pixels.clone());
        let loss = self.distribution(obs).log_prob(b.action.clone()).mean().neg();
        let policy_loss = loss.clone().into_scalar::<f32>();
        let mut grads = loss.backward();
        let policy_grads = GradientsParams::from_module(&mut grads, &self.policy);
        if self.torso.encoder.is_some() {
            let torso_grads = GradientsParams::from_module(&mut grads, &self.torso);
            self.torso =
                self.opt_torso.step(self.config.policy_lr, self.torso.clone(), torso_grads);
        }
        self.policy =
            self.opt_policy.step(self.config.policy_lr, self.policy.clone(), policy_grads);
        self.updates += 1;
        BcMetrics { policy_loss }
    }

    /// The mixture MLP with the actors' mixture head.
    pub fn export_policy(&self) -> MlpPolicy {
        let pixel_field = self.features.pixel_field();
        export_mixture(
            &self.torso,
            &self.policy,
            self.config.mixture_components,
            pixel_field,
            &self.features.state_names(),
        )
    }
}

impl crate::agent::Agent for Bc {
    crate::agent::agent_common!(Bc);

    fn deterministic_action(&self, state: Tensor<2>, pixels: Option<Tensor<4>>) -> Tensor<2> {
        self.act(self.torso.forward(state, pixels))
    }

    fn save(&self, dir: &Path) -> Result<(), CheckpointError> {
        create_dir(dir)?;
        save_module(&self.policy, dir, "policy")?;
        save_module(&self.torso, dir, "torso")?;
        save_optim(&self.opt_policy, dir, "policy")?;
        save_optim(&self.opt_torso, dir, "torso")?;
        write_meta(dir, "bc", self.updates, &self.config)
    }

    fn load(&mut self, dir: &Path) -> Result<(), CheckpointError> {
        let updates = read_meta(dir, "bc")?;
        self.policy = load_module(&self.policy, dir, "policy")?;
        self.torso = load_module(&self.torso, dir, "torso")?;
        self.opt_policy = load_optim(dir, "policy")?;
        self.opt_torso = load_optim(dir, "torso")?;
        self.updates = updates;
        Ok(())
    }
}
