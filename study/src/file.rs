//! The study file (`raed run STUDY.toml`): a task, an agent, seeds, an
//! environment-step budget and conditions (the paper's `scratch`, `rae`,
//! `finetune`, `awac` and `reset`), parsed and checked before anything
//! runs.

use crate::plan::{MAX_CONDITIONS, MAX_ITERATIONS, MAX_SEEDS};
use anyhow::{anyhow, bail, Context, Result};
use raed_client::batch::MAX_NSTEP;
use raed_client::mix::{MixError, Ratio};
use raed_client::select::{EpisodeFilter, SourceSpec};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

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
enum RatioValue {
    Number(f64),
    Text(String),
}

/// One condition of a study, checked: the keys every kind has, and in
/// [`Condition::what`] its kind with that kind's keys alone.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(try_from = "ConditionFile", into = "ConditionFile")]
pub struct Condition {
    pub name: String,
    /// This condition's model edits, in place of the study's (`[]`: the
    /// unchanged model).
    pub model_set: Option<Vec<String>>,
    /// The agent of this condition (default: the study's; `awac`: crr).
    pub algorithm: Option<String>,
    pub agent: Option<toml::Table>,
    /// Earlier conditions of this study whose runs' archives are replayed
    /// (all their seeds, or with `same_seed` the run of the same seed).
    pub from: Vec<String>,
    pub same_seed: bool,
    /// Which episodes of each of those archives (the data regime).
    pub episodes: EpisodeFilter,
    /// More offline sources in the daemon's own terms.
    pub select: Vec<SourceSpec>,
    pub seeds: Option<Vec<u64>>,
    pub env_steps: Option<u64>,
    /// How the online runs' streams pick items (`rae-learner --selector`).
    pub selector: Option<String>,
    pub what: Variant,
}

/// What a condition does, with the keys of its kind.
#[derive(Clone, Debug, PartialEq)]
pub enum Variant {
    /// Online data only, fresh networks.
    Scratch,
    /// A fixed offline share in every batch; `iterations` runs in a row,
    /// each replaying the earlier ones' archives too.
    Rae { ratio: Ratio, iterations: u32 },
    /// Offline training (`offline_algorithm`, `offline_updates`), then the
    /// best seed's agent continues online.
    Finetune { offline_algorithm: String, offline_agent: Option<toml::Table>, offline_updates: u64 },
    /// Offline-only batches for `offline_updates`, then one shared buffer.
    Awac { offline_updates: u64 },
    /// Online only, every weight reset each `reset_every` updates.
    Reset { reset_every: u64 },
}

impl Condition {
    pub fn kind(&self) -> Kind {
        match self.what {
            Variant::Scratch => Kind::Scratch,
            Variant::Rae { .. } => Kind::Rae,
            Variant::Finetune { .. } => Kind::Finetune,
            Variant::Awac { .. } => Kind::Awac,
            Variant::Reset { .. } => Kind::Reset,
        }
    }

    /// Runs in a row (more than 1 only for `rae`).
    pub fn iterations(&self) -> u32 {
        match self.what {
            Variant::Rae { iterations, .. } => iterations,
            _ => 1,
        }
    }
}

/// Offline updates of finetuning's offline phase when none are given.
pub const FINETUNE_OFFLINE_UPDATES: u64 = 20_000;
/// Offline-only batches of `awac` when none are given.
pub const AWAC_OFFLINE_UPDATES: u64 = 25_000;

impl TryFrom<ConditionFile> for Condition {
    type Error = String;

    fn try_from(c: ConditionFile) -> Result<Condition, String> {
        let name = c.name.clone();
        // A key of another kind is a mistake the run would ignore: refused.
        let alone = |key: &str, given: bool, kinds: &str| -> Result<(), String> {
            match given {
                true => Err(format!("condition `{name}`: `{key}` is {kinds} alone")),
                false => Ok(()),
            }
        };
        let k = c.kind;
        alone("ratio", c.ratio.is_some() && k != Kind::Rae, "rae's")?;
        alone("iterations", c.iterations != 1 && k != Kind::Rae, "rae's")?;
        alone("reset_every", c.reset_every.is_some() && k != Kind::Reset, "reset's")?;
        let offline = matches!(k, Kind::Finetune | Kind::Awac);
        alone("offline_updates", c.offline_updates.is_some() && !offline, "finetune's and awac's")?;
        let finetune = k == Kind::Finetune;
        alone("offline_algorithm", c.offline_algorithm.is_some() && !finetune, "finetune's")?;
        alone("offline_agent", c.offline_agent.is_some() && !finetune, "finetune's")?;
        let what = match k {
            Kind::Scratch => Variant::Scratch,
            Kind::Rae => {
                let ratio = match &c.ratio {
                    None => Ok(Ratio::HALF),
                    Some(RatioValue::Number(x)) => Ratio::from_f64(*x).map_err(|e| e.to_string()),
                    Some(RatioValue::Text(t)) => t.parse().map_err(|e: MixError| e.to_string()),
                }
                .map_err(|e| format!("condition `{name}`: {e}"))?;
                Variant::Rae { ratio, iterations: c.iterations }
            }
            Kind::Finetune => Variant::Finetune {
                offline_algorithm: c.offline_algorithm.unwrap_or_else(|| "crr".into()),
                offline_agent: c.offline_agent,
                offline_updates: c.offline_updates.unwrap_or(FINETUNE_OFFLINE_UPDATES),
            },
            Kind::Awac => {
                Variant::Awac { offline_updates: c.offline_updates.unwrap_or(AWAC_OFFLINE_UPDATES) }
            }
            Kind::Reset => match c.reset_every {
                Some(n) if n > 0 => Variant::Reset { reset_every: n },
                _ => return Err(format!("condition `{name}`: reset needs reset_every > 0")),
            },
        };
        Ok(Condition {
            name: c.name,
            model_set: c.model_set,
            algorithm: c.algorithm,
            agent: c.agent,
            from: c.from,
            same_seed: c.same_seed,
            episodes: c.episodes,
            select: c.select,
            seeds: c.seeds,
            env_steps: c.env_steps,
            selector: c.selector,
            what,
        })
    }
}

impl From<Condition> for ConditionFile {
    fn from(c: Condition) -> ConditionFile {
        let kind = c.kind();
        let mut f = ConditionFile {
            name: c.name,
            kind,
            model_set: c.model_set,
            algorithm: c.algorithm,
            agent: c.agent,
            ratio: None,
            from: c.from,
            same_seed: c.same_seed,
            episodes: c.episodes,
            select: c.select,
            iterations: 1,
            offline_algorithm: None,
            offline_agent: None,
            offline_updates: None,
            reset_every: None,
            seeds: c.seeds,
            env_steps: c.env_steps,
            selector: c.selector,
        };
        match c.what {
            Variant::Scratch => {}
            Variant::Rae { ratio, iterations } => {
                f.ratio = Some(RatioValue::Text(ratio.to_string()));
                f.iterations = iterations;
            }
            Variant::Finetune { offline_algorithm, offline_agent, offline_updates } => {
                f.offline_algorithm = Some(offline_algorithm);
                f.offline_agent = offline_agent;
                f.offline_updates = Some(offline_updates);
            }
            Variant::Awac { offline_updates } => f.offline_updates = Some(offline_updates),
            Variant::Reset { reset_every } => f.reset_every = Some(reset_every),
        }
        f
    }
}

/// A condition as the file writes it: every kind's keys side by side,
/// turned into a [`Condition`] (each kind with its own keys alone) when it
/// is read.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct ConditionFile {
    name: String,
    kind: Kind,
    /// This condition's model edits, in place of the study's (`[]`: the
    /// unchanged model).
    #[serde(default)]
    model_set: Option<Vec<String>>,
    /// The agent of this condition (default: the study's; `awac`: crr).
    #[serde(default)]
    algorithm: Option<String>,
    #[serde(default)]
    agent: Option<toml::Table>,
    /// `rae`: the offline share of each batch (0.5, or "1/3").
    #[serde(default)]
    ratio: Option<RatioValue>,
    /// Earlier conditions of this study whose runs' archives are replayed
    /// (all their seeds, or with `same_seed` the run of the same seed).
    #[serde(default)]
    from: Vec<String>,
    #[serde(default)]
    same_seed: bool,
    /// Which episodes of each of those archives (the data regime): "all",
    /// { first = { fraction = 0.5 } }, { last = { count = 20 } },
    /// { uniform = { count = 50, seed = 1 } }, { return_quantile = ... }.
    #[serde(default)]
    episodes: EpisodeFilter,
    /// More offline sources in the daemon's own terms (archives by id,
    /// name, tag or lineage: data of other studies).
    #[serde(default)]
    select: Vec<SourceSpec>,
    /// `rae`: run it this many times, iteration i replaying every earlier
    /// iteration's archives too.
    #[serde(default = "one_u32")]
    iterations: u32,
    /// `finetune`: the offline agent (crr or bc) and its settings.
    #[serde(default)]
    offline_algorithm: Option<String>,
    #[serde(default)]
    offline_agent: Option<toml::Table>,
    /// `finetune`: offline updates; `awac`: offline-only batches first.
    #[serde(default)]
    offline_updates: Option<u64>,
    /// `reset`: updates between weight resets.
    #[serde(default)]
    reset_every: Option<u64>,
    #[serde(default)]
    seeds: Option<Vec<u64>>,
    #[serde(default)]
    env_steps: Option<u64>,
    /// How the online runs' streams pick items: "uniform" (default),
    /// "prioritized" (PER, sac or d4pg), "prioritized:alpha=..,beta=..",
    /// "fifo" or "lifo" (both sides; FIFO/LIFO only the ring's).
    #[serde(default)]
    selector: Option<String>,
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
            bail!(
                "seeds, env_steps, actors, envs_per_actor, batch_size and parallel must be \
                non-empty / positive"
            );
        }
        raed_client::archive::check_action_repeat(self.action_repeat).map_err(|e| anyhow!(e))?;
        if !(self.updates_per_step.is_finite() && self.updates_per_step > 0.0) {
            bail!("updates_per_step {} must be > 0", self.updates_per_step);
        }
        // The learner's own bounds (raed_client::batch::ItemSpec), told
        // here, before any run starts.
        if self.nstep == 0 || self.nstep > MAX_NSTEP {
            bail!("nstep = {}: must be in 1..={MAX_NSTEP}", self.nstep);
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
            match c.kind() {
                Kind::Rae | Kind::Finetune | Kind::Awac if !replays => {
                    bail!("condition `{}` ({:?}) needs data: `from` or `select`", c.name, c.kind())
                }
                Kind::Scratch | Kind::Reset if replays => bail!(
                    "condition `{}` ({:?}) replays no data; drop `from`/`select`",
                    c.name,
                    c.kind()
                ),
                _ => {}
            }
            if c.iterations() == 0 {
                bail!("condition `{}`: iterations must be 1 (or more for rae)", c.name);
            }
            if c.iterations() > MAX_ITERATIONS {
                bail!(
                    "condition `{}`: {} iterations; at most {MAX_ITERATIONS}",
                    c.name,
                    c.iterations()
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
                s.parse::<raed_client::priority::Selector>()
                    .map_err(|e| anyhow!("condition `{}`: {e}", c.name))?;
            }
            seen.push(&c.name);
        }
        Ok(())
    }
}
