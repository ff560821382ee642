//! Action repeat (`--action-repeat N`): one step of the repeated
//! environment is N control steps of the plain one under the same action,
//! with their rewards summed, and an episode has 1/N as many steps.

use raed_actors::env::StepType;
use raed_actors::{Env, EnvConfig, EnvError};

fn env(task: &str, repeat: usize) -> Result<Env, EnvError> {
    let mut c = EnvConfig::new(task, 11);
    c.action_repeat = repeat;
    Env::new(&c)
}

fn observation(env: &Env) -> Vec<f64> {
    let o = env.observation();
    (0..o.len()).flat_map(|i| o.values(i).to_vec()).collect()
}

#[test]
fn a_repeated_step_is_n_plain_steps_with_their_rewards_summed() {
    for (task, n) in [("cartpole.swingup", 4), ("walker.walk", 3)] {
        let mut plain = env(task, 1).unwrap();
        let mut repeated = env(task, n).unwrap();
        assert_eq!(repeated.action_repeat(), n);
        plain.reset().unwrap();
        repeated.reset().unwrap();
        let k = plain.action_spec().len();
        let mut total = 0.0;
        for t in 0..40 {
            let a: Vec<f64> = (0..k).map(|i| ((t * 7 + i * 3) % 11) as f64 / 5.0 - 1.0).collect();
            let r = repeated.step(&a).unwrap();
            let mut sum = 0.0;
            for _ in 0..n {
                sum += plain.step(&a).unwrap().reward;
            }
            assert_eq!(r.step_type, StepType::Mid);
            assert!(
                (r.reward - sum).abs() < 1e-9,
                "{task} step {t}: reward {} against the plain steps' {sum}",
                r.reward
            );
            assert_eq!(repeated.physics().qpos(), plain.physics().qpos(), "{task} step {t}");
            assert_eq!(repeated.physics().qvel(), plain.physics().qvel(), "{task} step {t}");
            assert_eq!(observation(&repeated), observation(&plain), "{task} step {t}");
            total += r.reward;
        }
        assert!(total > 0.0, "{task}: the dense reward summed to {total}");
    }
}

#[test]
fn an_episode_has_one_nth_of_the_steps_and_ends_at_the_time_limit() {
    // cartpole: 1000 control steps per episode. With 8, 125 steps; with 3,
    // 334, the last one holding the action for the one control step left.
    for (n, want) in [(1, 1000), (8, 125), (3, 334)] {
        let mut e = env("cartpole.swingup", n).unwrap();
        e.reset().unwrap();
        let mut steps = 0;
        loop {
            let s = e.step(&[0.3]).unwrap();
            steps += 1;
            if s.step_type == StepType::Last {
                assert_eq!(s.discount, 1.0);
                break;
            }
            assert!(steps < 2000, "no episode end with repeat {n}");
        }
        assert_eq!(steps, want, "repeat {n}");
        assert_eq!(
            e.step(&[0.3]).unwrap().step_type,
            StepType::First,
            "repeat {n}: the next step starts an episode"
        );
    }
}

#[test]
fn a_repeat_of_zero_is_refused() {
    let e = env("cartpole.swingup", 0).err().expect("repeat 0 must be refused");
    assert!(e.to_string().contains("action repeat"), "{e}");
}
