//! Networks: MLPs of configurable sizes and their export to the actors'
//! portable policy format, and Polyak averaging of target networks.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::nn::{Linear, LinearConfig};
use burn::tensor::{Device, Tensor};
use raed_actors::policy::{Activation, Head, MlpPolicy, PolicyError};

/// Activation codes stored in modules (burn modules hold primitives).
pub const RELU: u8 = 0;
pub const ELU: u8 = 1;
pub const TANH: u8 = 2;

pub fn activation_code(name: &str) -> Result<u8, String> {
    match name {
        "relu" => Ok(RELU),
        "elu" => Ok(ELU),
        "tanh" => Ok(TANH),
        other => Err(format!("activation {other:?}: use relu, elu or tanh")),
    }
}

fn activate<const D: usize>(x: Tensor<D>, code: u8) -> Tensor<D> {
    match code {
        ELU => burn::tensor::activation::elu(x, 1.0),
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
                let w: Vec<f32> = w.into_data().convert::<f32>().try_to_vec::<f32>().expect("f32 weights");
                let b: Vec<f32> = match &l.bias {
                    Some(b) => b.val().into_data().convert::<f32>().try_to_vec::<f32>().expect("f32 biases"),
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
