//! `rae-learner`: trains an agent from an experiment's mixed batch stream
//! and publishes its policy to the actors.
//!
//! ```text
//! rae-learner --root R -x run-1 --task cartpole.swingup --algo sac --seed 1 \
//!     [--config agent.toml] [--preset rl-unplugged] [--max-env-steps N | --max-updates U] \
//!     [--publish-every K] [--eval-every-steps E --eval-episodes M] \
//!     [--metrics run/metrics.jsonl] [--tensorboard DIR|none] [--checkpoint-dir run/ckpt] \
//!     [--init-from DIR] [--reset-every K] [--threads T] [--device cpu|cuda:N|wgpu|vulkan]
//! ```

use crate::train::{self, TrainOptions};
use clap::Parser;
use raed_client::archive::MAX_ACTION_REPEAT;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

#[derive(Parser, Debug)]
#[command(
    name = "rae-learner",
    version,
    about = "Train an off-policy agent from a raed experiment's mixed batches"
)]
struct Args {
    #[arg(long, env = "RAED_ROOT", required_unless_present = "check")]
    root: Option<PathBuf>,
    #[arg(long, short = 'x', required_unless_present = "check")]
    experiment: Option<String>,
    /// Check, without a daemon, what a run on an experiment of this schema
    /// would refuse (the agent and its settings, the task, --nstep,
    /// --gamma, --batch-size), print `ok` and exit.
    #[arg(long, value_name = "SCHEMA")]
    check: Option<String>,
    /// The task (action bounds, evaluation episodes).
    #[arg(long, short = 't')]
    task: String,
    /// The agent (see --list).
    #[arg(long, default_value = "sac")]
    algo: String,
    /// A TOML file with the agent's settings (unknown keys are refused).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Network sizes by name, where --config leaves them unset:
    /// rl-unplugged (the paper's: policy 256-256-128, critic 512-512-256).
    #[arg(long)]
    preset: Option<String>,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// burn's CPU threads (one leaves the other core to actors and the daemon).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..=i64::from(raed_client::bounds::MAX_THREADS)))]
    threads: u16,
    /// Where the agent trains: cpu, or (when built with the feature of the
    /// same name) cuda[:N], wgpu, vulkan.
    #[arg(long, default_value = "cpu")]
    device: crate::device::DeviceChoice,
    /// Items per batch, 1 to 2^20 (what a stream serves).
    #[arg(long, default_value_t = 256, value_parser = clap::value_parser!(u64).range(1..=raed_client::batch::MAX_BATCH as u64))]
    batch_size: u64,
    #[arg(long, default_value_t = 5)]
    nstep: u32,
    #[arg(long, default_value_t = 0.99)]
    gamma: f32,
    #[arg(long)]
    max_updates: Option<u64>,
    #[arg(long)]
    max_env_steps: Option<u64>,
    #[arg(long, default_value_t = 100)]
    publish_every: u64,
    #[arg(long, default_value_t = 10_000)]
    eval_every_steps: u64,
    #[arg(long, default_value_t = 2)]
    eval_episodes: u64,
    /// Seeds the evaluation episodes (default: derived from --seed); give
    /// runs that are compared the same one.
    #[arg(long)]
    eval_seed: Option<u64>,
    /// The camera evaluation renders when the experiment has pixels (a
    /// name or index; default camera 0, as the actors).
    #[arg(long)]
    camera: Option<String>,
    /// Evaluate on a task with edited model parameters, as `rae-actor
    /// --model-set` (repeatable; give the actors' edits).
    #[arg(long = "model-set", value_name = "EDIT")]
    model_set: Vec<String>,
    /// Evaluate holding each action for N control steps, as `rae-actor
    /// --action-repeat` (give the actors' value).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..=i64::from(MAX_ACTION_REPEAT)))]
    action_repeat: u16,
    #[arg(long)]
    metrics: Option<PathBuf>,
    /// Write the metrics as TensorBoard event files in DIR too (default:
    /// the directory of `--metrics`; `none`: no event files).
    #[arg(long, value_name = "DIR")]
    tensorboard: Option<PathBuf>,
    #[arg(long)]
    checkpoint_dir: Option<PathBuf>,
    #[arg(long, default_value_t = 10_000)]
    checkpoint_every: u64,
    /// Start from a checkpoint's weights (finetune; or resume).
    #[arg(long)]
    init_from: Option<PathBuf>,
    /// Random weight reset every K updates (0: never).
    #[arg(long, default_value_t = 0)]
    reset_every: u64,
    #[arg(long, default_value_t = 10.0, value_parser = raed_client::bounds::positive_seconds)]
    progress_secs: f64,
    /// How the stream picks items, both sides: uniform, prioritized (PER:
    /// α 0.6, β 0.4), prioritized:alpha=A,beta=B[,beta_final=C,beta_batches=N],
    /// or fifo / lifo (the online ring; the offline side stays uniform).
    /// Prioritized needs sac or d4pg.
    #[arg(long, value_name = "SELECTOR")]
    selector: Option<raed_client::priority::Selector>,
    /// The offline side's selector (overrides --selector there).
    #[arg(long, value_name = "SELECTOR")]
    offline_selector: Option<raed_client::priority::Selector>,
    /// The online side's selector (overrides --selector there).
    #[arg(long, value_name = "SELECTOR")]
    online_selector: Option<raed_client::priority::Selector>,
}

/// Runs the command line `args` (the first is the program name), as
/// `rae-learner` and `raed learner` do.
pub fn main_from<I, T>(args: I) -> ExitCode
where
    I: IntoIterator<Item = T>,
    T: Into<std::ffi::OsString> + Clone,
{
    let a = Args::parse_from(args);
    let agent_config = match &a.config {
        Some(p) => match std::fs::read_to_string(p) {
            Ok(t) => t,
            Err(e) => {
                eprintln!("rae-learner: cannot read {}: {e}", p.display());
                return ExitCode::from(2);
            }
        },
        None => String::new(),
    };
    let agent_config = match &a.preset {
        Some(p) => match crate::factory::with_preset(&a.algo, p, &agent_config) {
            Ok(t) => t,
            Err(e) => {
                eprintln!("rae-learner: --preset {p}: {e:#}");
                return ExitCode::from(2);
            }
        },
        None => agent_config,
    };
    let mut o = TrainOptions::new(
        a.root.clone().unwrap_or_default(),
        a.experiment.as_deref().unwrap_or_default(),
        &a.task,
        &a.algo,
    );
    o.agent_config = agent_config;
    o.seed = a.seed;
    o.threads = usize::from(a.threads);
    o.device = a.device;
    o.batch_size = a.batch_size as usize;
    o.nstep = a.nstep;
    o.gamma = a.gamma;
    o.max_updates = a.max_updates;
    o.max_env_steps = a.max_env_steps;
    o.publish_every = a.publish_every;
    o.eval_every_steps = a.eval_every_steps;
    o.eval_episodes = a.eval_episodes;
    o.eval_seed = a.eval_seed;
    o.camera = a.camera;
    o.model_edits = a.model_set;
    o.action_repeat = usize::from(a.action_repeat);
    o.tensorboard = match a.tensorboard {
        Some(d) if d.as_os_str() == "none" => None,
        Some(d) => Some(d),
        None => a.metrics.as_ref().map(|m| {
            m.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new(".")).to_path_buf()
        }),
    };
    o.metrics = a.metrics;
    o.checkpoint_dir = a.checkpoint_dir;
    o.checkpoint_every = a.checkpoint_every;
    o.init_from = a.init_from;
    o.reset_every = a.reset_every;
    o.progress_secs = a.progress_secs;
    let mut sel = a.selector.map(raed_client::priority::Selectors::both).unwrap_or_default();
    if let Some(s) = a.offline_selector {
        sel.offline = s;
    }
    if let Some(s) = a.online_selector {
        sel.online = s;
    }
    o.selectors = sel;
    if let Some(text) = &a.check {
        let checked = raed_client::schema::Schema::parse(text)
            .map_err(anyhow::Error::from)
            .and_then(|schema| Ok(train::check(&o, &schema)?));
        return match checked {
            Ok(()) => {
                println!("ok");
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("rae-learner: {e:#}");
                ExitCode::from(2)
            }
        };
    }
    match train::train(&o, std::io::stderr()) {
        Ok(s) => {
            println!("{}", serde_json::json!({ "event": "summary", "summary": s }));
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("rae-learner: {e:#}");
            ExitCode::from(1)
        }
    }
}
