//! Tests of the sampler against the synthetic data's reference values, on
//! archives and on the ring, including the ring under concurrent writing.

use super::*;
use crate::archive::{Archive, EpisodeEnd};
use crate::batch::{BatchBuf, ItemSpec};
use crate::mix::{Ratio, Schedule};
use crate::ring::{RingReader, RingWriter};
use crate::select::{ArchiveSelector, EpisodeFilter, Selection, SourceSpec};
use crate::testing::{episode, make_archive, nstep_reference, offline_set, small_schema, steps};
use proptest::prelude::{prop_assert, prop_assert_eq, proptest, ProptestConfig};
use std::collections::HashMap;
use std::sync::Arc;

fn id_at(b: &Batch<'_>, name: &str, i: usize, frames: usize, f: usize) -> (u64, u64) {
    let (ids, _) = b.array::<i64>(name).unwrap();
    let base = (i * frames + f) * 2;
    (ids[base] as u64, ids[base + 1] as u64)
}

/// Episode id -> (length, end) of everything written.
type Truth = HashMap<u64, (u64, EpisodeEnd)>;

/// Checks every N-step item of a batch against the reference.
fn check_nstep(b: &Batch<'_>, truth: &Truth, n: u64, gamma: f32, frames: usize) {
    let bs = b.layout().batch_size;
    let (rew, _) = b.array::<f32>("reward").unwrap();
    let (disc, _) = b.array::<f32>("discount").unwrap();
    let (used, _) = b.array::<i32>("steps").unwrap();
    let relems = rew.len() / bs;
    for i in 0..bs {
        let (ep, t) = id_at(b, "obs/id", i, frames, frames - 1);
        let (len, end) = truth[&ep];
        assert!(t + 1 < len, "item at the last step {t} of {len}");
        let (r, d, n_eff) = nstep_reference(ep, t, len, end, n, gamma, relems);
        assert_eq!(used[i] as u64, n_eff);
        for e in 0..relems {
            assert!(
                (rew[i * relems + e] - r[e]).abs() <= 1e-4 * (1.0 + r[e].abs()),
                "item {i}: reward {} vs {}",
                rew[i * relems + e],
                r[e]
            );
        }
        assert!((disc[i] - d).abs() <= 1e-6, "item {i}: discount {} vs {d}", disc[i]);
        for f in 0..frames {
            let back = (frames - 1 - f) as u64;
            assert_eq!(
                id_at(b, "obs/id", i, frames, f),
                (ep, t.saturating_sub(back)),
                "obs frame {f}"
            );
            assert_eq!(
                id_at(b, "next_obs/id", i, frames, f),
                (ep, (t + n_eff).saturating_sub(back)),
                "next frame {f}"
            );
        }
        // Other fields carry the synthetic pattern of their step.
        let (img, _) = b.array::<u8>("obs/img").unwrap();
        let per = img.len() / bs;
        for k in 0..per {
            assert_eq!(img[i * per + k], crate::testing::byte(ep, t, 2, k));
        }
    }
}

#[test]
fn nstep_items_from_archives_match_the_reference() {
    let dir = tempfile::tempdir().unwrap();
    let eps: Vec<(u64, EpisodeEnd)> = (0..40)
        .map(|i| {
            (
                1 + (i * 5) % 17,
                if i % 2 == 0 { EpisodeEnd::Terminal } else { EpisodeEnd::Truncated },
            )
        })
        .collect();
    let a = make_archive(dir.path(), "a", 0, &eps);
    let truth: Truth = eps.iter().enumerate().map(|(i, &e)| (i as u64, e)).collect();
    let schema = small_schema();
    for (n, gamma, frames) in [(5u32, 0.99f32, 1usize), (1, 0.9, 2), (3, 1.0, 3), (20, 0.5, 1)] {
        let mut spec = ItemSpec::nstep(n, gamma);
        if frames > 1 {
            spec = spec.with_frames("id", frames as u32);
        }
        let cfg = SamplerConfig {
            batch_size: 64,
            item: spec,
            schedule: Schedule::OfflineOnly,
            seed: 3,
            selectors: Default::default(),
        };
        let mut s =
            Sampler::new(cfg, &schema, Some(offline_set(std::slice::from_ref(&a))), None).unwrap();
        let mut buf = BatchBuf::for_layout(s.layout());
        for _ in 0..20 {
            let b = s.sample(&mut buf).unwrap();
            check_nstep(&b, &truth, u64::from(n), gamma, frames);
        }
    }
}

#[test]
fn sequences_stay_inside_episodes() {
    let dir = tempfile::tempdir().unwrap();
    let eps: Vec<(u64, EpisodeEnd)> = (0..20).map(|i| (2 + i % 9, EpisodeEnd::Terminal)).collect();
    let a = make_archive(dir.path(), "seq", 0, &eps);
    let schema = small_schema();
    let cfg = SamplerConfig {
        batch_size: 32,
        item: ItemSpec::sequence(4).with_frames("id", 2),
        schedule: Schedule::OfflineOnly,
        seed: 9,
        selectors: Default::default(),
    };
    let mut s = Sampler::new(cfg, &schema, Some(offline_set(&[a])), None).unwrap();
    let mut buf = BatchBuf::for_layout(s.layout());
    let b = s.sample(&mut buf).unwrap();
    let (ids, shape) = b.array::<i64>("obs/id").unwrap();
    assert_eq!(shape, &[32, 4, 2, 2]);
    let (flags, _) = b.array::<u8>("flags").unwrap();
    for i in 0..32 {
        let at = |j: usize, f: usize| {
            let o = ((i * 4 + j) * 2 + f) * 2;
            (ids[o], ids[o + 1])
        };
        let (ep, t0) = at(0, 1);
        let len = eps[ep as usize].0 as i64;
        for j in 0..4 {
            assert_eq!(at(j, 1), (ep, t0 + j as i64));
            assert_eq!(at(j, 0), (ep, (t0 + j as i64 - 1).max(0)));
            let f = flags[i * 4 + j];
            assert_eq!(f & crate::schema::FLAG_LAST != 0, t0 + j as i64 == len - 1);
        }
    }
    // Episodes all shorter than the sequence: a clear error, no hang.
    let dir2 = tempfile::tempdir().unwrap();
    let short = make_archive(dir2.path(), "short", 0, &[(3, EpisodeEnd::Terminal)]);
    let cfg = SamplerConfig {
        batch_size: 4,
        item: ItemSpec::sequence(8),
        schedule: Schedule::OfflineOnly,
        seed: 0,
        selectors: Default::default(),
    };
    assert!(matches!(
        Sampler::new(cfg, &schema, Some(offline_set(&[short])), None),
        Err(SampleError::NoOfflineItems)
    ));
}

#[test]
fn offline_stream_is_a_function_of_seed_selection_and_archives() {
    let dir = tempfile::tempdir().unwrap();
    let eps: Vec<(u64, EpisodeEnd)> =
        (0..30).map(|i| (3 + i % 11, EpisodeEnd::Truncated)).collect();
    let a = make_archive(dir.path(), "a", 0, &eps);
    let b = make_archive(dir.path(), "b", 1000, &eps);
    let schema = small_schema();
    let sel = Selection {
        sources: vec![
            SourceSpec {
                archives: ArchiveSelector::Names(vec!["a".into()]),
                episodes: EpisodeFilter::Last(crate::select::Amount::Fraction(0.5)),
                weight: Some(1.0),
            },
            SourceSpec {
                archives: ArchiveSelector::Names(vec!["b".into()]),
                episodes: EpisodeFilter::Uniform { count: 10, seed: 4 },
                weight: Some(3.0),
            },
        ],
    };
    let run = |seed: u64, archives: &[Arc<Archive>]| -> Vec<u8> {
        let set = OfflineSet::resolve(&sel, archives).unwrap();
        let cfg = SamplerConfig {
            batch_size: 50,
            item: ItemSpec::nstep(5, 0.99),
            schedule: Schedule::OfflineOnly,
            seed,
            selectors: Default::default(),
        };
        let mut s = Sampler::new(cfg, &schema, Some(set), None).unwrap();
        let mut buf = BatchBuf::for_layout(s.layout());
        let mut all = Vec::new();
        for _ in 0..10 {
            all.extend_from_slice(s.sample(&mut buf).unwrap().bytes("key").unwrap());
            all.extend_from_slice(buf.as_bytes());
        }
        all
    };
    // Reopened archives, any candidate order: the same bytes.
    let a2 = Arc::new(Archive::open(a.dir()).unwrap());
    let b2 = Arc::new(Archive::open(b.dir()).unwrap());
    assert_eq!(run(7, &[a.clone(), b.clone()]), run(7, &[b2, a2]));
    assert_ne!(run(7, &[a.clone(), b.clone()]), run(8, &[a.clone(), b.clone()]));
    // The same for a selector that takes every candidate.
    let all = |archives: &[Arc<Archive>]| -> Vec<u8> {
        let set =
            OfflineSet::resolve(&Selection { sources: vec![SourceSpec::all()] }, archives).unwrap();
        let cfg = SamplerConfig {
            batch_size: 64,
            item: ItemSpec::nstep(3, 0.9),
            schedule: Schedule::OfflineOnly,
            seed: 5,
            selectors: Default::default(),
        };
        let mut s = Sampler::new(cfg, &schema, Some(set), None).unwrap();
        let mut buf = BatchBuf::for_layout(s.layout());
        s.sample(&mut buf).unwrap();
        buf.as_bytes().to_vec()
    };
    assert_eq!(all(&[a.clone(), b.clone()]), all(&[b.clone(), a.clone(), b.clone()]));
    // Weights are honoured: about 1/4 from a, 3/4 from b.
    let set = OfflineSet::resolve(&sel, &[a.clone(), b.clone()]).unwrap();
    let cfg = SamplerConfig {
        batch_size: 200,
        item: ItemSpec::nstep(5, 0.99),
        schedule: Schedule::OfflineOnly,
        seed: 1,
        selectors: Default::default(),
    };
    let mut s = Sampler::new(cfg, &schema, Some(set), None).unwrap();
    let mut buf = BatchBuf::for_layout(s.layout());
    let mut from_a = 0;
    for _ in 0..50 {
        let bt = s.sample(&mut buf).unwrap();
        let (ids, _) = bt.array::<i64>("obs/id").unwrap();
        for i in 0..200 {
            let ep = ids[2 * i] as u64;
            if ep < 1000 {
                from_a += 1;
                assert!(ep >= 15, "a's selection is its last half: episode {ep}");
            }
        }
    }
    let share = from_a as f64 / 10_000.0;
    assert!((share - 0.25).abs() < 0.03, "{share}");
}

#[test]
fn mixed_batches_take_the_exact_quota() {
    let dir = tempfile::tempdir().unwrap();
    let eps: Vec<(u64, EpisodeEnd)> = (0..10).map(|_| (20, EpisodeEnd::Terminal)).collect();
    let a = make_archive(dir.path(), "a", 0, &eps);
    let schema = small_schema();
    let shm = tempfile::tempdir_in("/dev/shm").unwrap();
    let mut w = RingWriter::create(&shm.path().join("ring"), &schema, 500).unwrap();
    for e in 0..10u64 {
        w.append(5000 + e, &episode(&schema, 5000 + e, 20, EpisodeEnd::Truncated).as_steps())
            .unwrap();
    }
    let reader = RingReader::open(w.path()).unwrap();
    let ratio: Ratio = "1/3".parse().unwrap();
    let cfg = SamplerConfig {
        batch_size: 100,
        item: ItemSpec::nstep(5, 0.99),
        schedule: Schedule::Constant { ratio },
        seed: 2,
        selectors: Default::default(),
    };
    let mut s = Sampler::new(cfg, &schema, Some(offline_set(&[a])), Some(reader)).unwrap();
    let mut buf = BatchBuf::for_layout(s.layout());
    let mut offline = 0;
    for k in 1..=30u64 {
        let b = s.sample(&mut buf).unwrap();
        let (src, _) = b.array::<i32>("source").unwrap();
        let (ids, _) = b.array::<i64>("obs/id").unwrap();
        let q = src.iter().filter(|&&x| x != 0).count();
        assert!(q == 33 || q == 34);
        for i in 0..100 {
            assert_eq!(src[i] != 0, i < q, "offline items come first");
            assert_eq!(ids[2 * i] >= 5000, src[i] == 0, "online items come from the ring");
        }
        offline += q as u64;
        assert!((3 * offline).abs_diff(100 * k) <= 2);
    }
    assert_eq!(s.stats().offline_items, offline);
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, ..ProptestConfig::default() })]
    /// N-step returns and discounts across episode ends and terminals, from
    /// archives and from a ring holding interleaved episodes.
    #[test]
    fn nstep_reference_holds(lens in proptest::collection::vec((1u64..25, proptest::bool::ANY), 1..12),
                             n in 1u32..8, gamma in 0.0f32..=1.0, frames in 1usize..4, seed in 0u64..1000) {
        let dir = tempfile::tempdir().unwrap();
        let eps: Vec<(u64, EpisodeEnd)> = lens.iter().map(|&(l, t)| (l, if t { EpisodeEnd::Terminal } else { EpisodeEnd::Truncated })).collect();
        let truth: Truth = eps.iter().enumerate().map(|(i, &e)| (i as u64, e)).collect();
        let schema = small_schema();
        let mut spec = ItemSpec::nstep(n, gamma);
        if frames > 1 {
            spec = spec.with_frames("id", frames as u32);
        }
        let has_items = eps.iter().any(|&(l, _)| l > 1);
        // Archive.
        let a = make_archive(dir.path(), "p", 0, &eps);
        let cfg = SamplerConfig { batch_size: 32, item: spec.clone(), schedule: Schedule::OfflineOnly, seed, selectors: Default::default() };
        match Sampler::new(cfg, &schema, Some(offline_set(&[a])), None) {
            Ok(mut s) => {
                prop_assert!(has_items);
                let mut buf = BatchBuf::for_layout(s.layout());
                for _ in 0..4 {
                    check_nstep(&s.sample(&mut buf).unwrap(), &truth, u64::from(n), gamma, frames);
                }
            }
            Err(SampleError::NoOfflineItems) => prop_assert!(!has_items),
            Err(e) => panic!("{e}"),
        }
        // Ring: episodes interleaved step by step, round robin.
        let shm = tempfile::tempdir_in("/dev/shm").unwrap();
        let mut w = RingWriter::create(&shm.path().join("r"), &schema, 4096).unwrap();
        let mut pos = vec![0u64; eps.len()];
        loop {
            let mut any = false;
            for (e, &(len, end)) in eps.iter().enumerate() {
                if pos[e] < len {
                    let chunk = steps(&schema, e as u64, pos[e], (pos[e] + 2).min(len), len, end);
                    w.append(e as u64, &chunk.as_steps()).unwrap();
                    pos[e] = (pos[e] + 2).min(len);
                    any = true;
                }
            }
            if !any { break; }
        }
        prop_assert_eq!(w.open_episodes(), 0);
        let cfg = SamplerConfig { batch_size: 32, item: spec, schedule: Schedule::OnlineOnly, seed, selectors: Default::default() };
        let mut s = Sampler::new(cfg, &schema, None, Some(RingReader::open(w.path()).unwrap())).unwrap();
        let mut buf = BatchBuf::for_layout(s.layout());
        match s.sample(&mut buf) {
            Ok(b) => {
                prop_assert!(has_items);
                check_nstep(&b, &truth, u64::from(n), gamma, frames);
            }
            Err(SampleError::OnlineStarved { .. }) => prop_assert!(!has_items),
            Err(e) => panic!("{e}"),
        }
    }
}

/// Ring wrap-around with a writer and two concurrent readers: no item is
/// ever torn or mixes steps overwritten while it was read. Every byte of
/// every frame is checked against the step its `id` names.
fn ring_wraps_without_torn_items(
    cap: u64,
    max_chunk: u64,
    eps_len: u64,
    frames: u32,
    n: u32,
    writes: usize,
) {
    use crate::schema::{DType, Field, Schema};
    let schema = Schema::new(
        vec![Field::new("id", DType::I64, &[2]), Field::new("blob", DType::U8, &[4096])],
        (DType::F32, &[1]),
    )
    .unwrap();
    let shm = tempfile::tempdir_in("/dev/shm").unwrap();
    let path = shm.path().join("wrap");
    let mut w = RingWriter::create(&path, &schema, cap).unwrap();
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    // Pre-fill so readers find items at once.
    for e in 0..(cap / eps_len).max(1) {
        let ep = crate::testing::episode(&schema, e, eps_len.min(cap), EpisodeEnd::Truncated);
        w.append(e, &ep.as_steps()).unwrap();
    }
    let fb = frames as usize;
    let readers: Vec<_> = (0..2)
        .map(|r| {
            let stop = stop.clone();
            let schema = schema.clone();
            let path = path.clone();
            std::thread::spawn(move || {
                let ring = RingReader::open(&path).unwrap();
                let cfg = SamplerConfig {
                    batch_size: 8,
                    item: ItemSpec::nstep(n, 0.9).with_frames("blob", frames),
                    schedule: Schedule::OnlineOnly,
                    seed: r,
                    selectors: Default::default(),
                };
                let mut s = Sampler::new(cfg, &schema, None, Some(ring)).unwrap();
                let mut buf = BatchBuf::for_layout(s.layout());
                let mut checked = 0u64;
                while !stop.load(std::sync::atomic::Ordering::Relaxed) || checked == 0 {
                    let b = match s.sample(&mut buf) {
                        Ok(b) => b,
                        Err(SampleError::OnlineStarved { .. }) => continue,
                        Err(e) => panic!("{e}"),
                    };
                    let (ids, _) = b.array::<i64>("obs/id").unwrap();
                    let (nids, _) = b.array::<i64>("next_obs/id").unwrap();
                    let (blob, _) = b.array::<u8>("obs/blob").unwrap();
                    let (steps_used, _) = b.array::<i32>("steps").unwrap();
                    for i in 0..8 {
                        let (ep, t) = (ids[2 * i] as u64, ids[2 * i + 1] as u64);
                        assert_eq!(
                            (nids[2 * i] as u64, nids[2 * i + 1] as u64),
                            (ep, t + steps_used[i] as u64)
                        );
                        for f in 0..fb {
                            let st = t.saturating_sub((fb - 1 - f) as u64);
                            let frame = &blob[(i * fb + f) * 4096..(i * fb + f + 1) * 4096];
                            for (k, &v) in frame.iter().enumerate() {
                                assert_eq!(
                                    v,
                                    crate::testing::byte(ep, st, 1, k),
                                    "torn frame: item {i} ep {ep} step {st} byte {k}"
                                );
                            }
                        }
                    }
                    checked += 8;
                }
                checked
            })
        })
        .collect();
    // Writer: many wraps, chunks of 1..=max_chunk steps, 3 interleaved episodes.
    let mut open: Vec<(u64, u64)> = (0..3).map(|k| (1000 + k, 0)).collect();
    let mut next_ep = 1003;
    let mut rng = crate::rng::Rng::new(cap ^ max_chunk);
    for _ in 0..writes {
        let k = rng.below(3) as usize;
        let (ep, pos) = open[k];
        let len = (1 + rng.below(max_chunk)).min(eps_len - pos);
        let chunk =
            crate::testing::steps(&schema, ep, pos, pos + len, eps_len, EpisodeEnd::Truncated);
        w.append(ep, &chunk.as_steps()).unwrap();
        open[k] = if pos + len == eps_len {
            next_ep += 1;
            (next_ep - 1, 0)
        } else {
            (ep, pos + len)
        };
    }
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    for r in readers {
        assert!(r.join().unwrap() > 0);
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 8, ..ProptestConfig::default() })]
    #[test]
    fn ring_wraparound_with_concurrent_readers(cap in 16u64..128, max_chunk in 1u64..6, eps_len in 2u64..14, frames in 1u32..4, n in 1u32..6) {
        ring_wraps_without_torn_items(cap, max_chunk, eps_len, frames, n, 6000);
    }
}

#[test]
fn ring_rejects_bad_chunks_whole_and_truncates_dead_episodes() {
    let schema = small_schema();
    let shm = tempfile::tempdir_in("/dev/shm").unwrap();
    let mut w = RingWriter::create(&shm.path().join("bad"), &schema, 100).unwrap();
    let ep = episode(&schema, 1, 6, EpisodeEnd::Terminal);
    // Not starting with is_first.
    let tail = steps(&schema, 1, 2, 6, 6, EpisodeEnd::Terminal);
    assert!(w.append(1, &tail.as_steps()).is_err());
    // Non-finite reward.
    let mut cols: Vec<Vec<u8>> =
        (0..schema.columns().len()).map(|c| ep.column(c).to_vec()).collect();
    let rc = schema.column_index("reward").unwrap();
    cols[rc][4..8].copy_from_slice(&f32::INFINITY.to_le_bytes());
    let bad = crate::steps::Steps { len: 6, columns: cols.iter().map(Vec::as_slice).collect() };
    assert!(w.append(1, &bad).is_err());
    assert_eq!(w.committed(), 0);
    // A dead actor's open episode becomes truncated at its last step.
    let head = steps(&schema, 2, 0, 4, 10, EpisodeEnd::Truncated);
    w.append(2, &head.as_steps()).unwrap();
    assert!(w.truncate_episode(2));
    assert!(!w.truncate_episode(2));
    let r = RingReader::open(w.path()).unwrap();
    let cfg = SamplerConfig {
        batch_size: 8,
        item: ItemSpec::nstep(5, 1.0),
        schedule: Schedule::OnlineOnly,
        seed: 0,
        selectors: Default::default(),
    };
    let mut s = Sampler::new(cfg, &schema, None, Some(r)).unwrap();
    let mut buf = BatchBuf::for_layout(s.layout());
    let b = s.sample(&mut buf).unwrap();
    let (nids, _) = b.array::<i64>("next_obs/id").unwrap();
    let (disc, _) = b.array::<f32>("discount").unwrap();
    for i in 0..8 {
        assert_eq!(nids[2 * i + 1], 3, "bootstraps from the last step written");
        assert!(disc[i] > 0.0, "truncated, not terminal");
    }
    // Foreign file.
    let junk = shm.path().join("junk");
    std::fs::write(&junk, vec![7u8; 8192]).unwrap();
    assert!(RingReader::open(&junk).is_err());
    // Owner-only permissions.
    use std::os::unix::fs::PermissionsExt;
    assert_eq!(std::fs::metadata(w.path()).unwrap().permissions().mode() & 0o777, 0o600);
}

/// An online item whose window ends at the last step written so far is not
/// served until that step is known not to end its episode (a later step
/// arrives) or its end arrives: it might turn out terminal.
#[test]
fn ring_items_wait_for_the_end_of_their_window() {
    let schema = small_schema();
    let shm = tempfile::tempdir_in("/dev/shm").unwrap();
    let mut w = RingWriter::create(&shm.path().join("open"), &schema, 100).unwrap();
    // Six steps of an episode whose end has not arrived (no is_last yet).
    let open = steps(&schema, 1, 0, 6, 100, EpisodeEnd::Terminal);
    w.append(1, &open.as_steps()).unwrap();
    let cfg = SamplerConfig {
        batch_size: 4,
        item: ItemSpec::nstep(5, 0.9),
        schedule: Schedule::OnlineOnly,
        seed: 0,
        selectors: Default::default(),
    };
    let mut s =
        Sampler::new(cfg, &schema, None, Some(RingReader::open(w.path()).unwrap())).unwrap();
    let mut buf = BatchBuf::for_layout(s.layout());
    assert!(matches!(s.sample(&mut buf), Err(SampleError::OnlineStarved { .. })));
    assert!(w.end_episode(1, true));
    let b = s.sample(&mut buf).unwrap();
    let (disc, _) = b.array::<f32>("discount").unwrap();
    assert!(disc.iter().all(|&d| d == 0.0), "the window reaches a terminal step: {disc:?}");
}

/// A batch filled by several threads, each a part of its items in any
/// order, is byte for byte the batch one thread fills: an item's draws
/// depend on its position in the stream, not on who gathers it.
#[test]
fn parts_filled_on_many_threads_equal_one_fill() {
    use crate::sampler::BatchOut;
    let dir = tempfile::tempdir().unwrap();
    let eps: Vec<(u64, EpisodeEnd)> = (0..12)
        .map(|i| (8 + i % 7, if i % 2 == 0 { EpisodeEnd::Terminal } else { EpisodeEnd::Truncated }))
        .collect();
    let a = make_archive(dir.path(), "a", 0, &eps);
    let schema = small_schema();
    let shm = tempfile::tempdir_in("/dev/shm").unwrap();
    let mut w = RingWriter::create(&shm.path().join("ring"), &schema, 400).unwrap();
    for e in 0..12u64 {
        w.append(7000 + e, &episode(&schema, 7000 + e, 15, EpisodeEnd::Truncated).as_steps())
            .unwrap();
    }
    let make = || {
        let cfg = SamplerConfig {
            batch_size: 96,
            item: ItemSpec::nstep(3, 0.9).with_frames("x", 2),
            schedule: Schedule::Constant { ratio: "3/8".parse().unwrap() },
            seed: 11,
            selectors: Default::default(),
        };
        Sampler::new(
            cfg,
            &schema,
            Some(offline_set(std::slice::from_ref(&a))),
            Some(RingReader::open(w.path()).unwrap()),
        )
        .unwrap()
    };
    let mut one = make();
    let mut many = make();
    let mut buf_one = BatchBuf::for_layout(one.layout());
    let mut buf_many = BatchBuf::for_layout(many.layout());
    for _ in 0..5 {
        one.sample_into(buf_one.as_bytes_mut()).unwrap();
        let t = many.plan().unwrap();
        let core = many.core().clone();
        let out = BatchOut::new(buf_many.as_bytes_mut());
        // Uneven parts, run in reverse on four threads.
        let cuts = [0usize, 5, 36, 37, 80, 96];
        std::thread::scope(|s| {
            for k in (0..cuts.len() - 1).rev() {
                let (core, out, t) = (&core, &out, &t);
                // SAFETY: the parts are disjoint item ranges.
                s.spawn(move || unsafe { core.fill(t, cuts[k]..cuts[k + 1], out) }.unwrap());
            }
        });
        assert_eq!(buf_one.as_bytes(), buf_many.as_bytes());
    }
    assert_eq!(one.stats(), many.stats());
}
