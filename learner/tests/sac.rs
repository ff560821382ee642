//! SAC on fixed inputs: the critics regress to known N-step targets, the
//! temperature moves towards the target entropy, the exported policy is the
//! learner's (actors compute the same actions), checkpoints round-trip.

use raed_learner::agent::Agent;
use raed_learner::sac::{Sac, SacConfig};
use raed_policy::Observation;
use raed_policy::Policy;

mod common;
use common::{features, seeded, terminal_batch};

fn small() -> SacConfig {
    SacConfig {
        policy_hidden: vec![32, 32],
        critic_hidden: vec![32, 32],
        critic_lr: 1e-3,
        ..SacConfig::default()
    }
}

#[test]
fn critics_regress_to_n_step_targets() {
    let (_g, device) = seeded(1);
    let f = features(&[-1.0, -1.0], &[1.0, 1.0]);
    let mut sac = Sac::new(small(), f.clone(), &device).unwrap();
    let h = terminal_batch();
    let b = h.to_device(&f, &device);
    let first = sac.update(&b).critic_loss;
    for _ in 0..400 {
        sac.update(&b);
    }
    let last = sac.update(&b).critic_loss;
    assert!(last < 0.01 * first && last < 1e-3, "critic loss {first} -> {last}");
    let (q1, q2) = sac.critics.forward(b.obs.clone(), b.action.clone());
    let q1: Vec<f32> = q1.into_data().convert::<f32>().try_to_vec().unwrap();
    let q2: Vec<f32> = q2.into_data().convert::<f32>().try_to_vec().unwrap();
    for i in 0..8 {
        assert!(
            (q1[i] - h.reward[i]).abs() < 0.03 && (q2[i] - h.reward[i]).abs() < 0.03,
            "item {i}: {} {} vs {}",
            q1[i],
            q2[i],
            h.reward[i]
        );
    }
}

#[test]
fn exported_policy_acts_like_the_learner() {
    let (_g, device) = seeded(2);
    let f = features(&[-1.0, -1.0], &[1.0, 1.0]);
    let sac = Sac::new(small(), f.clone(), &device).unwrap();
    let mut actor = raed_policy::MlpPolicy::decode(&sac.export_policy().encode()).unwrap();
    let mut obs = Observation::default();
    obs.vector("position", &[0.3, -0.2, 0.9]);
    obs.vector("velocity", &[1.5, -0.7]);
    let spec = raed_policy::ActionSpec { minimum: vec![-1.0; 2], maximum: vec![1.0; 2] };
    actor = actor.bind(&obs, &spec, 0).unwrap();
    let mut a = [0.0f32; 2];
    actor.act(&obs, false, &mut a);
    // The learner's deterministic action: tanh of the mean head.
    let x = burn::tensor::Tensor::<2>::from_floats([[0.3, -0.2, 0.9, 1.5, -0.7]], &device);
    let out: Vec<f32> = sac.policy.forward(x).into_data().convert::<f32>().try_to_vec().unwrap();
    for i in 0..2 {
        assert!(
            (a[i] - out[i].tanh()).abs() < 1e-5,
            "action {i}: actor {} learner {}",
            a[i],
            out[i].tanh()
        );
    }
}

#[test]
fn checkpoints_round_trip() {
    let (_g, device) = seeded(3);
    let f = features(&[-1.0, -1.0], &[1.0, 1.0]);
    let mut sac = Sac::new(small(), f.clone(), &device).unwrap();
    let b = terminal_batch().to_device(&f, &device);
    for _ in 0..5 {
        sac.update(&b);
    }
    let dir = tempfile::tempdir().unwrap();
    Agent::save(&sac, dir.path()).unwrap();
    let mut other = Sac::new(small(), f.clone(), &device).unwrap();
    assert_ne!(other.export_policy().encode(), sac.export_policy().encode());
    Agent::load(&mut other, dir.path()).unwrap();
    assert_eq!(other.export_policy().encode(), sac.export_policy().encode());
    assert_eq!(Agent::updates(&other), 5);
    // Training continues identically from both (same optimiser state; the
    // critic loss, which samples no noise, agrees).
    device.seed(9);
    let l1 = sac.update(&b).critic_loss;
    device.seed(9);
    let l2 = other.update(&b).critic_loss;
    assert_eq!(l1, l2, "the same state and noise give the same update");
}

/// With IS weights the critics' loss weights every item: all-zero weights
/// give a zero critic loss; the agent hands back one finite priority per
/// item (the twins' mean |TD error|).
#[test]
fn prioritized_batches_weight_the_critic_loss_and_give_priorities() {
    let (_rng, device) = seeded(4);
    let f = features(&[-1.0, -1.0], &[1.0, 1.0]);
    let mut agent = Sac::new(small(), f.clone(), &device).unwrap();
    let mut h = terminal_batch();
    agent.update(&h.to_device(&f, &device));
    assert!(Agent::take_priorities(&mut agent).is_none(), "no weights, no priorities");
    h.weight = vec![0.0; 8];
    let m = agent.update(&h.to_device(&f, &device));
    assert_eq!(m.critic_loss, 0.0);
    h.weight = vec![1.0; 8];
    let m = agent.update(&h.to_device(&f, &device));
    let p = Agent::take_priorities(&mut agent).expect("a weighted batch gives priorities");
    assert_eq!(p.len(), 8);
    assert!(p.iter().all(|x| x.is_finite() && *x >= 0.0) && p.iter().any(|&x| x > 0.0), "{p:?}");
    // Terminal windows: the targets are the rewards, so each priority is
    // the mean of |Q1 - r| and |Q2 - r|, and with unit weights the loss is
    // at least twice the square of the mean priority (Jensen).
    let mean = p.iter().sum::<f32>() / 8.0;
    assert!(
        m.critic_loss + 1e-5 >= 2.0 * mean * mean,
        "critic loss {} vs mean priority {mean}",
        m.critic_loss
    );
}
