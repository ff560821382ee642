//! A study's plan: every run (a condition or its offline phase, an
//! iteration, a seed) in the groups it runs in, with its schedule, sources
//! and output directory; nothing is written.

use crate::file::{Kind, Study, Variant};
use anyhow::{anyhow, bail, Context, Result};
use raed_client::mix::Schedule;
use raed_client::select::{EpisodeFilter, SourceSpec};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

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
                kind: c.kind(),
                phase,
                iteration,
                seed,
                task: self.task.clone(),
                model_set: c.model_set.clone().unwrap_or_else(|| self.model_set.clone()),
                algorithm: c.algorithm.clone().unwrap_or_else(|| {
                    if c.kind() == Kind::Awac {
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
            match &c.what {
                Variant::Scratch => groups.push(
                    seeds.iter().map(|&s| base(c.name.clone(), Phase::Online, 1, s)).collect(),
                ),
                Variant::Reset { reset_every } => groups.push(
                    seeds
                        .iter()
                        .map(|&s| RunPlan {
                            reset_every: *reset_every,
                            ..base(c.name.clone(), Phase::Online, 1, s)
                        })
                        .collect(),
                ),
                &Variant::Rae { ratio, iterations } => {
                    let mut earlier: Vec<String> = Vec::new();
                    for i in 1..=iterations {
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
                &Variant::Awac { offline_updates: k } => {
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
                Variant::Finetune { offline_algorithm, offline_agent, offline_updates } => {
                    let algo = offline_algorithm.clone();
                    let agent = agent_text(
                        offline_agent.as_ref().or(c.agent.as_ref()).unwrap_or(&toml::Table::new()),
                    )
                    .with_context(|| format!("condition `{}`", c.name))?;
                    let offline = format!("{}.offline", c.name);
                    let updates = *offline_updates;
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
                    bail!(
                        "experiment name `{}` is longer than 64 characters: shorten the study or \
                        condition name",
                        r.experiment
                    );
                }
            }
        }
        Ok(Plan { groups })
    }

    pub(crate) fn noise(&self, algorithm: &str) -> f64 {
        self.noise.unwrap_or(match algorithm {
            "sac" => 0.0,
            "d4pg" => 0.3,
            _ => 0.2,
        })
    }
}
