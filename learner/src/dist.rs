//! Categorical distributional critics (Bellemare et al. 2017; D4PG's N-step
//! form, the critic the paper's DMPO, D4PG and CRR use): the return is a
//! distribution on fixed atoms `z_i = v_min + i·Δz`; the N-step target
//! `R + Γ·z` of the target network's distribution is projected back onto
//! the atoms, and the critic minimises the cross-entropy to it.

use crate::encoder::Torso;
use crate::error::ConfigError;
use crate::nets::Mlp;
use burn::module::Module;
use burn::tensor::activation::{log_softmax, relu, softmax};
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Atoms {
    pub v_min: f32,
    pub v_max: f32,
    pub count: usize,
}

impl Default for Atoms {
    /// Control Suite returns: rewards in [0, 1] discounted at 0.99 stay
    /// within [0, 100]; a margin on both sides.
    fn default() -> Self {
        Atoms { v_min: -10.0, v_max: 110.0, count: 51 }
    }
}

impl Atoms {
    pub fn delta(&self) -> f32 {
        (self.v_max - self.v_min) / (self.count - 1) as f32
    }

    /// `[1, K]`: the atoms' values.
    pub fn support(&self, device: &Device) -> Tensor<2> {
        let z: Vec<f32> = (0..self.count).map(|i| self.v_min + i as f32 * self.delta()).collect();
        Tensor::<1>::from_floats(z.as_slice(), device).reshape([1, self.count as i32])
    }
}

/// A critic `Q(s, a)` as logits over the atoms.
#[derive(Module, Debug)]
pub struct CategoricalCritic {
    /// The pixel encoder (when the task has pixels), trained by this
    /// critic's loss.
    pub torso: Torso,
    pub net: Mlp,
}

impl CategoricalCritic {
    /// `obs_dim`: the size of the torso's features.
    pub fn new(
        torso: Torso,
        obs_dim: usize,
        act_dim: usize,
        hidden: &[usize],
        activation: u8,
        atoms: usize,
        device: &Device,
    ) -> Self {
        let mut sizes = vec![obs_dim + act_dim];
        sizes.extend_from_slice(hidden);
        sizes.push(atoms);
        CategoricalCritic { torso, net: Mlp::new(&sizes, activation, device) }
    }

    /// `[B, K]` logits of the torso's features `obs` and actions.
    pub fn logits(&self, obs: Tensor<2>, action: Tensor<2>) -> Tensor<2> {
        self.net.forward(Tensor::cat(vec![obs, action], 1))
    }
}

/// The mean of the distribution given by `logits` `[B, K]`: `[B]`.
pub fn mean_q(logits: Tensor<2>, atoms: &Atoms) -> Tensor<1> {
    let z = atoms.support(&logits.device());
    (softmax(logits, 1) * z).sum_dim(1).squeeze_dim(1)
}

/// Projects the distribution `probs` `[B, K]` shifted to `reward + discount·z`
/// onto the atoms: `[B, K]`, each row summing to 1. Values outside
/// `[v_min, v_max]` land on the end atoms.
pub fn project(
    probs: Tensor<2>,
    reward: Tensor<1>,
    discount: Tensor<1>,
    atoms: &Atoms,
) -> Tensor<2> {
    let device = probs.device();
    let [b, k] = probs.dims();
    let z = atoms.support(&device); // [1, K]
    let tz = (reward.reshape([b as i32, 1]) + discount.reshape([b as i32, 1]) * z)
        .clamp(atoms.v_min, atoms.v_max);
    // Position of each shifted atom on the grid, and the hat weights
    // w[b, j, i] = max(0, 1 − |pos_j − i|) that split it between neighbours.
    let pos = (tz - atoms.v_min) / atoms.delta(); // [B, K]
    let grid: Vec<f32> = (0..k).map(|i| i as f32).collect();
    let grid = Tensor::<1>::from_floats(grid.as_slice(), &device).reshape([1, 1, k as i32]);
    let w = relu((pos.reshape([b as i32, k as i32, 1]) - grid).abs().neg().add_scalar(1.0)); // [B, K, K]
    probs.reshape([b as i32, 1, k as i32]).matmul(w).reshape([b as i32, k as i32])
}

/// Cross-entropy of the critic's logits to a target distribution: `[B]`.
pub fn cross_entropy(logits: Tensor<2>, target: Tensor<2>) -> Tensor<1> {
    (target * log_softmax(logits, 1)).sum_dim(1).squeeze_dim(1).neg()
}

/// Checks the target-update settings and the support.
pub(crate) fn check_common(
    atoms: &Atoms,
    period: u64,
    tau: Option<f32>,
) -> Result<(), ConfigError> {
    if atoms.count < 2
        || !(atoms.v_min.is_finite() && atoms.v_max.is_finite())
        || atoms.v_min >= atoms.v_max
    {
        return Err(ConfigError::Atoms(atoms.clone()));
    }
    if period == 0 {
        return Err(ConfigError::TooSmall { name: "target_update_period", min: 1, value: period });
    }
    if let Some(t) = tau {
        if !(t > 0.0 && t <= 1.0) {
            return Err(ConfigError::OutOfRange {
                name: "tau",
                value: t.into(),
                range: "in (0, 1]",
            });
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rows(t: Tensor<2>) -> Vec<f32> {
        t.into_data().convert::<f32>().try_to_vec().unwrap()
    }

    #[test]
    fn projection_matches_a_hand_computation() {
        let device = Device::flex();
        let atoms = Atoms { v_min: 0.0, v_max: 4.0, count: 5 }; // z = 0,1,2,3,4
        let p = Tensor::<2>::from_floats(
            [[0.1, 0.2, 0.3, 0.2, 0.2], [0.0, 1.0, 0.0, 0.0, 0.0], [0.5, 0.0, 0.0, 0.0, 0.5]],
            &device,
        );
        // Row 0: r = 0, Γ = 1: unchanged. Row 1: r = 0.5, Γ = 1: z=1 → 1.5,
        // half on atom 1, half on atom 2. Row 2: r = 1, Γ = 0.5: z=0 → 1,
        // z=4 → 3.
        let r = Tensor::<1>::from_floats([0.0, 0.5, 1.0], &device);
        let g = Tensor::<1>::from_floats([1.0, 1.0, 0.5], &device);
        let m = rows(project(p, r, g, &atoms));
        let want = [0.1, 0.2, 0.3, 0.2, 0.2, 0.0, 0.5, 0.5, 0.0, 0.0, 0.0, 0.5, 0.0, 0.5, 0.0];
        for (i, (a, b)) in m.iter().zip(want).enumerate() {
            assert!((a - b).abs() < 1e-6, "{i}: {a} vs {b}");
        }
        // Beyond the support: clamped to the end atoms, mass kept.
        let p = Tensor::<2>::from_floats([[0.5, 0.0, 0.0, 0.0, 0.5]], &device);
        let m = rows(project(
            p,
            Tensor::from_floats([10.0], &device),
            Tensor::from_floats([1.0], &device),
            &atoms,
        ));
        assert!((m[4] - 1.0).abs() < 1e-6, "{m:?}");
    }

    #[test]
    fn mean_of_a_distribution() {
        let device = Device::flex();
        let atoms = Atoms { v_min: 0.0, v_max: 4.0, count: 5 };
        let logits = Tensor::<2>::from_floats([[0.0, 0.0, 0.0, 0.0, 0.0]], &device);
        let q = mean_q(logits, &atoms).into_scalar::<f32>();
        assert!((q - 2.0).abs() < 1e-6);
    }
}
