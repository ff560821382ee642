//! A learner process and two actor processes on one experiment: the actors
//! act with the policy the learner publishes (SAC on `cartpole.balance`),
//! the daemon paces them to the learner (samples per insert), and after a
//! 15 000 steps the learned policy's evaluation return beats the
//! uniform random policy's on the same evaluation episodes.

use raed_actors::actor::{self, ActorOptions, PolicyChoice};
use raed_actors::policy::{decode_builtin, RandomPolicy};
use raed_actors::{Env, EnvConfig};
use raed_client::ipc::control::{ControlRequest, ExperimentSpec, RateLimits};
use raed_client::mix::Schedule;
use raed_client::select::Selection;
use raed_learner::train::{self, TrainOptions};
use std::path::PathBuf;

mod common;
use common::{child, result_of, Daemon, Root};

const TASK: &str = "cartpole.balance";
const STEPS_PER_ACTOR: u64 = 7500;
const EVAL_SEED: u64 = 77;

/// The entry point of child processes (a no-op in a normal test run).
#[test]
fn child_role() {
    let Ok(role) = std::env::var("RAED_TEST_ROLE") else { return };
    let root = PathBuf::from(std::env::var("RAED_TEST_ROOT").unwrap());
    let args: Vec<String> = std::env::var("RAED_TEST_ARGS").unwrap().split(' ').map(str::to_string).collect();
    match role.as_str() {
        "actor" => {
            let mut o = ActorOptions::new(root, &args[0], TASK);
            o.seed = args[1].parse().unwrap();
            o.steps = Some(STEPS_PER_ACTOR);
            o.policy = PolicyChoice::Params;
            o.refresh_steps = 50;
            o.episode_lines = false;
            let s = actor::run(&o, &decode_builtin, std::io::sink()).unwrap_or_else(|e| panic!("actor: {e}"));
            println!("RESULT {}", serde_json::to_string(&s).unwrap());
        }
        "learner" => {
            let mut o = TrainOptions::new(root, &args[0], TASK, "sac");
            o.agent_config = "policy_hidden = [64, 64]\ncritic_hidden = [64, 64]\nactor_lr = 1e-3\ncritic_lr = 1e-3\nalpha_lr = 1e-3\ninit_alpha = 0.1\n".into();
            o.seed = 3;
            o.batch_size = 128;
            // Until every actor step is in: the limiter lets actors insert
            // only as far as the learner samples.
            o.max_env_steps = Some(2 * STEPS_PER_ACTOR);
            o.publish_every = 20;
            o.eval_every_steps = 2 * STEPS_PER_ACTOR; // and a final evaluation
            o.eval_episodes = 3;
            o.eval_seed = Some(EVAL_SEED);
            o.progress_secs = 0.0;
            let s = train::train(&o, std::io::sink()).unwrap_or_else(|e| panic!("learner: {e:#}"));
            println!("RESULT {}", serde_json::to_string(&s).unwrap());
        }
        other => panic!("unknown role {other}"),
    }
}

#[test]
fn actors_learn_from_the_published_policy() {
    let root = Root::new();
    let d = Daemon::start(root.path());
    let c = d.control();
    let env = Env::new(&EnvConfig::new(TASK, 0)).unwrap();
    let spec = ExperimentSpec {
        name: "learn".into(),
        task: TASK.into(),
        algorithm: "sac".into(),
        seed: 0,
        tags: vec![],
        schema: env.schema(),
        ring_capacity: 20_000,
        selection: Selection::default(),
        schedule: Schedule::OnlineOnly,
        // One 128-item batch per inserted step, with room for 500 steps of
        // slack either way.
        rate: RateLimits { min_size_to_sample: 500, samples_per_insert: Some(128.0), error_buffer: 128.0 * 500.0, ..RateLimits::default() },
        chunk_steps: 32,
    };
    c.call(&ControlRequest::CreateExperiment(spec)).unwrap();
    let learner = child("learner", root.path(), &["learn".into()]);
    let actors: Vec<_> = (0..2).map(|i| child("actor", root.path(), &["learn".into(), (40 + i).to_string()])).collect();
    let learned = result_of(learner);
    let actor_results: Vec<_> = actors.into_iter().map(result_of).collect();
    c.call(&ControlRequest::CloseExperiment { name: "learn".into() }).unwrap();
    drop(c);
    d.stop();

    for a in &actor_results {
        assert_eq!(a["steps"], STEPS_PER_ACTOR);
        assert!(a["policy_version"].as_u64().unwrap() > 1, "the actors picked up published policies: {a}");
    }
    assert!(learned["updates"].as_u64().unwrap() > 1000, "{learned}");
    let learned_return = learned["last_eval_return"].as_f64().expect("an evaluation ran");
    // The random policy on the same evaluation episodes.
    let mut random = RandomPolicy::new(env.action_spec(), 5).unwrap();
    let r = train::evaluate(&raed_actors::EnvConfig::new(TASK, EVAL_SEED), &mut random, 3).unwrap();
    let random_return = r.iter().sum::<f64>() / r.len() as f64;
    // Seen over repeated runs: 435-971 against 355 (the interleaving of the
    // two actors with the learner's updates varies from run to run).
    assert!(learned_return > random_return, "learned {learned_return} vs random {random_return}");
    println!("cartpole.balance after {} env steps: learned {learned_return:.1}, random {random_return:.1}", learned["env_steps"]);
}
