//! raed's actors: the DeepMind Control Suite's tasks written in Rust on
//! MuJoCo (mujoco-rs, MuJoCo 3.17.0) from the suite's own model files, with
//! state and rendered pixel observations, and the actor processes that run
//! them and publish every step to a raed daemon.
//!
//! - [`env::Env`]: a dm_env-like environment (reset, step, specs) with the
//!   suite's semantics, and the [`raed_client::schema::Schema`] its steps
//!   have.
//! - [`tasks`]: the task table (`cartpole.swingup`, ...).
//! - [`pixels`]: headless CPU rendering of `u8[H,W,3]` frames.
//! - [`params`]: the policy that follows a learner's published parameters
//!   (the policies themselves are `raed-policy`'s).
//! - [`dynamics`]: edits of a task's model parameters (changed dynamics).

pub mod actor;
pub mod cli;
pub mod dynamics;
pub mod env;
pub mod params;
pub mod physics;
pub mod pixels;
pub mod rewards;
pub mod tasks;

pub use env::{Env, EnvConfig, EnvError, StepType, Task, TimeStep};
pub use pixels::PixelConfig;
