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
                    return Err(DataError::Schema(format!(
                        "pixel field {} must be u8[H,W,3], is {f}",
                        f.name
                    )));
                }
                pix = Some((
                    f.name.clone(),
                    [pixels.expect("named").1.max(1), f.shape[0], f.shape[1]],
                ));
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
            return Err(DataError::Schema(format!(
                "{} action bounds for {action_dim} actions",
                action_min.len()
            )));
        }
        if action_min
            .iter()
            .zip(action_max)
            .any(|(lo, hi)| !(lo.is_finite() && hi.is_finite() && lo < hi))
        {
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
    /// Importance-sampling weights (prioritized streams): losses weight
    /// each item by them.
    pub weight: Option<Tensor<1>>,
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
    /// IS weights (empty unless the stream is prioritized).
    pub weight: Vec<f32>,
}

fn f32s<'a>(batch: &Batch<'a>, name: &str, want: usize) -> Result<&'a [f32], DataError> {
    let (v, _) = batch.array::<f32>(name).map_err(|e| DataError::Batch(e.to_string()))?;
    if v.len() != want {
        return Err(DataError::Batch(format!("{name}: {} values, expected {want}", v.len())));
    }
    Ok(v)
}

/// `u8[B, (k,) H, W, 3]` → `f32[B, 3k, H, W] / 255`, in one pass of
/// writes (each frame's three planes read from its interleaved pixels).
fn frames_chw(bytes: &[u8], b: usize, [k, h, w]: [usize; 3], out: &mut Vec<f32>) {
    out.clear();
    out.reserve(b * 3 * k * h * w);
    let frame = h * w * 3;
    for src in bytes.chunks_exact(frame).take(b * k) {
        for c in 0..3 {
            out.extend(src.chunks_exact(3).map(|px| px[c] as f32 * (1.0 / 255.0)));
        }
    }
}

impl HostBatch {
    /// Reads a sampled batch (N-step items) from where it lies (the
    /// daemon's shared memory, in place): one pass per field, straight into
    /// the arrays the tensors take over ([`HostBatch::into_device`]), with
    /// no intermediate copy.
    pub fn from_batch(batch: &Batch, f: &Features) -> Result<HostBatch, DataError> {
        let b = batch.layout().batch_size;
        let d = f.state_dim();
        let mut h = HostBatch { size: b, ..Default::default() };
        for (prefix, out) in [("obs", &mut h.obs), ("next_obs", &mut h.next_obs)] {
            if f.state.len() == 1 {
                // One field: the batch array is the [B, d] matrix already.
                out.extend_from_slice(f32s(batch, &format!("{prefix}/{}", f.state[0].0), b * d)?);
                continue;
            }
            out.resize(b * d, 0.0);
            let mut off = 0;
            for (name, n) in &f.state {
                let v = f32s(batch, &format!("{prefix}/{name}"), b * n)?;
                for (dst, src) in out.chunks_exact_mut(d).zip(v.chunks_exact(*n)) {
                    dst[off..off + n].copy_from_slice(src);
                }
                off += n;
            }
        }
        if let Some((name, shape)) = &f.pixels {
            for (prefix, out) in [("obs", &mut h.pixels), ("next_obs", &mut h.next_pixels)] {
                let bytes = batch
                    .bytes(&format!("{prefix}/{name}"))
                    .map_err(|e| DataError::Batch(e.to_string()))?;
                if bytes.len() != b * shape.iter().product::<usize>() * 3 {
                    return Err(DataError::Batch(format!(
                        "{prefix}/{name}: {} bytes, expected frames {shape:?}",
                        bytes.len()
                    )));
                }
                frames_chw(bytes, b, *shape, out);
            }
        }
        let a = f32s(batch, "action", b * f.action_dim)?;
        h.action =
            a.iter().enumerate().map(|(k, &x)| f.normalize_action(k % f.action_dim, x)).collect();
        h.reward = f32s(batch, "reward", b)
            .map_err(|_| DataError::Batch("rewards must be scalars".into()))?
            .to_vec();
        h.discount = f32s(batch, "discount", b)?.to_vec();
        let (src, _) = batch.array::<i32>("source").map_err(|e| DataError::Batch(e.to_string()))?;
        h.offline_items = src.iter().filter(|&&s| s > 0).count();
        if batch.layout().array("weight").is_some() {
            h.weight = f32s(batch, "weight", b)?.to_vec();
        }
        Ok(h)
    }

    /// The batch as tensors, taking its arrays over (no copy on the CPU
    /// backend).
    pub fn into_device(self, f: &Features, device: &Device) -> TrainBatch {
        let b = self.size;
        let d = f.state_dim();
        let t2 = |v: Vec<f32>, n: usize| Tensor::<2>::from_data(TensorData::new(v, [b, n]), device);
        let t1 = |v: Vec<f32>| Tensor::<1>::from_data(TensorData::new(v, [b]), device);
        let t4 = |v: Vec<f32>, [k, h, w]: [usize; 3]| {
            Tensor::<4>::from_data(TensorData::new(v, [b, 3 * k, h, w]), device)
        };
        let (pixels, next_pixels) = match &f.pixels {
            Some((_, s)) => (Some(t4(self.pixels, *s)), Some(t4(self.next_pixels, *s))),
            None => (None, None),
        };
        TrainBatch {
            obs: t2(self.obs, d),
            next_obs: t2(self.next_obs, d),
            pixels,
            next_pixels,
            action: t2(self.action, f.action_dim),
            reward: t1(self.reward),
            discount: t1(self.discount),
            size: b,
            offline_items: self.offline_items,
            weight: (!self.weight.is_empty()).then(|| t1(self.weight)),
        }
    }

    /// The batch as tensors, keeping it (for tests and benchmarks that
    /// reuse one batch; the training loop uses [`HostBatch::into_device`]).
    pub fn to_device(&self, f: &Features, device: &Device) -> TrainBatch {
        let b = self.size;
        let d = f.state_dim();
        let t2 = |v: &Vec<f32>, n: usize| {
            Tensor::<2>::from_data(TensorData::new(v.clone(), [b, n]), device)
        };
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
            weight: (!self.weight.is_empty()).then(|| t1(&self.weight)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use raed_client::batch::{BatchBuf, BatchLayout, ItemSpec};
    use raed_client::schema::Field;

    /// A batch of two state fields and 2×3 frames, every value a function
    /// of its position; read into host arrays: the fields interleave per
    /// item in schema order, the frames become planes scaled to [0, 1],
    /// actions are normalised, and nothing else moves.
    #[test]
    fn batches_read_in_place_into_the_arrays_tensors_take() {
        let schema = Schema::new(
            vec![
                Field::new("a", DType::F32, &[2]),
                Field::new("pixels", DType::U8, &[2, 3, 3]),
                Field::new("b", DType::F32, &[3]),
            ],
            (DType::F32, &[1]),
        )
        .unwrap();
        let b = 4;
        let layout = BatchLayout::new(&schema, &ItemSpec::nstep(1, 0.9), b).unwrap();
        let mut buf = BatchBuf::for_layout(&layout);
        let bytes = buf.as_bytes_mut();
        for a in &layout.arrays {
            let dst = &mut bytes[a.offset..a.offset + a.len];
            match a.dtype {
                DType::F32 => {
                    for (k, c) in dst.chunks_exact_mut(4).enumerate() {
                        let v =
                            if a.name == "source" { 0.0 } else { (a.name.len() * 100 + k) as f32 };
                        c.copy_from_slice(&v.to_le_bytes());
                    }
                }
                DType::U8 => dst.iter_mut().enumerate().for_each(|(k, x)| *x = (k % 251) as u8),
                _ => {}
            }
        }
        // Two offline items (source > 0).
        let src = layout.array("source").unwrap();
        for i in 0..2 {
            bytes[src.offset + 4 * i..src.offset + 4 * i + 4]
                .copy_from_slice(&(1i32).to_le_bytes());
        }
        let batch = Batch::new(&layout, buf.as_bytes()).unwrap();
        let f = Features::new(&schema, Some(("pixels", 1)), &[-2.0], &[2.0]).unwrap();
        let h = HostBatch::from_batch(&batch, &f).unwrap();
        let val = |name: &str, k: usize| (name.len() * 100 + k) as f32;
        for (prefix, got) in [("obs", &h.obs), ("next_obs", &h.next_obs)] {
            assert_eq!(got.len(), b * 5);
            for i in 0..b {
                let want: Vec<f32> = (0..2)
                    .map(|j| val(&format!("{prefix}/a"), i * 2 + j))
                    .chain((0..3).map(|j| val(&format!("{prefix}/b"), i * 3 + j)))
                    .collect();
                assert_eq!(&got[i * 5..i * 5 + 5], &want[..], "{prefix} item {i}");
            }
        }
        let (raw, _) = batch.array::<u8>("obs/pixels").unwrap();
        assert_eq!(h.pixels.len(), b * 3 * 2 * 3);
        for i in 0..b {
            for c in 0..3 {
                for p in 0..6 {
                    assert_eq!(
                        h.pixels[i * 18 + c * 6 + p],
                        raw[i * 18 + p * 3 + c] as f32 * (1.0 / 255.0),
                        "item {i} channel {c} pixel {p}"
                    );
                }
            }
        }
        for i in 0..b {
            assert_eq!(h.action[i], f.normalize_action(0, val("action", i)));
            assert_eq!(h.reward[i], val("reward", i));
            assert_eq!(h.discount[i], val("discount", i));
        }
        assert_eq!(h.offline_items, 2);
        let t = h.clone().into_device(&f, &burn::tensor::Device::flex());
        assert_eq!(t.obs.into_data().try_to_vec::<f32>().unwrap(), h.obs);
    }
}
