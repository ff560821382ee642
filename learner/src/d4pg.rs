//! D4PG (Barth-Maron et al. 2018, "Distributed Distributional Deterministic
//! Policy Gradients"), as in Acme's D4PG learner, on the sampler's N-step
//! items.
//!
//! * Policy: a deterministic `μ(s) = tanh(MLP(s))` in the normalised action
//!   range [-1, 1] (data.rs maps the task's bounds to it).
//! * Critic: categorical over `K` atoms `z_k` on `[v_min, v_max]` (dist.rs).
//!   With the N-step item `(s, a, R, Γ, s')` (`R = Σ_k γ^k Π d r_k`,
//!   `Γ = γ^n Π d`, 0 after a terminal step), the target distribution is
//!   `Φ(R + Γ·z, p'(s', μ'(s')))`, the target critic's distribution at the
//!   target policy's action shifted and projected back onto the atoms
//!   (`dist::project`); the critic minimises the cross-entropy
//!   `−Σ_k Φ_k log p_k(s, a)`.
//! * Policy loss: `−mean_s E[Z(s, μ(s))] = −mean_s Σ_k z_k p_k(s, μ(s))`
//!   through the critic held fixed (`critic.valid()`): the deterministic
//!   policy gradient `∇_a Q(s, a)|_{a=μ(s)} ∇_θ μ(s)`.
//! * Targets: both target networks are copies of the online ones refreshed
//!   every `target_update_period` updates (Acme's D4PG: 100), or, with
//!   `tau` set, Polyak-averaged every update.
//! * Exploration is the actors' business: they add Gaussian noise
//!   (`rae-actor --noise σ`, σ per half-range of each action; Acme's D4PG
//!   default σ = 0.3) to the exported deterministic policy.
//!
//! Defaults follow Acme's D4PG (Adam, learning rate 1e-4 for both
//! networks, target period 100, 51 atoms) except the network sizes
//! (256-256 for both; Acme uses a layer-normalised 256-256-256 policy and
//! 512-512-256 critic) and the support (dist.rs's default [-10, 110], which
//! covers Control Suite returns at γ = 0.99; Acme uses [-150, 150]).
//! With pixels, an IMPALA encoder (`encoder.rs`) in the critic, trained by
//! its loss; the policy reads its features detached; the exported policy
//! carries it.
//! Each network's gradients are clipped to a global norm of 40 as Acme's
//! (`clip_grad_norm`; `nets::clip_global_norm`). Not implemented: layer
//! normalisation in the first layer.
//!
//! One addition: the policy loss adds `β · mean(x²)` of the pre-tanh
//! outputs `x` (`pre_tanh_penalty`, default β = 0.01; SAC's original code
//! regularises its pre-tanh mean the same way). Without it, on
//! `cartpole.swingup` the policy gradient drove 95% of the batch's actions
//! past |tanh x| = 0.99 within 5k updates, where `1 − tanh²` is below 0.02
//! and falling, and the policy kept one return (123.75) for 70k steps;
//! with it the pre-activations stop where the critic's pull through tanh
//! equals the penalty's (docs/LEARNER.md, Learning).

use crate::checkpoint::{
    create_dir, load_module, load_optim, read_meta, save_module, save_optim, write_meta,
    CheckpointError,
};
use crate::data::{Features, TrainBatch};
use crate::dist::{check_common, cross_entropy, mean_q, project, Atoms, CategoricalCritic};
use crate::encoder::{encode_batch, EncoderConfig, Torso};
use crate::error::ConfigError;
use crate::nets::{activation_code, check_pre_tanh_penalty, clipped, next_target, sizes, Mlp};
use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::activation::softmax;
use burn::tensor::{Device, Tensor};
use raed_policy::{Head, MlpPolicy};
use serde::{Deserialize, Serialize};
use std::path::Path;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct D4pgConfig {
    pub policy_hidden: Vec<usize>,
    pub critic_hidden: Vec<usize>,
    /// Hidden activation: relu, elu or tanh.
    pub activation: String,
    pub policy_lr: f64,
    pub critic_lr: f64,
    /// The critic's support.
    pub atoms: Atoms,
    /// Copy the online networks to the targets every this many updates.
    pub target_update_period: u64,
    /// If set, Polyak averaging `target ← (1−τ)·target + τ·online` every
    /// update instead of the periodic copies.
    pub tau: Option<f32>,
    /// The pixel encoder (used when the task has pixels).
    pub encoder: EncoderConfig,
    /// Each network's gradients clipped to this global norm (Acme: 40);
    /// none: unclipped.
    pub clip_grad_norm: Option<f32>,
    /// If set, `β · mean(x²)` of the policy's pre-tanh outputs `x` is added
    /// to its loss: it keeps tanh out of saturation, where the policy
    /// gradient vanishes (`1 − tanh²(x) → 0`) and a policy pushed to the
    /// bounds early can no longer move (see `saturation`).
    pub pre_tanh_penalty: Option<f32>,
}

impl Default for D4pgConfig {
    fn default() -> Self {
        D4pgConfig {
            policy_hidden: vec![256, 256],
            critic_hidden: vec![256, 256],
            activation: "elu".into(),
            policy_lr: 1e-4,
            critic_lr: 1e-4,
            atoms: Atoms::default(),
            target_update_period: 100,
            tau: None,
            encoder: EncoderConfig::default(),
            clip_grad_norm: Some(40.0),
            pre_tanh_penalty: Some(0.01),
        }
    }
}

/// What one update measured.
#[derive(Clone, Debug, Default, Serialize)]
pub struct D4pgMetrics {
    pub critic_loss: f32,
    pub policy_loss: f32,
    /// Mean `E[Z(s, a)]` of the batch's actions.
    pub q: f32,
    /// Fraction of the policy's action components at the batch's states
    /// with `|tanh(x)| > 0.99` (where tanh's gradient is below 0.02).
    pub saturation: f32,
}

pub struct D4pg {
    pub config: D4pgConfig,
    pub features: Features,
    device: Device,
    /// Outputs the pre-tanh action.
    pub policy: Mlp,
    pub critic: CategoricalCritic,
    target_policy: Mlp,
    target_critic: CategoricalCritic,
    opt_policy: ModuleOptimizer,
    opt_critic: ModuleOptimizer,
    pub updates: u64,
    /// The last prioritized update's per-item losses (see
    /// `Agent::take_priorities`).
    last_priorities: Option<Vec<f32>>,
}

impl D4pg {
    /// Fresh networks; `device` must have autodiff.
    pub fn new(
        config: D4pgConfig,
        features: Features,
        device: &Device,
    ) -> Result<D4pg, ConfigError> {
        check_common(&config.atoms, config.target_update_period, config.tau)?;
        config.encoder.check()?;
        check_pre_tanh_penalty(config.pre_tanh_penalty)?;
        let act = activation_code(&config.activation)?;
        let torso = Torso::new(&config.encoder, features.pixel_input(), device);
        let (d, a) = (torso.output_size(features.state_dim()), features.action_dim);
        let policy = Mlp::new(&sizes(d, &config.policy_hidden, a), act, device);
        let critic = CategoricalCritic::new(
            torso,
            d,
            a,
            &config.critic_hidden,
            act,
            config.atoms.count,
            device,
        );
        Ok(D4pg {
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
            last_priorities: None,
        })
    }

    /// The policy's actions in [-1, 1]: `tanh(MLP(s))`.
    pub fn act(&self, obs: Tensor<2>) -> Tensor<2> {
        self.policy.forward(obs).tanh()
    }

    /// One critic step towards the projected N-step target; returns the
    /// cross-entropy and the mean Q of the batch's actions.
    pub fn critic_step(&mut self, b: &TrainBatch) -> (f32, f32) {
        let atoms = &self.config.atoms;
        let next_obs = b.next_obs.clone().without_autodiff();
        let a_next = self.target_policy.forward(next_obs.clone()).tanh();
        let probs = softmax(self.target_critic.logits(next_obs, a_next), 1);
        let target = project(
            probs,
            b.reward.clone().without_autodiff(),
            b.discount.clone().without_autodiff(),
            atoms,
        );
        let logits = self.critic.logits(b.obs.clone(), b.action.clone());
        let q = mean_q(logits.clone().detach(), atoms).mean().into_scalar::<f32>();
        let per_item = cross_entropy(logits, target.detach());
        // Prioritized replay: the loss weighted by the IS weights; each
        // item's new priority its own distributional loss.
        let loss = match &b.weight {
            Some(w) => {
                self.last_priorities =
                    Some(crate::agent::values(per_item.clone().detach().without_autodiff()));
                (per_item * w.clone()).mean()
            }
            None => per_item.mean(),
        };
        let loss_v = loss.clone().into_scalar::<f32>();
        let grads = clipped(
            GradientsParams::from_grads(loss.backward(), &self.critic),
            &self.critic,
            self.config.clip_grad_norm,
        );
        self.critic = self.opt_critic.step(self.config.critic_lr, self.critic.clone(), grads);
        (loss_v, q)
    }

    /// One deterministic policy-gradient step at the states `obs`, through
    /// the current critic held fixed (plus the pre-tanh penalty if set);
    /// returns the loss `−mean Q(s, μ(s))` and the saturated fraction.
    pub fn policy_step(&mut self, obs: &Tensor<2>) -> (f32, f32) {
        let pre = self.policy.forward(obs.clone());
        // |x| > atanh(0.99)
        let saturation = pre
            .clone()
            .detach()
            .abs()
            .greater_elem(2.646_652_4)
            .float()
            .mean()
            .into_scalar::<f32>();
        let q =
            mean_q(self.critic.valid().logits(obs.clone(), pre.clone().tanh()), &self.config.atoms);
        let loss = q.mean().neg();
        let loss_v = loss.clone().into_scalar::<f32>();
        let loss = match self.config.pre_tanh_penalty {
            Some(beta) => loss + pre.powf_scalar(2.0).mean().mul_scalar(beta),
            None => loss,
        };
        let grads = clipped(
            GradientsParams::from_grads(loss.backward(), &self.policy),
            &self.policy,
            self.config.clip_grad_norm,
        );
        self.policy = self.opt_policy.step(self.config.policy_lr, self.policy.clone(), grads);
        (loss_v, saturation)
    }

    /// Critic step, policy step (at the batch's states), target update.
    /// With pixels, the critic's torso encodes the batch first (the target
    /// torso the next observations) and the policy reads the features
    /// detached.
    pub fn update(&mut self, b: &TrainBatch) -> D4pgMetrics {
        let b = &encode_batch(&self.critic.torso, &self.target_critic.torso, b);
        let (critic_loss, q) = self.critic_step(b);
        let (policy_loss, saturation) = self.policy_step(&b.obs.clone().detach());
        self.updates += 1;
        let (u, p, tau) = (self.updates, self.config.target_update_period, self.config.tau);
        self.target_policy = next_target(self.target_policy.clone(), &self.policy, u, p, tau);
        self.target_critic = next_target(self.target_critic.clone(), &self.critic, u, p, tau);
        D4pgMetrics { critic_loss, policy_loss, q, saturation }
    }

    /// The deterministic policy for the actors: `Head::Tanh` over the state
    /// fields (actors map tanh's [-1, 1] to the task's bounds, the inverse
    /// of data.rs's normalisation) and explore with `--noise`.
    pub fn export_policy(&self) -> MlpPolicy {
        let pixel_field = self.features.pixel_field();
        self.critic
            .torso
            .to_policy(&self.policy, pixel_field, &self.features.state_names(), Head::Tanh)
            .expect("a valid policy")
    }
}

impl crate::agent::Agent for D4pg {
    crate::agent::agent_common!(D4pg);

    fn take_priorities(&mut self) -> Option<Vec<f32>> {
        self.last_priorities.take()
    }

    fn deterministic_action(&self, state: Tensor<2>, pixels: Option<Tensor<4>>) -> Tensor<2> {
        self.act(self.critic.torso.forward(state, pixels))
    }

    crate::agent::actor_critic_checkpoint!("d4pg");
}
