//! The task's random stream, with the draws the Control Suite makes of
//! numpy's `RandomState` (`randn`, `uniform`, `rand`, `choice`), on the
//! project's pinned xoshiro256++ generator. The numbers differ from numpy's;
//! the distributions are the same.

use raed_core::rng::Rng;

#[derive(Clone, Debug)]
pub struct Random {
    rng: Rng,
    spare: Option<f64>,
}

impl Random {
    pub fn new(seed: u64) -> Random {
        Random { rng: Rng::new(raed_core::rng::derive_seed(seed, "task")), spare: None }
    }

    /// Uniform on `[0, 1)`.
    pub fn rand(&mut self) -> f64 {
        self.rng.unit()
    }

    /// Uniform on `[low, high)`.
    pub fn uniform(&mut self, low: f64, high: f64) -> f64 {
        low + (high - low) * self.rng.unit()
    }

    /// Standard normal (Marsaglia's polar method).
    pub fn randn(&mut self) -> f64 {
        if let Some(z) = self.spare.take() {
            return z;
        }
        loop {
            let u = 2.0 * self.rng.unit() - 1.0;
            let v = 2.0 * self.rng.unit() - 1.0;
            let s = u * u + v * v;
            if s > 0.0 && s < 1.0 {
                let f = (-2.0 * s.ln() / s).sqrt();
                self.spare = Some(v * f);
                return u * f;
            }
        }
    }

    pub fn randn_into(&mut self, out: &mut [f64]) {
        for o in out {
            *o = self.randn();
        }
    }

    /// An index drawn with probabilities `p` (which sum to 1).
    pub fn choice(&mut self, p: &[f64]) -> usize {
        let u = self.rng.unit();
        let mut acc = 0.0;
        for (i, &pi) in p.iter().enumerate() {
            acc += pi;
            if u < acc {
                return i;
            }
        }
        p.len() - 1
    }

    /// A uniform index below `n`.
    pub fn below(&mut self, n: usize) -> usize {
        self.rng.below(n as u64) as usize
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn moments_match_the_distributions() {
        let mut r = Random::new(7);
        let n = 200_000;
        let z: Vec<f64> = (0..n).map(|_| r.randn()).collect();
        let mean = z.iter().sum::<f64>() / n as f64;
        let var = z.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        assert!(mean.abs() < 0.01, "{mean}");
        assert!((var - 1.0).abs() < 0.02, "{var}");
        let u: Vec<f64> = (0..n).map(|_| r.uniform(-2.0, 3.0)).collect();
        assert!(u.iter().all(|&x| (-2.0..3.0).contains(&x)));
        assert!((u.iter().sum::<f64>() / n as f64 - 0.5).abs() < 0.02);
        let mut counts = [0usize; 3];
        for _ in 0..n {
            counts[r.choice(&[0.1, 0.1, 0.8])] += 1;
        }
        assert!((counts[2] as f64 / n as f64 - 0.8).abs() < 0.01, "{counts:?}");
    }
}
