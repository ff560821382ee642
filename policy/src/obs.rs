//! What a policy sees and what it may do: an [`Observation`] (named `f64`
//! fields with their shapes, and the rendered frame when there is one) and
//! an [`ActionSpec`] (the action's bounds).

/// Named observation fields of `f64` values with their shapes, in the order
/// a task writes them (the Control Suite's `OrderedDict`).
#[derive(Clone, Debug, Default)]
pub struct Observation {
    names: Vec<&'static str>,
    shapes: Vec<Vec<usize>>,
    values: Vec<Vec<f64>>,
    cursor: usize,
    /// The rendered frame, `u8[H,W,3]`, when the environment renders.
    pub pixels: Option<Vec<u8>>,
}

impl Observation {
    /// Starts the next observation: the next [`Observation::put`]
    /// overwrites the first field.
    pub fn begin(&mut self) {
        self.cursor = 0;
    }

    /// Appends (or, on later calls, overwrites) the next field.
    pub fn put(&mut self, name: &'static str, shape: &[usize], values: &[f64]) {
        debug_assert_eq!(shape.iter().product::<usize>(), values.len(), "{name}");
        let i = self.cursor;
        self.cursor += 1;
        if i == self.names.len() {
            self.names.push(name);
            self.shapes.push(shape.to_vec());
            self.values.push(values.to_vec());
        } else {
            debug_assert_eq!(self.names[i], name);
            self.values[i].clear();
            self.values[i].extend_from_slice(values);
        }
    }

    /// A vector field: shape `[values.len()]`.
    pub fn vector(&mut self, name: &'static str, values: &[f64]) {
        self.put(name, &[values.len()], values);
    }

    /// A scalar field: shape `[]`.
    pub fn scalar(&mut self, name: &'static str, value: f64) {
        self.put(name, &[], &[value]);
    }

    pub fn len(&self) -> usize {
        self.names.len()
    }
    pub fn is_empty(&self) -> bool {
        self.names.is_empty()
    }
    pub fn names(&self) -> &[&'static str] {
        &self.names
    }
    pub fn shape(&self, i: usize) -> &[usize] {
        &self.shapes[i]
    }
    pub fn values(&self, i: usize) -> &[f64] {
        &self.values[i]
    }
    pub fn get(&self, name: &str) -> Option<&[f64]> {
        self.names.iter().position(|n| *n == name).map(|i| self.values[i].as_slice())
    }
    /// All state fields concatenated, in order (a flat observation).
    pub fn flat_into(&self, out: &mut Vec<f32>) {
        out.clear();
        for v in &self.values {
            out.extend(v.iter().map(|&x| x as f32));
        }
    }
    pub fn flat_len(&self) -> usize {
        self.values.iter().map(Vec::len).sum()
    }
}

/// The bounds of every element of an action.
#[derive(Clone, Debug, PartialEq)]
pub struct ActionSpec {
    pub minimum: Vec<f64>,
    pub maximum: Vec<f64>,
}

impl ActionSpec {
    pub fn len(&self) -> usize {
        self.minimum.len()
    }
    pub fn is_empty(&self) -> bool {
        self.minimum.is_empty()
    }
}
