//! The IMPALA-style residual pixel encoder the paper uses for vision
//! (Espeholt et al. 2018; RaE Appendix B): stages of a 3×3 convolution,
//! a 3×3 max pool with stride 2 (padding 1), and residual blocks
//! `x + conv(relu(conv(relu(x))))`; then ReLU, flatten and a linear layer
//! to `features` with a ReLU. Default: blocks (2, 2, 2), channels 16/32/32,
//! 256 features.
//!
//! Shapes: input `[B, 3·frames, H, W]` in [0, 1] (frames arrive as `u8`
//! and are scaled on the learner side, `data.rs`); every convolution keeps
//! the size (padding 1); each pool halves it rounding up
//! (`⌈H/2⌉`); a 64×64 frame gives 32·8·8 = 2048 values into the linear layer.
//!
//! [`Torso`] is what the agents hold: the encoder (when the task has
//! pixels) and the state fields beside it, `[encoder features, state]`.

use crate::data::TrainBatch;
use crate::error::ConfigError;
use crate::nets::Mlp;
use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{Linear, LinearConfig, PaddingConfig2d};
use burn::tensor::activation::relu;
use burn::tensor::module::max_pool2d;
use burn::tensor::ops::MaxPoolOptions;
use burn::tensor::{Device, Tensor};
use raed_policy::{ConvLayer, EncoderParams, Head, MlpPolicy, PolicyError};
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EncoderConfig {
    /// Output channels per stage.
    pub channels: Vec<usize>,
    /// Residual blocks per stage.
    pub blocks: Vec<usize>,
    /// Size of the encoder's output.
    pub features: usize,
}

impl Default for EncoderConfig {
    fn default() -> Self {
        EncoderConfig { channels: vec![16, 32, 32], blocks: vec![2, 2, 2], features: 256 }
    }
}

impl EncoderConfig {
    pub fn check(&self) -> Result<(), ConfigError> {
        if self.channels.is_empty() || self.channels.len() != self.blocks.len() {
            return Err(ConfigError::EncoderStages {
                channels: self.channels.len(),
                blocks: self.blocks.len(),
            });
        }
        if self.channels.contains(&0) || self.features == 0 {
            return Err(ConfigError::EncoderSize {
                channels: self.channels.clone(),
                features: self.features,
            });
        }
        Ok(())
    }
}

/// `⌈n/2⌉`: a 3×3 pool with stride 2 and padding 1.
fn pooled(n: usize) -> usize {
    (n + 2 - 3) / 2 + 1
}

fn conv3x3(cin: usize, cout: usize, device: &Device) -> Conv2d {
    Conv2dConfig::new([cin, cout], [3, 3])
        .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
        .init(device)
}

#[derive(Module, Debug)]
pub struct ResBlock {
    pub conv1: Conv2d,
    pub conv2: Conv2d,
}

#[derive(Module, Debug)]
pub struct Stage {
    pub conv: Conv2d,
    pub blocks: Vec<ResBlock>,
}

#[derive(Module, Debug)]
pub struct Impala {
    pub stages: Vec<Stage>,
    pub linear: Linear,
    /// `[channels, H, W]` of the input.
    pub input: [usize; 3],
}

impl Impala {
    pub fn new(config: &EncoderConfig, [c, h, w]: [usize; 3], device: &Device) -> Impala {
        let mut stages = Vec::new();
        let (mut cin, mut hh, mut ww) = (c, h, w);
        for (&cout, &nb) in config.channels.iter().zip(&config.blocks) {
            let blocks = (0..nb)
                .map(|_| ResBlock {
                    conv1: conv3x3(cout, cout, device),
                    conv2: conv3x3(cout, cout, device),
                })
                .collect();
            stages.push(Stage { conv: conv3x3(cin, cout, device), blocks });
            (cin, hh, ww) = (cout, pooled(hh), pooled(ww));
        }
        let linear = LinearConfig::new(cin * hh * ww, config.features).init(device);
        Impala { stages, linear, input: [c, h, w] }
    }

    pub fn features(&self) -> usize {
        self.linear.weight.val().dims()[1]
    }

    /// `[B, C, H, W]` → `[B, features]`.
    pub fn forward(&self, mut x: Tensor<4>) -> Tensor<2> {
        let pool = MaxPoolOptions::new([3, 3]).with_stride([2, 2]).with_padding([1, 1]);
        for s in &self.stages {
            x = max_pool2d(s.conv.forward(x), pool.clone());
            for b in &s.blocks {
                let y = b.conv2.forward(relu(b.conv1.forward(relu(x.clone()))));
                x = x + y;
            }
        }
        let x = relu(x);
        let [n, c, h, w] = x.dims();
        relu(self.linear.forward(x.reshape([n, c * h * w])))
    }

    /// The weights in the actors' format (`policy::EncoderParams`).
    pub fn export(&self, field: &str) -> EncoderParams {
        let conv = |c: &Conv2d| {
            let [cout, cin, _, _] = c.weight.val().dims();
            ConvLayer {
                inputs: cin,
                outputs: cout,
                weights: c
                    .weight
                    .val()
                    .into_data()
                    .convert::<f32>()
                    .try_to_vec::<f32>()
                    .expect("f32 weights"),
                biases: match &c.bias {
                    Some(b) => b
                        .val()
                        .into_data()
                        .convert::<f32>()
                        .try_to_vec::<f32>()
                        .expect("f32 biases"),
                    None => vec![0.0; cout],
                },
            }
        };
        let stages = self
            .stages
            .iter()
            .map(|s| {
                (conv(&s.conv), s.blocks.iter().map(|b| (conv(&b.conv1), conv(&b.conv2))).collect())
            })
            .collect();
        let w = self
            .linear
            .weight
            .val()
            .transpose()
            .into_data()
            .convert::<f32>()
            .try_to_vec::<f32>()
            .expect("f32 weights");
        let b = match &self.linear.bias {
            Some(b) => {
                b.val().into_data().convert::<f32>().try_to_vec::<f32>().expect("f32 biases")
            }
            None => vec![0.0; self.features()],
        };
        EncoderParams { field: field.to_string(), input: self.input, stages, linear: (w, b) }
    }
}

/// What an agent's networks read: the encoder's features of the pixel
/// field (if the task has one) followed by the state fields.
#[derive(Module, Debug)]
pub struct Torso {
    pub encoder: Option<Impala>,
}

impl Torso {
    /// `pixels`: `[3·frames, H, W]` of the pixel field, or none (state only).
    pub fn new(config: &EncoderConfig, pixels: Option<[usize; 3]>, device: &Device) -> Torso {
        Torso { encoder: pixels.map(|p| Impala::new(config, p, device)) }
    }

    /// Size of what `forward` returns.
    pub fn output_size(&self, state_dim: usize) -> usize {
        self.encoder.as_ref().map_or(0, Impala::features) + state_dim
    }

    pub fn forward(&self, state: Tensor<2>, pixels: Option<Tensor<4>>) -> Tensor<2> {
        match (&self.encoder, pixels) {
            (Some(e), Some(p)) => {
                let z = e.forward(p);
                if state.dims()[1] == 0 {
                    z
                } else {
                    Tensor::cat(vec![z, state], 1)
                }
            }
            _ => state,
        }
    }

    /// `head_net` over this torso as an actor policy: the encoder (of the
    /// field `pixel_field`) and the state fields into the MLP.
    pub fn to_policy(
        &self,
        head_net: &Mlp,
        pixel_field: Option<&str>,
        fields: &[&str],
        head: Head,
    ) -> Result<MlpPolicy, PolicyError> {
        MlpPolicy::with_encoder(self.export(pixel_field), fields, head_net.export_layers(), head)
    }

    /// The encoder in the actors' format, reading `pixel_field`.
    pub fn export(&self, pixel_field: Option<&str>) -> Option<EncoderParams> {
        self.encoder.as_ref().zip(pixel_field).map(|(e, f)| e.export(f))
    }
}

/// A batch as an agent's networks read it: `obs` = the `online` torso's
/// features (with the graph into the encoder, for the critic's loss),
/// `next_obs` = the `target` torso's (no graph); the frames are consumed.
/// Without an encoder, the batch itself.
pub fn encode_batch(online: &Torso, target: &Torso, b: &TrainBatch) -> TrainBatch {
    if online.encoder.is_none() {
        return b.clone();
    }
    let next_state = b.next_obs.clone().without_autodiff();
    let next_pixels = b.next_pixels.clone().map(|p| p.without_autodiff());
    TrainBatch {
        obs: online.forward(b.obs.clone(), b.pixels.clone()),
        next_obs: target.forward(next_state, next_pixels),
        pixels: None,
        next_pixels: None,
        ..b.clone()
    }
}

/// `b` with its observations' features detached: what a policy trains on
/// (the encoder learns from the critic only).
pub fn detached(b: &TrainBatch) -> TrainBatch {
    TrainBatch { obs: b.obs.clone().detach(), ..b.clone() }
}
