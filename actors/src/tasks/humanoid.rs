//! Humanoid (dm_control `suite/humanoid.py`): a 21-joint humanoid rewarded
//! for standing (`stand`) and for moving at a target speed (`walk`, `run`),
//! with egocentric feature observations.

use super::randomizers::randomize_limited_and_rotational_joints;
use super::{load, TaskDef};
use crate::env::{Observation, Task};
use crate::physics::{Physics, PhysicsError};
use crate::rewards::{Sigmoid, Tolerance};
use raed_policy::random::Random;
use std::path::Path;

const TIME_LIMIT: f64 = 25.0;
const CONTROL_TIMESTEP: Option<f64> = Some(0.025);

/// Minimal head height to be considered standing.
const STAND_HEIGHT: f64 = 1.4;
const WALK_SPEED: f64 = 1.0;
const RUN_SPEED: f64 = 10.0;

pub static TASKS: [TaskDef; 3] = [
    TaskDef {
        name: "humanoid.stand",
        build: |s| build(s, 0.0),
        time_limit: TIME_LIMIT,
        control_timestep: CONTROL_TIMESTEP,
    },
    TaskDef {
        name: "humanoid.walk",
        build: |s| build(s, WALK_SPEED),
        time_limit: TIME_LIMIT,
        control_timestep: CONTROL_TIMESTEP,
    },
    TaskDef {
        name: "humanoid.run",
        build: |s| build(s, RUN_SPEED),
        time_limit: TIME_LIMIT,
        control_timestep: CONTROL_TIMESTEP,
    },
];

fn build(suite: &Path, move_speed: f64) -> Result<(Physics, Box<dyn Task>), PhysicsError> {
    let physics = load(suite, "humanoid.xml")?;
    let extremities = [
        physics.body("left_hand")?,
        physics.body("left_foot")?,
        physics.body("right_hand")?,
        physics.body("right_foot")?,
    ];
    let task = Humanoid {
        move_speed,
        torso: physics.body("torso")?,
        head: physics.body("head")?,
        extremities,
        subtreelinvel: physics.sensor("torso_subtreelinvel")?.0,
    };
    Ok((physics, Box::new(task)))
}

struct Humanoid {
    /// 0: reward standing still; otherwise the target horizontal speed.
    move_speed: f64,
    torso: usize,
    head: usize,
    /// Left hand, left foot, right hand, right foot.
    extremities: [usize; 4],
    /// Address of the torso's subtree linear velocity in `sensordata`.
    subtreelinvel: usize,
}

impl Humanoid {
    fn torso_upright(&self, p: &Physics) -> f64 {
        p.xmat(self.torso)[8]
    }
    fn head_height(&self, p: &Physics) -> f64 {
        p.xpos(self.head)[2]
    }
    fn center_of_mass_velocity<'a>(&self, p: &'a Physics) -> &'a [f64] {
        &p.sensordata()[self.subtreelinvel..self.subtreelinvel + 3]
    }
    /// End effector positions in the torso's frame.
    fn extremities(&self, p: &Physics) -> [f64; 12] {
        let frame = p.xmat(self.torso);
        let torso = p.xpos(self.torso);
        let mut out = [0.0; 12];
        for (o, &b) in out.chunks_exact_mut(3).zip(&self.extremities) {
            let x = p.xpos(b);
            let v = [x[0] - torso[0], x[1] - torso[1], x[2] - torso[2]];
            // The row vector v times the frame matrix.
            for (j, oj) in o.iter_mut().enumerate() {
                *oj = v[0] * frame[j] + v[1] * frame[3 + j] + v[2] * frame[6 + j];
            }
        }
        out
    }
}

impl Task for Humanoid {
    fn initialize_episode(&mut self, p: &mut Physics, r: &mut Random) -> Result<(), PhysicsError> {
        // Find a collision-free random initial configuration.
        loop {
            randomize_limited_and_rotational_joints(p, r);
            p.after_reset();
            if p.ncon() == 0 {
                return Ok(());
            }
        }
    }

    fn observe(&self, p: &Physics, obs: &mut Observation) {
        // The joint angles skip the free root joint's 7 coordinates.
        obs.vector("joint_angles", &p.qpos()[7..]);
        obs.scalar("head_height", self.head_height(p));
        obs.vector("extremities", &self.extremities(p));
        let m = p.xmat(self.torso);
        obs.vector("torso_vertical", &[m[6], m[7], m[8]]);
        obs.vector("com_velocity", self.center_of_mass_velocity(p));
        obs.vector("velocity", p.qvel());
    }

    fn reward(&self, p: &Physics) -> f64 {
        let standing = Tolerance::bounds(STAND_HEIGHT, f64::INFINITY)
            .margin(STAND_HEIGHT / 4.0)
            .of(self.head_height(p));
        let upright = Tolerance::bounds(0.9, f64::INFINITY)
            .sigmoid(Sigmoid::Linear)
            .margin(1.9)
            .value_at_margin(0.0)
            .of(self.torso_upright(p));
        let stand_reward = standing * upright;
        let ctrl = p.ctrl();
        let small_control = ctrl
            .iter()
            .map(|&u| {
                Tolerance::bounds(0.0, 0.0)
                    .margin(1.0)
                    .value_at_margin(0.0)
                    .sigmoid(Sigmoid::Quadratic)
                    .of(u)
            })
            .sum::<f64>()
            / ctrl.len() as f64;
        let small_control = (4.0 + small_control) / 5.0;
        let v = self.center_of_mass_velocity(p);
        if self.move_speed == 0.0 {
            let dont_move = (Tolerance::bounds(0.0, 0.0).margin(2.0).of(v[0])
                + Tolerance::bounds(0.0, 0.0).margin(2.0).of(v[1]))
                / 2.0;
            small_control * stand_reward * dont_move
        } else {
            let com_velocity = (v[0] * v[0] + v[1] * v[1]).sqrt();
            let r#move = Tolerance::bounds(self.move_speed, f64::INFINITY)
                .margin(self.move_speed)
                .value_at_margin(0.0)
                .sigmoid(Sigmoid::Linear)
                .of(com_velocity);
            let r#move = (5.0 * r#move + 1.0) / 6.0;
            small_control * stand_reward * r#move
        }
    }
}
