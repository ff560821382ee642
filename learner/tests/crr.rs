//! CRR and behaviour cloning on fixed inputs: CRR's weights and the
//! mixture's log-density against hand computations, the categorical critic
//! regresses to known N-step targets, BC recovers a deterministic map, the
//! exported policy is the learner's, checkpoints round-trip.

use burn::tensor::{Device, Tensor, TensorData};
use raed_learner::agent::Agent;
use raed_learner::bc::{Bc, BcConfig};
use raed_learner::crr::{weights, Crr, CrrConfig, CrrVariant};
use raed_learner::data::HostBatch;
use raed_learner::dist::{mean_q, Atoms};
use raed_learner::mixture::{Mixture, MIN_SCALE};
use raed_policy::Policy;
use raed_policy::{ActionSpec, Observation};

mod common;
use common::{features, seeded, terminal_batch};

fn small(atoms: Atoms) -> CrrConfig {
    CrrConfig {
        policy_hidden: vec![32, 32],
        critic_hidden: vec![64, 64],
        policy_lr: 1e-3,
        critic_lr: 1e-3,
        atoms,
        ..CrrConfig::default()
    }
}

fn small_bc(k: usize) -> BcConfig {
    BcConfig {
        policy_hidden: vec![32, 32],
        policy_lr: 1e-3,
        mixture_components: k,
        ..BcConfig::default()
    }
}

fn host(t: Tensor<2>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_to_vec().unwrap()
}

#[test]
fn crr_weights_match_a_hand_computation() {
    // Four states, m = 4 sampled actions each: advantages 0, 0.5, 4, −1.
    let q = [1.0f32, 0.5, 3.0, -2.0];
    let qs = vec![
        vec![0.0, 2.0, 1.0, 1.0],
        vec![0.0; 4],
        vec![-1.0, -1.0, 0.0, -2.0],
        vec![0.0, -1.0, -2.0, -1.0],
    ];
    let close = |got: Vec<f32>, want: [f64; 4], what: &str| {
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            assert!((*g as f64 - w).abs() < 1e-5 * w.abs().max(1.0), "{what} {i}: {g} vs {w}");
        }
    };
    // Binary: 1[A > 0], so A = 0 gets weight 0.
    close(weights(&q, &qs, CrrVariant::Binary, 1.0), [0.0, 1.0, 1.0, 0.0], "binary");
    // Exp, β = 1: e^4 ≈ 54.6 is clipped to 20.
    close(
        weights(&q, &qs, CrrVariant::Exp, 1.0),
        [1.0, 0.5f64.exp(), 20.0, (-1.0f64).exp()],
        "exp β=1",
    );
    // Exp, β = 2: e^2 ≈ 7.39 is under the clip.
    close(
        weights(&q, &qs, CrrVariant::Exp, 2.0),
        [1.0, 0.25f64.exp(), 2.0f64.exp(), (-0.5f64).exp()],
        "exp β=2",
    );
    // β doesn't matter to binary.
    close(weights(&q, &qs, CrrVariant::Binary, 0.1), [0.0, 1.0, 1.0, 0.0], "binary β=0.1");
}

#[test]
fn mixture_log_prob_matches_a_direct_computation() {
    let device = Device::flex();
    let (k, a) = (3usize, 2usize);
    // Raw outputs: logits [3], mean pre-tanh [3×2], scale pre-softplus [3×2].
    let raw: Vec<f32> =
        vec![0.3, -1.2, 0.8, 0.5, -0.4, 1.1, 0.0, -0.9, 0.2, -0.5, 0.1, -2.0, 0.7, 0.3, -1.0];
    let actions: [[f32; 2]; 3] = [[0.2, -0.1], [0.9, 0.95], [-0.7, 0.4]];
    let rows: Vec<f32> = (0..3).flat_map(|_| raw.clone()).collect();
    let out = Tensor::<2>::from_data(TensorData::new(rows, [3, raw.len()]), &device);
    let act = Tensor::<2>::from_data(
        TensorData::new(actions.iter().flatten().copied().collect::<Vec<f32>>(), [3, 2]),
        &device,
    );
    let mix = Mixture::from_output(out, k, a);
    let got: Vec<f32> = mix.log_prob(act).into_data().convert::<f32>().try_to_vec().unwrap();
    let r: Vec<f64> = raw.iter().map(|&x| x as f64).collect();
    let softplus = |x: f64| (1.0 + x.exp()).ln();
    let lse = |v: &[f64]| {
        let m = v.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        m + v.iter().map(|x| (x - m).exp()).sum::<f64>().ln()
    };
    let log_w: Vec<f64> = {
        let z = lse(&r[..k]);
        r[..k].iter().map(|l| l - z).collect()
    };
    for (row, x) in actions.iter().enumerate() {
        let terms: Vec<f64> = (0..k)
            .map(|c| {
                let mut t = log_w[c];
                for d in 0..a {
                    let mu = r[k + c * a + d].tanh();
                    let sigma = softplus(r[k + k * a + c * a + d]) + MIN_SCALE as f64;
                    let z = (x[d] as f64 - mu) / sigma;
                    t += -0.5 * z * z - sigma.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln();
                }
                t
            })
            .collect();
        let want = lse(&terms);
        assert!((got[row] as f64 - want).abs() < 1e-4, "row {row}: {} vs {want}", got[row]);
    }
    // Component means are the tanh of their rows.
    let m1 = host(mix.component_mean(1));
    assert!(
        (m1[0] as f64 - r[k + a].tanh()).abs() < 1e-6
            && (m1[1] as f64 - r[k + a + 1].tanh()).abs() < 1e-6
    );
}

#[test]
fn crr_critic_regresses_to_n_step_targets() {
    let (_rng, device) = seeded(11);
    let f = features(&[-1.0, -1.0], &[1.0, 1.0]);
    let atoms = Atoms { v_min: -1.0, v_max: 2.0, count: 51 };
    let mut agent = Crr::new(small(atoms.clone()), f.clone(), &device).unwrap();
    let h = terminal_batch();
    let b = h.to_device(&f, &device);
    let (first, _) = agent.critic_step(&b);
    for _ in 0..400 {
        agent.critic_step(&b);
    }
    let (last, _) = agent.critic_step(&b);
    assert!(
        last < 0.25 * first && last < std::f32::consts::LN_2 + 0.05,
        "critic loss {first} -> {last}"
    );
    let q: Vec<f32> = mean_q(agent.critic.logits(b.obs.clone(), b.action.clone()), &atoms)
        .into_data()
        .convert::<f32>()
        .try_to_vec()
        .unwrap();
    for (i, (q, r)) in q.iter().zip(&h.reward).enumerate() {
        assert!((q - r).abs() < 0.05, "item {i}: Q {q} vs reward {r}");
    }
}

/// 16 states with actions `a = g(s)`.
fn deterministic_map() -> (HostBatch, Vec<[f32; 2]>) {
    let mut h = HostBatch::default();
    let mut g = Vec::new();
    for i in 0..16 {
        let x = i as f32 / 15.0;
        let s = [x, 1.0 - x, (3.0 * x).sin(), 0.5 * x * x, -0.3];
        let a = [0.8 * (2.0 * x - 1.0), 0.5 * (4.0 * x).cos()];
        h.obs.extend(s);
        h.next_obs.extend(s);
        h.action.extend(a);
        h.reward.push(0.0);
        h.discount.push(0.0);
        h.size += 1;
        g.push(a);
    }
    (h, g)
}

#[test]
fn bc_recovers_a_deterministic_map() {
    let (_rng, device) = seeded(12);
    let f = features(&[-1.0, -1.0], &[1.0, 1.0]);
    let (h, g) = deterministic_map();
    let b = h.to_device(&f, &device);
    let mut agent = Bc::new(small_bc(1), f.clone(), &device).unwrap();
    let first = agent.update(&b).policy_loss;
    let mut last = first;
    for _ in 0..5000 {
        last = agent.update(&b).policy_loss;
    }
    let mean = host(agent.act(b.obs.clone()));
    let worst = mean
        .chunks(2)
        .zip(&g)
        .map(|(m, g)| (m[0] - g[0]).abs().max((m[1] - g[1]).abs()))
        .fold(0.0f32, f32::max);
    eprintln!("BC: loss {first} -> {last}, worst error {worst}");
    assert!(last < first, "loss {first} -> {last}");
    assert!(worst < 0.1, "component 0's mean is {worst} from g(s)");
}

#[test]
fn exported_policy_acts_like_the_learner() {
    let (_rng, device) = seeded(13);
    // Asymmetric bounds: the actors' tanh head must undo data.rs's
    // normalisation.
    let f = features(&[-2.0, 0.0], &[0.0, 3.0]);
    let mut obs = Observation::default();
    obs.vector("position", &[0.3, -0.2, 0.9]);
    obs.vector("velocity", &[1.5, -0.7]);
    let spec = ActionSpec { minimum: vec![-2.0, 0.0], maximum: vec![0.0, 3.0] };
    let x = Tensor::<2>::from_floats([[0.3, -0.2, 0.9, 1.5, -0.7]], &device);
    let check = |policy: raed_policy::MlpPolicy, u: Vec<f32>, what: &str| {
        let mut actor =
            raed_policy::MlpPolicy::decode(&policy.encode()).unwrap().bind(&obs, &spec, 0).unwrap();
        let mut a = [0.0f32; 2];
        actor.act(&obs, false, &mut a);
        for i in 0..2 {
            let want = f.denormalize_action(i, u[i]);
            assert!((a[i] - want).abs() < 1e-5, "{what} action {i}: actor {} learner {want}", a[i]);
        }
    };
    // Evaluation: the mean of the most likely component.
    let crr = Crr::new(
        CrrConfig { mixture_components: 1, ..small(Atoms::default()) },
        f.clone(),
        &device,
    )
    .unwrap();
    check(crr.export_policy(), host(crr.act(x.clone())), "crr K=1");
    let bc = Bc::new(small_bc(1), f.clone(), &device).unwrap();
    check(bc.export_policy(), host(bc.act(x.clone())), "bc K=1");
    let crr = Crr::new(small(Atoms::default()), f.clone(), &device).unwrap();
    let mix = crr.distribution(x.clone());
    let logits = host(mix.logits.clone());
    let top = (0..5).max_by(|&i, &j| logits[i].total_cmp(&logits[j])).unwrap();
    assert_eq!(
        host(crr.act(x.clone())),
        host(mix.component_mean(top)),
        "the mode is the top component's mean"
    );
    check(crr.export_policy(), host(crr.act(x.clone())), "crr K=5");

    // Exploration samples the mixture (its distribution is tested in the
    // actors' policy tests): actions in bounds that vary.
    let mut actor = raed_policy::MlpPolicy::decode(&crr.export_policy().encode())
        .unwrap()
        .bind(&obs, &spec, 7)
        .unwrap();
    let mut seen = Vec::new();
    for _ in 0..100 {
        let mut a = [0.0f32; 2];
        actor.act(&obs, true, &mut a);
        assert!(a[0] >= -2.0 && a[0] <= 0.0 && a[1] >= 0.0 && a[1] <= 3.0, "out of bounds: {a:?}");
        seen.push(a);
    }
    assert!(seen.iter().any(|a| a != &seen[0]), "exploration samples");
}

#[test]
fn crr_checkpoints_round_trip() {
    let (_rng, device) = seeded(14);
    let f = features(&[-1.0, -1.0], &[1.0, 1.0]);
    let cfg = CrrConfig {
        target_update_period: 3,
        ..small(Atoms { v_min: -1.0, v_max: 2.0, count: 51 })
    };
    let mut agent = Crr::new(cfg.clone(), f.clone(), &device).unwrap();
    let mut h = terminal_batch();
    h.discount = vec![0.9; 8];
    h.next_obs = h.obs.iter().map(|x| 0.5 * x).collect();
    let b = h.to_device(&f, &device);
    for _ in 0..5 {
        agent.update(&b);
    }
    let dir = tempfile::tempdir().unwrap();
    Agent::save(&agent, dir.path()).unwrap();
    let mut other = Crr::new(cfg.clone(), f.clone(), &device).unwrap();
    assert_ne!(other.export_policy().encode(), agent.export_policy().encode());
    Agent::load(&mut other, dir.path()).unwrap();
    assert_eq!(other.export_policy().encode(), agent.export_policy().encode());
    assert_eq!(Agent::updates(&other), 5);
    // Training continues identically (targets, optimiser state) given the
    // same draws.
    for s in 0..3 {
        device.seed(100 + s);
        let m1 = agent.update(&b);
        device.seed(100 + s);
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
        assert_eq!(m1.weight.to_bits(), m2.weight.to_bits());
    }
    assert_eq!(other.export_policy().encode(), agent.export_policy().encode());
    // Another algorithm's checkpoint is refused.
    let mut bc = Bc::new(small_bc(5), f.clone(), &device).unwrap();
    assert!(Agent::load(&mut bc, dir.path()).is_err());
}

#[test]
fn bc_checkpoints_round_trip() {
    let (_rng, device) = seeded(15);
    let f = features(&[-1.0, -1.0], &[1.0, 1.0]);
    let (h, _) = deterministic_map();
    let b = h.to_device(&f, &device);
    let mut agent = Bc::new(small_bc(5), f.clone(), &device).unwrap();
    for _ in 0..4 {
        agent.update(&b);
    }
    let dir = tempfile::tempdir().unwrap();
    Agent::save(&agent, dir.path()).unwrap();
    let mut other = Bc::new(small_bc(5), f.clone(), &device).unwrap();
    Agent::load(&mut other, dir.path()).unwrap();
    assert_eq!(other.export_policy().encode(), agent.export_policy().encode());
    assert_eq!(Agent::updates(&other), 4);
    for _ in 0..3 {
        assert_eq!(agent.update(&b).policy_loss.to_bits(), other.update(&b).policy_loss.to_bits());
    }
    assert_eq!(other.export_policy().encode(), agent.export_policy().encode());
}

#[test]
fn make_builds_crr_and_bc_from_toml() {
    let (_rng, device) = seeded(16);
    let f = features(&[-1.0, -1.0], &[1.0, 1.0]);
    let made = raed_learner::factory::make(
        "crr",
        "policy_hidden = [16]\ncritic_hidden = [16]\nvariant = \"binary\"\nm = \
            2\nmixture_components = 1\n[atoms]\nv_min = 0.0\nv_max = 1.0\ncount = 11\n",
        f.clone(),
        &device,
    )
    .unwrap();
    assert_eq!(made.updates(), 0);
    assert!(raed_learner::factory::make("crr", "variant = \"soft\"", f.clone(), &device).is_err());
    assert!(raed_learner::factory::make("crr", "bogus = 1", f.clone(), &device).is_err());
    assert!(
        raed_learner::factory::make("crr", "mixture_components = 0", f.clone(), &device).is_err()
    );
    let mut bc = raed_learner::factory::make(
        "bc",
        "policy_hidden = [16]\nmixture_components = 2\n",
        f.clone(),
        &device,
    )
    .unwrap();
    let b = terminal_batch().to_device(&f, &device);
    assert!(bc.update(&b)["policy_loss"].as_f64().unwrap().is_finite());
    assert!(raed_learner::factory::make("bc", "critic_hidden = [16]", f, &device).is_err());
    assert_eq!(CrrConfig::rl_unplugged().critic_hidden, vec![512, 512, 256]);
}

#[test]
fn the_rl_unplugged_preset_sets_the_papers_sizes_unless_the_config_does() {
    use raed_learner::factory::with_preset;
    let text = with_preset("crr", "rl-unplugged", "").unwrap();
    let cfg: CrrConfig = toml::from_str(&text).unwrap();
    assert_eq!(cfg, CrrConfig::rl_unplugged());
    // What the config sets wins; other settings pass through.
    let text =
        with_preset("d4pg", "rl-unplugged", "critic_hidden = [64]\npolicy_lr = 3e-4\n").unwrap();
    let cfg: raed_learner::d4pg::D4pgConfig = toml::from_str(&text).unwrap();
    assert_eq!(
        (cfg.policy_hidden, cfg.critic_hidden, cfg.policy_lr),
        (vec![256, 256, 128], vec![64], 3e-4)
    );
    // BC has no critic: the preset gives it the policy only, and it builds.
    let device = raed_learner::cpu_device(1, 0);
    let f = features(&[-1.0, -1.0], &[1.0, 1.0]);
    for algo in raed_learner::factory::ALGORITHMS {
        let text = with_preset(algo, "rl-unplugged", "").unwrap();
        assert!(
            raed_learner::factory::make(algo, &text, f.clone(), &device).is_ok(),
            "{algo}: {text}"
        );
    }
    assert!(with_preset("sac", "huge", "").is_err());
    assert!(with_preset("sac", "rl-unplugged", "policy_hidden = [").is_err());
}

#[test]
fn crr_filters_out_the_worse_action_where_bc_averages() {
    // Every state has two logged actions: (0.5, 0.5) with return 1 and
    // (−0.5, −0.5) with return 0 (terminal windows). BC's Gaussian sits
    // between them; CRR's weights keep the better one.
    let f = features(&[-1.0, -1.0], &[1.0, 1.0]);
    let mut h = HostBatch::default();
    for i in 0..8 {
        let x = i as f32 / 8.0;
        for (a, r) in [(0.5f32, 1.0f32), (-0.5, 0.0)] {
            h.obs.extend([x, -x, 0.5 * x, 1.0 - x, 0.2]);
            h.next_obs.extend([0.0; 5]);
            h.action.extend([a, a]);
            h.reward.push(r);
            h.discount.push(0.0);
            h.size += 1;
        }
    }
    let states: Vec<f32> = h.obs.chunks(5).step_by(2).flatten().copied().collect();
    for variant in [CrrVariant::Binary, CrrVariant::Exp] {
        let (_rng, device) = seeded(17);
        let b = h.to_device(&f, &device);
        let s = Tensor::<2>::from_data(TensorData::new(states.clone(), [8, 5]), &device);
        let cfg = CrrConfig {
            variant,
            beta: 0.1,
            mixture_components: 1,
            ..small(Atoms { v_min: -0.5, v_max: 1.5, count: 21 })
        };
        let mut crr = Crr::new(cfg, f.clone(), &device).unwrap();
        for _ in 0..300 {
            crr.critic_step(&b);
        }
        for _ in 0..1500 {
            crr.update(&b);
        }
        let mut bc = Bc::new(small_bc(1), f.clone(), &device).unwrap();
        for _ in 0..1500 {
            bc.update(&b);
        }
        let (c, m) = (host(crr.act(s.clone())), host(bc.act(s)));
        eprintln!("{variant:?}: CRR means {c:?}\nBC means {m:?}");
        // On the better action's side (the critic's extrapolation past the
        // logged actions lets the means drift beyond 0.5 once the weights
        // of both actions vanish).
        assert!(
            c.iter().all(|&u| u > 0.35 && u < 0.9),
            "{variant:?}: CRR's means {c:?} are not near the better action 0.5"
        );
        assert!(
            m.iter().all(|&u| u.abs() < 0.3),
            "BC's means {m:?} are not between the two actions"
        );
    }
}
