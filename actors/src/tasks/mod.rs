//! The Control Suite tasks, written in Rust on the suite's own model files.
//! Each domain module lists its tasks in a `TASKS` table; `all()` is every
//! task, by its dm_control name (`domain.task`).

use crate::env::Task;
use crate::physics::{Physics, PhysicsError};
use std::path::Path;

pub mod ball_in_cup;
pub mod cartpole;
pub mod cheetah;
pub mod humanoid;
pub mod manipulator;
pub mod pendulum;
pub mod point_mass;
mod randomizers;
pub mod reacher;
pub mod walker;

/// A loaded model and its task.
pub type Built = (Physics, Box<dyn Task>);

/// How to build one task.
pub struct TaskDef {
    /// `domain.task`, as dm_control's `suite.load(domain, task)`.
    pub name: &'static str,
    /// Loads the model from the suite directory and makes the task.
    pub build: fn(&Path) -> Result<Built, PhysicsError>,
    /// Seconds of simulated time per episode.
    pub time_limit: f64,
    /// Seconds per action (action repeat = control / physics timestep);
    /// `None`: one physics step per action.
    pub control_timestep: Option<f64>,
}

pub fn all() -> impl Iterator<Item = &'static TaskDef> {
    cartpole::TASKS
        .iter()
        .chain(pendulum::TASKS.iter())
        .chain(point_mass::TASKS.iter())
        .chain(reacher::TASKS.iter())
        .chain(ball_in_cup::TASKS.iter())
        .chain(cheetah::TASKS.iter())
        .chain(walker::TASKS.iter())
        .chain(manipulator::TASKS.iter())
        .chain(humanoid::TASKS.iter())
}

pub fn find(name: &str) -> Option<&'static TaskDef> {
    all().find(|t| t.name == name)
}

pub fn names() -> Vec<&'static str> {
    all().map(|t| t.name).collect()
}

/// Loads `<suite>/<file>` as it is.
pub fn load(suite: &Path, file: &str) -> Result<Physics, PhysicsError> {
    Physics::from_xml(&suite.join(file))
}
