//! Point mass (dm_control `suite/point_mass.py`): drive a planar point mass
//! to the target at the centre of its arena.
//!
//! Only `point_mass.easy` is here: `point_mass.hard` also randomises the
//! actuation directions in `model.wrap_prm` at each reset, a model field the
//! reference comparison does not yet carry over from dm_control.

use super::randomizers::randomize_limited_and_rotational_joints;
use super::{load, TaskDef};
use crate::env::{Observation, Task};
use crate::physics::{Physics, PhysicsError};
use crate::random::Random;
use crate::rewards::{Sigmoid, Tolerance};
use std::path::Path;

const TIME_LIMIT: f64 = 20.0;

pub static TASKS: [TaskDef; 1] =
    [TaskDef { name: "point_mass.easy", build, time_limit: TIME_LIMIT, control_timestep: None }];

fn build(suite: &Path) -> Result<(Physics, Box<dyn Task>), PhysicsError> {
    let physics = load(suite, "point_mass.xml")?;
    let target = physics.geom("target")?;
    let mass = physics.geom("pointmass")?;
    Ok((physics, Box::new(PointMass { target, mass })))
}

struct PointMass {
    target: usize,
    mass: usize,
}

impl Task for PointMass {
    /// Both slide joints uniformly in their ranges, at rest.
    fn initialize_episode(&mut self, p: &mut Physics, r: &mut Random) -> Result<(), PhysicsError> {
        randomize_limited_and_rotational_joints(p, r);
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
        let small = Tolerance::bounds(0.0, 0.0).margin(1.0).value_at_margin(0.0).sigmoid(Sigmoid::Quadratic);
        let ctrl = p.ctrl();
        let control_reward = ctrl.iter().map(|&u| small.of(u)).sum::<f64>() / ctrl.len() as f64;
        let small_control = (control_reward + 4.0) / 5.0;
        near_target * small_control
    }
}
