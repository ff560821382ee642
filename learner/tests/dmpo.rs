//! DMPO on fixed inputs: the temperature's dual reaches the η* computed
//! independently, the categorical critic regresses to known N-step
//! targets, the policy's mean moves to the optimum of a learned critic
//! and, with the pre-tanh penalty, stays out of tanh's saturation, the
//! exported mean policy is the learner's, checkpoints round-trip.

use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::Tensor;
use raed_learner::agent::Agent;
use raed_learner::data::HostBatch;
use raed_learner::dist::{mean_q, Atoms};
use raed_learner::dmpo::{temperature_dual, Dmpo, DmpoConfig, Duals};
use raed_policy::Policy;
use raed_policy::{ActionSpec, Observation};

mod common;
use common::{features, seeded, terminal_batch};

fn small(atoms: Atoms) -> DmpoConfig {
    DmpoConfig {
        policy_hidden: vec![32, 32],
        critic_hidden: vec![64, 64],
        policy_lr: 1e-3,
        critic_lr: 1e-3,
        atoms,
        ..DmpoConfig::default()
    }
}

fn vec1(t: Tensor<1>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_to_vec().unwrap()
}

/// g'(η) = ε − mean_j KL(softmax_i(Q_ij/η) ‖ uniform), in f64.
fn dual_derivative(q: &[Vec<f64>], eta: f64, epsilon: f64) -> f64 {
    let m = q.len() as f64;
    let b = q[0].len();
    let mut kl = 0.0;
    for j in 0..b {
        let x: Vec<f64> = q.iter().map(|row| row[j] / eta).collect();
        let top = x.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let lse = x.iter().map(|v| (v - top).exp()).sum::<f64>().ln() + top;
        // log mean exp(x) − Σ w x = −(KL(w ‖ uniform)).
        let wx: f64 = x.iter().map(|v| (v - lse).exp() * v).sum();
        kl += wx - (lse - m.ln());
    }
    epsilon - kl / b as f64
}

#[test]
fn temperature_dual_reaches_the_known_minimiser() {
    let (_rng, device) = seeded(11);
    let (m, b, epsilon) = (20usize, 6usize, 0.1f32);
    let q: Vec<Vec<f64>> = (0..m)
        .map(|i| {
            (0..b)
                .map(|j| {
                    (1.3 * i as f64 + 0.7 * j as f64).sin() * (1.0 + 0.3 * j as f64)
                        + 0.1 * j as f64
                })
                .collect()
        })
        .collect();
    // η* by bisection on g' (g is convex in η: g' increases from
    // ε − KL(argmax ‖ uniform) < 0 to ε > 0).
    let (mut lo, mut hi) = (1e-3f64, 1e3f64);
    assert!(
        dual_derivative(&q, lo, epsilon as f64) < 0.0
            && dual_derivative(&q, hi, epsilon as f64) > 0.0
    );
    for _ in 0..200 {
        let mid = (lo * hi).sqrt();
        if dual_derivative(&q, mid, epsilon as f64) < 0.0 {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    let eta_star = 0.5 * (lo + hi);

    // The agent's rule: Adam on the raw parameter of η = softplus(raw) +
    // 1e-8, here from η ≈ 1.31 with a decaying learning rate.
    let flat: Vec<f32> = q.iter().flatten().map(|&v| v as f32).collect();
    let qt = Tensor::<2>::from_data(burn::tensor::TensorData::new(flat, [m, b]), &device);
    let mut duals = Duals::new(1.0, 1.0, 1.0, 2, &device);
    let mut opt = AdamConfig::new().init();
    for step in 0..1500 {
        let lr = if step < 800 {
            2e-2
        } else if step < 1200 {
            2e-3
        } else {
            2e-4
        };
        let loss = temperature_dual(qt.clone(), duals.temperature(), epsilon);
        let grads = GradientsParams::from_grads(loss.backward(), &duals);
        duals = opt.step(lr, duals, grads);
    }
    let eta = vec1(duals.temperature())[0] as f64;
    eprintln!("η {eta} η* {eta_star}");
    assert!((eta - eta_star).abs() < 0.01 * eta_star, "η {eta} vs η* {eta_star}");
    // And the dual's value there is g's minimum (a coarse scan agrees).
    let g = |e: f64| {
        let t = Tensor::<1>::from_floats([e as f32], &device);
        vec1(temperature_dual(qt.clone(), t, epsilon))[0] as f64
    };
    for e in [0.5 * eta_star, 0.8 * eta_star, 1.25 * eta_star, 2.0 * eta_star] {
        assert!(g(e) > g(eta), "g({e}) = {} ≤ g(η) = {}", g(e), g(eta));
    }
}

#[test]
fn categorical_critic_regresses_to_n_step_targets() {
    let (_rng, device) = seeded(12);
    let f = features(&[-1.0, -1.0], &[1.0, 1.0]);
    let atoms = Atoms { v_min: -1.0, v_max: 2.0, count: 51 };
    let mut agent = Dmpo::new(small(atoms.clone()), f.clone(), &device).unwrap();
    let h = terminal_batch();
    let b = h.to_device(&f, &device);
    let first = agent.update(&b).critic_loss;
    for _ in 0..400 {
        agent.update(&b);
    }
    let last = agent.update(&b);
    assert!(
        last.critic_loss < 0.25 * first && last.critic_loss < std::f32::consts::LN_2 + 0.05,
        "critic loss {first} -> {}",
        last.critic_loss
    );
    assert!(
        last.temperature.is_finite()
            && last.policy_loss.is_finite()
            && last.kl_mean >= 0.0
            && last.kl_stddev >= 0.0,
        "{last:?}"
    );
    let q = vec1(mean_q(agent.critic.logits(b.obs.clone(), b.action.clone()), &atoms));
    for (i, (q, r)) in q.iter().zip(&h.reward).enumerate() {
        assert!((q - r).abs() < 0.05, "item {i}: Q {q} vs reward {r}");
    }
}

fn two_states() -> Vec<[f32; 5]> {
    (0..2).map(|s| s as f32 / 2.0).map(|x| [x, 1.0 - x, 0.3, -x, 0.5 * x]).collect()
}

/// Terminal windows at `states` (also their next states, where the policy
/// improves) × a 7×7 grid of actions, rewarded `q(a)`: a critic trained
/// on them learns `Q(s, a) = q(a)`.
fn grid_batch(states: &[[f32; 5]], q: impl Fn([f32; 2]) -> f32) -> HostBatch {
    let n = 7;
    let mut h = HostBatch::default();
    for st in states {
        for k in 0..n * n {
            let a = [
                -1.0 + 2.0 * (k / n) as f32 / (n - 1) as f32,
                -1.0 + 2.0 * (k % n) as f32 / (n - 1) as f32,
            ];
            h.obs.extend(st);
            h.next_obs.extend(st);
            h.action.extend(a);
            h.reward.push(q(a));
            h.discount.push(0.0);
            h.size += 1;
        }
    }
    h
}

/// The share of saturated means after `updates` updates on a critic that
/// rises to the upper bounds, `Q(s, a) = (a₀ + a₁)/2`.
fn saturation_at_the_bounds(pre_tanh_penalty: Option<f32>, updates: usize) -> f32 {
    let (_rng, device) = seeded(15);
    let f = features(&[-1.0, -1.0], &[1.0, 1.0]);
    let atoms = Atoms { v_min: -1.5, v_max: 1.5, count: 51 };
    let cfg = DmpoConfig {
        init_log_temperature: 0.0,
        epsilon_mean: 0.05,
        target_update_period: 10,
        pre_tanh_penalty,
        ..small(atoms)
    };
    let mut agent = Dmpo::new(cfg, f.clone(), &device).unwrap();
    let b = grid_batch(&two_states(), |a| 0.5 * (a[0] + a[1])).to_device(&f, &device);
    let mut last = 0.0;
    for _ in 0..updates {
        last = agent.update(&b).saturation;
    }
    last
}

#[test]
fn the_pre_tanh_penalty_keeps_the_means_out_of_saturation() {
    // The critic sees samples beyond the bounds clipped, so the best
    // samples lie past them and the weighted likelihood pulls tanh's input
    // on without limit; the penalty holds it where the two balance.
    let free = saturation_at_the_bounds(None, 1500);
    let held = saturation_at_the_bounds(Some(0.1), 1500);
    eprintln!("saturated means: {free} without the penalty, {held} with it");
    assert!(free > 0.9, "without the penalty: {free} saturated");
    assert!(held < 0.1, "with the penalty: {held} saturated");
    let refused = Dmpo::new(
        DmpoConfig { pre_tanh_penalty: Some(-1.0), ..DmpoConfig::default() },
        features(&[-1.0, -1.0], &[1.0, 1.0]),
        &seeded(16).1,
    );
    assert!(matches!(
        refused,
        Err(raed_learner::error::ConfigError::OutOfRange { name: "pre_tanh_penalty", .. })
    ));
}

#[test]
fn policy_mean_moves_to_the_optimum_of_a_learned_critic() {
    let (_rng, device) = seeded(13);
    let f = features(&[-1.0, -1.0], &[1.0, 1.0]);
    let atoms = Atoms { v_min: -3.0, v_max: 1.5, count: 51 };
    // A temperature near this Q's scale (Acme's initial η = 10 suits
    // returns of tens), a looser mean constraint and a short target
    // period, so that a few hundred updates can move the mean far.
    let cfg = DmpoConfig {
        init_log_temperature: 0.0,
        epsilon_mean: 0.01,
        target_update_period: 10,
        ..small(atoms)
    };
    let mut agent = Dmpo::new(cfg, f.clone(), &device).unwrap();
    // Q(s, a) = 1 − |a − a*|² everywhere (terminal windows) on a grid of
    // actions; the policy improves at the batch's next states.
    let best = [0.4f32, -0.3];
    let states = two_states();
    let b = grid_batch(&states, |a| 1.0 - (a[0] - best[0]).powi(2) - (a[1] - best[1]).powi(2))
        .to_device(&f, &device);
    let means = |agent: &Dmpo| -> Vec<f32> {
        let obs: Vec<f32> = states.iter().flatten().copied().collect();
        let (mean, _) = agent.distribution(Tensor::<2>::from_data(
            burn::tensor::TensorData::new(obs, [2, 5]),
            &device,
        ));
        mean.into_data().convert::<f32>().try_to_vec().unwrap()
    };
    let start = means(&agent);
    let mut kl_seen = false;
    for _ in 0..600 {
        let m = agent.update(&b);
        kl_seen |= m.kl_mean > 0.0;
    }
    let end = means(&agent);
    // The critic fits 1 − |a − a*|² from a grid of actions; the mean of
    // π maximises the critic's Gaussian-smoothed Q, whose optimum is a*
    // for a quadratic, so the mean should be near a*.
    let distance = |m: &[f32]| {
        m.chunks(2)
            .map(|a| ((a[0] - best[0]).powi(2) + (a[1] - best[1]).powi(2)).sqrt())
            .sum::<f32>()
            / 2.0
    };
    let (before, after) = (distance(&start), distance(&end));
    eprintln!("distance of the mean to a*: {before} -> {after} ({end:?})");
    assert!(
        after < 0.05 && after < 0.2 * before,
        "distance of the mean to a*: {before} -> {after}"
    );
    // Between target copies the online policy moves away from the target:
    // the decoupled mean KL is measured.
    assert!(kl_seen, "the mean KL was never positive");
}

#[test]
fn exported_policy_acts_like_the_learner() {
    let (_rng, device) = seeded(14);
    let f = features(&[-2.0, 0.0], &[0.0, 3.0]);
    let agent = Dmpo::new(small(Atoms::default()), f.clone(), &device).unwrap();
    let mut obs = Observation::default();
    obs.vector("position", &[0.3, -0.2, 0.9]);
    obs.vector("velocity", &[1.5, -0.7]);
    let spec = ActionSpec { minimum: vec![-2.0, 0.0], maximum: vec![0.0, 3.0] };
    let mut actor = raed_policy::MlpPolicy::decode(&agent.export_policy().encode())
        .unwrap()
        .bind(&obs, &spec, 0)
        .unwrap();
    let x = Tensor::<2>::from_floats([[0.3, -0.2, 0.9, 1.5, -0.7]], &device);
    let (mean, _) = agent.distribution(x);
    let u: Vec<f32> = mean.into_data().convert::<f32>().try_to_vec().unwrap();
    for explore in [false, true] {
        let mut a = [0.0f32; 2];
        actor.act(&obs, explore, &mut a);
        for i in 0..2 {
            let want = f.denormalize_action(i, u[i]);
            assert!((a[i] - want).abs() < 1e-5, "action {i}: actor {} learner {want}", a[i]);
        }
    }
}

#[test]
fn checkpoints_round_trip() {
    let (_rng, device) = seeded(15);
    let f = features(&[-1.0, -1.0], &[1.0, 1.0]);
    let cfg = DmpoConfig {
        target_update_period: 3,
        ..small(Atoms { v_min: -1.0, v_max: 2.0, count: 51 })
    };
    let mut agent = Dmpo::new(cfg.clone(), f.clone(), &device).unwrap();
    let mut h = terminal_batch();
    h.discount = vec![0.9; 8];
    let b = h.to_device(&f, &device);
    for _ in 0..5 {
        agent.update(&b);
    }
    let dir = tempfile::tempdir().unwrap();
    Agent::save(&agent, dir.path()).unwrap();
    let mut other = Dmpo::new(cfg, f.clone(), &device).unwrap();
    assert_ne!(other.export_policy().encode(), agent.export_policy().encode());
    Agent::load(&mut other, dir.path()).unwrap();
    assert_eq!(other.export_policy().encode(), agent.export_policy().encode());
    assert_eq!(Agent::updates(&other), 5);
    // With the same samples (the device reseeded before each), training
    // continues identically: targets, duals and optimiser states restored.
    for k in 0..3 {
        device.seed(100 + k);
        let m1 = agent.update(&b);
        device.seed(100 + k);
        let m2 = other.update(&b);
        assert_eq!(
            m1.critic_loss.to_bits(),
            m2.critic_loss.to_bits(),
            "{} vs {}",
            m1.critic_loss,
            m2.critic_loss
        );
        assert_eq!(
            m1.policy_loss.to_bits(),
            m2.policy_loss.to_bits(),
            "{} vs {}",
            m1.policy_loss,
            m2.policy_loss
        );
        assert_eq!(m1.temperature.to_bits(), m2.temperature.to_bits());
    }
    assert_eq!(other.export_policy().encode(), agent.export_policy().encode());
    // A D4PG checkpoint is refused; `make` builds DMPO from TOML.
    let d4pg = raed_learner::d4pg::D4pg::new(
        raed_learner::d4pg::D4pgConfig {
            policy_hidden: vec![8],
            critic_hidden: vec![8],
            ..Default::default()
        },
        f.clone(),
        &device,
    )
    .unwrap();
    let dir2 = tempfile::tempdir().unwrap();
    Agent::save(&d4pg, dir2.path()).unwrap();
    assert!(Agent::load(&mut other, dir2.path()).is_err());
    let made = raed_learner::factory::make(
        "dmpo",
        "num_samples = 4\nepsilon_mean = 0.01\n",
        f.clone(),
        &device,
    )
    .unwrap();
    assert_eq!(made.updates(), 0);
    assert!(raed_learner::factory::make("dmpo", "epsilon = -1.0", f, &device).is_err());
}
