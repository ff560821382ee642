//! Gaussian-mixture policies, the policy family of the paper's RL Unplugged
//! set-up (CRR, and behaviour cloning as its baseline): an MLP whose
//! `K + 2·K·A` outputs are the mixture logits `[K]`, the component means
//! `[K·A]` (tanh, so in the normalised action range [-1, 1]) and scales
//! `[K·A]` (`softplus + MIN_SCALE`), component-major: component `c`'s mean
//! of dimension `d` is output `K + c·A + d`, its scale `K + K·A + c·A + d`.
//!
//! `π(a|s) = Σ_c w_c(s) Π_d N(a_d; μ_cd(s), σ_cd(s))`, `w = softmax(logits)`;
//! with `K = 1` a diagonal Gaussian around a tanh mean.
//!
//! Export: the whole mixture MLP with the actors' `Head::Mixture` head:
//! exploring actors sample it (a component by weight, then its Gaussian,
//! clipped to [-1, 1]); evaluation acts with the mean of the most likely
//! component ([`Mixture::mode_mean`]).

use crate::encoder::Torso;
use crate::error::ConfigError;
use crate::nets::Mlp;
use burn::tensor::activation::{log_softmax, softplus};
use burn::tensor::{Device, Distribution, Tensor};
use raed_policy::{Head, MlpPolicy};

/// Added to every component's scale (normalised action units).
pub const MIN_SCALE: f32 = 1e-4;

/// The MLP output size for `k` components over `a` action dimensions.
pub fn output_size(k: usize, a: usize) -> usize {
    k + 2 * k * a
}

/// A batch of mixtures.
#[derive(Clone, Debug)]
pub struct Mixture {
    /// `[B, K]` unnormalised log-weights.
    pub logits: Tensor<2>,
    /// `[B, K, A]`, in [-1, 1].
    pub means: Tensor<3>,
    /// `[B, K, A]`, positive.
    pub scales: Tensor<3>,
}

/// `log Σ_k exp x_k` along axis 1 of `[B, K]`: `[B]`.
pub fn logsumexp(x: Tensor<2>) -> Tensor<1> {
    let top = x.clone().max_dim(1).detach(); // [B, 1]
    ((x - top.clone()).exp().sum_dim(1).log() + top).squeeze_dim(1)
}

impl Mixture {
    /// The mixtures the MLP outputs `out` `[B, K + 2KA]` describe.
    pub fn from_output(out: Tensor<2>, k: usize, a: usize) -> Mixture {
        let [b, width] = out.dims();
        assert_eq!(width, output_size(k, a), "mixture output width");
        let (bi, ki, ai) = (b as i32, k as i32, a as i32);
        let logits = out.clone().narrow(1, 0, k);
        let means = out.clone().narrow(1, k, k * a).tanh().reshape([bi, ki, ai]);
        let scales = softplus(out.narrow(1, k + k * a, k * a), 1.0)
            .add_scalar(MIN_SCALE)
            .reshape([bi, ki, ai]);
        Mixture { logits, means, scales }
    }

    /// `log π(a|s)` of `action` `[B, A]`: `[B]` (logsumexp over components
    /// of the log-weight plus the diagonal Gaussian's log-density).
    pub fn log_prob(&self, action: Tensor<2>) -> Tensor<1> {
        let [b, k, a] = self.means.dims();
        let x = action.reshape([b as i32, 1, a as i32]);
        let z = (x - self.means.clone()) / self.scales.clone();
        let per_dim = z.powf_scalar(2.0).mul_scalar(-0.5) - self.scales.clone().log();
        let comp = per_dim
            .sum_dim(2)
            .reshape([b as i32, k as i32])
            .sub_scalar(0.5 * a as f32 * (2.0 * std::f32::consts::PI).ln());
        logsumexp(comp + log_softmax(self.logits.clone(), 1))
    }

    /// Component `c`'s mean `[B, A]`.
    pub fn component_mean(&self, c: usize) -> Tensor<2> {
        let [b, _, a] = self.means.dims();
        self.means.clone().narrow(1, c, 1).reshape([b as i32, a as i32])
    }

    /// The mean of each row's most likely component `[B, A]` (no graph):
    /// what evaluation acts with. Ties take every tied component's mean
    /// summed, which no trained network meets in practice.
    pub fn mode_mean(&self) -> Tensor<2> {
        let [b, k, a] = self.means.dims();
        let (bi, ki, ai) = (b as i32, k as i32, a as i32);
        let logits = self.logits.clone().without_autodiff();
        let onehot = (logits.clone() - logits.max_dim(1))
            .greater_equal_elem(0.0)
            .float()
            .reshape([bi, ki, 1]);
        (self.means.clone().without_autodiff() * onehot).sum_dim(1).reshape([bi, ai])
    }

    /// One sample per row `[B, A]` (not clipped to [-1, 1]; no graph):
    /// a component by the Gumbel-max trick, then its Gaussian. `device`
    /// should be one without autodiff.
    pub fn sample(&self, device: &Device) -> Tensor<2> {
        let [b, k, a] = self.means.dims();
        let (bi, ki, ai) = (b as i32, k as i32, a as i32);
        let logits = self.logits.clone().without_autodiff();
        let u = Tensor::<2>::random([b, k], Distribution::Uniform(0.0, 1.0), device)
            .clamp(1e-7, 1.0 - 1e-7);
        let g = logits - u.log().neg().log();
        let onehot =
            (g.clone() - g.max_dim(1)).greater_equal_elem(0.0).float().reshape([bi, ki, 1]);
        let pick =
            |t: Tensor<3>| (t.without_autodiff() * onehot.clone()).sum_dim(1).reshape([bi, ai]);
        let (mean, scale) = (pick(self.means.clone()), pick(self.scales.clone()));
        let eps = Tensor::<2>::random([b, a], Distribution::Normal(0.0, 1.0), device);
        mean + scale * eps
    }
}

/// The actors' policy: the mixture MLP `net` (`k` components) with
/// `Head::Mixture` over `fields`.
pub fn export_mixture(
    torso: &Torso,
    net: &Mlp,
    k: usize,
    pixel_field: Option<&str>,
    fields: &[&str],
) -> MlpPolicy {
    torso
        .to_policy(net, pixel_field, fields, Head::Mixture { components: k })
        .expect("a valid policy")
}

/// Checks the policy family's settings.
pub(crate) fn check_mixture(components: usize) -> Result<(), ConfigError> {
    if components < 1 {
        return Err(ConfigError::TooSmall {
            name: "mixture_components",
            min: 1,
            value: components as u64,
        });
    }
    Ok(())
}
