//! `raed report RUN_DIR...`: the outcome of studies. Per condition, the
//! final evaluation return (mean and 95% interval across seeds, Student's
//! t) and the mean as a percentage of the study's scratch condition of
//! the same agent (`scratch_baseline`: the way the paper's Table 1 states
//! it), in Markdown and JSON; and learning
//! curves (evaluation return against online environment steps, the mean
//! across seeds with its 95% interval shaded, one line per condition) as
//! PNG and SVG. Beside them, the robust statistics the field now expects of
//! few-run evidence (`stats`: Agarwal et al., NeurIPS 2021): per condition
//! the mean, median and IQM of the final return and of the return averaged
//! over the run's evaluations, each with a 95% stratified-bootstrap
//! interval, and the probability of improvement over its scratch
//! condition; the same across tasks on normalised scores when several
//! studies share condition names; performance profiles (PNG, SVG).
//! Everything is computed from the runs' `run.json` and `metrics.jsonl`
//! files alone, and the bootstrap is seeded, so a report is reproducible.

use crate::file::Kind;
use crate::plan::Phase;
use crate::record::{read_record, RunRecord};
use crate::stats::{self, Bootstrap, Interval, Stat};
use anyhow::{anyhow, bail, Context, Result};
use plotters::coord::Shift;
use plotters::prelude::*;
use serde::Serialize;
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// One run's evaluation curve and final return.
#[derive(Clone, Debug, Serialize)]
pub struct RunResult {
    pub dir: PathBuf,
    pub seed: u64,
    /// (online env steps, evaluation return), on the study's evaluation
    /// grid; the final evaluation sits at the budget.
    pub curve: Vec<(u64, f64)>,
    pub final_return: Option<f64>,
    /// The mean of the run's evaluations on the grid, the final one
    /// included (the area under its curve, per step of the grid).
    pub average_return: Option<f64>,
    pub wall_seconds: f64,
    pub updates: Option<u64>,
    pub updates_per_s: Option<f64>,
}

#[derive(Clone, Debug, Serialize)]
pub struct CurvePoint {
    pub env_steps: u64,
    pub n: usize,
    pub mean: f64,
    /// The 95% interval (equal to the mean with one seed).
    pub lo: f64,
    pub hi: f64,
}

/// One row of the table: a condition (or a phase or iteration of one).
#[derive(Clone, Debug, Serialize)]
pub struct ConditionResult {
    pub study: String,
    pub task: String,
    pub label: String,
    pub condition: String,
    pub kind: Kind,
    pub phase: Phase,
    pub iteration: u32,
    pub algorithm: String,
    /// Online environment steps per run.
    pub budget: u64,
    /// RaE conditions: the offline share of every batch (`Schedule::Constant`).
    pub offline_share: Option<f64>,
    /// The data regime of the replayed episodes (`all`, `last 10`, ...).
    pub regime: String,
    pub seeds: Vec<u64>,
    pub final_returns: Vec<f64>,
    pub mean: Option<f64>,
    /// Half-width of the 95% interval (None with fewer than 2 seeds).
    pub ci95: Option<f64>,
    pub percent_of_scratch: Option<f64>,
    /// Per seed (in `seeds` order), the mean of its evaluations.
    pub average_returns: Vec<f64>,
    /// Robust statistics, in return units (None for offline phases).
    pub robust: Option<Robust>,
    pub mean_wall_seconds: f64,
    pub mean_updates_per_s: Option<f64>,
    pub curve: Vec<CurvePoint>,
    pub runs: Vec<RunResult>,
}

/// The condition that `conditions[i]`'s "% of scratch" compares with: a
/// scratch condition (online) of the same study and agent, the one named
/// `scratch` or else the first; without one of the same agent (finetuning
/// with CRR in a SAC study), the study's `scratch`, else its first scratch
/// condition. So a study comparing agents compares each with its own
/// scratch runs.
pub fn scratch_baseline(conditions: &[ConditionResult], i: usize) -> Option<usize> {
    let c = &conditions[i];
    let scratch = |j: &usize| {
        let s = &conditions[*j];
        s.study == c.study && s.kind == Kind::Scratch && s.phase == Phase::Online
    };
    let pick = |same_agent: bool| {
        let found: Vec<usize> = (0..conditions.len())
            .filter(scratch)
            .filter(|&j| !same_agent || conditions[j].algorithm == c.algorithm)
            .collect();
        found.iter().copied().find(|&j| conditions[j].label == "scratch").or(found.first().copied())
    };
    pick(true).or_else(|| pick(false))
}

/// Mean, median and IQM of one score, each with its 95% interval.
#[derive(Clone, Debug, Serialize)]
pub struct Aggregates {
    pub mean: Interval,
    pub median: Interval,
    pub iqm: Interval,
}

impl Aggregates {
    fn of(tasks: &[Vec<f64>], b: Bootstrap, what: &str) -> Aggregates {
        let b = |stat: &str| Bootstrap {
            seed: raed_client::rng::derive_seed(b.seed, &format!("{what}/{stat}")),
            ..b
        };
        Aggregates {
            mean: stats::aggregate(tasks, Stat::Mean, b("mean")),
            median: stats::aggregate(tasks, Stat::Median, b("median")),
            iqm: stats::aggregate(tasks, Stat::Iqm, b("iqm")),
        }
    }
}

/// The probability that a run of a condition beats a run of `over`.
#[derive(Clone, Debug, Serialize)]
pub struct Improvement {
    pub over: String,
    pub final_return: Interval,
    pub average_return: Interval,
}

impl Improvement {
    fn of(
        over: &str,
        x: [&[Vec<f64>]; 2],
        y: [&[Vec<f64>]; 2],
        b: Bootstrap,
        what: &str,
    ) -> Improvement {
        let b = |score: &str| Bootstrap {
            seed: raed_client::rng::derive_seed(b.seed, &format!("{what}/poi/{score}")),
            ..b
        };
        Improvement {
            over: over.to_string(),
            final_return: stats::improvement_interval(x[0], y[0], b("final")),
            average_return: stats::improvement_interval(x[1], y[1], b("average")),
        }
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct Robust {
    pub final_return: Aggregates,
    pub average_return: Aggregates,
    /// Over the condition's scratch baseline (`scratch_baseline`); None
    /// for the baseline itself.
    pub improvement: Option<Improvement>,
}

/// How scores are normalised per task for profiles and across tasks.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Normalize {
    /// By 1000, the most a Control Suite episode can return (every task of
    /// `rae-actor` is one: 1000 steps, rewards in [0, 1]).
    Max,
    /// By the best final return of the condition's scratch baseline.
    ScratchBest,
}

impl Normalize {
    pub fn describe(self) -> &'static str {
        match self {
            Normalize::Max => "return / 1000 (the Control Suite's maximum episode return)",
            Normalize::ScratchBest => {
                "return / the best final return of the task's scratch condition"
            }
        }
    }
}

/// What `build` computes beside the runs' numbers.
#[derive(Clone, Copy, Debug)]
pub struct Options {
    pub normalize: Normalize,
    pub bootstrap: Bootstrap,
}

impl Default for Options {
    fn default() -> Options {
        Options { normalize: Normalize::Max, bootstrap: Bootstrap { reps: 10_000, seed: 0 } }
    }
}

/// A condition across the tasks of several studies (same label), on
/// normalised scores.
#[derive(Clone, Debug, Serialize)]
pub struct AcrossTasks {
    pub label: String,
    pub tasks: Vec<String>,
    pub runs: usize,
    pub final_score: Aggregates,
    pub average_score: Aggregates,
    pub improvement: Option<Improvement>,
}

/// A performance profile: at each τ, the share of runs whose normalised
/// final score exceeds τ (averaged over tasks), with its 95% band.
#[derive(Clone, Debug, Serialize)]
pub struct Profile {
    /// The study, or "across tasks".
    pub scope: String,
    pub label: String,
    pub taus: Vec<f64>,
    pub share: Vec<Interval>,
}

#[derive(Clone, Debug, Serialize)]
pub struct Report {
    pub conditions: Vec<ConditionResult>,
    /// Runs found but not complete (left out).
    pub incomplete: Vec<String>,
    pub normalization: String,
    /// The intervals' bootstrap: percentile, stratified by task.
    pub bootstrap: Bootstrap,
    pub across_tasks: Vec<AcrossTasks>,
    pub profiles: Vec<Profile>,
}

/// Student's t quantile t(0.975, df).
fn t975(df: usize) -> f64 {
    const T: [f64; 30] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160,
        2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056,
        2.052, 2.048, 2.045, 2.042,
    ];
    if df == 0 {
        f64::NAN
    } else if df <= 30 {
        T[df - 1]
    } else {
        1.96
    }
}

/// Mean and 95% interval half-width (None below 2 values).
pub fn mean_ci(v: &[f64]) -> (Option<f64>, Option<f64>) {
    if v.is_empty() {
        return (None, None);
    }
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    if v.len() < 2 {
        return (Some(mean), None);
    }
    let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (Some(mean), Some(t975(v.len() - 1) * (var / n).sqrt()))
}

/// Reads a run's metrics: its evaluation curve on the grid and its final
/// return.
pub fn read_run(rec: &RunRecord, dir: &Path) -> Result<RunResult> {
    let path = dir.join("metrics.jsonl");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("cannot read {}", path.display()))?;
    let grid = rec.plan.eval_every_steps.max(1);
    let mut curve: BTreeMap<u64, f64> = BTreeMap::new();
    let mut final_return = None;
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let v: Value =
            serde_json::from_str(line).with_context(|| format!("{}:{}", path.display(), i + 1))?;
        let Some(r) = v["eval_return"].as_f64() else { continue };
        let steps = v["env_steps"].as_u64().unwrap_or(0);
        let fin = v["final"].as_bool().unwrap_or(false);
        if fin {
            final_return = Some(r);
        }
        if rec.plan.phase == Phase::Online {
            // Evaluations run at the first update past each multiple of the
            // grid; the final one at the budget.
            let x = if fin { rec.plan.budget } else { steps / grid * grid };
            curve.insert(x, r);
        }
    }
    let s = rec.summary.as_ref();
    let average_return =
        (!curve.is_empty()).then(|| curve.values().sum::<f64>() / curve.len() as f64);
    Ok(RunResult {
        dir: dir.to_path_buf(),
        seed: rec.plan.seed,
        curve: curve.into_iter().collect(),
        final_return,
        average_return,
        wall_seconds: rec.wall_seconds,
        updates: s.and_then(|s| s["updates"].as_u64()),
        updates_per_s: s.and_then(|s| s["updates_per_s"].as_f64()),
    })
}

fn find_records(
    dir: &Path,
    depth: usize,
    out: &mut Vec<(PathBuf, RunRecord)>,
    bad: &mut Vec<String>,
) {
    if dir.join("run.json").is_file() {
        match read_record(dir) {
            Some(r) => out.push((dir.to_path_buf(), r)),
            None => bad.push(format!("{}: unreadable run.json", dir.display())),
        }
        return;
    }
    if depth == 0 {
        return;
    }
    let Ok(rd) = std::fs::read_dir(dir) else { return };
    let mut entries: Vec<PathBuf> =
        rd.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.is_dir()).collect();
    entries.sort();
    for e in entries {
        find_records(&e, depth - 1, out, bad);
    }
}

/// The report of the runs under `dirs` (study output directories or run
/// directories).
pub fn build(dirs: &[PathBuf], opts: &Options) -> Result<Report> {
    let mut recs = Vec::new();
    let mut incomplete = Vec::new();
    for d in dirs {
        if !d.is_dir() {
            bail!("{} is not a directory", d.display());
        }
        find_records(d, 3, &mut recs, &mut incomplete);
    }
    // Conditions in plan order: studies as given, and within one the order
    // of its study.json (the order the runs ran in), else by label.
    let mut plan_order: BTreeMap<String, Vec<String>> = BTreeMap::new();
    for d in dirs {
        if let Ok(bytes) = std::fs::read(d.join("study.json")) {
            if let Ok(v) = serde_json::from_slice::<Value>(&bytes) {
                let study = v["study"]["name"].as_str().unwrap_or_default().to_string();
                let labels = plan_order.entry(study).or_default();
                for r in v["runs"]
                    .as_array()
                    .into_iter()
                    .flatten()
                    .flat_map(|g| g.as_array().into_iter().flatten())
                {
                    if let Some(l) = r["label"].as_str() {
                        if !labels.iter().any(|x| x == l) {
                            labels.push(l.to_string());
                        }
                    }
                }
            }
        }
    }
    let mut order: Vec<(String, String)> = Vec::new();
    let mut groups: BTreeMap<(String, String), Vec<(PathBuf, RunRecord)>> = BTreeMap::new();
    for (dir, r) in recs {
        if r.status != crate::record::RunStatus::Complete {
            incomplete.push(format!("{} ({})", dir.display(), r.status));
            continue;
        }
        let key = (r.plan.study.clone(), r.plan.label.clone());
        if !order.contains(&key) {
            order.push(key.clone());
        }
        groups.entry(key).or_default().push((dir, r));
    }
    let studies: Vec<String> = order.iter().fold(Vec::new(), |mut v, k| {
        if !v.contains(&k.0) {
            v.push(k.0.clone());
        }
        v
    });
    order.sort_by_key(|(study, label)| {
        let rank = plan_order
            .get(study)
            .and_then(|l| l.iter().position(|x| x == label))
            .unwrap_or(usize::MAX);
        (studies.iter().position(|s| s == study), rank, label.clone())
    });
    let mut conditions = Vec::new();
    for key in &order {
        let runs = &groups[key];
        let first = &runs[0].1;
        let mut results = Vec::new();
        for (dir, r) in runs {
            results.push(read_run(r, dir)?);
        }
        results.sort_by_key(|r| r.seed);
        let finals: Vec<f64> = results.iter().filter_map(|r| r.final_return).collect();
        let (mean, ci95) = mean_ci(&finals);
        let mut xs: Vec<u64> = results.iter().flat_map(|r| r.curve.iter().map(|p| p.0)).collect();
        xs.sort_unstable();
        xs.dedup();
        let curve = xs
            .into_iter()
            .filter_map(|x| {
                let v: Vec<f64> = results
                    .iter()
                    .filter_map(|r| r.curve.iter().find(|p| p.0 == x).map(|p| p.1))
                    .collect();
                let (m, ci) = mean_ci(&v);
                let m = m?;
                let h = ci.unwrap_or(0.0);
                Some(CurvePoint { env_steps: x, n: v.len(), mean: m, lo: m - h, hi: m + h })
            })
            .collect();
        let ups: Vec<f64> = results.iter().filter_map(|r| r.updates_per_s).collect();
        conditions.push(ConditionResult {
            study: key.0.clone(),
            task: first.plan.task.clone(),
            label: key.1.clone(),
            condition: first.plan.condition.clone(),
            kind: first.plan.kind,
            phase: first.plan.phase,
            iteration: first.plan.iteration,
            algorithm: first.plan.algorithm.clone(),
            budget: first.plan.budget,
            offline_share: match first.plan.schedule {
                raed_client::mix::Schedule::Constant { ratio } if first.plan.kind == Kind::Rae => {
                    Some(ratio.as_f64())
                }
                _ => None,
            },
            regime: if first.plan.select.is_empty()
                || first.plan.episodes != raed_client::select::EpisodeFilter::All
            {
                first.plan.episodes.to_string()
            } else {
                first
                    .plan
                    .select
                    .iter()
                    .map(|x| x.episodes.to_string())
                    .collect::<Vec<_>>()
                    .join(" + ")
            },
            seeds: results.iter().map(|r| r.seed).collect(),
            final_returns: finals,
            mean,
            ci95,
            percent_of_scratch: None,
            average_returns: results.iter().filter_map(|r| r.average_return).collect(),
            robust: None,
            mean_wall_seconds: results.iter().map(|r| r.wall_seconds).sum::<f64>()
                / results.len() as f64,
            mean_updates_per_s: (!ups.is_empty())
                .then(|| ups.iter().sum::<f64>() / ups.len() as f64),
            curve,
            runs: results,
        });
    }
    for i in 0..conditions.len() {
        let scratch = scratch_baseline(&conditions, i).and_then(|j| conditions[j].mean);
        if let (Some(s), Some(m), Phase::Online) =
            (scratch, conditions[i].mean, conditions[i].phase)
        {
            if s.abs() > 1e-12 {
                conditions[i].percent_of_scratch = Some(100.0 * m / s);
            }
        }
    }
    if conditions.is_empty() {
        bail!(
            "no complete runs under {}",
            dirs.iter().map(|d| d.display().to_string()).collect::<Vec<_>>().join(", ")
        );
    }
    let (across_tasks, profiles) = robust(&mut conditions, opts);
    Ok(Report {
        conditions,
        incomplete,
        normalization: opts.normalize.describe().to_string(),
        bootstrap: opts.bootstrap,
        across_tasks,
        profiles,
    })
}

/// The profiles' thresholds: 0 to the largest normalised score (at least
/// 1), 101 points.
fn taus(top: f64) -> Vec<f64> {
    let top = if top.is_finite() { top.max(1.0) } else { 1.0 };
    (0..=100).map(|i| top * i as f64 / 100.0).collect()
}

/// Fills every online condition's robust statistics; returns the
/// across-task aggregates and the performance profiles.
fn robust(conditions: &mut [ConditionResult], opts: &Options) -> (Vec<AcrossTasks>, Vec<Profile>) {
    let b = opts.bootstrap;
    let online: Vec<usize> = (0..conditions.len())
        .filter(|&i| {
            conditions[i].phase == Phase::Online && !conditions[i].final_returns.is_empty()
        })
        .collect();
    let base: Vec<Option<usize>> =
        (0..conditions.len()).map(|i| scratch_baseline(conditions, i)).collect();
    per_task(conditions, &online, &base, b);
    let n = Normalised { conditions, scale: scales(conditions, &base, opts.normalize) };
    let mut profiles = n.task_profiles(&online, b);
    let (across, across_profiles) = n.across_tasks(&online, &base, b);
    let top =
        across_profiles.iter().flat_map(|(_, f)| f.iter().flatten().copied()).fold(0.0, f64::max);
    let t = taus(top);
    for (label, fin) in across_profiles {
        let seed = raed_client::rng::derive_seed(b.seed, &format!("across/{label}/profile"));
        profiles.push(Profile {
            scope: ACROSS.to_string(),
            label,
            taus: t.clone(),
            share: stats::profile_intervals(&fin, &t, Bootstrap { seed, ..b }),
        });
    }
    (across, profiles)
}

/// A condition's final and run-average returns, each as one stratum.
fn scores(c: &ConditionResult) -> [Vec<Vec<f64>>; 2] {
    [vec![c.final_returns.clone()], vec![c.average_returns.clone()]]
}

/// Per task, in return units: each online condition's aggregates, and its
/// improvement over its scratch baseline of the same budget (runs of
/// another budget, the prior, are not compared with scratch).
fn per_task(
    conditions: &mut [ConditionResult],
    online: &[usize],
    base: &[Option<usize>],
    b: Bootstrap,
) {
    for &i in online {
        let c = &conditions[i];
        let what = format!("{}/{}", c.study, c.label);
        let [fin, avg] = scores(c);
        let improvement = base[i]
            .filter(|&j| {
                j != i
                    && !conditions[j].final_returns.is_empty()
                    && conditions[j].budget == c.budget
            })
            .map(|j| {
                let [bf, ba] = scores(&conditions[j]);
                Improvement::of(&conditions[j].label, [&fin, &avg], [&bf, &ba], b, &what)
            });
        conditions[i].robust = Some(Robust {
            final_return: Aggregates::of(&fin, b, &format!("{what}/final")),
            average_return: Aggregates::of(&avg, b, &format!("{what}/average")),
            improvement,
        });
    }
}

/// Each condition's factor to normalised scores (NaN: none; its runs are
/// left out of the normalised figures).
fn scales(
    conditions: &[ConditionResult],
    base: &[Option<usize>],
    normalize: Normalize,
) -> Vec<f64> {
    (0..conditions.len())
        .map(|i| match normalize {
            Normalize::Max => 1.0 / 1000.0,
            Normalize::ScratchBest => {
                let best = base[i]
                    .map(|j| {
                        conditions[j]
                            .final_returns
                            .iter()
                            .copied()
                            .fold(f64::NEG_INFINITY, f64::max)
                    })
                    .unwrap_or(f64::NAN);
                if best.is_finite() && best.abs() > 1e-12 {
                    1.0 / best
                } else {
                    f64::NAN
                }
            }
        })
        .collect()
}

/// The conditions with their normalisation.
struct Normalised<'a> {
    conditions: &'a [ConditionResult],
    scale: Vec<f64>,
}

impl Normalised<'_> {
    fn norm(&self, i: usize, v: &[f64]) -> Vec<f64> {
        v.iter().map(|x| x * self.scale[i]).collect()
    }

    /// Each study's performance profiles, one per online condition.
    fn task_profiles(&self, online: &[usize], b: Bootstrap) -> Vec<Profile> {
        let c = self.conditions;
        let mut profiles = Vec::new();
        let mut studies: Vec<&str> = online.iter().map(|&i| c[i].study.as_str()).collect();
        studies.dedup();
        for study in &studies {
            let rows: Vec<usize> = online
                .iter()
                .copied()
                .filter(|&i| c[i].study == *study && self.scale[i].is_finite())
                .collect();
            let top =
                rows.iter().flat_map(|&i| self.norm(i, &c[i].final_returns)).fold(0.0, f64::max);
            let t = taus(top);
            for &i in &rows {
                let seed = raed_client::rng::derive_seed(
                    b.seed,
                    &format!("{study}/{}/profile", c[i].label),
                );
                let share = stats::profile_intervals(
                    &[self.norm(i, &c[i].final_returns)],
                    &t,
                    Bootstrap { seed, ..b },
                );
                profiles.push(Profile {
                    scope: study.to_string(),
                    label: c[i].label.clone(),
                    taus: t.clone(),
                    share,
                });
            }
        }
        profiles
    }

    /// The online conditions of label `label` with a normalisation.
    fn members(&self, online: &[usize], label: &str) -> Vec<usize> {
        online
            .iter()
            .copied()
            .filter(|&i| self.conditions[i].label == label && self.scale[i].is_finite())
            .collect()
    }

    fn tasks_of(&self, m: &[usize]) -> Vec<String> {
        let mut t: Vec<String> = m.iter().map(|&i| self.conditions[i].task.clone()).collect();
        t.sort();
        t.dedup();
        t
    }

    /// Members' normalised final (or run-average) scores, one stratum per task.
    fn strata(&self, m: &[usize], tasks: &[String], avg: bool) -> Vec<Vec<f64>> {
        let c = self.conditions;
        tasks
            .iter()
            .map(|t| {
                m.iter()
                    .filter(|&&i| &c[i].task == t)
                    .flat_map(|&i| {
                        self.norm(i, if avg { &c[i].average_returns } else { &c[i].final_returns })
                    })
                    .collect()
            })
            .collect()
    }

    /// Across tasks: conditions of the same label in studies of different
    /// tasks, each task one stratum; with each label's final scores for
    /// its profile.
    #[allow(clippy::type_complexity)]
    fn across_tasks(
        &self,
        online: &[usize],
        base: &[Option<usize>],
        b: Bootstrap,
    ) -> (Vec<AcrossTasks>, Vec<(String, Vec<Vec<f64>>)>) {
        let c = self.conditions;
        let mut labels: Vec<&str> = Vec::new();
        for &i in online {
            if !labels.contains(&c[i].label.as_str()) {
                labels.push(&c[i].label);
            }
        }
        let mut across = Vec::new();
        let mut across_profiles = Vec::new();
        for label in &labels {
            let m = self.members(online, label);
            let tasks = self.tasks_of(&m);
            if tasks.len() < 2 {
                continue;
            }
            let (fin, avg) = (self.strata(&m, &tasks, false), self.strata(&m, &tasks, true));
            let what = format!("across/{label}");
            // The baseline: the label the members' scratch baselines share.
            let mut over: Vec<&str> = m
                .iter()
                .filter_map(|&i| {
                    base[i].filter(|&j| c[j].budget == c[i].budget).map(|j| c[j].label.as_str())
                })
                .collect();
            if over.len() < m.len() {
                over.push(""); // a member without a comparable baseline: no comparison
            }
            over.sort();
            over.dedup();
            let improvement = match over.as_slice() {
                [o] if o != label => {
                    let bm = self.members(online, o);
                    (self.tasks_of(&bm) == tasks).then(|| {
                        Improvement::of(
                            o,
                            [&fin, &avg],
                            [&self.strata(&bm, &tasks, false), &self.strata(&bm, &tasks, true)],
                            b,
                            &what,
                        )
                    })
                }
                _ => None,
            };
            across_profiles.push((label.to_string(), fin.clone()));
            across.push(AcrossTasks {
                label: label.to_string(),
                runs: fin.iter().map(Vec::len).sum(),
                final_score: Aggregates::of(&fin, b, &format!("{what}/final")),
                average_score: Aggregates::of(&avg, b, &format!("{what}/average")),
                tasks,
                improvement,
            });
        }
        (across, across_profiles)
    }
}

/// The scope of the across-task profiles.
pub const ACROSS: &str = "across tasks";

/// The paper's Table 1: RaE conditions of one study by online share
/// (columns) and data regime (rows), each cell the mean final return as a
/// percentage of scratch, with the IQM and its interval beside it; empty
/// unless the study varies both.
fn share_by_regime(rows: &[&ConditionResult]) -> String {
    let rae: Vec<&&ConditionResult> = rows
        .iter()
        .filter(|c| c.offline_share.is_some() && c.phase == Phase::Online && c.iteration <= 1)
        .collect();
    let mut shares: Vec<f64> = rae.iter().filter_map(|c| c.offline_share).collect();
    shares.sort_by(|a, b| b.total_cmp(a));
    shares.dedup();
    let mut regimes: Vec<&str> = Vec::new();
    for c in &rae {
        if !regimes.contains(&c.regime.as_str()) {
            regimes.push(&c.regime);
        }
    }
    if shares.len() < 2 || regimes.len() < 2 {
        return String::new();
    }
    let mut s = String::from(
        "Online share × data regime (the paper's Table 1): mean final return \
        as a percentage of scratch; IQM of the final return [95% CI] beside it.\n\n| data regime |",
    );
    for sh in &shares {
        s += &format!(" {:.0}% online |", 100.0 * (1.0 - sh));
    }
    s += "\n|---|";
    s += &"---|".repeat(shares.len());
    s += "\n";
    for reg in &regimes {
        s += &format!("| {reg} |");
        for sh in &shares {
            let cell =
                rae.iter().find(|c| c.regime == *reg && c.offline_share == Some(*sh)).map(|c| {
                    let pct = c
                        .percent_of_scratch
                        .map(|p| format!("{p:.0}%"))
                        .unwrap_or_else(|| "-".into());
                    match &c.robust {
                        Some(x) => format!("{pct} · {}", fmt_i(x.final_return.iqm, 0)),
                        None => pct,
                    }
                });
            s += &format!(" {} |", cell.unwrap_or_else(|| "-".into()));
        }
        s += "\n";
    }
    s + "\n"
}

fn fmt_i(v: Interval, digits: usize) -> String {
    format!("{:.digits$} [{:.digits$}, {:.digits$}]", v.point, v.lo, v.hi)
}

fn fmt_p(v: Interval) -> String {
    fmt_i(v, 2)
}

fn robust_legend(r: &Report) -> String {
    format!(
        "IQM: interquartile mean (the mean of the middle half of the runs); run-average: the mean \
            of a run's evaluations over its budget; P(X > base): the probability that a run of the \
            condition beats a run of its scratch baseline (ties count half; Agarwal et al., \
            NeurIPS 2021). Intervals: 95% percentile, stratified bootstrap over runs, {} \
            resamples, seed {}.",
        r.bootstrap.reps, r.bootstrap.seed
    )
}

fn fmt_opt(v: Option<f64>, digits: usize) -> String {
    v.map(|x| format!("{x:.digits$}")).unwrap_or_else(|| "-".into())
}

pub fn markdown(r: &Report) -> String {
    let mut s = String::new();
    let mut studies: Vec<&str> = r.conditions.iter().map(|c| c.study.as_str()).collect();
    studies.dedup();
    for study in studies {
        let rows: Vec<&ConditionResult> =
            r.conditions.iter().filter(|c| c.study == study).collect();
        s += &format!("### {study}: {}\n\n", rows[0].task);
        s += "| condition | kind | agent | seeds | final return | 95% CI | % of scratch | \
            updates/s | wall-clock (min) |\n";
        s += "|---|---|---|---|---|---|---|---|---|\n";
        for c in &rows {
            let kind = match (c.phase, c.iteration) {
                (Phase::Offline, _) => format!("{:?} (offline phase)", c.kind).to_lowercase(),
                (_, i) if i > 1 => format!("rae (iteration {i})"),
                _ => format!("{:?}", c.kind).to_lowercase(),
            };
            let ci = c.ci95.map(|h| format!("± {h:.1}")).unwrap_or_else(|| "-".into());
            s += &format!(
                "| {} | {kind} | {} | {} | {} | {ci} | {} | {} | {:.1} |\n",
                c.label,
                c.algorithm,
                c.seeds.len(),
                fmt_opt(c.mean, 1),
                c.percent_of_scratch.map(|p| format!("{p:.0}%")).unwrap_or_else(|| "-".into()),
                fmt_opt(c.mean_updates_per_s, 0),
                c.mean_wall_seconds / 60.0
            );
        }
        s +=
            "\nFinal return: the last evaluation of each run (mean over its evaluation episodes), \
            averaged over seeds; 95% CI: Student's t over seeds.\n\n";
        let robust: Vec<(&ConditionResult, &Robust)> =
            rows.iter().filter_map(|c| c.robust.as_ref().map(|x| (*c, x))).collect();
        if !robust.is_empty() {
            s += "| condition | seeds | IQM final [95% CI] | median final | mean final | IQM \
                run-average | P(final > base) | P(run-average > base) | base |\n";
            s += "|---|---|---|---|---|---|---|---|---|\n";
            for (c, x) in robust {
                let (pf, pa, over) = match &x.improvement {
                    Some(i) => (fmt_p(i.final_return), fmt_p(i.average_return), i.over.as_str()),
                    None => ("-".into(), "-".into(), "-"),
                };
                s += &format!(
                    "| {} | {} | {} | {} | {} | {} | {pf} | {pa} | {over} |\n",
                    c.label,
                    c.final_returns.len(),
                    fmt_i(x.final_return.iqm, 1),
                    fmt_i(x.final_return.median, 1),
                    fmt_i(x.final_return.mean, 1),
                    fmt_i(x.average_return.iqm, 1)
                );
            }
            s += &format!("\n{}\n\n", robust_legend(r));
        }
        s += &share_by_regime(&rows);
    }
    if !r.across_tasks.is_empty() {
        s += &format!("### Across tasks (normalised scores: {})\n\n", r.normalization);
        s += "| condition | tasks | runs | IQM final [95% CI] | median final | mean final | IQM \
            run-average | P(final > base) | P(run-average > base) | base |\n";
        s += "|---|---|---|---|---|---|---|---|---|---|\n";
        for a in &r.across_tasks {
            let (pf, pa, over) = match &a.improvement {
                Some(i) => (fmt_p(i.final_return), fmt_p(i.average_return), i.over.as_str()),
                None => ("-".into(), "-".into(), "-"),
            };
            s += &format!(
                "| {} | {} | {} | {} | {} | {} | {} | {pf} | {pa} | {over} |\n",
                a.label,
                a.tasks.join(", "),
                a.runs,
                fmt_i(a.final_score.iqm, 3),
                fmt_i(a.final_score.median, 3),
                fmt_i(a.final_score.mean, 3),
                fmt_i(a.average_score.iqm, 3)
            );
        }
        s += &format!(
            "\n{} Each task is one stratum of the bootstrap; the mean is of the task means.\n\n",
            robust_legend(r)
        );
    }
    if !r.incomplete.is_empty() {
        s += &format!("Left out (not complete): {}\n", r.incomplete.join(", "));
    }
    s
}

static FONT: std::sync::OnceLock<Result<(), String>> = std::sync::OnceLock::new();

/// Registers a TrueType font for plot text ($RAED_FONT, else DejaVu Sans,
/// which scripts/setup.sh installs if the system lacks it).
fn font() -> Result<()> {
    FONT.get_or_init(|| {
        let mut candidates: Vec<PathBuf> =
            std::env::var_os("RAED_FONT").map(PathBuf::from).into_iter().collect();
        for p in [
            "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
            "/usr/share/fonts/TTF/DejaVuSans.ttf",
            "/usr/share/fonts/dejavu/DejaVuSans.ttf",
            "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
        ] {
            candidates.push(PathBuf::from(p));
        }
        for p in &candidates {
            if let Ok(bytes) = std::fs::read(p) {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return Ok(());
                }
            }
        }
        Err("no TrueType font for the plots' text: run scripts/setup.sh (it installs \
            fonts-dejavu-core) or set RAED_FONT to a .ttf file"
            .into())
    })
    .clone()
    .map_err(|e| anyhow!(e))
}

const COLORS: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

fn draw<DB: DrawingBackend>(area: DrawingArea<DB, Shift>, rows: &[&ConditionResult]) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let e = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow!("plot: {e}");
    area.fill(&WHITE).map_err(e)?;
    let pts = rows.iter().flat_map(|c| c.curve.iter());
    let xmax = pts.clone().map(|p| p.env_steps).max().unwrap_or(1).max(1) as f64;
    let lo = pts.clone().map(|p| p.lo).fold(f64::INFINITY, f64::min);
    let hi = pts.map(|p| p.hi).fold(f64::NEG_INFINITY, f64::max);
    let (lo, hi) = if lo.is_finite() && hi.is_finite() { (lo.min(0.0), hi) } else { (0.0, 1.0) };
    let pad = ((hi - lo) * 0.05).max(1.0);
    let title = format!("{}: {} (mean over seeds, 95% CI shaded)", rows[0].study, rows[0].task);
    let mut chart = ChartBuilder::on(&area)
        .caption(title, ("sans-serif", 22))
        .margin(16)
        .x_label_area_size(48)
        .y_label_area_size(64)
        .build_cartesian_2d(0f64..xmax * 1.02, lo - pad..hi + pad)
        .map_err(e)?;
    chart
        .configure_mesh()
        .x_desc("online environment steps")
        .y_desc("evaluation return")
        .x_label_formatter(&|x| {
            if xmax >= 20_000.0 {
                format!("{:.0}k", x / 1000.0)
            } else {
                format!("{:.1}k", x / 1000.0)
            }
        })
        .y_label_formatter(&|y| format!("{y:.0}"))
        .light_line_style(WHITE)
        .label_style(("sans-serif", 15))
        .draw()
        .map_err(e)?;
    for (i, c) in rows.iter().enumerate() {
        let color = COLORS[i % COLORS.len()];
        if c.curve.iter().any(|p| p.n >= 2) {
            let upper = c.curve.iter().map(|p| (p.env_steps as f64, p.hi));
            let lower: Vec<(f64, f64)> =
                c.curve.iter().rev().map(|p| (p.env_steps as f64, p.lo)).collect();
            chart
                .draw_series(std::iter::once(Polygon::new(
                    upper.chain(lower).collect::<Vec<_>>(),
                    color.mix(0.18).filled(),
                )))
                .map_err(e)?;
        }
        let n = c.seeds.len();
        chart
            .draw_series(LineSeries::new(
                c.curve.iter().map(|p| (p.env_steps as f64, p.mean)),
                color.stroke_width(2),
            ))
            .map_err(e)?
            .label(format!("{} ({n} seed{})", c.label, if n == 1 { "" } else { "s" }))
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
            });
    }
    chart
        .configure_series_labels()
        .label_font(("sans-serif", 15))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .position(SeriesLabelPosition::LowerRight)
        .draw()
        .map_err(e)?;
    area.present().map_err(e)?;
    Ok(())
}

fn draw_profiles<DB: DrawingBackend>(
    area: DrawingArea<DB, Shift>,
    scope: &str,
    rows: &[&Profile],
    normalization: &str,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let e = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow!("plot: {e}");
    area.fill(&WHITE).map_err(e)?;
    let xmax = rows.iter().flat_map(|p| p.taus.last().copied()).fold(1.0, f64::max);
    let mut chart = ChartBuilder::on(&area)
        .caption(format!("{scope}: performance profiles (95% CI shaded)"), ("sans-serif", 22))
        .margin(16)
        .x_label_area_size(48)
        .y_label_area_size(64)
        .build_cartesian_2d(0f64..xmax, 0f64..1.02)
        .map_err(e)?;
    chart
        .configure_mesh()
        .x_desc(format!("normalised final score τ ({normalization})"))
        .y_desc("fraction of runs with score > τ")
        .y_label_formatter(&|y| format!("{y:.1}"))
        .light_line_style(WHITE)
        .label_style(("sans-serif", 15))
        .draw()
        .map_err(e)?;
    for (i, p) in rows.iter().enumerate() {
        let color = COLORS[i % COLORS.len()];
        let upper = p.taus.iter().zip(&p.share).map(|(t, s)| (*t, s.hi));
        let lower: Vec<(f64, f64)> =
            p.taus.iter().zip(&p.share).rev().map(|(t, s)| (*t, s.lo)).collect();
        chart
            .draw_series(std::iter::once(Polygon::new(
                upper.chain(lower).collect::<Vec<_>>(),
                color.mix(0.15).filled(),
            )))
            .map_err(e)?;
        chart
            .draw_series(LineSeries::new(
                p.taus.iter().zip(&p.share).map(|(t, s)| (*t, s.point)),
                color.stroke_width(2),
            ))
            .map_err(e)?
            .label(p.label.clone())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
            });
    }
    chart
        .configure_series_labels()
        .label_font(("sans-serif", 15))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .position(SeriesLabelPosition::UpperRight)
        .draw()
        .map_err(e)?;
    area.present().map_err(e)?;
    Ok(())
}

/// Writes report.md, report.json, the curves (one PNG and one SVG per
/// study: `curves.png`/`curves.svg`, or `curves-STUDY.*` for several) and
/// the performance profiles (`profiles.*` or `profiles-STUDY.*`, and
/// `profiles-across-tasks.*`) into `out`; returns the files written.
pub fn write(r: &Report, out: &Path) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(out)?;
    let mut files = vec![out.join("report.md"), out.join("report.json")];
    std::fs::write(&files[0], markdown(r))?;
    std::fs::write(&files[1], serde_json::to_vec_pretty(r)?)?;
    font()?;
    let mut studies: Vec<&str> = r.conditions.iter().map(|c| c.study.as_str()).collect();
    studies.dedup();
    let several = studies.len() > 1;
    for study in &studies {
        let rows: Vec<&ConditionResult> = r
            .conditions
            .iter()
            .filter(|c| &c.study == study && c.phase == Phase::Online && !c.curve.is_empty())
            .collect();
        if rows.is_empty() {
            continue;
        }
        let stem = if several { format!("curves-{study}") } else { "curves".into() };
        let png = out.join(format!("{stem}.png"));
        let svg = out.join(format!("{stem}.svg"));
        draw(BitMapBackend::new(&png, (1000, 620)).into_drawing_area(), &rows)?;
        draw(SVGBackend::new(&svg, (1000, 620)).into_drawing_area(), &rows)?;
        files.push(png);
        files.push(svg);
    }
    // Performance profiles: one plot per study, and one across tasks.
    let mut scopes: Vec<&str> = r.profiles.iter().map(|p| p.scope.as_str()).collect();
    scopes.dedup();
    let short = r.normalization.split(" (").next().unwrap_or_default();
    for scope in scopes {
        let rows: Vec<&Profile> = r.profiles.iter().filter(|p| p.scope == scope).collect();
        let stem = if scope == ACROSS {
            "profiles-across-tasks".to_string()
        } else if several {
            format!("profiles-{scope}")
        } else {
            "profiles".into()
        };
        let png = out.join(format!("{stem}.png"));
        let svg = out.join(format!("{stem}.svg"));
        draw_profiles(
            BitMapBackend::new(&png, (1000, 620)).into_drawing_area(),
            scope,
            &rows,
            short,
        )?;
        draw_profiles(SVGBackend::new(&svg, (1000, 620)).into_drawing_area(), scope, &rows, short)?;
        files.push(png);
        files.push(svg);
    }
    Ok(files)
}

/// `raed report`: builds, writes (into `out`, default the first directory)
/// and prints the table.
pub fn run(dirs: &[PathBuf], out: Option<&Path>, opts: &Options) -> Result<()> {
    let r = build(dirs, opts)?;
    let out = out.map(Path::to_path_buf).unwrap_or_else(|| dirs[0].clone());
    let files = write(&r, &out)?;
    print!("{}", markdown(&r));
    for f in files {
        eprintln!("raed report: wrote {}", f.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn condition(label: &str, kind: Kind, algorithm: &str) -> ConditionResult {
        ConditionResult {
            study: "s".into(),
            task: "t".into(),
            label: label.into(),
            condition: label.into(),
            kind,
            phase: Phase::Online,
            iteration: 0,
            algorithm: algorithm.into(),
            budget: 1,
            offline_share: None,
            regime: "all".into(),
            seeds: vec![0],
            final_returns: vec![1.0],
            mean: Some(1.0),
            ci95: None,
            percent_of_scratch: None,
            average_returns: vec![1.0],
            robust: None,
            mean_wall_seconds: 1.0,
            mean_updates_per_s: None,
            curve: Vec::new(),
            runs: Vec::new(),
        }
    }

    #[test]
    fn rae_conditions_are_tabled_by_online_share_and_data_regime() {
        let mut rows = vec![condition("scratch", Kind::Scratch, "sac")];
        for (share, regime, pct) in [
            (0.5, "all", 120.0),
            (0.1, "all", 90.0),
            (0.5, "last 10", 130.0),
            (0.1, "first 10", 70.0),
        ] {
            let mut c = condition(&format!("r{share}-{regime}"), Kind::Rae, "sac");
            c.offline_share = Some(share);
            c.regime = regime.into();
            c.percent_of_scratch = Some(pct);
            rows.push(c);
        }
        let refs: Vec<&ConditionResult> = rows.iter().collect();
        let t = share_by_regime(&refs);
        assert!(t.contains("| data regime | 50% online | 90% online |"), "{t}");
        assert!(
            t.contains("| all | 120% | 90% |")
                && t.contains("| last 10 | 130% | - |")
                && t.contains("| first 10 | - | 70% |"),
            "{t}"
        );
        // One share only: no table.
        assert_eq!(share_by_regime(&refs[..2]), "");
    }

    #[test]
    fn each_agent_is_compared_with_its_own_scratch_runs() {
        // A study of agents: a SAC prior, then D4PG and DMPO from scratch
        // and with RaE, and CRR (finetuning) with no scratch runs of its own.
        let c = vec![
            condition("prior", Kind::Scratch, "sac"),
            condition("d4pg", Kind::Scratch, "d4pg"),
            condition("d4pg-rae", Kind::Rae, "d4pg"),
            condition("dmpo", Kind::Scratch, "dmpo"),
            condition("dmpo-rae", Kind::Rae, "dmpo"),
            condition("finetune", Kind::Finetune, "crr"),
        ];
        let base: Vec<Option<usize>> = (0..c.len()).map(|i| scratch_baseline(&c, i)).collect();
        assert_eq!(base, [Some(0), Some(1), Some(1), Some(3), Some(3), Some(0)]);
        // One agent: the condition named `scratch`, not the prior before it.
        let c = vec![
            condition("prior", Kind::Scratch, "sac"),
            condition("scratch", Kind::Scratch, "sac"),
            condition("rae", Kind::Rae, "sac"),
            condition("awac", Kind::Awac, "crr"),
        ];
        let base: Vec<Option<usize>> = (0..c.len()).map(|i| scratch_baseline(&c, i)).collect();
        assert_eq!(base, [Some(1), Some(1), Some(1), Some(1)]);
    }
}
