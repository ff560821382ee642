//! The pixel encoder of a portable policy, evaluated in plain Rust: the
//! IMPALA-style residual network the learner trains (`raed-learner`'s
//! `encoder.rs`). Stages of a 3×3 convolution (padding 1), a 3×3 max pool
//! with stride 2 and padding 1, and residual blocks
//! `x + conv(relu(conv(relu(x))))`; then ReLU, flatten (`[C][H][W]` order)
//! and a linear layer with a ReLU. A frame `u8[H,W,3]` enters as
//! `f32[3][H][W] / 255`.
//!
//! Parameters, in this order: per stage the convolution (weights
//! `[out][in][3][3]`, biases `[out]`), then per block its two convolutions;
//! then the linear layer (weights `[out][in]`, biases).

use serde::{Deserialize, Serialize};

/// A 3×3 convolution's parameters.
#[derive(Clone, Debug, PartialEq)]
pub struct ConvLayer {
    pub inputs: usize,
    pub outputs: usize,
    /// `[outputs][inputs][3][3]`.
    pub weights: Vec<f32>,
    pub biases: Vec<f32>,
}

/// An encoder's parameters as a learner hands them over.
#[derive(Clone, Debug, PartialEq)]
pub struct EncoderParams {
    /// The observation field of the frames.
    pub field: String,
    /// `[channels, H, W]` of the input.
    pub input: [usize; 3],
    /// Per stage: its convolution and its blocks' two convolutions.
    pub stages: Vec<(ConvLayer, Vec<(ConvLayer, ConvLayer)>)>,
    /// Weights `[out][in]` and biases.
    pub linear: (Vec<f32>, Vec<f32>),
}

/// The encoder's shape, stored in a policy's header.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderHeader {
    pub field: String,
    pub input: [usize; 3],
    pub channels: Vec<usize>,
    pub blocks: Vec<usize>,
    pub features: usize,
}

/// Why an encoder's shape or parameters are refused.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
#[non_exhaustive]
pub enum EncoderError {
    #[error("encoder input {0:?} is empty or too large (channels at most 64, sides at most 4096)")]
    Input([usize; 3]),
    #[error("encoder: {channels} stages of channels, {blocks} of blocks")]
    Stages { channels: usize, blocks: usize },
    #[error("encoder: channels {channels:?} must be in 1..=1024, blocks {blocks:?} at most 64")]
    StageSize { channels: Vec<usize>, blocks: Vec<usize> },
    #[error(
        "encoder: the linear layer ({inputs} inputs, {features} features) is empty or too large"
    )]
    Linear { inputs: usize, features: usize },
    #[error("encoder parameters do not match its shape: sizes {given:?}, expected {expected:?}")]
    Params { expected: Vec<usize>, given: Vec<usize> },
    #[error("a stage's convolution takes {takes} channels, gets {gets}")]
    Chain { takes: usize, gets: usize },
    #[error("a residual block must keep its stage's {channels} channels")]
    Block { channels: usize },
}

/// `⌈n/2⌉`: the size after a 3×3 pool with stride 2 and padding 1.
pub fn pooled(n: usize) -> usize {
    (n + 2 - 3) / 2 + 1
}

impl EncoderHeader {
    pub fn check(&self) -> Result<(), EncoderError> {
        let [c, h, w] = self.input;
        if c == 0 || h == 0 || w == 0 || h > 4096 || w > 4096 || c > 64 {
            return Err(EncoderError::Input(self.input));
        }
        if self.channels.is_empty() || self.channels.len() != self.blocks.len() {
            return Err(EncoderError::Stages {
                channels: self.channels.len(),
                blocks: self.blocks.len(),
            });
        }
        if self.channels.iter().any(|&c| c == 0 || c > 1024) || self.blocks.iter().any(|&b| b > 64)
        {
            return Err(EncoderError::StageSize {
                channels: self.channels.clone(),
                blocks: self.blocks.clone(),
            });
        }
        if self.features == 0 || self.flat().saturating_mul(self.features) > 1 << 26 {
            return Err(EncoderError::Linear { inputs: self.flat(), features: self.features });
        }
        Ok(())
    }

    /// Values into the linear layer.
    pub fn flat(&self) -> usize {
        let (mut h, mut w) = (self.input[1], self.input[2]);
        for _ in &self.channels {
            (h, w) = (pooled(h), pooled(w));
        }
        self.channels.last().copied().unwrap_or(0) * h * w
    }

    /// The size of every parameter vector, in storage order.
    pub fn param_sizes(&self) -> Vec<usize> {
        let mut out = Vec::new();
        let mut cin = self.input[0];
        for (&c, &b) in self.channels.iter().zip(&self.blocks) {
            out.extend([c * cin * 9, c]);
            for _ in 0..2 * b {
                out.extend([c * c * 9, c]);
            }
            cin = c;
        }
        out.extend([self.features * self.flat(), self.features]);
        out
    }
}

/// An encoder ready to run: header, parameters and scratch buffers.
#[derive(Clone, Debug)]
pub struct Encoder {
    pub header: EncoderHeader,
    params: Vec<Vec<f32>>,
    bufs: [Vec<f32>; 3],
}

impl Encoder {
    /// From a header and its parameters (sizes as `param_sizes`).
    pub fn new(header: EncoderHeader, params: Vec<Vec<f32>>) -> Result<Encoder, EncoderError> {
        header.check()?;
        let sizes = header.param_sizes();
        if params.len() != sizes.len() || params.iter().zip(&sizes).any(|(p, &n)| p.len() != n) {
            return Err(EncoderError::Params {
                expected: sizes,
                given: params.iter().map(Vec::len).collect(),
            });
        }
        Ok(Encoder { header, params, bufs: Default::default() })
    }

    /// From what a learner exports; checks that the layers chain.
    pub fn from_params(p: EncoderParams) -> Result<Encoder, EncoderError> {
        let channels: Vec<usize> = p.stages.iter().map(|s| s.0.outputs).collect();
        let blocks: Vec<usize> = p.stages.iter().map(|s| s.1.len()).collect();
        let features = p.linear.1.len();
        let header = EncoderHeader { field: p.field, input: p.input, channels, blocks, features };
        let mut params = Vec::new();
        let mut cin = p.input[0];
        for (conv, bs) in p.stages {
            if conv.inputs != cin {
                return Err(EncoderError::Chain { takes: conv.inputs, gets: cin });
            }
            cin = conv.outputs;
            params.extend([conv.weights, conv.biases]);
            for (a, b) in bs {
                if (a.inputs, a.outputs, b.inputs, b.outputs) != (cin, cin, cin, cin) {
                    return Err(EncoderError::Block { channels: cin });
                }
                params.extend([a.weights, a.biases, b.weights, b.biases]);
            }
        }
        params.extend([p.linear.0, p.linear.1]);
        Encoder::new(header, params)
    }

    pub fn params(&self) -> &[Vec<f32>] {
        &self.params
    }

    pub fn features(&self) -> usize {
        self.header.features
    }

    /// Encodes one frame `u8[H,W,3]` (the input must have 3 channels) and
    /// appends the features to `out`.
    pub fn forward(&mut self, frame: &[u8], out: &mut Vec<f32>) {
        let [c, mut h, mut w] = self.header.input;
        debug_assert_eq!(c, 3);
        let plane = h * w;
        let [x, t, u] = &mut self.bufs;
        x.clear();
        x.resize(3 * plane, 0.0);
        for (p, px) in frame.chunks_exact(3).take(plane).enumerate() {
            for k in 0..3 {
                x[k * plane + p] = f32::from(px[k]) * (1.0 / 255.0);
            }
        }
        let mut cin = c;
        let mut k = 0;
        for s in 0..self.header.channels.len() {
            let cout = self.header.channels[s];
            conv3x3(x, cin, h, w, &self.params[k], &self.params[k + 1], cout, t);
            k += 2;
            max_pool(t, cout, h, w, x);
            (h, w) = (pooled(h), pooled(w));
            for _ in 0..self.header.blocks[s] {
                t.clone_from(x);
                relu(t);
                conv3x3(t, cout, h, w, &self.params[k], &self.params[k + 1], cout, u);
                relu(u);
                conv3x3(u, cout, h, w, &self.params[k + 2], &self.params[k + 3], cout, t);
                k += 4;
                for (a, b) in x.iter_mut().zip(t.iter()) {
                    *a += b;
                }
            }
            cin = cout;
        }
        relu(x);
        let (lw, lb) = (&self.params[k], &self.params[k + 1]);
        let n = x.len();
        for (o, &b) in lb.iter().enumerate() {
            let s: f32 =
                lw[o * n..(o + 1) * n].iter().zip(x.iter()).map(|(a, b)| a * b).sum::<f32>() + b;
            out.push(s.max(0.0));
        }
    }
}

fn relu(v: &mut [f32]) {
    for x in v {
        *x = x.max(0.0);
    }
}

/// `y[o] = b[o] + Σ_i w[o][i] ⋆ x[i]`, 3×3, padding 1, stride 1.
#[allow(clippy::too_many_arguments)]
fn conv3x3(
    x: &[f32],
    cin: usize,
    h: usize,
    w: usize,
    weights: &[f32],
    biases: &[f32],
    cout: usize,
    y: &mut Vec<f32>,
) {
    let plane = h * w;
    y.clear();
    y.resize(cout * plane, 0.0);
    for o in 0..cout {
        let yo = &mut y[o * plane..(o + 1) * plane];
        yo.fill(biases[o]);
        for i in 0..cin {
            let xi = &x[i * plane..(i + 1) * plane];
            for ky in 0..3 {
                for kx in 0..3 {
                    let wv = weights[((o * cin + i) * 3 + ky) * 3 + kx];
                    // Output columns whose input column xx + kx − 1 is inside.
                    let (x0, x1) = (1usize.saturating_sub(kx), (w + 1 - kx).min(w));
                    for yy in 0..h {
                        let sy = yy + ky;
                        if sy == 0 || sy > h {
                            continue;
                        }
                        let row_in = &xi[(sy - 1) * w..sy * w];
                        let row_out = &mut yo[yy * w..(yy + 1) * w];
                        for (d, s) in
                            row_out[x0..x1].iter_mut().zip(&row_in[x0 + kx - 1..x1 + kx - 1])
                        {
                            *d += wv * s;
                        }
                    }
                }
            }
        }
    }
}

/// 3×3 max pool, stride 2, padding 1 (padding never wins).
fn max_pool(x: &[f32], c: usize, h: usize, w: usize, y: &mut Vec<f32>) {
    let (ho, wo) = (pooled(h), pooled(w));
    y.clear();
    y.resize(c * ho * wo, f32::NEG_INFINITY);
    for ch in 0..c {
        let xc = &x[ch * h * w..(ch + 1) * h * w];
        for oy in 0..ho {
            let (r0, r1) = ((2 * oy).saturating_sub(1), (2 * oy + 2).min(h));
            for ox in 0..wo {
                let (c0, c1) = ((2 * ox).saturating_sub(1), (2 * ox + 2).min(w));
                let mut m = f32::NEG_INFINITY;
                for r in r0..r1 {
                    for v in &xc[r * w + c0..r * w + c1] {
                        m = m.max(*v);
                    }
                }
                y[(ch * ho + oy) * wo + ox] = m;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A direct (unoptimised) 3×3 convolution to check the row version.
    fn conv_direct(
        x: &[f32],
        cin: usize,
        h: usize,
        w: usize,
        wt: &[f32],
        b: &[f32],
        cout: usize,
    ) -> Vec<f32> {
        let mut y = vec![0.0; cout * h * w];
        for o in 0..cout {
            for yy in 0..h {
                for xx in 0..w {
                    let mut s = b[o];
                    for i in 0..cin {
                        for ky in 0..3 {
                            for kx in 0..3 {
                                let (sy, sx) =
                                    (yy as isize + ky as isize - 1, xx as isize + kx as isize - 1);
                                if sy >= 0 && sx >= 0 && (sy as usize) < h && (sx as usize) < w {
                                    s += wt[((o * cin + i) * 3 + ky) * 3 + kx]
                                        * x[(i * h + sy as usize) * w + sx as usize];
                                }
                            }
                        }
                    }
                    y[(o * h + yy) * w + xx] = s;
                }
            }
        }
        y
    }

    fn values(n: usize, seed: u32) -> Vec<f32> {
        (0..n)
            .map(|k| {
                (((k as u32).wrapping_mul(2654435761).wrapping_add(seed) >> 8) % 2001) as f32
                    / 1000.0
                    - 1.0
            })
            .collect()
    }

    #[test]
    fn convolution_matches_the_direct_sum() {
        for (cin, cout, h, w) in [(3, 4, 5, 7), (2, 2, 1, 1), (1, 3, 2, 9)] {
            let x = values(cin * h * w, 1);
            let wt = values(cout * cin * 9, 2);
            let b = values(cout, 3);
            let mut y = Vec::new();
            conv3x3(&x, cin, h, w, &wt, &b, cout, &mut y);
            let want = conv_direct(&x, cin, h, w, &wt, &b, cout);
            for (a, e) in y.iter().zip(&want) {
                assert!((a - e).abs() < 1e-5, "{cin}x{h}x{w} -> {cout}: {a} vs {e}");
            }
        }
    }

    #[test]
    fn pooling_takes_each_window_maximum() {
        // 1 channel, 3×4: windows rows {0,1},{1,2} × cols {0,1},{1,2,3}.
        let x = [1.0, -5.0, 2.0, 0.5, -1.0, 3.0, -2.0, 7.0, 4.0, -3.0, 6.0, -4.0];
        let mut y = Vec::new();
        max_pool(&x, 1, 3, 4, &mut y);
        assert_eq!(y, vec![3.0, 7.0, 4.0, 7.0]);
        // All negative: the padding (−∞) never wins.
        let mut y = Vec::new();
        max_pool(&[-2.0, -3.0, -4.0, -1.0], 1, 2, 2, &mut y);
        assert_eq!(y, vec![-1.0]);
    }

    #[test]
    fn shapes_and_refusals() {
        let h = EncoderHeader {
            field: "pixels".into(),
            input: [3, 64, 64],
            channels: vec![16, 32, 32],
            blocks: vec![2, 2, 2],
            features: 256,
        };
        h.check().unwrap();
        assert_eq!(h.flat(), 32 * 8 * 8);
        let sizes = h.param_sizes();
        assert_eq!(sizes.len(), 3 * 2 + 3 * 2 * 4 + 2);
        assert_eq!(sizes[0], 16 * 3 * 9);
        assert_eq!(*sizes.last().unwrap(), 256);
        let params: Vec<Vec<f32>> = sizes.iter().map(|&n| vec![0.0; n]).collect();
        assert!(Encoder::new(h.clone(), params[1..].to_vec()).is_err());
        let mut e = Encoder::new(h.clone(), params).unwrap();
        let mut out = Vec::new();
        e.forward(&vec![128u8; 64 * 64 * 3], &mut out);
        assert_eq!(out, vec![0.0; 256], "zero weights give zero features");
        assert!(EncoderHeader { blocks: vec![2, 2], ..h.clone() }.check().is_err());
        assert!(EncoderHeader { input: [3, 0, 64], ..h }.check().is_err());
    }
}
