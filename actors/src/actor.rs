//! An actor process's work: run one or more environments with a policy and
//! publish every training step to a daemon experiment through the client's
//! writer, with evaluation episodes on a schedule (not published unless
//! asked) and a JSON line per episode.
//!
//! Steps follow the RLDS layout of the archive: step `t` holds `o_t`, the
//! action taken there and the reward and discount that followed; an
//! episode's last step holds only its final observation. A time limit ends
//! an episode as truncated, a task termination as terminal.

use crate::env::{Env, EnvConfig, EnvError, TimeStep};
use crate::params::ParamsPolicy;
use crate::pixels::PixelConfig;
use raed_client::archive::EpisodeEnd;
use raed_client::ipc::actor::ActorWriter;
use raed_client::ipc::control::{Control, ControlRequest, ExperimentSpec, RateLimits};
use raed_client::ipc::params::ParamsReader;
use raed_client::rng::derive_seed;
use raed_policy::{Decoder, MlpPolicy, Noisy, Policy, PolicyError, RandomPolicy};
use std::io::Write;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Where actions come from.
#[derive(Clone, Debug, PartialEq)]
pub enum PolicyChoice {
    /// Uniform in the action bounds.
    Random,
    /// A policy file (the portable MLP format, e.g. a linear policy).
    File(PathBuf),
    /// The newest parameters on the experiment's params channel (uniform
    /// random until the first arrive).
    Params,
}

#[derive(Clone, Debug)]
pub struct ActorOptions {
    pub root: PathBuf,
    pub experiment: String,
    pub task: String,
    pub seed: u64,
    pub pixels: Option<PixelConfig>,
    /// Keep the state observations beside the pixels.
    pub state: bool,
    pub envs: usize,
    /// Training episodes to run (in total over the environments).
    pub episodes: Option<u64>,
    /// Training steps to run (in total); open episodes end truncated.
    pub steps: Option<u64>,
    pub time_limit: Option<f64>,
    /// Edits of the model's parameters (`dynamics`), in every environment.
    pub model_edits: Vec<crate::dynamics::ModelEdit>,
    /// Control steps each action is held for (`EnvConfig::action_repeat`).
    pub action_repeat: usize,
    pub policy: PolicyChoice,
    /// Gaussian exploration noise, per half-range of each action.
    pub noise: f64,
    /// After every `eval_every` training episodes of an environment, run
    /// `eval_episodes` evaluation episodes there (0: never).
    pub eval_every: u64,
    pub eval_episodes: u64,
    /// Publish evaluation episodes too (by default they are only reported).
    pub publish_eval: bool,
    /// Check for new policy parameters every this many steps.
    pub refresh_steps: u64,
    /// With a params policy: wait up to this long for the first parameters
    /// before acting (instead of acting randomly until they arrive).
    pub wait_params: Option<Duration>,
    /// Create the experiment (online data only, no replay) with this task's
    /// schema when it is missing.
    pub create: bool,
    /// Run the environments without a daemon (nothing is published).
    pub no_publish: bool,
    /// Print a JSON line per episode.
    pub episode_lines: bool,
}

impl ActorOptions {
    pub fn new(root: PathBuf, experiment: &str, task: &str) -> ActorOptions {
        ActorOptions {
            root,
            experiment: experiment.to_string(),
            task: task.to_string(),
            seed: 0,
            pixels: None,
            state: true,
            envs: 1,
            episodes: None,
            steps: None,
            time_limit: None,
            model_edits: Vec::new(),
            action_repeat: 1,
            policy: PolicyChoice::Random,
            noise: 0.0,
            eval_every: 0,
            eval_episodes: 1,
            publish_eval: false,
            refresh_steps: 100,
            wait_params: None,
            create: false,
            no_publish: false,
            episode_lines: true,
        }
    }

    fn env_config(&self, i: usize) -> EnvConfig {
        EnvConfig {
            task: self.task.clone(),
            seed: derive_seed(self.seed, &format!("env-{i}")),
            time_limit: self.time_limit,
            pixels: self.pixels.clone(),
            state: self.state,
            model_edits: self.model_edits.clone(),
            action_repeat: self.action_repeat,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ActorError {
    #[error(transparent)]
    Env(#[from] EnvError),
    #[error(transparent)]
    Policy(#[from] PolicyError),
    #[error(transparent)]
    Ipc(#[from] raed_client::ipc::IpcError),
    #[error("{0}")]
    Other(String),
}

/// What a run did.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct ActorSummary {
    pub task: String,
    pub envs: usize,
    /// Training steps (transitions) taken and published.
    pub steps: u64,
    pub episodes: u64,
    pub eval_episodes: u64,
    pub eval_steps: u64,
    pub mean_return: Option<f64>,
    pub mean_eval_return: Option<f64>,
    pub seconds: f64,
    /// Environment steps per second, training and evaluation together.
    pub steps_per_s: f64,
    pub policy_version: Option<u64>,
}

/// Set by SIGINT or SIGTERM once [`stop_on_signals`] registered them.
static STOP: std::sync::LazyLock<std::sync::Arc<AtomicBool>> =
    std::sync::LazyLock::new(Default::default);

/// SIGINT and SIGTERM end the run cleanly: open episodes are truncated and
/// every published step reaches the daemon.
pub fn stop_on_signals() -> std::io::Result<()> {
    for signal in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(signal, std::sync::Arc::clone(&STOP))?;
    }
    Ok(())
}

struct Slot<'d> {
    env: Env,
    writer: Option<ActorWriter>,
    policy: Box<dyn Policy + 'd>,
    action: Vec<f32>,
    /// Column → observation field (`None`: pixels).
    columns: Vec<Option<usize>>,
    ret: f64,
    len: u64,
    eval: bool,
    eval_left: u64,
    train_done: u64,
    active: bool,
}

impl Slot<'_> {
    /// Takes the newest params (for a policy of the learner's) and tells
    /// the writer which version acts from now on: the daemon's policy lag.
    fn refresh(&mut self) -> Result<Option<u64>, ActorError> {
        let v = self.policy.refresh()?;
        if let Some(w) = self.writer.as_mut() {
            w.set_policy_version(v);
        }
        Ok(v)
    }
}

fn write_observation(
    slot: &mut raed_client::ipc::actor::StepSlot<'_>,
    columns: &[Option<usize>],
    env: &Env,
) {
    let obs = env.observation();
    for (c, field) in columns.iter().enumerate() {
        let dst = slot.column(c);
        match field {
            Some(i) => {
                for (d, &v) in dst.chunks_exact_mut(4).zip(obs.values(*i)) {
                    d.copy_from_slice(&(v as f32).to_le_bytes());
                }
            }
            None => dst.copy_from_slice(obs.pixels.as_deref().expect("the environment renders")),
        }
    }
}

/// Env `i`'s slot: its environment, its writer (unless `--no-publish`:
/// `control` is `None`) checked against the experiment's schema, and its
/// policy (random, a policy file, or the learner's params), noisy with
/// `--noise`.
fn open_slot<'d>(
    opts: &ActorOptions,
    decode: &'d Decoder,
    control: Option<&Control>,
    i: usize,
) -> Result<Slot<'d>, ActorError> {
    let env = Env::new(&opts.env_config(i))?;
    let schema = env.schema();
    let writer = match control {
        Some(c) => {
            let w = open_writer(c, opts, &schema)?;
            w.schema().check_compatible(&schema).map_err(|e| {
                ActorError::Other(format!(
                    "experiment {:?} does not take {} steps: {e} (its schema: {}; this task's: \
                        {schema})",
                    opts.experiment,
                    opts.task,
                    w.schema()
                ))
            })?;
            Some(w)
        }
        None => None,
    };
    let columns = schema
        .observations
        .iter()
        .map(|f| env.observation().names().iter().position(|n| *n == f.name))
        .collect();
    let pseed = derive_seed(opts.seed, &format!("policy-{i}"));
    let random = || RandomPolicy::new(env.action_spec(), pseed);
    let base: Box<dyn Policy> = match &opts.policy {
        PolicyChoice::Random => Box::new(random()?),
        PolicyChoice::File(path) => {
            let blob = read_policy_file(path)?;
            Box::new(MlpPolicy::decode(&blob)?.bind(env.observation(), env.action_spec(), pseed)?)
        }
        PolicyChoice::Params => {
            let reader = ParamsReader::open(&opts.root, &opts.experiment)?;
            Box::new(ParamsPolicy::new(
                reader,
                decode,
                Box::new(random()?),
                env.observation(),
                env.action_spec(),
                pseed,
            ))
        }
    };
    let policy: Box<dyn Policy> = if opts.noise > 0.0 {
        Box::new(Noisy::new(base, opts.noise, env.action_spec(), derive_seed(pseed, "noise")))
    } else {
        base
    };
    let na = env.action_spec().len();
    Ok(Slot {
        env,
        writer,
        policy,
        action: vec![0.0; na],
        columns,
        ret: 0.0,
        len: 0,
        eval: false,
        eval_left: 0,
        train_done: 0,
        active: false,
    })
}

/// Waits up to `wait` until every slot's policy has the learner's params.
fn wait_for_params(
    slots: &mut [Slot<'_>],
    opts: &ActorOptions,
    wait: Duration,
) -> Result<(), ActorError> {
    let until = Instant::now() + wait;
    for s in slots.iter_mut() {
        while s.refresh()?.is_none() {
            if Instant::now() > until {
                return Err(ActorError::Other(format!(
                    "no policy parameters on {:?} within {wait:?}",
                    opts.experiment
                )));
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }
    Ok(())
}

/// One step of slot `s`: its policy acts, its env steps; with `publish`,
/// the observation, action, reward and discount are written in place in
/// the writer's chunk. The outer error is the writer's, the inner the
/// env's.
fn act(s: &mut Slot<'_>, publish: bool) -> Result<Result<TimeStep, EnvError>, ActorError> {
    let explore = !s.eval;
    if !publish {
        s.policy.act(s.env.observation(), explore, &mut s.action);
        return Ok(s.env.step_f32(&s.action));
    }
    let Slot { env, writer, policy, action, columns, .. } = s;
    let w = writer.as_mut().expect("publishing");
    let mut slot = w.next_step()?;
    write_observation(&mut slot, columns, env);
    policy.act(env.observation(), explore, action);
    let na = columns.len();
    for (d, &a) in slot.column(na).chunks_exact_mut(4).zip(action.iter()) {
        d.copy_from_slice(&a.to_le_bytes());
    }
    let r = env.step_f32(action);
    if let Ok(ts) = &r {
        slot.column(na + 1).copy_from_slice(&(ts.reward as f32).to_le_bytes());
        slot.column(na + 2).copy_from_slice(&(ts.discount as f32).to_le_bytes());
    }
    Ok(r)
}

/// The returns of a run's episodes, training and evaluation apart.
#[derive(Default)]
struct Returns {
    train: Vec<f64>,
    eval: Vec<f64>,
}

/// Slot `i`'s episode ended (`end`) at the step just taken: the final
/// observation written, the counts and returns kept, an evaluation
/// scheduled every `--eval-every` training episodes. Returns the
/// episode's line for `--episode-lines`.
fn episode_ended(
    s: &mut Slot<'_>,
    i: usize,
    end: EpisodeEnd,
    publish: bool,
    opts: &ActorOptions,
    summary: &mut ActorSummary,
    returns: &mut Returns,
) -> Result<Option<String>, ActorError> {
    if publish {
        finish(s, end)?;
    }
    s.active = false;
    if s.eval {
        s.eval_left -= 1;
        summary.eval_episodes += 1;
        returns.eval.push(s.ret);
    } else {
        s.train_done += 1;
        summary.episodes += 1;
        returns.train.push(s.ret);
        if opts.eval_every > 0 && s.train_done % opts.eval_every == 0 {
            s.eval_left = opts.eval_episodes;
        }
    }
    Ok(opts.episode_lines.then(|| {
        serde_json::json!({
            "event": "episode", "env": i, "eval": s.eval, "return": s.ret, "steps": s.len,
            "end": if end == EpisodeEnd::Terminal { "terminal" } else { "truncated" },
            "policy_version": summary.policy_version,
        })
        .to_string()
    }))
}

/// Runs the actor. `decode` turns published parameter blobs into policies
/// (`policy::decode_builtin` knows the portable MLP; a learner crate passes
/// its own).
pub fn run(
    opts: &ActorOptions,
    decode: &Decoder,
    mut out: impl Write,
) -> Result<ActorSummary, ActorError> {
    if opts.envs == 0 {
        return Err(ActorError::Other("--envs must be at least 1".into()));
    }
    if opts.no_publish && opts.policy == PolicyChoice::Params {
        return Err(ActorError::Other("a params policy needs a daemon (drop --no-publish)".into()));
    }
    let control = if opts.no_publish { None } else { Some(Control::connect(&opts.root)?) };
    let mut slots = (0..opts.envs)
        .map(|i| open_slot(opts, decode, control.as_ref(), i))
        .collect::<Result<Vec<_>, _>>()?;
    drop(control);

    let mut summary =
        ActorSummary { task: opts.task.clone(), envs: opts.envs, ..Default::default() };
    let mut returns = Returns::default();
    let mut started = 0u64;
    let mut since_refresh = 0u64;
    let start = Instant::now();
    for s in slots.iter_mut() {
        summary.policy_version = s.refresh()?.or(summary.policy_version);
    }
    if let (PolicyChoice::Params, Some(wait)) = (&opts.policy, opts.wait_params) {
        wait_for_params(&mut slots, opts, wait)?;
        summary.policy_version = slots[0].refresh()?.or(summary.policy_version);
    }
    loop {
        let stopping =
            STOP.load(Ordering::SeqCst) || opts.steps.is_some_and(|n| summary.steps >= n);
        let mut any = false;
        for (i, s) in slots.iter_mut().enumerate() {
            if !s.active {
                if stopping || (s.eval_left == 0 && opts.episodes.is_some_and(|n| started >= n)) {
                    continue;
                }
                s.eval = s.eval_left > 0;
                if !s.eval {
                    started += 1;
                }
                s.env.reset()?;
                s.active = true;
                s.ret = 0.0;
                s.len = 0;
            }
            any = true;
            let publish = s.writer.is_some() && (!s.eval || opts.publish_eval);
            if stopping {
                // Truncate: the current observation is the final one.
                if publish {
                    finish(s, EpisodeEnd::Truncated)?;
                }
                s.active = false;
                continue;
            }
            let ts = match act(s, publish)? {
                Ok(ts) => ts,
                Err(EnvError::Physics(e)) => {
                    // A diverged simulation: the step just begun holds the
                    // last valid observation and ends the episode.
                    eprintln!("rae-actor: env {i}: {e}; episode truncated");
                    if publish {
                        s.writer
                            .as_mut()
                            .expect("publishing")
                            .end_episode(EpisodeEnd::Truncated)?;
                    }
                    s.active = false;
                    continue;
                }
                Err(e) => return Err(e.into()),
            };
            s.ret += ts.reward;
            s.len += 1;
            if s.eval {
                summary.eval_steps += 1;
            } else {
                summary.steps += 1;
                since_refresh += 1;
            }
            if ts.last() {
                let end = if ts.terminal() { EpisodeEnd::Terminal } else { EpisodeEnd::Truncated };
                if let Some(line) =
                    episode_ended(s, i, end, publish, opts, &mut summary, &mut returns)?
                {
                    let _ = writeln!(out, "{line}");
                }
            }
        }
        if !any {
            break;
        }
        if opts.refresh_steps > 0 && since_refresh >= opts.refresh_steps {
            since_refresh = 0;
            for s in slots.iter_mut() {
                summary.policy_version = s.refresh()?.or(summary.policy_version);
            }
        }
    }
    for s in slots {
        if let Some(w) = s.writer {
            w.close()?;
        }
    }
    let mean =
        |v: &[f64]| if v.is_empty() { None } else { Some(v.iter().sum::<f64>() / v.len() as f64) };
    summary.mean_return = mean(&returns.train);
    summary.mean_eval_return = mean(&returns.eval);
    summary.seconds = start.elapsed().as_secs_f64();
    summary.steps_per_s = (summary.steps + summary.eval_steps) as f64 / summary.seconds.max(1e-9);
    Ok(summary)
}

/// Writes the final observation and ends the episode.
fn finish(s: &mut Slot<'_>, end: EpisodeEnd) -> Result<(), ActorError> {
    let w = s.writer.as_mut().expect("publishing");
    let mut slot = w.next_step()?;
    write_observation(&mut slot, &s.columns, &s.env);
    drop(slot);
    w.end_episode(end)?;
    Ok(())
}

/// Opens a writer on the experiment; with `create`, first creates it with
/// the task's schema if it does not exist (several actors may race to).
fn open_writer(
    control: &Control,
    opts: &ActorOptions,
    schema: &raed_client::schema::Schema,
) -> Result<ActorWriter, ActorError> {
    match ActorWriter::connect(control, &opts.experiment) {
        Ok(w) => Ok(w),
        Err(e) if opts.create => {
            let spec = ExperimentSpec {
                name: opts.experiment.clone(),
                task: opts.task.clone(),
                algorithm: String::new(),
                seed: opts.seed,
                tags: Vec::new(),
                schema: schema.clone(),
                ring_capacity: 100_000,
                selection: Default::default(),
                schedule: raed_client::mix::Schedule::OnlineOnly,
                rate: RateLimits::default(),
                chunk_steps: 32,
                model_edits: opts.model_edits.iter().map(|e| e.to_string()).collect(),
                action_repeat: u32::try_from(opts.action_repeat).unwrap_or(u32::MAX),
            };
            if let Err(ce) = control.call(&ControlRequest::CreateExperiment(spec)) {
                // Another actor may have created it meanwhile.
                std::thread::sleep(Duration::from_millis(50));
                return ActorWriter::connect(control, &opts.experiment).map_err(|e2| {
                    ActorError::Other(format!(
                        "cannot open {:?} ({e}) nor create it ({ce}): {e2}",
                        opts.experiment
                    ))
                });
            }
            Ok(ActorWriter::connect(control, &opts.experiment)?)
        }
        Err(e) => Err(e.into()),
    }
}

/// Largest policy file taken (a portable MLP of this size has some 60
/// million weights, beyond any actor's network here).
pub const MAX_POLICY_BYTES: u64 = 256 << 20;

/// Reads a policy file: a regular file of at most [`MAX_POLICY_BYTES`]
/// (not a device or a pipe that never ends).
pub fn read_policy_file(path: &std::path::Path) -> Result<Vec<u8>, ActorError> {
    use std::io::Read;
    let err =
        |what: String| ActorError::Other(format!("cannot read policy {}: {what}", path.display()));
    let f = std::fs::File::open(path).map_err(|e| err(e.to_string()))?;
    let md = f.metadata().map_err(|e| err(e.to_string()))?;
    if !md.is_file() {
        return Err(err("not a regular file".into()));
    }
    if md.len() > MAX_POLICY_BYTES {
        return Err(err(format!(
            "{} bytes, more than the {MAX_POLICY_BYTES} a policy may have",
            md.len()
        )));
    }
    let mut blob = Vec::with_capacity(md.len() as usize);
    f.take(MAX_POLICY_BYTES + 1).read_to_end(&mut blob).map_err(|e| err(e.to_string()))?;
    if blob.len() as u64 > MAX_POLICY_BYTES {
        return Err(err(format!("it grew past the {MAX_POLICY_BYTES} bytes a policy may have")));
    }
    Ok(blob)
}
