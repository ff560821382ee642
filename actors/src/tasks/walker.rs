//! Planar walker (dm_control `suite/walker.py`): a seven-link planar biped
//! rewarded for standing up (`stand`) and for moving forward at a target
//! speed (`walk`, `run`).
//!
//! Also home of the suite's joint randomiser
//! (`suite/utils/randomizers.py`), which other domains reuse.

use super::{load, TaskDef};
use crate::env::{Observation, Task};
use crate::physics::{Physics, PhysicsError};
use crate::random::Random;
use crate::rewards::{Sigmoid, Tolerance};
use mujoco_rs::mujoco_c::mju_axisAngle2Quat;
use std::f64::consts::PI;
use std::path::Path;

const TIME_LIMIT: f64 = 25.0;
const CONTROL_TIMESTEP: Option<f64> = Some(0.025);

/// Minimal torso height to be considered standing.
const STAND_HEIGHT: f64 = 1.2;
const WALK_SPEED: f64 = 1.0;
const RUN_SPEED: f64 = 8.0;

pub static TASKS: [TaskDef; 3] = [
    TaskDef { name: "walker.stand", build: |s| build(s, 0.0), time_limit: TIME_LIMIT, control_timestep: CONTROL_TIMESTEP },
    TaskDef { name: "walker.walk", build: |s| build(s, WALK_SPEED), time_limit: TIME_LIMIT, control_timestep: CONTROL_TIMESTEP },
    TaskDef { name: "walker.run", build: |s| build(s, RUN_SPEED), time_limit: TIME_LIMIT, control_timestep: CONTROL_TIMESTEP },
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
        let standing =
            Tolerance::bounds(STAND_HEIGHT, f64::INFINITY).margin(STAND_HEIGHT / 2.0).of(self.torso_height(p));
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

/// A random rotation of at most `limit` radians about a random axis
/// (`randomizers.random_limited_quaternion`).
fn random_limited_quaternion(r: &mut Random, limit: f64) -> [f64; 4] {
    let mut axis = [0.0; 3];
    r.randn_into(&mut axis);
    let norm = axis.iter().map(|x| x * x).sum::<f64>().sqrt();
    for x in &mut axis {
        *x /= norm;
    }
    let angle = r.rand() * limit;
    let mut quat = [0.0; 4];
    // SAFETY: plain arithmetic on the two arrays passed by reference.
    unsafe { mju_axisAngle2Quat(&mut quat, &axis, angle) };
    quat
}

/// Divides `v` by its Euclidean norm.
fn normalized<const N: usize>(mut v: [f64; N]) -> [f64; N] {
    let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
    for x in &mut v {
        *x /= norm;
    }
    v
}

/// dm_control's `randomize_limited_and_rotational_joints`: limited hinges
/// and slides uniform in their range, unlimited hinges uniform in [-π, π],
/// limited balls a random rotation up to the range's maximum, unlimited
/// balls uniform on the unit 3-sphere, and the orientation of free joints
/// a normalised `rand(4)` (as dm_control keeps it, for comparable
/// benchmarks); free joints' positions and unlimited slides stay as they
/// are. Joints are visited in model order, drawing in the same order.
pub(super) fn randomize_limited_and_rotational_joints(p: &mut Physics, r: &mut Random) {
    const FREE: i32 = 0;
    const BALL: i32 = 1;
    const SLIDE: i32 = 2;
    const HINGE: i32 = 3;
    let njnt = p.model().ffi().njnt as usize;
    for j in 0..njnt {
        let m = p.model().ffi();
        // SAFETY: j < njnt, and these arrays have njnt (jnt_range 2·njnt)
        // entries.
        let (ty, limited, lo, hi, adr) = unsafe {
            (
                *m.jnt_type.add(j),
                *m.jnt_limited.add(j),
                *m.jnt_range.add(2 * j),
                *m.jnt_range.add(2 * j + 1),
                *m.jnt_qposadr.add(j) as usize,
            )
        };
        if limited {
            if ty == HINGE || ty == SLIDE {
                p.qpos_mut()[adr] = r.uniform(lo, hi);
            } else if ty == BALL {
                let q = random_limited_quaternion(r, hi);
                p.qpos_mut()[adr..adr + 4].copy_from_slice(&q);
            }
        } else if ty == HINGE {
            p.qpos_mut()[adr] = r.uniform(-PI, PI);
        } else if ty == BALL {
            let mut q = [0.0; 4];
            r.randn_into(&mut q);
            p.qpos_mut()[adr..adr + 4].copy_from_slice(&normalized(q));
        } else if ty == FREE {
            let q = normalized([r.rand(), r.rand(), r.rand(), r.rand()]);
            p.qpos_mut()[adr + 3..adr + 7].copy_from_slice(&q);
        }
    }
}
