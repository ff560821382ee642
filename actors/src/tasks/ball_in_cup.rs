//! Ball in cup (dm_control `suite/ball_in_cup.py`): swing a ball tethered
//! to an actuated planar cup into the cup.

use super::{load, TaskDef};
use crate::env::{Observation, Task};
use crate::physics::{Physics, PhysicsError};
use raed_policy::random::Random;
use std::path::Path;

const TIME_LIMIT: f64 = 20.0;
/// Seconds per action: 10 physics steps of 2 ms.
const CONTROL_TIMESTEP: f64 = 0.02;

pub static TASKS: [TaskDef; 1] = [TaskDef {
    name: "ball_in_cup.catch",
    build,
    time_limit: TIME_LIMIT,
    control_timestep: Some(CONTROL_TIMESTEP),
}];

fn build(suite: &Path) -> Result<(Physics, Box<dyn Task>), PhysicsError> {
    let physics = load(suite, "ball_in_cup.xml")?;
    let ball_x = physics.joint("ball_x")?.qpos;
    let ball_z = physics.joint("ball_z")?.qpos;
    let target = physics.site("target")?;
    let ball_body = physics.body("ball")?;
    let ball_geom = physics.geom("ball")?;
    Ok((physics, Box::new(BallInCup { ball_x, ball_z, target, ball_body, ball_geom })))
}

struct BallInCup {
    ball_x: usize,
    ball_z: usize,
    target: usize,
    ball_body: usize,
    ball_geom: usize,
}

impl Task for BallInCup {
    /// The ball at a random position (x in `[-0.2, 0.2)`, z in
    /// `[0.2, 0.5)`), drawn again until it touches nothing.
    fn initialize_episode(&mut self, p: &mut Physics, r: &mut Random) -> Result<(), PhysicsError> {
        loop {
            p.qpos_mut()[self.ball_x] = r.uniform(-0.2, 0.2);
            p.qpos_mut()[self.ball_z] = r.uniform(0.2, 0.5);
            p.after_reset();
            if p.ncon() == 0 {
                return Ok(());
            }
        }
    }

    fn observe(&self, p: &Physics, obs: &mut Observation) {
        obs.vector("position", p.qpos());
        obs.vector("velocity", p.qvel());
    }

    /// 1 when the ball is inside the cup's target box (in x and z), else 0.
    fn reward(&self, p: &Physics) -> f64 {
        let (target, ball) = (p.site_xpos(self.target), p.xpos(self.ball_body));
        let target_size = p.model().site_size()[self.target];
        let ball_size = p.model().geom_size()[self.ball_geom][0];
        let inside =
            [0, 2].iter().all(|&i| (target[i] - ball[i]).abs() < target_size[i] - ball_size);
        if inside {
            1.0
        } else {
            0.0
        }
    }
}
