//! Planar walker (dm_control `suite/walker.py`): a seven-link planar biped
//! rewarded for standing up (`stand`) and for moving forward at a target
//! speed (`walk`, `run`).

use super::randomizers::randomize_limited_and_rotational_joints;
use super::{load, TaskDef};
use crate::env::{Observation, Task};
use crate::physics::{Physics, PhysicsError};
use crate::rewards::{Sigmoid, Tolerance};
use raed_policy::random::Random;
use std::path::Path;

const TIME_LIMIT: f64 = 25.0;
const CONTROL_TIMESTEP: Option<f64> = Some(0.025);

/// Minimal torso height to be considered standing.
const STAND_HEIGHT: f64 = 1.2;
const WALK_SPEED: f64 = 1.0;
const RUN_SPEED: f64 = 8.0;

pub static TASKS: [TaskDef; 3] = [
    TaskDef {
        name: "walker.stand",
        build: |s| build(s, 0.0),
        time_limit: TIME_LIMIT,
        control_timestep: CONTROL_TIMESTEP,
    },
    TaskDef {
        name: "walker.walk",
        build: |s| build(s, WALK_SPEED),
        time_limit: TIME_LIMIT,
        control_timestep: CONTROL_TIMESTEP,
    },
    TaskDef {
        name: "walker.run",
        build: |s| build(s, RUN_SPEED),
        time_limit: TIME_LIMIT,
        control_timestep: CONTROL_TIMESTEP,
    },
];

fn build(suite: &Path, move_speed: f64) -> Result<(Physics, Box<dyn Task>), PhysicsError> {
    let physics = load(suite, "walker.xml")?;
    let torso = physics.body("torso")?;
    let (subtreelinvel, _) = physics.sensor("torso_subtreelinvel")?;
    Ok((physics, Box::new(PlanarWalker { move_speed, torso, subtreelinvel })))
}

struct PlanarWalker {
    /// 0: reward standing only; otherwise the target horizontal speed.
    move_speed: f64,
    torso: usize,
    /// Address of the torso's subtree linear velocity in `sensordata`.
    subtreelinvel: usize,
}

impl PlanarWalker {
    /// Projection of the torso's z axis on the world's z axis.
    fn torso_upright(&self, p: &Physics) -> f64 {
        p.xmat(self.torso)[8]
    }
    fn torso_height(&self, p: &Physics) -> f64 {
        p.xpos(self.torso)[2]
    }
    /// Horizontal velocity of the centre of mass.
    fn horizontal_velocity(&self, p: &Physics) -> f64 {
        p.sensordata()[self.subtreelinvel]
    }
}

impl Task for PlanarWalker {
    fn initialize_episode(&mut self, p: &mut Physics, r: &mut Random) -> Result<(), PhysicsError> {
        randomize_limited_and_rotational_joints(p, r);
        Ok(())
    }

    fn observe(&self, p: &Physics, obs: &mut Observation) {
        // Planar orientations of all bodies but the world: xmat's xx and xz.
        let nbody = p.model().ffi().nbody as usize;
        let orientations: Vec<f64> = (1..nbody)
            .flat_map(|b| {
                let m = p.xmat(b);
                [m[0], m[2]]
            })
            .collect();
        obs.vector("orientations", &orientations);
        obs.scalar("height", self.torso_height(p));
        obs.vector("velocity", p.qvel());
    }

    fn reward(&self, p: &Physics) -> f64 {
        let standing = Tolerance::bounds(STAND_HEIGHT, f64::INFINITY)
            .margin(STAND_HEIGHT / 2.0)
            .of(self.torso_height(p));
        let upright = (1.0 + self.torso_upright(p)) / 2.0;
        let stand_reward = (3.0 * standing + upright) / 4.0;
        if self.move_speed == 0.0 {
            stand_reward
        } else {
            let move_reward = Tolerance::bounds(self.move_speed, f64::INFINITY)
                .margin(self.move_speed / 2.0)
                .value_at_margin(0.5)
                .sigmoid(Sigmoid::Linear)
                .of(self.horizontal_velocity(p));
            stand_reward * (5.0 * move_reward + 1.0) / 6.0
        }
    }
}
