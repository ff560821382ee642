//! Initial-state randomisation shared by several domains (dm_control
//! `suite/utils/randomizers.py`).

use crate::physics::Physics;
use mujoco_rs::prelude::MjtJoint;
use mujoco_rs::wrappers::fun::mju_axis_angle_2_quat;
use raed_policy::random::Random;
use std::f64::consts::PI;

/// A random rotation about a uniformly random axis by an angle uniform in
/// `[0, limit)` (`random_limited_quaternion`).
fn random_limited_quaternion(random: &mut Random, limit: f64) -> [f64; 4] {
    let mut axis = [0.0; 3];
    random.randn_into(&mut axis);
    let norm = axis.iter().map(|a| a * a).sum::<f64>().sqrt();
    for a in &mut axis {
        *a /= norm;
    }
    let angle = random.rand() * limit;
    let mut quat = [0.0; 4];
    mju_axis_angle_2_quat(&mut quat, &axis, angle);
    quat
}

fn normalized(mut q: [f64; 4]) -> [f64; 4] {
    let norm = q.iter().map(|a| a * a).sum::<f64>().sqrt();
    for a in &mut q {
        *a /= norm;
    }
    q
}

/// `randomize_limited_and_rotational_joints`: limited hinges and slides
/// uniformly in their range, unlimited hinges uniformly in `[-π, π)`,
/// limited balls in a sector of the rotations, unlimited balls uniformly on
/// the unit 3-sphere, and free joints' orientations from the (non-uniform)
/// normalised `rand(4)` that dm_control keeps for its benchmarks; free
/// joints' positions are left alone. Joints are visited in model order, so
/// the draws come in dm_control's order.
pub(crate) fn randomize_limited_and_rotational_joints(physics: &mut Physics, random: &mut Random) {
    let njnt = physics.model().ffi().njnt as usize;
    for j in 0..njnt {
        let (ty, limited, range, adr) = {
            let m = physics.model();
            (m.jnt_type()[j], m.jnt_limited()[j], m.jnt_range()[j], m.jnt_qposadr()[j] as usize)
        };
        let qpos = physics.qpos_mut();
        match (ty, limited) {
            (MjtJoint::mjJNT_HINGE | MjtJoint::mjJNT_SLIDE, true) => {
                qpos[adr] = random.uniform(range[0], range[1])
            }
            (MjtJoint::mjJNT_BALL, true) => {
                qpos[adr..adr + 4].copy_from_slice(&random_limited_quaternion(random, range[1]))
            }
            (MjtJoint::mjJNT_HINGE, false) => qpos[adr] = random.uniform(-PI, PI),
            (MjtJoint::mjJNT_BALL, false) => {
                let mut q = [0.0; 4];
                random.randn_into(&mut q);
                qpos[adr..adr + 4].copy_from_slice(&normalized(q));
            }
            (MjtJoint::mjJNT_FREE, false) => {
                let q = [random.rand(), random.rand(), random.rand(), random.rand()];
                qpos[adr + 3..adr + 7].copy_from_slice(&normalized(q));
            }
            _ => {}
        }
    }
}
