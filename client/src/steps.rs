//! Runs of steps in columnar form: what writers append to archives and
//! rings. [`Steps`] borrows one byte slice per column; [`StepBuf`] owns them
//! and builds episodes step by step.

use crate::archive::EpisodeEnd;
use crate::schema::{Schema, FLAG_FIRST, FLAG_LAST, FLAG_TERMINAL};

/// `len` consecutive steps: `columns[i]` holds column i of
/// [`Schema::columns`] for every step (`len * stride` bytes), the flags
/// column last.
#[derive(Clone, Debug)]
pub struct Steps<'a> {
    pub len: usize,
    pub columns: Vec<&'a [u8]>,
}

impl Steps<'_> {
    /// Checks that every f32 and f64 value is finite (observations,
    /// actions, rewards, discounts); returns the first offender's column.
    pub fn check_finite(&self, schema: &Schema) -> Result<(), String> {
        use crate::schema::DType;
        for (f, c) in schema.columns().iter().zip(&self.columns) {
            let bad = match f.dtype {
                DType::F32 => c.chunks_exact(4).position(|b| !f32::from_le_bytes([b[0], b[1], b[2], b[3]]).is_finite()),
                DType::F64 => c.chunks_exact(8).position(|b| !f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]).is_finite()),
                _ => None,
            };
            if let Some(i) = bad {
                return Err(format!("field `{}`: element {i} is not finite", f.name));
            }
        }
        Ok(())
    }

    /// Checks the column count and sizes against a schema.
    pub fn check(&self, schema: &Schema) -> Result<(), String> {
        let fields = schema.columns();
        if self.columns.len() != fields.len() {
            return Err(format!("{} columns given, the schema has {}", self.columns.len(), fields.len()));
        }
        for (f, c) in fields.iter().zip(&self.columns) {
            let want = self.len.checked_mul(f.stride()).ok_or("too many steps")?;
            if c.len() != want {
                return Err(format!(
                    "field `{}`: {} bytes for {} steps, expected {want} ({} per step)",
                    f.name,
                    c.len(),
                    self.len,
                    f.stride()
                ));
            }
        }
        Ok(())
    }
}

/// Fills `flags` with the flags of a whole episode of `len` steps.
pub fn episode_flags(flags: &mut Vec<u8>, len: usize, end: EpisodeEnd) {
    flags.clear();
    flags.resize(len, 0);
    if len == 0 {
        return;
    }
    flags[0] |= FLAG_FIRST;
    flags[len - 1] |= FLAG_LAST;
    if end == EpisodeEnd::Terminal {
        flags[len - 1] |= FLAG_TERMINAL;
    }
}

/// An owned, growable run of steps of one schema.
#[derive(Clone, Debug)]
pub struct StepBuf {
    strides: Vec<usize>,
    columns: Vec<Vec<u8>>,
    len: usize,
}

impl StepBuf {
    pub fn new(schema: &Schema) -> StepBuf {
        let strides: Vec<usize> = schema.columns().iter().map(|f| f.stride()).collect();
        StepBuf {
            columns: vec![Vec::new(); strides.len()],
            strides,
            len: 0,
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn clear(&mut self) {
        self.columns.iter_mut().for_each(Vec::clear);
        self.len = 0;
    }

    /// Appends one step: `values[i]` is the bytes of column i (all columns
    /// but flags), followed by its flags.
    pub fn push(&mut self, values: &[&[u8]], flags: u8) -> Result<(), String> {
        let n = self.strides.len() - 1;
        if values.len() != n {
            return Err(format!("{} values given, expected {n}", values.len()));
        }
        for (i, v) in values.iter().enumerate() {
            if v.len() != self.strides[i] {
                return Err(format!("column {i}: {} bytes, expected {}", v.len(), self.strides[i]));
            }
        }
        for (c, v) in self.columns.iter_mut().zip(values) {
            c.extend_from_slice(v);
        }
        self.columns[n].push(flags);
        self.len += 1;
        Ok(())
    }

    /// Appends every step of `steps` (same schema).
    pub fn extend_from(&mut self, steps: &Steps<'_>) {
        for (c, data) in self.columns.iter_mut().zip(&steps.columns) {
            c.extend_from_slice(data);
        }
        self.len += steps.len;
    }

    /// The flags of the last step, if any.
    pub fn last_flags(&self) -> Option<u8> {
        self.columns.last().and_then(|c| c.last().copied())
    }

    /// Sets the flags of the last step (e.g. to end an episode).
    pub fn set_last_flags(&mut self, flags: u8) {
        if let Some(f) = self.columns.last_mut().and_then(|c| c.last_mut()) {
            *f = flags;
        }
    }

    /// Bytes held, over every column.
    pub fn bytes(&self) -> usize {
        self.columns.iter().map(Vec::len).sum()
    }

    /// Raw column bytes.
    pub fn column(&self, i: usize) -> &[u8] {
        &self.columns[i]
    }

    pub fn as_steps(&self) -> Steps<'_> {
        Steps {
            len: self.len,
            columns: self.columns.iter().map(Vec::as_slice).collect(),
        }
    }
}
