//! Each Rust task against Python dm_control 1.0.50 on the same MuJoCo 3.17.0
//! (installed by `scripts/setup.sh --test` into .deps/ref).
//!
//! For every task: the specs agree (observation names and shapes, action
//! bounds, action repeat, steps per episode); from the same physics state
//! (Python's state after its reset, and the model fields tasks randomise at
//! reset: body and geom poses, geom sizes, tendon wrap coefficients) and the same actions, observations, rewards, discounts and episode
//! ends agree step by step within `TOL`; and the initial-state distributions
//! agree (mean and spread of every qpos and qvel entry over many resets of
//! each, within sampling error).
//!
//! `RAED_REFERENCE_STEPS` (default 300) and `RAED_REFERENCE_EPISODES`
//! (default 1) set the length of the comparison; each test prints the
//! largest deviation it saw.

use raed_actors::{Env, EnvConfig};
use serde_json::Value;
use std::path::PathBuf;
use std::process::Command;

/// Largest absolute deviation accepted on any observation entry, reward or
/// discount. Both sides run the same engine on the same state, so only the
/// task code's floating point (Rust vs numpy) can differ.
const TOL: f64 = 1e-9;

fn env_u64(name: &str, default: u64) -> u64 {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

fn reference(task: &str, seed: u64, episodes: u64, steps: u64, resets: u64, set: &str) -> Value {
    let pythonpath = std::env::var("RAED_REFERENCE_PYTHONPATH")
        .ok()
        .or_else(|| option_env!("RAED_REFERENCE_PYTHONPATH").map(String::from))
        .expect("RAED_REFERENCE_PYTHONPATH: run scripts/setup.sh --test");
    assert!(
        PathBuf::from(&pythonpath).join("dm_control").is_dir(),
        "Python dm_control is not installed at {pythonpath}: run scripts/setup.sh --test"
    );
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("python/reference.py");
    let out = Command::new("python3")
        .arg(&script)
        .arg(task)
        .args(["--seed", &seed.to_string(), "--episodes", &episodes.to_string()])
        .args(["--steps", &steps.to_string(), "--resets", &resets.to_string(), "--set", set])
        .env("PYTHONPATH", &pythonpath)
        .env("MUJOCO_GL", "disable")
        .output()
        .expect("run python3");
    assert!(
        out.status.success(),
        "reference.py {task} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("reference.py output is JSON")
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array().expect("array").iter().map(|x| x.as_f64().expect("number")).collect()
}

fn usizes(v: &Value) -> Vec<usize> {
    v.as_array().expect("array").iter().map(|x| x.as_u64().expect("integer") as usize).collect()
}

/// The largest deviation of the environment's observation from Python's.
fn observation_deviation(env: &Env, want: &Value, at: &str) -> f64 {
    let obs = env.observation();
    let want = want.as_object().expect("observation object");
    assert_eq!(obs.len(), want.len(), "{at}: field count");
    let mut dev = 0.0f64;
    for (i, (name, field)) in want.iter().enumerate() {
        let _ = i;
        let got = obs.get(name).unwrap_or_else(|| panic!("{at}: no field {name}"));
        let values = floats(&field["values"]);
        assert_eq!(got.len(), values.len(), "{at}: {name} length");
        for (k, (g, w)) in got.iter().zip(&values).enumerate() {
            let d = (g - w).abs();
            assert!(d <= TOL, "{at}: {name}[{k}] = {g}, dm_control {w} (|Δ| = {d:e})");
            dev = dev.max(d);
        }
    }
    dev
}

fn set_model_fields(env: &mut Env, fields: &Value) {
    let model = env.physics_mut().model_mut();
    let copy3 = |dst: &mut [[f64; 3]], src: Vec<f64>| {
        assert_eq!(dst.len() * 3, src.len());
        for (d, s) in dst.iter_mut().zip(src.chunks(3)) {
            d.copy_from_slice(s);
        }
    };
    copy3(model.body_pos_mut(), floats(&fields["body_pos"]));
    copy3(model.geom_pos_mut(), floats(&fields["geom_pos"]));
    copy3(model.geom_size_mut(), floats(&fields["geom_size"]));
    let wrap = floats(&fields["wrap_prm"]);
    assert_eq!(model.wrap_prm().len(), wrap.len());
    // SAFETY: the same model as dm_control's, so the same kinds of wraps.
    unsafe { model.wrap_prm_mut() }.copy_from_slice(&wrap);
    let quat = floats(&fields["body_quat"]);
    let dst = model.body_quat_mut();
    assert_eq!(dst.len() * 4, quat.len());
    for (d, s) in dst.iter_mut().zip(quat.chunks(4)) {
        d.copy_from_slice(s);
    }
}

/// The reset distributions: every entry's mean within 5 standard errors,
/// its spread within 25% (or both tiny), and its range inside Python's
/// range widened by a quarter of it (bounded distributions stay bounded).
fn check_resets(task: &str, env: &mut Env, want: &Value, k: usize) {
    let mut samples: [Vec<Vec<f64>>; 2] = [Vec::new(), Vec::new()];
    for _ in 0..k {
        env.reset().unwrap_or_else(|e| panic!("{task}: reset: {e}"));
        samples[0].push(env.physics().qpos().to_vec());
        samples[1].push(env.physics().qvel().to_vec());
    }
    for (which, xs) in ["qpos", "qvel"].iter().zip(&samples) {
        let w = &want[*which];
        let (pm, ps, pmin, pmax) =
            (floats(&w["mean"]), floats(&w["std"]), floats(&w["min"]), floats(&w["max"]));
        for j in 0..pm.len() {
            let col: Vec<f64> = xs.iter().map(|x| x[j]).collect();
            let n = col.len() as f64;
            let mean = col.iter().sum::<f64>() / n;
            let std = (col.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt();
            let (lo, hi) = col
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| (a.min(x), b.max(x)));
            let se = ((ps[j].powi(2) + std.powi(2)) / n).sqrt();
            let at = format!("{task}: {which}[{j}] over {k} resets");
            assert!(
                (mean - pm[j]).abs() <= 5.0 * se + 1e-6,
                "{at}: mean {mean}, dm_control {}",
                pm[j]
            );
            assert!(
                (std - ps[j]).abs() <= 0.25 * ps[j].max(std) + 1e-6,
                "{at}: standard deviation {std}, dm_control {}",
                ps[j]
            );
            let slack = 0.25 * (pmax[j] - pmin[j]) + 1e-6;
            assert!(
                lo >= pmin[j] - slack && hi <= pmax[j] + slack,
                "{at}: range [{lo}, {hi}], dm_control [{}, {}]",
                pmin[j],
                pmax[j]
            );
        }
    }
}

/// Compares `task` with dm_control; returns the largest deviation seen and
/// the sum of the rewards compared.
fn check(task: &str, resets: u64) -> (f64, f64) {
    check_from(task, resets, "")
}

/// `check`, with joint positions (`joint=value,...`) set after each of
/// dm_control's resets: trajectories from states a random reset rarely
/// reaches.
fn check_from(task: &str, resets: u64, set: &str) -> (f64, f64) {
    let steps = env_u64("RAED_REFERENCE_STEPS", 300);
    let episodes = env_u64("RAED_REFERENCE_EPISODES", 1);
    let seed = env_u64("RAED_REFERENCE_SEED", 1);
    let r = reference(task, seed, episodes, steps, resets, set);
    let mut env = Env::new(&EnvConfig::new(task, seed)).unwrap_or_else(|e| panic!("{task}: {e}"));

    // Specs.
    let spec = env.observation_spec();
    let want = r["observation_spec"].as_object().unwrap();
    let names: Vec<&str> = spec.iter().map(|s| s.name.as_str()).collect();
    // The order comes as a list: serde_json's objects sort their keys.
    let want_names: Vec<&str> =
        r["observation_names"].as_array().unwrap().iter().map(|n| n.as_str().unwrap()).collect();
    assert_eq!(names, want_names, "{task}: observation names and order");
    for s in &spec {
        assert_eq!(s.shape, usizes(&want[&s.name]), "{task}: shape of {}", s.name);
    }
    assert_eq!(env.action_spec().minimum, floats(&r["action_minimum"]), "{task}: action minimum");
    assert_eq!(env.action_spec().maximum, floats(&r["action_maximum"]), "{task}: action maximum");
    assert!(
        (env.control_timestep() - r["control_timestep"].as_f64().unwrap()).abs() < 1e-12,
        "{task}: control timestep"
    );
    assert_eq!(env.step_limit(), r["step_limit"].as_f64().unwrap(), "{task}: steps per episode");
    let schema = env.schema();
    for s in &spec {
        let f = schema.observation(&s.name).expect("schema field");
        assert_eq!(f.shape, s.shape, "{task}: schema shape of {}", s.name);
    }

    // Trajectories.
    let mut dev = 0.0f64;
    let mut compared = 0usize;
    let mut rewards = 0.0;
    for (e, ep) in r["episodes"].as_array().unwrap().iter().enumerate() {
        env.reset().unwrap();
        set_model_fields(&mut env, &ep["model"]);
        env.physics_mut().set_integration_state(&floats(&ep["state"])).unwrap();
        env.physics_mut().after_reset();
        env.refresh_observation().unwrap();
        dev = dev.max(observation_deviation(
            &env,
            &ep["observation"],
            &format!("{task} episode {e} reset"),
        ));
        for (t, st) in ep["steps"].as_array().unwrap().iter().enumerate() {
            let at = format!("{task} episode {e} step {}", t + 1);
            let ts = env.step(&floats(&st["action"])).unwrap_or_else(|err| panic!("{at}: {err}"));
            let (reward, discount) =
                (st["reward"].as_f64().unwrap(), st["discount"].as_f64().unwrap());
            assert!(
                (ts.reward - reward).abs() <= TOL,
                "{at}: reward {} vs dm_control {reward}",
                ts.reward
            );
            assert!(
                (ts.discount - discount).abs() <= TOL,
                "{at}: discount {} vs dm_control {discount}",
                ts.discount
            );
            assert_eq!(ts.last(), st["last"].as_bool().unwrap(), "{at}: episode end");
            dev = dev.max((ts.reward - reward).abs());
            rewards += reward;
            dev = dev.max(observation_deviation(&env, &st["observation"], &at));
            compared += 1;
        }
    }
    assert!(compared > 0, "{task}: nothing compared");

    if resets > 0 {
        check_resets(task, &mut env, &r["resets"], resets as usize);
    }
    println!(
        "{task}: {compared} steps match dm_control; largest deviation {dev:e}; rewards \
        {rewards:.3}"
    );
    (dev, rewards)
}

#[test]
fn cartpole_balance() {
    check("cartpole.balance", 300);
}

#[test]
fn cartpole_balance_sparse() {
    check("cartpole.balance_sparse", 100);
}

#[test]
fn cartpole_swingup() {
    check("cartpole.swingup", 300);
}

#[test]
fn cartpole_swingup_sparse() {
    check("cartpole.swingup_sparse", 100);
}

#[test]
fn walker_stand() {
    check("walker.stand", 100);
}

#[test]
fn walker_walk() {
    check("walker.walk", 100);
}

#[test]
fn walker_run() {
    check("walker.run", 100);
}

#[test]
fn manipulator_bring_ball() {
    check("manipulator.bring_ball", 100);
}

#[test]
fn manipulator_bring_peg() {
    check("manipulator.bring_peg", 100);
}

#[test]
fn manipulator_insert_ball() {
    check("manipulator.insert_ball", 100);
}

#[test]
fn manipulator_insert_peg() {
    check("manipulator.insert_peg", 100);
}

#[test]
fn humanoid_stand() {
    check("humanoid.stand", 100);
}

#[test]
fn humanoid_walk() {
    check("humanoid.walk", 100);
}

#[test]
fn humanoid_run() {
    check("humanoid.run", 100);
}

#[test]
fn pendulum_swingup() {
    check("pendulum.swingup", 300);
}

#[test]
fn point_mass_easy() {
    check("point_mass.easy", 300);
}

#[test]
fn point_mass_hard() {
    check("point_mass.hard", 300);
}

#[test]
fn reacher_easy() {
    check("reacher.easy", 300);
}

#[test]
fn reacher_hard() {
    check("reacher.hard", 300);
}

#[test]
fn ball_in_cup_catch() {
    check("ball_in_cup.catch", 200);
}

/// Tasks whose rewards random actions from a random start never reach
/// start where they pay, so that the rewarding branches are compared too.
#[test]
fn rewarding_starts() {
    for (task, set) in [
        ("cartpole.swingup_sparse", "slider=0,hinge_1=0"),
        ("pendulum.swingup", "hinge=0"),
        ("point_mass.easy", "root_x=0,root_y=0"),
        ("point_mass.hard", "root_x=0,root_y=0"),
    ] {
        let (_, rewards) = check_from(task, 0, set);
        assert!(rewards > 1.0, "{task} from {set}: rewards {rewards}");
    }
}

/// The ball starts inside the cup: the sparse reward's rewarding branch.
#[test]
fn ball_in_cup_catch_from_inside_the_cup() {
    let (_, rewards) = check_from("ball_in_cup.catch", 0, "ball_x=0,ball_z=0.35");
    assert!(rewards >= 1.0, "the ball never counted as in the cup");
}

#[test]
fn cheetah_run() {
    check("cheetah.run", 500);
}

/// The table covers every task this file checks.
#[test]
fn every_task_is_checked_here() {
    let src = include_str!("reference.rs");
    for name in raed_actors::tasks::names() {
        let call = format!("check(\"{name}\"");
        assert!(src.contains(&call), "{name} has no reference test in tests/reference.rs");
    }
}
