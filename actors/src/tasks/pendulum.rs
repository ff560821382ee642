//! Pendulum (dm_control `suite/pendulum.py`): swing a torque-limited
//! pendulum up from a random angle and balance it.

use super::{load, TaskDef};
use crate::env::{Observation, Task};
use crate::physics::{Physics, PhysicsError};
use crate::rewards::Tolerance;
use raed_policy::random::Random;
use std::f64::consts::PI;
use std::path::Path;

const TIME_LIMIT: f64 = 20.0;
/// The pole counts as upright within this many degrees of vertical.
const ANGLE_BOUND_DEGREES: f64 = 8.0;

pub static TASKS: [TaskDef; 1] =
    [TaskDef { name: "pendulum.swingup", build, time_limit: TIME_LIMIT, control_timestep: None }];

fn build(suite: &Path) -> Result<(Physics, Box<dyn Task>), PhysicsError> {
    let physics = load(suite, "pendulum.xml")?;
    let hinge = physics.joint("hinge")?;
    let pole = physics.body("pole")?;
    let cosine_bound = ANGLE_BOUND_DEGREES.to_radians().cos();
    Ok((physics, Box::new(SwingUp { hinge: hinge.qpos, hinge_dof: hinge.dof, pole, cosine_bound })))
}

struct SwingUp {
    hinge: usize,
    hinge_dof: usize,
    pole: usize,
    cosine_bound: f64,
}

impl Task for SwingUp {
    /// The pole at an angle uniform in `[-π, π)`, at rest.
    fn initialize_episode(&mut self, p: &mut Physics, r: &mut Random) -> Result<(), PhysicsError> {
        p.qpos_mut()[self.hinge] = r.uniform(-PI, PI);
        Ok(())
    }

    fn observe(&self, p: &Physics, obs: &mut Observation) {
        let m = p.xmat(self.pole);
        obs.vector("orientation", &[m[8], m[2]]); // zz, xz
        obs.vector("velocity", &p.qvel()[self.hinge_dof..self.hinge_dof + 1]);
    }

    fn reward(&self, p: &Physics) -> f64 {
        Tolerance::bounds(self.cosine_bound, 1.0).of(p.xmat(self.pole)[8])
    }
}
