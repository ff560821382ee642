//! The IMPALA pixel encoder and a pixel agent: the encoder's shapes; the
//! exported pixel policy (encoder + MLP, decoded and run by the actors'
//! plain-Rust code) acts as the learner does on the same frame and state;
//! a pixel critic regresses to known targets that only the image tells
//! apart (the gradient reaches the convolutions); checkpoints round-trip.

use burn::tensor::{Tensor, TensorData};
use raed_client::schema::{DType, Field, Schema};
use raed_learner::agent::Agent;
use raed_learner::data::{Features, HostBatch};
use raed_learner::encoder::{EncoderConfig, Impala};
use raed_learner::sac::{Sac, SacConfig};
use raed_policy::{ActionSpec, Observation};
use raed_policy::{MlpPolicy, Policy};

mod common;
use common::seeded;

/// `pixels: u8[H,W,3]` (and a 2-value state unless `pixels_only`), two
/// actions in [-1, 1].
fn pixel_features(h: usize, w: usize, pixels_only: bool) -> Features {
    let mut obs = vec![Field::new("pixels", DType::U8, &[h, w, 3])];
    if !pixels_only {
        obs.push(Field::new("velocity", DType::F32, &[2]));
    }
    let schema = Schema::new(obs, (DType::F32, &[2])).unwrap();
    Features::new(&schema, Some(("pixels", 1)), &[-1.0, -1.0], &[1.0, 1.0]).unwrap()
}

/// A frame `u8[H,W,3]` and its learner-side tensor `[1, 3, H, W] / 255`.
fn frame(h: usize, w: usize, seed: u32) -> Vec<u8> {
    (0..h * w * 3)
        .map(|k| {
            ((k as u32).wrapping_mul(2654435761).wrapping_add(seed.wrapping_mul(40503)) >> 13) as u8
        })
        .collect()
}

fn chw(frame: &[u8], h: usize, w: usize) -> Vec<f32> {
    let mut out = vec![0.0; 3 * h * w];
    for p in 0..h * w {
        for c in 0..3 {
            out[c * h * w + p] = f32::from(frame[3 * p + c]) / 255.0;
        }
    }
    out
}

fn small_encoder() -> EncoderConfig {
    EncoderConfig { channels: vec![4, 8], blocks: vec![1, 1], features: 16 }
}

#[test]
fn impala_encoder_shapes() {
    let (_g, device) = seeded(1);
    let e = Impala::new(&EncoderConfig::default(), [3, 64, 64], &device);
    assert_eq!(e.stages.len(), 3);
    assert_eq!(e.stages.iter().map(|s| s.blocks.len()).collect::<Vec<_>>(), [2, 2, 2]);
    assert_eq!(
        e.stages.iter().map(|s| s.conv.weight.val().dims()[0]).collect::<Vec<_>>(),
        [16, 32, 32]
    );
    // 64 → 32 → 16 → 8: 32·8·8 values into the linear layer.
    assert_eq!(e.linear.weight.val().dims(), [2048, 256]);
    let x = Tensor::<4>::zeros([2, 3, 64, 64], &device);
    assert_eq!(e.forward(x).dims(), [2, 256]);
    // Odd sizes round up at each pool: 21 → 11 → 6.
    let e = Impala::new(&small_encoder(), [3, 21, 30], &device);
    assert_eq!(e.linear.weight.val().dims(), [8 * 6 * 8, 16]);
}

#[test]
fn exported_pixel_policy_acts_like_the_learner() {
    let (_g, device) = seeded(2);
    let (h, w) = (21, 30);
    for pixels_only in [false, true] {
        let f = pixel_features(h, w, pixels_only);
        let cfg = SacConfig {
            policy_hidden: vec![32],
            critic_hidden: vec![32],
            encoder: small_encoder(),
            ..SacConfig::default()
        };
        let sac = Sac::new(cfg, f.clone(), &device).unwrap();
        let blob = sac.export_policy().encode();
        let spec = ActionSpec { minimum: vec![-1.0; 2], maximum: vec![1.0; 2] };
        for k in 0..3u32 {
            let img = frame(h, w, k);
            let mut obs = Observation::default();
            if !pixels_only {
                obs.vector("velocity", &[0.4 * f64::from(k) - 0.3, 1.2]);
            }
            obs.pixels = Some(img.clone());
            let mut actor = MlpPolicy::decode(&blob).unwrap().bind(&obs, &spec, 0).unwrap();
            let mut a = [0.0f32; 2];
            actor.act(&obs, false, &mut a);
            // The learner: torso (encoder features, then the state), the
            // policy network, tanh of the mean head.
            let px =
                Tensor::<4>::from_data(TensorData::new(chw(&img, h, w), [1, 3, h, w]), &device);
            let state: Vec<f32> =
                if pixels_only { vec![] } else { vec![0.4 * k as f32 - 0.3, 1.2] };
            let n = state.len();
            let st = Tensor::<2>::from_data(TensorData::new(state, [1, n]), &device);
            let feats = sac.critics.features(st, Some(px));
            let out: Vec<f32> =
                sac.policy.forward(feats).into_data().convert::<f32>().try_to_vec().unwrap();
            for i in 0..2 {
                assert!(
                    (a[i] - out[i].tanh()).abs() < 1e-4,
                    "frame {k} action {i}: actor {} learner {}",
                    a[i],
                    out[i].tanh()
                );
            }
        }
        // Without frames, or with frames of another size, the policy refuses.
        let mut obs = Observation::default();
        obs.vector("velocity", &[0.0, 0.0]);
        assert!(MlpPolicy::decode(&blob).unwrap().bind(&obs, &spec, 0).is_err());
        obs.pixels = Some(frame(h, w + 1, 0));
        assert!(MlpPolicy::decode(&blob).unwrap().bind(&obs, &spec, 0).is_err());
    }
}

/// 8 frames of distinct colours, no state, terminal N-step windows: each
/// item's target is its return, which only its frame tells apart.
fn colour_batch(h: usize, w: usize) -> HostBatch {
    let b = 8;
    let mut hb = HostBatch { size: b, ..Default::default() };
    for i in 0..b {
        let mut img = vec![0u8; h * w * 3];
        for (p, px) in img.chunks_exact_mut(3).enumerate() {
            px[0] = (30 * i) as u8;
            px[1] = if (p / w + i) % 2 == 0 { 200 } else { 10 };
            px[2] = (255 - 30 * i) as u8;
        }
        hb.pixels.extend(chw(&img, h, w));
        hb.next_pixels.extend(chw(&img, h, w));
        hb.action.extend([0.1, -0.1]);
        hb.reward.push(i as f32 / 4.0 - 1.0);
        hb.discount.push(0.0);
    }
    hb
}

#[test]
fn pixel_critics_regress_through_the_encoder() {
    let (_g, device) = seeded(3);
    let (h, w) = (12, 12);
    let f = pixel_features(h, w, true);
    let cfg = SacConfig {
        policy_hidden: vec![32],
        critic_hidden: vec![32],
        critic_lr: 1e-3,
        encoder: small_encoder(),
        ..SacConfig::default()
    };
    let mut sac = Sac::new(cfg, f.clone(), &device).unwrap();
    let hb = colour_batch(h, w);
    let b = hb.to_device(&f, &device);
    let conv_before: Vec<f32> = sac.critics.torso.encoder.as_ref().unwrap().stages[0]
        .conv
        .weight
        .val()
        .into_data()
        .convert::<f32>()
        .try_to_vec()
        .unwrap();
    let first = sac.update(&b).critic_loss;
    for _ in 0..300 {
        sac.update(&b);
    }
    let last = sac.update(&b).critic_loss;
    assert!(last < 0.02 * first, "critic loss {first} -> {last}");
    let feats = sac.critics.features(b.obs.clone(), b.pixels.clone());
    let (q1, _) = sac.critics.forward(feats, b.action.clone());
    let q1: Vec<f32> = q1.into_data().convert::<f32>().try_to_vec().unwrap();
    for (i, (q, r)) in q1.iter().zip(&hb.reward).take(8).enumerate() {
        assert!((q - r).abs() < 0.1, "item {i}: {q} vs {r}");
    }
    let conv_after: Vec<f32> = sac.critics.torso.encoder.as_ref().unwrap().stages[0]
        .conv
        .weight
        .val()
        .into_data()
        .convert::<f32>()
        .try_to_vec()
        .unwrap();
    assert!(
        conv_before.iter().zip(&conv_after).any(|(a, b)| a != b),
        "the first convolution never moved"
    );

    // Checkpoints carry the encoder.
    let dir = tempfile::tempdir().unwrap();
    Agent::save(&sac, dir.path()).unwrap();
    let cfg = SacConfig {
        policy_hidden: vec![32],
        critic_hidden: vec![32],
        critic_lr: 1e-3,
        encoder: small_encoder(),
        ..SacConfig::default()
    };
    let mut other = Sac::new(cfg, f, &device).unwrap();
    assert_ne!(other.export_policy().encode(), sac.export_policy().encode());
    Agent::load(&mut other, dir.path()).unwrap();
    assert_eq!(other.export_policy().encode(), sac.export_policy().encode());
}

/// Every agent trains from frames and states: a few updates move its
/// encoder, the exported policy acts as the agent's own
/// `deterministic_action` on the same frame and state, checkpoints carry it.
#[test]
fn every_agent_trains_and_exports_a_pixel_policy() {
    let (_g, device) = seeded(4);
    let (h, w) = (12, 16);
    let f = pixel_features(h, w, false);
    let enc = "[encoder]\nchannels = [4, 8]\nblocks = [1, 1]\nfeatures = 16\n";
    let critic = "policy_hidden = [32]\ncritic_hidden = [32]\n";
    let mut hb = colour_batch(h, w);
    hb.obs = (0..16).map(|k| k as f32 / 16.0 - 0.5).collect();
    hb.next_obs = hb.obs.iter().map(|x| -x).collect();
    hb.discount = vec![0.9; 8];
    let b = hb.to_device(&f, &device);
    let spec = ActionSpec { minimum: vec![-1.0; 2], maximum: vec![1.0; 2] };
    for algo in raed_learner::factory::ALGORITHMS {
        let config = if *algo == "bc" {
            format!("policy_hidden = [32]\n{enc}")
        } else {
            format!("{critic}{enc}")
        };
        let mut agent = raed_learner::factory::make(algo, &config, f.clone(), &device).unwrap();
        let before = agent.export_policy();
        for _ in 0..3 {
            let m = agent.update(&b);
            assert!(
                m.as_object().unwrap().values().all(|v| v.as_f64().is_some_and(f64::is_finite)),
                "{algo}: {m}"
            );
        }
        let after = agent.export_policy();
        let (e0, e1) = (before.encoder().unwrap().params(), after.encoder().unwrap().params());
        assert!(e0.iter().zip(e1).any(|(a, b)| a != b), "{algo}: the encoder did not train");

        let blob = after.encode();
        let img = frame(h, w, 7);
        let mut obs = Observation::default();
        obs.vector("velocity", &[0.25, -0.5]);
        obs.pixels = Some(img.clone());
        let mut actor = MlpPolicy::decode(&blob).unwrap().bind(&obs, &spec, 0).unwrap();
        let mut a = [0.0f32; 2];
        actor.act(&obs, false, &mut a);
        let px = Tensor::<4>::from_data(TensorData::new(chw(&img, h, w), [1, 3, h, w]), &device);
        let st = Tensor::<2>::from_data(TensorData::new(vec![0.25f32, -0.5], [1, 2]), &device);
        let want: Vec<f32> = agent
            .deterministic_action(st, Some(px))
            .into_data()
            .convert::<f32>()
            .try_to_vec()
            .unwrap();
        for i in 0..2 {
            assert!(
                (a[i] - want[i]).abs() < 1e-4,
                "{algo} action {i}: actor {} learner {}",
                a[i],
                want[i]
            );
        }

        let dir = tempfile::tempdir().unwrap();
        agent.save(dir.path()).unwrap();
        let mut other = raed_learner::factory::make(algo, &config, f.clone(), &device).unwrap();
        other.load(dir.path()).unwrap();
        assert_eq!(other.export_policy().encode(), blob, "{algo}: checkpoint round trip");
    }
}
