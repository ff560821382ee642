//! A learner process and two actor processes on one experiment, per agent:
//! the actors act with the policy the learner publishes on
//! `cartpole.balance` (BC's with a linear expert it clones), the daemon paces
//! them to the learner (samples per insert), and after 15 000 steps
//! (DMPO's and CRR's: 40 000) the learned policy's evaluation return beats the
//! uniform random policy's on the same evaluation episodes.

use raed_actors::actor::{self, ActorOptions, PolicyChoice};
use raed_actors::{Env, EnvConfig};
use raed_client::ipc::control::{ControlRequest, ExperimentSpec, RateLimits};
use raed_client::mix::Schedule;
use raed_client::select::Selection;
use raed_learner::train::{self, TrainOptions};
use raed_policy::{decode_builtin, MlpPolicy, RandomPolicy};
use std::path::PathBuf;

mod common;
use common::{child, result_within, Daemon, Root};
use std::time::Duration;

/// A learning run's children: minutes on a loaded 2-core machine, not hours.
const LEARNING_WATCHDOG: Duration = Duration::from_secs(600);

const TASK: &str = "cartpole.balance";
/// One learning test at a time: each runs a learner and two actors, which
/// fill a 2-core machine.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());
const EVAL_SEED: u64 = 77;

/// The entry point of child processes, which `common::child` starts as
/// `--ignored --exact child_role`: not a test, so a normal run skips it.
#[test]
#[ignore = "the entry point of the child processes the other tests start"]
fn child_role() {
    let Ok(role) = std::env::var("RAED_TEST_ROLE") else { return };
    let root = PathBuf::from(std::env::var("RAED_TEST_ROOT").unwrap());
    let args: Vec<String> =
        std::env::var("RAED_TEST_ARGS").unwrap().split(' ').map(str::to_string).collect();
    match role.as_str() {
        "actor" => {
            let expert = root.join(EXPERT);
            let mut o = ActorOptions::new(root, &args[0], TASK);
            o.seed = args[1].parse().unwrap();
            o.steps = Some(steps_per_actor(&args[2]));
            // BC's actors act with the expert; the others with what the learner publishes.
            o.policy =
                if args[2] == "bc" { PolicyChoice::File(expert) } else { PolicyChoice::Params };
            o.noise = noise(&args[2]);
            o.refresh_steps = 50;
            o.episode_lines = false;
            let s = actor::run(&o, &decode_builtin, std::io::sink())
                .unwrap_or_else(|e| panic!("actor: {e}"));
            println!("RESULT {}", serde_json::to_string(&s).unwrap());
        }
        "learner" => {
            let mut o = TrainOptions::new(root, &args[0], TASK, &args[1]);
            o.agent_config = agent_config(&args[1]).into();
            o.seed = 3;
            o.batch_size = 128;
            // Until every actor step is in: the limiter lets actors insert
            // only as far as the learner samples.
            o.max_env_steps = Some(2 * steps_per_actor(&args[1]));
            o.publish_every = 20;
            o.eval_every_steps = 2 * steps_per_actor(&args[1]); // and a final evaluation
            o.eval_episodes = 3;
            o.eval_seed = Some(EVAL_SEED);
            o.progress_secs = 0.0;
            o.metrics = Some(o.root.join("metrics.jsonl"));
            o.tensorboard = Some(o.root.join("tb"));
            if args.get(2).is_some_and(|a| a == "per") {
                o.selectors = raed_client::priority::Selectors::both(
                    raed_client::priority::Selector::PRIORITIZED,
                );
                // The checkpoint holds the stream's priorities too.
                o.checkpoint_dir = Some(o.root.join("per-checkpoint"));
            }
            let s = train::train(&o, std::io::sink()).unwrap_or_else(|e| panic!("learner: {e:#}"));
            println!("RESULT {}", serde_json::to_string(&s).unwrap());
        }
        other => panic!("unknown role {other}"),
    }
}

/// Small networks and fast learning rates, so that 15 000 steps suffice.
/// DMPO's pre-tanh penalty keeps its means out of tanh's saturation: without
/// it 50-86% of them were saturated after 12 000 steps of this set-up.
fn agent_config(algo: &str) -> &'static str {
    match algo {
        "sac" => {
            "policy_hidden = [64, 64]\ncritic_hidden = [64, 64]\nactor_lr = 1e-3\ncritic_lr = \
            1e-3\nalpha_lr = 1e-3\ninit_alpha = 0.1\n"
        }
        "d4pg" => {
            "policy_hidden = [64, 64]\ncritic_hidden = [64, 64]\npolicy_lr = 1e-3\ncritic_lr \
            = 1e-3\ntarget_update_period = 20\n"
        }
        "dmpo" => {
            "policy_hidden = [64, 64]\ncritic_hidden = [64, 64]\npolicy_lr = 1e-3\ncritic_lr \
            = 1e-3\ntarget_update_period = 20\nnum_samples = 8\nepsilon_mean = \
            0.05\npre_tanh_penalty = 0.1\n"
        }
        "crr" => {
            "policy_hidden = [64, 64]\ncritic_hidden = [64, 64]\npolicy_lr = 1e-3\ncritic_lr \
            = 1e-3\ntarget_update_period = 20\n"
        }
        "bc" => "policy_hidden = [64, 64]\npolicy_lr = 1e-3\n",
        other => panic!("no test settings for {other}"),
    }
}

/// Each actor's steps (at 2500 SAC failed once in three). DMPO improves
/// its policy more slowly here: with 7500 per actor this test saw 323-684
/// against random's 355 (it failed in CI on 323), with 12 500 and the
/// pre-tanh penalty 999.8, 999.8 and 360; with 20 000 (40 000 steps in
/// all) 999.8, 998.5 and 987.0. CRR, which improves only by reweighting
/// the actions its own stochastic policy took, ended at 493, 508 and 373
/// with 7500 per actor, at 933, 899 and 961 with 20 000.
fn steps_per_actor(algo: &str) -> u64 {
    match algo {
        "dmpo" | "crr" => 20_000,
        _ => 7500,
    }
}

/// The actors' Gaussian exploration noise: SAC's and CRR's actors sample
/// the exported stochastic policy; D4PG's and DMPO's export a mean.
fn noise(algo: &str) -> f64 {
    match algo {
        "d4pg" | "dmpo" => 0.2,
        _ => 0.0,
    }
}

#[test]
fn sac_actors_learn_from_the_published_policy() {
    learns_online("sac");
}

/// The same with prioritized replay: IS-weighted critic losses, |TD|
/// priorities sent back for every item.
#[test]
fn sac_with_prioritized_replay_learns() {
    learns_online_with("sac", true);
}

#[test]
fn d4pg_actors_learn_from_the_published_policy() {
    learns_online("d4pg");
}

#[test]
fn dmpo_actors_learn_from_the_published_policy() {
    learns_online("dmpo");
}

#[test]
fn crr_actors_learn_from_the_published_policy() {
    learns_online("crr");
}

/// BC has nothing to improve on in its own data: its actors act with a
/// linear expert that balances the pole (999.7 of 1000 on three episodes
/// of dm_control's cartpole.balance), and BC's clone must beat random too.
#[test]
fn bc_clones_an_expert_through_the_daemon() {
    learns_online("bc");
}

/// Where the BC test's expert policy is written, under the root.
const EXPERT: &str = "expert.policy";

/// `a = clip(0.5·x + 10·sin θ + ẋ + θ̇)` on (cart position, cos θ, sin θ,
/// cart velocity, angular velocity).
fn expert() -> MlpPolicy {
    MlpPolicy::linear(&["position", "velocity"], vec![0.5, 0.0, 10.0, 1.0, 1.0], vec![0.0]).unwrap()
}

fn learns_online(algo: &str) {
    learns_online_with(algo, false)
}

fn learns_online_with(algo: &str, per: bool) {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let root = Root::new();
    let d = Daemon::start(root.path());
    let c = d.control();
    let env = Env::new(&EnvConfig::new(TASK, 0)).unwrap();
    let spec = ExperimentSpec {
        name: "learn".into(),
        task: TASK.into(),
        algorithm: algo.into(),
        seed: 0,
        tags: vec![],
        schema: env.schema(),
        ring_capacity: 20_000,
        selection: Selection::default(),
        schedule: Schedule::OnlineOnly,
        // One 128-item batch per inserted step, with room for 500 steps of
        // slack either way.
        rate: RateLimits {
            min_size_to_sample: 500,
            samples_per_insert: Some(128.0),
            error_buffer: 128.0 * 500.0,
            ..RateLimits::default()
        },
        chunk_steps: 32,
        model_edits: Vec::new(),
        action_repeat: 1,
    };
    c.call(&ControlRequest::CreateExperiment(spec)).unwrap();
    std::fs::write(root.path().join(EXPERT), expert().encode()).unwrap();
    let mut args: Vec<String> = vec!["learn".into(), algo.into()];
    if per {
        args.push("per".into());
    }
    let learner = child("learner", root.path(), &args);
    let actors: Vec<_> = (0..2)
        .map(|i| child("actor", root.path(), &["learn".into(), (40 + i).to_string(), algo.into()]))
        .collect();
    let learned = result_within(learner, LEARNING_WATCHDOG);
    let actor_results: Vec<_> =
        actors.into_iter().map(|a| result_within(a, LEARNING_WATCHDOG)).collect();
    c.call(&ControlRequest::CloseExperiment { name: "learn".into() }).unwrap();
    drop(c);
    d.stop();

    for a in &actor_results {
        assert_eq!(a["steps"], steps_per_actor(algo));
        if algo != "bc" {
            assert!(
                a["policy_version"].as_u64().unwrap() > 1,
                "the actors picked up published policies: {a}"
            );
        }
    }
    assert!(learned["updates"].as_u64().unwrap() > 1000, "{learned}");
    tensorboard_tells_what_the_metrics_file_does(root.path());
    let sent = learned["priority_updates"].as_u64().unwrap();
    if per {
        assert_eq!(
            sent,
            128 * learned["updates"].as_u64().unwrap(),
            "a priority per item of every update: {learned}"
        );
        let saved = root.path().join("per-checkpoint").join(train::PRIORITIES_FILE);
        assert!(
            std::fs::metadata(&saved).is_ok_and(|m| m.len() > 0),
            "{} was written with the checkpoint",
            saved.display()
        );
    } else {
        assert_eq!(sent, 0);
    }
    let learned_return = learned["last_eval_return"].as_f64().expect("an evaluation ran");
    // The random policy on the same evaluation episodes.
    let mut random = RandomPolicy::new(env.action_spec(), 5).unwrap();
    let r = train::evaluate(&raed_actors::EnvConfig::new(TASK, EVAL_SEED), &mut random, 3).unwrap();
    let random_return = r.iter().sum::<f64>() / r.len() as f64;
    // Seen over repeated runs (SAC): 435-971 against 355 (the interleaving
    // of the two actors with the learner's updates varies from run to run).
    assert!(
        learned_return > random_return,
        "{algo}: learned {learned_return} vs random {random_return}"
    );
    println!(
        "{algo} on cartpole.balance after {} env steps: learned {learned_return:.1}, random \
        {random_return:.1}",
        learned["env_steps"]
    );
}

/// The learner's TensorBoard run, read by TensorBoard's own reader
/// (python/tests/tb_scalars.py, in the project's venv or `$RAED_PYTHON`),
/// holds every figure of its metrics.jsonl, at the line's env steps, in
/// order: `train/update`, `train/updates_per_s`, `train/stall_share`,
/// `replay/offline_share`, `loss/*`, `eval/return`, and the evaluation
/// returns as a histogram.
fn tensorboard_tells_what_the_metrics_file_does(root: &std::path::Path) {
    let tb = common::tensorboard_run(&root.join("tb"));
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(root.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert!(lines.len() >= 2, "{lines:?}");
    let mut want: std::collections::BTreeMap<String, Vec<(i64, f32)>> = Default::default();
    for l in &lines {
        let step = l["env_steps"].as_i64().unwrap();
        let mut put = |tag: String, v: &serde_json::Value| {
            if let Some(x) = v.as_f64() {
                want.entry(tag).or_default().push((step, x as f32));
            }
        };
        for (key, tag) in [
            ("update", "train/update"),
            ("updates_per_s", "train/updates_per_s"),
            ("stall_share", "train/stall_share"),
            ("offline_share", "replay/offline_share"),
            ("eval_return", "eval/return"),
        ] {
            put(tag.to_string(), &l[key]);
        }
        for (k, v) in l["losses"].as_object().into_iter().flatten() {
            put(format!("loss/{k}"), v);
        }
    }
    assert!(want.keys().any(|k| k.starts_with("loss/")), "{want:?}");
    for (tag, points) in &want {
        let got: Vec<(i64, f32)> = tb["scalars"][tag]
            .as_array()
            .unwrap_or_else(|| panic!("no scalar {tag} in the TensorBoard run: {tb}"))
            .iter()
            .map(|p| (p[0].as_i64().unwrap(), p[1].as_f64().unwrap() as f32))
            .collect();
        assert_eq!(&got, points, "{tag}");
    }
    let evals = lines.iter().filter(|l| l["eval_returns"].is_array()).count();
    assert_eq!(tb["histograms"]["eval/returns"].as_array().map(Vec::len), Some(evals), "{tb}");
}
