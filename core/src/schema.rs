//! Step schema: the named, typed, fixed-shape fields every step of an
//! experiment carries, and the compatibility check between two schemas.
//!
//! A step has any number of observation fields, one `action`, a `reward`
//! (f32, any shape: a vector reward serves multi-task agents such as SAC-X),
//! a scalar f32 `discount`, and the RLDS step flags `is_first`, `is_last`,
//! `is_terminal`, stored together as one `u8` column named `flags`.

use serde::{Deserialize, Serialize};
use std::fmt;
use thiserror::Error;

/// Bit of the `flags` column: the first step of an episode.
pub const FLAG_FIRST: u8 = 1;
/// Bit of the `flags` column: the last step of an episode (its action,
/// reward and discount are padding; only its observation is used).
pub const FLAG_LAST: u8 = 2;
/// Bit of the `flags` column: the episode ended in a terminal state (set on
/// the last step only; a last step without it was truncated).
pub const FLAG_TERMINAL: u8 = 4;

/// Largest rank a field may have.
pub const MAX_RANK: usize = 6;

/// Errors of this module.
#[derive(Debug, Error, PartialEq, Eq)]
#[non_exhaustive]
pub enum SchemaError {
    #[error("field `{field}`: {what}")]
    InvalidField { field: String, what: String },
    #[error("schema mismatch in field `{field}`: expected {expected}, found {found}")]
    Mismatch { field: String, expected: String, found: String },
    #[error("cannot parse `{text}`: {what}")]
    Parse { text: String, what: String },
}

/// Element type of a field. All multi-byte types are little-endian on disk
/// and in shared memory.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DType {
    U8,
    I8,
    U16,
    I16,
    I32,
    I64,
    F32,
    F64,
}

impl DType {
    pub const ALL: [DType; 8] = [
        DType::U8,
        DType::I8,
        DType::U16,
        DType::I16,
        DType::I32,
        DType::I64,
        DType::F32,
        DType::F64,
    ];

    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            DType::U8 | DType::I8 => 1,
            DType::U16 | DType::I16 => 2,
            DType::I32 | DType::F32 => 4,
            DType::I64 | DType::F64 => 8,
        }
    }

    /// The code stored in column headers (see docs/FORMAT.md).
    pub fn code(self) -> u32 {
        match self {
            DType::U8 => 1,
            DType::I8 => 2,
            DType::U16 => 3,
            DType::I16 => 4,
            DType::I32 => 5,
            DType::I64 => 6,
            DType::F32 => 7,
            DType::F64 => 8,
        }
    }

    pub fn from_code(code: u32) -> Option<DType> {
        DType::ALL.into_iter().find(|d| d.code() == code)
    }

    /// Lower-case name, as in the schema text form (`f32`).
    pub fn name(self) -> &'static str {
        match self {
            DType::U8 => "u8",
            DType::I8 => "i8",
            DType::U16 => "u16",
            DType::I16 => "i16",
            DType::I32 => "i32",
            DType::I64 => "i64",
            DType::F32 => "f32",
            DType::F64 => "f64",
        }
    }

    /// The numpy dtype string (`<f4`) that reads this type from the files.
    pub fn numpy(self) -> &'static str {
        match self {
            DType::U8 => "|u1",
            DType::I8 => "|i1",
            DType::U16 => "<u2",
            DType::I16 => "<i2",
            DType::I32 => "<i4",
            DType::I64 => "<i8",
            DType::F32 => "<f4",
            DType::F64 => "<f8",
        }
    }

    pub fn parse(text: &str) -> Option<DType> {
        DType::ALL.into_iter().find(|d| d.name() == text)
    }
}

impl fmt::Display for DType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// One named field: a dtype and a fixed shape (`[]` for a scalar).
#[derive(Clone, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Field {
    pub name: String,
    pub dtype: DType,
    pub shape: Vec<usize>,
}

impl Field {
    pub fn new(name: impl Into<String>, dtype: DType, shape: &[usize]) -> Field {
        Field { name: name.into(), dtype, shape: shape.to_vec() }
    }

    /// Elements per step (saturating: a validated schema never gets near).
    pub fn elements(&self) -> usize {
        self.shape.iter().fold(1usize, |a, &d| a.saturating_mul(d))
    }

    /// Bytes per step (saturating, as `elements`).
    pub fn stride(&self) -> usize {
        self.elements().saturating_mul(self.dtype.size())
    }

    /// Bytes per step, or None on overflow.
    fn checked_stride(&self) -> Option<usize> {
        self.shape.iter().try_fold(self.dtype.size(), |a, &d| a.checked_mul(d))
    }

    fn type_text(&self) -> String {
        let dims: Vec<String> = self.shape.iter().map(|d| d.to_string()).collect();
        format!("{}[{}]", self.dtype, dims.join(","))
    }

    /// Parses `name:dtype[d0,d1,..]` (the shape may be omitted for a scalar).
    pub fn parse(text: &str) -> Result<Field, SchemaError> {
        let err =
            |what: &str| SchemaError::Parse { text: text.to_string(), what: what.to_string() };
        let (name, ty) = text.split_once(':').ok_or_else(|| err("expected name:dtype[shape]"))?;
        let ty = ty.trim();
        let (dt, shape) = match ty.find('[') {
            Some(i) => {
                let dims = ty[i + 1..].strip_suffix(']').ok_or_else(|| err("missing `]`"))?;
                let shape = dims
                    .split(',')
                    .map(str::trim)
                    .filter(|d| !d.is_empty())
                    .map(|d| d.parse::<usize>().map_err(|_| err("bad dimension")))
                    .collect::<Result<Vec<_>, _>>()?;
                (&ty[..i], shape)
            }
            None => (ty, Vec::new()),
        };
        let dtype = DType::parse(dt.trim()).ok_or_else(|| err("unknown dtype"))?;
        Ok(Field::new(name.trim(), dtype, &shape))
    }
}

impl fmt::Display for Field {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.name, self.type_text())
    }
}

/// The fields of a step. Columns are laid out in [`Schema::columns`] order.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Schema {
    /// Observation fields, in the order the columns are laid out.
    pub observations: Vec<Field>,
    /// The action (`name` is always `action`).
    pub action: Field,
    /// The reward: f32, any shape (`name` is always `reward`).
    pub reward: Field,
}

/// Names no observation field may take.
pub const RESERVED_NAMES: [&str; 4] = ["action", "reward", "discount", "flags"];

impl Schema {
    /// A schema with a scalar f32 reward.
    pub fn new(observations: Vec<Field>, action: (DType, &[usize])) -> Result<Schema, SchemaError> {
        Schema::with_reward(observations, action, &[])
    }

    /// A schema with an f32 reward of the given shape.
    pub(crate) fn with_reward(
        observations: Vec<Field>,
        action: (DType, &[usize]),
        reward_shape: &[usize],
    ) -> Result<Schema, SchemaError> {
        let s = Schema {
            observations,
            action: Field::new("action", action.0, action.1),
            reward: Field::new("reward", DType::F32, reward_shape),
        };
        s.validate()?;
        Ok(s)
    }

    /// Checks names, ranks and sizes. Called by every constructor and by
    /// readers of stored schemas.
    pub fn validate(&self) -> Result<(), SchemaError> {
        let bad = |field: &str, what: String| SchemaError::InvalidField {
            field: field.to_string(),
            what,
        };
        if self.action.name != "action" {
            return Err(bad(&self.action.name, "the action field must be named `action`".into()));
        }
        if self.reward.name != "reward" || self.reward.dtype != DType::F32 {
            return Err(bad(
                &self.reward.name,
                "the reward must be an f32 field named `reward`".into(),
            ));
        }
        let mut seen = std::collections::HashSet::new();
        for f in &self.observations {
            let ok_chars = !f.name.is_empty()
                && f.name.len() <= 64
                && f.name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_');
            if !ok_chars {
                return Err(bad(&f.name, "names are 1-64 characters of [A-Za-z0-9_]".into()));
            }
            if RESERVED_NAMES.contains(&f.name.as_str()) {
                return Err(bad(&f.name, "this name is reserved".into()));
            }
            if !seen.insert(f.name.as_str()) {
                return Err(bad(&f.name, "duplicate field".into()));
            }
        }
        for f in self.columns() {
            if f.shape.len() > MAX_RANK {
                return Err(bad(&f.name, format!("rank {} exceeds {MAX_RANK}", f.shape.len())));
            }
            if f.shape.iter().any(|&d| d == 0 || d > u32::MAX as usize) {
                return Err(bad(&f.name, "dimensions must be in 1..=2^32-1".into()));
            }
            if f.checked_stride().is_none_or(|s| s > 1 << 30) {
                return Err(bad(&f.name, "a step of one field may hold at most 1 GiB".into()));
            }
        }
        Ok(())
    }

    /// The discount field: always a scalar f32.
    pub fn discount() -> Field {
        Field::new("discount", DType::F32, &[])
    }

    /// The flags field: always a scalar u8 of `FLAG_*` bits.
    pub fn flags() -> Field {
        Field::new("flags", DType::U8, &[])
    }

    /// All columns in storage order: observations, action, reward, discount,
    /// flags.
    pub fn columns(&self) -> Vec<Field> {
        let mut c = self.observations.clone();
        c.push(self.action.clone());
        c.push(self.reward.clone());
        c.push(Schema::discount());
        c.push(Schema::flags());
        c
    }

    /// Index of a column by name (`action`, `reward`, `discount`, `flags`
    /// or an observation field).
    pub fn column_index(&self, name: &str) -> Option<usize> {
        self.columns().iter().position(|f| f.name == name)
    }

    pub fn observation(&self, name: &str) -> Option<&Field> {
        self.observations.iter().find(|f| f.name == name)
    }

    /// Bytes per step over all columns.
    pub fn step_bytes(&self) -> usize {
        self.columns().iter().map(Field::stride).sum()
    }

    /// Checks that data of schema `other` can serve a consumer of `self`:
    /// the action and reward agree exactly, and every observation field of
    /// `self` exists in `other` with the same dtype and shape (`other` may
    /// carry more observation fields; they are not read). The error names
    /// the first differing field.
    pub fn check_compatible(&self, other: &Schema) -> Result<(), SchemaError> {
        let mismatch = |field: &str, e: String, f: String| SchemaError::Mismatch {
            field: field.to_string(),
            expected: e,
            found: f,
        };
        for (mine, theirs) in [(&self.action, &other.action), (&self.reward, &other.reward)] {
            if mine != theirs {
                return Err(mismatch(&mine.name, mine.type_text(), theirs.type_text()));
            }
        }
        for mine in &self.observations {
            match other.observation(&mine.name) {
                None => return Err(mismatch(&mine.name, mine.type_text(), "no such field".into())),
                Some(theirs) if theirs != mine => {
                    return Err(mismatch(&mine.name, mine.type_text(), theirs.type_text()))
                }
                Some(_) => {}
            }
        }
        Ok(())
    }

    /// Parses the text form `obs1:f32[24],camera:u8[64,64,3];action:f32[6]`
    /// with an optional `;reward:f32[k]`. Observations come before the first
    /// `;`, comma separated.
    pub fn parse(text: &str) -> Result<Schema, SchemaError> {
        let err =
            |what: &str| SchemaError::Parse { text: text.to_string(), what: what.to_string() };
        let mut parts = text.split(';');
        let obs_text = parts.next().unwrap_or("");
        let mut observations = Vec::new();
        let mut depth = 0usize;
        let mut start = 0usize;
        for (i, c) in obs_text.char_indices() {
            match c {
                '[' => depth += 1,
                ']' => depth = depth.saturating_sub(1),
                ',' if depth == 0 => {
                    observations.push(Field::parse(&obs_text[start..i])?);
                    start = i + 1;
                }
                _ => {}
            }
        }
        if !obs_text[start..].trim().is_empty() {
            observations.push(Field::parse(&obs_text[start..])?);
        }
        let action = Field::parse(parts.next().ok_or_else(|| err("missing `;action:...`"))?)?;
        if action.name != "action" {
            return Err(err("the second part must be `action:dtype[shape]`"));
        }
        let reward = match parts.next() {
            Some(r) => {
                let r = Field::parse(r)?;
                if r.name != "reward" {
                    return Err(err("the third part must be `reward:f32[shape]`"));
                }
                r
            }
            None => Field::new("reward", DType::F32, &[]),
        };
        if parts.next().is_some() {
            return Err(err("too many `;` parts"));
        }
        let s = Schema { observations, action, reward };
        s.validate()?;
        Ok(s)
    }
}

impl fmt::Display for Schema {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let obs: Vec<String> =
            self.observations.iter().map(|o| format!("{}:{}", o.name, o.type_text())).collect();
        write!(f, "{};action:{}", obs.join(","), self.action.type_text())?;
        if !self.reward.shape.is_empty() {
            write!(f, ";reward:{}", self.reward.type_text())?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pixels() -> Schema {
        Schema::new(
            vec![
                Field::new("proprio", DType::F32, &[24]),
                Field::new("camera", DType::U8, &[64, 64, 3]),
            ],
            (DType::F32, &[6]),
        )
        .unwrap()
    }

    #[test]
    fn text_form_round_trips() {
        let s = pixels();
        let text = s.to_string();
        assert_eq!(text, "proprio:f32[24],camera:u8[64,64,3];action:f32[6]");
        assert_eq!(Schema::parse(&text).unwrap(), s);
        let r = Schema::parse("x:i32[2];action:i32;reward:f32[3]").unwrap();
        assert_eq!(r.reward.shape, vec![3]);
        assert_eq!(r.action.shape, Vec::<usize>::new());
    }

    #[test]
    fn columns_and_sizes() {
        let s = pixels();
        let names: Vec<String> = s.columns().into_iter().map(|f| f.name).collect();
        assert_eq!(names, ["proprio", "camera", "action", "reward", "discount", "flags"]);
        assert_eq!(s.step_bytes(), 96 + 64 * 64 * 3 + 24 + 4 + 4 + 1);
        assert_eq!(s.column_index("camera"), Some(1));
    }

    #[test]
    fn rejects_bad_fields() {
        let dup = Schema::new(
            vec![Field::new("a", DType::U8, &[1]), Field::new("a", DType::U8, &[1])],
            (DType::F32, &[1]),
        );
        assert!(matches!(dup, Err(SchemaError::InvalidField { field, .. }) if field == "a"));
        let reserved = Schema::new(vec![Field::new("reward", DType::F32, &[])], (DType::F32, &[1]));
        assert!(reserved.is_err());
        let zero = Schema::new(vec![Field::new("z", DType::F32, &[0])], (DType::F32, &[1]));
        assert!(zero.is_err());
        assert!(Schema::parse("x:q8[2];action:f32").is_err());
        // Shapes whose product overflows are an error, not a panic.
        assert!(Schema::parse("x:u8[4294967295,4294967295,4294967295];action:f32").is_err());
        assert!(Schema::parse("x:u8[65536,65536,65536,65536];action:f32").is_err());
        assert!(Schema::parse("x:f32[2]").is_err());
    }

    #[test]
    fn compatibility_names_the_field() {
        let s = pixels();
        let mut other = s.clone();
        other.observations[1].shape = vec![84, 84, 3];
        let e = s.check_compatible(&other).unwrap_err();
        assert_eq!(
            e,
            SchemaError::Mismatch {
                field: "camera".into(),
                expected: "u8[64,64,3]".into(),
                found: "u8[84,84,3]".into()
            }
        );
        assert!(e.to_string().contains("camera"));
        // A superset of observation fields serves a consumer of fewer.
        let mut more = s.clone();
        more.observations.push(Field::new("extra", DType::I32, &[2]));
        s.check_compatible(&more).unwrap();
        assert!(more.check_compatible(&s).is_err());
        let mut act = s.clone();
        act.action.dtype = DType::I32;
        assert!(
            matches!(s.check_compatible(&act), Err(SchemaError::Mismatch { field, .. }) if field == "action")
        );
    }

    #[test]
    fn dtype_codes_round_trip() {
        for d in DType::ALL {
            assert_eq!(DType::from_code(d.code()), Some(d));
            assert_eq!(DType::parse(d.name()), Some(d));
        }
        assert_eq!(DType::from_code(0), None);
    }
}
