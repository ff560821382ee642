//! Runs of steps in columnar form: what writers append to archives and
//! rings. [`Steps`] borrows one byte slice per column; [`StepBuf`] owns them
//! and builds episodes step by step.

use crate::archive::EpisodeEnd;
use crate::schema::{Schema, FLAG_FIRST, FLAG_LAST, FLAG_TERMINAL};
use thiserror::Error;

/// Why a run of steps does not fit its schema.
#[derive(Debug, Error, PartialEq, Eq)]
#[non_exhaustive]
pub enum StepsError {
    #[error("field `{field}`: element {element} is not finite")]
    NotFinite { field: String, element: usize },
    #[error("field `{field}`: element {element} is {value}, outside [0, 1]")]
    OutOfRange { field: String, element: usize, value: String },
    #[error("{given} columns given, the schema has {expected}")]
    ColumnCount { given: usize, expected: usize },
    #[error(
        "field `{field}`: {bytes} bytes for {steps} steps, expected {expected} ({stride} per step)"
    )]
    ColumnSize { field: String, bytes: usize, steps: usize, expected: usize, stride: usize },
    #[error("{steps} steps of field `{field}` do not fit in memory")]
    TooManySteps { field: String, steps: usize },
    #[error("{given} values given, expected {expected}")]
    ValueCount { given: usize, expected: usize },
    #[error("column {column}: {bytes} bytes, expected {expected}")]
    ValueSize { column: usize, bytes: usize, expected: usize },
}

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
    pub fn check_finite(&self, schema: &Schema) -> Result<(), StepsError> {
        use crate::schema::DType;
        for (f, c) in schema.columns().iter().zip(&self.columns) {
            let bad = match f.dtype {
                DType::F32 => c
                    .chunks_exact(4)
                    .position(|b| !f32::from_le_bytes([b[0], b[1], b[2], b[3]]).is_finite()),
                DType::F64 => c.chunks_exact(8).position(|b| {
                    !f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]])
                        .is_finite()
                }),
                _ => None,
            };
            if let Some(i) = bad {
                return Err(StepsError::NotFinite { field: f.name.clone(), element: i });
            }
        }
        Ok(())
    }

    /// Checks the values every step must have, by the one rule the daemon
    /// applies to actors' chunks and clients apply at each step: every
    /// f32 and f64 value finite (observations, actions, rewards,
    /// discounts), and the discount in [0, 1]. Columns as [`Steps::check`]
    /// checks them.
    pub fn check_values(&self, schema: &Schema) -> Result<(), StepsError> {
        self.check_finite(schema)?;
        let Some(discount) = self.columns.len().checked_sub(2).map(|c| self.columns[c]) else {
            return Ok(());
        };
        let bad = discount.chunks_exact(4).enumerate().find_map(|(i, b)| {
            let v = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
            (!(0.0..=1.0).contains(&v)).then_some((i, v))
        });
        match bad {
            Some((element, value)) => Err(StepsError::OutOfRange {
                field: "discount".into(),
                element,
                value: value.to_string(),
            }),
            None => Ok(()),
        }
    }

    /// Checks the column count and sizes against a schema.
    pub fn check(&self, schema: &Schema) -> Result<(), StepsError> {
        let fields = schema.columns();
        if self.columns.len() != fields.len() {
            return Err(StepsError::ColumnCount {
                given: self.columns.len(),
                expected: fields.len(),
            });
        }
        for (f, c) in fields.iter().zip(&self.columns) {
            let want = self.len.checked_mul(f.stride()).ok_or_else(|| {
                StepsError::TooManySteps { field: f.name.clone(), steps: self.len }
            })?;
            if c.len() != want {
                return Err(StepsError::ColumnSize {
                    field: f.name.clone(),
                    bytes: c.len(),
                    steps: self.len,
                    expected: want,
                    stride: f.stride(),
                });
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
        StepBuf { columns: vec![Vec::new(); strides.len()], strides, len: 0 }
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
    pub fn push(&mut self, values: &[&[u8]], flags: u8) -> Result<(), StepsError> {
        let n = self.strides.len() - 1;
        if values.len() != n {
            return Err(StepsError::ValueCount { given: values.len(), expected: n });
        }
        for (i, v) in values.iter().enumerate() {
            if v.len() != self.strides[i] {
                return Err(StepsError::ValueSize {
                    column: i,
                    bytes: v.len(),
                    expected: self.strides[i],
                });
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
        Steps { len: self.len, columns: self.columns.iter().map(Vec::as_slice).collect() }
    }
}
