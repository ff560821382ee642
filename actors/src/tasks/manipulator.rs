//! Planar manipulator (dm_control `suite/manipulator.py`): a planar arm
//! with a two-fingered hand brings a ball or a peg to a target (`bring_*`),
//! or inserts it into a cup or a slot (`insert_*`).
//!
//! As in dm_control, the model is `manipulator.xml` with the props a task
//! does not use removed; here that is done on the XML text.

use super::TaskDef;
use crate::env::{Observation, Task};
use crate::physics::{Physics, PhysicsError};
use crate::rewards::Tolerance;
use raed_policy::random::Random;
use std::f64::consts::PI;
use std::path::Path;

/// Distance (metres) below which a thing is considered close.
const CLOSE: f64 = 0.01;
const CONTROL_TIMESTEP: Option<f64> = Some(0.01);
const TIME_LIMIT: f64 = 10.0;
/// Probability of an object-in-hand initial state.
const P_IN_HAND: f64 = 0.1;
/// Probability of an object-in-target initial state.
const P_IN_TARGET: f64 = 0.1;
const ARM_JOINTS: [&str; 8] = [
    "arm_root",
    "arm_shoulder",
    "arm_elbow",
    "arm_wrist",
    "finger",
    "fingertip",
    "thumb",
    "thumbtip",
];
const ALL_PROPS: [&str; 6] = ["ball", "target_ball", "cup", "peg", "target_peg", "slot"];
const TOUCH_SENSORS: [&str; 5] =
    ["palm_touch", "finger_touch", "thumb_touch", "fingertip_touch", "thumbtip_touch"];

pub static TASKS: [TaskDef; 4] = [
    TaskDef {
        name: "manipulator.bring_ball",
        build: |s| build(s, false, false),
        time_limit: TIME_LIMIT,
        control_timestep: CONTROL_TIMESTEP,
    },
    TaskDef {
        name: "manipulator.bring_peg",
        build: |s| build(s, true, false),
        time_limit: TIME_LIMIT,
        control_timestep: CONTROL_TIMESTEP,
    },
    TaskDef {
        name: "manipulator.insert_ball",
        build: |s| build(s, false, true),
        time_limit: TIME_LIMIT,
        control_timestep: CONTROL_TIMESTEP,
    },
    TaskDef {
        name: "manipulator.insert_peg",
        build: |s| build(s, true, true),
        time_limit: TIME_LIMIT,
        control_timestep: CONTROL_TIMESTEP,
    },
];

fn load_error(reason: String) -> PhysicsError {
    PhysicsError::Load { path: "manipulator.xml".to_string(), reason }
}

/// Byte offset of the end of the tag starting at `start` (one past `>`).
fn tag_end(xml: &str, start: usize) -> Result<usize, PhysicsError> {
    xml[start..]
        .find('>')
        .map(|i| start + i + 1)
        .ok_or_else(|| load_error("unterminated tag".to_string()))
}

/// The value of attribute `name` in the tag text `tag` (`<body a="..">`).
fn attribute<'a>(tag: &'a str, name: &str) -> Option<&'a str> {
    let mut rest = tag;
    while let Some(i) = rest.find(name) {
        let before = rest[..i].chars().last();
        let after = rest[i + name.len()..].trim_start();
        if before.is_some_and(char::is_whitespace) {
            if let Some(v) = after.strip_prefix('=') {
                let v = v.trim_start();
                let quote = v.chars().next()?;
                if quote == '"' || quote == '\'' {
                    let v = &v[1..];
                    return v.find(quote).map(|end| &v[..end]);
                }
            }
        }
        rest = &rest[i + name.len()..];
    }
    None
}

/// `xml` without the first `<body name="name" ...>` element (with all it
/// contains), found by matching nested `<body>`/`</body>` tags; comments
/// are skipped and self-closing `<body .../>` tags are elements of their
/// own. dm_control's `xml_tools.find_element` + `remove` on the parsed tree.
fn remove_body(xml: &str, name: &str) -> Result<String, PhysicsError> {
    let mut start = None; // where the element to remove begins
    let mut depth = 0usize; // open bodies inside it
    let mut i = 0;
    while let Some(off) = xml[i..].find('<') {
        let at = i + off;
        let rest = &xml[at..];
        if rest.starts_with("<!--") {
            i = rest
                .find("-->")
                .map(|e| at + e + 3)
                .ok_or_else(|| load_error("unterminated comment".to_string()))?;
            continue;
        }
        let end = tag_end(xml, at)?;
        let tag = &xml[at..end];
        let is_body_open = tag.starts_with("<body")
            && tag[5..].starts_with(|c: char| c.is_whitespace() || c == '>' || c == '/');
        let self_closing = tag.ends_with("/>");
        if is_body_open {
            match start {
                None if attribute(tag, "name") == Some(name) => {
                    if self_closing {
                        return Ok(format!("{}{}", &xml[..at], &xml[end..]));
                    }
                    start = Some(at);
                    depth = 1;
                }
                Some(_) if !self_closing => depth += 1,
                _ => {}
            }
        } else if tag.starts_with("</body") {
            if let Some(s) = start {
                depth -= 1;
                if depth == 0 {
                    return Ok(format!("{}{}", &xml[..s], &xml[end..]));
                }
            }
        }
        i = end;
    }
    Err(load_error(format!("no complete body named {name:?}")))
}

fn build(
    suite: &Path,
    use_peg: bool,
    insert: bool,
) -> Result<(Physics, Box<dyn Task>), PhysicsError> {
    let (object, target, receptacle) =
        if use_peg { ("peg", "target_peg", "slot") } else { ("ball", "target_ball", "cup") };
    let path = suite.join("manipulator.xml");
    let mut xml = std::fs::read_to_string(&path).map_err(|e| PhysicsError::Load {
        path: path.display().to_string(),
        reason: e.to_string(),
    })?;
    for prop in ALL_PROPS {
        let required = prop == object || prop == target || (insert && prop == receptacle);
        if !required {
            xml = remove_body(&xml, prop)?;
        }
    }
    let physics = Physics::from_xml_text(&xml, suite, "manipulator")?;

    let mut arm = [(0, 0); 8];
    for (a, name) in arm.iter_mut().zip(ARM_JOINTS) {
        let j = physics.joint(name)?;
        *a = (j.qpos, j.dof);
    }
    let mut object_joints = [(0, 0); 3];
    for (o, dim) in object_joints.iter_mut().zip(["x", "z", "y"]) {
        let j = physics.joint(&format!("{object}_{dim}"))?;
        *o = (j.qpos, j.dof);
    }
    let mut touch = [0; 5];
    for (t, name) in touch.iter_mut().zip(TOUCH_SENSORS) {
        *t = physics.sensor(name)?.0;
    }
    let arm_ids: Vec<usize> =
        ARM_JOINTS.iter().map(|n| physics.joint(n).map(|j| j.id)).collect::<Result<_, _>>()?;
    let m = physics.model().ffi();
    let mut arm_range = [(0.0, 0.0); 8];
    for (r, &id) in arm_range.iter_mut().zip(&arm_ids) {
        // SAFETY: id < njnt (a joint found by name); jnt_range has 2·njnt
        // entries.
        *r = unsafe {
            if *m.jnt_limited.add(id) {
                (*m.jnt_range.add(2 * id), *m.jnt_range.add(2 * id + 1))
            } else {
                (-PI, PI)
            }
        };
    }
    let sites = |names: &[&str]| -> Result<Vec<usize>, PhysicsError> {
        names.iter().map(|n| physics.site(n)).collect()
    };
    let reward_sites = if use_peg {
        sites(&[
            "peg_grasp",
            "grasp",
            "peg_pinch",
            "pinch",
            "peg",
            "target_peg",
            "target_peg_tip",
            "peg_tip",
        ])?
    } else {
        sites(&["ball", "target_ball"])?
    };
    let task = Bring {
        use_peg,
        insert,
        arm,
        arm_range,
        finger: physics.joint("finger")?.qpos,
        thumb: physics.joint("thumb")?.qpos,
        object_joints,
        touch,
        hand: physics.body("hand")?,
        object: physics.body(object)?,
        target: physics.body(target)?,
        receptacle: if insert { Some(physics.body(receptacle)?) } else { None },
        grasp: physics.site("grasp")?,
        reward_sites,
    };
    Ok((physics, Box::new(task)))
}

struct Bring {
    use_peg: bool,
    insert: bool,
    /// (qpos address, dof address) of each arm joint, in `ARM_JOINTS` order.
    arm: [(usize, usize); 8],
    /// Sampling range of each arm joint: its limits, or [-π, π].
    arm_range: [(f64, f64); 8],
    finger: usize,
    thumb: usize,
    /// (qpos, dof) addresses of the object's x, z and y joints.
    object_joints: [(usize, usize); 3],
    /// `sensordata` addresses of the touch sensors.
    touch: [usize; 5],
    hand: usize,
    object: usize,
    target: usize,
    receptacle: Option<usize>,
    grasp: usize,
    /// Site pairs whose distances make the reward.
    reward_sites: Vec<usize>,
}

/// Position (x, z) and orientation (qw, qy) of a body.
fn body_2d_pose(p: &Physics, body: usize) -> [f64; 4] {
    let x = p.xpos(body);
    let q = p.xquat(body);
    [x[0], x[2], q[0], q[2]]
}

fn site_distance(p: &Physics, a: usize, b: usize) -> f64 {
    let (a, b) = (p.site_xpos(a), p.site_xpos(b));
    a.iter().zip(&b).map(|(x, y)| (x - y) * (x - y)).sum::<f64>().sqrt()
}

fn is_close(distance: f64) -> f64 {
    Tolerance::bounds(0.0, CLOSE).margin(CLOSE * 2.0).of(distance)
}

impl Task for Bring {
    fn initialize_episode(&mut self, p: &mut Physics, r: &mut Random) -> Result<(), PhysicsError> {
        // Find a collision-free random initial configuration.
        loop {
            // Random arm angles, the hand symmetric.
            for (&(q, _), &(lo, hi)) in self.arm.iter().zip(&self.arm_range) {
                p.qpos_mut()[q] = r.uniform(lo, hi);
            }
            p.qpos_mut()[self.finger] = p.qpos()[self.thumb];

            // Random target location.
            let target_x = r.uniform(-0.4, 0.4);
            let target_z = r.uniform(0.1, 0.4);
            let target_angle = if let (true, Some(rec)) = (self.insert, self.receptacle) {
                let angle = r.uniform(-PI / 3.0, PI / 3.0);
                set_body_2d_pose(p, rec, target_x, target_z, angle);
                angle
            } else {
                r.uniform(-PI, PI)
            };
            set_body_2d_pose(p, self.target, target_x, target_z, target_angle);

            // Random object location: in the hand, at the target, or
            // anywhere (with a random horizontal velocity).
            let (object_x, object_z, object_angle) =
                match r.choice(&[P_IN_HAND, P_IN_TARGET, 1.0 - P_IN_HAND - P_IN_TARGET]) {
                    1 => (target_x, target_z, target_angle),
                    0 => {
                        p.after_reset();
                        let g = p.site_xpos(self.grasp);
                        let m = p.site_xmat(self.grasp);
                        (g[0], g[2], PI - m[6].atan2(m[0]))
                    }
                    _ => {
                        let x = r.uniform(-0.5, 0.5);
                        let z = r.uniform(0.0, 0.7);
                        let angle = r.uniform(0.0, 2.0 * PI);
                        p.qvel_mut()[self.object_joints[0].1] = r.uniform(-5.0, 5.0);
                        (x, z, angle)
                    }
                };
            let q = p.qpos_mut();
            q[self.object_joints[0].0] = object_x;
            q[self.object_joints[1].0] = object_z;
            q[self.object_joints[2].0] = object_angle;

            // Check for collisions.
            p.after_reset();
            if p.ncon() == 0 {
                return Ok(());
            }
        }
    }

    fn observe(&self, p: &Physics, obs: &mut Observation) {
        let mut arm_pos = [0.0; 16];
        for (row, &(q, _)) in arm_pos.chunks_exact_mut(2).zip(&self.arm) {
            let angle = p.qpos()[q];
            row[0] = angle.sin();
            row[1] = angle.cos();
        }
        obs.put("arm_pos", &[8, 2], &arm_pos);
        let arm_vel: Vec<f64> = self.arm.iter().map(|&(_, v)| p.qvel()[v]).collect();
        obs.vector("arm_vel", &arm_vel);
        let touch: Vec<f64> = self.touch.iter().map(|&s| p.sensordata()[s].ln_1p()).collect();
        obs.vector("touch", &touch);
        // Always fully observable, as dm_control's default.
        obs.vector("hand_pos", &body_2d_pose(p, self.hand));
        obs.vector("object_pos", &body_2d_pose(p, self.object));
        let object_vel: Vec<f64> = self.object_joints.iter().map(|&(_, v)| p.qvel()[v]).collect();
        obs.vector("object_vel", &object_vel);
        obs.vector("target_pos", &body_2d_pose(p, self.target));
    }

    fn reward(&self, p: &Physics) -> f64 {
        let close =
            |i: usize| is_close(site_distance(p, self.reward_sites[i], self.reward_sites[i + 1]));
        if self.use_peg {
            let grasping = (close(0) + close(2)) / 2.0;
            let bringing = (close(4) + close(6)) / 2.0;
            bringing.max(grasping / 3.0)
        } else {
            close(0)
        }
    }
}

/// Moves a body (target or receptacle) in the model to (x, z), turned by
/// `angle` about y: body_pos x, z and body_quat qw, qy.
fn set_body_2d_pose(p: &mut Physics, body: usize, x: f64, z: f64, angle: f64) {
    let m = p.model_mut();
    let pos = &mut m.body_pos_mut()[body];
    pos[0] = x;
    pos[2] = z;
    let quat = &mut m.body_quat_mut()[body];
    quat[0] = (angle / 2.0).cos();
    quat[2] = (angle / 2.0).sin();
}

#[cfg(test)]
mod tests {
    use super::remove_body;

    #[test]
    fn removes_a_body_with_nested_and_self_closing_bodies() {
        let xml = r#"<w><!-- <body name="a"> --><body  name="a" pos="0"><body name="b"/><body name="c"><geom/></body></body><body name="d"/></w>"#;
        assert_eq!(
            remove_body(xml, "a").unwrap(),
            r#"<w><!-- <body name="a"> --><body name="d"/></w>"#
        );
        assert_eq!(
            remove_body(xml, "d").unwrap(),
            r#"<w><!-- <body name="a"> --><body  name="a" pos="0"><body name="b"/><body name="c"><geom/></body></body></w>"#
        );
        assert!(remove_body(xml, "e").is_err());
    }
}
