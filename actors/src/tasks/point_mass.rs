//! Point mass (dm_control `suite/point_mass.py`): drive a planar point mass
//! to the target at the centre of its arena.
//! `point_mass.hard` also randomises, at each reset, the directions in
//! which the two controls push (the tendon coefficients in `wrap_prm`).

use super::randomizers::randomize_limited_and_rotational_joints;
use super::{load, TaskDef};
use crate::env::{Observation, Task};
use crate::physics::{Physics, PhysicsError};
use crate::rewards::{Sigmoid, Tolerance};
use raed_policy::random::Random;
use std::path::Path;

const TIME_LIMIT: f64 = 20.0;

pub static TASKS: [TaskDef; 2] = [
    TaskDef {
        name: "point_mass.easy",
        build: |s| build(s, false),
        time_limit: TIME_LIMIT,
        control_timestep: None,
    },
    TaskDef {
        name: "point_mass.hard",
        build: |s| build(s, true),
        time_limit: TIME_LIMIT,
        control_timestep: None,
    },
];

fn build(suite: &Path, randomize_gains: bool) -> Result<(Physics, Box<dyn Task>), PhysicsError> {
    let physics = load(suite, "point_mass.xml")?;
    let target = physics.geom("target")?;
    let mass = physics.geom("pointmass")?;
    if randomize_gains {
        let m = physics.model();
        let joint_wraps =
            m.wrap_type().iter().take(4).all(|&t| t == mujoco_rs::prelude::MjtWrap::mjWRAP_JOINT);
        if m.wrap_prm().len() != 4 || !joint_wraps {
            return Err(PhysicsError::Other(
                "point_mass.xml: expected two tendons of two joints each".into(),
            ));
        }
    }
    Ok((physics, Box::new(PointMass { target, mass, randomize_gains })))
}

struct PointMass {
    target: usize,
    mass: usize,
    randomize_gains: bool,
}

fn unit2(r: &mut Random) -> [f64; 2] {
    let (x, y) = (r.randn(), r.randn());
    let n = (x * x + y * y).sqrt();
    [x / n, y / n]
}

impl Task for PointMass {
    /// Both slide joints uniformly in their ranges, at rest (and for
    /// `hard`, new actuation directions).
    fn initialize_episode(&mut self, p: &mut Physics, r: &mut Random) -> Result<(), PhysicsError> {
        randomize_limited_and_rotational_joints(p, r);
        if self.randomize_gains {
            // Two unit actuation directions, not too parallel.
            let dir1 = unit2(r);
            let dir2 = loop {
                let d = unit2(r);
                if (dir1[0] * d[0] + dir1[1] * d[1]).abs() <= 0.9 {
                    break d;
                }
            };
            // SAFETY: both tendons wrap joints (checked at build: the
            // entries are joint coefficients, not site ids).
            let prm = unsafe { p.model_mut().wrap_prm_mut() };
            prm[..2].copy_from_slice(&dir1);
            prm[2..4].copy_from_slice(&dir2);
        }
        Ok(())
    }

    fn observe(&self, p: &Physics, obs: &mut Observation) {
        obs.vector("position", p.qpos());
        obs.vector("velocity", p.qvel());
    }

    /// Near the target (within its radius, smoothly less up to a radius
    /// beyond) times a mild preference for small controls.
    fn reward(&self, p: &Physics) -> f64 {
        let target_size = p.model().geom_size()[self.target][0];
        let (t, m) = (p.geom_xpos(self.target), p.geom_xpos(self.mass));
        let dist = (0..3).map(|i| (t[i] - m[i]).powi(2)).sum::<f64>().sqrt();
        let near_target = Tolerance::bounds(0.0, target_size).margin(target_size).of(dist);
        let small = Tolerance::bounds(0.0, 0.0)
            .margin(1.0)
            .value_at_margin(0.0)
            .sigmoid(Sigmoid::Quadratic);
        let ctrl = p.ctrl();
        let control_reward = ctrl.iter().map(|&u| small.of(u)).sum::<f64>() / ctrl.len() as f64;
        let small_control = (control_reward + 4.0) / 5.0;
        near_target * small_control
    }
}
