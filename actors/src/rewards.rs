//! The Control Suite's reward shaping (`dm_control.utils.rewards`), exactly:
//! `tolerance(x, bounds, margin, sigmoid, value_at_margin)` is 1 inside the
//! bounds and falls off outside them as the chosen sigmoid, reaching
//! `value_at_margin` at a distance of `margin`.

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Sigmoid {
    Gaussian,
    Hyperbolic,
    LongTail,
    Reciprocal,
    Cosine,
    Linear,
    Quadratic,
    TanhSquared,
}

/// dm_control's default `value_at_margin`.
pub const DEFAULT_VALUE_AT_MARGIN: f64 = 0.1;

/// `sigmoid(x)` with `sigmoid(1) = value_at_1`, for `x >= 0`.
pub fn sigmoid(x: f64, value_at_1: f64, kind: Sigmoid) -> f64 {
    use std::f64::consts::PI;
    match kind {
        Sigmoid::Gaussian => {
            let scale = (-2.0 * value_at_1.ln()).sqrt();
            (-0.5 * (x * scale).powi(2)).exp()
        }
        Sigmoid::Hyperbolic => {
            let scale = (1.0 / value_at_1).acosh();
            1.0 / (x * scale).cosh()
        }
        Sigmoid::LongTail => {
            let scale = (1.0 / value_at_1 - 1.0).sqrt();
            1.0 / ((x * scale).powi(2) + 1.0)
        }
        Sigmoid::Reciprocal => {
            let scale = 1.0 / value_at_1 - 1.0;
            1.0 / (x.abs() * scale + 1.0)
        }
        Sigmoid::Cosine => {
            let scale = (2.0 * value_at_1 - 1.0).acos() / PI;
            let sx = x * scale;
            if sx.abs() < 1.0 {
                (1.0 + (PI * sx).cos()) / 2.0
            } else {
                0.0
            }
        }
        Sigmoid::Linear => {
            let sx = x * (1.0 - value_at_1);
            if sx.abs() < 1.0 {
                1.0 - sx
            } else {
                0.0
            }
        }
        Sigmoid::Quadratic => {
            let sx = x * (1.0 - value_at_1).sqrt();
            if sx.abs() < 1.0 {
                1.0 - sx * sx
            } else {
                0.0
            }
        }
        Sigmoid::TanhSquared => {
            let scale = (1.0 - value_at_1).sqrt().atanh();
            1.0 - (x * scale).tanh().powi(2)
        }
    }
}

/// The shaping parameters of one `tolerance` call.
#[derive(Clone, Copy, Debug)]
pub struct Tolerance {
    pub lower: f64,
    pub upper: f64,
    pub margin: f64,
    pub sigmoid: Sigmoid,
    pub value_at_margin: f64,
}

impl Tolerance {
    /// `bounds = (lower, upper)`, no margin (an indicator), gaussian, 0.1.
    pub const fn bounds(lower: f64, upper: f64) -> Tolerance {
        Tolerance {
            lower,
            upper,
            margin: 0.0,
            sigmoid: Sigmoid::Gaussian,
            value_at_margin: DEFAULT_VALUE_AT_MARGIN,
        }
    }
    pub const fn margin(mut self, margin: f64) -> Tolerance {
        self.margin = margin;
        self
    }
    pub const fn sigmoid(mut self, sigmoid: Sigmoid) -> Tolerance {
        self.sigmoid = sigmoid;
        self
    }
    pub const fn value_at_margin(mut self, v: f64) -> Tolerance {
        self.value_at_margin = v;
        self
    }
    pub fn of(&self, x: f64) -> f64 {
        tolerance(x, *self)
    }
}

pub fn tolerance(x: f64, t: Tolerance) -> f64 {
    debug_assert!(t.lower <= t.upper && t.margin >= 0.0);
    let in_bounds = t.lower <= x && x <= t.upper;
    if in_bounds {
        1.0
    } else if t.margin == 0.0 {
        0.0
    } else {
        let d = if x < t.lower { t.lower - x } else { x - t.upper } / t.margin;
        sigmoid(d, t.value_at_margin, t.sigmoid)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_sigmoid_reaches_its_value_at_the_margin() {
        for kind in [
            Sigmoid::Gaussian,
            Sigmoid::Hyperbolic,
            Sigmoid::LongTail,
            Sigmoid::Reciprocal,
            Sigmoid::Cosine,
            Sigmoid::Linear,
            Sigmoid::Quadratic,
            Sigmoid::TanhSquared,
        ] {
            let t = Tolerance::bounds(-1.0, 2.0).margin(0.5).sigmoid(kind).value_at_margin(0.3);
            assert_eq!(t.of(0.0), 1.0);
            assert_eq!(t.of(2.0), 1.0);
            assert!((t.of(2.5) - 0.3).abs() < 1e-12, "{kind:?}: {}", t.of(2.5));
            assert!((t.of(-1.5) - 0.3).abs() < 1e-12, "{kind:?}");
            assert!(t.of(2.2) > 0.3 && t.of(2.2) < 1.0, "{kind:?}");
        }
        assert_eq!(Tolerance::bounds(0.0, 1.0).of(1.1), 0.0);
        let q = Tolerance::bounds(0.0, 0.0)
            .margin(1.0)
            .sigmoid(Sigmoid::Quadratic)
            .value_at_margin(0.0);
        assert!((q.of(0.5) - 0.75).abs() < 1e-15);
        assert_eq!(q.of(1.0), 0.0);
    }
}
