//! Batches: what items are (N-step transitions or sequences, with frame
//! stacking), the struct-of-arrays layout of a batch of them in one byte
//! buffer (every array 64-byte aligned), an aligned owning buffer, and
//! typed read-only views.

use crate::schema::{DType, Schema};
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Alignment of every array in a batch, and of batch buffers.
pub const BATCH_ALIGN: usize = 64;
/// Most frames a field may stack.
pub const MAX_FRAMES: u32 = 16;

/// The longest N of an N-step item.
pub const MAX_NSTEP: u32 = 1000;
/// The longest sequence item, in steps.
pub const MAX_SEQUENCE: u32 = 100_000;

#[derive(Debug, Error, PartialEq)]
#[non_exhaustive]
pub enum BatchError {
    #[error("invalid item spec: {0}")]
    Spec(String),
    #[error("batch has no array `{0}`")]
    NoArray(String),
    #[error("array `{name}` is {actual}, not {requested}")]
    WrongType { name: String, actual: DType, requested: DType },
    #[error(
        "buffer of {len} bytes at alignment {align} cannot hold a {need}-byte batch aligned to \
        {BATCH_ALIGN}"
    )]
    Buffer { len: usize, align: usize, need: usize },
}

/// What one item of a batch is.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum ItemKind {
    /// obs_t, action_t, the n-step return, the n-step discount and the
    /// bootstrap observation (obs_{t+n}, or the episode's last).
    NStep { n: u32, gamma: f32 },
    /// `len` consecutive steps of one episode.
    Sequence { len: u32 },
}

impl Default for ItemKind {
    fn default() -> Self {
        ItemKind::NStep { n: 5, gamma: 0.99 }
    }
}

/// The item kind plus frame stacking of observation fields.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ItemSpec {
    pub kind: ItemKind,
    /// (field, frames): the field is delivered as its last `frames`
    /// observations, oldest first, clamped at the episode start.
    #[serde(default)]
    pub frame_stack: Vec<(String, u32)>,
}

impl ItemSpec {
    pub fn nstep(n: u32, gamma: f32) -> ItemSpec {
        ItemSpec { kind: ItemKind::NStep { n, gamma }, frame_stack: Vec::new() }
    }
    pub fn sequence(len: u32) -> ItemSpec {
        ItemSpec { kind: ItemKind::Sequence { len }, frame_stack: Vec::new() }
    }
    pub fn with_frames(mut self, field: &str, frames: u32) -> ItemSpec {
        self.frame_stack.push((field.to_string(), frames));
        self
    }

    /// Frames of an observation field (1 when not stacked).
    pub fn frames(&self, field: &str) -> u32 {
        self.frame_stack.iter().find(|(f, _)| f == field).map_or(1, |(_, k)| *k)
    }

    /// Largest frame count over fields.
    pub fn max_frames(&self) -> u32 {
        self.frame_stack.iter().map(|(_, k)| *k).max().unwrap_or(1).max(1)
    }

    pub fn validate(&self, schema: &Schema) -> Result<(), BatchError> {
        match self.kind {
            ItemKind::NStep { n, gamma } => {
                if n == 0 || n > MAX_NSTEP {
                    return Err(BatchError::Spec(format!("n = {n}: must be in 1..={MAX_NSTEP}")));
                }
                if !(gamma.is_finite() && (0.0..=1.0).contains(&gamma)) {
                    return Err(BatchError::Spec(format!("gamma = {gamma}: must be in [0, 1]")));
                }
            }
            ItemKind::Sequence { len } => {
                if len == 0 || len > MAX_SEQUENCE {
                    return Err(BatchError::Spec(format!(
                        "sequence length {len}: must be in 1..={MAX_SEQUENCE}"
                    )));
                }
            }
        }
        for (f, k) in &self.frame_stack {
            if schema.observation(f).is_none() {
                return Err(BatchError::Spec(format!(
                    "frame stacking names `{f}`, which is not an observation field"
                )));
            }
            if *k == 0 || *k > MAX_FRAMES {
                return Err(BatchError::Spec(format!(
                    "field `{f}`: {k} frames; must be in 1..={MAX_FRAMES}"
                )));
            }
        }
        Ok(())
    }
}

/// One array of a batch.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ArrayDesc {
    pub name: String,
    pub dtype: DType,
    /// Full shape, batch dimension first.
    pub shape: Vec<usize>,
    /// Byte offset in the batch buffer (a multiple of 64).
    pub offset: usize,
    /// Bytes of the array.
    pub len: usize,
}

impl ArrayDesc {
    /// Bytes of one item's part.
    pub fn item_bytes(&self) -> usize {
        self.len / self.shape[0].max(1)
    }
}

/// The arrays of a batch and where they lie. N-step batches hold
/// `obs/<field>`, `next_obs/<field>`, `action`, `reward` (the n-step
/// return), `discount` (the n-step discount), `steps` (u32: n actually used)
/// per item (i32); sequence batches hold `obs/<field>`, `action`, `reward`,
/// `discount`, `flags` (u8) with a sequence dimension after the batch
/// dimension. Both end with `source` (i32: 0 for online, k+1 for offline
/// archive k of the sampler) and `key` (i64: the step's index in that
/// archive, or its global step number in the ring); prioritized streams
/// add `weight` and `prob` ([`BatchLayout::with_weights`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BatchLayout {
    pub batch_size: usize,
    pub arrays: Vec<ArrayDesc>,
    pub total_len: usize,
}

/// The largest batch a stream serves (2^20 items).
pub const MAX_BATCH: usize = 1 << 20;

impl BatchLayout {
    pub fn new(
        schema: &Schema,
        spec: &ItemSpec,
        batch_size: usize,
    ) -> Result<BatchLayout, BatchError> {
        spec.validate(schema)?;
        if batch_size == 0 || batch_size > MAX_BATCH {
            return Err(BatchError::Spec(format!("batch size {batch_size}: must be in 1..=2^20")));
        }
        let b = batch_size;
        let mut arrays = Vec::new();
        let mut off = 0usize;
        let mut too_big = false;
        let mut push = |name: String, dtype: DType, shape: Vec<usize>| {
            let len = shape.iter().try_fold(dtype.size(), |a, &d| a.checked_mul(d));
            match len.and_then(|l| off.checked_add(l).map(|end| (l, end))) {
                Some((len, end)) if end <= 1 << 40 => {
                    arrays.push(ArrayDesc { name, dtype, shape, offset: off, len });
                    off = end.div_ceil(BATCH_ALIGN) * BATCH_ALIGN;
                }
                _ => too_big = true,
            }
        };
        let with_frames = |name: &str, shape: &[usize]| {
            let k = spec.frames(name) as usize;
            let mut s = Vec::new();
            if spec.frame_stack.iter().any(|(f, _)| f == name) {
                s.push(k);
            }
            s.extend_from_slice(shape);
            s
        };
        match spec.kind {
            ItemKind::NStep { .. } => {
                for prefix in ["obs", "next_obs"] {
                    for f in &schema.observations {
                        let mut shape = vec![b];
                        shape.extend(with_frames(&f.name, &f.shape));
                        push(format!("{prefix}/{}", f.name), f.dtype, shape);
                    }
                }
                let mut a = vec![b];
                a.extend(&schema.action.shape);
                push("action".into(), schema.action.dtype, a);
                let mut r = vec![b];
                r.extend(&schema.reward.shape);
                push("reward".into(), DType::F32, r);
                push("discount".into(), DType::F32, vec![b]);
                push("steps".into(), DType::I32, vec![b]);
            }
            ItemKind::Sequence { len } => {
                let l = len as usize;
                for f in &schema.observations {
                    let mut shape = vec![b, l];
                    shape.extend(with_frames(&f.name, &f.shape));
                    push(format!("obs/{}", f.name), f.dtype, shape);
                }
                let mut a = vec![b, l];
                a.extend(&schema.action.shape);
                push("action".into(), schema.action.dtype, a);
                let mut r = vec![b, l];
                r.extend(&schema.reward.shape);
                push("reward".into(), DType::F32, r);
                push("discount".into(), DType::F32, vec![b, l]);
                push("flags".into(), DType::U8, vec![b, l]);
            }
        }
        push("source".into(), DType::I32, vec![b]);
        push("key".into(), DType::I64, vec![b]);
        if too_big {
            return Err(BatchError::Spec("a batch of this size would exceed 1 TiB".into()));
        }
        Ok(BatchLayout { batch_size, arrays, total_len: off })
    }

    /// The layout plus `weight` (f32: the item's importance-sampling
    /// weight, normalised by the batch's largest) and `prob` (f32: the
    /// probability of the item's draw within its side), which batches of
    /// prioritized streams carry.
    pub fn with_weights(mut self) -> BatchLayout {
        for name in ["weight", "prob"] {
            let offset = self.total_len;
            let len = 4 * self.batch_size;
            self.arrays.push(ArrayDesc {
                name: name.into(),
                dtype: DType::F32,
                shape: vec![self.batch_size],
                offset,
                len,
            });
            self.total_len = (offset + len).div_ceil(BATCH_ALIGN) * BATCH_ALIGN;
        }
        self
    }

    pub fn array(&self, name: &str) -> Option<&ArrayDesc> {
        self.arrays.iter().find(|a| a.name == name)
    }
}

/// Element types readable from a batch as typed slices.
pub trait Element: bytemuck::Pod {
    const DTYPE: DType;
}
macro_rules! element {
    ($($t:ty => $d:ident),*) => { $(impl Element for $t { const DTYPE: DType = DType::$d; })* };
}
element!(u8 => U8, i8 => I8, u16 => U16, i16 => I16, i32 => I32, i64 => I64, f32 => F32, f64 => F64);

#[derive(Clone, Copy)]
#[repr(C, align(64))]
struct Block([u8; BATCH_ALIGN]);

/// An owned, 64-byte aligned buffer for one batch.
pub struct BatchBuf {
    blocks: Vec<Block>,
    len: usize,
}

impl BatchBuf {
    pub fn new(len: usize) -> BatchBuf {
        BatchBuf { blocks: vec![Block([0; BATCH_ALIGN]); len.div_ceil(BATCH_ALIGN)], len }
    }
    pub fn for_layout(layout: &BatchLayout) -> BatchBuf {
        BatchBuf::new(layout.total_len)
    }
    pub fn as_bytes(&self) -> &[u8] {
        &bytemuck::cast_slice::<Block, u8>(&self.blocks)[..self.len]
    }
    pub fn as_bytes_mut(&mut self) -> &mut [u8] {
        &mut bytemuck::cast_slice_mut::<Block, u8>(&mut self.blocks)[..self.len]
    }
}

// SAFETY: Block is plain bytes with no padding.
unsafe impl bytemuck::Zeroable for Block {}
// SAFETY: as above: 64 bytes, any bit pattern valid, Copy, repr(C).
unsafe impl bytemuck::Pod for Block {}

/// A read-only view of a batch in a byte buffer: arrays are read in place.
#[derive(Clone, Copy)]
pub struct Batch<'a> {
    layout: &'a BatchLayout,
    bytes: &'a [u8],
}

impl<'a> Batch<'a> {
    /// Views `bytes` (which must be 64-byte aligned and hold the layout).
    pub fn new(layout: &'a BatchLayout, bytes: &'a [u8]) -> Result<Batch<'a>, BatchError> {
        check_buffer(layout, bytes.as_ptr(), bytes.len())?;
        Ok(Batch { layout, bytes })
    }

    pub fn layout(&self) -> &'a BatchLayout {
        self.layout
    }

    /// An array as a typed slice, with its shape.
    pub fn array<T: Element>(&self, name: &str) -> Result<(&'a [T], &'a [usize]), BatchError> {
        let a = self.layout.array(name).ok_or_else(|| BatchError::NoArray(name.into()))?;
        if a.dtype != T::DTYPE {
            return Err(BatchError::WrongType {
                name: name.into(),
                actual: a.dtype,
                requested: T::DTYPE,
            });
        }
        let b = &self.bytes[a.offset..a.offset + a.len];
        Ok((bytemuck::cast_slice(b), &a.shape))
    }

    /// An array's raw bytes.
    pub fn bytes(&self, name: &str) -> Result<&'a [u8], BatchError> {
        let a = self.layout.array(name).ok_or_else(|| BatchError::NoArray(name.into()))?;
        Ok(&self.bytes[a.offset..a.offset + a.len])
    }
}

pub(crate) fn check_buffer(
    layout: &BatchLayout,
    ptr: *const u8,
    len: usize,
) -> Result<(), BatchError> {
    let align = 1usize << (ptr as usize).trailing_zeros().min(12);
    if len < layout.total_len || (ptr as usize) % BATCH_ALIGN != 0 {
        return Err(BatchError::Buffer { len, align, need: layout.total_len });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::schema::Field;

    #[test]
    fn layout_is_aligned_and_shaped() {
        let s = Schema::new(
            vec![
                Field::new("proprio", DType::F32, &[24]),
                Field::new("camera", DType::U8, &[84, 84, 3]),
            ],
            (DType::F32, &[6]),
        )
        .unwrap();
        let spec = ItemSpec::nstep(5, 0.99).with_frames("camera", 2);
        let l = BatchLayout::new(&s, &spec, 256).unwrap();
        for a in &l.arrays {
            assert_eq!(a.offset % BATCH_ALIGN, 0, "{}", a.name);
        }
        assert_eq!(l.array("obs/camera").unwrap().shape, vec![256, 2, 84, 84, 3]);
        assert_eq!(l.array("next_obs/proprio").unwrap().shape, vec![256, 24]);
        assert_eq!(l.array("discount").unwrap().shape, vec![256]);
        let seq = BatchLayout::new(&s, &ItemSpec::sequence(8), 4).unwrap();
        assert_eq!(seq.array("obs/camera").unwrap().shape, vec![4, 8, 84, 84, 3]);
        assert_eq!(seq.array("flags").unwrap().shape, vec![4, 8]);
        assert!(BatchLayout::new(&s, &ItemSpec::nstep(5, 0.99).with_frames("nope", 2), 4).is_err());
        let mut buf = BatchBuf::for_layout(&l);
        buf.as_bytes_mut()[l.array("reward").unwrap().offset] = 1;
        let b = Batch::new(&l, buf.as_bytes()).unwrap();
        let (r, shape) = b.array::<f32>("reward").unwrap();
        assert_eq!(shape, &[256]);
        assert_eq!(r.len(), 256);
        assert!(matches!(b.array::<u8>("reward"), Err(BatchError::WrongType { .. })));
    }
}
