//! MuJoCo actor processes and the daemon: three processes (this test binary
//! re-run in the actor role, which runs `raed_actors::actor::run`, the code
//! behind `rae-actor`) publish `cartpole.swingup` with 64×64 pixels to one
//! experiment; every training episode lands in the archive complete, with
//! the returns the actors saw, and evaluation episodes stay out of it. And
//! an actor acting with the policy a learner publishes on the params
//! channel: every archived action is that policy's for the archived
//! observation.

use raed_actors::actor::{self, ActorOptions, PolicyChoice};
use raed_actors::{Env, EnvConfig, PixelConfig};
use raed_client::archive::{self, Archive, EpisodeEnd};
use raed_client::ipc::control::{ControlRequest, ExperimentSpec, RateLimits};
use raed_client::ipc::params::ParamsPublisher;
use raed_client::mix::Schedule;
use raed_client::schema::{FLAG_FIRST, FLAG_LAST, FLAG_TERMINAL};
use raed_client::select::Selection;
use raed_policy::Observation;
use raed_policy::{decode_builtin, MlpPolicy, Policy};
use std::collections::HashSet;
use std::path::{Path, PathBuf};

mod common;
use common::{child, result_of, Daemon, Root, WATCHDOG};

const TASK: &str = "cartpole.swingup";
/// One simulated second: 100 steps per episode.
const TIME_LIMIT: f64 = 1.0;

/// The entry point of child processes, which `common::child` starts as
/// `--ignored --exact child_role`: not a test, so a normal run skips it.
#[test]
#[ignore = "the entry point of the child processes the other tests start"]
fn child_role() {
    let Ok(role) = std::env::var("RAED_TEST_ROLE") else { return };
    assert_eq!(role, "actor");
    let root = PathBuf::from(std::env::var("RAED_TEST_ROOT").unwrap());
    let args: Vec<String> =
        std::env::var("RAED_TEST_ARGS").unwrap().split(' ').map(str::to_string).collect();
    let mut opts = ActorOptions::new(root, &args[0], TASK);
    opts.seed = args[1].parse().unwrap();
    opts.episodes = Some(args[2].parse().unwrap());
    opts.time_limit = Some(TIME_LIMIT);
    if args[3] == "params" {
        opts.policy = PolicyChoice::Params;
        opts.wait_params = Some(std::time::Duration::from_secs(60));
    } else {
        opts.pixels = Some(PixelConfig::default());
        opts.envs = 2;
        opts.policy = PolicyChoice::Random;
        opts.eval_every = 1;
        opts.eval_episodes = 1;
    }
    let mut lines = Vec::new();
    let summary = actor::run(&opts, &decode_builtin, &mut lines).unwrap();
    let episodes: Vec<serde_json::Value> = String::from_utf8(lines)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    println!("RESULT {}", serde_json::json!({ "summary": summary, "episodes": episodes }));
}

fn experiment(name: &str, schema: raed_client::schema::Schema) -> ExperimentSpec {
    ExperimentSpec {
        name: name.into(),
        task: TASK.into(),
        algorithm: "random".into(),
        seed: 0,
        tags: vec![],
        schema,
        ring_capacity: 10_000,
        selection: Selection::default(),
        schedule: Schedule::OnlineOnly,
        rate: RateLimits::default(),
        chunk_steps: 32,
        model_edits: Vec::new(),
        action_repeat: 1,
    }
}

fn archive_of(root: &Path, id: &str) -> Archive {
    Archive::open(&archive::archive_dir(root, id)).unwrap()
}

#[test]
fn three_pixel_actors_fill_an_archive_with_complete_episodes() {
    let root = Root::new();
    let d = Daemon::start(root.path());
    let c = d.control();
    let env = Env::new(&EnvConfig::new(TASK, 0).pixels(PixelConfig::default())).unwrap();
    let schema = env.schema();
    c.call(&ControlRequest::CreateExperiment(experiment("pixels", schema.clone()))).unwrap();

    let per_actor = 3u64;
    let kids: Vec<_> = (0..3u64)
        .map(|i| {
            child(
                "actor",
                root.path(),
                &["pixels".into(), (10 + i).to_string(), per_actor.to_string(), "pixels".into()],
            )
        })
        .collect();
    let results: Vec<serde_json::Value> = kids.into_iter().map(result_of).collect();
    let closed = c.call(&ControlRequest::CloseExperiment { name: "pixels".into() }).unwrap();
    let id = closed["archive"].as_str().unwrap().to_string();
    drop(c);
    d.stop();

    // What the actors reported: training returns (published) and
    // evaluation episodes (not published).
    let mut train_returns = Vec::new();
    let mut evals = 0;
    for r in &results {
        assert_eq!(r["summary"]["episodes"], per_actor);
        for e in r["episodes"].as_array().unwrap() {
            if e["eval"].as_bool().unwrap() {
                evals += 1;
            } else {
                assert_eq!(e["steps"], 100);
                train_returns.push(e["return"].as_f64().unwrap());
            }
        }
    }
    assert!(evals >= 3, "evaluation episodes ran ({evals})");

    let a = archive_of(root.path(), &id);
    assert!(a.is_sealed());
    a.schema().check_compatible(&schema).unwrap();
    let records = a.records().unwrap();
    assert_eq!(
        records.len() as u64,
        3 * per_actor,
        "every training episode, and no evaluation episode, is archived"
    );
    let flags = a.column_by_name("flags").unwrap();
    let pixels = a.column_by_name("pixels").unwrap();
    let frame = 64 * 64 * 3;
    let actors: HashSet<u32> = records.iter().map(|r| r.actor).collect();
    assert_eq!(actors.len(), 3, "three actor processes (records carry the pid)");
    let mut unmatched = train_returns.clone();
    for r in &records {
        assert_eq!(r.length, 101, "100 transitions and the final observation");
        assert_eq!(r.end, EpisodeEnd::Truncated, "the time limit truncates");
        let (f0, fl) = (r.first_step as usize, (r.first_step + r.length - 1) as usize);
        assert_eq!(flags[f0] & FLAG_FIRST, FLAG_FIRST);
        assert_eq!(flags[fl] & (FLAG_LAST | FLAG_TERMINAL), FLAG_LAST);
        assert!(flags[f0 + 1..fl].iter().all(|&f| f == 0));
        // Frames are real renderings that change along the episode.
        let first = &pixels[f0 * frame..(f0 + 1) * frame];
        let last = &pixels[fl * frame..(fl + 1) * frame];
        assert!(first.iter().any(|&b| b != first[0]), "a blank frame");
        assert_ne!(first, last, "the frames do not follow the episode");
        // The archived return is one an actor reported (f32 rewards).
        let k = unmatched
            .iter()
            .position(|&x| (x - r.episode_return).abs() < 1e-3)
            .unwrap_or_else(|| panic!("return {} was not reported by any actor", r.episode_return));
        unmatched.swap_remove(k);
    }
    assert!(unmatched.is_empty());
}

#[test]
fn an_actor_acts_with_the_published_policy() {
    let root = Root::new();
    let d = Daemon::start(root.path());
    let c = d.control();
    let env = Env::new(&EnvConfig::new(TASK, 0)).unwrap();
    c.call(&ControlRequest::CreateExperiment(experiment("lin", env.schema()))).unwrap();
    // A linear policy on (position[3], velocity[2]) → action[1], clipped.
    let w = vec![0.8, -0.3, 0.5, 1.7, -0.05];
    let policy = MlpPolicy::linear(&["position", "velocity"], w, vec![0.1]).unwrap();
    let blob = policy.encode();
    let publisher = ParamsPublisher::open(root.path(), "lin").unwrap();
    publisher.publish(7, &blob).unwrap();
    let mut kid =
        child("actor", root.path(), &["lin".into(), "5".into(), "2".into(), "params".into()]);
    // Late readers get the newest parameters when the publisher refreshes.
    let until = std::time::Instant::now() + WATCHDOG;
    while kid.try_wait().unwrap().is_none() {
        publisher.refresh().unwrap();
        assert!(std::time::Instant::now() < until, "the actor ran past the watchdog");
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    let r = result_of(kid);
    assert_eq!(r["summary"]["policy_version"], 7);
    let closed = c.call(&ControlRequest::CloseExperiment { name: "lin".into() }).unwrap();
    drop(c);
    d.stop();

    let a = archive_of(root.path(), closed["archive"].as_str().unwrap());
    let records = a.records().unwrap();
    assert_eq!(records.len(), 2);
    let f32s = |name: &str| -> Vec<f32> {
        a.column_by_name(name)
            .unwrap()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect()
    };
    let (pos, vel, act) = (f32s("position"), f32s("velocity"), f32s("action"));
    let mut reference =
        MlpPolicy::decode(&blob).unwrap().bind(env.observation(), env.action_spec(), 0).unwrap();
    let mut checked = 0;
    for r in &records {
        for t in r.first_step..r.first_step + r.length - 1 {
            let t = t as usize;
            let mut obs = Observation::default();
            obs.vector(
                "position",
                &pos[3 * t..3 * t + 3].iter().map(|&x| x as f64).collect::<Vec<_>>(),
            );
            obs.vector(
                "velocity",
                &vel[2 * t..2 * t + 2].iter().map(|&x| x as f64).collect::<Vec<_>>(),
            );
            let mut want = [0.0f32];
            reference.act(&obs, true, &mut want);
            assert_eq!(
                act[t], want[0],
                "step {t}: the archived action is not the published policy's"
            );
            checked += 1;
        }
    }
    assert_eq!(checked, 200);
}

/// `rae-actor`'s bad values get a refusal, not an allocation abort or a
/// read without end: more environments than an experiment takes writers,
/// a policy "file" that is a device.
#[test]
fn rae_actor_refuses_bad_values() {
    common::ensure_programs();
    let bin = Path::new(env!("CARGO_BIN_EXE_raed")).parent().unwrap().join("rae-actor");
    let root = Root::new();
    let run = |args: &[&str]| {
        let out = std::process::Command::new(&bin)
            .arg("--root")
            .arg(root.path())
            .args(["--task", TASK, "--no-publish", "--episodes", "1"])
            .args(args)
            .output()
            .unwrap();
        (out.status.code(), String::from_utf8_lossy(&out.stderr).into_owned())
    };
    for n in ["4294967295", "65", "0"] {
        let (code, err) = run(&["--envs", n]);
        assert_eq!(code, Some(2), "--envs {n}: {err}");
        assert!(err.contains("--envs"), "--envs {n}: {err}");
    }
    let (code, err) = run(&["--policy", "/dev/zero"]);
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains("not a regular file"), "{err}");
    // Numbers past their bounds are refused as the command line is read
    // (before, `--wait-params 1e20` panicked converting it to a Duration).
    for (flag, v) in [
        ("--wait-params", "1e20"),
        ("--wait-params", "-1"),
        ("--wait-params", "nan"),
        ("--time-limit", "inf"),
        ("--time-limit", "0"),
        ("--refresh-steps", "0"),
    ] {
        let (code, err) = run(&[&format!("{flag}={v}")]);
        assert_eq!(code, Some(2), "{flag} {v}: {err}");
        assert!(err.contains(flag) && !err.contains("panicked"), "{flag} {v}: {err}");
    }
}

/// `rae-learner`'s numbers past their bounds are refused as the command
/// line is read, `--check` included (before, `--threads 4294967296` passed
/// `--check` and then panicked in rayon).
#[test]
fn rae_learner_refuses_numbers_past_their_bounds() {
    common::ensure_programs();
    let bin = Path::new(env!("CARGO_BIN_EXE_raed")).parent().unwrap().join("rae-learner");
    for (flag, v) in [
        ("--threads", "4294967296"),
        ("--threads", "0"),
        ("--threads", "5000"),
        ("--progress-secs", "1e20"),
        ("--progress-secs", "0"),
        // Passed `--check`, then refused by the daemon at the stream's open.
        ("--batch-size", "18446744073709551615"),
        ("--batch-size", "1048577"),
        ("--batch-size", "0"),
    ] {
        let out = std::process::Command::new(&bin)
            .args(["--task", TASK, "--check", "pixels:u8[64,64,3];action:f32[1]"])
            .arg(format!("{flag}={v}"))
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{flag} {v}: {err}");
        assert!(err.contains(flag) && !err.contains("panicked"), "{flag} {v}: {err}");
    }
}

/// `rae-actor` and `rae-learner` of a daemon killed with SIGKILL exit
/// within seconds, saying the daemon is gone (before, the actor went on
/// for its send timeouts, 60 s and more, and the learner took the closed
/// stream for the experiment's end and exited 0).
#[test]
fn rae_actor_and_rae_learner_notice_a_killed_daemon() {
    common::ensure_programs();
    let dir = Path::new(env!("CARGO_BIN_EXE_raed")).parent().unwrap().to_path_buf();
    let root = Root::new();
    let mut d = Daemon::start(root.path());
    let spawn = |program: &str, args: &[&str]| {
        std::process::Command::new(dir.join(program))
            .arg("--root")
            .arg(root.path())
            .args(["-x", "gone", "--task", "cartpole.balance"])
            .args(args)
            // A second for a new daemon, then they give up.
            .env("RAED_RECONNECT_S", "1")
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap()
    };
    let actor = spawn("rae-actor", &["--create", "--steps", "1000000000", "--quiet"]);
    let until = std::time::Instant::now() + WATCHDOG;
    while d.control().call(&ControlRequest::Status).unwrap()["experiments"][0]["steps_ingested"]
        .as_u64()
        .unwrap_or(0)
        < 2000
    {
        assert!(std::time::Instant::now() < until, "the actor does not publish");
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let learner = spawn(
        "rae-learner",
        &[
            "--batch-size",
            "16",
            "--max-updates",
            "1000000000",
            "--eval-every-steps",
            "1000000000",
            "--progress-secs",
            "1000",
        ],
    );
    while d.control().call(&ControlRequest::Status).unwrap()["experiments"][0]["batches_served"]
        .as_u64()
        .unwrap_or(0)
        < 5
    {
        assert!(std::time::Instant::now() < until, "the learner does not sample");
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    d.child.kill().unwrap();
    d.child.wait().unwrap();
    for (name, mut kid) in [("rae-actor", actor), ("rae-learner", learner)] {
        let status = common::wait_within(&mut kid, std::time::Duration::from_secs(10));
        let mut err = String::new();
        std::io::Read::read_to_string(kid.stderr.as_mut().unwrap(), &mut err).unwrap();
        assert!(!status.success(), "{name} exited 0: {err}");
        assert!(err.contains("is gone"), "{name}: {err}");
    }
}
