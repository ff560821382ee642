//! `raed run STUDY.toml`: a study, end to end. A study file names a task,
//! an agent, seeds, an environment-step budget and conditions (the paper's
//! `scratch`, `rae`, `finetune`, `awac` and `reset`); `raed run` starts a
//! daemon if none runs on the root, and for every run creates an
//! experiment, spawns its learner and actor processes (`rae-learner`,
//! `rae-actor`, found beside `raed` or in `$RAED_BIN_DIR`), shows live
//! progress, stops it at its budget, seals its
//! archive and leaves the run's config, metrics, checkpoint and archive id
//! in its directory. Conditions that replay data name earlier conditions
//! (`from`), whose archives are found through their runs' `run.json`.
//! A failed run is recorded and the others go on; a rerun skips complete
//! runs (and retries the rest); Ctrl-C stops cleanly (runs in flight end
//! `interrupted` and rerun from the start next time).

use crate::child::{sigterm, terminate, wait_for};
use anyhow::{anyhow, bail, Context, Result};
use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};
use raed_client::ipc::control::{Control, ControlRequest, ExperimentSpec, RateLimits};
use raed_client::mix::{Ratio, Schedule};
use raed_client::select::{ArchiveSelector, EpisodeFilter, Selection, SourceSpec};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use std::io::{Read, Seek, SeekFrom};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// A study file.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Study {
    /// Names the study's experiments (`NAME.CONDITION.sSEED`) and its
    /// default output directory (`runs/NAME`).
    pub name: String,
    /// A Control Suite task, `domain.task`.
    pub task: String,
    /// Rendered observations `WxH[:camera]` (with the state unless
    /// `pixels_only`).
    #[serde(default)]
    pub pixels: Option<String>,
    #[serde(default)]
    pub pixels_only: bool,
    /// Edits of the task's model parameters (`rae-actor --model-set`,
    /// e.g. `"body_mass:left_foot=+0.5"`): changed dynamics, for every
    /// condition that gives none of its own.
    #[serde(default)]
    pub model_set: Vec<String>,
    /// Control steps the actors (and the learners' evaluation) hold each
    /// action for, rewards summed (`rae-actor --action-repeat`; PlaNet's
    /// and DrQ's action repeat): 1, the task's own control step, by
    /// default. `env_steps` and the step counts of a run count actions.
    #[serde(default = "one_u32")]
    pub action_repeat: u32,
    /// The agent (sac, d4pg, dmpo, crr, bc) and its settings (a table of
    /// its config keys; empty: its defaults).
    #[serde(default = "default_algorithm")]
    pub algorithm: String,
    #[serde(default)]
    pub agent: toml::Table,
    #[serde(default = "default_seeds")]
    pub seeds: Vec<u64>,
    /// Online environment steps per run.
    pub env_steps: u64,
    #[serde(default = "one")]
    pub actors: usize,
    #[serde(default = "one")]
    pub envs_per_actor: usize,
    #[serde(default = "default_batch")]
    pub batch_size: usize,
    /// Updates per environment step (the daemon paces actors and learner
    /// to it: samples per insert = batch size × this).
    #[serde(default = "default_ups")]
    pub updates_per_step: f64,
    /// Online steps before the first batch.
    #[serde(default = "default_min_size")]
    pub min_size: u64,
    #[serde(default = "default_nstep")]
    pub nstep: u32,
    #[serde(default = "default_gamma")]
    pub gamma: f32,
    #[serde(default = "default_eval_every")]
    pub eval_every_steps: u64,
    #[serde(default = "default_eval_episodes")]
    pub eval_episodes: u64,
    /// Actors' Gaussian exploration noise (default: 0 for SAC, whose
    /// policy explores by itself, 0.3 for D4PG (Acme's, and what its
    /// learning runs used), else 0.2).
    #[serde(default)]
    pub noise: Option<f64>,
    /// Runs of one condition that run at once.
    #[serde(default = "one")]
    pub parallel: usize,
    /// burn threads per learner.
    #[serde(default = "one")]
    pub threads: usize,
    /// Where the learners train: `cpu` (the default), or `cuda:N`, `wgpu`,
    /// `vulkan` with a `rae-learner` built with that feature (`--check`
    /// refuses one that is not built in or cannot run, before any run).
    #[serde(default)]
    pub device: Option<String>,
    /// Online ring size in steps (default: the budget plus 10 000, the
    /// whole run).
    #[serde(default)]
    pub ring_capacity: Option<u64>,
    /// The daemon's data root (default: `--root`, `$RAED_ROOT`, ...).
    #[serde(default)]
    pub root: Option<PathBuf>,
    /// Where runs go (default: `runs/NAME`).
    #[serde(default)]
    pub out: Option<PathBuf>,
    #[serde(rename = "condition")]
    pub conditions: Vec<Condition>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Kind {
    /// Online data only, fresh networks.
    Scratch,
    /// Replay across Experiments: a fixed offline share in every batch.
    Rae,
    /// Offline training on the selected data (CRR or BC), then the best
    /// seed's agent (policy and critic) continues online.
    Finetune,
    /// Offline-only batches for `offline_updates` updates, then offline
    /// and online data as one shared buffer (with CRR by default).
    Awac,
    /// Online data only, all weights and optimiser state reset every
    /// `reset_every` updates.
    Reset,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(untagged)]
pub enum RatioValue {
    Number(f64),
    Text(String),
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Condition {
    pub name: String,
    pub kind: Kind,
    /// This condition's model edits, in place of the study's (`[]`: the
    /// unchanged model).
    #[serde(default)]
    pub model_set: Option<Vec<String>>,
    /// The agent of this condition (default: the study's; `awac`: crr).
    #[serde(default)]
    pub algorithm: Option<String>,
    #[serde(default)]
    pub agent: Option<toml::Table>,
    /// `rae`: the offline share of each batch (0.5, or "1/3").
    #[serde(default)]
    pub ratio: Option<RatioValue>,
    /// Earlier conditions of this study whose runs' archives are replayed
    /// (all their seeds, or with `same_seed` the run of the same seed).
    #[serde(default)]
    pub from: Vec<String>,
    #[serde(default)]
    pub same_seed: bool,
    /// Which episodes of each of those archives (the data regime): "all",
    /// { first = { fraction = 0.5 } }, { last = { count = 20 } },
    /// { uniform = { count = 50, seed = 1 } }, { return_quantile = ... }.
    #[serde(default)]
    pub episodes: EpisodeFilter,
    /// More offline sources in the daemon's own terms (archives by id,
    /// name, tag or lineage: data of other studies).
    #[serde(default)]
    pub select: Vec<SourceSpec>,
    /// `rae`: run it this many times, iteration i replaying every earlier
    /// iteration's archives too.
    #[serde(default = "one_u32")]
    pub iterations: u32,
    /// `finetune`: the offline agent (crr or bc) and its settings.
    #[serde(default)]
    pub offline_algorithm: Option<String>,
    #[serde(default)]
    pub offline_agent: Option<toml::Table>,
    /// `finetune`: offline updates; `awac`: offline-only batches first.
    #[serde(default)]
    pub offline_updates: Option<u64>,
    /// `reset`: updates between weight resets.
    #[serde(default)]
    pub reset_every: Option<u64>,
    #[serde(default)]
    pub seeds: Option<Vec<u64>>,
    #[serde(default)]
    pub env_steps: Option<u64>,
    /// How the online runs' streams pick items: "uniform" (default),
    /// "prioritized" (PER, sac or d4pg), "prioritized:alpha=..,beta=..",
    /// "fifo" or "lifo" (both sides; FIFO/LIFO only the ring's).
    #[serde(default)]
    pub selector: Option<String>,
}

fn default_algorithm() -> String {
    "sac".into()
}
fn default_seeds() -> Vec<u64> {
    vec![0]
}
fn one() -> usize {
    1
}
fn one_u32() -> u32 {
    1
}
fn default_batch() -> usize {
    256
}
fn default_ups() -> f64 {
    1.0
}
fn default_min_size() -> u64 {
    1000
}
fn default_nstep() -> u32 {
    5
}
fn default_gamma() -> f32 {
    0.99
}
fn default_eval_every() -> u64 {
    5000
}
fn default_eval_episodes() -> u64 {
    5
}

/// Learning online (actors and a learner) or offline (a learner only).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    Online,
    Offline,
}

/// One run of the plan: a condition (or its offline phase), an iteration
/// and a seed.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RunPlan {
    pub study: String,
    /// The run's group in the report and its directory: the condition's
    /// name, `NAME.i2` for a later RaE iteration, `NAME.offline` for
    /// finetuning's offline phase.
    pub label: String,
    pub condition: String,
    pub kind: Kind,
    pub phase: Phase,
    pub iteration: u32,
    pub seed: u64,
    pub task: String,
    /// Model edits the actors and the evaluation run with.
    #[serde(default)]
    pub model_set: Vec<String>,
    pub algorithm: String,
    pub agent_config: String,
    pub schedule: Schedule,
    /// Labels whose complete runs' archives this run replays.
    pub from: Vec<String>,
    pub same_seed: bool,
    pub episodes: EpisodeFilter,
    pub select: Vec<SourceSpec>,
    /// Start from the checkpoint of the best run (by final evaluation
    /// return) of this label.
    pub init_from_best_of: Option<String>,
    pub reset_every: u64,
    /// The learner's `--selector` (online phases).
    #[serde(default)]
    pub selector: Option<String>,
    /// Online: environment steps; offline: updates.
    pub budget: u64,
    pub eval_every_steps: u64,
    pub eval_episodes: u64,
    pub experiment: String,
    pub dir: PathBuf,
}

/// Runs in groups: a group starts once the one before it is complete.
pub struct Plan {
    pub groups: Vec<Vec<RunPlan>>,
}

/// Bounds of a study's plan (the paper's studies use 3-10 seeds and up to
/// 5 RaE iterations; these leave room and keep a mistyped number from
/// planning millions of runs).
pub const MAX_SEEDS: usize = 100;
pub const MAX_CONDITIONS: usize = 100;
pub const MAX_ITERATIONS: u32 = 100;

impl Study {
    pub fn load(path: &Path) -> Result<Study> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        Study::parse(&text).with_context(|| format!("{}", path.display()))
    }

    /// A study file's text, parsed and checked (everything `--dry-run`
    /// checks without running `rae-actor` and `rae-learner`).
    pub fn parse(text: &str) -> Result<Study> {
        let s: Study = toml::from_str(text)?;
        s.validate()?;
        Ok(s)
    }

    fn validate(&self) -> Result<()> {
        let ok = |n: &str| {
            !n.is_empty()
                && n.len() <= 24
                && n.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
        };
        if !ok(&self.name) {
            bail!("study name `{}`: 1-24 characters of [A-Za-z0-9_-]", self.name);
        }
        if self.seeds.is_empty()
            || self.env_steps == 0
            || self.actors == 0
            || self.envs_per_actor == 0
            || self.batch_size == 0
            || self.parallel == 0
        {
            bail!("seeds, env_steps, actors, envs_per_actor, batch_size and parallel must be non-empty / positive");
        }
        if !(1..=1000).contains(&self.action_repeat) {
            bail!("action_repeat = {}: must be in 1..=1000", self.action_repeat);
        }
        if !(self.updates_per_step.is_finite() && self.updates_per_step > 0.0) {
            bail!("updates_per_step {} must be > 0", self.updates_per_step);
        }
        // The learner's own bounds (raed_client::batch::ItemSpec), told
        // here, before any run starts.
        if self.nstep == 0 || self.nstep > 1000 {
            bail!("nstep = {}: must be in 1..=1000", self.nstep);
        }
        if !(self.gamma.is_finite() && (0.0..=1.0).contains(&self.gamma)) {
            bail!("gamma = {}: must be a number in [0, 1]", self.gamma);
        }
        if self.seeds.len() > MAX_SEEDS || self.conditions.len() > MAX_CONDITIONS {
            bail!(
                "{} seeds and {} conditions: at most {MAX_SEEDS} and {MAX_CONDITIONS}",
                self.seeds.len(),
                self.conditions.len()
            );
        }
        if self.conditions.is_empty() {
            bail!("no [[condition]]");
        }
        let mut seen: Vec<&str> = Vec::new();
        for c in &self.conditions {
            if !ok(&c.name) {
                bail!("condition name `{}`: 1-24 characters of [A-Za-z0-9_-]", c.name);
            }
            if seen.contains(&c.name.as_str()) {
                bail!("condition `{}` appears twice", c.name);
            }
            for f in &c.from {
                if !seen.contains(&f.as_str()) {
                    bail!(
                        "condition `{}`: `from` names `{f}`, which is not an earlier condition",
                        c.name
                    );
                }
            }
            let replays = !c.from.is_empty() || !c.select.is_empty();
            match c.kind {
                Kind::Rae | Kind::Finetune | Kind::Awac if !replays => {
                    bail!("condition `{}` ({:?}) needs data: `from` or `select`", c.name, c.kind)
                }
                Kind::Scratch | Kind::Reset if replays => bail!(
                    "condition `{}` ({:?}) replays no data; drop `from`/`select`",
                    c.name,
                    c.kind
                ),
                Kind::Reset if c.reset_every.unwrap_or(0) == 0 => {
                    bail!("condition `{}`: reset needs reset_every > 0", c.name)
                }
                _ => {}
            }
            if c.iterations == 0 || (c.iterations > 1 && c.kind != Kind::Rae) {
                bail!("condition `{}`: iterations must be 1 (or more for rae)", c.name);
            }
            if c.iterations > MAX_ITERATIONS {
                bail!(
                    "condition `{}`: {} iterations; at most {MAX_ITERATIONS}",
                    c.name,
                    c.iterations
                );
            }
            if c.env_steps == Some(0) {
                bail!("condition `{}`: env_steps must be > 0", c.name);
            }
            if c.seeds.as_ref().is_some_and(|s| s.is_empty() || s.len() > MAX_SEEDS) {
                bail!("condition `{}`: seeds must list 1 to {MAX_SEEDS}", c.name);
            }
            // (Whether the agent can use it, `rae-learner --check` says.)
            if let Some(s) = &c.selector {
                s.parse::<raed_client::Selector>()
                    .map_err(|e| anyhow!("condition `{}`: {e}", c.name))?;
            }
            if c.kind == Kind::Rae {
                self.ratio_of(c)?;
            } else if c.ratio.is_some() {
                bail!("condition `{}`: only rae takes a ratio", c.name);
            }
            seen.push(&c.name);
        }
        Ok(())
    }

    fn ratio_of(&self, c: &Condition) -> Result<Ratio> {
        Ok(match &c.ratio {
            None => Ratio::HALF,
            Some(RatioValue::Number(x)) => {
                Ratio::from_f64(*x).map_err(|e| anyhow!("condition `{}`: {e}", c.name))?
            }
            Some(RatioValue::Text(t)) => {
                t.parse().map_err(|e| anyhow!("condition `{}`: {e}", c.name))?
            }
        })
    }

    /// The runs, in the order they run.
    /// The runs of the study, in order, with their output directories under
    /// `out` (nothing is written).
    pub fn plan(&self, out: &Path) -> Result<Plan> {
        let mut groups: Vec<Vec<RunPlan>> = Vec::new();
        let agent_text = |t: &toml::Table| {
            toml::to_string(t)
                .map_err(|e| anyhow!("an agent table cannot be written back as TOML: {e}"))
        };
        for c in &self.conditions {
            let seeds = c.seeds.clone().unwrap_or_else(|| self.seeds.clone());
            let budget = c.env_steps.unwrap_or(self.env_steps);
            let agent_config = agent_text(c.agent.as_ref().unwrap_or(&self.agent))
                .with_context(|| format!("condition `{}`", c.name))?;
            let base = |label: String, phase: Phase, iteration: u32, seed: u64| RunPlan {
                study: self.name.clone(),
                experiment: format!("{}.{}.s{}", self.name, label, seed),
                dir: out.join(&label).join(format!("seed{seed}")),
                label,
                condition: c.name.clone(),
                kind: c.kind,
                phase,
                iteration,
                seed,
                task: self.task.clone(),
                model_set: c.model_set.clone().unwrap_or_else(|| self.model_set.clone()),
                algorithm: c.algorithm.clone().unwrap_or_else(|| {
                    if c.kind == Kind::Awac {
                        "crr".into()
                    } else {
                        self.algorithm.clone()
                    }
                }),
                agent_config: agent_config.clone(),
                schedule: Schedule::OnlineOnly,
                from: c.from.clone(),
                same_seed: c.same_seed,
                episodes: c.episodes,
                select: c.select.clone(),
                init_from_best_of: None,
                reset_every: 0,
                selector: if phase == Phase::Online { c.selector.clone() } else { None },
                budget,
                eval_every_steps: self.eval_every_steps,
                eval_episodes: self.eval_episodes,
            };
            match c.kind {
                Kind::Scratch => groups.push(
                    seeds.iter().map(|&s| base(c.name.clone(), Phase::Online, 1, s)).collect(),
                ),
                Kind::Reset => groups.push(
                    seeds
                        .iter()
                        .map(|&s| RunPlan {
                            reset_every: c.reset_every.unwrap_or(0),
                            ..base(c.name.clone(), Phase::Online, 1, s)
                        })
                        .collect(),
                ),
                Kind::Rae => {
                    let ratio = self.ratio_of(c)?;
                    let mut earlier: Vec<String> = Vec::new();
                    for i in 1..=c.iterations {
                        let label =
                            if i == 1 { c.name.clone() } else { format!("{}.i{i}", c.name) };
                        let mut from = c.from.clone();
                        from.extend(earlier.iter().cloned());
                        groups.push(
                            seeds
                                .iter()
                                .map(|&s| RunPlan {
                                    schedule: Schedule::Constant { ratio },
                                    from: from.clone(),
                                    ..base(label.clone(), Phase::Online, i, s)
                                })
                                .collect(),
                        );
                        earlier.push(label);
                    }
                }
                Kind::Awac => {
                    let k = c.offline_updates.unwrap_or(25_000);
                    groups.push(
                        seeds
                            .iter()
                            .map(|&s| RunPlan {
                                schedule: Schedule::OfflineThenShared { offline_batches: k },
                                ..base(c.name.clone(), Phase::Online, 1, s)
                            })
                            .collect(),
                    );
                }
                Kind::Finetune => {
                    let algo = c.offline_algorithm.clone().unwrap_or_else(|| "crr".into());
                    let agent = agent_text(
                        c.offline_agent
                            .as_ref()
                            .or(c.agent.as_ref())
                            .unwrap_or(&toml::Table::new()),
                    )
                    .with_context(|| format!("condition `{}`", c.name))?;
                    let offline = format!("{}.offline", c.name);
                    let updates = c.offline_updates.unwrap_or(20_000);
                    groups.push(
                        seeds
                            .iter()
                            .map(|&s| RunPlan {
                                algorithm: algo.clone(),
                                agent_config: agent.clone(),
                                schedule: Schedule::OfflineOnly,
                                budget: updates,
                                ..base(offline.clone(), Phase::Offline, 1, s)
                            })
                            .collect(),
                    );
                    groups.push(
                        seeds
                            .iter()
                            .map(|&s| RunPlan {
                                algorithm: algo.clone(),
                                agent_config: agent.clone(),
                                from: vec![],
                                select: vec![],
                                init_from_best_of: Some(offline.clone()),
                                ..base(c.name.clone(), Phase::Online, 1, s)
                            })
                            .collect(),
                    );
                }
            }
        }
        for g in &groups {
            for r in g {
                if r.experiment.len() > 64 {
                    bail!("experiment name `{}` is longer than 64 characters: shorten the study or condition name", r.experiment);
                }
            }
        }
        Ok(Plan { groups })
    }

    fn noise(&self, algorithm: &str) -> f64 {
        self.noise.unwrap_or(match algorithm {
            "sac" => 0.0,
            "d4pg" => 0.3,
            _ => 0.2,
        })
    }
}

/// What a run leaves in `run.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RunRecord {
    /// `complete`, `failed` or `interrupted`.
    pub status: String,
    pub plan: RunPlan,
    pub archive: Option<String>,
    /// Archives it replayed.
    pub sources: Vec<String>,
    pub init_from: Option<PathBuf>,
    pub summary: Option<Value>,
    pub seal: Option<Value>,
    /// The daemon's counters of the experiment just before it was closed
    /// (steps, episodes, batches, offline and online items, the realised
    /// share).
    pub daemon_status: Option<Value>,
    /// Failed actor processes replaced during the run.
    #[serde(default)]
    pub actor_restarts: u64,
    pub wall_seconds: f64,
    pub error: Option<String>,
}

pub fn read_record(dir: &Path) -> Option<RunRecord> {
    serde_json::from_slice(&std::fs::read(dir.join("run.json")).ok()?).ok()
}

fn write_record(r: &RunRecord) -> Result<()> {
    let tmp = r.plan.dir.join("run.json.tmp");
    std::fs::write(&tmp, serde_json::to_vec_pretty(r)?)?;
    std::fs::rename(&tmp, r.plan.dir.join("run.json"))?;
    Ok(())
}

/// Set by SIGINT or SIGTERM while a study runs.
static STOP: std::sync::LazyLock<std::sync::Arc<AtomicBool>> =
    std::sync::LazyLock::new(Default::default);

/// Options of `raed run`.
pub struct RunOptions {
    pub study: PathBuf,
    pub root: PathBuf,
    pub root_given: bool,
    pub out: Option<PathBuf>,
    /// Print the plan and exit.
    pub dry_run: bool,
}

/// The daemon a study uses: one already running on the root, or one it
/// starts (and stops at the end).
struct DaemonHandle {
    child: Option<Child>,
    root: PathBuf,
}

impl DaemonHandle {
    fn ensure(root: &Path, log: &Path) -> Result<DaemonHandle> {
        if status_ok(root) {
            return Ok(DaemonHandle { child: None, root: root.to_path_buf() });
        }
        std::fs::create_dir_all(root)?;
        let mut child = Command::new(std::env::current_exe()?)
            .arg("start")
            .arg("--root")
            .arg(root)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(log)?)
            .process_group(0)
            .spawn()
            .context("cannot start the daemon")?;
        let deadline = Instant::now() + Duration::from_secs(30);
        while !status_ok(root) {
            if let Some(st) = child.try_wait()? {
                bail!("the daemon exited ({st}) at start; see {}", log.display());
            }
            if Instant::now() > deadline {
                let _ = child.kill();
                bail!("the daemon did not answer within 30 s; see {}", log.display());
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        Ok(DaemonHandle { child: Some(child), root: root.to_path_buf() })
    }

    fn stop(&mut self) {
        if let Some(mut c) = self.child.take() {
            if let Ok(ctl) = Control::connect(&self.root) {
                let _ = ctl.call(&ControlRequest::Shutdown);
            }
            if wait_for(&mut c, Duration::from_secs(30)).is_none() {
                terminate(&mut c, Duration::from_secs(10));
            }
        }
    }
}

impl Drop for DaemonHandle {
    fn drop(&mut self) {
        self.stop();
    }
}

fn status_ok(root: &Path) -> bool {
    Control::connect(root).and_then(|c| c.call(&ControlRequest::Status)).is_ok()
}

/// Follows a learner's metrics file.
#[derive(Default)]
struct Tail {
    offset: u64,
    partial: Vec<u8>,
    update: u64,
    env_steps: u64,
    eval: Option<f64>,
    share: Option<f64>,
    seconds: f64,
    new_eval: bool,
}

impl Tail {
    fn poll(&mut self, path: &Path) {
        let Ok(mut f) = std::fs::File::open(path) else { return };
        if f.seek(SeekFrom::Start(self.offset)).is_err() {
            return;
        }
        let mut buf = Vec::new();
        if f.read_to_end(&mut buf).is_err() {
            return;
        }
        self.offset += buf.len() as u64;
        self.partial.extend_from_slice(&buf);
        while let Some(nl) = self.partial.iter().position(|&b| b == b'\n') {
            let line: Vec<u8> = self.partial.drain(..=nl).collect();
            let Ok(v) = serde_json::from_slice::<Value>(&line) else { continue };
            self.update = v["update"].as_u64().unwrap_or(self.update);
            self.env_steps = v["env_steps"].as_u64().unwrap_or(self.env_steps);
            self.seconds = v["seconds"].as_f64().unwrap_or(self.seconds);
            if let Some(s) = v["offline_share"].as_f64() {
                self.share = Some(s);
            }
            if let Some(r) = v["eval_return"].as_f64() {
                self.eval = Some(r);
                self.new_eval = true;
            }
        }
    }
}

/// A run in flight.
struct Active {
    plan: RunPlan,
    learner: Child,
    actors: Vec<Child>,
    started: Instant,
    actors_done_at: Option<Instant>,
    tail: Tail,
    bar: ProgressBar,
    sources: Vec<String>,
    init_from: Option<PathBuf>,
    actor_restarts: u64,
}

fn exe() -> Result<PathBuf> {
    std::env::current_exe().context("cannot find the raed executable")
}

/// The archive ids a run replays: the complete runs of the labels it
/// names (all seeds, or its own), as one source with its episode filter,
/// plus its explicit sources.
fn sources_of(plan: &RunPlan, groups: &[Vec<RunPlan>]) -> Result<(Selection, Vec<String>)> {
    let mut ids = Vec::new();
    for label in &plan.from {
        for r in groups
            .iter()
            .flatten()
            .filter(|r| &r.label == label && (!plan.same_seed || r.seed == plan.seed))
        {
            let rec = read_record(&r.dir)
                .filter(|x| x.status == "complete")
                .ok_or_else(|| anyhow!("run {} is not complete", r.dir.display()))?;
            let id =
                rec.archive.ok_or_else(|| anyhow!("run {} has no archive", r.dir.display()))?;
            if rec.seal.as_ref().and_then(|s| s["episodes"].as_u64()).unwrap_or(0) > 0 {
                ids.push(id);
            }
        }
    }
    let mut sources = Vec::new();
    if !ids.is_empty() {
        sources.push(SourceSpec {
            archives: ArchiveSelector::Ids(ids.clone()),
            episodes: plan.episodes,
            weight: None,
        });
    }
    sources.extend(plan.select.iter().cloned());
    if plan.schedule.uses_offline() && sources.is_empty() {
        bail!("{} replays data but its sources hold no episodes", plan.experiment);
    }
    Ok((Selection { sources }, ids))
}

/// The checkpoint of the label's best complete run (by its final
/// evaluation return).
fn best_checkpoint(label: &str, groups: &[Vec<RunPlan>]) -> Result<PathBuf> {
    let mut best: Option<(f64, PathBuf)> = None;
    for r in groups.iter().flatten().filter(|r| r.label == label) {
        let rec = read_record(&r.dir)
            .filter(|x| x.status == "complete")
            .ok_or_else(|| anyhow!("run {} is not complete", r.dir.display()))?;
        let ret = rec
            .summary
            .as_ref()
            .and_then(|s| s["last_eval_return"].as_f64())
            .unwrap_or(f64::NEG_INFINITY);
        if best.as_ref().is_none_or(|(b, _)| ret > *b) {
            best = Some((ret, r.dir.join("checkpoint")));
        }
    }
    best.map(|b| b.1).ok_or_else(|| anyhow!("no run of `{label}`"))
}

fn start_run(
    study: &Study,
    plan: &RunPlan,
    groups: &[Vec<RunPlan>],
    root: &Path,
    mp: &MultiProgress,
) -> Result<Active> {
    if plan.dir.exists() {
        std::fs::remove_dir_all(&plan.dir)
            .with_context(|| format!("cannot clear {}", plan.dir.display()))?;
    }
    std::fs::create_dir_all(&plan.dir)?;
    let (selection, sources) = sources_of(plan, groups)?;
    let init_from =
        plan.init_from_best_of.as_deref().map(|l| best_checkpoint(l, groups)).transpose()?;
    let schema = task_schema(study, &plan.task, &plan.model_set)?;
    let online = plan.phase == Phase::Online;
    let spi = study.batch_size as f64 * study.updates_per_step;
    // Paced: the learner samples `updates_per_step` batches per inserted
    // step; either side may run 200 steps (plus a chunk) ahead.
    let rate = if online {
        RateLimits {
            min_size_to_sample: study.min_size,
            samples_per_insert: Some(spi),
            error_buffer: spi * 232.0 + study.batch_size as f64,
            max_wait_ms: 60_000,
            ..RateLimits::default()
        }
    } else {
        RateLimits::default()
    };
    let spec = ExperimentSpec {
        name: plan.experiment.clone(),
        task: plan.task.clone(),
        algorithm: plan.algorithm.clone(),
        seed: plan.seed,
        tags: vec![
            format!("study={}", plan.study),
            format!("condition={}", plan.condition),
            format!("{}/{}", plan.study, plan.label),
            format!("seed={}", plan.seed),
            format!("iteration={}", plan.iteration),
        ],
        schema,
        ring_capacity: if online {
            study.ring_capacity.unwrap_or(plan.budget + 10_000)
        } else {
            1024
        },
        selection,
        schedule: plan.schedule,
        rate,
        chunk_steps: 32,
        model_edits: plan.model_set.clone(),
        action_repeat: study.action_repeat,
    };
    let ctl = Control::connect(root)?;
    if let Err(e) = ctl.call(&ControlRequest::CreateExperiment(spec.clone())) {
        if !e.to_string().contains("exists") {
            return Err(anyhow!("creating experiment {}: {e}", plan.experiment));
        }
        // Left open by an earlier, interrupted runner: seal it, start anew.
        ctl.call(&ControlRequest::CloseExperiment { name: plan.experiment.clone() })?;
        ctl.call(&ControlRequest::CreateExperiment(spec.clone()))
            .with_context(|| format!("creating experiment {}", plan.experiment))?;
    }
    std::fs::write(plan.dir.join("agent.toml"), &plan.agent_config)?;
    std::fs::write(
        plan.dir.join("config.json"),
        serde_json::to_vec_pretty(
            &json!({ "plan": plan, "experiment": spec, "sources": sources, "init_from": init_from }),
        )?,
    )?;
    let mut learner = Command::new(program("rae-learner")?);
    learner
        .arg("--root")
        .arg(root)
        .args(["-x", &plan.experiment, "--task", &plan.task, "--algo", &plan.algorithm])
        .arg("--config")
        .arg(plan.dir.join("agent.toml"))
        .args(["--seed", &plan.seed.to_string(), "--threads", &study.threads.to_string()])
        .args(study.device.as_deref().map(|d| ["--device", d]).into_iter().flatten())
        .args([
            "--batch-size",
            &study.batch_size.to_string(),
            "--nstep",
            &study.nstep.to_string(),
            "--gamma",
            &study.gamma.to_string(),
        ])
        .args([
            "--eval-episodes",
            &plan.eval_episodes.to_string(),
            "--eval-seed",
            &(1_000_000 + plan.seed).to_string(),
        ])
        .arg("--metrics")
        .arg(plan.dir.join("metrics.jsonl"))
        .arg("--checkpoint-dir")
        .arg(plan.dir.join("checkpoint"))
        .args(["--progress-secs", "60"]);
    for e in &plan.model_set {
        learner.args(["--model-set", e]);
    }
    if study.action_repeat != 1 {
        learner.args(["--action-repeat", &study.action_repeat.to_string()]);
    }
    if online {
        learner.args([
            "--max-env-steps",
            &plan.budget.to_string(),
            "--eval-every-steps",
            &plan.eval_every_steps.to_string(),
        ]);
    } else {
        // Offline: no environment steps; one evaluation, at the end.
        learner.args([
            "--max-updates",
            &plan.budget.to_string(),
            "--eval-every-steps",
            &u64::MAX.to_string(),
        ]);
    }
    if plan.reset_every > 0 {
        learner.args(["--reset-every", &plan.reset_every.to_string()]);
    }
    if let Some(s) = &plan.selector {
        learner.args(["--selector", s]);
    }
    if let Some(c) = &init_from {
        learner.arg("--init-from").arg(c);
    }
    if let Some(camera) = study
        .pixels
        .as_deref()
        .and_then(|p| p.split_once(':'))
        .map(|(_, c)| c)
        .filter(|c| !c.is_empty())
    {
        learner.args(["--camera", camera]); // evaluation renders what the actors see
    }
    let learner = learner
        .stdin(Stdio::null())
        .stdout(std::fs::File::create(plan.dir.join("learner.json"))?)
        .stderr(std::fs::File::create(plan.dir.join("learner.log"))?)
        .process_group(0)
        .spawn()
        .context("cannot start the learner")?;
    let mut actors = Vec::new();
    if online {
        for k in 0..study.actors {
            actors.push(spawn_actor(study, plan, root, k, 0)?);
        }
    }
    let bar = mp.add(ProgressBar::new(plan.budget));
    bar.set_style(
        ProgressStyle::with_template("{prefix:<28} [{bar:24}] {pos:>7}/{len:7} {msg}")
            .expect("a valid template")
            .progress_chars("=> "),
    );
    bar.set_prefix(format!("{}/seed{}", plan.label, plan.seed));
    bar.set_message(if online { "starting" } else { "offline updates" });
    Ok(Active {
        plan: plan.clone(),
        learner,
        actors,
        started: Instant::now(),
        actors_done_at: None,
        tail: Tail::default(),
        bar,
        sources,
        init_from,
        actor_restarts: 0,
    })
}

/// Actor process `k` of a run; a replacement (`attempt` > 0) gets its own
/// seed and appends to the same log.
fn spawn_actor(
    study: &Study,
    plan: &RunPlan,
    root: &Path,
    k: usize,
    attempt: u64,
) -> Result<Child> {
    let per_actor = plan.budget.div_ceil(study.actors as u64) + 2000;
    let mut a = Command::new(program("rae-actor")?);
    a.arg("--root")
        .arg(root)
        .args(["-x", &plan.experiment, "--task", &plan.task, "--policy", "params", "-q"])
        .args(plan.model_set.iter().flat_map(|e| ["--model-set", e.as_str()]))
        .args(["--action-repeat", &study.action_repeat.to_string()])
        .args([
            "--seed",
            &(plan.seed * 1000 + k as u64 + 1 + 100 * attempt).to_string(),
            "--envs",
            &study.envs_per_actor.to_string(),
        ])
        .args([
            "--noise",
            &study.noise(&plan.algorithm).to_string(),
            "--steps",
            &per_actor.to_string(),
        ]);
    if let Some(p) = &study.pixels {
        a.args(["--pixels", p]);
        if study.pixels_only {
            a.arg("--pixels-only");
        }
    }
    let log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(plan.dir.join(format!("actor-{k}.log")))?;
    let out = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(plan.dir.join(format!("actor-{k}.jsonl")))?;
    a.stdin(Stdio::null())
        .stdout(out)
        .stderr(log)
        .process_group(0)
        .spawn()
        .context("cannot start an actor")
}

/// Replacements of failed actors a run may make.
const ACTOR_RESTARTS: u64 = 5;

/// The schema of `task`'s steps as the study's actors publish them (with
/// its pixels), from `rae-actor --print-schema` (which also checks the
/// task name, the pixel size and the model edits).
fn task_schema(
    study: &Study,
    task: &str,
    model_set: &[String],
) -> Result<raed_client::schema::Schema> {
    let mut c = Command::new(program("rae-actor")?);
    c.args(["--task", task, "--print-schema"]);
    for e in model_set {
        c.args(["--model-set", e]);
    }
    if let Some(p) = &study.pixels {
        c.args(["--pixels", p]);
        if study.pixels_only {
            c.arg("--pixels-only");
        }
    }
    let out = c.stdin(Stdio::null()).output().context("cannot run rae-actor --print-schema")?;
    if !out.status.success() {
        bail!("task {task}: {}", String::from_utf8_lossy(&out.stderr).trim());
    }
    let text = String::from_utf8_lossy(&out.stdout);
    raed_client::schema::Schema::parse(text.trim()).map_err(|e| {
        anyhow!("task {task}: rae-actor printed a schema that does not parse ({e}): {text}")
    })
}

/// Asks `rae-learner --check` whether a run's agent, settings, task and
/// n-step item would be taken.
fn check_agent(study: &Study, r: &RunPlan, schema: &raed_client::schema::Schema) -> Result<()> {
    let dir = tempfile_dir()?;
    let config = dir.join("agent.toml");
    std::fs::write(&config, &r.agent_config)?;
    let out = Command::new(program("rae-learner")?)
        .args(["--check", &schema.to_string(), "--task", &r.task, "--algo", &r.algorithm])
        .arg("--config")
        .arg(&config)
        .args([
            "--batch-size",
            &study.batch_size.to_string(),
            "--nstep",
            &study.nstep.to_string(),
            "--gamma",
            &study.gamma.to_string(),
        ])
        .args(r.selector.as_deref().map(|s| ["--selector", s]).into_iter().flatten())
        .args(study.device.as_deref().map(|d| ["--device", d]).into_iter().flatten())
        .stdin(Stdio::null())
        .output()
        .context("cannot run rae-learner --check");
    let _ = std::fs::remove_dir_all(&dir);
    let out = out?;
    if !out.status.success() {
        bail!(
            "condition `{}` ({} on {}): {}",
            r.condition,
            r.algorithm,
            r.task,
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    Ok(())
}

/// A private scratch directory for this process.
fn tempfile_dir() -> Result<PathBuf> {
    use std::os::unix::fs::DirBuilderExt;
    static N: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
    let dir = std::env::temp_dir().join(format!(
        "raed-check-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    ));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::DirBuilder::new()
        .mode(0o700)
        .create(&dir)
        .with_context(|| format!("cannot create {}", dir.display()))?;
    Ok(dir)
}

/// A raed program: `$RAED_BIN_DIR/NAME`, else beside this executable (where
/// cargo builds them), else NAME on the PATH.
pub fn program(name: &str) -> Result<PathBuf> {
    if let Some(dir) = std::env::var_os("RAED_BIN_DIR").filter(|d| !d.is_empty()) {
        return Ok(PathBuf::from(dir).join(name));
    }
    let beside = exe()?.parent().map(|d| d.join(name));
    match beside {
        Some(p) if p.is_file() => Ok(p),
        _ => Ok(PathBuf::from(name)),
    }
}

/// Polls a run; `Some` once it has ended.
fn poll_run(
    study: &Study,
    a: &mut Active,
    root: &Path,
    mp: &MultiProgress,
    hidden: bool,
) -> Result<Option<RunRecord>> {
    a.tail.poll(&a.plan.dir.join("metrics.jsonl"));
    let online = a.plan.phase == Phase::Online;
    a.bar.set_position(if online {
        a.tail.env_steps.min(a.plan.budget)
    } else {
        a.tail.update.min(a.plan.budget)
    });
    let ups = if a.tail.seconds > 0.0 { a.tail.update as f64 / a.tail.seconds } else { 0.0 };
    let eval = a.tail.eval.map(|r| format!("{r:.1}")).unwrap_or_else(|| "-".into());
    let share = a.tail.share.map(|s| format!("{s:.3}")).unwrap_or_else(|| "-".into());
    a.bar.set_message(format!(
        "updates {} ({ups:.0}/s) | eval {eval} | offline share {share}",
        a.tail.update
    ));
    if a.tail.new_eval {
        a.tail.new_eval = false;
        if hidden {
            eprintln!("raed run: {}/seed{}: env steps {} | updates {} | eval return {eval} | offline share {share}", a.plan.label, a.plan.seed, a.tail.env_steps, a.tail.update);
        }
    }
    let stopping = STOP.load(Ordering::SeqCst);
    let status = match a.learner.try_wait()? {
        Some(s) => Some(s),
        None if stopping => {
            terminate(&mut a.learner, Duration::from_secs(5));
            None
        }
        None => {
            // An actor that failed (a crash, a lost daemon connection) while
            // the run goes on is replaced, a few times at most; one that
            // ended its step budget is not.
            for k in 0..a.actors.len() {
                if let Ok(Some(st)) = a.actors[k].try_wait() {
                    if !st.success()
                        && a.actor_restarts < ACTOR_RESTARTS
                        && a.tail.env_steps < a.plan.budget
                    {
                        a.actor_restarts += 1;
                        let line = format!(
                            "raed run: {}/seed{}: actor {k} exited ({st}); starting a replacement",
                            a.plan.label, a.plan.seed
                        );
                        if mp.println(&line).is_err() || hidden {
                            eprintln!("{line}");
                        }
                        a.actors[k] = spawn_actor(study, &a.plan, root, k, a.actor_restarts)?;
                    }
                }
            }
            if online && a.actors.iter_mut().all(|c| matches!(c.try_wait(), Ok(Some(_)))) {
                let since = *a.actors_done_at.get_or_insert_with(Instant::now);
                if since.elapsed() > Duration::from_secs(120) {
                    terminate(&mut a.learner, Duration::from_secs(5));
                    return finish(
                        a,
                        root,
                        mp,
                        "failed",
                        Some(
                            "every actor exited before the budget was reached; see actor-*.log"
                                .into(),
                        ),
                    )
                    .map(Some);
                }
            }
            return Ok(None);
        }
    };
    let (state, err) = match status {
        _ if stopping => ("interrupted", Some("stopped by a signal".to_string())),
        Some(s) if s.success() => ("complete", None),
        Some(s) => (
            "failed",
            Some(format!(
                "the learner exited with {s}: {}",
                log_tail(&a.plan.dir.join("learner.log"))
            )),
        ),
        None => ("interrupted", None),
    };
    finish(a, root, mp, state, err).map(Some)
}

fn log_tail(p: &Path) -> String {
    let t = std::fs::read_to_string(p).unwrap_or_default();
    let lines: Vec<&str> = t.lines().collect();
    lines[lines.len().saturating_sub(5)..].join(" / ")
}

fn finish(
    a: &mut Active,
    root: &Path,
    mp: &MultiProgress,
    status: &str,
    error: Option<String>,
) -> Result<RunRecord> {
    // Actors stop on SIGTERM and flush; the limiter may hold their last
    // chunks (the learner has stopped sampling), so after a moment the
    // experiment is closed (its open episodes end truncated and are
    // archived), which ends any wait of theirs, and stragglers are killed.
    a.actors.iter_mut().for_each(sigterm);
    let deadline = Instant::now() + Duration::from_secs(3);
    while Instant::now() < deadline
        && !a.actors.iter_mut().all(|c| matches!(c.try_wait(), Ok(Some(_))))
    {
        std::thread::sleep(Duration::from_millis(20));
    }
    let ctl = Control::connect(root)?;
    let daemon_status = ctl.call(&ControlRequest::ListExperiments).ok().and_then(|v| {
        v.as_array()
            .and_then(|list| list.iter().find(|e| e["name"] == a.plan.experiment.as_str()).cloned())
    });
    let closed = ctl.call(&ControlRequest::CloseExperiment { name: a.plan.experiment.clone() });
    let (archive, seal) = match &closed {
        Ok(v) => (v["archive"].as_str().map(str::to_string), Some(v["seal"].clone())),
        Err(_) => (None, None),
    };
    for c in &mut a.actors {
        terminate(c, Duration::from_secs(10));
    }
    let summary = std::fs::read_to_string(a.plan.dir.join("learner.json"))
        .ok()
        .and_then(|t| t.lines().rev().find_map(|l| serde_json::from_str::<Value>(l).ok()))
        .map(|v| v["summary"].clone());
    let mut status = status.to_string();
    let mut error = error;
    if status == "complete" {
        if let Err(e) = &closed {
            status = "failed".into();
            error = Some(format!("sealing the archive: {e}"));
        }
    }
    let rec = RunRecord {
        status: status.clone(),
        plan: a.plan.clone(),
        archive,
        sources: a.sources.clone(),
        init_from: a.init_from.clone(),
        summary,
        seal,
        daemon_status,
        actor_restarts: a.actor_restarts,
        wall_seconds: a.started.elapsed().as_secs_f64(),
        error,
    };
    write_record(&rec)?;
    let ret = rec
        .summary
        .as_ref()
        .and_then(|s| s["last_eval_return"].as_f64())
        .map(|r| format!("{r:.1}"))
        .unwrap_or_else(|| "-".into());
    a.bar.finish_and_clear();
    mp.remove(&a.bar);
    let line = format!(
        "raed run: {}/seed{} {status} in {:.0} s | final eval return {ret}",
        a.plan.label, a.plan.seed, rec.wall_seconds
    );
    if mp.println(&line).is_err() || a.bar.is_hidden() {
        eprintln!("{line}");
    }
    Ok(rec)
}

/// `raed run`: runs the study's plan; returns its output directory and
/// the runs that failed (a failed run does not stop the others).
pub fn run(o: &RunOptions) -> Result<(PathBuf, Vec<String>)> {
    let study = Study::load(&o.study)?;
    let out = o
        .out
        .clone()
        .or_else(|| study.out.clone())
        .unwrap_or_else(|| PathBuf::from("runs").join(&study.name));
    let root = if o.root_given {
        o.root.clone()
    } else {
        study.root.clone().unwrap_or_else(|| o.root.clone())
    };
    let plan = study.plan(&out)?;
    // What the runs' programs would refuse is told now, with the dry run
    // too: each task's schema from rae-actor, and each agent with its
    // settings, n-step item and task checked by rae-learner.
    let mut schemas = std::collections::BTreeMap::new();
    for (task, edits) in plan
        .groups
        .iter()
        .flatten()
        .map(|r| (r.task.clone(), r.model_set.clone()))
        .collect::<std::collections::BTreeSet<_>>()
    {
        let schema = task_schema(&study, &task, &edits)?;
        schemas.insert(task, schema);
    }
    let mut checked = std::collections::BTreeSet::new();
    for r in plan.groups.iter().flatten() {
        if checked.insert((r.task.clone(), r.algorithm.clone(), r.agent_config.clone())) {
            check_agent(&study, r, &schemas[&r.task])?;
        }
    }
    if o.dry_run {
        for g in &plan.groups {
            for r in g {
                println!(
                    "{:<28} {:?} {:?} algo {} budget {} from {:?} -> {}",
                    format!("{}/seed{}", r.label, r.seed),
                    r.phase,
                    r.schedule,
                    r.algorithm,
                    r.budget,
                    r.from,
                    r.dir.display()
                );
            }
        }
        return Ok((out, Vec::new()));
    }
    std::fs::create_dir_all(&out)?;
    std::fs::write(out.join("study.toml"), std::fs::read(&o.study)?)?;
    std::fs::write(
        out.join("study.json"),
        serde_json::to_vec_pretty(&json!({ "study": study, "root": root, "runs": plan.groups }))?,
    )?;
    STOP.store(false, Ordering::SeqCst);
    for signal in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(signal, std::sync::Arc::clone(&STOP))?;
    }
    let mut daemon = DaemonHandle::ensure(&root, &out.join("daemon.log"))?;
    let mp = MultiProgress::with_draw_target(ProgressDrawTarget::stderr());
    let hidden = mp.is_hidden();
    let total: usize = plan.groups.iter().map(Vec::len).sum();
    let mut done = 0usize;
    let mut failures: Vec<String> = Vec::new();
    let result = (|| -> Result<()> {
        for g in &plan.groups {
            let mut queue: Vec<&RunPlan> = Vec::new();
            for r in g {
                if read_record(&r.dir).is_some_and(|x| x.status == "complete") {
                    done += 1;
                    eprintln!("raed run: {}/seed{} is complete: skipped", r.label, r.seed);
                } else {
                    queue.push(r);
                }
            }
            queue.reverse();
            let mut active: Vec<Active> = Vec::new();
            while !queue.is_empty() || !active.is_empty() {
                while active.len() < study.parallel && !STOP.load(Ordering::SeqCst) {
                    let Some(r) = queue.pop() else { break };
                    match start_run(&study, r, &plan.groups, &root, &mp) {
                        Ok(a) => active.push(a),
                        Err(e) => {
                            let line = format!("{}/seed{}: cannot start: {e:#}", r.label, r.seed);
                            eprintln!("raed run: {line}");
                            failures.push(line);
                        }
                    }
                }
                if STOP.load(Ordering::SeqCst) {
                    queue.clear();
                }
                let mut k = 0;
                while k < active.len() {
                    match poll_run(&study, &mut active[k], &root, &mp, hidden) {
                        Ok(None) => k += 1,
                        Ok(Some(rec)) => {
                            active.remove(k);
                            done += usize::from(rec.status == "complete");
                            if rec.status == "failed" {
                                failures.push(format!(
                                    "{}/seed{}: {}",
                                    rec.plan.label,
                                    rec.plan.seed,
                                    rec.error.unwrap_or_default()
                                ));
                            }
                        }
                        Err(e) => {
                            let a = active.remove(k);
                            failures.push(format!("{}/seed{}: {e:#}", a.plan.label, a.plan.seed));
                        }
                    }
                }
                std::thread::sleep(Duration::from_millis(250));
            }
            if STOP.load(Ordering::SeqCst) {
                bail!("interrupted: {done} of {total} runs complete; rerun the same command to continue");
            }
        }
        Ok(())
    })();
    daemon.stop();
    result?;
    if !failures.is_empty() {
        // Later runs went on (those needing a failed run's data could not
        // start); a rerun retries every run that is not complete.
        eprintln!(
            "raed run: {} of {total} runs complete; {} failed:\n  {}",
            done,
            failures.len(),
            failures.join("\n  ")
        );
        return Ok((out, failures));
    }
    eprintln!("raed run: {total} runs complete in {}", out.display());
    Ok((out, failures))
}

/// The `study` fuzz target (`fuzz/`): any bytes as a study file are parsed,
/// checked and planned without a panic; a study that plans has at most the
/// runs the limits allow.
pub fn fuzz_parse(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else { return };
    let Ok(study) = Study::parse(text) else { return };
    if let Ok(plan) = study.plan(Path::new("/nonexistent/raed-fuzz")) {
        let runs: usize = plan.groups.iter().map(Vec::len).sum();
        assert!(
            runs <= MAX_CONDITIONS * MAX_SEEDS * MAX_ITERATIONS as usize * 2,
            "{runs} runs planned"
        );
    }
}
