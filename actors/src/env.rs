//! A dm_env-like environment: `reset`, `step`, observation and action specs,
//! with the Control Suite's semantics (`dm_control.rl.control.Environment`):
//! action repeat (`n_sub_steps` physics steps per action), a time limit that
//! ends an episode with discount 1 (a truncation), and task terminations
//! with the task's discount (0 for a terminal state).

use crate::physics::{Physics, PhysicsError};
use crate::pixels::{PixelConfig, Pixels};
use crate::tasks::TaskDef;
use raed_client::schema::{DType, Field, Schema};
use raed_policy::random::Random;
pub(crate) use raed_policy::{ActionSpec, Observation};

/// What a task defines: its initial-state distribution, how actions reach
/// the simulation, its observations, reward and termination.
pub trait Task: Send {
    /// Sets the state of a new episode. Runs inside the reset context: the
    /// simulation was reset before and is forwarded (without actuation)
    /// after.
    fn initialize_episode(
        &mut self,
        physics: &mut Physics,
        random: &mut Random,
    ) -> Result<(), PhysicsError>;

    /// Applies an action; by default each element drives one actuator.
    fn before_step(&mut self, action: &[f64], physics: &mut Physics) {
        physics.set_control(action);
    }

    /// Writes the observation fields, always in the same order and shapes.
    fn observe(&self, physics: &Physics, obs: &mut Observation);

    fn reward(&self, physics: &Physics) -> f64;

    /// `Some(discount)` ends the episode (0 for a terminal state).
    fn termination(&self, _physics: &Physics) -> Option<f64> {
        None
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StepType {
    First,
    Mid,
    Last,
}

/// One transition's outcome; the observation is `Env::observation()`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TimeStep {
    pub step_type: StepType,
    /// 0 on `First` (dm_env gives none).
    pub reward: f64,
    /// 1 except on a terminal `Last` step; 1 on `First`.
    pub discount: f64,
}

impl TimeStep {
    pub fn first(&self) -> bool {
        self.step_type == StepType::First
    }
    pub fn last(&self) -> bool {
        self.step_type == StepType::Last
    }
    /// The episode ended in a terminal state (not by its time limit).
    pub fn terminal(&self) -> bool {
        self.last() && self.discount == 0.0
    }
}

#[derive(Clone, Debug, PartialEq, Eq)]
pub struct FieldSpec {
    pub name: String,
    pub shape: Vec<usize>,
}

#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    #[error(transparent)]
    Physics(#[from] PhysicsError),
    #[error("action has {got} elements, the task takes {want}")]
    ActionShape { got: usize, want: usize },
    #[error("action element {index} is not finite ({value})")]
    ActionNotFinite { index: usize, value: f64 },
    #[error("unknown task {0:?}; known: {1}")]
    UnknownTask(String, String),
    #[error("pixels: {0}")]
    Pixels(#[from] crate::pixels::PixelsError),
    #[error("{0}")]
    Config(String),
    #[error(transparent)]
    Edit(#[from] crate::dynamics::EditError),
}

/// How to build an environment.
#[derive(Clone, Debug)]
pub struct EnvConfig {
    pub task: String,
    pub seed: u64,
    /// Overrides the task's time limit (seconds of simulated time).
    pub time_limit: Option<f64>,
    /// Adds a rendered RGB observation `pixels: u8[H,W,3]`.
    pub pixels: Option<PixelConfig>,
    /// Keep the state observations (false: pixels only).
    pub state: bool,
    /// Edits of the model's parameters, applied in order before the first
    /// episode (`dynamics`: changed dynamics).
    pub model_edits: Vec<crate::dynamics::ModelEdit>,
    /// Control steps each action is held for (1: the task's own control
    /// step). One `step` then runs this many control steps, sums their
    /// rewards, multiplies their discounts, and observes (and renders) once,
    /// as PlaNet and DrQ define action repeat; an episode has `1/N` as many
    /// steps.
    pub action_repeat: usize,
}

impl EnvConfig {
    pub fn new(task: &str, seed: u64) -> EnvConfig {
        EnvConfig {
            task: task.to_string(),
            seed,
            time_limit: None,
            pixels: None,
            state: true,
            model_edits: Vec::new(),
            action_repeat: 1,
        }
    }
    pub fn pixels(mut self, p: PixelConfig) -> EnvConfig {
        self.pixels = Some(p);
        self
    }
}

pub struct Env {
    def: &'static TaskDef,
    physics: Physics,
    task: Box<dyn Task>,
    random: Random,
    n_sub_steps: usize,
    action_repeat: usize,
    step_limit: f64,
    step_count: u64,
    reset_next: bool,
    obs: Observation,
    action_spec: ActionSpec,
    action: Vec<f64>,
    renderer: Option<Pixels>,
    state: bool,
    model_changes: Vec<crate::dynamics::Changed>,
}

/// `round(control / physics)`, which must be an integer (dm_control's
/// `compute_n_steps`).
pub fn compute_n_steps(control_timestep: f64, physics_timestep: f64) -> Result<usize, EnvError> {
    if control_timestep < physics_timestep {
        return Err(EnvError::Config(format!(
            "control timestep {control_timestep} is smaller than the physics timestep \
                {physics_timestep}"
        )));
    }
    let r = control_timestep / physics_timestep;
    if (r - r.round()).abs() > 1e-8 {
        return Err(EnvError::Config(format!(
            "control timestep {control_timestep} is not a multiple of the physics timestep \
                {physics_timestep}"
        )));
    }
    Ok(r.round() as usize)
}

impl Env {
    pub fn new(config: &EnvConfig) -> Result<Env, EnvError> {
        let def = crate::tasks::find(&config.task).ok_or_else(|| {
            EnvError::UnknownTask(config.task.clone(), crate::tasks::names().join(", "))
        })?;
        let suite = crate::physics::suite_dir()?;
        let (mut physics, task) = (def.build)(&suite)?;
        let model_changes = crate::dynamics::apply(&mut physics, &config.model_edits)?;
        let n_sub_steps = match def.control_timestep {
            Some(c) => compute_n_steps(c, physics.timestep())?,
            None => 1,
        };
        if config.action_repeat == 0 {
            return Err(EnvError::Config("action repeat must be at least 1".into()));
        }
        let time_limit = config.time_limit.unwrap_or(def.time_limit);
        if time_limit.is_nan() || time_limit <= 0.0 {
            return Err(EnvError::Config(format!("time limit {time_limit} must be positive")));
        }
        let step_limit = if time_limit.is_infinite() {
            f64::INFINITY
        } else {
            time_limit / (physics.timestep() * n_sub_steps as f64)
        };
        if !config.state && config.pixels.is_none() {
            return Err(EnvError::Config(
                "an environment without state observations needs pixels".into(),
            ));
        }
        let action_spec = action_spec_of(&physics);
        let renderer = match &config.pixels {
            Some(p) => Some(Pixels::new(&mut physics, p).map_err(EnvError::Pixels)?),
            None => None,
        };
        let mut env = Env {
            def,
            physics,
            task,
            random: Random::new(config.seed),
            n_sub_steps,
            action_repeat: config.action_repeat,
            step_limit,
            step_count: 0,
            reset_next: true,
            obs: Observation::default(),
            action: vec![0.0; action_spec.len()],
            action_spec,
            renderer,
            state: config.state,
            model_changes,
        };
        // The spec comes from one observation, as in dm_control.
        env.observe()?;
        Ok(env)
    }

    pub fn name(&self) -> &'static str {
        self.def.name
    }

    /// The model values the config's edits changed, in order.
    pub fn model_changes(&self) -> &[crate::dynamics::Changed] {
        &self.model_changes
    }

    /// Starts a new episode.
    pub fn reset(&mut self) -> Result<TimeStep, EnvError> {
        self.reset_next = false;
        self.step_count = 0;
        self.physics.reset();
        self.task.initialize_episode(&mut self.physics, &mut self.random)?;
        self.physics.after_reset();
        self.physics.check_warnings()?;
        self.observe()?;
        Ok(TimeStep { step_type: StepType::First, reward: 0.0, discount: 1.0 })
    }

    /// Applies `action` for `action_repeat` control steps of `n_sub_steps`
    /// physics steps each, stopping early at the episode's end. The reward
    /// is the sum of the control steps' rewards, the discount their product.
    /// After a `Last` step, the next call starts a new episode (like dm_env)
    /// and ignores the action.
    pub fn step(&mut self, action: &[f64]) -> Result<TimeStep, EnvError> {
        if self.reset_next {
            return self.reset();
        }
        if action.len() != self.action_spec.len() {
            return Err(EnvError::ActionShape { got: action.len(), want: self.action_spec.len() });
        }
        if let Some((index, &value)) = action.iter().enumerate().find(|(_, a)| !a.is_finite()) {
            return Err(EnvError::ActionNotFinite { index, value });
        }
        let mut reward = 0.0;
        let mut end = None;
        for _ in 0..self.action_repeat {
            self.task.before_step(action, &mut self.physics);
            if let Err(e) = self.physics.step(self.n_sub_steps) {
                self.reset_next = true;
                return Err(e.into());
            }
            reward += self.task.reward(&self.physics);
            self.step_count += 1;
            end = if self.step_count as f64 >= self.step_limit {
                Some(1.0)
            } else {
                self.task.termination(&self.physics)
            };
            if end.is_some() {
                break;
            }
        }
        self.observe()?;
        Ok(match end {
            Some(d) => {
                self.reset_next = true;
                TimeStep { step_type: StepType::Last, reward, discount: d }
            }
            None => TimeStep { step_type: StepType::Mid, reward, discount: 1.0 },
        })
    }

    /// `step` with an `f32` action (what the schema stores).
    pub fn step_f32(&mut self, action: &[f32]) -> Result<TimeStep, EnvError> {
        let mut a = std::mem::take(&mut self.action);
        a.clear();
        a.extend(action.iter().map(|&x| x as f64));
        let r = self.step(&a);
        self.action = a;
        r
    }

    fn observe(&mut self) -> Result<(), EnvError> {
        self.obs.begin();
        self.task.observe(&self.physics, &mut self.obs);
        if let Some(r) = self.renderer.as_mut() {
            let frame = self.obs.pixels.get_or_insert_with(Vec::new);
            r.render(&mut self.physics, frame).map_err(EnvError::Pixels)?;
        }
        Ok(())
    }

    /// Re-derives the observation from the current simulation state (after
    /// the state was set from outside, e.g. by a comparison test).
    pub fn refresh_observation(&mut self) -> Result<(), EnvError> {
        self.observe()
    }

    pub fn observation(&self) -> &Observation {
        &self.obs
    }

    /// The state fields as the task defines them (dm_control's spec).
    pub fn observation_spec(&self) -> Vec<FieldSpec> {
        (0..self.obs.len())
            .map(|i| FieldSpec {
                name: self.obs.names()[i].to_string(),
                shape: self.obs.shape(i).to_vec(),
            })
            .collect()
    }

    pub fn action_spec(&self) -> &ActionSpec {
        &self.action_spec
    }

    /// The schema of this environment's steps for the daemon: each state
    /// field as `f32` (unless pixels only), `pixels: u8[H,W,3]` when
    /// rendering, `action: f32[A]`, scalar reward and discount.
    pub fn schema(&self) -> Schema {
        let mut fields = Vec::new();
        if self.state {
            for s in self.observation_spec() {
                fields.push(Field::new(s.name, DType::F32, &s.shape));
            }
        }
        if let Some(r) = &self.renderer {
            fields.push(Field::new("pixels", DType::U8, &[r.height(), r.width(), 3]));
        }
        Schema::new(fields, (DType::F32, &[self.action_spec.len()]))
            .expect("an environment's schema is valid")
    }

    /// Whether the state fields are part of the schema.
    pub fn has_state(&self) -> bool {
        self.state
    }

    pub fn physics(&self) -> &Physics {
        &self.physics
    }

    pub fn physics_mut(&mut self) -> &mut Physics {
        &mut self.physics
    }

    pub fn n_sub_steps(&self) -> usize {
        self.n_sub_steps
    }

    pub fn control_timestep(&self) -> f64 {
        self.physics.timestep() * self.n_sub_steps as f64
    }

    /// Control steps per episode at the time limit (an episode has
    /// `ceil(step_limit / action_repeat)` calls of `step`).
    pub fn step_limit(&self) -> f64 {
        self.step_limit
    }

    /// Control steps each action is held for.
    pub fn action_repeat(&self) -> usize {
        self.action_repeat
    }

    pub fn random(&mut self) -> &mut Random {
        &mut self.random
    }
}

fn action_spec_of(physics: &Physics) -> ActionSpec {
    let m = physics.model().ffi();
    let nu = physics.nu();
    let mut minimum = vec![f64::NEG_INFINITY; nu];
    let mut maximum = vec![f64::INFINITY; nu];
    for i in 0..nu {
        // SAFETY: i < nu; ctrlrange has 2·nu entries.
        let limited = unsafe { *m.actuator_ctrllimited.add(i) };
        if limited {
            // SAFETY: as above, entries 2i and 2i + 1 < 2·nu.
            unsafe {
                minimum[i] = *m.actuator_ctrlrange.add(2 * i);
                maximum[i] = *m.actuator_ctrlrange.add(2 * i + 1);
            }
        }
    }
    ActionSpec { minimum, maximum }
}
