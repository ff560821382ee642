//! Cartpole (dm_control `suite/cartpole.py`): swing up and/or balance an
//! unactuated pole by moving the cart it hangs from.

use super::{load, TaskDef};
use crate::env::{Observation, Task};
use crate::physics::{Physics, PhysicsError};
use crate::rewards::{Sigmoid, Tolerance};
use raed_policy::random::Random;
use std::f64::consts::PI;
use std::path::Path;

const TIME_LIMIT: f64 = 10.0;

pub static TASKS: [TaskDef; 4] = [
    TaskDef {
        name: "cartpole.balance",
        build: |s| build(s, false, false),
        time_limit: TIME_LIMIT,
        control_timestep: None,
    },
    TaskDef {
        name: "cartpole.balance_sparse",
        build: |s| build(s, false, true),
        time_limit: TIME_LIMIT,
        control_timestep: None,
    },
    TaskDef {
        name: "cartpole.swingup",
        build: |s| build(s, true, false),
        time_limit: TIME_LIMIT,
        control_timestep: None,
    },
    TaskDef {
        name: "cartpole.swingup_sparse",
        build: |s| build(s, true, true),
        time_limit: TIME_LIMIT,
        control_timestep: None,
    },
];

fn build(
    suite: &Path,
    swing_up: bool,
    sparse: bool,
) -> Result<(Physics, Box<dyn Task>), PhysicsError> {
    let physics = load(suite, "cartpole.xml")?;
    let slider = physics.joint("slider")?.qpos;
    let hinge = physics.joint("hinge_1")?.qpos;
    // Bodies after the cart: the poles (xmat rows 2.. in dm_control).
    let cart = physics.body("cart")?;
    let poles: Vec<usize> = (cart + 1..physics.model().ffi().nbody as usize).collect();
    Ok((physics, Box::new(Balance { swing_up, sparse, slider, hinge, poles })))
}

struct Balance {
    swing_up: bool,
    sparse: bool,
    slider: usize,
    hinge: usize,
    poles: Vec<usize>,
}

const CART_RANGE: (f64, f64) = (-0.25, 0.25);
const ANGLE_COSINE_RANGE: (f64, f64) = (0.995, 1.0);

impl Balance {
    fn cart_position(&self, p: &Physics) -> f64 {
        p.qpos()[self.slider]
    }
    fn pole_angle_cosines(&self, p: &Physics) -> impl Iterator<Item = f64> + '_ {
        let xm: Vec<f64> = self.poles.iter().map(|&b| p.xmat(b)[8]).collect();
        xm.into_iter()
    }
}

impl Task for Balance {
    fn initialize_episode(&mut self, p: &mut Physics, r: &mut Random) -> Result<(), PhysicsError> {
        let nv = p.nv();
        if self.swing_up {
            let q = p.qpos_mut();
            q[self.slider] = 0.01 * r.randn();
            q[self.hinge] = PI + 0.01 * r.randn();
            for x in &mut q[2..] {
                *x = 0.1 * r.randn();
            }
        } else {
            let q = p.qpos_mut();
            q[self.slider] = r.uniform(-0.1, 0.1);
            for x in &mut q[1..nv] {
                *x = r.uniform(-0.034, 0.034);
            }
        }
        for v in p.qvel_mut() {
            *v = 0.01 * r.randn();
        }
        Ok(())
    }

    fn observe(&self, p: &Physics, obs: &mut Observation) {
        let mut position = vec![self.cart_position(p)];
        for &b in &self.poles {
            let m = p.xmat(b);
            position.push(m[8]); // zz
            position.push(m[2]); // xz
        }
        obs.vector("position", &position);
        obs.vector("velocity", p.qvel());
    }

    fn reward(&self, p: &Physics) -> f64 {
        let cart = self.cart_position(p);
        if self.sparse {
            let cart_in_bounds = Tolerance::bounds(CART_RANGE.0, CART_RANGE.1).of(cart);
            let angle_in_bounds: f64 = self
                .pole_angle_cosines(p)
                .map(|c| Tolerance::bounds(ANGLE_COSINE_RANGE.0, ANGLE_COSINE_RANGE.1).of(c))
                .product();
            cart_in_bounds * angle_in_bounds
        } else {
            let cos: Vec<f64> = self.pole_angle_cosines(p).collect();
            let upright = cos.iter().map(|c| (c + 1.0) / 2.0).sum::<f64>() / cos.len() as f64;
            let centered = (1.0 + Tolerance::bounds(0.0, 0.0).margin(2.0).of(cart)) / 2.0;
            let small_control = Tolerance::bounds(0.0, 0.0)
                .margin(1.0)
                .value_at_margin(0.0)
                .sigmoid(Sigmoid::Quadratic)
                .of(p.ctrl()[0]);
            let small_control = (4.0 + small_control) / 5.0;
            let small_velocity = p.qvel()[1..]
                .iter()
                .map(|&w| Tolerance::bounds(0.0, 0.0).margin(5.0).of(w))
                .fold(f64::INFINITY, f64::min);
            let small_velocity = (1.0 + small_velocity) / 2.0;
            upright * small_control * small_velocity * centered
        }
    }
}
