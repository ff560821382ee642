//! Tests of the selectors: prioritized draws against p^α / Σ p^α, IS
//! weights by hand, updates by key, stale keys, FIFO/LIFO order across the
//! ring's wrap-around, exact quotas under every selector pair, and
//! reproducibility with priority updates.

use crate::archive::EpisodeEnd;
use crate::batch::{BatchBuf, ItemSpec};
use crate::mix::Schedule;
use crate::priority::{Selector, Selectors};
use crate::ring::{RingReader, RingWriter};
use crate::sampler::{SampleError, Sampler, SamplerConfig};
use crate::testing::{episode, make_archive, offline_set, small_schema};

fn per(alpha: f32, beta: f32) -> Selector {
    Selector::Prioritized { alpha, beta, beta_final: None, beta_batches: 0 }
}

fn config(batch: usize, schedule: Schedule, selectors: Selectors, seed: u64) -> SamplerConfig {
    SamplerConfig { batch_size: batch, item: ItemSpec::nstep(1, 0.9), schedule, seed, selectors }
}

/// (sources, keys) of a batch.
fn keys_of(b: &crate::batch::Batch<'_>) -> (Vec<i32>, Vec<i64>) {
    (b.array::<i32>("source").unwrap().0.to_vec(), b.array::<i64>("key").unwrap().0.to_vec())
}

/// Pearson's chi-square of `counts` against probabilities `p`.
fn chi_square(counts: &[u64], p: &[f64]) -> f64 {
    let n: u64 = counts.iter().sum();
    counts.iter().zip(p).map(|(&c, &p)| (c as f64 - n as f64 * p).powi(2) / (n as f64 * p)).sum()
}

/// p(t) of the frequency test.
fn prio(t: i64) -> f32 {
    1.0 + 0.75 * (t % 5) as f32
}

#[test]
fn prioritized_frequencies_follow_p_to_the_alpha() {
    let dir = tempfile::tempdir().unwrap();
    // One episode of 41 steps: 40 one-step items, keys 0..40.
    let a = make_archive(dir.path(), "a", 0, &[(41, EpisodeEnd::Terminal)]);
    let alpha = 0.7;
    let sel = Selectors { offline: per(alpha, 0.4), online: Selector::Uniform };
    let mut s = Sampler::new(
        config(200, Schedule::OfflineOnly, sel, 5),
        &small_schema(),
        Some(offline_set(&[a])),
        None,
    )
    .unwrap();
    let keys: Vec<i64> = (0..40).collect();
    let prios: Vec<f32> = keys.iter().map(|&t| prio(t)).collect();
    assert_eq!(s.update_priorities(&[1; 40], &keys, &prios), 40);
    let mut buf = BatchBuf::for_layout(s.layout());
    let mut counts = vec![0u64; 40];
    for _ in 0..250 {
        let b = s.sample(&mut buf).unwrap();
        let (src, k) = keys_of(&b);
        assert!(src.iter().all(|&x| x == 1));
        k.iter().for_each(|&t| counts[t as usize] += 1);
    }
    let expected = |a: f64| -> Vec<f64> {
        let w: Vec<f64> = prios.iter().map(|&p| f64::from(p).powf(a)).collect();
        let z: f64 = w.iter().sum();
        w.iter().map(|x| x / z).collect()
    };
    // 39 degrees of freedom: P(chi2 > 72.05) = 0.001.
    let right = chi_square(&counts, &expected(f64::from(alpha)));
    assert!(right < 72.05, "chi2 {right} at the true alpha");
    for wrong in [0.5, 0.9, 1.0] {
        let c = chi_square(&counts, &expected(wrong));
        assert!(c > 150.0, "chi2 {c} at alpha {wrong} should reject it");
    }
    assert_eq!(s.priority_stats().updates, 40);
}

#[test]
fn importance_weights_match_a_hand_computation() {
    let dir = tempfile::tempdir().unwrap();
    // Five steps: items t = 0..4 with priorities 1, 2, 3, 4.
    let a = make_archive(dir.path(), "a", 0, &[(5, EpisodeEnd::Truncated)]);
    let sel = Selectors {
        offline: Selector::Prioritized {
            alpha: 1.0,
            beta: 0.5,
            beta_final: Some(1.0),
            beta_batches: 10,
        },
        online: Selector::Uniform,
    };
    let mut s = Sampler::new(
        config(8, Schedule::OfflineOnly, sel, 1),
        &small_schema(),
        Some(offline_set(&[a])),
        None,
    )
    .unwrap();
    s.update_priorities(&[1; 4], &[0, 1, 2, 3], &[1.0, 2.0, 3.0, 4.0]);
    let mut buf = BatchBuf::for_layout(s.layout());
    for index in 0..15u64 {
        let b = s.sample(&mut buf).unwrap();
        let (_, k) = keys_of(&b);
        let (w, _) = b.array::<f32>("weight").unwrap();
        let (p, _) = b.array::<f32>("prob").unwrap();
        let beta = 0.5 + 0.5 * (index as f64 / 10.0).min(1.0);
        let raw: Vec<f64> = k.iter().map(|&t| (4.0 * (t + 1) as f64 / 10.0).powf(-beta)).collect();
        let max = raw.iter().copied().fold(0.0, f64::max);
        for i in 0..8 {
            assert!(
                (f64::from(p[i]) - (k[i] + 1) as f64 / 10.0).abs() < 1e-6,
                "prob of key {}: {}",
                k[i],
                p[i]
            );
            assert!(
                (f64::from(w[i]) - raw[i] / max).abs() < 1e-5,
                "batch {index} item {i}: weight {} vs {}",
                w[i],
                raw[i] / max
            );
        }
        assert!(w.contains(&1.0));
    }
    // Uniform streams carry no weights.
    let plain = Sampler::new(
        config(8, Schedule::OfflineOnly, Selectors::uniform(), 1),
        &small_schema(),
        Some(offline_set(&[make_archive(dir.path(), "b", 9, &[(5, EpisodeEnd::Truncated)])])),
        None,
    )
    .unwrap();
    assert!(plain.layout().array("weight").is_none());
}

#[test]
fn ring_updates_change_frequencies_and_stale_keys_are_dropped() {
    let schema = small_schema();
    let shm = tempfile::tempdir_in("/dev/shm").unwrap();
    let mut w = RingWriter::create(&shm.path().join("ring"), &schema, 64).unwrap();
    // Eleven steps: ten one-step items, keys 0..10.
    w.append(1, &episode(&schema, 1, 11, EpisodeEnd::Truncated).as_steps()).unwrap();
    let sel = Selectors { offline: Selector::Uniform, online: per(1.0, 0.4) };
    let mut s = Sampler::new(
        config(100, Schedule::OnlineOnly, sel, 3),
        &schema,
        None,
        Some(RingReader::open(w.path()).unwrap()),
    )
    .unwrap();
    let mut buf = BatchBuf::for_layout(s.layout());
    s.sample(&mut buf).unwrap();
    // Key 3 to priority 9: with alpha 1, P(3) = 9 / (9 + 9 * 1).
    assert_eq!(s.update_priorities(&[0], &[3], &[9.0]), 1);
    let (mut hits, mut n) = (0u64, 0u64);
    for _ in 0..200 {
        let b = s.sample(&mut buf).unwrap();
        let (src, k) = keys_of(&b);
        assert!(src.iter().all(|&x| x == 0) && k.iter().all(|&t| (0..10).contains(&t)));
        let (p, _) = b.array::<f32>("prob").unwrap();
        for (&t, &pr) in k.iter().zip(p) {
            assert!((pr - if t == 3 { 0.5 } else { 0.5 / 9.0 }).abs() < 1e-6);
        }
        hits += k.iter().filter(|&&t| t == 3).count() as u64;
        n += 100;
    }
    let share = hits as f64 / n as f64;
    assert!((share - 0.5).abs() < 4.0 * (0.25 / n as f64).sqrt(), "share of key 3: {share}");
    // New items enter at the running maximum, 9.
    w.append(2, &episode(&schema, 2, 3, EpisodeEnd::Truncated).as_steps()).unwrap();
    let b = s.sample(&mut buf).unwrap();
    let (_, k) = keys_of(&b);
    let (p, _) = b.array::<f32>("prob").unwrap();
    let p12 =
        k.iter().zip(p).find(|(&t, _)| t == 12).map(|(_, &p)| p).expect("the new item is drawn");
    assert!((p12 - 9.0 / 36.0).abs() < 1e-6, "{p12}");
    // The ring wraps: key 3 is gone.
    for e in 3..8 {
        w.append(e, &episode(&schema, e, 20, EpisodeEnd::Truncated).as_steps()).unwrap();
    }
    let b = s.sample(&mut buf).unwrap();
    assert!(keys_of(&b).1.iter().all(|&t| t >= 114 - 64));
    let before = s.priority_stats();
    assert_eq!(
        s.update_priorities(
            &[0, 0, 0, 5, -1, 0],
            &[3, 110, 1000, 3, 3, 111],
            &[1.0, 2.0, 1.0, 1.0, 1.0, f32::NAN]
        ),
        1
    );
    let st = s.priority_stats();
    assert_eq!(
        (st.stale - before.stale, st.unknown - before.unknown, st.invalid - before.invalid),
        (2, 2, 1)
    );
    assert!(st.bytes >= 64 * 4);
}

#[test]
fn fifo_and_lifo_serve_each_item_once_in_order_across_the_wrap() {
    let schema = small_schema();
    for sel in [Selector::Fifo, Selector::Lifo] {
        let shm = tempfile::tempdir_in("/dev/shm").unwrap();
        let mut w = RingWriter::create(&shm.path().join("ring"), &schema, 32).unwrap();
        let cfg = config(
            4,
            Schedule::OnlineOnly,
            Selectors { offline: Selector::Uniform, online: sel },
            0,
        );
        let mut s =
            Sampler::new(cfg, &schema, None, Some(RingReader::open(w.path()).unwrap())).unwrap();
        let mut buf = BatchBuf::for_layout(s.layout());
        assert!(matches!(s.sample(&mut buf), Err(SampleError::Waiting(_))));
        let mut served: Vec<i64> = Vec::new();
        let mut take = |s: &mut Sampler, served: &mut Vec<i64>, batches: usize| {
            for _ in 0..batches {
                let b = s.sample(&mut buf).unwrap();
                served.extend(keys_of(&b).1);
            }
        };
        // Episode 1: steps 0..20, items 0..19 (step 19 ends it).
        w.append(1, &episode(&schema, 1, 20, EpisodeEnd::Truncated).as_steps()).unwrap();
        take(&mut s, &mut served, 4);
        let want: Vec<i64> =
            if sel == Selector::Fifo { (0..16).collect() } else { (3..19).rev().collect() };
        assert_eq!(served, want, "{sel}");
        // Episode 2: steps 20..40; the ring (32 slots) wraps.
        w.append(2, &episode(&schema, 2, 20, EpisodeEnd::Truncated).as_steps()).unwrap();
        served.clear();
        take(&mut s, &mut served, 2);
        let want: Vec<i64> = if sel == Selector::Fifo {
            vec![16, 17, 18, 20, 21, 22, 23, 24]
        } else {
            (31..39).rev().collect()
        };
        assert_eq!(served, want, "{sel} after the wrap");
        // Episode 3 overwrites what was not served.
        w.append(3, &episode(&schema, 3, 20, EpisodeEnd::Truncated).as_steps()).unwrap();
        served.clear();
        take(&mut s, &mut served, 1);
        let st = s.priority_stats();
        assert!(st.skipped > 0, "{sel}: {st:?}");
        assert!(served.iter().all(|&t| t >= 60 - 32), "{sel}: {served:?}");
        if sel == Selector::Fifo {
            assert!(served.windows(2).all(|p| p[0] < p[1]));
        } else {
            assert_eq!(served, vec![58, 57, 56, 55]);
        }
    }
}

#[test]
fn every_selector_pair_takes_the_exact_quota() {
    let dir = tempfile::tempdir().unwrap();
    let eps: Vec<(u64, EpisodeEnd)> = (0..10).map(|_| (20, EpisodeEnd::Terminal)).collect();
    let a = make_archive(dir.path(), "a", 0, &eps);
    let schema = small_schema();
    let shm = tempfile::tempdir_in("/dev/shm").unwrap();
    let mut w = RingWriter::create(&shm.path().join("ring"), &schema, 2000).unwrap();
    for e in 0..50u64 {
        w.append(5000 + e, &episode(&schema, 5000 + e, 20, EpisodeEnd::Truncated).as_steps())
            .unwrap();
    }
    let ratio = "3/8".parse().unwrap();
    for off in [Selector::Uniform, per(0.6, 0.4)] {
        for on in [Selector::Uniform, per(0.6, 0.4), Selector::Fifo, Selector::Lifo] {
            let cfg =
                config(64, Schedule::Constant { ratio }, Selectors { offline: off, online: on }, 2);
            let mut s = Sampler::new(
                cfg,
                &schema,
                Some(offline_set(std::slice::from_ref(&a))),
                Some(RingReader::open(w.path()).unwrap()),
            )
            .unwrap();
            let mut buf = BatchBuf::for_layout(s.layout());
            for _ in 0..20 {
                let b = s.sample(&mut buf).unwrap();
                let (src, k) = keys_of(&b);
                assert_eq!(src.iter().filter(|&&x| x != 0).count(), 24, "{off} / {on}");
                assert!(src[..24].iter().all(|&x| x == 1) && src[24..].iter().all(|&x| x == 0));
                let (ids, _) = b.array::<i64>("obs/id").unwrap();
                for i in 0..64 {
                    // The item read is the item named by its key.
                    let ep = ids[2 * i] as u64;
                    let step = ids[2 * i + 1];
                    if i < 24 {
                        assert_eq!(k[i], ep as i64 * 20 + step);
                    } else {
                        assert_eq!(k[i], (ep as i64 - 5000) * 20 + step);
                    }
                }
                if let Ok((wt, _)) = b.array::<f32>("weight") {
                    assert!(wt.iter().all(|&x| x > 0.0 && x <= 1.0), "{off} / {on}: {wt:?}");
                }
            }
        }
    }
}

/// The same seed, data schedule and priority updates give the same batches;
/// other updates give others.
#[test]
fn prioritized_streams_are_reproducible_with_updates() {
    let dir = tempfile::tempdir().unwrap();
    let eps: Vec<(u64, EpisodeEnd)> = (0..6).map(|i| (10 + i, EpisodeEnd::Terminal)).collect();
    let a = make_archive(dir.path(), "a", 0, &eps);
    let schema = small_schema();
    let run = |salt: u64| -> Vec<Vec<u8>> {
        let shm = tempfile::tempdir_in("/dev/shm").unwrap();
        let mut w = RingWriter::create(&shm.path().join("ring"), &schema, 100).unwrap();
        w.append(900, &episode(&schema, 900, 12, EpisodeEnd::Truncated).as_steps()).unwrap();
        let sel = Selectors::both(per(0.6, 0.4));
        let cfg = SamplerConfig {
            batch_size: 32,
            item: ItemSpec::nstep(3, 0.9),
            schedule: Schedule::Constant { ratio: crate::mix::Ratio::HALF },
            seed: 7,
            selectors: sel,
        };
        let mut s = Sampler::new(
            cfg,
            &schema,
            Some(offline_set(std::slice::from_ref(&a))),
            Some(RingReader::open(w.path()).unwrap()),
        )
        .unwrap();
        let mut buf = BatchBuf::for_layout(s.layout());
        let mut out = Vec::new();
        for k in 0..30u64 {
            let b = s.sample(&mut buf).unwrap();
            let (src, keys) = keys_of(&b);
            let p: Vec<f32> =
                keys.iter().map(|&t| ((t as u64 * 31 + k * salt) % 17) as f32 + 0.5).collect();
            out.push(buf.as_bytes().to_vec());
            s.update_priorities(&src, &keys, &p);
            if k % 5 == 4 {
                w.append(901 + k, &episode(&schema, 901 + k, 15, EpisodeEnd::Truncated).as_steps())
                    .unwrap();
            }
        }
        out
    };
    let (one, two, other) = (run(1), run(1), run(2));
    assert_eq!(one, two);
    assert_ne!(one, other);
}

/// A saved priority state restores onto a new stream of the same selection
/// (the same batches follow); a damaged, truncated, missing or foreign one
/// is a clear error and changes nothing; a ring side saved for another ring
/// starts over.
#[test]
fn priority_state_saves_restores_and_refuses_damage() {
    let dir = tempfile::tempdir().unwrap();
    let eps: Vec<(u64, EpisodeEnd)> = (0..5).map(|i| (12 + i, EpisodeEnd::Terminal)).collect();
    let a = make_archive(dir.path(), "a", 0, &eps);
    let other = make_archive(dir.path(), "b", 50, &eps);
    let schema = small_schema();
    let shm = tempfile::tempdir_in("/dev/shm").unwrap();
    let mut w = RingWriter::create(&shm.path().join("ring"), &schema, 200).unwrap();
    w.append(900, &episode(&schema, 900, 30, EpisodeEnd::Truncated).as_steps()).unwrap();
    let sel = Selectors::both(per(0.6, 0.4));
    let make = |arc: &std::sync::Arc<crate::archive::Archive>, ring: &std::path::Path| {
        let cfg = SamplerConfig {
            batch_size: 16,
            item: ItemSpec::nstep(2, 0.9),
            schedule: Schedule::Constant { ratio: crate::mix::Ratio::HALF },
            seed: 4,
            selectors: sel,
        };
        Sampler::new(
            cfg,
            &schema,
            Some(offline_set(std::slice::from_ref(arc))),
            Some(RingReader::open(ring).unwrap()),
        )
        .unwrap()
    };
    let mut s = make(&a, w.path());
    let mut buf = BatchBuf::for_layout(s.layout());
    for k in 0..5u64 {
        let b = s.sample(&mut buf).unwrap();
        let (src, keys) = keys_of(&b);
        let p: Vec<f32> = keys.iter().map(|&t| ((t as u64 * 7 + k) % 11) as f32 + 0.1).collect();
        s.update_priorities(&src, &keys, &p);
    }
    let path = dir.path().join("prio.bin");
    let bytes = s.save_priorities(&path).unwrap();
    assert_eq!(std::fs::metadata(&path).unwrap().len(), bytes);
    // A new stream of the same selection, restored, draws as the old one
    // would from here (their batch counters differ, so compare probabilities).
    let mut r = make(&a, w.path());
    let rep = r.restore_priorities(&path).unwrap();
    assert_eq!(rep.online, "restored");
    assert_eq!(r.priority_stats(), s.priority_stats());
    // Saved again, the restored state is byte for byte what was saved.
    r.save_priorities(&dir.path().join("again.bin")).unwrap();
    assert_eq!(std::fs::read(dir.path().join("again.bin")).unwrap(), std::fs::read(&path).unwrap());
    let mut buf2 = BatchBuf::for_layout(r.layout());
    let b1 = s.sample(&mut buf).unwrap();
    let (k1, p1) = (keys_of(&b1).1, b1.array::<f32>("prob").unwrap().0.to_vec());
    let b2 = r.sample(&mut buf2).unwrap();
    let (k2, p2) = (keys_of(&b2).1, b2.array::<f32>("prob").unwrap().0.to_vec());
    let prob_of = |keys: &[i64], probs: &[f32], want: i64, offline: bool| {
        keys.iter()
            .zip(probs)
            .enumerate()
            .find(|(i, (k, _))| **k == want && ((*i < 8) == offline))
            .map(|(_, (_, p))| *p)
    };
    for (i, &k) in k2.iter().enumerate() {
        if let Some(p) = prob_of(&k1, &p1, k, i < 8) {
            assert!((p - p2[i]).abs() < 1e-6, "key {k}: {p} vs {}", p2[i]);
        }
    }
    // Damage: a flipped byte, a cut, garbage, a missing file.
    let good = std::fs::read(&path).unwrap();
    let mut flipped = good.clone();
    flipped[good.len() / 2] ^= 0x40;
    let cases: Vec<(Vec<u8>, &str)> = vec![
        (flipped, "checksum"),
        (good[..good.len() - 9].to_vec(), "checksum"),
        (b"hello".to_vec(), "magic"),
    ];
    for (bytes, want) in cases {
        std::fs::write(dir.path().join("bad.bin"), &bytes).unwrap();
        let mut t = make(&a, w.path());
        let before = t.priority_stats();
        let e = t.restore_priorities(&dir.path().join("bad.bin")).unwrap_err().to_string();
        assert!(e.contains(want) && e.contains("bad.bin"), "{e}");
        assert_eq!(t.priority_stats(), before, "a failed restore changes nothing");
    }
    assert!(make(&a, w.path())
        .restore_priorities(&dir.path().join("none.bin"))
        .unwrap_err()
        .to_string()
        .contains("none.bin"));
    // Another offline selection: refused.
    let e = make(&other, w.path()).restore_priorities(&path).unwrap_err().to_string();
    assert!(e.contains("another offline selection"), "{e}");
    // Another ring: the offline side restores, the ring side starts over.
    let mut w2 = RingWriter::create(&shm.path().join("ring2"), &schema, 200).unwrap();
    w2.append(901, &episode(&schema, 901, 30, EpisodeEnd::Truncated).as_steps()).unwrap();
    let rep = make(&a, w2.path()).restore_priorities(&path).unwrap();
    assert!(rep.online.starts_with("started over"), "{rep:?}");
    assert!(rep.offline_items > 0);
}
