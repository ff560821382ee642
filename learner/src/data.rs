//! From raed's N-step batches to burn tensors.
//!
//! A batch (`raed_client::batch::Batch`, read in place from the daemon's
//! shared memory) holds per item `obs/<field>`, `next_obs/<field>` (the
//! bootstrap observation), `action`, `reward` (the N-step return
//! Σ γ^k Π d r_k), `discount` (γ^n Π d: 0 when the window reached a
//! terminal step) and `source` (0 online, k+1 offline archive k). The state
//! fields are concatenated in schema order into one `f32` vector; a pixel
//! field `u8[(frames,) H, W, 3]` becomes `f32[3·frames, H, W]` scaled to
//! [0, 1] on this side. Actions are rescaled from the task's bounds to
//! [-1, 1], the range the policies work in.

use burn::tensor::{Device, Tensor, TensorData};
use raed_client::batch::Batch;
use raed_client::schema::{DType, Schema};

#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("batch: {0}")]
    Batch(String),
    #[error("schema: {0}")]
    Schema(String),
}

/// Which parts of a step the networks see.
#[derive(Clone, Debug, PartialEq)]
pub struct Features {
    /// State fields (`f32`) and their sizes, concatenated in this order.
    pub state: Vec<(String, usize)>,
    /// A pixel field: name and `[frames, H, W]` (3 channels each).
    pub pixels: Option<(String, [usize; 3])>,
    pub action_dim: usize,
    /// Action bounds (finite), to map actions to and from [-1, 1].
    pub action_min: Vec<f32>,
    pub action_max: Vec<f32>,
}

impl Features {
    /// Every `f32` observation field as state; `pixels` names a `u8[H,W,3]`
    /// field (with `frames` stacked by the sampler) or none.
    pub fn new(
        schema: &Schema,
        pixels: Option<(&str, usize)>,
        action_min: &[f64],
        action_max: &[f64],
    ) -> Result<Features, DataError> {
        let mut state = Vec::new();
        let mut pix = None;
        for f in &schema.observations {
            if Some(f.name.as_str()) == pixels.map(|p| p.0) {
                if f.dtype != DType::U8 || f.shape.len() != 3 || f.shape[2] != 3 {
                    return Err(DataError::Schema(format!("pixel field {} must be u8[H,W,3], is {f}", f.name)));
                }
                pix = Some((f.name.clone(), [pixels.expect("named").1.max(1), f.shape[0], f.shape[1]]));
            } else if f.dtype == DType::F32 {
                state.push((f.name.clone(), f.elements()));
            } else {
                return Err(DataError::Schema(format!("field {f}: state fields must be f32")));
            }
        }
        if let Some((name, _)) = pixels {
            if pix.is_none() {
                return Err(DataError::Schema(format!("no pixel field {name:?}")));
            }
        }
        let action_dim = schema.action.elements();
        if schema.action.dtype != DType::F32 {
            return Err(DataError::Schema("actions must be f32".into()));
        }
        if action_min.len() != action_dim || action_max.len() != action_dim {
            return Err(DataError::Schema(format!("{} action bounds for {action_dim} actions", action_min.len())));
        }
        if action_min.iter().zip(action_max).any(|(lo, hi)| !(lo.is_finite() && hi.is_finite() && lo < hi)) {
            return Err(DataError::Schema("action bounds must be finite with min < max".into()));
        }
        Ok(Features {
            state,
            pixels: pix,
            action_dim,
            action_min: action_min.iter().map(|&x| x as f32).collect(),
            action_max: action_max.iter().map(|&x| x as f32).collect(),
        })
    }

    /// The name of the pixel field, if any.
    pub fn pixel_field(&self) -> Option<&str> {
        self.pixels.as_ref().map(|p| p.0.as_str())
    }

    /// `[3·frames, H, W]`: the encoder's input, when there are pixels.
    pub fn pixel_input(&self) -> Option<[usize; 3]> {
        self.pixels.as_ref().map(|(_, [k, h, w])| [3 * k, *h, *w])
    }

    pub fn state_dim(&self) -> usize {
        self.state.iter().map(|s| s.1).sum()
    }

    pub fn state_names(&self) -> Vec<&str> {
        self.state.iter().map(|s| s.0.as_str()).collect()
    }

    /// `a ∈ [min, max]` → `[-1, 1]`.
    pub fn normalize_action(&self, i: usize, a: f32) -> f32 {
        let (lo, hi) = (self.action_min[i], self.action_max[i]);
        (2.0 * (a - lo) / (hi - lo) - 1.0).clamp(-1.0, 1.0)
    }

    /// `[-1, 1]` → `[min, max]`.
    pub fn denormalize_action(&self, i: usize, u: f32) -> f32 {
        let (lo, hi) = (self.action_min[i], self.action_max[i]);
        lo + (u.clamp(-1.0, 1.0) + 1.0) * 0.5 * (hi - lo)
    }
}

/// One batch as tensors on the training device.
#[derive(Clone, Debug)]
pub struct TrainBatch {
    pub obs: Tensor<2>,
    pub next_obs: Tensor<2>,
    /// `[B, 3·frames, H, W]` in [0, 1].
    pub pixels: Option<Tensor<4>>,
    pub next_pixels: Option<Tensor<4>>,
    /// In [-1, 1].
    pub action: Tensor<2>,
    pub reward: Tensor<1>,
    pub discount: Tensor<1>,
    pub size: usize,
    /// Items from offline archives (source > 0).
    pub offline_items: usize,
}

/// Host-side arrays of a batch (what `TrainBatch` is built from; also how
/// tests make batches by hand).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct HostBatch {
    pub size: usize,
    pub obs: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub pixels: Vec<f32>,
    pub next_pixels: Vec<f32>,
    pub action: Vec<f32>,
    pub reward: Vec<f32>,
    pub discount: Vec<f32>,
    pub offline_items: usize,
}

fn f32s(batch: &Batch, name: &str) -> Result<Vec<f32>, DataError> {
    let (v, _) = batch.array::<f32>(name).map_err(|e| DataError::Batch(e.to_string()))?;
    Ok(v.to_vec())
}

/// `u8[B, (k,) H, W, 3]` → `f32[B, 3k, H, W] / 255`.
fn frames_chw(bytes: &[u8], b: usize, [k, h, w]: [usize; 3], out: &mut Vec<f32>) {
    out.clear();
    out.resize(b * 3 * k * h * w, 0.0);
    let plane = h * w;
    for i in 0..b {
        for f in 0..k {
            let src = &bytes[(i * k + f) * plane * 3..(i * k + f + 1) * plane * 3];
            let dst = &mut out[(i * k + f) * 3 * plane..(i * k + f + 1) * 3 * plane];
            for (p, px) in src.chunks_exact(3).enumerate() {
                dst[p] = px[0] as f32 * (1.0 / 255.0);
                dst[plane + p] = px[1] as f32 * (1.0 / 255.0);
                dst[2 * plane + p] = px[2] as f32 * (1.0 / 255.0);
            }
        }
    }
}

impl HostBatch {
    /// Reads a sampled batch (N-step items).
    pub fn from_batch(batch: &Batch, f: &Features) -> Result<HostBatch, DataError> {
        let b = batch.layout().batch_size;
        let d = f.state_dim();
        let mut h = HostBatch { size: b, ..Default::default() };
        for (prefix, out) in [("obs", &mut h.obs), ("next_obs", &mut h.next_obs)] {
            out.resize(b * d, 0.0);
            let mut off = 0;
            for (name, n) in &f.state {
                let v = f32s(batch, &format!("{prefix}/{name}"))?;
                if v.len() != b * n {
                    return Err(DataError::Batch(format!("{prefix}/{name}: {} values, expected {}", v.len(), b * n)));
                }
                for i in 0..b {
                    out[i * d + off..i * d + off + n].copy_from_slice(&v[i * n..(i + 1) * n]);
                }
                off += n;
            }
        }
        if let Some((name, shape)) = &f.pixels {
            for (prefix, out) in [("obs", &mut h.pixels), ("next_obs", &mut h.next_pixels)] {
                let bytes = batch.bytes(&format!("{prefix}/{name}")).map_err(|e| DataError::Batch(e.to_string()))?;
                if bytes.len() != b * shape.iter().product::<usize>() * 3 {
                    return Err(DataError::Batch(format!("{prefix}/{name}: {} bytes, expected frames {shape:?}", bytes.len())));
                }
                frames_chw(bytes, b, *shape, out);
            }
        }
        let a = f32s(batch, "action")?;
        if a.len() != b * f.action_dim {
            return Err(DataError::Batch("action size".into()));
        }
        h.action = a.iter().enumerate().map(|(k, &x)| f.normalize_action(k % f.action_dim, x)).collect();
        h.reward = f32s(batch, "reward")?;
        if h.reward.len() != b {
            return Err(DataError::Batch("rewards must be scalars".into()));
        }
        h.discount = f32s(batch, "discount")?;
        let (src, _) = batch.array::<i32>("source").map_err(|e| DataError::Batch(e.to_string()))?;
        h.offline_items = src.iter().filter(|&&s| s > 0).count();
        Ok(h)
    }

    pub fn to_device(&self, f: &Features, device: &Device) -> TrainBatch {
        let b = self.size;
        let d = f.state_dim();
        let t2 = |v: &Vec<f32>, n: usize| Tensor::<2>::from_data(TensorData::new(v.clone(), [b, n]), device);
        let t1 = |v: &Vec<f32>| Tensor::<1>::from_data(TensorData::new(v.clone(), [b]), device);
        let t4 = |v: &Vec<f32>, [k, h, w]: [usize; 3]| {
            Tensor::<4>::from_data(TensorData::new(v.clone(), [b, 3 * k, h, w]), device)
        };
        let (pixels, next_pixels) = match &f.pixels {
            Some((_, s)) => (Some(t4(&self.pixels, *s)), Some(t4(&self.next_pixels, *s))),
            None => (None, None),
        };
        TrainBatch {
            obs: t2(&self.obs, d),
            next_obs: t2(&self.next_obs, d),
            pixels,
            next_pixels,
            action: t2(&self.action, f.action_dim),
            reward: t1(&self.reward),
            discount: t1(&self.discount),
            size: b,
            offline_items: self.offline_items,
        }
    }
}
