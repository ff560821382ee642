//! Soft Actor-Critic (Haarnoja et al. 2018, with a learned temperature):
//! twin critics with Polyak-averaged targets, a tanh-squashed Gaussian
//! policy, and the entropy temperature α tuned to a target entropy (−|A| by
//! default). Targets use the sampler's N-step items:
//! `y = R + Γ·(min_j Q'_j(s', a') − α log π(a'|s'))`, `a' ~ π(·|s')`, with
//! `R` the N-step return and `Γ = γ^n Π d` (0 after a terminal step).
//!
//! With pixels, an IMPALA encoder (`encoder.rs`) sits in front of the
//! critics and is trained by their loss (its Polyak-averaged copy in the
//! target); the policy reads the online encoder's features with the
//! gradient stopped (as in SAC-AE and DrQ), and the exported policy carries
//! the encoder.

use crate::checkpoint::{
    create_dir, load_module, load_optim, read_meta, save_module, save_optim, write_meta,
    CheckpointError,
};
use crate::data::{Features, TrainBatch};
use crate::encoder::{EncoderConfig, Torso};
use crate::error::ConfigError;
use crate::nets::{activation_code, sizes, soft_update, Mlp};
use burn::module::{Module, Param};
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Distribution, Tensor};
use raed_policy::{Head, MlpPolicy};
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SacConfig {
    pub policy_hidden: Vec<usize>,
    pub critic_hidden: Vec<usize>,
    pub activation: String,
    pub actor_lr: f64,
    pub critic_lr: f64,
    pub alpha_lr: f64,
    pub tau: f32,
    pub init_alpha: f32,
    /// Default: −(number of actions).
    pub target_entropy: Option<f32>,
    /// The pixel encoder (used when the task has pixels).
    pub encoder: EncoderConfig,
}

impl Default for SacConfig {
    fn default() -> Self {
        SacConfig {
            policy_hidden: vec![256, 256],
            critic_hidden: vec![256, 256],
            activation: "relu".into(),
            actor_lr: 3e-4,
            critic_lr: 3e-4,
            alpha_lr: 3e-4,
            tau: 0.005,
            init_alpha: 1.0,
            target_entropy: None,
            encoder: EncoderConfig::default(),
        }
    }
}

/// Two critics over one torso (the pixel encoder, if any), optimised
/// together.
#[derive(Module, Debug)]
pub struct Twin {
    pub torso: Torso,
    pub q1: Mlp,
    pub q2: Mlp,
}

impl Twin {
    /// The torso's features of a batch's observations.
    pub fn features(&self, state: Tensor<2>, pixels: Option<Tensor<4>>) -> Tensor<2> {
        self.torso.forward(state, pixels)
    }

    /// Both critics on features (from `features`) and actions.
    pub fn forward(&self, feats: Tensor<2>, action: Tensor<2>) -> (Tensor<1>, Tensor<1>) {
        let x = Tensor::cat(vec![feats, action], 1);
        (self.q1.forward(x.clone()).squeeze_dim(1), self.q2.forward(x).squeeze_dim(1))
    }
}

#[derive(Module, Debug)]
pub struct Temperature {
    pub log_alpha: Param<Tensor<1>>,
}

/// `log_std` bounds, the same the actors' `tanh_gaussian` head applies.
const LOG_STD_MIN: f32 = -20.0;
const LOG_STD_MAX: f32 = 2.0;

/// A tanh-squashed Gaussian sample and its log-density (per item).
pub fn sample_tanh_gaussian(
    out: Tensor<2>,
    act_dim: usize,
    device: &Device,
) -> (Tensor<2>, Tensor<1>) {
    let b = out.dims()[0];
    let mean = out.clone().narrow(1, 0, act_dim);
    let log_std = out.narrow(1, act_dim, act_dim).clamp(LOG_STD_MIN, LOG_STD_MAX);
    let eps = Tensor::<2>::random(
        [b, act_dim],
        Distribution::Normal(0.0, 1.0),
        &device.clone().without_autodiff(),
    );
    let u = mean + log_std.clone().exp() * eps.clone();
    let a = u.clone().tanh();
    // log N(u; mean, std) − Σ log(1 − tanh(u)²), the latter as
    // 2·(log 2 − u − softplus(−2u)) for stability.
    let gauss = (eps.powf_scalar(2.0).mul_scalar(-0.5) - log_std).sum_dim(1).squeeze_dim(1)
        - (act_dim as f32) * 0.5 * (2.0 * std::f32::consts::PI).ln();
    let softplus = burn::tensor::activation::softplus(u.clone().mul_scalar(-2.0), 1.0);
    let correction = (u.neg() - softplus)
        .add_scalar(std::f32::consts::LN_2)
        .mul_scalar(2.0)
        .sum_dim(1)
        .squeeze_dim(1);
    (a, gauss - correction)
}

/// What one update measured.
#[derive(Clone, Debug, Default, Serialize)]
pub struct SacMetrics {
    pub critic_loss: f32,
    pub actor_loss: f32,
    pub alpha: f32,
    pub entropy: f32,
    pub q: f32,
}

pub struct Sac {
    pub config: SacConfig,
    pub features: Features,
    device: Device,
    pub policy: Mlp,
    pub critics: Twin,
    target: Twin,
    pub temperature: Temperature,
    opt_policy: ModuleOptimizer,
    opt_critics: ModuleOptimizer,
    opt_alpha: ModuleOptimizer,
    target_entropy: f32,
    pub updates: u64,
    /// The last prioritized update's |TD errors| (see `Agent::take_priorities`).
    last_priorities: Option<Vec<f32>>,
}

impl Sac {
    /// Fresh networks (the RaE default: every experiment starts from new
    /// weights). `device` must have autodiff.
    pub fn new(config: SacConfig, features: Features, device: &Device) -> Result<Sac, ConfigError> {
        config.encoder.check()?;
        let act = activation_code(&config.activation)?;
        let torso = Torso::new(&config.encoder, features.pixel_input(), device);
        let (d, a) = (torso.output_size(features.state_dim()), features.action_dim);
        let policy = Mlp::new(&sizes(d, &config.policy_hidden, 2 * a), act, device);
        let critic = |dev: &Device| Mlp::new(&sizes(d + a, &config.critic_hidden, 1), act, dev);
        let critics = Twin { torso, q1: critic(device), q2: critic(device) };
        let target = critics.valid();
        let temperature = Temperature {
            log_alpha: Param::from_tensor(Tensor::<1>::from_floats(
                [config.init_alpha.ln()],
                device,
            )),
        };
        let target_entropy = config.target_entropy.unwrap_or(-(a as f32));
        Ok(Sac {
            opt_policy: AdamConfig::new().init(),
            opt_critics: AdamConfig::new().init(),
            opt_alpha: AdamConfig::new().init(),
            config,
            features,
            device: device.clone(),
            policy,
            critics,
            target,
            temperature,
            target_entropy,
            updates: 0,
            last_priorities: None,
        })
    }

    pub fn alpha(&self) -> f32 {
        self.temperature.log_alpha.val().exp().into_scalar::<f32>()
    }

    /// One gradient step on critics, policy and temperature, then the
    /// target update.
    pub fn update(&mut self, b: &TrainBatch) -> SacMetrics {
        let a_dim = self.features.action_dim;
        let alpha = self.alpha();
        let plain = self.device.clone().without_autodiff();

        // Critic targets, without a graph: the policy on the online torso's
        // features, the target critics on the target torso's.
        let next_obs = b.next_obs.clone().without_autodiff();
        let next_pix = b.next_pixels.clone().map(|p| p.without_autodiff());
        let next_feats = match next_pix {
            Some(_) => self.critics.valid().features(next_obs.clone(), next_pix.clone()),
            None => next_obs.clone(),
        };
        let (a_next, logp_next) =
            sample_tanh_gaussian(self.policy.valid().forward(next_feats), a_dim, &plain);
        let (t1, t2) = self.target.forward(self.target.features(next_obs, next_pix), a_next);
        let v_next = t1.min_pair(t2) - logp_next.mul_scalar(alpha);
        let y =
            b.reward.clone().without_autodiff() + b.discount.clone().without_autodiff() * v_next;

        let feats = self.critics.features(b.obs.clone(), b.pixels.clone());
        // The policy's input: the same features with the gradient stopped
        // (the encoder learns from the critics only).
        let policy_in = feats.clone().detach();
        let (q1, q2) = self.critics.forward(feats, b.action.clone());
        let q_mean = q1.clone().mean().into_scalar::<f32>();
        let (e1, e2) = (q1 - y.clone(), q2 - y);
        // Prioritized replay: each item's squared errors weighted by its IS
        // weight; its new priority the twins' mean |TD error|.
        let critic_loss = match &b.weight {
            Some(w) => {
                self.last_priorities = Some(crate::agent::values(
                    (e1.clone().abs() + e2.clone().abs())
                        .mul_scalar(0.5)
                        .detach()
                        .without_autodiff(),
                ));
                (e1.powf_scalar(2.0) * w.clone()).mean() + (e2.powf_scalar(2.0) * w.clone()).mean()
            }
            None => e1.powf_scalar(2.0).mean() + e2.powf_scalar(2.0).mean(),
        };
        let critic_loss_v = critic_loss.clone().into_scalar::<f32>();
        let grads = GradientsParams::from_grads(critic_loss.backward(), &self.critics);
        self.critics = self.opt_critics.step(self.config.critic_lr, self.critics.clone(), grads);

        // Policy, through the (frozen) critics.
        let (a_new, logp) =
            sample_tanh_gaussian(self.policy.forward(policy_in.clone()), a_dim, &self.device);
        let (p1, p2) = self.critics.valid().forward(policy_in, a_new);
        let actor_loss = (logp.clone().mul_scalar(alpha) - p1.min_pair(p2)).mean();
        let actor_loss_v = actor_loss.clone().into_scalar::<f32>();
        let grads = GradientsParams::from_grads(actor_loss.backward(), &self.policy);
        self.policy = self.opt_policy.step(self.config.actor_lr, self.policy.clone(), grads);

        // Temperature towards the target entropy.
        let logp_const = logp.without_autodiff().detach();
        let entropy = -logp_const.clone().mean().into_scalar::<f32>();
        let gap = logp_const.add_scalar(self.target_entropy).mean().autodiff();
        let alpha_loss = (self.temperature.log_alpha.val() * gap).neg().mean();
        let grads = GradientsParams::from_grads(alpha_loss.backward(), &self.temperature);
        self.temperature =
            self.opt_alpha.step(self.config.alpha_lr, self.temperature.clone(), grads);

        self.target = soft_update(self.target.clone(), &self.critics, self.config.tau);
        self.updates += 1;
        SacMetrics {
            critic_loss: critic_loss_v,
            actor_loss: actor_loss_v,
            alpha,
            entropy,
            q: q_mean,
        }
    }

    /// The policy in the actors' portable format: a tanh-Gaussian head over
    /// the state fields (actors sample in training, take the mean in
    /// evaluation, and scale to the action bounds as this side normalises).
    pub fn export_policy(&self) -> MlpPolicy {
        let pixel_field = self.features.pixel_field();
        self.critics
            .torso
            .to_policy(&self.policy, pixel_field, &self.features.state_names(), Head::TanhGaussian)
            .expect("a valid policy")
    }
}

impl crate::agent::Agent for Sac {
    crate::agent::agent_common!(Sac);

    fn take_priorities(&mut self) -> Option<Vec<f32>> {
        self.last_priorities.take()
    }

    fn deterministic_action(&self, state: Tensor<2>, pixels: Option<Tensor<4>>) -> Tensor<2> {
        let out = self.policy.forward(self.critics.features(state, pixels));
        out.narrow(1, 0, self.features.action_dim).tanh()
    }

    fn save(&self, dir: &std::path::Path) -> Result<(), CheckpointError> {
        create_dir(dir)?;
        save_module(&self.policy, dir, "policy")?;
        save_module(&self.critics, dir, "critics")?;
        save_module(&self.target, dir, "target")?;
        save_module(&self.temperature, dir, "temperature")?;
        save_optim(&self.opt_policy, dir, "policy")?;
        save_optim(&self.opt_critics, dir, "critics")?;
        save_optim(&self.opt_alpha, dir, "alpha")?;
        write_meta(dir, "sac", self.updates, &self.config)
    }

    fn load(&mut self, dir: &std::path::Path) -> Result<(), CheckpointError> {
        let updates = read_meta(dir, "sac")?;
        self.policy = load_module(&self.policy, dir, "policy")?;
        self.critics = load_module(&self.critics, dir, "critics")?;
        self.target = load_module(&self.target, dir, "target")?;
        self.temperature = load_module(&self.temperature, dir, "temperature")?;
        self.opt_policy = load_optim(dir, "policy")?;
        self.opt_critics = load_optim(dir, "critics")?;
        self.opt_alpha = load_optim(dir, "alpha")?;
        self.updates = updates;
        Ok(())
    }
}
