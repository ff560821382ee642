use super::*;
use std::io::Write;
use std::process::{Command, Stdio};

#[test]
fn the_point_estimates_on_small_cases() {
    let v: Vec<f64> = (1..=8).map(f64::from).collect();
    assert_eq!(mean(&v), 4.5);
    assert_eq!(median(&v), 4.5);
    assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
    // 8 values: 2 cut from each end, the mean of 3, 4, 5, 6.
    assert_eq!(iqm(&[8.0, 1.0, 7.0, 2.0, 6.0, 3.0, 5.0, 100.0]), 5.25);
    // 3 values: nothing cut (⌊3/4⌋ = 0).
    assert_eq!(iqm(&[1.0, 2.0, 9.0]), 4.0);
    // Ties count half; tasks are averaged.
    assert_eq!(probability_of_improvement(&[vec![1.0, 2.0]], &[vec![1.0, 1.0]]), 0.75);
    assert_eq!(probability_of_improvement(&[vec![1.0], vec![0.0]], &[vec![0.0], vec![1.0]]), 0.5);
    assert_eq!(profile(&[vec![0.1, 0.5, 0.9, 0.9]], &[0.0, 0.5, 0.9]), vec![1.0, 0.5, 0.0]);
}

#[test]
fn the_bootstrap_is_seeded_and_its_interval_holds_the_point() {
    let tasks = vec![vec![0.1, 0.4, 0.35, 0.8, 0.6], vec![0.9, 0.7, 0.75]];
    let b = Bootstrap { reps: 2000, seed: 7 };
    let a = aggregate(&tasks, Stat::Iqm, b);
    assert_eq!(a, aggregate(&tasks, Stat::Iqm, b), "the same seed gives the same interval");
    assert_ne!(a, aggregate(&tasks, Stat::Iqm, Bootstrap { seed: 8, ..b }));
    assert!(a.lo < a.point && a.point < a.hi, "{a:?}");
    // One run per task: every resample is the data itself.
    let one = aggregate(&[vec![0.3], vec![0.5]], Stat::Mean, b);
    assert_eq!((one.lo, one.point, one.hi), (0.4, 0.4, 0.4));
}

/// Scores of three conditions on three tasks, 10 runs each (the shape of a
/// study), with ties between conditions.
fn scores() -> Vec<(&'static str, Vec<Vec<f64>>)> {
    let mut rng = Rng::new(2021);
    let mut cond = |shift: f64| -> Vec<Vec<f64>> {
        (0..3)
            .map(|t| {
                (0..10)
                    .map(|_| ((rng.unit() * 0.6 + shift + 0.1 * t as f64) * 100.0).round() / 100.0)
                    .collect()
            })
            .collect()
    };
    vec![("scratch", cond(0.1)), ("rae", cond(0.3)), ("finetune", cond(0.2))]
}

/// The stats reference: Python's rliable, installed by
/// `scripts/setup.sh --test` into .deps/stats.
fn rliable() -> Option<Command> {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../.deps/stats/py");
    if !dir.join("rliable").is_dir() {
        return None;
    }
    let mut c = Command::new("python3");
    c.env("PYTHONPATH", dir);
    Some(c)
}

const RLIABLE: &str = r#"
import json, sys
import numpy as np
from rliable import library as rly, metrics
q = json.load(sys.stdin)
reps, taus = q["reps"], np.array(q["taus"])
# Score matrices (runs x tasks), as rliable takes them. The median is of
# every run's score (rliable's aggregate_median is of the task means).
s = {k: np.array(v).T for k, v in q["scores"].items()}
out = {}
np.random.seed(0)
for name, f in [("mean", metrics.aggregate_mean), ("median", np.median), ("iqm", metrics.aggregate_iqm)]:
    p, ci = rly.get_interval_estimates(s, lambda x: np.array([f(x)]), reps=reps)
    out[name] = {k: [float(p[k][0]), float(ci[k][0][0]), float(ci[k][1][0])] for k in s}
pairs = {"rae": [s["rae"], s["scratch"]], "finetune": [s["finetune"], s["scratch"]]}
p, ci = rly.get_interval_estimates(pairs, metrics.probability_of_improvement, reps=reps)
out["poi"] = {k: [float(np.ravel(p[k])[0])] + [float(x) for x in np.ravel(ci[k])] for k in pairs}
prof, pci = rly.create_performance_profile(s, taus, reps=reps)
out["profile"] = {k: [prof[k].tolist(), pci[k][0].tolist(), pci[k][1].tolist()] for k in s}
print(json.dumps(out))
"#;

#[test]
fn every_figure_agrees_with_rliable() {
    let Some(mut python) = rliable() else {
        eprintln!(
            "SKIPPED: rliable is not installed in .deps/stats (scripts/setup.sh --test \
            installs it)"
        );
        return;
    };
    let reps = 5_000;
    let taus = [0.2, 0.4, 0.5, 0.6, 0.8];
    let scores = scores();
    let query = serde_json::json!({
        "reps": reps,
        "taus": taus,
        "scores": scores.iter().map(|(k, v)| (k.to_string(), serde_json::json!(v))).collect::<serde_json::Map<_, _>>(),
    });
    let mut child = python
        .args(["-c", RLIABLE])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .expect("python3 starts");
    child.stdin.take().unwrap().write_all(query.to_string().as_bytes()).unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "rliable failed (its error is above)");
    let r: serde_json::Value =
        serde_json::from_slice(&out.stdout).expect("rliable's answer is JSON");
    let b = Bootstrap { reps, seed: 1 };
    // Points agree exactly; interval bounds within bootstrap noise (each
    // side draws its own 10 000 resamples).
    let close = |what: &str, ours: Interval, theirs: &serde_json::Value, noise: f64| {
        let t: Vec<f64> = theirs.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
        assert!(
            (ours.point - t[0]).abs() < 1e-9,
            "{what}: point {} vs rliable {}",
            ours.point,
            t[0]
        );
        assert!(
            (ours.lo - t[1]).abs() < noise && (ours.hi - t[2]).abs() < noise,
            "{what}: [{}, {}] vs rliable [{}, {}]",
            ours.lo,
            ours.hi,
            t[1],
            t[2]
        );
    };
    for (k, tasks) in &scores {
        for (name, stat) in [("mean", Stat::Mean), ("median", Stat::Median), ("iqm", Stat::Iqm)] {
            close(&format!("{name} of {k}"), aggregate(tasks, stat, b), &r[name][k], 0.012);
        }
        let prof = profile_intervals(tasks, &taus, b);
        for (i, p) in prof.iter().enumerate() {
            let at = |j: usize| r["profile"][k][j][i].clone();
            // A share of 30 runs: its quantiles move in steps of 1/30.
            close(
                &format!("profile of {k} at τ = {}", taus[i]),
                *p,
                &serde_json::json!([at(0), at(1), at(2)]),
                1.0 / 30.0 + 0.005,
            );
        }
    }
    for k in ["rae", "finetune"] {
        let x = &scores.iter().find(|s| s.0 == k).unwrap().1;
        close(
            &format!("P({k} > scratch)"),
            improvement_interval(x, &scores[0].1, b),
            &r["poi"][k],
            0.015,
        );
    }
}
