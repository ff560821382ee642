//! raed-policy: the portable policy format. The [`Policy`] interface actors
//! act through, the uniform random policy, the portable MLP policy (with
//! its conv encoder, [`conv`]) that a learner exports and an actor
//! evaluates in plain Rust, and Gaussian exploration noise; no MuJoCo, no
//! IPC, no burn.
//!
//! - [`obs`]: the [`Observation`] a policy reads and the [`ActionSpec`] it
//!   acts within;
//! - [`conv`]: the pixel encoder of an MLP policy;
//! - [`random`]: the seeded random stream of tasks and policies.
//!
//! Actions are `f32`, inside the task's action bounds.
#![deny(unsafe_op_in_unsafe_fn)]

pub mod conv;
pub mod obs;
pub mod random;

pub use conv::{ConvLayer, Encoder, EncoderHeader, EncoderParams};
pub use obs::{ActionSpec, Observation};
use random::Random;

/// A policy maps an observation to an action.
pub trait Policy {
    /// Writes the action for `obs` into `action` (one entry per actuator).
    /// `explore`: training (sample or add exploration noise) rather than
    /// evaluation (the deterministic action).
    fn act(&mut self, obs: &Observation, explore: bool, action: &mut [f32]);

    /// Picks up newer parameters if there are any; returns the version in
    /// use (`None`: fixed parameters).
    fn refresh(&mut self) -> Result<Option<u64>, PolicyError> {
        Ok(None)
    }
}

impl<P: Policy + ?Sized> Policy for Box<P> {
    fn act(&mut self, obs: &Observation, explore: bool, action: &mut [f32]) {
        (**self).act(obs, explore, action)
    }
    fn refresh(&mut self) -> Result<Option<u64>, PolicyError> {
        (**self).refresh()
    }
}

#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error("policy parameters: {0}")]
    Format(String),
    #[error("policy encoder: {0}")]
    Encoder(#[from] conv::EncoderError),
    #[error("policy does not fit the task: {0}")]
    Mismatch(String),
    #[error("params channel: {0}")]
    Channel(String),
}

/// Uniform in the action bounds (both finite).
pub struct RandomPolicy {
    spec: ActionSpec,
    random: Random,
}

impl RandomPolicy {
    pub fn new(spec: &ActionSpec, seed: u64) -> Result<RandomPolicy, PolicyError> {
        if spec.minimum.iter().chain(&spec.maximum).any(|b| !b.is_finite()) {
            return Err(PolicyError::Mismatch("a random policy needs finite action bounds".into()));
        }
        Ok(RandomPolicy { spec: spec.clone(), random: Random::new(seed) })
    }
}

impl Policy for RandomPolicy {
    fn act(&mut self, _obs: &Observation, _explore: bool, action: &mut [f32]) {
        for (i, a) in action.iter_mut().enumerate() {
            *a = self.random.uniform(self.spec.minimum[i], self.spec.maximum[i]) as f32;
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Activation {
    Linear,
    Relu,
    Elu,
    Tanh,
}

/// How the last layer's outputs become an action.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Head {
    /// `A` outputs, clipped to the bounds.
    Clip,
    /// `A` outputs through tanh, scaled to the bounds.
    Tanh,
    /// `2A` outputs: mean and log standard deviation (clamped to
    /// [-20, 2]) of a Gaussian squashed by tanh (SAC's policy): training
    /// samples, evaluation takes tanh(mean); scaled to the bounds.
    TanhGaussian,
    /// `K + 2·K·A` outputs: a mixture of `K` Gaussians in the normalised
    /// action range (CRR's and BC's policy): logits `[K]`, means `[K·A]`
    /// through tanh and scales `[K·A]` through softplus (plus 1e-4),
    /// component-major. Training samples a component by its weight, then
    /// the Gaussian (clipped to [-1, 1]); evaluation takes the mean of the
    /// most likely component; scaled to the bounds.
    Mixture { components: usize },
}

impl Head {
    /// Outputs of the last layer for `a` actions.
    pub fn outputs(self, a: usize) -> usize {
        match self {
            Head::Clip | Head::Tanh => a,
            Head::TanhGaussian => 2 * a,
            Head::Mixture { components: k } => k + 2 * k * a,
        }
    }
}

#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
struct MlpHeader {
    /// A pixel encoder whose features come first in the input (absent in
    /// state policies; its parameters precede the MLP's).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    encoder: Option<EncoderHeader>,
    /// Observation fields concatenated (in this order) as the input.
    fields: Vec<String>,
    /// `(inputs, outputs, activation)` per layer.
    layers: Vec<(usize, usize, Activation)>,
    head: Head,
}

const MLP_MAGIC: &[u8; 8] = b"RAEDMLP1";

/// A multilayer perceptron over the concatenated state fields: weights
/// row-major `[out][in]`, then biases, per layer; optionally over a pixel
/// encoder's features too ([`MlpPolicy::with_encoder`]).
#[derive(Clone, Debug)]
pub struct MlpPolicy {
    header: MlpHeader,
    encoder: Option<Encoder>,
    params: Vec<Vec<f32>>,
    min: Vec<f32>,
    max: Vec<f32>,
    scratch: [Vec<f32>; 2],
    random: Random,
}

impl MlpPolicy {
    /// A policy of the given layers: `(weights [out·in], biases [out],
    /// activation)`; the inputs of the first layer are the listed fields.
    pub fn new(
        fields: &[&str],
        layers: Vec<(Vec<f32>, Vec<f32>, Activation)>,
        head: Head,
    ) -> Result<MlpPolicy, PolicyError> {
        MlpPolicy::with_encoder(None, fields, layers, head)
    }

    /// As [`MlpPolicy::new`], with a pixel encoder in front: the first
    /// layer's inputs are its features, then the fields (none for a
    /// pixels-only policy). Actors feed it one frame (its input must have
    /// 3 channels).
    pub fn with_encoder(
        encoder: Option<EncoderParams>,
        fields: &[&str],
        layers: Vec<(Vec<f32>, Vec<f32>, Activation)>,
        head: Head,
    ) -> Result<MlpPolicy, PolicyError> {
        let mut shapes = Vec::new();
        let mut params = Vec::new();
        for (w, b, act) in layers {
            if b.is_empty() || w.len() % b.len() != 0 {
                return Err(PolicyError::Format(format!(
                    "layer of {} weights and {} biases",
                    w.len(),
                    b.len()
                )));
            }
            shapes.push((w.len() / b.len(), b.len(), act));
            params.push(w);
            params.push(b);
        }
        let encoder = encoder.map(Encoder::from_params).transpose()?;
        let header = MlpHeader {
            encoder: encoder.as_ref().map(|e| e.header.clone()),
            fields: fields.iter().map(|s| s.to_string()).collect(),
            layers: shapes,
            head,
        };
        check_header(&header)?;
        Ok(MlpPolicy {
            header,
            encoder,
            params,
            min: Vec::new(),
            max: Vec::new(),
            scratch: Default::default(),
            random: Random::new(0),
        })
    }

    /// The pixel encoder in front, if any.
    pub fn encoder(&self) -> Option<&Encoder> {
        self.encoder.as_ref()
    }

    /// A linear policy `clip(W·x + b)`.
    pub fn linear(fields: &[&str], w: Vec<f32>, b: Vec<f32>) -> Result<MlpPolicy, PolicyError> {
        MlpPolicy::new(fields, vec![(w, b, Activation::Linear)], Head::Clip)
    }

    pub fn encode(&self) -> Vec<u8> {
        let header = serde_json::to_vec(&self.header).expect("header serialises");
        let enc = self.encoder.as_ref().map_or(&[][..], |e| e.params());
        let mut out = Vec::with_capacity(
            12 + header.len() + 4 * enc.iter().chain(&self.params).map(Vec::len).sum::<usize>(),
        );
        out.extend_from_slice(MLP_MAGIC);
        out.extend_from_slice(&(header.len() as u32).to_le_bytes());
        out.extend_from_slice(&header);
        for p in enc.iter().chain(&self.params) {
            for x in p {
                out.extend_from_slice(&x.to_le_bytes());
            }
        }
        out
    }

    pub fn decode(bytes: &[u8]) -> Result<MlpPolicy, PolicyError> {
        let bad = |m: &str| PolicyError::Format(m.to_string());
        if bytes.len() < 12 || &bytes[..8] != MLP_MAGIC {
            return Err(bad("not an MLP policy (magic RAEDMLP1 missing)"));
        }
        let hlen = u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes")) as usize;
        let body = &bytes[12..];
        if hlen > body.len() {
            return Err(bad("header runs past the end"));
        }
        let header: MlpHeader = serde_json::from_slice(&body[..hlen])
            .map_err(|e| PolicyError::Format(format!("header: {e}")))?;
        check_header(&header)?;
        let mut rest = &body[hlen..];
        let mut params = Vec::new();
        let enc_sizes = header.encoder.as_ref().map(EncoderHeader::param_sizes).unwrap_or_default();
        let mlp_sizes = header.layers.iter().flat_map(|&(i, o, _)| [i * o, o]);
        for n in enc_sizes.iter().copied().chain(mlp_sizes) {
            if rest.len() < 4 * n {
                return Err(bad("parameters are truncated"));
            }
            let v: Vec<f32> = rest[..4 * n]
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
                .collect();
            if v.iter().any(|x| !x.is_finite()) {
                return Err(bad("a parameter is not finite"));
            }
            params.push(v);
            rest = &rest[4 * n..];
        }
        if !rest.is_empty() {
            return Err(PolicyError::Format(format!("{} bytes after the parameters", rest.len())));
        }
        let encoder = match &header.encoder {
            Some(h) => {
                let p: Vec<Vec<f32>> = params.drain(..enc_sizes.len()).collect();
                Some(Encoder::new(h.clone(), p)?)
            }
            None => None,
        };
        Ok(MlpPolicy {
            header,
            encoder,
            params,
            min: Vec::new(),
            max: Vec::new(),
            scratch: Default::default(),
            random: Random::new(0),
        })
    }

    /// Binds the policy to a task: its fields must exist with the input
    /// sizes, its outputs must match the actions; `seed` drives sampling.
    pub fn bind(
        mut self,
        obs: &Observation,
        spec: &ActionSpec,
        seed: u64,
    ) -> Result<MlpPolicy, PolicyError> {
        let mut inputs = 0;
        if let Some(e) = &self.header.encoder {
            let [c, h, w] = e.input;
            if c != 3 {
                return Err(PolicyError::Mismatch(format!(
                    "the encoder takes {c} channels; actors feed it one RGB frame (3)"
                )));
            }
            match obs.pixels.as_ref().map(Vec::len) {
                Some(n) if n == h * w * 3 => {}
                Some(n) => {
                    return Err(PolicyError::Mismatch(format!(
                        "frames of {n} bytes, the encoder takes {h}x{w}x3"
                    )))
                }
                None => {
                    return Err(PolicyError::Mismatch(
                        "the policy reads pixels; the task renders none".into(),
                    ))
                }
            }
            inputs += e.features;
        }
        for f in &self.header.fields {
            inputs += obs
                .get(f)
                .ok_or_else(|| PolicyError::Mismatch(format!("the task has no field {f:?}")))?
                .len();
        }
        let (first_in, _, _) = self.header.layers[0];
        if inputs != first_in {
            return Err(PolicyError::Mismatch(format!(
                "fields {:?} hold {inputs} values, the first layer takes {first_in}",
                self.header.fields
            )));
        }
        let out = self.header.layers.last().expect("layers").1;
        let want = self.header.head.outputs(spec.len());
        if out != want {
            return Err(PolicyError::Mismatch(format!(
                "the last layer gives {out} outputs, the head needs {want}"
            )));
        }
        if self.header.head != Head::Clip
            && spec.minimum.iter().chain(&spec.maximum).any(|b| !b.is_finite())
        {
            return Err(PolicyError::Mismatch("a tanh head needs finite action bounds".into()));
        }
        self.min = spec.minimum.iter().map(|&x| x as f32).collect();
        self.max = spec.maximum.iter().map(|&x| x as f32).collect();
        self.random = Random::new(seed);
        Ok(self)
    }

    /// The network's raw outputs for an input vector.
    pub fn forward(&mut self, x: &[f32]) -> &[f32] {
        let [a, b] = &mut self.scratch;
        a.clear();
        a.extend_from_slice(x);
        for (l, &(ni, no, act)) in self.header.layers.iter().enumerate() {
            let (w, bias) = (&self.params[2 * l], &self.params[2 * l + 1]);
            b.clear();
            for o in 0..no {
                let row = &w[o * ni..(o + 1) * ni];
                let mut s = bias[o];
                for (wi, xi) in row.iter().zip(a.iter()) {
                    s += wi * xi;
                }
                b.push(match act {
                    Activation::Linear => s,
                    Activation::Relu => s.max(0.0),
                    Activation::Elu => {
                        if s > 0.0 {
                            s
                        } else {
                            s.exp_m1()
                        }
                    }
                    Activation::Tanh => s.tanh(),
                });
            }
            std::mem::swap(a, b);
        }
        a
    }
}

fn check_header(h: &MlpHeader) -> Result<(), PolicyError> {
    if (h.fields.is_empty() && h.encoder.is_none()) || h.layers.is_empty() {
        return Err(PolicyError::Format(
            "an MLP needs input fields or an encoder, and at least one layer".into(),
        ));
    }
    if let Some(e) = &h.encoder {
        e.check()?;
    }
    for w in h.layers.windows(2) {
        if w[0].1 != w[1].0 {
            return Err(PolicyError::Format(format!(
                "a layer of {} outputs feeds one of {} inputs",
                w[0].1, w[1].0
            )));
        }
    }
    if h.layers.iter().any(|&(i, o, _)| i == 0 || o == 0 || i.saturating_mul(o) > 1 << 26) {
        return Err(PolicyError::Format("a layer is empty or too large".into()));
    }
    Ok(())
}

impl Policy for MlpPolicy {
    fn act(&mut self, obs: &Observation, explore: bool, action: &mut [f32]) {
        let mut x = Vec::with_capacity(self.header.layers[0].0);
        if let Some(e) = self.encoder.as_mut() {
            match &obs.pixels {
                Some(frame) => e.forward(frame, &mut x),
                // `bind` saw the frames; a step without one reads zeros.
                None => x.resize(e.features(), 0.0),
            }
        }
        for f in &self.header.fields {
            x.extend(obs.get(f).unwrap_or(&[]).iter().map(|&v| v as f32));
        }
        let head = self.header.head;
        let n = action.len();
        let y = self.forward(&x).to_vec();
        if let Head::Mixture { components: k } = head {
            // The component: sampled by weight, or the most likely.
            let logits = &y[..k];
            let top = logits.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
            let c = if explore {
                let w: Vec<f64> = logits.iter().map(|&l| f64::from(l - top).exp()).collect();
                let mut u = self.random.rand() * w.iter().sum::<f64>();
                w.iter()
                    .position(|&x| {
                        u -= x;
                        u < 0.0
                    })
                    .unwrap_or(k - 1)
            } else {
                logits.iter().position(|&l| l == top).unwrap_or(0)
            };
            for i in 0..n {
                let (lo, hi) = (self.min[i], self.max[i]);
                let mut u = y[k + c * n + i].tanh();
                if explore {
                    let raw = y[k + k * n + c * n + i];
                    let scale = if raw > 20.0 { raw } else { raw.exp().ln_1p() } + 1e-4;
                    u = (u + scale * self.random.randn() as f32).clamp(-1.0, 1.0);
                }
                action[i] = lo + (u + 1.0) * 0.5 * (hi - lo);
            }
            return;
        }
        for i in 0..n {
            let (lo, hi) = (self.min[i], self.max[i]);
            action[i] = match head {
                Head::Clip => y[i].clamp(lo, hi),
                Head::Tanh => lo + (y[i].tanh() + 1.0) * 0.5 * (hi - lo),
                Head::TanhGaussian => {
                    let u = if explore {
                        let std = y[n + i].clamp(-20.0, 2.0).exp();
                        y[i] + std * self.random.randn() as f32
                    } else {
                        y[i]
                    };
                    lo + (u.tanh() + 1.0) * 0.5 * (hi - lo)
                }
                Head::Mixture { .. } => unreachable!("handled above"),
            };
        }
    }
}

/// Adds Gaussian noise of standard deviation `sigma` (per unit of the
/// half-range of each action) when exploring, then clips to the bounds.
pub struct Noisy<P> {
    pub inner: P,
    sigma: f64,
    spec: ActionSpec,
    random: Random,
}

impl<P: Policy> Noisy<P> {
    pub fn new(inner: P, sigma: f64, spec: &ActionSpec, seed: u64) -> Noisy<P> {
        Noisy { inner, sigma, spec: spec.clone(), random: Random::new(seed) }
    }
}

impl<P: Policy> Policy for Noisy<P> {
    fn act(&mut self, obs: &Observation, explore: bool, action: &mut [f32]) {
        self.inner.act(obs, explore, action);
        if explore && self.sigma > 0.0 {
            for (i, a) in action.iter_mut().enumerate() {
                let (lo, hi) = (self.spec.minimum[i], self.spec.maximum[i]);
                let half = if lo.is_finite() && hi.is_finite() { 0.5 * (hi - lo) } else { 1.0 };
                *a = (*a as f64 + self.sigma * half * self.random.randn()).clamp(lo, hi) as f32;
            }
        }
    }

    fn refresh(&mut self) -> Result<Option<u64>, PolicyError> {
        self.inner.refresh()
    }
}

/// Turns a published parameter blob into a policy for this task.
pub type Decoder =
    dyn Fn(&[u8], &Observation, &ActionSpec, u64) -> Result<Box<dyn Policy>, PolicyError>;

/// The decoder of the formats this crate knows (the portable MLP).
/// The fuzz target of the policy decoder (`fuzz/`, and the corpus replay
/// in `actors/tests/policy_corpus.rs`): any bytes decode or are refused,
/// a policy that decodes encodes to the same bytes' policy again, and it
/// runs forward.
#[doc(hidden)]
pub fn fuzz_decode(data: &[u8]) {
    let Ok(mut p) = MlpPolicy::decode(data) else { return };
    let again =
        MlpPolicy::decode(&p.encode()).expect("a decoded policy encodes to bytes that decode");
    assert_eq!(again.encode(), p.encode(), "a policy changed on its way through bytes");
    if p.encoder().is_none() {
        let _ = p.forward(&[0.25; 64]);
    }
}

pub fn decode_builtin(
    blob: &[u8],
    obs: &Observation,
    spec: &ActionSpec,
    seed: u64,
) -> Result<Box<dyn Policy>, PolicyError> {
    Ok(Box::new(MlpPolicy::decode(blob)?.bind(obs, spec, seed)?))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn obs() -> Observation {
        let mut o = Observation::default();
        o.vector("position", &[0.5, -1.0]);
        o.scalar("speed", 2.0);
        o
    }

    fn spec() -> ActionSpec {
        ActionSpec { minimum: vec![-1.0, -2.0], maximum: vec![1.0, 2.0] }
    }

    #[test]
    fn linear_policy_computes_clipped_affine_actions() {
        // a0 = 0.5·1 + (-1)·0 + 2·0.1 + 0 = 0.7; a1 = clip(0.5·0 + (-1)·3 + 0 + 0.5) = -2 (clipped from -2.5)
        let w = vec![1.0, 0.0, 0.1, 0.0, 3.0, 0.0];
        let p = MlpPolicy::linear(&["position", "speed"], w, vec![0.0, 0.5]).unwrap();
        let mut p = p.bind(&obs(), &spec(), 0).unwrap();
        let mut a = [0.0f32; 2];
        p.act(&obs(), false, &mut a);
        assert!((a[0] - 0.7).abs() < 1e-6 && a[1] == -2.0, "{a:?}");
    }

    #[test]
    fn mixture_head_samples_components_by_weight_and_evaluates_the_top_one() {
        // Zero weights: the outputs are the biases. Three well-separated
        // components over two actions: weights softmax(logits), means
        // tanh(raw), scales softplus(-6) + 1e-4 ≈ 0.0026 (normalised units).
        let logits = [0.0f32, 1.0, -0.5];
        let raw_means = [-1.0f32, -1.0, 0.0, 0.5, 1.0, 1.2];
        let bias: Vec<f32> =
            logits.iter().chain(&raw_means).copied().chain(std::iter::repeat_n(-6.0, 6)).collect();
        let p = MlpPolicy::new(
            &["position", "speed"],
            vec![(vec![0.0; 3 * bias.len()], bias, Activation::Linear)],
            Head::Mixture { components: 3 },
        )
        .unwrap();
        let p = MlpPolicy::decode(&p.encode()).unwrap();
        let mut p = p.bind(&obs(), &spec(), 5).unwrap();
        let scale = |i: usize, u: f32| {
            (spec().minimum[i]
                + (f64::from(u) + 1.0) * 0.5 * (spec().maximum[i] - spec().minimum[i]))
                as f32
        };
        let mean =
            |c: usize| [scale(0, raw_means[2 * c].tanh()), scale(1, raw_means[2 * c + 1].tanh())];
        let mut a = [0.0f32; 2];
        p.act(&obs(), false, &mut a);
        assert!(
            (a[0] - mean(1)[0]).abs() < 1e-6 && (a[1] - mean(1)[1]).abs() < 1e-6,
            "evaluation: the most likely component's mean, {a:?}"
        );
        let z: f32 = logits.iter().map(|l| l.exp()).sum();
        let n = 30_000;
        let mut counts = [0usize; 3];
        for _ in 0..n {
            p.act(&obs(), true, &mut a);
            let c = (0..3).min_by(|&i, &j| {
                let d = |c: usize| (a[0] - mean(c)[0]).abs() + (a[1] - mean(c)[1]).abs();
                d(i).total_cmp(&d(j))
            });
            let c = c.unwrap();
            assert!(
                (a[0] - mean(c)[0]).abs() < 0.05 && (a[1] - mean(c)[1]).abs() < 0.05,
                "a draw far from every component: {a:?}"
            );
            counts[c] += 1;
        }
        for c in 0..3 {
            let (share, w) = (counts[c] as f64 / n as f64, f64::from(logits[c].exp() / z));
            // 5 standard errors of a binomial share.
            assert!(
                (share - w).abs() < 5.0 * (w * (1.0 - w) / n as f64).sqrt(),
                "component {c}: weight {w:.4}, drawn {share:.4}"
            );
        }
        // The last layer must give K + 2·K·A outputs.
        let short = MlpPolicy::new(
            &["position", "speed"],
            vec![(vec![0.0; 3 * 14], vec![0.0; 14], Activation::Linear)],
            Head::Mixture { components: 3 },
        )
        .unwrap();
        assert!(short.bind(&obs(), &spec(), 0).is_err());
    }

    #[test]
    fn blobs_round_trip_and_bad_blobs_are_refused() {
        let layers = vec![
            ((0..12).map(|i| i as f32 * 0.1).collect(), vec![0.1; 4], Activation::Relu),
            (vec![0.2; 16], vec![0.0; 4], Activation::Linear),
        ];
        let p = MlpPolicy::new(&["position", "speed"], layers, Head::TanhGaussian).unwrap();
        let blob = p.encode();
        let q = MlpPolicy::decode(&blob).unwrap();
        assert_eq!(q.encode(), blob);
        let mut q = q.bind(&obs(), &spec(), 3).unwrap();
        let (mut a, mut b) = ([0.0f32; 2], [0.0f32; 2]);
        q.act(&obs(), false, &mut a);
        q.act(&obs(), false, &mut b);
        assert_eq!(a, b, "evaluation is deterministic");
        q.act(&obs(), true, &mut b);
        assert_ne!(a, b, "training samples");
        assert!(b[0].abs() <= 1.0 && b[1].abs() <= 2.0);

        assert!(MlpPolicy::decode(&blob[..blob.len() - 1]).is_err());
        assert!(MlpPolicy::decode(b"RAEDMLP1\xff\xff\xff\xff").is_err());
        assert!(MlpPolicy::decode(b"nonsense").is_err());
        let mut nan = blob.clone();
        let n = nan.len();
        nan[n - 4..].copy_from_slice(&f32::NAN.to_le_bytes());
        assert!(MlpPolicy::decode(&nan).is_err());
        // Wrong task: a field it lacks, or the wrong number of actions.
        let mut other = Observation::default();
        other.vector("position", &[0.0, 0.0]);
        assert!(MlpPolicy::decode(&blob).unwrap().bind(&other, &spec(), 0).is_err());
        let one = ActionSpec { minimum: vec![-1.0], maximum: vec![1.0] };
        assert!(MlpPolicy::decode(&blob).unwrap().bind(&obs(), &one, 0).is_err());
    }

    #[test]
    fn pixel_blobs_round_trip_and_damaged_ones_are_refused() {
        let h = EncoderHeader {
            field: "pixels".into(),
            input: [3, 6, 5],
            channels: vec![2],
            blocks: vec![1],
            features: 3,
        };
        let sizes = h.param_sizes();
        let mut k = 0;
        let mut next = |n: usize| -> Vec<f32> {
            (0..n)
                .map(|_| {
                    k += 1;
                    ((k * 37) % 19) as f32 / 19.0 - 0.5
                })
                .collect()
        };
        let p: Vec<Vec<f32>> = sizes.iter().map(|&n| next(n)).collect();
        let conv = |w: &Vec<f32>, b: &Vec<f32>, i: usize| ConvLayer {
            inputs: i,
            outputs: b.len(),
            weights: w.clone(),
            biases: b.clone(),
        };
        let params = EncoderParams {
            field: "pixels".into(),
            input: [3, 6, 5],
            stages: vec![(
                conv(&p[0], &p[1], 3),
                vec![(conv(&p[2], &p[3], 2), conv(&p[4], &p[5], 2))],
            )],
            linear: (p[6].clone(), p[7].clone()),
        };
        // Encoder features (3) then the 2 `position` values into 2 actions.
        let layers = vec![(next(10), next(2), Activation::Linear)];
        let policy =
            MlpPolicy::with_encoder(Some(params), &["position"], layers, Head::Tanh).unwrap();
        let blob = policy.encode();
        let q = MlpPolicy::decode(&blob).unwrap();
        assert_eq!(q.encode(), blob);
        assert_eq!(q.encoder().unwrap().params(), &p[..]);
        let mut o = Observation::default();
        o.vector("position", &[0.3, -0.1]);
        o.pixels = Some((0..90).map(|i| (i * 7 % 256) as u8).collect());
        let mut q = q.bind(&o, &spec(), 0).unwrap();
        let mut a = [0.0f32; 2];
        q.act(&o, false, &mut a);
        assert!(a.iter().all(|x| x.is_finite()));
        o.pixels = Some(vec![255; 90]);
        let mut b = [0.0f32; 2];
        q.act(&o, false, &mut b);
        assert_ne!(a, b, "the frame moves the action");
        for cut in [1, 4 * 8, blob.len() / 2] {
            assert!(MlpPolicy::decode(&blob[..blob.len() - cut]).is_err(), "cut {cut}");
        }
        // A header whose encoder shape does not match its parameters.
        let key = b"\"features\":3";
        let at =
            blob.windows(key.len()).position(|w| w == key).expect("the header names the features");
        let mut bad = blob.clone();
        bad[at + key.len() - 1] = b'4';
        assert!(MlpPolicy::decode(&bad).is_err());
        // Frames of another size, or none.
        o.pixels = Some(vec![0; 89]);
        assert!(MlpPolicy::decode(&blob).unwrap().bind(&o, &spec(), 0).is_err());
    }

    #[test]
    fn noise_explores_within_bounds_and_not_in_evaluation() {
        let w = vec![0.0; 6];
        let p = MlpPolicy::linear(&["position", "speed"], w, vec![0.9, 0.0])
            .unwrap()
            .bind(&obs(), &spec(), 0)
            .unwrap();
        let mut n = Noisy::new(p, 0.5, &spec(), 1);
        let mut a = [0.0f32; 2];
        n.act(&obs(), false, &mut a);
        assert_eq!(a, [0.9, 0.0]);
        let mut moved = 0;
        for _ in 0..100 {
            n.act(&obs(), true, &mut a);
            assert!(a[0].abs() <= 1.0 && a[1].abs() <= 2.0);
            moved += (a[1] != 0.0) as usize;
        }
        assert_eq!(moved, 100);
    }
}
