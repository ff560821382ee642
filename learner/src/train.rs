//! The training loop of a learner process: batches from a daemon stream,
//! updates, the policy published on the params channel every K updates,
//! evaluation episodes on a schedule, metrics as JSON lines and a progress
//! line, checkpoints, and the paper's conventions (fresh weights by
//! default, finetuning from a checkpoint, random weight resets).

use crate::agent::Agent;
use crate::checkpoint::CheckpointError;
use crate::data::DataError;
use crate::data::{Features, HostBatch, TrainBatch};
use crate::device::{DeviceChoice, DeviceError};
use crate::factory::{self, AgentError};
use burn::tensor::Device;
use raed_actors::pixels::PixelConfig;
use raed_actors::{Env, EnvConfig};
use raed_client::batch::ItemSpec;
use raed_client::ipc::control::{Control, ControlRequest, StreamInfo, StreamSpec};
use raed_client::ipc::learner::BatchStream;
use raed_client::ipc::params::ParamsPublisher;
use raed_client::ipc::IpcError;
use raed_client::priority::Selectors;
use raed_client::sampler::SamplerConfig;
use raed_client::schema::DType;
use raed_policy::Policy;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainOptions {
    pub root: PathBuf,
    pub experiment: String,
    /// The task (for action bounds and evaluation episodes).
    pub task: String,
    pub algorithm: String,
    /// The agent's TOML config (empty: its defaults).
    pub agent_config: String,
    pub seed: u64,
    pub threads: usize,
    pub batch_size: usize,
    pub nstep: u32,
    pub gamma: f32,
    /// Stop after this many updates.
    pub max_updates: Option<u64>,
    /// Stop once the experiment holds this many environment steps.
    pub max_env_steps: Option<u64>,
    /// Publish the policy every this many updates.
    pub publish_every: u64,
    /// Evaluate every this many environment steps (0: never).
    pub eval_every_steps: u64,
    pub eval_episodes: u64,
    /// Seeds the evaluation environment (default: derived from `seed`).
    pub eval_seed: Option<u64>,
    /// JSON-lines metrics file.
    pub metrics: Option<PathBuf>,
    /// TensorBoard event files of the same metrics go in this directory
    /// (`rae-learner --tensorboard`; by default the metrics file's).
    #[serde(default)]
    pub tensorboard: Option<PathBuf>,
    /// Save a checkpoint here every `checkpoint_every` updates and at the end.
    pub checkpoint_dir: Option<PathBuf>,
    pub checkpoint_every: u64,
    /// Start from this checkpoint's weights (finetuning, or resuming).
    pub init_from: Option<PathBuf>,
    /// Random weight reset every this many updates (0: never).
    pub reset_every: u64,
    /// Print a progress line every this many seconds (0: never).
    pub progress_secs: f64,
    /// The camera evaluation episodes render when the experiment's steps
    /// carry `pixels` (default: camera 0, the actors' default).
    #[serde(default)]
    pub camera: Option<String>,
    /// Edits of the task's model parameters (`rae-actor --model-set`) the
    /// evaluation episodes run with: give the actors' edits, so that the
    /// agent is evaluated on the dynamics it trains on.
    #[serde(default)]
    pub model_edits: Vec<String>,
    /// Control steps each action is held for in the evaluation episodes
    /// (`rae-actor --action-repeat`; give the actors' value).
    #[serde(default = "one")]
    pub action_repeat: usize,
    /// How the stream picks items on each side (uniform by default). With a
    /// prioritized side, batches carry IS weights that weight the critic
    /// loss, and the agent's per-item errors go back as priorities.
    #[serde(default)]
    pub selectors: Selectors,
    /// Where the agent trains (`cpu` unless a GPU backend is built in and asked for).
    #[serde(default)]
    pub device: DeviceChoice,
}

fn one() -> usize {
    1
}

impl TrainOptions {
    pub fn new(root: PathBuf, experiment: &str, task: &str, algorithm: &str) -> TrainOptions {
        TrainOptions {
            root,
            experiment: experiment.into(),
            task: task.into(),
            algorithm: algorithm.into(),
            agent_config: String::new(),
            seed: 0,
            threads: 1,
            batch_size: 256,
            nstep: 5,
            gamma: 0.99,
            max_updates: None,
            max_env_steps: None,
            publish_every: 100,
            eval_every_steps: 10_000,
            eval_episodes: 2,
            eval_seed: None,
            metrics: None,
            tensorboard: None,
            checkpoint_dir: None,
            checkpoint_every: 10_000,
            init_from: None,
            reset_every: 0,
            progress_secs: 10.0,
            camera: None,
            model_edits: Vec::new(),
            action_repeat: 1,
            selectors: Selectors::default(),
            device: DeviceChoice::Cpu,
        }
    }
}

/// Where training ended.
#[derive(Clone, Debug, Default, Serialize)]
pub struct TrainSummary {
    pub updates: u64,
    pub env_steps: u64,
    pub seconds: f64,
    pub updates_per_s: f64,
    pub offline_items: u64,
    pub online_items: u64,
    pub last_eval_return: Option<f64>,
    pub stopped_by: String,
    /// Offline items trained on, by archive id (from the batches' `source`
    /// tags).
    pub offline_items_by_archive: std::collections::BTreeMap<String, u64>,
    /// The share of wall time the training loop waited for a batch or
    /// turned one into tensors (receiving and reading batches runs on a
    /// thread of its own, beside the updates).
    pub stall_share: f64,
    /// Priority updates sent back (prioritized streams).
    pub priority_updates: u64,
}

impl TrainSummary {
    /// The share of offline items among the items trained on so far.
    fn offline_share(&self) -> f64 {
        self.offline_items as f64 / (self.offline_items + self.online_items).max(1) as f64
    }

    /// Counts a batch's items, offline ones by archive (`archives`: the
    /// stream's archive ids, source tag k + 1 for archive k).
    fn count(&mut self, got: &Prefetched, archives: &[String]) {
        for (k, n) in &got.sources {
            let id = archives.get(*k as usize - 1).map(String::as_str).unwrap_or("unknown");
            *self.offline_items_by_archive.entry(id.to_string()).or_default() += n;
        }
        self.offline_items += u64::from(got.offline);
        self.online_items += u64::from(got.online);
    }
}

/// A batch as the prefetch thread hands it over: read out of shared memory
/// into the arrays its tensors take over, and those moved onto the
/// training device (on the thread, so the copy to a GPU overlaps the
/// update of the batch before).
pub struct Prefetched {
    pub batch: TrainBatch,
    pub offline: u32,
    pub online: u32,
    pub env_steps: u64,
    /// Offline items per source tag (archive k + 1).
    pub sources: Vec<(i32, u64)>,
    /// Each item's `source` and `key` (prioritized streams: what priority
    /// updates name).
    pub keys: Option<(Vec<i32>, Vec<i64>)>,
}

/// Why training stopped short or could not start.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum TrainError {
    #[error(transparent)]
    Ipc(#[from] IpcError),
    #[error(transparent)]
    Agent(#[from] AgentError),
    #[error("checkpoint: {0}")]
    Checkpoint(#[from] CheckpointError),
    #[error(transparent)]
    Device(#[from] DeviceError),
    #[error(transparent)]
    Data(#[from] DataError),
    #[error(transparent)]
    Batch(#[from] raed_client::batch::BatchError),
    #[error("the evaluation environment: {0}")]
    Env(#[from] raed_actors::env::EnvError),
    #[error("the evaluation policy: {0}")]
    Policy(#[from] raed_policy::PolicyError),
    #[error("selectors: {0}")]
    Selectors(#[from] raed_client::priority::SelectorError),
    #[error("prioritized replay needs an agent that sends priorities back ({known}); {algorithm} \
        does not", known = PRIORITIZED_AGENTS.join(", "))]
    NotPrioritized { algorithm: String },
    #[error("batch size 0")]
    ZeroBatch,
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot start the prefetch thread: {0}")]
    Thread(#[source] std::io::Error),
    #[error("the prefetch thread stopped")]
    PrefetchStopped,
    /// An update's loss metric was NaN or infinite.
    #[error(
        "update {update}: the loss metric {metric:?} is not finite ({metrics}); nothing from \
        this update was published or saved"
    )]
    Diverged { update: u64, metric: String, metrics: serde_json::Value },
}

fn io(path: &std::path::Path) -> impl FnOnce(std::io::Error) -> TrainError + '_ {
    move |source| TrainError::Io { path: path.into(), source }
}

/// What the prefetch thread hands over next.
pub enum Fetched {
    Batch(Box<Prefetched>),
    /// The stream ended (its experiment closed).
    Closed(String),
    Failed(TrainError),
}

/// Receives and reads batches on a thread of its own, one batch ahead of
/// the updates (the daemon samples `prefetch` more ahead of that), so
/// receiving and reading the next batch overlaps the current update.
pub struct Prefetcher {
    pub info: StreamInfo,
    features: Option<crossbeam_channel::Sender<(Features, Device)>>,
    priorities: crossbeam_channel::Sender<(Vec<i32>, Vec<i64>, Vec<f32>)>,
    rx: crossbeam_channel::Receiver<Fetched>,
    _thread: std::thread::JoinHandle<()>,
}

impl Prefetcher {
    /// Opens the stream (on the thread, which owns it from then on).
    pub fn open(root: &std::path::Path, spec: StreamSpec) -> Result<Prefetcher, TrainError> {
        let (info_tx, info_rx) = crossbeam_channel::bounded::<Result<StreamInfo, IpcError>>(1);
        let (features_tx, features_rx) = crossbeam_channel::bounded::<(Features, Device)>(1);
        let (tx, rx) = crossbeam_channel::bounded::<Fetched>(1);
        let (prio_tx, prio_rx) = crossbeam_channel::unbounded::<(Vec<i32>, Vec<i64>, Vec<f32>)>();
        let root = root.to_path_buf();
        let thread = std::thread::Builder::new()
            .name("raed-prefetch".into())
            .spawn(move || {
                let opened = Control::connect(&root)
                    .and_then(|c| BatchStream::open(&c, spec, Duration::from_secs(5)));
                let mut stream = match opened {
                    Ok(s) => {
                        let _ = info_tx.send(Ok(s.info().clone()));
                        s
                    }
                    Err(e) => {
                        let _ = info_tx.send(Err(e));
                        return;
                    }
                };
                let Ok((features, device)) = features_rx.recv() else { return };
                loop {
                    // Priority updates of earlier batches ride on the next request.
                    for (s, k, p) in prio_rx.try_iter() {
                        if let Err(e) = stream.update_priorities(&s, &k, &p) {
                            let _ = tx.send(Fetched::Failed(e.into()));
                            return;
                        }
                    }
                    let fetched = match stream.next() {
                        Ok(got) => match read(&got, &features, &device) {
                            Ok(p) => Fetched::Batch(Box::new(p)),
                            Err(e) => Fetched::Failed(e),
                        },
                        Err(IpcError::StreamClosed(why)) => Fetched::Closed(why),
                        // Waiting for data or for the rate limiter.
                        Err(IpcError::NoBatch { status, .. }) if status.is_transient() => continue,
                        Err(IpcError::Timeout { .. }) => continue,
                        Err(e) => Fetched::Failed(e.into()),
                    };
                    let last = !matches!(fetched, Fetched::Batch(_));
                    if tx.send(fetched).is_err() || last {
                        return;
                    }
                }
            })
            .map_err(TrainError::Thread)?;
        let info = info_rx.recv().map_err(|_| TrainError::PrefetchStopped)??;
        Ok(Prefetcher {
            info,
            features: Some(features_tx),
            priorities: prio_tx,
            rx,
            _thread: thread,
        })
    }

    /// Starts receiving, reading batches for `features` onto `device`.
    pub fn start(&mut self, features: Features, device: Device) {
        if let Some(tx) = self.features.take() {
            let _ = tx.send((features, device));
        }
    }

    /// Sends priority updates for items of batches received (never blocks;
    /// they go with the next batch request).
    pub fn update_priorities(&self, sources: Vec<i32>, keys: Vec<i64>, priorities: Vec<f32>) {
        let _ = self.priorities.send((sources, keys, priorities));
    }

    /// The next batch (waits for it).
    pub fn recv(&mut self) -> Fetched {
        self.rx.recv().unwrap_or(Fetched::Failed(TrainError::PrefetchStopped))
    }
}

/// Reads a received batch out of shared memory.
fn read(
    got: &raed_client::ipc::learner::ReceivedBatch,
    features: &Features,
    device: &Device,
) -> Result<Prefetched, TrainError> {
    let batch = got.batch()?;
    let mut sources: Vec<(i32, u64)> = Vec::new();
    if got.offline > 0 {
        let (source, _) = batch.array::<i32>("source")?;
        for &k in source.iter().filter(|&&k| k > 0) {
            match sources.iter_mut().find(|s| s.0 == k) {
                Some(s) => s.1 += 1,
                None => sources.push((k, 1)),
            }
        }
    }
    let host = HostBatch::from_batch(&batch, features)?;
    let keys = if host.weight.is_empty() {
        None
    } else {
        Some((batch.array::<i32>("source")?.0.to_vec(), batch.array::<i64>("key")?.0.to_vec()))
    };
    Ok(Prefetched {
        batch: host.into_device(features, device),
        offline: got.offline,
        online: got.online,
        env_steps: got.env_steps,
        sources,
        keys,
    })
}

/// Runs evaluation episodes of `policy` on a fresh environment made from
/// `config` (its seed seeds the episodes): the deterministic policy,
/// nothing published.
pub fn evaluate(
    config: &EnvConfig,
    policy: &mut dyn Policy,
    episodes: u64,
) -> Result<Vec<f64>, raed_actors::env::EnvError> {
    let mut env = Env::new(config)?;
    let mut returns = Vec::new();
    let mut action = vec![0.0f32; env.action_spec().len()];
    for _ in 0..episodes {
        env.reset()?;
        let mut ret = 0.0;
        loop {
            policy.act(env.observation(), false, &mut action);
            let ts = env.step_f32(&action)?;
            ret += ts.reward;
            if ts.last() {
                break;
            }
        }
        returns.push(ret);
    }
    Ok(returns)
}

/// Environment steps (transitions) the experiment holds: ingested steps
/// less each finished episode's final observation.
fn env_steps(control: &Control, experiment: &str) -> Option<u64> {
    let v = control.call(&ControlRequest::ListExperiments).ok()?;
    let e = v.as_array()?.iter().find(|e| e["name"] == experiment)?;
    Some(e["steps_ingested"].as_u64()?.saturating_sub(e["episodes"].as_u64()?))
}

/// The environment the learner evaluates on: the task, rendering `pixels`
/// at the size the experiment's schema has (with the state fields when the
/// schema has them), with the model edits of `opts`.
fn eval_env(
    opts: &TrainOptions,
    schema: &raed_client::schema::Schema,
) -> Result<EnvConfig, raed_actors::env::EnvError> {
    let (task, camera, seed) = (opts.task.as_str(), opts.camera.clone(), opts.seed);
    let mut config = EnvConfig::new(task, seed);
    config.model_edits = raed_actors::dynamics::parse_all(&opts.model_edits)?;
    config.action_repeat = opts.action_repeat;
    if let Some(f) = schema
        .observations
        .iter()
        .find(|f| f.name == PIXELS && f.dtype == DType::U8 && f.shape.len() == 3)
    {
        config = config.pixels(PixelConfig { width: f.shape[1], height: f.shape[0], camera });
        config.state = schema.observations.iter().any(|f| f.dtype == DType::F32);
    }
    Ok(config)
}

/// The observation field of rendered frames (the actors' name).
pub const PIXELS: &str = "pixels";

/// Checks, without a daemon, what [`train`] would refuse on an experiment of
/// `schema`: the batch size, the n-step item, the task's evaluation
/// environment and the agent built from its settings (`raed run --dry-run`
/// asks this of every condition).
pub fn check(opts: &TrainOptions, schema: &raed_client::schema::Schema) -> Result<(), TrainError> {
    check_selectors(opts)?;
    if opts.batch_size == 0 {
        return Err(TrainError::ZeroBatch);
    }
    crate::device::open(opts.device, 1, opts.seed)?;
    ItemSpec::nstep(opts.nstep, opts.gamma).validate(schema)?;
    let env_config = eval_env(opts, schema)?;
    let env = Env::new(&env_config)?;
    let pixels = env_config.pixels.as_ref().map(|_| (PIXELS, 1));
    let features =
        Features::new(schema, pixels, &env.action_spec().minimum, &env.action_spec().maximum)?;
    factory::make(&opts.algorithm, &opts.agent_config, features, &crate::cpu_device(1, opts.seed))?;
    Ok(())
}

/// The stream's priority state, in a checkpoint directory.
pub const PRIORITIES_FILE: &str = "priorities.bin";

/// A prioritized run's checkpoint holds its stream's priorities (the
/// daemon writes them; `--init-from` restores them).
fn save_priorities(
    opts: &TrainOptions,
    control: &Control,
    stream: u64,
    dir: &std::path::Path,
) -> Result<(), TrainError> {
    if opts.selectors.weighted() {
        let path = dir.join(PRIORITIES_FILE);
        let path = std::path::absolute(&path).map_err(io(&path))?;
        control.call(&ControlRequest::SavePriorities { stream, path })?;
    }
    Ok(())
}

/// The agents that turn IS weights into weighted losses and send back
/// priorities.
pub const PRIORITIZED_AGENTS: &[&str] = &["sac", "d4pg"];

/// A prioritized stream needs an agent that weights its losses and sends
/// priorities back.
fn check_selectors(opts: &TrainOptions) -> Result<(), TrainError> {
    opts.selectors.validate()?;
    if opts.selectors.weighted() && !PRIORITIZED_AGENTS.contains(&opts.algorithm.as_str()) {
        return Err(TrainError::NotPrioritized { algorithm: opts.algorithm.clone() });
    }
    Ok(())
}

/// The learner's stream: the options' batch, item, seed and selectors,
/// and, resuming a prioritized run, the priorities saved with its
/// checkpoint.
fn stream_spec(opts: &TrainOptions) -> Result<StreamSpec, TrainError> {
    Ok(StreamSpec {
        experiment: opts.experiment.clone(),
        sampler: SamplerConfig {
            batch_size: opts.batch_size,
            item: ItemSpec::nstep(opts.nstep, opts.gamma),
            seed: opts.seed,
            selectors: opts.selectors,
            ..SamplerConfig::default()
        },
        prefetch: 2,
        // Resuming a prioritized run: its priorities, saved with the checkpoint.
        priorities: opts
            .init_from
            .as_ref()
            .map(|d| d.join(PRIORITIES_FILE))
            .filter(|p| opts.selectors.weighted() && p.exists())
            .map(|p| std::path::absolute(&p).map_err(io(&p)))
            .transpose()?,
        held: None,
    })
}

/// Says what trains on what: the agent's inputs, and the evaluation's
/// changed dynamics and action repeat.
fn describe(out: &mut impl Write, opts: &TrainOptions, features: &Features, env: &Env) {
    let frames = features
        .pixels
        .as_ref()
        .map(|(name, [k, h, w])| format!(" + {name} {k}x{h}x{w}x3 through the encoder"))
        .unwrap_or_default();
    let _ = writeln!(
        out,
        "{} on {}: state {} values{frames}, {} actions",
        opts.algorithm,
        opts.experiment,
        features.state_dim(),
        features.action_dim
    );
    for c in env.model_changes() {
        let _ =
            writeln!(out, "evaluating on changed dynamics: {} {} -> {}", c.what, c.before, c.after);
    }
    if env.action_repeat() != 1 {
        let _ = writeln!(
            out,
            "evaluating with action repeat {} (control steps per action)",
            env.action_repeat()
        );
    }
}

/// The metrics file (JSON lines, appended), with its path.
fn open_metrics(
    opts: &TrainOptions,
) -> Result<Option<(std::io::BufWriter<std::fs::File>, &Path)>, TrainError> {
    Ok(match &opts.metrics {
        Some(p) => {
            if let Some(d) = p.parent() {
                std::fs::create_dir_all(d).map_err(io(d))?;
            }
            Some((
                std::io::BufWriter::new(
                    std::fs::OpenOptions::new().create(true).append(true).open(p).map_err(io(p))?,
                ),
                p.as_path(),
            ))
        }
        None => None,
    })
}

/// One metrics line, to the metrics file (flushed) and TensorBoard.
fn log_line(
    metrics: &mut Option<(std::io::BufWriter<std::fs::File>, &Path)>,
    tb: &mut Option<raed_tb::EventWriter>,
    opts: &TrainOptions,
    line: &serde_json::Value,
) -> Result<(), TrainError> {
    if let Some((m, path)) = metrics.as_mut() {
        writeln!(m, "{line}").and_then(|()| m.flush()).map_err(io(path))?;
    }
    if let (Some(w), Some(dir)) = (tb.as_mut(), &opts.tensorboard) {
        tb_line(w, line).map_err(io(dir))?;
    }
    Ok(())
}

pub fn train(opts: &TrainOptions, mut out: impl Write) -> Result<TrainSummary, TrainError> {
    check_selectors(opts)?;
    let device = crate::device::open(opts.device, opts.threads, opts.seed)?;
    let control = Control::connect(&opts.root)?;
    let spec = stream_spec(opts)?;
    let mut stream = Prefetcher::open(&opts.root, spec)?;
    let schema = stream.info.schema.clone();
    let archives = stream.info.archives.clone();
    let env_config = eval_env(opts, &schema)?;
    let env = Env::new(&env_config)?;
    let pixels = env_config.pixels.as_ref().map(|_| (PIXELS, 1));
    let features =
        Features::new(&schema, pixels, &env.action_spec().minimum, &env.action_spec().maximum)?;
    let eval_config = EnvConfig {
        seed: opts.eval_seed.unwrap_or(opts.seed.wrapping_add(1_000_003)),
        ..env_config.clone()
    };
    describe(&mut out, opts, &features, &env);
    stream.start(features.clone(), device.clone());
    let mut agent: Box<dyn Agent> =
        factory::make(&opts.algorithm, &opts.agent_config, features.clone(), &device)?;
    if let Some(dir) = &opts.init_from {
        agent.load(dir)?;
    }
    let publisher = ParamsPublisher::open(&opts.root, &opts.experiment)?;
    let mut metrics = open_metrics(opts)?;
    let mut tb = match &opts.tensorboard {
        Some(d) => Some(raed_tb::EventWriter::create(d).map_err(io(d))?),
        None => None,
    };
    let start = Instant::now();
    let start_updates = agent.updates();
    // Time the loop waited for a batch or turned one into tensors.
    let mut stall = Duration::ZERO;
    let mut summary = TrainSummary::default();
    let mut last_progress = Instant::now();
    let mut steps = env_steps(&control, &opts.experiment).unwrap_or(0);
    let mut steps_checked = Instant::now();
    let mut next_eval = opts.eval_every_steps;
    let mut version = 0u64;
    let publish = |agent: &dyn Agent, version: u64| {
        publisher.publish(version, &agent.export_policy().encode())
    };
    publish(agent.as_ref(), version)?;
    loop {
        publisher.refresh()?;
        if steps_checked.elapsed() > Duration::from_millis(200) {
            steps = env_steps(&control, &opts.experiment).unwrap_or(steps);
            steps_checked = Instant::now();
        }
        if opts.max_updates.is_some_and(|n| agent.updates() >= n) {
            summary.stopped_by = "updates".into();
            break;
        }
        if opts.max_env_steps.is_some_and(|n| steps >= n) {
            summary.stopped_by = "env_steps".into();
            break;
        }
        let waited = Instant::now();
        let got = match stream.recv() {
            Fetched::Batch(b) => b,
            Fetched::Closed(why) => {
                summary.stopped_by = format!("experiment ended: {why}");
                break;
            }
            Fetched::Failed(e) => return Err(e),
        };
        // The daemon stamps each batch with the experiment's env steps: the
        // evaluation grid and the budget follow them exactly, however fast
        // the actors run (the 200 ms poll above covers the waits between
        // batches).
        steps = steps.max(got.env_steps);
        summary.count(&got, &archives);
        let keys = got.keys;
        let b = got.batch;
        stall += waited.elapsed();
        let last_metrics = agent.update(&b);
        if let (Some((sources, keys)), Some(p)) = (keys, agent.take_priorities()) {
            summary.priority_updates += p.len() as u64;
            stream.update_priorities(sources, keys, p);
        }
        let u = agent.updates();
        if let Some(bad) = non_finite(&last_metrics) {
            // Diverged: stop before the parameters reach the actors or a checkpoint.
            return Err(TrainError::Diverged { update: u, metric: bad, metrics: last_metrics });
        }
        if opts.reset_every > 0 && u % opts.reset_every == 0 {
            agent.reset_weights();
        }
        if u % opts.publish_every.max(1) == 0 {
            version += 1;
            publish(agent.as_ref(), version)?;
        }
        if let (Some(dir), true) =
            (&opts.checkpoint_dir, opts.checkpoint_every > 0 && u % opts.checkpoint_every == 0)
        {
            agent.save(dir)?;
            save_priorities(opts, &control, stream.info.id, dir)?;
        }
        // At the budget the final evaluation below stands for this one.
        let at_budget = opts.max_env_steps.is_some_and(|n| steps >= n);
        let eval = if opts.eval_every_steps > 0 && steps >= next_eval && !at_budget {
            next_eval = (steps / opts.eval_every_steps + 1) * opts.eval_every_steps;
            let (mean, r) = eval_policy(agent.as_ref(), &env, &eval_config, opts)?;
            summary.last_eval_return = Some(mean);
            Some((mean, r))
        } else {
            None
        };
        if eval.is_some() || u % 1000 == 0 {
            let share = summary.offline_share();
            let seconds = start.elapsed().as_secs_f64().max(1e-9);
            let line = serde_json::json!({
                "update": u, "env_steps": steps, "seconds": start.elapsed().as_secs_f64(),
                "updates_per_s": (u - start_updates) as f64 / seconds,
                "offline_share": share, "stall_share": stall.as_secs_f64() / seconds, "losses": last_metrics,
                "eval_return": eval.as_ref().map(|e| e.0), "eval_returns": eval.as_ref().map(|e| e.1.clone()),
            });
            log_line(&mut metrics, &mut tb, opts, &line)?;
        }
        if opts.progress_secs > 0.0 && last_progress.elapsed().as_secs_f64() >= opts.progress_secs {
            last_progress = Instant::now();
            let ups = (u - start_updates) as f64 / start.elapsed().as_secs_f64();
            let stalled = stall.as_secs_f64() / start.elapsed().as_secs_f64().max(1e-9);
            print_progress(&mut out, u, steps, ups, &summary, stalled);
        }
    }
    // A last evaluation of the final policy.
    if opts.eval_every_steps > 0 && opts.eval_episodes > 0 {
        let (mean, r) = eval_policy(agent.as_ref(), &env, &eval_config, opts)?;
        summary.last_eval_return = Some(mean);
        let line = serde_json::json!({
            "update": agent.updates(), "env_steps": steps, "seconds": start.elapsed().as_secs_f64(),
            "eval_return": mean, "eval_returns": r, "final": true,
        });
        log_line(&mut metrics, &mut tb, opts, &line)?;
    }
    if let Some(dir) = &opts.checkpoint_dir {
        agent.save(dir)?;
        save_priorities(opts, &control, stream.info.id, dir)?;
    }
    version += 1;
    publish(agent.as_ref(), version)?;
    publisher.refresh()?;
    summary.updates = agent.updates();
    summary.env_steps = steps;
    summary.seconds = start.elapsed().as_secs_f64();
    summary.updates_per_s = (summary.updates - start_updates) as f64 / summary.seconds.max(1e-9);
    summary.stall_share = stall.as_secs_f64() / summary.seconds.max(1e-9);
    Ok(summary)
}

/// One metrics line as TensorBoard scalars at its env steps (the x-axis of
/// every curve): `train/update`, `train/updates_per_s`,
/// `train/stall_share`, `replay/offline_share`, `loss/<name>` for each of the
/// agent's metrics, `eval/return`, and the evaluation returns as the
/// histogram `eval/returns`. The names and values are the line's, so the
/// two files tell the same story.
/// Evaluates the agent's policy now: the mean return and each episode's.
fn eval_policy(
    agent: &dyn Agent,
    env: &Env,
    config: &EnvConfig,
    opts: &TrainOptions,
) -> Result<(f64, Vec<f64>), TrainError> {
    let mut policy = agent.export_policy().bind(env.observation(), env.action_spec(), opts.seed)?;
    let r = evaluate(config, &mut policy, opts.eval_episodes)?;
    let mean = r.iter().sum::<f64>() / r.len().max(1) as f64;
    Ok((mean, r))
}

/// The progress line `--progress-secs` prints.
fn print_progress(
    out: &mut impl Write,
    u: u64,
    steps: u64,
    ups: f64,
    summary: &TrainSummary,
    stalled: f64,
) {
    let eval = summary.last_eval_return.map(|r| format!("{r:.1}")).unwrap_or_else(|| "-".into());
    let _ = writeln!(
        out,
        "update {u} | env steps {steps} | {ups:.0} updates/s | eval return {eval} | offline \
         share {:.3} | stall {:.1}%",
        summary.offline_share(),
        100.0 * stalled
    );
}

fn tb_line(w: &mut raed_tb::EventWriter, line: &serde_json::Value) -> std::io::Result<()> {
    let step = line["env_steps"].as_i64().unwrap_or(0);
    let mut scalars: Vec<(String, f64)> = Vec::new();
    for (key, tag) in [
        ("update", "train/update"),
        ("updates_per_s", "train/updates_per_s"),
        ("stall_share", "train/stall_share"),
        ("offline_share", "replay/offline_share"),
        ("eval_return", "eval/return"),
    ] {
        if let Some(x) = line[key].as_f64() {
            scalars.push((tag.to_string(), x));
        }
    }
    if let Some(losses) = line["losses"].as_object() {
        for (k, v) in losses {
            if let Some(x) = v.as_f64() {
                scalars.push((format!("loss/{k}"), x));
            }
        }
    }
    let named: Vec<(&str, f64)> = scalars.iter().map(|(t, x)| (t.as_str(), *x)).collect();
    w.scalars(step, &named)?;
    if let Some(r) = line["eval_returns"].as_array() {
        let mut h = raed_tb::Histogram::default();
        r.iter().filter_map(serde_json::Value::as_f64).for_each(|x| h.add(x));
        w.histogram("eval/returns", step, &h)?;
    }
    w.flush()
}

/// The first metric of an update that is a non-finite number (serde_json
/// writes NaN and ±∞ as null), by name.
fn non_finite(metrics: &serde_json::Value) -> Option<String> {
    let map = metrics.as_object()?;
    map.iter()
        .find(|(_, v)| v.is_null() || v.as_f64().is_some_and(|x| !x.is_finite()))
        .map(|(k, _)| k.clone())
}

#[cfg(test)]
mod tests {
    use super::{check_selectors, non_finite, Selectors, TrainOptions};

    #[test]
    fn prioritized_replay_needs_an_agent_that_sends_priorities() {
        let mut o = TrainOptions::new("/nonexistent".into(), "x", "cartpole.balance", "dmpo");
        o.selectors = Selectors::both(raed_client::priority::Selector::PRIORITIZED);
        assert!(check_selectors(&o).unwrap_err().to_string().contains("sac, d4pg"));
        o.algorithm = "d4pg".into();
        check_selectors(&o).unwrap();
        o.selectors = Selectors {
            offline: raed_client::priority::Selector::Fifo,
            online: raed_client::priority::Selector::Uniform,
        };
        assert!(check_selectors(&o).is_err());
    }

    #[test]
    fn a_nan_or_infinite_metric_is_found_by_name() {
        let ok = serde_json::json!({ "critic_loss": 1.5, "q": -3.0 });
        assert_eq!(non_finite(&ok), None);
        // serde_json turns NaN into null, as the agents' metrics become.
        let nan = serde_json::to_value(crate::d4pg::D4pgMetrics {
            critic_loss: f32::NAN,
            ..Default::default()
        })
        .unwrap();
        assert_eq!(non_finite(&nan), Some("critic_loss".to_string()));
        let inf = serde_json::to_value(crate::d4pg::D4pgMetrics {
            q: f32::INFINITY,
            ..Default::default()
        })
        .unwrap();
        assert_eq!(non_finite(&inf), Some("q".to_string()));
    }
}
