//! Robust statistics of few-run studies, as Agarwal et al. (NeurIPS 2021)
//! define them and their library `rliable` computes them: the mean (of the
//! tasks' mean scores), the median and the interquartile mean (IQM, the 25%
//! trimmed mean) of the scores of every run of every task (rliable's
//! median is of the task means instead, which says little with the few
//! tasks of a study); the probability of improvement of one
//! condition over another (the Mann-Whitney U statistic over run pairs,
//! P(X > Y) + P(X = Y) / 2, per task, averaged over tasks); performance
//! profiles (the share of runs scoring above each threshold τ); each with a
//! 95% percentile interval from a stratified bootstrap, which resamples
//! every task's runs with replacement, independently per task (and, for
//! the probability of improvement, independently per condition).
//!
//! Scores are given per task (`&[Vec<f64>]`, one vector of runs per task);
//! tasks may hold different numbers of runs. The bootstrap is seeded, so a
//! report is reproducible; `stats_tests` checks every figure against
//! `rliable` itself.

use raed_client::rng::Rng;
use serde::Serialize;

/// A point estimate and its 95% interval.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Interval {
    pub point: f64,
    pub lo: f64,
    pub hi: f64,
}

/// How the interval estimates are drawn.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct Bootstrap {
    pub reps: usize,
    pub seed: u64,
}

pub fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

pub fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let n = s.len();
    if n % 2 == 1 {
        s[n / 2]
    } else {
        (s[n / 2 - 1] + s[n / 2]) / 2.0
    }
}

/// The interquartile mean: the mean of what is left after cutting
/// ⌊n/4⌋ values from each end (scipy's `trim_mean(x, 0.25)`, which
/// rliable's `aggregate_iqm` is).
pub fn iqm(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let cut = s.len() / 4;
    mean(&s[cut..s.len() - cut])
}

/// The aggregate statistics.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Stat {
    Mean,
    Median,
    Iqm,
}

impl Stat {
    /// The statistic of per-task scores.
    pub fn of(self, tasks: &[Vec<f64>]) -> f64 {
        match self {
            Stat::Mean => {
                mean(&tasks.iter().filter(|t| !t.is_empty()).map(|t| mean(t)).collect::<Vec<f64>>())
            }
            Stat::Median => median(&pooled(tasks)),
            Stat::Iqm => iqm(&pooled(tasks)),
        }
    }
}

/// P(X > Y) + P(X = Y) / 2 over every pair of runs of one task.
fn improvement(x: &[f64], y: &[f64]) -> f64 {
    let mut u = 0.0;
    for a in x {
        for b in y {
            u += if a > b {
                1.0
            } else if a == b {
                0.5
            } else {
                0.0
            };
        }
    }
    u / (x.len() * y.len()) as f64
}

/// The probability of improvement of X over Y, averaged over the tasks both
/// have runs of (tasks are matched by position).
pub fn probability_of_improvement(x: &[Vec<f64>], y: &[Vec<f64>]) -> f64 {
    let p: Vec<f64> = x
        .iter()
        .zip(y)
        .filter(|(a, b)| !a.is_empty() && !b.is_empty())
        .map(|(a, b)| improvement(a, b))
        .collect();
    mean(&p)
}

/// The performance profile: for each τ, the share of runs scoring above τ,
/// per task, averaged over tasks (with the same runs per task, the share
/// of all runs: rliable's score distribution).
pub fn profile(tasks: &[Vec<f64>], taus: &[f64]) -> Vec<f64> {
    let tasks: Vec<&Vec<f64>> = tasks.iter().filter(|t| !t.is_empty()).collect();
    taus.iter()
        .map(|&tau| {
            tasks
                .iter()
                .map(|t| t.iter().filter(|&&s| s > tau).count() as f64 / t.len() as f64)
                .sum::<f64>()
                / tasks.len() as f64
        })
        .collect()
}

fn pooled(tasks: &[Vec<f64>]) -> Vec<f64> {
    tasks.iter().flatten().copied().collect()
}

/// One stratified resample: each task's runs drawn with replacement from
/// its own runs.
fn resample(tasks: &[Vec<f64>], rng: &mut Rng, out: &mut [Vec<f64>]) {
    for (t, o) in tasks.iter().zip(out.iter_mut()) {
        o.clear();
        o.extend((0..t.len()).map(|_| t[rng.below(t.len() as u64) as usize]));
    }
}

/// The percentile interval of bootstrap values: the 2.5% and 97.5%
/// quantiles, linearly interpolated (numpy's default, as arch's
/// `conf_int(method="percentile")` computes them).
fn percentile_interval(point: f64, mut values: Vec<f64>) -> Interval {
    values.sort_by(f64::total_cmp);
    let q = |p: f64| {
        let x = p * (values.len() - 1) as f64;
        let (i, f) = (x.floor() as usize, x - x.floor());
        if i + 1 < values.len() {
            values[i] + f * (values[i + 1] - values[i])
        } else {
            values[i]
        }
    };
    Interval { point, lo: q(0.025), hi: q(0.975) }
}

/// A vector-valued statistic of per-task scores, with a percentile interval
/// per component.
pub fn intervals(
    tasks: &[Vec<f64>],
    b: Bootstrap,
    stat: impl Fn(&[Vec<f64>]) -> Vec<f64>,
) -> Vec<Interval> {
    let point = stat(tasks);
    let mut rng = Rng::new(b.seed);
    let mut sample: Vec<Vec<f64>> = tasks.iter().map(|t| Vec::with_capacity(t.len())).collect();
    let mut values: Vec<Vec<f64>> = point.iter().map(|_| Vec::with_capacity(b.reps)).collect();
    for _ in 0..b.reps.max(1) {
        resample(tasks, &mut rng, &mut sample);
        for (v, s) in values.iter_mut().zip(stat(&sample)) {
            v.push(s);
        }
    }
    point.into_iter().zip(values).map(|(p, v)| percentile_interval(p, v)).collect()
}

/// A statistic of per-task scores with its interval.
pub fn aggregate(tasks: &[Vec<f64>], stat: Stat, b: Bootstrap) -> Interval {
    intervals(tasks, b, |t| vec![stat.of(t)])[0]
}

/// The probability of improvement of X over Y with its interval (X and Y
/// resampled independently, each stratified by task).
pub fn improvement_interval(x: &[Vec<f64>], y: &[Vec<f64>], b: Bootstrap) -> Interval {
    let point = probability_of_improvement(x, y);
    let mut rng = Rng::new(b.seed);
    let mut sx: Vec<Vec<f64>> = x.iter().map(|t| Vec::with_capacity(t.len())).collect();
    let mut sy: Vec<Vec<f64>> = y.iter().map(|t| Vec::with_capacity(t.len())).collect();
    let values = (0..b.reps.max(1))
        .map(|_| {
            resample(x, &mut rng, &mut sx);
            resample(y, &mut rng, &mut sy);
            probability_of_improvement(&sx, &sy)
        })
        .collect();
    percentile_interval(point, values)
}

/// The performance profile at `taus` with its interval band.
pub fn profile_intervals(tasks: &[Vec<f64>], taus: &[f64], b: Bootstrap) -> Vec<Interval> {
    intervals(tasks, b, |t| profile(t, taus))
}

#[cfg(test)]
#[path = "stats_tests.rs"]
mod stats_tests;
