//! CRR: Critic Regularized Regression (Wang et al. 2020), the offline agent
//! of the paper's RL Unplugged experiments (Appendix B), laid out as Acme's
//! CRR learner, on the sampler's N-step items `(s, a, R, Γ, s')`.
//!
//! * Critic: D4PG's categorical N-step critic (dist.rs). The target
//!   distribution is `Φ(R + Γ·z, p'(s', a'))` with `a' ~ π_target(·|s')`
//!   (one sample, clipped to [-1, 1]) and the target critic `p'`;
//!   cross-entropy of the online critic at the batch's `(s, a)`.
//! * Policy: a Gaussian mixture (mixture.rs; `mixture_components`, 5 as in
//!   the paper's RL Unplugged set-up) trained by weighted behaviour cloning
//!   on the batch: maximise `mean_b f(A(s, a)) log π(a|s)` with the
//!   advantage `A(s, a) = Q(s, a) − (1/m) Σ_j Q(s, a_j)`, `a_j ~ π(·|s)`
//!   (the online policy, clipped to [-1, 1]), `Q = E[Z]` of the online
//!   critic before this update's critic step (as Acme computes both losses
//!   from the same parameters), and `f` held fixed (no gradient):
//!   * `binary`: `f = 1[A > 0]`;
//!   * `exp`: `f = min(exp(A/β), 20)` (the CRR paper's and Acme's clip,
//!     `ratio_upper_bound`).
//! * Targets: copies every `target_update_period` updates (100), or Polyak
//!   averaging with `tau` set.
//!
//! Defaults: Adam 1e-4 for both networks, m = 4, β = 1, exp variant, 51
//! atoms on dist.rs's default support, 5 components, elu, and **256-256**
//! for both networks (smaller than the paper's RL Unplugged sizes:
//! `CrrConfig::rl_unplugged()` gives the policy 256-256-128 and the critic
//! 512-512-256). Not implemented: global-norm gradient clipping, layer
//! normalisation.
//!
//! Export (mixture.rs): the whole mixture, with the actors' mixture head
//! (exploration samples it; evaluation takes the most likely component's
//! mean).

use crate::checkpoint::{
    create_dir, load_module, load_optim, read_meta, save_module, save_optim, write_meta,
    CheckpointError,
};
use crate::data::{Features, TrainBatch};
use crate::dist::{check_common, cross_entropy, mean_q, project, Atoms, CategoricalCritic};
use crate::encoder::{detached, encode_batch, EncoderConfig, Torso};
use crate::error::ConfigError;
use crate::mixture::{check_mixture, export_mixture, output_size, Mixture};
use crate::nets::{activation_code, next_target, sizes, Mlp};
use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::activation::softmax;
use burn::tensor::{Device, Tensor, TensorData};
use raed_policy::MlpPolicy;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The CRR paper's clip of the exp weights.
pub const RATIO_UPPER_BOUND: f32 = 20.0;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CrrVariant {
    /// `f = 1[A > 0]`.
    Binary,
    /// `f = min(exp(A/β), 20)`.
    Exp,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CrrConfig {
    pub policy_hidden: Vec<usize>,
    pub critic_hidden: Vec<usize>,
    /// Hidden activation: relu, elu or tanh.
    pub activation: String,
    pub policy_lr: f64,
    pub critic_lr: f64,
    pub atoms: Atoms,
    pub target_update_period: u64,
    /// If set, Polyak averaging every update instead of periodic copies.
    pub tau: Option<f32>,
    /// The pixel encoder (used when the task has pixels; in the critic,
    /// trained by its loss).
    pub encoder: EncoderConfig,
    pub variant: CrrVariant,
    /// The exp variant's temperature β.
    pub beta: f32,
    /// Policy samples per state for the advantage's baseline (m).
    #[serde(alias = "m")]
    pub advantage_samples: usize,
    /// Gaussian components of the policy (K).
    pub mixture_components: usize,
}

impl Default for CrrConfig {
    fn default() -> Self {
        CrrConfig {
            policy_hidden: vec![256, 256],
            critic_hidden: vec![256, 256],
            activation: "elu".into(),
            policy_lr: 1e-4,
            critic_lr: 1e-4,
            atoms: Atoms::default(),
            target_update_period: 100,
            tau: None,
            encoder: EncoderConfig::default(),
            variant: CrrVariant::Exp,
            beta: 1.0,
            advantage_samples: 4,
            mixture_components: 5,
        }
    }
}

impl CrrConfig {
    /// The paper's RL Unplugged network sizes: policy 256-256-128, critic
    /// 512-512-256.
    pub fn rl_unplugged() -> Self {
        CrrConfig {
            policy_hidden: vec![256, 256, 128],
            critic_hidden: vec![512, 512, 256],
            ..CrrConfig::default()
        }
    }
}

/// CRR's weights `f(A)` `[B]` from the batch actions' `q` `[B]` and the
/// sampled actions' `q_samples` `[B, M]` (no graph).
pub fn weights_tensor(
    q: Tensor<1>,
    q_samples: Tensor<2>,
    variant: CrrVariant,
    beta: f32,
) -> Tensor<1> {
    let adv = q - q_samples.mean_dim(1).squeeze_dim(1);
    match variant {
        CrrVariant::Binary => adv.greater_elem(0.0).float(),
        CrrVariant::Exp => adv.div_scalar(beta).exp().clamp_max(RATIO_UPPER_BOUND),
    }
}

/// `weights_tensor` on host values: `q[i]` and `q_samples[i]` (the `m`
/// sampled actions' Q) for state `i`.
pub fn weights(q: &[f32], q_samples: &[Vec<f32>], variant: CrrVariant, beta: f32) -> Vec<f32> {
    let device = Device::flex();
    let m = q_samples.first().map_or(0, |r| r.len());
    assert!(
        q_samples.iter().all(|r| r.len() == m) && q_samples.len() == q.len(),
        "q_samples: one row of m per state"
    );
    let flat: Vec<f32> = q_samples.iter().flatten().copied().collect();
    let qs = Tensor::<2>::from_data(TensorData::new(flat, [q.len(), m]), &device);
    let q = Tensor::<1>::from_floats(q, &device);
    weights_tensor(q, qs, variant, beta).into_data().convert::<f32>().try_to_vec().expect("f32")
}

/// What one update measured.
#[derive(Clone, Debug, Default, Serialize)]
pub struct CrrMetrics {
    pub critic_loss: f32,
    /// `−mean f(A) log π(a|s)`.
    pub policy_loss: f32,
    /// Mean `E[Z(s, a)]` of the batch's actions.
    pub q: f32,
    pub advantage: f32,
    /// Mean `f(A)`.
    pub weight: f32,
}

pub struct Crr {
    pub config: CrrConfig,
    pub features: Features,
    device: Device,
    /// The mixture's outputs (mixture.rs).
    pub policy: Mlp,
    pub critic: CategoricalCritic,
    target_policy: Mlp,
    target_critic: CategoricalCritic,
    opt_policy: ModuleOptimizer,
    opt_critic: ModuleOptimizer,
    pub updates: u64,
}

fn scalar(t: Tensor<1>) -> f32 {
    t.mean().into_scalar::<f32>()
}

impl Crr {
    /// Fresh networks; `device` must have autodiff.
    pub fn new(config: CrrConfig, features: Features, device: &Device) -> Result<Crr, ConfigError> {
        config.encoder.check()?;
        check_common(&config.atoms, config.target_update_period, config.tau)?;
        check_mixture(config.mixture_components)?;
        if config.advantage_samples < 1 {
            return Err(ConfigError::TooSmall {
                name: "advantage_samples",
                min: 1,
                value: config.advantage_samples as u64,
            });
        }
        if !(config.beta > 0.0 && config.beta.is_finite()) {
            return Err(ConfigError::OutOfRange {
                name: "beta",
                value: config.beta.into(),
                range: "positive",
            });
        }
        let act = activation_code(&config.activation)?;
        let torso = Torso::new(&config.encoder, features.pixel_input(), device);
        let (d, a) = (torso.output_size(features.state_dim()), features.action_dim);
        let policy = Mlp::new(
            &sizes(d, &config.policy_hidden, output_size(config.mixture_components, a)),
            act,
            device,
        );
        let critic = CategoricalCritic::new(
            torso,
            d,
            a,
            &config.critic_hidden,
            act,
            config.atoms.count,
            device,
        );
        Ok(Crr {
            target_policy: policy.valid(),
            target_critic: critic.valid(),
            policy,
            critic,
            opt_policy: AdamConfig::new().init(),
            opt_critic: AdamConfig::new().init(),
            config,
            features,
            device: device.clone(),
            updates: 0,
        })
    }

    /// The online policy at `obs`.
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

    /// One critic step towards the projected N-step target; returns the
    /// cross-entropy and the mean Q of the batch's actions.
    pub fn critic_step(&mut self, b: &TrainBatch) -> (f32, f32) {
        let plain = self.device.clone().without_autodiff();
        let atoms = &self.config.atoms;
        let next_obs = b.next_obs.clone().without_autodiff();
        let next = Mixture::from_output(
            self.target_policy.forward(next_obs.clone()),
            self.config.mixture_components,
            self.features.action_dim,
        );
        let a_next = next.sample(&plain).clamp(-1.0, 1.0);
        let probs = softmax(self.target_critic.logits(next_obs, a_next), 1);
        let target = project(
            probs,
            b.reward.clone().without_autodiff(),
            b.discount.clone().without_autodiff(),
            atoms,
        );
        let logits = self.critic.logits(b.obs.clone(), b.action.clone());
        let q = scalar(mean_q(logits.clone().detach(), atoms));
        let loss = cross_entropy(logits, target.detach()).mean();
        let loss_v = loss.clone().into_scalar::<f32>();
        let grads = GradientsParams::from_grads(loss.backward(), &self.critic);
        self.critic = self.opt_critic.step(self.config.critic_lr, self.critic.clone(), grads);
        (loss_v, q)
    }

    /// The advantages `[B]` and weights `f(A)` `[B]` of the batch's actions
    /// under the current online critic and policy (no graph).
    pub fn advantage_weights(&self, b: &TrainBatch) -> (Tensor<1>, Tensor<1>) {
        let cfg = &self.config;
        let plain = self.device.clone().without_autodiff();
        let (m, n) = (cfg.advantage_samples as i32, b.size as i32);
        let critic = self.critic.valid();
        let obs = b.obs.clone().without_autodiff();
        let q = mean_q(critic.logits(obs.clone(), b.action.clone().without_autodiff()), &cfg.atoms); // [B]
        let tiled = obs.reshape([1, n, -1]).repeat_dim(0, m as usize).reshape([m * n, -1]);
        let mix = Mixture::from_output(
            self.policy.valid().forward(tiled.clone()),
            cfg.mixture_components,
            self.features.action_dim,
        );
        let samples = mix.sample(&plain).clamp(-1.0, 1.0);
        let q_samples =
            mean_q(critic.logits(tiled, samples), &cfg.atoms).reshape([m, n]).transpose(); // [B, M]
        let adv = q.clone() - q_samples.clone().mean_dim(1).squeeze_dim(1);
        (adv, weights_tensor(q, q_samples, cfg.variant, cfg.beta))
    }

    /// One weighted behaviour-cloning step on the batch's `(s, a)` with
    /// fixed weights `w` `[B]`; returns `−mean w log π(a|s)`.
    pub fn policy_step(&mut self, b: &TrainBatch, w: Tensor<1>) -> f32 {
        let logp = self.distribution(b.obs.clone()).log_prob(b.action.clone());
        let loss = (logp * w.detach()).mean().neg();
        let loss_v = loss.clone().into_scalar::<f32>();
        let grads = GradientsParams::from_grads(loss.backward(), &self.policy);
        self.policy = self.opt_policy.step(self.config.policy_lr, self.policy.clone(), grads);
        loss_v
    }

    /// Weights (from the networks before this update), critic step, policy
    /// step, target update.
    /// With pixels, the critic's torso encodes the batch first (the target
    /// torso the next observations); the policy reads the features detached.
    pub fn update(&mut self, b: &TrainBatch) -> CrrMetrics {
        let b = &encode_batch(&self.critic.torso, &self.target_critic.torso, b);
        let (adv, w) = self.advantage_weights(&detached(b));
        let (advantage, weight) = (scalar(adv), scalar(w.clone()));
        let (critic_loss, q) = self.critic_step(b);
        let policy_loss = self.policy_step(&detached(b), w);
        self.updates += 1;
        let (u, p, tau) = (self.updates, self.config.target_update_period, self.config.tau);
        self.target_policy = next_target(self.target_policy.clone(), &self.policy, u, p, tau);
        self.target_critic = next_target(self.target_critic.clone(), &self.critic, u, p, tau);
        CrrMetrics { critic_loss, policy_loss, q, advantage, weight }
    }

    /// The mixture MLP with the actors' mixture head.
    pub fn export_policy(&self) -> MlpPolicy {
        let pixel_field = self.features.pixel_field();
        export_mixture(
            &self.critic.torso,
            &self.policy,
            self.config.mixture_components,
            pixel_field,
            &self.features.state_names(),
        )
    }
}

impl crate::agent::Agent for Crr {
    crate::agent::agent_common!(Crr);

    fn deterministic_action(&self, state: Tensor<2>, pixels: Option<Tensor<4>>) -> Tensor<2> {
        self.act(self.critic.torso.forward(state, pixels))
    }

    crate::agent::actor_critic_checkpoint!("crr");
}
