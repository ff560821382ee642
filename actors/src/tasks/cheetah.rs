//! Cheetah (dm_control `suite/cheetah.py`): run a planar cheetah forward
//! as fast as it can.

use super::{load, TaskDef};
use crate::env::{Observation, Task};
use crate::physics::{Physics, PhysicsError};
use crate::rewards::{Sigmoid, Tolerance};
use raed_policy::random::Random;
use std::path::Path;

const TIME_LIMIT: f64 = 10.0;
/// Forward speed (m/s) at and above which the reward is 1.
const RUN_SPEED: f64 = 10.0;
/// Physics steps that let the randomised pose settle before an episode.
const SETTLE_STEPS: usize = 200;

pub static TASKS: [TaskDef; 1] =
    [TaskDef { name: "cheetah.run", build, time_limit: TIME_LIMIT, control_timestep: None }];

fn build(suite: &Path) -> Result<(Physics, Box<dyn Task>), PhysicsError> {
    let physics = load(suite, "cheetah.xml")?;
    let (adr, _) = physics.sensor("torso_subtreelinvel")?;
    let m = physics.model();
    let (nq, njnt) = (m.ffi().nq as usize, m.ffi().njnt as usize);
    if nq != njnt {
        return Err(PhysicsError::Other(format!(
            "cheetah: {nq} qpos entries for {njnt} joints; expected one each"
        )));
    }
    // With one qpos entry per joint, joint j is qpos[j] (as dm_control assumes).
    let limited: Vec<(usize, [f64; 2])> =
        (0..njnt).filter(|&j| m.jnt_limited()[j]).map(|j| (j, m.jnt_range()[j])).collect();
    Ok((physics, Box::new(Cheetah { speed_sensor: adr, limited })))
}

struct Cheetah {
    /// `sensordata` address of the torso's subtree linear velocity.
    speed_sensor: usize,
    /// The limited joints (qpos index) with their ranges.
    limited: Vec<(usize, [f64; 2])>,
}

impl Task for Cheetah {
    /// Limited joints uniformly in their ranges, then 200 physics steps
    /// without control to settle, then the clock back to 0.
    fn initialize_episode(&mut self, p: &mut Physics, r: &mut Random) -> Result<(), PhysicsError> {
        for &(j, [lo, hi]) in &self.limited {
            p.qpos_mut()[j] = r.uniform(lo, hi);
        }
        p.step(SETTLE_STEPS)?;
        p.set_time(0.0);
        Ok(())
    }

    /// Positions without the horizontal root position (translation
    /// invariance), and all velocities.
    fn observe(&self, p: &Physics, obs: &mut Observation) {
        obs.vector("position", &p.qpos()[1..]);
        obs.vector("velocity", p.qvel());
    }

    fn reward(&self, p: &Physics) -> f64 {
        let speed = p.sensordata()[self.speed_sensor];
        Tolerance::bounds(RUN_SPEED, f64::INFINITY)
            .margin(RUN_SPEED)
            .value_at_margin(0.0)
            .sigmoid(Sigmoid::Linear)
            .of(speed)
    }
}
