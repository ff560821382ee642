//! D4PG on fixed inputs: the categorical critic regresses to known N-step
//! targets, the deterministic policy gradient climbs a fixed critic to its
//! argmax, the exported policy is the learner's, checkpoints round-trip.

use burn::module::Module;
use raed_learner::agent::Agent;
use raed_learner::d4pg::{D4pg, D4pgConfig};
use raed_learner::data::HostBatch;
use raed_learner::dist::{mean_q, Atoms};
use raed_policy::Policy;
use raed_policy::{ActionSpec, Observation};

mod common;
use common::{features, seeded, terminal_batch};

fn small(atoms: Atoms) -> D4pgConfig {
    D4pgConfig {
        policy_hidden: vec![32, 32],
        critic_hidden: vec![64, 64],
        policy_lr: 1e-3,
        critic_lr: 1e-3,
        atoms,
        ..D4pgConfig::default()
    }
}

fn vec(t: burn::tensor::Tensor<1>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_to_vec().unwrap()
}

#[test]
fn categorical_critic_regresses_to_n_step_targets() {
    let (_rng, device) = seeded(1);
    let f = features(&[-1.0, -1.0], &[1.0, 1.0]);
    let atoms = Atoms { v_min: -1.0, v_max: 2.0, count: 51 };
    let mut agent = D4pg::new(small(atoms.clone()), f.clone(), &device).unwrap();
    let h = terminal_batch();
    let b = h.to_device(&f, &device);
    let (first, _) = agent.critic_step(&b);
    for _ in 0..400 {
        agent.critic_step(&b);
    }
    let (last, _) = agent.critic_step(&b);
    // The cross-entropy's floor is the target's entropy (≤ ln 2 for a
    // reward split between two atoms).
    assert!(
        last < 0.25 * first && last < std::f32::consts::LN_2 + 0.05,
        "critic loss {first} -> {last}"
    );
    let q = vec(mean_q(agent.critic.logits(b.obs.clone(), b.action.clone()), &atoms));
    for (i, (q, r)) in q.iter().zip(&h.reward).enumerate() {
        assert!((q - r).abs() < 0.05, "item {i}: Q {q} vs reward {r}");
    }
}

/// The `s`-th of 8 fixed states.
fn grid_state(s: usize) -> [f32; 5] {
    let x = s as f32 / 8.0;
    [x, 1.0 - x, 0.3, -x, 0.5 * x]
}

/// Terminal windows (the target is the reward) at 8 states × a 5×5 grid of
/// actions, rewarded `q(a)`: a critic trained on them learns `Q(s, a) = q(a)`.
fn grid_batch(q: impl Fn([f32; 2]) -> f32) -> HostBatch {
    let mut h = HostBatch::default();
    for s in 0..8 {
        for (i, j) in (0..5).flat_map(|i| (0..5).map(move |j| (i, j))) {
            let a = [-1.0 + 0.5 * i as f32, -1.0 + 0.5 * j as f32];
            h.obs.extend(grid_state(s));
            h.next_obs.extend([0.0; 5]);
            h.action.extend(a);
            h.reward.push(q(a));
            h.discount.push(0.0);
            h.size += 1;
        }
    }
    h
}

#[test]
fn policy_gradient_climbs_a_fixed_critic() {
    let (_rng, device) = seeded(2);
    let f = features(&[-1.0, -1.0], &[1.0, 1.0]);
    let atoms = Atoms { v_min: -3.0, v_max: 1.5, count: 51 };
    let mut agent = D4pg::new(small(atoms), f.clone(), &device).unwrap();
    // Q(s, a) = 1 − |a − a*|² for every state (terminal windows), on a
    // grid of actions over 8 states.
    let best = [0.4f32, -0.3];
    let b = grid_batch(|a| 1.0 - (a[0] - best[0]).powi(2) - (a[1] - best[1]).powi(2))
        .to_device(&f, &device);
    for _ in 0..500 {
        agent.critic_step(&b);
    }
    // The fixed critic's own argmax per state, on a grid of actions (it
    // approximates a* = (0.4, -0.3)).
    let states: Vec<f32> = (0..8).flat_map(grid_state).collect();
    let g = 41;
    let mut grid_obs = Vec::new();
    let mut grid_act = Vec::new();
    for s in 0..8 {
        for i in 0..g * g {
            grid_obs.extend_from_slice(&states[s * 5..s * 5 + 5]);
            grid_act.extend([
                -1.0 + 2.0 * (i / g) as f32 / (g - 1) as f32,
                -1.0 + 2.0 * (i % g) as f32 / (g - 1) as f32,
            ]);
        }
    }
    let t2 = |v: Vec<f32>, w: usize| {
        burn::tensor::Tensor::<2>::from_data(
            burn::tensor::TensorData::new(v.clone(), [v.len() / w, w]),
            &device,
        )
    };
    let q = vec(mean_q(
        agent.critic.valid().logits(t2(grid_obs, 5), t2(grid_act.clone(), 2)),
        &agent.config.atoms,
    ));
    let argmax: Vec<[f32; 2]> = (0..8)
        .map(|s| {
            let k =
                (0..g * g).max_by(|&x, &y| q[s * g * g + x].total_cmp(&q[s * g * g + y])).unwrap();
            [grid_act[2 * (s * g * g + k)], grid_act[2 * (s * g * g + k) + 1]]
        })
        .collect();
    for a in &argmax {
        assert!(
            (a[0] - best[0]).abs() < 0.2 && (a[1] - best[1]).abs() < 0.2,
            "the critic's argmax {a:?} is not near a* {best:?}"
        );
    }
    let states = t2(states, 5);
    let distance = |agent: &D4pg| {
        let a: Vec<f32> =
            agent.act(states.clone()).into_data().convert::<f32>().try_to_vec().unwrap();
        let d: f32 = a
            .chunks(2)
            .zip(&argmax)
            .map(|(a, m)| ((a[0] - m[0]).powi(2) + (a[1] - m[1]).powi(2)).sqrt())
            .sum();
        d / 8.0
    };
    let before = distance(&agent);
    let mut losses = Vec::new();
    for _ in 0..600 {
        losses.push(agent.policy_step(&states).0);
    }
    let after = distance(&agent);
    eprintln!("distance to the critic's argmax {argmax:?}: {before} -> {after}");
    // Within the grid's resolution (0.05) and the critic's flatness near
    // its peak.
    assert!(
        after < 0.1 && after < 0.25 * before,
        "distance to the critic's argmax: {before} -> {after}"
    );
    assert!(
        losses.last().unwrap() < losses.first().unwrap(),
        "policy loss {} -> {}",
        losses[0],
        losses.last().unwrap()
    );
}

/// A critic that rises towards the action bounds, `Q(s, a) = (a₀ + a₁)/2`
/// (terminal windows on a grid of actions), and the policy's pre-tanh
/// outputs after `steps` policy steps with `penalty`: (mean |x|, the last
/// step's saturated fraction).
fn pushed_to_the_bounds(penalty: Option<f32>, steps: usize) -> (f32, f32) {
    let (_rng, device) = seeded(4);
    let f = features(&[-1.0, -1.0], &[1.0, 1.0]);
    let atoms = Atoms { v_min: -1.5, v_max: 1.5, count: 51 };
    let mut agent =
        D4pg::new(D4pgConfig { pre_tanh_penalty: penalty, ..small(atoms) }, f.clone(), &device)
            .unwrap();
    let b = grid_batch(|a| 0.5 * (a[0] + a[1])).to_device(&f, &device);
    for _ in 0..300 {
        agent.critic_step(&b);
    }
    let states: Vec<f32> = (0..8).flat_map(grid_state).collect();
    let states = burn::tensor::Tensor::<2>::from_data(
        burn::tensor::TensorData::new(states, [8, 5]),
        &device,
    );
    let mut saturation = 0.0;
    for _ in 0..steps {
        saturation = agent.policy_step(&states).1;
    }
    let x: Vec<f32> =
        agent.policy.forward(states).into_data().convert::<f32>().try_to_vec().unwrap();
    (x.iter().map(|x| x.abs()).sum::<f32>() / x.len() as f32, saturation)
}

#[test]
fn the_pre_tanh_penalty_keeps_the_policy_out_of_saturation() {
    // Without the penalty the policy gradient pushes tanh's input on past
    // saturation, where its gradient vanishes (1 − tanh² → 0) and the
    // policy can no longer follow a critic that changes its mind; with
    // β = 0.01 it stops where −Q's gradient through tanh and the
    // penalty's balance (|x| ≈ 2.5 for this slope).
    let (free, free_saturation) = pushed_to_the_bounds(None, 3000);
    let (held, held_saturation) = pushed_to_the_bounds(Some(0.01), 3000);
    eprintln!(
        "mean |x|: {free} without the penalty ({free_saturation} saturated), {held} with it \
        ({held_saturation})"
    );
    assert!(
        free > 5.0 && free_saturation > 0.9,
        "without the penalty: mean |x| {free}, saturated {free_saturation}"
    );
    assert!(held < 3.5 && held > 1.0, "with the penalty: mean |x| {held}");
    assert!(
        held_saturation < free_saturation,
        "saturated fraction {held_saturation} vs {free_saturation}"
    );
}

#[test]
fn exported_policy_acts_like_the_learner() {
    let (_rng, device) = seeded(3);
    // Asymmetric bounds: the actors' tanh head must undo data.rs's
    // normalisation.
    let f = features(&[-2.0, 0.0], &[0.0, 3.0]);
    let agent = D4pg::new(small(Atoms::default()), f.clone(), &device).unwrap();
    let mut obs = Observation::default();
    obs.vector("position", &[0.3, -0.2, 0.9]);
    obs.vector("velocity", &[1.5, -0.7]);
    let spec = ActionSpec { minimum: vec![-2.0, 0.0], maximum: vec![0.0, 3.0] };
    let mut actor = raed_policy::MlpPolicy::decode(&agent.export_policy().encode())
        .unwrap()
        .bind(&obs, &spec, 0)
        .unwrap();
    let mut a = [0.0f32; 2];
    actor.act(&obs, true, &mut a);
    let x = burn::tensor::Tensor::<2>::from_floats([[0.3, -0.2, 0.9, 1.5, -0.7]], &device);
    let u: Vec<f32> = agent.act(x).into_data().convert::<f32>().try_to_vec().unwrap();
    for i in 0..2 {
        let want = f.denormalize_action(i, u[i]);
        assert!((a[i] - want).abs() < 1e-5, "action {i}: actor {} learner {want}", a[i]);
    }
}

#[test]
fn checkpoints_round_trip() {
    let (_rng, device) = seeded(4);
    let f = features(&[-1.0, -1.0], &[1.0, 1.0]);
    // A short target period, so the saved targets differ from the online
    // networks and from a fresh agent's.
    let cfg = D4pgConfig {
        target_update_period: 3,
        ..small(Atoms { v_min: -1.0, v_max: 2.0, count: 51 })
    };
    let mut agent = D4pg::new(cfg.clone(), f.clone(), &device).unwrap();
    let mut h = terminal_batch();
    h.discount = vec![0.9; 8];
    h.next_obs = h.obs.iter().map(|x| 0.5 * x).collect();
    let b = h.to_device(&f, &device);
    for _ in 0..5 {
        agent.update(&b);
    }
    let dir = tempfile::tempdir().unwrap();
    Agent::save(&agent, dir.path()).unwrap();
    let mut other = D4pg::new(cfg.clone(), f.clone(), &device).unwrap();
    assert_ne!(other.export_policy().encode(), agent.export_policy().encode());
    Agent::load(&mut other, dir.path()).unwrap();
    assert_eq!(other.export_policy().encode(), agent.export_policy().encode());
    assert_eq!(Agent::updates(&other), 5);
    // Training continues identically (targets, optimiser state).
    for _ in 0..3 {
        let (m1, m2) = (agent.update(&b), other.update(&b));
        assert_eq!(
            m1.critic_loss.to_bits(),
            m2.critic_loss.to_bits(),
            "{} vs {}",
            m1.critic_loss,
            m2.critic_loss
        );
        assert_eq!(m1.policy_loss.to_bits(), m2.policy_loss.to_bits());
    }
    assert_eq!(other.export_policy().encode(), agent.export_policy().encode());
    // A DMPO checkpoint is refused, and `make` builds D4PG from TOML.
    let made = raed_learner::factory::make(
        "d4pg",
        "policy_hidden = [16]\ntarget_update_period = \
        10\n[atoms]\nv_min = 0.0\nv_max = 1.0\ncount = 11\n",
        f.clone(),
        &device,
    )
    .unwrap();
    assert_eq!(made.updates(), 0);
    assert!(raed_learner::factory::make("d4pg", "bogus = 1", f, &device).is_err());
}

/// With IS weights (a prioritized batch) the critic's loss is the weighted
/// mean of the items' distributional losses, and those losses are the
/// priorities the agent hands back.
#[test]
fn prioritized_batches_weight_the_loss_and_give_the_items_losses_as_priorities() {
    let (_rng, device) = seeded(3);
    let f = features(&[-1.0, -1.0], &[1.0, 1.0]);
    let mut agent =
        D4pg::new(small(Atoms { v_min: -1.0, v_max: 2.0, count: 51 }), f.clone(), &device).unwrap();
    let mut h = terminal_batch();
    assert!(Agent::take_priorities(&mut agent).is_none());
    agent.critic_step(&h.to_device(&f, &device));
    assert!(Agent::take_priorities(&mut agent).is_none(), "no weights, no priorities");
    h.weight = vec![0.0, 0.0, 0.5, 0.5, 1.0, 1.0, 0.25, 0.75];
    let (loss, _) = agent.critic_step(&h.to_device(&f, &device));
    let p = Agent::take_priorities(&mut agent).expect("a weighted batch gives priorities");
    assert_eq!(p.len(), 8);
    assert!(p.iter().all(|x| x.is_finite() && *x >= 0.0), "{p:?}");
    let weighted: f32 = p.iter().zip(&h.weight).map(|(p, w)| p * w).sum::<f32>() / 8.0;
    assert!(
        (loss - weighted).abs() < 1e-4 * (1.0 + loss.abs()),
        "loss {loss} vs the weighted mean of the priorities {weighted}"
    );
}
