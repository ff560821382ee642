//! Reacher (dm_control `suite/reacher.py`): bring the fingertip of a planar
//! two-link arm to a randomly placed target.

use super::randomizers::randomize_limited_and_rotational_joints;
use super::{load, TaskDef};
use crate::env::{Observation, Task};
use crate::physics::{Physics, PhysicsError};
use crate::rewards::Tolerance;
use raed_policy::random::Random;
use std::f64::consts::PI;
use std::path::Path;

const TIME_LIMIT: f64 = 20.0;
const BIG_TARGET: f64 = 0.05;
const SMALL_TARGET: f64 = 0.015;

pub static TASKS: [TaskDef; 2] = [
    TaskDef {
        name: "reacher.easy",
        build: |s| build(s, BIG_TARGET),
        time_limit: TIME_LIMIT,
        control_timestep: None,
    },
    TaskDef {
        name: "reacher.hard",
        build: |s| build(s, SMALL_TARGET),
        time_limit: TIME_LIMIT,
        control_timestep: None,
    },
];

fn build(suite: &Path, target_size: f64) -> Result<(Physics, Box<dyn Task>), PhysicsError> {
    let physics = load(suite, "reacher.xml")?;
    let target = physics.geom("target")?;
    let finger = physics.geom("finger")?;
    Ok((physics, Box::new(Reacher { target_size, target, finger })))
}

struct Reacher {
    target_size: f64,
    target: usize,
    finger: usize,
}

impl Reacher {
    /// The planar (x, y) vector from the fingertip to the target.
    fn finger_to_target(&self, p: &Physics) -> [f64; 2] {
        let (t, f) = (p.geom_xpos(self.target), p.geom_xpos(self.finger));
        [t[0] - f[0], t[1] - f[1]]
    }
}

impl Task for Reacher {
    /// Sets the target's radius, the arm's joints at random (the shoulder
    /// in `[-π, π)`, the wrist in its range), and moves the target to a
    /// random angle and a radius in `[0.05, 0.2)` (a model change).
    fn initialize_episode(&mut self, p: &mut Physics, r: &mut Random) -> Result<(), PhysicsError> {
        p.model_mut().geom_size_mut()[self.target][0] = self.target_size;
        randomize_limited_and_rotational_joints(p, r);
        let angle = r.uniform(0.0, 2.0 * PI);
        let radius = r.uniform(0.05, 0.20);
        let pos = &mut p.model_mut().geom_pos_mut()[self.target];
        pos[0] = radius * angle.sin();
        pos[1] = radius * angle.cos();
        Ok(())
    }

    fn observe(&self, p: &Physics, obs: &mut Observation) {
        obs.vector("position", p.qpos());
        obs.vector("to_target", &self.finger_to_target(p));
        obs.vector("velocity", p.qvel());
    }

    /// 1 when the fingertip touches the target (distance within the sum of
    /// their radii), else 0.
    fn reward(&self, p: &Physics) -> f64 {
        let sizes = p.model().geom_size();
        let radii = sizes[self.target][0] + sizes[self.finger][0];
        let [dx, dy] = self.finger_to_target(p);
        Tolerance::bounds(0.0, radii).of((dx * dx + dy * dy).sqrt())
    }
}
