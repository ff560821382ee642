//! `rae-actor`: runs Control Suite environments and publishes every step to
//! an experiment of a running `raed start` daemon.
//!
//! ```text
//! rae-actor --root R --experiment run-1 --task cartpole.swingup --seed 3 \
//!     [--pixels 64x64[:camera]] [--pixels-only] [--envs N] \
//!     [--episodes E | --steps S] [--policy random|params|FILE] [--noise SIGMA] \
//!     [--eval-every K --eval-episodes M [--publish-eval]] [--create] \
//!     [--model-set body_mass:left_foot=+0.5 ...] [--action-repeat N]
//! rae-actor --task walker.walk --pixels 64x64 --print-schema
//! rae-actor --list-tasks
//! ```
//! Prints a JSON line per episode and a summary line at the end; exit code
//! 0 on success, 1 on a failure at run time, 2 on bad arguments.

use crate::actor::{self, ActorOptions, PolicyChoice};
use crate::{Env, EnvConfig, PixelConfig};
use clap::Parser;
use raed_client::archive::MAX_ACTION_REPEAT;
use raed_policy::decode_builtin;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser, Debug)]
#[command(
    name = "rae-actor",
    version,
    about = "Run Control Suite environments and publish every step to a raed experiment"
)]
struct Args {
    /// The daemon's data root.
    #[arg(long, env = "RAED_ROOT", default_value_os_t = raed_client::default_root())]
    root: PathBuf,
    /// The experiment to publish to.
    #[arg(long, short = 'x', default_value = "")]
    experiment: String,
    /// The task, `domain.task` (see --list-tasks).
    #[arg(long, short = 't', default_value = "cartpole.swingup")]
    task: String,
    /// Seeds environments, policy sampling and noise; give every actor
    /// process its own.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Add a rendered RGB observation `pixels: u8[H,W,3]`: `WxH` or
    /// `WxH:camera` (a camera name or index).
    #[arg(long)]
    pixels: Option<String>,
    /// Pixels without the state observations.
    #[arg(long, requires = "pixels")]
    pixels_only: bool,
    /// Environments run by this process, each with its own writer (at
    /// most 64, the writers one experiment takes).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..=raed_client::ipc::MAX_ACTORS as i64))]
    envs: u16,
    /// Training episodes to run, over all environments.
    #[arg(long, conflicts_with = "steps")]
    episodes: Option<u64>,
    /// Training steps to run, over all environments (open episodes end
    /// truncated). Without --episodes or --steps: until SIGINT/SIGTERM.
    #[arg(long)]
    steps: Option<u64>,
    /// Seconds of simulated time per episode (default: the task's).
    #[arg(long, value_parser = raed_client::bounds::positive_seconds)]
    time_limit: Option<f64>,
    /// Edit a model parameter before the first episode: `FIELD:NAME=VALUE`
    /// with FIELD `body_mass` (inertia scaled with it), `geom_friction`,
    /// `dof_damping` (a joint's) or `actuator_gear`, NAME an element or
    /// `*` (all), VALUE `X` (set), `+X`/`-X` (add) or `*X` (scale).
    /// Repeatable; applied in order. With --create, recorded in the
    /// experiment's metadata.
    #[arg(long = "model-set", value_name = "EDIT")]
    model_set: Vec<String>,
    /// Hold each action for N control steps (rewards summed, one
    /// observation per N steps; PlaNet's and DrQ's action repeat). With
    /// --create, recorded in the experiment's metadata.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..=i64::from(MAX_ACTION_REPEAT)))]
    action_repeat: u16,
    /// `random`, `params` (the newest parameters on the experiment's params
    /// channel, random until they arrive) or a policy file (portable MLP).
    #[arg(long, default_value = "random")]
    policy: String,
    /// Gaussian exploration noise, in units of each action's half-range.
    #[arg(long, default_value_t = 0.0)]
    noise: f64,
    /// Run evaluation episodes after every K training episodes of an
    /// environment (0: never). They are reported, not published.
    #[arg(long, default_value_t = 0)]
    eval_every: u64,
    #[arg(long, default_value_t = 1)]
    eval_episodes: u64,
    /// Publish evaluation episodes too.
    #[arg(long)]
    publish_eval: bool,
    /// Check for new policy parameters every this many steps.
    #[arg(long, default_value_t = 100, value_parser = clap::value_parser!(u64).range(1..))]
    refresh_steps: u64,
    /// With `--policy params`: wait up to this many seconds for the first
    /// parameters instead of acting randomly until they arrive.
    #[arg(long, value_parser = raed_client::bounds::seconds)]
    wait_params: Option<f64>,
    /// Create the experiment with this task's schema if it does not exist.
    #[arg(long)]
    create: bool,
    /// Run without a daemon: nothing is published (timing, evaluation).
    #[arg(long)]
    no_publish: bool,
    /// No per-episode lines, only the summary.
    #[arg(long, short = 'q')]
    quiet: bool,
    /// Print the schema of this task's steps (for `raed experiment create
    /// --schema`) and exit.
    #[arg(long)]
    print_schema: bool,
    /// List the tasks (actions, action repeat, steps per episode,
    /// observation fields) and exit.
    #[arg(long)]
    list_tasks: bool,
}

/// Runs the command line `args` (the first is the program name), as
/// `rae-actor` and `raed actor` do.
pub fn main_from<I, T>(args: I) -> ExitCode
where
    I: IntoIterator<Item = T>,
    T: Into<std::ffi::OsString> + Clone,
{
    let a = Args::parse_from(args);
    if a.list_tasks {
        // Written, not println!ed: a reader that stops early (`| head`)
        // ends the listing instead of panicking on the closed pipe.
        use std::io::Write;
        let mut out = std::io::stdout().lock();
        let mut say = |line: String| writeln!(out, "{line}").is_ok();
        if !say(format!(
            "{:<26} {:>7} {:>6} {:>7}  observations",
            "task", "actions", "repeat", "steps"
        )) {
            return ExitCode::SUCCESS;
        }
        for t in crate::tasks::names() {
            let line = match Env::new(&EnvConfig::new(t, 0)) {
                Ok(env) => {
                    let obs: Vec<String> = env
                        .observation_spec()
                        .iter()
                        .map(|f| format!("{}{:?}", f.name, f.shape))
                        .collect();
                    let steps = env.step_limit();
                    format!(
                        "{t:<26} {:>7} {:>6} {steps:>7}  {}",
                        env.action_spec().len(),
                        env.n_sub_steps(),
                        obs.join(" ")
                    )
                }
                Err(e) => format!("{t:<26} cannot load: {e}"),
            };
            if !say(line) {
                break;
            }
        }
        return ExitCode::SUCCESS;
    }
    let pixels = match a.pixels.as_deref().map(PixelConfig::parse).transpose() {
        Ok(p) => p,
        Err(e) => {
            eprintln!("rae-actor: {e}");
            return ExitCode::from(2);
        }
    };
    let model_edits = match crate::dynamics::parse_all(&a.model_set) {
        Ok(e) => e,
        Err(e) => {
            eprintln!("rae-actor: {e}");
            return ExitCode::from(2);
        }
    };
    if a.print_schema {
        // Edits are applied too, so that a study's dry run checks them.
        let cfg = EnvConfig {
            task: a.task.clone(),
            seed: 0,
            time_limit: None,
            pixels,
            state: !a.pixels_only,
            model_edits,
            action_repeat: usize::from(a.action_repeat),
        };
        return match Env::new(&cfg) {
            Ok(env) => {
                println!("{}", env.schema());
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("rae-actor: {e}");
                ExitCode::from(2)
            }
        };
    }
    if a.experiment.is_empty() && !a.no_publish {
        eprintln!("rae-actor: --experiment is required (or --no-publish)");
        return ExitCode::from(2);
    }
    if !(a.noise >= 0.0 && a.noise.is_finite()) {
        eprintln!("rae-actor: --noise must be a finite number >= 0");
        return ExitCode::from(2);
    }
    let mut opts = ActorOptions::new(a.root, &a.experiment, &a.task);
    opts.seed = a.seed;
    opts.pixels = pixels;
    opts.state = !a.pixels_only;
    opts.envs = usize::from(a.envs);
    opts.episodes = a.episodes;
    opts.steps = a.steps;
    opts.time_limit = a.time_limit;
    opts.model_edits = model_edits;
    opts.action_repeat = usize::from(a.action_repeat);
    opts.policy = match a.policy.as_str() {
        "random" => PolicyChoice::Random,
        "params" => PolicyChoice::Params,
        file => PolicyChoice::File(PathBuf::from(file)),
    };
    opts.noise = a.noise;
    opts.eval_every = a.eval_every;
    opts.eval_episodes = a.eval_episodes;
    opts.publish_eval = a.publish_eval;
    opts.refresh_steps = a.refresh_steps;
    // Bounded when parsed (`raed_client::bounds::seconds`).
    opts.wait_params = a.wait_params.map(std::time::Duration::from_secs_f64);
    opts.create = a.create;
    opts.no_publish = a.no_publish;
    opts.episode_lines = !a.quiet;
    if let Err(e) = actor::stop_on_signals() {
        eprintln!("rae-actor: cannot handle SIGINT/SIGTERM: {e}");
        return ExitCode::from(2);
    }
    match actor::run(&opts, &decode_builtin, std::io::stdout().lock()) {
        Ok(summary) => {
            println!("{}", serde_json::json!({ "event": "summary", "summary": summary }));
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("rae-actor: {e}");
            ExitCode::from(1)
        }
    }
}
