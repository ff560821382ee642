//! DMPO: Maximum a-posteriori Policy Optimisation (Abdolmaleki et al.
//! 2018, "Maximum a Posteriori Policy Optimisation" and "Relative Entropy
//! Regularized Policy Iteration") with the categorical N-step critic of
//! D4PG: the agent the paper (Appendix B) uses online, laid out as Acme's
//! TF `DistributionalMPOLearner` with its `losses.MPO` (decoupled,
//! per-dimension KL constraints; action penalisation left out).
//!
//! Per update, with the N-step item `(s, a, R, Γ, s')`:
//!
//! * Policy `π(·|s) = N(μ(s), diag σ(s)²)` with `μ = tanh(h_μ)` and
//!   `σ = softplus(h_σ)·init_scale/softplus(0) + min_scale` (Acme's
//!   `MultivariateNormalDiagHead` scale, with a tanh mean), `h` the MLP's
//!   `2A` outputs.
//! * `M` actions `a_i ~ π_target(·|s')` per next state (Acme samples at the
//!   bootstrap states and uses the same samples for the critic target and
//!   the policy improvement; so do we). The critic sees them clipped to
//!   [-1, 1], as the actors execute them.
//! * Critic: the target is the mixture `(1/M) Σ_i p'(s', a_i)` of the target
//!   critic's distributions, shifted by `R + Γ·z` and projected
//!   (`dist::project`); cross-entropy of the online critic at `(s, a)`.
//! * E-step: `Q_ij = E[Z'(s'_j, a_ij)]` (target critic), weights
//!   `q_ij = softmax_i(Q_ij/η)`; the temperature minimises the dual
//!   `g(η) = η ε + η · mean_j log mean_i exp(Q_ij/η)` (`temperature_dual`).
//! * M-step, decoupled (Abdolmaleki et al. 2018b): with `π_μ = N(μ_online,
//!   σ_target)` and `π_σ = N(μ_target, σ_online)`, the policy minimises
//!   `−mean_j Σ_i q_ij [log π_μ(a_ij) + log π_σ(a_ij)]
//!   + Σ_d α_μ,d KL_μ,d + Σ_d α_σ,d KL_σ,d`, with
//!   `KL_μ,d = mean_j KL(π_target ‖ π_μ)_d` and `KL_σ,d` likewise with
//!   `π_σ`; the multipliers minimise
//!   `Σ_d α_μ,d (ε_μ − KL_μ,d) + Σ_d α_σ,d (ε_σ − KL_σ,d)` (KLs fixed).
//! * The duals `η, α_μ, α_σ` are `softplus(raw) + 1e-8` of learned raw
//!   parameters (Acme's parameterisation), optimised by their own Adam.
//! * The KLs compare the online policy with the target policy before this
//!   update's step, so they are 0 right after a target copy and the
//!   constraints bound how far the policy drifts within a target period
//!   (with `target_update_period = 1` they never bind).
//! * Targets: the policy and critic are copied to their targets every
//!   `target_update_period` updates (Acme: 100), or Polyak-averaged with
//!   `tau` if set.
//!
//! Defaults are Acme's DMPO learner's except three measured on
//! `cartpole.swingup` (docs/LEARNER.md, Learning): Adam 3e-4 for the policy
//! and the critic (Acme: 1e-4), ε_μ = 0.05 (Acme: 2.5e-3, whose bound held
//! the mean to ~0.02 per target period here) and M = 8 (Acme: 20); with
//! Acme's three DMPO reached ~200 at 30k steps, with these ≥ 795 at 100k on
//! three seeds. The rest are Acme's: ε = 0.1,
//! ε_σ = 1e-6, initial raw duals 10 / 10 / 1000, Adam
//! 1e-2 for the duals (from η ≈ 10, which suits Control Suite returns
//! of tens, Adam moves the raw parameter by about 1e-2 per update), target
//! period 100, init_scale 0.3 and
//! min_scale 1e-6 (Acme's Gaussian head defaults); networks 256-256 with
//! elu and dist.rs's default support; the policy's and the critic's
//! gradients clipped to a global norm of 40 as Acme's (`clip_grad_norm`).
//! Not implemented: action penalisation, layer normalisation.
//!
//! With a tanh mean the weighted samples beyond the bounds (which the
//! critic sees clipped) pull `h_μ` on into tanh's saturation, where the
//! mean stops moving: `saturation` reports the share of means with
//! |μ| > 0.99 (50-86% after 12 000 steps on `cartpole.balance` with
//! 64-64 networks at Adam 1e-3). `pre_tanh_penalty = β` adds
//! `β · mean(h_μ²)` to the policy loss, as D4PG's; at 0.1 the share stayed
//! at 0-1% there. It is off by default: the measured defaults above ran
//! without it.
//!
//! Export: actors get the mean `tanh(h_μ(s))` as an MLP (the last layer cut
//! to the `A` mean outputs) with `Head::Tanh`, which the actors scale to the
//! task's bounds exactly as data.rs normalises them. The actors' own
//! `TanhGaussian` head would be a different distribution (tanh of a
//! Gaussian, not a Gaussian around a tanh mean), so it is not used:
//! actors explore by adding Gaussian noise (`rae-actor --noise σ`, in units
//! of the half-range, i.e. the policy's own scale: the `std` metric is a
//! guide), not by sampling π.

use crate::checkpoint::{
    create_dir, load_module, load_optim, read_meta, save_module, save_optim, write_meta,
    CheckpointError,
};
use crate::data::{Features, TrainBatch};
use crate::dist::{check_common, cross_entropy, project, Atoms, CategoricalCritic};
use crate::encoder::{encode_batch, EncoderConfig, Torso};
use crate::error::ConfigError;
use crate::nets::{activation_code, check_pre_tanh_penalty, clipped, next_target, sizes, Mlp};
use burn::module::{Module, Param};
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::activation::{softmax, softplus};
use burn::tensor::{Device, Distribution, Tensor};
use raed_policy::{Head, MlpPolicy};
use serde::{Deserialize, Serialize};
use std::path::Path;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DmpoConfig {
    pub policy_hidden: Vec<usize>,
    pub critic_hidden: Vec<usize>,
    /// Hidden activation: relu, elu or tanh.
    pub activation: String,
    pub policy_lr: f64,
    pub critic_lr: f64,
    pub dual_lr: f64,
    pub atoms: Atoms,
    /// Actions sampled per state (M).
    pub num_samples: usize,
    /// E-step KL bound ε.
    pub epsilon: f32,
    /// M-step KL bound on the mean, per action dimension.
    pub epsilon_mean: f32,
    /// M-step KL bound on the standard deviation, per action dimension.
    pub epsilon_stddev: f32,
    /// Initial raw duals (the duals are softplus of these).
    pub init_log_temperature: f32,
    pub init_log_alpha_mean: f32,
    pub init_log_alpha_stddev: f32,
    /// Policy standard deviation at a zero pre-activation, and its floor.
    pub init_scale: f32,
    pub min_scale: f32,
    pub target_update_period: u64,
    /// If set, Polyak averaging every update instead of periodic copies.
    pub tau: Option<f32>,
    /// The pixel encoder (used when the task has pixels; in the critic,
    /// trained by its loss; the policy reads its features detached).
    pub encoder: EncoderConfig,
    /// The policy's and the critic's gradients clipped to this global norm
    /// (Acme's MPO: 40); none: unclipped. The duals are not clipped.
    pub clip_grad_norm: Option<f32>,
    /// If set, `β · mean(h_μ²)` of the mean's pre-tanh outputs is added to
    /// the policy loss (as D4PG's): the weighted samples beyond the bounds
    /// (the critic sees them clipped) otherwise pull `h_μ` without limit,
    /// into tanh's saturation, where the mean can no longer move (see
    /// `saturation`).
    pub pre_tanh_penalty: Option<f32>,
}

impl Default for DmpoConfig {
    fn default() -> Self {
        DmpoConfig {
            policy_hidden: vec![256, 256],
            critic_hidden: vec![256, 256],
            activation: "elu".into(),
            policy_lr: 3e-4,
            critic_lr: 3e-4,
            dual_lr: 1e-2,
            atoms: Atoms::default(),
            num_samples: 8,
            epsilon: 0.1,
            epsilon_mean: 0.05,
            epsilon_stddev: 1e-6,
            init_log_temperature: 10.0,
            init_log_alpha_mean: 10.0,
            init_log_alpha_stddev: 1000.0,
            init_scale: 0.3,
            min_scale: 1e-6,
            target_update_period: 100,
            tau: None,
            encoder: EncoderConfig::default(),
            clip_grad_norm: Some(40.0),
            pre_tanh_penalty: None,
        }
    }
}

/// Acme's `_MPO_FLOAT_EPSILON`.
const DUAL_FLOOR: f32 = 1e-8;

/// `softplus(raw) + 1e-8`: how the duals stay positive.
pub fn positive<const D: usize>(raw: Tensor<D>) -> Tensor<D> {
    softplus(raw, 1.0).add_scalar(DUAL_FLOOR)
}

/// The learned Lagrange multipliers, as raw parameters.
#[derive(Module, Debug)]
pub struct Duals {
    /// `[1]`: η = positive(raw).
    pub raw_temperature: Param<Tensor<1>>,
    /// `[A]`: α_μ per action dimension.
    pub raw_alpha_mean: Param<Tensor<1>>,
    /// `[A]`: α_σ per action dimension.
    pub raw_alpha_stddev: Param<Tensor<1>>,
}

impl Duals {
    pub fn new(
        temperature: f32,
        alpha_mean: f32,
        alpha_stddev: f32,
        act_dim: usize,
        device: &Device,
    ) -> Duals {
        let p = |v: f32, n: usize| {
            Param::from_tensor(Tensor::<1>::from_floats(vec![v; n].as_slice(), device))
        };
        Duals {
            raw_temperature: p(temperature, 1),
            raw_alpha_mean: p(alpha_mean, act_dim),
            raw_alpha_stddev: p(alpha_stddev, act_dim),
        }
    }

    /// η, `[1]` (with the graph to its raw parameter).
    pub fn temperature(&self) -> Tensor<1> {
        positive(self.raw_temperature.val())
    }
}

fn scalar(t: Tensor<1>) -> f32 {
    t.mean().into_scalar::<f32>()
}

/// The temperature's dual `g(η) = η ε + η · mean_j log mean_i exp(Q_ij/η)`
/// for `q` `[M, B]` (samples × states, held fixed), `temperature` `[1]`:
/// `[1]`. Its minimiser η* makes the weights `softmax_i(Q_ij/η*)` the
/// solution of the E-step with KL bound ε.
pub fn temperature_dual(q: Tensor<2>, temperature: Tensor<1>, epsilon: f32) -> Tensor<1> {
    let [m, _] = q.dims();
    let x = q / temperature.clone().reshape([1, 1]);
    let top = x.clone().max_dim(0).detach(); // [1, B]
    let lse = (x - top.clone()).exp().sum_dim(0).log() + top; // [1, B]
    let inner = lse.mean().sub_scalar((m as f32).ln()).add_scalar(epsilon);
    temperature * inner
}

/// The policy's mean and standard deviation `[B, A]` from the MLP's
/// outputs `[B, 2A]`.
pub fn gaussian(
    out: Tensor<2>,
    act_dim: usize,
    init_scale: f32,
    min_scale: f32,
) -> (Tensor<2>, Tensor<2>) {
    let mean = out.clone().narrow(1, 0, act_dim).tanh();
    let std = softplus(out.narrow(1, act_dim, act_dim), 1.0)
        .mul_scalar(init_scale / std::f32::consts::LN_2)
        .add_scalar(min_scale);
    (mean, std)
}

/// `Σ_d log N(a_d; mean_d, std_d)` over the last axis of `[M, B, A]`
/// (mean and std `[1, B, A]` broadcast): `[M, B, 1]`.
fn log_density(a: Tensor<3>, mean: Tensor<3>, std: Tensor<3>) -> Tensor<3> {
    let z = (a - mean) / std.clone();
    (z.powf_scalar(2.0).mul_scalar(-0.5) - std.log())
        .sub_scalar(0.5 * (2.0 * std::f32::consts::PI).ln())
        .sum_dim(2)
}

/// What one update measured.
#[derive(Clone, Debug, Default, Serialize)]
pub struct DmpoMetrics {
    pub critic_loss: f32,
    /// The weighted negative log-likelihoods plus the KL penalties.
    pub policy_loss: f32,
    pub temperature: f32,
    /// Means over the action dimensions.
    pub alpha_mean: f32,
    pub alpha_stddev: f32,
    pub kl_mean: f32,
    pub kl_stddev: f32,
    /// Mean target-critic Q of the sampled actions.
    pub q: f32,
    /// Mean policy standard deviation (in the [-1, 1] action units).
    pub std: f32,
    /// The share of the batch's policy means with |μ| > 0.99, where tanh's
    /// gradient is below 0.02.
    pub saturation: f32,
}

pub struct Dmpo {
    pub config: DmpoConfig,
    pub features: Features,
    device: Device,
    /// Outputs `[h_μ, h_σ]`, `2A`.
    pub policy: Mlp,
    pub critic: CategoricalCritic,
    pub duals: Duals,
    target_policy: Mlp,
    target_critic: CategoricalCritic,
    opt_policy: ModuleOptimizer,
    opt_critic: ModuleOptimizer,
    opt_duals: ModuleOptimizer,
    pub updates: u64,
}

impl Dmpo {
    /// Fresh networks; `device` must have autodiff.
    pub fn new(
        config: DmpoConfig,
        features: Features,
        device: &Device,
    ) -> Result<Dmpo, ConfigError> {
        config.encoder.check()?;
        check_common(&config.atoms, config.target_update_period, config.tau)?;
        if config.num_samples < 1 {
            return Err(ConfigError::TooSmall {
                name: "num_samples",
                min: 1,
                value: config.num_samples as u64,
            });
        }
        // The KL bounds and the initial scale are positive, the scale's floor non-negative.
        let positive = [
            ("epsilon", config.epsilon),
            ("epsilon_mean", config.epsilon_mean),
            ("epsilon_stddev", config.epsilon_stddev),
            ("init_scale", config.init_scale),
        ];
        if let Some(&(name, v)) = positive.iter().find(|(_, v)| v.is_nan() || *v <= 0.0) {
            return Err(ConfigError::OutOfRange { name, value: v.into(), range: "positive" });
        }
        if config.min_scale.is_nan() || config.min_scale < 0.0 {
            return Err(ConfigError::OutOfRange {
                name: "min_scale",
                value: config.min_scale.into(),
                range: "at least 0",
            });
        }
        check_pre_tanh_penalty(config.pre_tanh_penalty)?;
        let act = activation_code(&config.activation)?;
        let torso = Torso::new(&config.encoder, features.pixel_input(), device);
        let (d, a) = (torso.output_size(features.state_dim()), features.action_dim);
        let policy = Mlp::new(&sizes(d, &config.policy_hidden, 2 * a), act, device);
        let critic = CategoricalCritic::new(
            torso,
            d,
            a,
            &config.critic_hidden,
            act,
            config.atoms.count,
            device,
        );
        let duals = Duals::new(
            config.init_log_temperature,
            config.init_log_alpha_mean,
            config.init_log_alpha_stddev,
            a,
            device,
        );
        Ok(Dmpo {
            target_policy: policy.valid(),
            target_critic: critic.valid(),
            policy,
            critic,
            duals,
            opt_policy: AdamConfig::new().init(),
            opt_critic: AdamConfig::new().init(),
            opt_duals: AdamConfig::new().init(),
            config,
            features,
            device: device.clone(),
            updates: 0,
        })
    }

    /// The online policy's mean and standard deviation at `obs`.
    pub fn distribution(&self, obs: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        gaussian(
            self.policy.forward(obs),
            self.features.action_dim,
            self.config.init_scale,
            self.config.min_scale,
        )
    }

    /// One update: critic, policy (E- and M-step), duals, targets. With
    /// pixels the critic's torso encodes the batch first (the target torso
    /// the next observations, which the M-step's policy reads).
    pub fn update(&mut self, b: &TrainBatch) -> DmpoMetrics {
        let b = &encode_batch(&self.critic.torso, &self.target_critic.torso, b);
        let cfg = self.config.clone();
        let (m, n, a_dim) = (cfg.num_samples, b.size, self.features.action_dim);
        let (mi, ni, ai) = (m as i32, n as i32, a_dim as i32);
        let plain = self.device.clone().without_autodiff();
        let atoms = &cfg.atoms;

        // Samples from the target policy at s', and the target critic's
        // distributions of them (no graph).
        let next_obs = b.next_obs.clone().without_autodiff();
        let (mean_t, std_t) = gaussian(
            self.target_policy.forward(next_obs.clone()),
            a_dim,
            cfg.init_scale,
            cfg.min_scale,
        );
        let (mean_t, std_t) = (mean_t.reshape([1, ni, ai]), std_t.reshape([1, ni, ai]));
        let eps = Tensor::<3>::random([m, n, a_dim], Distribution::Normal(0.0, 1.0), &plain);
        let samples = mean_t.clone() + std_t.clone() * eps; // [M, B, A]
        let tiled = next_obs.reshape([1, ni, -1]).repeat_dim(0, m).reshape([mi * ni, -1]);
        let logits = self
            .target_critic
            .logits(tiled, samples.clone().clamp(-1.0, 1.0).reshape([mi * ni, ai]));
        let probs = softmax(logits, 1); // [M·B, K]
        let q = (probs.clone() * atoms.support(&plain)).sum_dim(1).reshape([mi, ni]); // [M, B]

        // Critic.
        let mixture = probs
            .reshape([mi, ni, atoms.count as i32])
            .mean_dim(0)
            .reshape([ni, atoms.count as i32]);
        let target = project(
            mixture,
            b.reward.clone().without_autodiff(),
            b.discount.clone().without_autodiff(),
            atoms,
        );
        let online = self.critic.logits(b.obs.clone(), b.action.clone());
        let critic_loss = cross_entropy(online, target.detach()).mean();
        let critic_loss_v = scalar(critic_loss.clone());
        let grads = clipped(
            GradientsParams::from_grads(critic_loss.backward(), &self.critic),
            &self.critic,
            cfg.clip_grad_norm,
        );
        self.critic = self.opt_critic.step(cfg.critic_lr, self.critic.clone(), grads);

        // E-step weights at the current temperature.
        let eta = scalar(self.duals.temperature().without_autodiff());
        let weights = softmax(q.clone().div_scalar(eta), 0).reshape([mi, ni, 1]).detach();

        // M-step, decoupled: mean with the target's std, std with the
        // target's mean.
        let out = self.policy.forward(b.next_obs.clone());
        let pre_mean = out.clone().narrow(1, 0, a_dim);
        let (mean_o, std_o) = gaussian(out, a_dim, cfg.init_scale, cfg.min_scale);
        let saturation = mean_o
            .clone()
            .without_autodiff()
            .abs()
            .greater_elem(0.99)
            .float()
            .mean()
            .into_scalar::<f32>();
        let (mean_o, std_o) = (mean_o.reshape([1, ni, ai]), std_o.reshape([1, ni, ai]));
        let samples = samples.detach();
        let nll_mean = (weights.clone()
            * log_density(samples.clone(), mean_o.clone(), std_t.clone()))
        .sum_dim(0)
        .mean()
        .neg();
        let nll_std =
            (weights * log_density(samples, mean_t.clone(), std_o.clone())).sum_dim(0).mean().neg();
        // Per-dimension KL(π_target ‖ ·), averaged over states: [A].
        let kl_mean = ((mean_t.clone() - mean_o).powf_scalar(2.0)
            / std_t.clone().powf_scalar(2.0).mul_scalar(2.0))
        .mean_dim(1)
        .reshape([ai]);
        let kl_std = (std_o.clone().log() - std_t.clone().log()
            + std_t.powf_scalar(2.0) / std_o.clone().powf_scalar(2.0).mul_scalar(2.0))
        .sub_scalar(0.5)
        .mean_dim(1)
        .reshape([ai]);
        let alpha_mean = positive(self.duals.raw_alpha_mean.val()).without_autodiff().detach();
        let alpha_std = positive(self.duals.raw_alpha_stddev.val()).without_autodiff().detach();
        let policy_loss = nll_mean
            + nll_std
            + (alpha_mean.clone() * kl_mean.clone()).sum()
            + (alpha_std.clone() * kl_std.clone()).sum();
        let policy_loss_v = scalar(policy_loss.clone());
        let policy_loss = match cfg.pre_tanh_penalty {
            Some(beta) => {
                policy_loss + pre_mean.powf_scalar(2.0).mean().mul_scalar(beta).reshape([1])
            }
            None => policy_loss,
        };
        let grads = clipped(
            GradientsParams::from_grads(policy_loss.backward(), &self.policy),
            &self.policy,
            cfg.clip_grad_norm,
        );
        self.policy = self.opt_policy.step(cfg.policy_lr, self.policy.clone(), grads);

        // Duals: the temperature's dual and the multipliers' (KLs fixed).
        let kl_mean = kl_mean.without_autodiff().detach();
        let kl_std = kl_std.without_autodiff().detach();
        let dual_loss =
            temperature_dual(q.clone().detach().autodiff(), self.duals.temperature(), cfg.epsilon)
                + (positive(self.duals.raw_alpha_mean.val())
                    * kl_mean.clone().neg().add_scalar(cfg.epsilon_mean).autodiff())
                .sum()
                + (positive(self.duals.raw_alpha_stddev.val())
                    * kl_std.clone().neg().add_scalar(cfg.epsilon_stddev).autodiff())
                .sum();
        let grads = GradientsParams::from_grads(dual_loss.backward(), &self.duals);
        self.duals = self.opt_duals.step(cfg.dual_lr, self.duals.clone(), grads);

        self.updates += 1;
        let (u, p, tau) = (self.updates, cfg.target_update_period, cfg.tau);
        self.target_policy = next_target(self.target_policy.clone(), &self.policy, u, p, tau);
        self.target_critic = next_target(self.target_critic.clone(), &self.critic, u, p, tau);
        DmpoMetrics {
            critic_loss: critic_loss_v,
            policy_loss: policy_loss_v,
            temperature: eta,
            alpha_mean: scalar(alpha_mean),
            alpha_stddev: scalar(alpha_std),
            kl_mean: scalar(kl_mean),
            kl_stddev: scalar(kl_std),
            q: scalar(q.reshape([mi * ni])),
            std: scalar(std_o.without_autodiff().reshape([ni * ai])),
            saturation,
        }
    }

    /// The mean policy for the actors: the MLP with its last layer cut to
    /// the `A` mean outputs, `Head::Tanh` (see the module docs).
    pub fn export_policy(&self) -> MlpPolicy {
        let a = self.features.action_dim;
        let mut layers = self.policy.export_layers();
        let (w, bias, act) = layers.pop().expect("layers");
        let inputs = w.len() / bias.len();
        layers.push((w[..a * inputs].to_vec(), bias[..a].to_vec(), act));
        let pixel_field = self.features.pixel_field();
        MlpPolicy::with_encoder(
            self.critic.torso.export(pixel_field),
            &self.features.state_names(),
            layers,
            Head::Tanh,
        )
        .expect("a valid policy")
    }
}

impl crate::agent::Agent for Dmpo {
    crate::agent::agent_common!(Dmpo);

    fn deterministic_action(&self, state: Tensor<2>, pixels: Option<Tensor<4>>) -> Tensor<2> {
        self.distribution(self.critic.torso.forward(state, pixels)).0
    }

    fn save(&self, dir: &Path) -> Result<(), CheckpointError> {
        create_dir(dir)?;
        save_module(&self.policy, dir, "policy")?;
        save_module(&self.critic, dir, "critic")?;
        save_module(&self.duals, dir, "duals")?;
        save_module(&self.target_policy, dir, "target-policy")?;
        save_module(&self.target_critic, dir, "target-critic")?;
        save_optim(&self.opt_policy, dir, "policy")?;
        save_optim(&self.opt_critic, dir, "critic")?;
        save_optim(&self.opt_duals, dir, "duals")?;
        write_meta(dir, "dmpo", self.updates, &self.config)
    }

    fn load(&mut self, dir: &Path) -> Result<(), CheckpointError> {
        let updates = read_meta(dir, "dmpo")?;
        self.policy = load_module(&self.policy, dir, "policy")?;
        self.critic = load_module(&self.critic, dir, "critic")?;
        self.duals = load_module(&self.duals, dir, "duals")?;
        self.target_policy = load_module(&self.target_policy, dir, "target-policy")?;
        self.target_critic = load_module(&self.target_critic, dir, "target-critic")?;
        self.opt_policy = load_optim(dir, "policy")?;
        self.opt_critic = load_optim(dir, "critic")?;
        self.opt_duals = load_optim(dir, "duals")?;
        self.updates = updates;
        Ok(())
    }
}
