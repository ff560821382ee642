//! Networks: MLPs of configurable sizes and their export to the actors'
//! portable policy format, target networks (Polyak averaging, periodic
//! copies), gradient clipping, and the settings checks every agent shares.

use crate::error::ConfigError;
use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::nn::{Linear, LinearConfig};
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor};
use raed_policy::{Activation, Head, MlpPolicy, PolicyError};

/// Activation codes stored in modules (burn modules hold primitives).
pub const RELU: u8 = 0;
pub const ELU: u8 = 1;
pub const TANH: u8 = 2;

pub fn activation_code(name: &str) -> Result<u8, ConfigError> {
    match name {
        "relu" => Ok(RELU),
        "elu" => Ok(ELU),
        "tanh" => Ok(TANH),
        other => Err(ConfigError::Activation(other.into())),
    }
}

/// `elu(x) = x` for `x > 0`, `exp(x) − 1` otherwise, as
/// `relu(x) + exp(min(x, 0)) − 1`: burn's `activation::elu` computes
/// `exp(x)` everywhere and masks it, so an input above ~88 (f32's `exp`
/// overflows) makes its gradient `0 · ∞ = NaN`, which is how D4PG and
/// DMPO diverged after tens of thousands of updates.
pub fn elu<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    burn::tensor::activation::relu(x.clone()) + x.clamp_max(0.0).exp().sub_scalar(1.0)
}

fn activate<const D: usize>(x: Tensor<D>, code: u8) -> Tensor<D> {
    match code {
        ELU => elu(x),
        TANH => x.tanh(),
        _ => burn::tensor::activation::relu(x),
    }
}

/// A multilayer perceptron: `sizes = [in, h1, ..., out]`, the activation
/// after every layer but the last.
#[derive(Module, Debug)]
pub struct Mlp {
    pub layers: Vec<Linear>,
    pub activation: u8,
}

impl Mlp {
    pub fn new(sizes: &[usize], activation: u8, device: &Device) -> Mlp {
        assert!(sizes.len() >= 2, "an MLP needs an input and an output size");
        let layers = sizes.windows(2).map(|w| LinearConfig::new(w[0], w[1]).init(device)).collect();
        Mlp { layers, activation }
    }

    pub fn forward(&self, mut x: Tensor<2>) -> Tensor<2> {
        let n = self.layers.len();
        for (i, l) in self.layers.iter().enumerate() {
            x = l.forward(x);
            if i + 1 < n {
                x = activate(x, self.activation);
            }
        }
        x
    }

    pub fn input_size(&self) -> usize {
        self.layers[0].weight.val().dims()[0]
    }

    pub fn output_size(&self) -> usize {
        self.layers.last().expect("layers").weight.val().dims()[1]
    }

    /// The layers as `(weights [out·in] row-major, biases, activation)`.
    pub fn export_layers(&self) -> Vec<(Vec<f32>, Vec<f32>, Activation)> {
        let act = match self.activation {
            ELU => Activation::Elu,
            TANH => Activation::Tanh,
            _ => Activation::Relu,
        };
        let n = self.layers.len();
        self.layers
            .iter()
            .enumerate()
            .map(|(i, l)| {
                // burn stores [in, out]; the format wants [out][in].
                let w = l.weight.val().transpose();
                let w: Vec<f32> =
                    w.into_data().convert::<f32>().try_to_vec::<f32>().expect("f32 weights");
                let b: Vec<f32> = match &l.bias {
                    Some(b) => b
                        .val()
                        .into_data()
                        .convert::<f32>()
                        .try_to_vec::<f32>()
                        .expect("f32 biases"),
                    None => vec![0.0; l.weight.val().dims()[1]],
                };
                (w, b, if i + 1 < n { act } else { Activation::Linear })
            })
            .collect()
    }

    /// This network as an actor policy over `fields` with `head`.
    pub fn to_policy(&self, fields: &[&str], head: Head) -> Result<MlpPolicy, PolicyError> {
        MlpPolicy::new(fields, self.export_layers(), head)
    }
}

/// `target ← (1 − τ)·target + τ·online`, parameter by parameter (matched by
/// position in the module: the target is a copy of the online network).
struct Blend {
    online: Vec<Tensor<2>>,
    next: usize,
    tau: f32,
}

impl ModuleMapper for Blend {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let src = self.online[self.next].clone();
        self.next += 1;
        let tau = self.tau;
        param.map(move |t| {
            let shape = t.shape();
            let s: Tensor<D> = src.reshape(shape);
            t.mul_scalar(1.0 - tau).add(s.mul_scalar(tau))
        })
    }
}

/// Every float parameter of `m` in visiting order, flattened to 2-D.
struct Ordered(Vec<Tensor<2>>);

impl ModuleVisitor for Ordered {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let t = param.val().without_autodiff();
        let n = t.shape().num_elements();
        self.0.push(t.reshape([1, n as i32]));
    }
}

/// Polyak averaging: returns `target` moved `tau` of the way to `online`.
/// Both must have the same architecture; the target never gets gradients.
pub fn soft_update<M: Module>(target: M, online: &M, tau: f32) -> M {
    let mut o = Ordered(Vec::new());
    online.visit(&mut o);
    let mut blend = Blend { online: o.0, next: 0, tau };
    let out = target.map(&mut blend);
    debug_assert_eq!(blend.next, blend.online.len(), "target and online networks differ");
    out
}

/// Sums the squares of the gradients of a module's parameters.
struct SquaredNorm<'a> {
    grads: &'a GradientsParams,
    sum: f32,
}

impl ModuleVisitor for SquaredNorm<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.grads.get::<D>(param.id) {
            self.sum += g.powf_scalar(2.0).sum().into_scalar::<f32>();
        }
    }
}

/// Multiplies the gradients of a module's parameters by `scale`.
struct ScaleGrads<'a> {
    grads: &'a mut GradientsParams,
    scale: f32,
}

impl ModuleVisitor for ScaleGrads<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.grads.remove::<D>(param.id) {
            self.grads.register(param.id, g.mul_scalar(self.scale));
        }
    }
}

/// Acme's gradient clipping (`snt.clip_by_global_norm`): when the global
/// norm `‖g‖ = sqrt(Σ over every parameter of module of Σ g²)` exceeds
/// `max_norm`, every gradient is scaled by `max_norm / ‖g‖` (directions
/// kept). Returns the gradients and the norm before clipping.
pub fn clip_global_norm<M: Module>(
    mut grads: GradientsParams,
    module: &M,
    max_norm: f32,
) -> (GradientsParams, f32) {
    let mut n = SquaredNorm { grads: &grads, sum: 0.0 };
    module.visit(&mut n);
    let norm = n.sum.sqrt();
    if norm > max_norm && norm.is_finite() {
        module.visit(&mut ScaleGrads { grads: &mut grads, scale: max_norm / norm });
    }
    (grads, norm)
}

/// `grads` clipped to `max_norm` when it is set.
pub(crate) fn clipped<M: Module>(
    grads: GradientsParams,
    module: &M,
    max_norm: Option<f32>,
) -> GradientsParams {
    match max_norm {
        Some(c) => clip_global_norm(grads, module, c).0,
        None => grads,
    }
}

/// `[input, hidden..., output]`.
pub(crate) fn sizes(input: usize, hidden: &[usize], output: usize) -> Vec<usize> {
    let mut s = vec![input];
    s.extend_from_slice(hidden);
    s.push(output);
    s
}

/// A target network after `updates` updates: a fresh copy every `period`
/// updates, or Polyak-averaged with `tau`.
pub(crate) fn next_target<M: Module>(
    target: M,
    online: &M,
    updates: u64,
    period: u64,
    tau: Option<f32>,
) -> M {
    match tau {
        Some(tau) => soft_update(target, online, tau),
        None if updates % period == 0 => online.valid(),
        None => target,
    }
}

/// A pre-tanh penalty, if set, must be finite and non-negative.
pub(crate) fn check_pre_tanh_penalty(beta: Option<f32>) -> Result<(), ConfigError> {
    match beta {
        Some(b) if !(b.is_finite() && b >= 0.0) => Err(ConfigError::OutOfRange {
            name: "pre_tanh_penalty",
            value: b.into(),
            range: "finite and at least 0",
        }),
        _ => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn norm_of(grads: &GradientsParams, m: &Mlp) -> f32 {
        let mut n = SquaredNorm { grads, sum: 0.0 };
        m.visit(&mut n);
        n.sum.sqrt()
    }

    #[test]
    fn elu_and_its_gradient_stay_finite_for_large_inputs() {
        let device = crate::cpu_device(1, 5);
        let x = Tensor::<1>::from_floats([-100.0, -1.0, 0.0, 0.5, 100.0, 1000.0], &device)
            .require_grad();
        let y = elu(x.clone());
        let values = y.clone().into_data().convert::<f32>().try_to_vec::<f32>().unwrap();
        let want = [(-100f32).exp() - 1.0, (-1f32).exp() - 1.0, 0.0, 0.5, 100.0, 1000.0];
        for (a, b) in values.iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{a} vs {b}");
        }
        let grads = y.sum().backward();
        let g = x.grad(&grads).unwrap().into_data().convert::<f32>().try_to_vec::<f32>().unwrap();
        // d elu / dx: exp(x) below 0, 1 from 0 up.
        let want = [(-100f32).exp(), (-1f32).exp(), 1.0, 1.0, 1.0, 1.0];
        for (i, (a, b)) in g.iter().zip(want).enumerate() {
            assert!(a.is_finite() && (a - b).abs() < 1e-6, "{i}: {a} vs {b}");
        }
        // What this replaces: burn 0.22's elu has a NaN gradient there.
        let x = Tensor::<1>::from_floats([100.0], &device).require_grad();
        let grads = burn::tensor::activation::elu(x.clone(), 1.0).sum().backward();
        assert!(x.grad(&grads).unwrap().into_scalar::<f32>().is_nan());
    }

    #[test]
    fn global_norm_clipping_scales_every_gradient_alike() {
        let device = crate::cpu_device(1, 5);
        let m = Mlp::new(&[3, 8, 2], RELU, &device);
        let x = Tensor::<2>::from_floats([[1.0, -2.0, 3.0], [0.5, 0.5, -1.0]], &device);
        let loss = |scale: f32| m.forward(x.clone()).sum().mul_scalar(scale);
        // Large gradients: clipped to norm 1, each one scaled by the same factor.
        let big = GradientsParams::from_grads(loss(1000.0).backward(), &m);
        let before = norm_of(&big, &m);
        let w0 = big
            .get::<2>(m.layers[0].weight.id)
            .unwrap()
            .into_data()
            .convert::<f32>()
            .try_to_vec::<f32>()
            .unwrap();
        let (clipped, reported) = clip_global_norm(big, &m, 1.0);
        assert!((reported - before).abs() <= 1e-3 * before && before > 1.0);
        assert!(
            (norm_of(&clipped, &m) - 1.0).abs() < 1e-4,
            "norm after clipping {}",
            norm_of(&clipped, &m)
        );
        let w1 = clipped
            .get::<2>(m.layers[0].weight.id)
            .unwrap()
            .into_data()
            .convert::<f32>()
            .try_to_vec::<f32>()
            .unwrap();
        for (a, b) in w0.iter().zip(&w1) {
            assert!((a / before - b).abs() < 1e-5, "{a} / {before} vs {b}");
        }
        // Small gradients: untouched.
        let small = GradientsParams::from_grads(loss(1e-4).backward(), &m);
        let n = norm_of(&small, &m);
        let (same, _) = clip_global_norm(small, &m, 1.0);
        assert_eq!(norm_of(&same, &m), n);
    }
}
