//! The daemon with real processes: `raed start`, actor and learner
//! processes (this test binary re-run in a child role), SIGKILL of each
//! kind of peer, malformed chunks, lockstep reproducibility. Every wait is
//! bounded by a watchdog; nothing asserts a time. Each test has its own data
//! root, hence its own iceoryx2 services.

use raed_client::archive::{self, Archive, EpisodeEnd};
use raed_client::batch::ItemSpec;
use raed_client::ipc::actor::ActorWriter;
use raed_client::ipc::control::{Control, ControlRequest, ExperimentSpec, RateLimits, StreamSpec};
use raed_client::ipc::learner::BatchStream;
use raed_client::mix::{Ratio, Schedule};
use raed_client::priority::{Selector, Selectors};
use raed_client::sampler::SamplerConfig;
use raed_client::select::{ArchiveSelector, EpisodeFilter, Selection, SourceSpec};
use raed_client::testing::{self, small_schema};
use raed_client::wire::{ChunkEnd, ChunkHeader, ChunkKind};
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

mod common;
use common::{
    child, child_in, child_with_env, result_of, wait_with_watchdog, Daemon, Netns, Root, WATCHDOG,
};

/// Steps of synthetic episode `ep` (1 to 45).
fn len_of(ep: u64) -> u64 {
    1 + (ep * 13 + 5) % 45
}
fn end_of(ep: u64) -> EpisodeEnd {
    if ep % 3 == 0 {
        EpisodeEnd::Terminal
    } else {
        EpisodeEnd::Truncated
    }
}
fn ep_id(actor: u64, e: u64) -> u64 {
    actor * 1_000_000 + e
}

fn spec(name: &str, selection: Selection, schedule: Schedule) -> ExperimentSpec {
    ExperimentSpec {
        name: name.into(),
        task: "synthetic".into(),
        algorithm: "none".into(),
        seed: 0,
        tags: vec![],
        schema: small_schema(),
        ring_capacity: 50_000,
        selection,
        schedule,
        rate: RateLimits { min_size_to_sample: 1, ..RateLimits::default() },
        chunk_steps: 16,
        model_edits: Vec::new(),
        action_repeat: 1,
    }
}

/// The entry point of child processes, which `common::child` starts as
/// `--ignored --exact child_role`: not a test, so a normal run skips it.
#[test]
#[ignore = "the entry point of the child processes the other tests start"]
fn child_role() {
    let Ok(role) = std::env::var("RAED_TEST_ROLE") else { return };
    let root = PathBuf::from(std::env::var("RAED_TEST_ROOT").unwrap());
    let args: Vec<String> =
        std::env::var("RAED_TEST_ARGS").unwrap().split(' ').map(str::to_string).collect();
    let v = match role.as_str() {
        "actor" => actor_role(&root, &args),
        "learner" => learner_role(&root, &args),
        "timed" => timed_learner_role(&root, &args),
        "probe" => probe_role(&root, &args),
        "garbage" => garbage_role(&root, &args),
        other => panic!("unknown role {other}"),
    };
    println!("RESULT {v}");
}

/// args: experiment, actor index, episodes, [stall]: publish episodes;
/// with `stall`, leave the last one open and wait to be killed.
fn actor_role(root: &Path, args: &[String]) -> serde_json::Value {
    let (exp, actor, episodes) =
        (&args[0], args[1].parse::<u64>().unwrap(), args[2].parse::<u64>().unwrap());
    let stall = args.get(3).is_some_and(|a| a == "stall");
    // `pace=MS`: a pause after each episode, so that the actor keeps
    // publishing for a while.
    let pace = args
        .iter()
        .find_map(|a| a.strip_prefix("pace="))
        .map(|ms| Duration::from_millis(ms.parse().unwrap()));
    let control = Control::connect(root).unwrap();
    let mut w = ActorWriter::connect(&control, exp).unwrap();
    // `wait=N`: start once N writers are connected (no head start).
    if let Some(n) =
        args.iter().find_map(|a| a.strip_prefix("wait=")).map(|n| n.parse::<u64>().unwrap())
    {
        let until = Instant::now() + WATCHDOG;
        loop {
            let s = control.call(&ControlRequest::Status).unwrap();
            let e = s["experiments"]
                .as_array()
                .unwrap()
                .iter()
                .find(|e| e["name"] == exp.as_str())
                .cloned()
                .unwrap();
            if e["connected_actors"].as_u64().unwrap() >= n {
                break;
            }
            assert!(Instant::now() < until, "the other writers did not connect");
            std::thread::sleep(Duration::from_millis(5));
        }
    }
    drop(control);
    let schema = w.schema().clone();
    let mut vals = Vec::new();
    let mut steps = 0u64;
    for e in 0..episodes {
        let ep = ep_id(actor, e);
        let len = len_of(ep);
        for s in 0..len {
            testing::step_values(&schema, ep, s, &mut vals);
            let refs: Vec<&[u8]> = vals.iter().map(Vec::as_slice).collect();
            w.append_step(&refs).unwrap();
            steps += 1;
            if steps % 7 == 0 {
                w.flush().unwrap();
            }
        }
        if stall && e + 1 == episodes {
            w.sync().unwrap();
            // Killed mid-chunk: three more steps sit in a loaned, unsent
            // chunk (they never reach the daemon; what it has stays valid).
            for s in len..len + 3 {
                testing::step_values(&schema, ep, s, &mut vals);
                let mut slot = w.next_step().unwrap();
                for (c, v) in vals.iter().enumerate() {
                    slot.column(c).copy_from_slice(v);
                }
            }
            println!("RESULT {{\"stalled\": true}}");
            loop {
                std::thread::sleep(Duration::from_secs(1));
            }
        }
        w.end_episode(end_of(ep)).unwrap();
        if let Some(p) = pace {
            w.flush().unwrap();
            std::thread::sleep(p);
        }
    }
    let (reconnects, resent) = (w.reconnects, w.chunks_resent);
    w.close().unwrap();
    serde_json::json!({ "steps": steps, "reconnects": reconnects, "chunks_resent": resent })
}

/// Checks every item of a batch against the reference (the values the
/// actors wrote, which `check_archive` finds in the archive); returns a
/// digest of every byte of every array.
fn check_batch(got: &raed_client::ipc::learner::ReceivedBatch, b: usize, want_offline: i64) -> u64 {
    if want_offline >= 0 {
        assert_eq!(i64::from(got.offline), want_offline, "batch {}", got.index);
    }
    let batch = got.batch().unwrap();
    let (ids, _) = batch.array::<i64>("obs/id").unwrap();
    let (nids, _) = batch.array::<i64>("next_obs/id").unwrap();
    let (rew, _) = batch.array::<f32>("reward").unwrap();
    let (disc, _) = batch.array::<f32>("discount").unwrap();
    let (used, _) = batch.array::<i32>("steps").unwrap();
    let (src, _) = batch.array::<i32>("source").unwrap();
    for i in 0..b {
        let (ep, t) = (ids[2 * i] as u64, ids[2 * i + 1] as u64);
        let (r, d, n) = testing::nstep_reference(ep, t, len_of(ep), end_of(ep), 5, 0.9, 1);
        assert_eq!(used[i] as u64, n, "item {i}: ep {ep} t {t}");
        assert!((rew[i] - r[0]).abs() < 1e-4, "item {i}: return {} vs {}", rew[i], r[0]);
        assert!((disc[i] - d).abs() < 1e-6, "item {i}: discount {} vs {d}", disc[i]);
        assert_eq!((nids[2 * i] as u64, nids[2 * i + 1] as u64), (ep, t + n));
        assert_eq!(src[i] > 0, (i as u32) < got.offline, "item {i}: offline items come first");
    }
    // A digest of every byte of every array (the whole batch).
    let mut digest = 0u64;
    for a in &batch.layout().arrays {
        for (k, &x) in batch.bytes(&a.name).unwrap().iter().enumerate() {
            digest = digest.wrapping_mul(31).wrapping_add(u64::from(x) ^ k as u64);
        }
    }
    digest
}

fn open_stream(root: &Path, exp: &str, b: usize, seed: u64) -> BatchStream {
    open_stream_with(root, exp, b, seed, Selectors::default())
}

fn open_stream_with(
    root: &Path,
    exp: &str,
    b: usize,
    seed: u64,
    selectors: Selectors,
) -> BatchStream {
    let control = Control::connect(root).unwrap();
    let spec = StreamSpec {
        experiment: exp.into(),
        sampler: SamplerConfig {
            batch_size: b,
            item: ItemSpec::nstep(5, 0.9),
            seed,
            selectors,
            ..SamplerConfig::default()
        },
        prefetch: 2,
        priorities: None,
        held: None,
    };
    BatchStream::open(&control, spec, Duration::from_secs(60)).unwrap()
}

/// args: experiment, batches, batch size, seed, expected offline count per
/// batch (or -1), [per]: receive batches, check every item against the
/// reference, print counts and a digest of the batch bytes. With `per`,
/// the stream is prioritized on both sides and the learner sends a
/// priority update for every item it receives (a function of the item's
/// key and the batch index), then waits until the daemon has accounted
/// for every update it sent.
///
/// With `reconnect`, it goes on past `batches` until its stream has been
/// opened again on a new daemon, and then for `batches` more.
fn learner_role(root: &Path, args: &[String]) -> serde_json::Value {
    let (exp, batches, b, seed) = (
        &args[0],
        args[1].parse::<u64>().unwrap(),
        args[2].parse::<usize>().unwrap(),
        args[3].parse::<u64>().unwrap(),
    );
    let want_offline: i64 = args[4].parse().unwrap();
    let per = args.get(5).is_some_and(|a| a == "per");
    let reconnect = args.iter().any(|a| a == "reconnect");
    // `pace=MS`: a pause after each batch, so that the stream lasts.
    let pace = args
        .iter()
        .find_map(|a| a.strip_prefix("pace="))
        .map(|ms| Duration::from_millis(ms.parse().unwrap()));
    let selectors = if per { Selectors::both(Selector::PRIORITIZED) } else { Selectors::default() };
    let mut stream = open_stream_with(root, exp, b, seed, selectors);
    let (mut off, mut on, mut digest, mut env_steps, mut sent) = (0u64, 0u64, 0u64, 0u64, 0u64);
    let (mut k, mut after) = (0u64, 0u64);
    let until = Instant::now() + WATCHDOG;
    while k < batches || (reconnect && (stream.reconnects == 0 || after < batches)) {
        assert!(Instant::now() < until, "the stream was not opened again on a new daemon");
        let before = stream.reconnects;
        let got = stream.next().unwrap();
        // A resumed experiment counts what its archive holds: the steps of
        // episodes in flight at the crash are no longer counted.
        assert!(
            got.env_steps >= env_steps || stream.reconnects > before,
            "the experiment's env steps went back: {} after {env_steps}",
            got.env_steps
        );
        env_steps = got.env_steps;
        if let Some(p) = pace {
            std::thread::sleep(p);
        }
        after += u64::from(stream.reconnects > 0);
        k += 1;
        off += u64::from(got.offline);
        on += u64::from(got.online);
        digest = digest.wrapping_mul(1_000_003).wrapping_add(check_batch(&got, b, want_offline));
        if per {
            let batch = got.batch().unwrap();
            let (w, _) = batch.array::<f32>("weight").unwrap();
            assert!(w.iter().all(|&x| x > 0.0 && x <= 1.0) && w.contains(&1.0), "weights {w:?}");
            let (src, _) = batch.array::<i32>("source").unwrap();
            let (keys, _) = batch.array::<i64>("key").unwrap();
            let p: Vec<f32> =
                keys.iter().map(|&t| ((t as u64 * 31 + k) % 17) as f32 + 0.5).collect();
            let (src, keys) = (src.to_vec(), keys.to_vec());
            drop(got);
            stream.update_priorities(&src, &keys, &p).unwrap();
            sent += b as u64;
        }
    }
    let mut accounted = 0;
    if per {
        // Updates still waiting for a request were never sent.
        sent -= stream.pending_updates() as u64;
        let control = Control::connect(root).unwrap();
        let until = Instant::now() + WATCHDOG;
        loop {
            let st = control.call(&ControlRequest::Status).unwrap();
            let e = st["experiments"]
                .as_array()
                .unwrap()
                .iter()
                .find(|e| e["name"] == exp.as_str())
                .cloned()
                .unwrap();
            let s = e["streams"]
                .as_array()
                .unwrap()
                .iter()
                .find(|s| s["id"] == stream.info().id)
                .cloned()
                .unwrap();
            let p = &s["priorities"];
            accounted = ["updates", "stale", "unknown", "invalid"]
                .iter()
                .map(|k| p[k].as_u64().unwrap())
                .sum::<u64>();
            if accounted >= sent {
                assert_eq!(p["unknown"].as_u64(), Some(0), "{p}");
                assert!(p["bytes"].as_u64().unwrap() > 0);
                break;
            }
            assert!(
                Instant::now() < until,
                "the daemon accounted for {accounted} of {sent} priority updates"
            );
            std::thread::sleep(Duration::from_millis(5));
        }
    }
    serde_json::json!({
        "offline": off,
        "online": on,
        "digest": digest,
        "env_steps": env_steps,
        "updates_sent": sent,
        "updates_accounted": accounted,
        "reconnects": stream.reconnects,
        "batches": k,
        "remote_copies": stream.remote_copies,
        "lost_queries": stream.lost_queries,
    })
}

fn unix_ms() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_millis() as u64
}

/// args: experiment, run time in ms, batch size, seed, expected offline
/// count: receive and check batches for that long; print when each came.
fn timed_learner_role(root: &Path, args: &[String]) -> serde_json::Value {
    let (exp, ms, b, seed) = (
        &args[0],
        args[1].parse::<u64>().unwrap(),
        args[2].parse::<usize>().unwrap(),
        args[3].parse::<u64>().unwrap(),
    );
    let want_offline: i64 = args[4].parse().unwrap();
    let mut stream = open_stream(root, exp, b, seed);
    let start = unix_ms();
    // Batches received per 100 ms from `start` (a short line: the parent
    // reads the pipe only once this process is done).
    let mut bins = vec![0u64; ms.div_ceil(100) as usize];
    loop {
        let got = stream.next().unwrap();
        check_batch(&got, b, want_offline);
        let k = ((unix_ms() - start) / 100) as usize;
        match bins.get_mut(k) {
            Some(n) => *n += 1,
            None => break,
        }
    }
    serde_json::json!({ "start": start, "bins": bins, "reconnects": stream.reconnects })
}

/// Batches a `timed` learner (its result `v`) received in whole 100 ms
/// bins inside [from, to) (unix ms).
fn batches_within(v: &serde_json::Value, from: u64, to: u64) -> u64 {
    let start = v["start"].as_u64().unwrap();
    v["bins"]
        .as_array()
        .unwrap()
        .iter()
        .enumerate()
        .filter(|(i, _)| {
            let t = start + 100 * *i as u64;
            t >= from && t + 100 <= to
        })
        .map(|(_, n)| n.as_u64().unwrap())
        .sum()
}

/// Every episode each actor sent is in the archive exactly once, byte for byte.
fn check_archive(root: &Path, id: &str, actors: &[(u64, u64)]) -> u64 {
    let a = Archive::open(&archive::archive_dir(root, id)).unwrap();
    let schema = small_schema();
    let records = a.records().unwrap();
    let mut seen = std::collections::HashSet::new();
    for r in &records {
        let ids = a.column_by_name("id").unwrap();
        let first = &ids[(r.first_step * 16) as usize..(r.first_step * 16 + 8) as usize];
        let ep = i64::from_le_bytes(first.try_into().unwrap()) as u64;
        assert!(seen.insert(ep), "episode {ep} twice");
        let want = testing::episode(&schema, ep, r.length, r.end);
        for (c, f) in schema.columns().iter().enumerate() {
            let s = f.stride() as u64;
            assert_eq!(
                &a.column(c)[(r.first_step * s) as usize..((r.first_step + r.length) * s) as usize],
                want.column(c),
                "episode {ep}, {}",
                f.name
            );
        }
    }
    for &(actor, episodes) in actors {
        for e in 0..episodes {
            assert!(seen.contains(&ep_id(actor, e)), "episode {e} of actor {actor} missing");
        }
    }
    records.len() as u64
}

#[test]
fn eight_actors_two_learners_mixed_batches() {
    let root = Root::new();
    let d = Daemon::start(root.path());
    let c = d.control();
    // A prior experiment, archived by two actors.
    c.call(&ControlRequest::CreateExperiment(spec(
        "prior",
        Selection::default(),
        Schedule::OnlineOnly,
    )))
    .unwrap();
    for a in [
        result_of(child("actor", root.path(), &["prior".into(), "100".into(), "8".into()])),
        result_of(child("actor", root.path(), &["prior".into(), "101".into(), "8".into()])),
    ] {
        assert!(a["steps"].as_u64().unwrap() > 0);
    }
    let closed = c.call(&ControlRequest::CloseExperiment { name: "prior".into() }).unwrap();
    let prior_id = closed["archive"].as_str().unwrap().to_string();
    assert_eq!(check_archive(root.path(), &prior_id, &[(100, 8), (101, 8)]), 16);
    // Closing is idempotent (a client whose answer was lost sends it
    // again): a second close answers the first's archive and seal.
    let again = c.call(&ControlRequest::CloseExperiment { name: "prior".into() }).unwrap();
    assert_eq!(
        (&again["archive"], &again["seal"], again["already_closed"].as_bool()),
        (&closed["archive"], &closed["seal"], Some(true)),
        "{again}"
    );
    assert!(closed.get("already_closed").is_none(), "{closed}");
    // The main experiment replays it 50/50; 8 actors and 2 learners at once.
    let sel = Selection {
        sources: vec![SourceSpec {
            archives: ArchiveSelector::Lineage("prior".into()),
            episodes: EpisodeFilter::All,
            weight: None,
        }],
    };
    let created = c
        .call(&ControlRequest::CreateExperiment(spec(
            "main",
            sel,
            Schedule::Constant { ratio: Ratio::HALF },
        )))
        .unwrap();
    let main_id = created["archive"].as_str().unwrap().to_string();
    let actors: Vec<Child> = (0..8u64)
        .map(|k| child("actor", root.path(), &["main".into(), k.to_string(), "10".into()]))
        .collect();
    let learners: Vec<Child> = (0..2u64)
        .map(|k| {
            child(
                "learner",
                root.path(),
                &["main".into(), "40".into(), "64".into(), k.to_string(), "32".into()],
            )
        })
        .collect();
    let mut steps = 0;
    for a in actors {
        steps += result_of(a)["steps"].as_u64().unwrap();
    }
    let mut stamped = Vec::new();
    for l in learners {
        let v = result_of(l);
        assert_eq!((v["offline"].as_u64(), v["online"].as_u64()), (Some(40 * 32), Some(40 * 32)));
        stamped.push(v["env_steps"].as_u64().unwrap());
    }
    let status = c.call(&ControlRequest::Status).unwrap();
    let e = &status["experiments"][0];
    assert_eq!(e["steps_ingested"].as_u64(), Some(steps));
    // Each batch carried the experiment's env steps (transitions: steps
    // less one per episode) at its sampling: online items were there, so
    // some, and never more than the actors sent.
    let transitions = steps - e["episodes"].as_u64().unwrap();
    for s in stamped {
        assert!(s > 0 && s <= transitions, "a batch stamped {s} env steps of {transitions}");
    }
    assert!(e["rejected_chunks"].as_object().unwrap().is_empty(), "{e}");
    assert_eq!(e["realised_offline_share"].as_f64(), Some(0.5));
    c.call(&ControlRequest::CloseExperiment { name: "main".into() }).unwrap();
    let actors: Vec<(u64, u64)> = (0..8).map(|k| (k, 10)).collect();
    assert_eq!(check_archive(root.path(), &main_id, &actors), 80);
    let meta = Archive::open(&archive::archive_dir(root.path(), &main_id)).unwrap();
    assert_eq!(meta.meta().experiment.sources[0].archive_id, prior_id, "lineage recorded");
    let log = d.stop();
    assert!(log.contains("stopped"), "{log}");
}

#[test]
fn killed_actor_learner_and_daemon() {
    let root = Root::new();
    let d = Daemon::start(root.path());
    // A second daemon on the same root refuses, with the reason.
    let second = Command::new(env!("CARGO_BIN_EXE_raed"))
        .args(["start", "--root"])
        .arg(root.path())
        .output()
        .unwrap();
    assert_eq!(second.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&second.stderr).contains("another raed daemon runs"),
        "{second:?}"
    );
    let c = d.control();
    let created = c
        .call(&ControlRequest::CreateExperiment(spec(
            "run",
            Selection::default(),
            Schedule::OnlineOnly,
        )))
        .unwrap();
    let id = created["archive"].as_str().unwrap().to_string();
    // An actor killed with an episode open: the episode ends truncated.
    // (Its second episode, left open, would have ended truncated anyway,
    // so items from it match the reference.)
    assert_eq!(end_of(ep_id(7, 1)), EpisodeEnd::Truncated);
    let mut stalled =
        child("actor", root.path(), &["run".into(), "7".into(), "2".into(), "stall".into()]);
    let mut out = BufReader::new(stalled.stdout.take().unwrap());
    let mut line = String::new();
    while !line.contains("RESULT") {
        line.clear();
        assert!(out.read_line(&mut line).unwrap() > 0, "the stalling actor ended early");
    }
    stalled.kill().unwrap();
    stalled.wait().unwrap();
    // Others go on meanwhile; a learner is killed mid-stream.
    let other = child("actor", root.path(), &["run".into(), "8".into(), "4".into()]);
    let mut learner = child(
        "learner",
        root.path(),
        &["run".into(), "1000000".into(), "16".into(), "1".into(), "-1".into()],
    );
    assert_eq!(result_of(other)["steps"].as_u64().map(|s| s > 0), Some(true));
    learner.kill().unwrap();
    learner.wait().unwrap();
    let until = Instant::now() + WATCHDOG;
    loop {
        let s = match c.call(&ControlRequest::Status) {
            Ok(s) => s,
            Err(e) => {
                let mut d = d;
                let alive = d.child.try_wait().unwrap().is_none();
                panic!(
                    "status failed ({e}); daemon alive: {alive}; log: {}",
                    if alive { String::new() } else { d.stop() }
                );
            }
        };
        let e = &s["experiments"][0];
        if e["episodes_truncated_by_dead_actors"].as_u64() == Some(1)
            && e["streams"].as_array().unwrap().is_empty()
        {
            break;
        }
        assert!(Instant::now() < until, "dead actor or learner not noticed: {e}");
        std::thread::sleep(Duration::from_millis(50));
    }
    // A fresh learner is served.
    let v = result_of(child(
        "learner",
        root.path(),
        &["run".into(), "5".into(), "16".into(), "2".into(), "0".into()],
    ));
    assert_eq!(v["online"].as_u64(), Some(80));
    // The daemon is killed: no committed data lost; a restart that does
    // not resume the experiment recovers and seals its archive.
    drop(c);
    drop(d);
    let d = Daemon::start_with(root.path(), &["--no-resume"]);
    let a = Archive::open(&archive::archive_dir(root.path(), &id)).unwrap();
    assert!(a.is_sealed() && a.seal().unwrap().recovered);
    // Actor 7's first episode and its truncated second, actor 8's four.
    let n = check_archive(root.path(), &id, &[(7, 2), (8, 4)]);
    assert_eq!(n, 6);
    let rec = a.records().unwrap();
    let truncated = rec.iter().filter(|r| r.end == EpisodeEnd::Truncated).count();
    assert!(truncated >= 1);
    // The crashed experiment's archive serves as offline data.
    let c = d.control();
    let sel = Selection {
        sources: vec![SourceSpec {
            archives: ArchiveSelector::Ids(vec![id.clone()]),
            episodes: EpisodeFilter::All,
            weight: None,
        }],
    };
    c.call(&ControlRequest::CreateExperiment(spec("next", sel, Schedule::OfflineOnly))).unwrap();
    let v = result_of(child(
        "learner",
        root.path(),
        &["next".into(), "3".into(), "16".into(), "0".into(), "16".into()],
    ));
    assert_eq!(v["offline"].as_u64(), Some(48));
    drop(c);
    d.stop();
}

#[test]
fn malformed_chunks_are_rejected_whole_with_a_reason() {
    let root = Root::new();
    let d = Daemon::start(root.path());
    let c = d.control();
    c.call(&ControlRequest::CreateExperiment(spec(
        "bad",
        Selection::default(),
        Schedule::OnlineOnly,
    )))
    .unwrap();
    let mut w = ActorWriter::connect(&c, "bad").unwrap();
    let (layout, hash, actor, pid) = w.raw_parts();
    let schema = small_schema();
    let good = |steps: u32, first_pos: u32, ep: u64| -> Vec<u8> {
        let mut buf = vec![0u8; layout.total_len];
        let h = ChunkHeader {
            kind: ChunkKind::Steps,
            schema_hash: hash,
            actor,
            episode: ep,
            first_pos,
            steps,
            capacity: layout.capacity,
            end: ChunkEnd::Open,
            seq: 0,
            pid,
            policy: None,
        };
        h.encode(&mut buf);
        let st = testing::steps(
            &schema,
            5,
            u64::from(first_pos),
            u64::from(first_pos + steps),
            100,
            EpisodeEnd::Truncated,
        );
        for (c, (&off, &s)) in layout.offsets.iter().zip(&layout.strides).enumerate() {
            buf[off..off + steps as usize * s].copy_from_slice(st.column(c));
        }
        buf
    };
    let mut cases: Vec<(&str, Vec<u8>)> = Vec::new();
    cases.push(("malformed header", vec![1, 2, 3]));
    let mut b = good(4, 0, 1);
    b[0] ^= 0xff;
    cases.push(("malformed header", b));
    let mut b = good(4, 0, 1);
    b[8] ^= 1; // schema hash
    cases.push(("wrong schema", b));
    let b = good(4, 0, 1);
    cases.push(("wrong sizes", b[..b.len() - 64].to_vec()));
    let mut b = good(4, 0, 1);
    let rc = schema.column_index("reward").unwrap();
    b[layout.offsets[rc]..layout.offsets[rc] + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    cases.push(("non-finite value", b));
    cases.push(("out of order", good(4, 3, 1)));
    let mut b = good(4, 0, 1);
    b[layout.offsets[layout.offsets.len() - 1]] = 0; // first step without is_first
    cases.push(("invalid steps", b));
    let mut end = vec![0u8; layout.total_len];
    ChunkHeader {
        kind: ChunkKind::End,
        schema_hash: hash,
        actor,
        episode: 99,
        first_pos: 0,
        steps: 0,
        capacity: layout.capacity,
        end: ChunkEnd::Terminal,
        seq: 0,
        pid,
        policy: None,
    }
    .encode(&mut end);
    cases.push(("unknown episode", end));
    for (_, bytes) in &cases {
        w.send_raw(bytes).unwrap();
    }
    let reasons = w.rejections(Duration::from_secs(3));
    let until = Instant::now() + WATCHDOG;
    let e = loop {
        let s = c.call(&ControlRequest::Status).unwrap();
        let e = s["experiments"][0].clone();
        let total: u64 =
            e["rejected_chunks"].as_object().unwrap().values().map(|v| v.as_u64().unwrap()).sum();
        if total == cases.len() as u64 {
            break e;
        }
        assert!(Instant::now() < until, "rejections not counted: {e}");
        std::thread::sleep(Duration::from_millis(20));
    };
    for (kind, _) in &cases {
        assert!(e["rejected_chunks"][kind].as_u64().unwrap() >= 1, "{kind}: {e}");
    }
    assert_eq!(e["steps_ingested"].as_u64(), Some(0), "ring untouched");
    assert_eq!(e["archived_steps"].as_u64(), Some(0), "archive untouched");
    // The reasons reached the sender (those carrying its actor id).
    assert!(reasons.len() >= cases.len() - 2, "{reasons:?}");
    // A good chunk after all that is taken.
    w.send_raw(&good(4, 0, 1)).unwrap();
    let until = Instant::now() + WATCHDOG;
    while c.call(&ControlRequest::Status).unwrap()["experiments"][0]["steps_ingested"].as_u64()
        != Some(4)
    {
        assert!(Instant::now() < until);
        std::thread::sleep(Duration::from_millis(20));
    }
    // A bad chunk inside an open episode ends that episode there, truncated:
    // nothing is left waiting for steps that can never fit.
    let mut bad = good(4, 4, 1);
    let xc = schema.column_index("x").unwrap();
    bad[layout.offsets[xc]..layout.offsets[xc] + 4].copy_from_slice(&f32::INFINITY.to_le_bytes());
    w.send_raw(&bad).unwrap();
    let until = Instant::now() + WATCHDOG;
    loop {
        let e = c.call(&ControlRequest::Status).unwrap()["experiments"][0].clone();
        if e["open_episodes"].as_u64() == Some(0) && e["archived_episodes"].as_u64() == Some(1) {
            assert_eq!(e["archived_steps"].as_u64(), Some(4));
            break;
        }
        assert!(Instant::now() < until, "the open episode was not ended: {e}");
        std::thread::sleep(Duration::from_millis(20));
    }
    // Unknown experiment: the writer is refused with the reason.
    let err = ActorWriter::connect(&c, "nope").err().unwrap().to_string();
    assert!(err.contains("no experiment"), "{err}");
    drop(w);
    drop(c);
    d.stop();
}

/// Lockstep gives the same batch stream, byte for byte (every array of
/// every batch, online items included), run to run and whatever the number
/// of sampler workers gathering it.
/// A prioritized learner updates priorities while four actors ingest: every
/// item matches the data, weights are normalised, and the daemon accounts
/// for every update sent (applied, or dropped and counted).
#[test]
fn a_prioritized_learner_updates_priorities_while_four_actors_ingest() {
    let root = Root::new();
    let d = Daemon::start(root.path());
    let c = d.control();
    c.call(&ControlRequest::CreateExperiment(spec(
        "prior",
        Selection::default(),
        Schedule::OnlineOnly,
    )))
    .unwrap();
    result_of(child("actor", root.path(), &["prior".into(), "100".into(), "8".into()]));
    c.call(&ControlRequest::CloseExperiment { name: "prior".into() }).unwrap();
    let sel = Selection {
        sources: vec![SourceSpec {
            archives: ArchiveSelector::Lineage("prior".into()),
            episodes: EpisodeFilter::All,
            weight: None,
        }],
    };
    c.call(&ControlRequest::CreateExperiment(spec(
        "main",
        sel,
        Schedule::Constant { ratio: Ratio::HALF },
    )))
    .unwrap();
    let actors: Vec<Child> = (0..4u64)
        .map(|k| {
            child(
                "actor",
                root.path(),
                &["main".into(), k.to_string(), "12".into(), "pace=5".into()],
            )
        })
        .collect();
    let learner = child(
        "learner",
        root.path(),
        &["main".into(), "60".into(), "64".into(), "3".into(), "32".into(), "per".into()],
    );
    let v = result_of(learner);
    assert_eq!((v["offline"].as_u64(), v["online"].as_u64()), (Some(60 * 32), Some(60 * 32)));
    assert!(v["updates_sent"].as_u64().unwrap() >= 55 * 64, "{v}");
    for a in actors {
        assert!(result_of(a)["steps"].as_u64().unwrap() > 0);
    }
    drop(c);
    drop(d);
}

/// A stream's priorities saved through the daemon restore onto a new stream
/// of the same experiment; a damaged file refuses the stream, naming it.
#[test]
fn stream_priorities_save_and_restore_through_the_daemon() {
    let root = Root::new();
    let d = Daemon::start(root.path());
    let c = d.control();
    c.call(&ControlRequest::CreateExperiment(spec(
        "prior",
        Selection::default(),
        Schedule::OnlineOnly,
    )))
    .unwrap();
    result_of(child("actor", root.path(), &["prior".into(), "100".into(), "6".into()]));
    c.call(&ControlRequest::CloseExperiment { name: "prior".into() }).unwrap();
    let sel = Selection {
        sources: vec![SourceSpec {
            archives: ArchiveSelector::Lineage("prior".into()),
            episodes: EpisodeFilter::All,
            weight: None,
        }],
    };
    c.call(&ControlRequest::CreateExperiment(spec(
        "main",
        sel,
        Schedule::Constant { ratio: Ratio::HALF },
    )))
    .unwrap();
    result_of(child("actor", root.path(), &["main".into(), "1".into(), "6".into()]));
    let mut s =
        open_stream_with(root.path(), "main", 32, 1, Selectors::both(Selector::PRIORITIZED));
    for k in 0..6u64 {
        let got = s.next().unwrap();
        let b = got.batch().unwrap();
        let (src, keys) = (
            b.array::<i32>("source").unwrap().0.to_vec(),
            b.array::<i64>("key").unwrap().0.to_vec(),
        );
        drop(got);
        let p: Vec<f32> = keys.iter().map(|&t| (t as u64 % 7 + k) as f32 + 0.5).collect();
        s.update_priorities(&src, &keys, &p).unwrap();
    }
    let path = root.path().join("prio.bin");
    let saved = c
        .call(&ControlRequest::SavePriorities { stream: s.info().id, path: path.clone() })
        .unwrap();
    assert!(saved["bytes"].as_u64().unwrap() > 0 && path.exists(), "{saved}");
    assert!(c
        .call(&ControlRequest::SavePriorities { stream: s.info().id, path: "relative.bin".into() })
        .is_err());
    let open = |p: &Path| {
        let spec = StreamSpec {
            experiment: "main".into(),
            sampler: SamplerConfig {
                batch_size: 32,
                item: ItemSpec::nstep(5, 0.9),
                seed: 1,
                selectors: Selectors::both(Selector::PRIORITIZED),
                ..SamplerConfig::default()
            },
            prefetch: 2,
            priorities: Some(p.to_path_buf()),
            held: None,
        };
        BatchStream::open(&c, spec, Duration::from_secs(60))
    };
    let r = open(&path).unwrap();
    assert_eq!(r.info().priorities_restored.as_ref().map(|x| x.online.as_str()), Some("restored"));
    let mut bytes = std::fs::read(&path).unwrap();
    let n = bytes.len();
    bytes[n / 2] ^= 1;
    let bad = root.path().join("bad.bin");
    std::fs::write(&bad, &bytes).unwrap();
    let e = open(&bad).err().expect("a damaged priority file is refused").to_string();
    assert!(e.contains("bad.bin") && e.contains("checksum"), "{e}");
    drop((s, r));
    drop(c);
    drop(d);
}

#[test]
fn lockstep_streams_are_reproducible_with_any_number_of_workers() {
    let run = |workers: &str, per: bool| -> u64 {
        let root = Root::new();
        let d = Daemon::start_with(root.path(), &["--sampler-workers", workers]);
        let c = d.control();
        let mut s = spec("ls", Selection::default(), Schedule::OnlineOnly);
        s.rate = RateLimits {
            min_size_to_sample: 64,
            samples_per_insert: Some(8.0),
            lockstep: true,
            ..RateLimits::default()
        };
        c.call(&ControlRequest::CreateExperiment(s)).unwrap();
        let mut args: Vec<String> = ["ls", "20", "64", "7", "0"].map(String::from).to_vec();
        if per {
            args.push("per".into());
        }
        let learner = child("learner", root.path(), &args);
        let mut actor = child("actor", root.path(), &["ls".into(), "3".into(), "40".into()]);
        let v = result_of(learner);
        // Lockstep holds the actor back once the learner stops asking.
        let _ = actor.kill();
        let _ = actor.wait();
        drop(c);
        drop(d);
        v["digest"].as_u64().unwrap()
    };
    let one = run("1", false);
    assert_eq!(one, run("1", false), "run to run");
    assert_eq!(one, run("4", false), "one worker against four");
    // Prioritized, with the learner's priority updates: the same again.
    let per = run("1", true);
    assert_eq!(per, run("4", true), "prioritized: one worker against four, run to run");
    assert_ne!(per, one);
}

#[test]
fn params_channel_hands_actors_the_newest() {
    use raed_client::ipc::params::{ParamsPublisher, ParamsReader};
    let root = Root::new();
    let d = Daemon::start(root.path());
    let c = d.control();
    c.call(&ControlRequest::CreateExperiment(spec(
        "p",
        Selection::default(),
        Schedule::OnlineOnly,
    )))
    .unwrap();
    let publisher = ParamsPublisher::open(root.path(), "p").unwrap();
    let mut early = ParamsReader::open(root.path(), "p").unwrap();
    assert_eq!(early.latest().unwrap(), None, "nothing published yet: no wait, no value");
    for v in 1..=3u64 {
        publisher.publish(v, &vec![v as u8; 1000 * v as usize]).unwrap();
    }
    // A reader that was there sees the newest; one that joins late too.
    let (v, blob) = early.latest().unwrap().unwrap();
    assert_eq!((v, blob.len(), blob[0]), (3, 3000, 3));
    let mut late = ParamsReader::open(root.path(), "p").unwrap();
    publisher.refresh().unwrap();
    assert_eq!(late.latest().unwrap().map(|(v, _)| v), Some(3));
    assert_eq!(late.latest().unwrap(), None, "nothing new since");
    assert!(ParamsReader::open(root.path(), "nope").is_err());
    drop(c);
    d.stop();
}

#[test]
fn command_line_drives_the_daemon() {
    let root = Root::new();
    let d = Daemon::start(root.path());
    let raed = |args: &[&str]| {
        let out = Command::new(env!("CARGO_BIN_EXE_raed"))
            .arg("--root")
            .arg(root.path())
            .args(args)
            .output()
            .unwrap();
        (
            out.status.code(),
            String::from_utf8_lossy(&out.stdout).into_owned()
                + &String::from_utf8_lossy(&out.stderr),
        )
    };
    let (code, out) = raed(&[
        "experiment",
        "create",
        "cli",
        "--schema",
        "id:i64[2],x:f32[3],img:u8[4,4,3];action:f32[2]",
        "--ring-capacity",
        "1000",
        "--tag",
        "t1",
    ]);
    assert_eq!(code, Some(0), "{out}");
    assert!(out.contains("\"archive\""), "{out}");
    let (code, out) = raed(&["experiment", "create", "cli", "--schema", "x:f32[1];action:f32[1]"]);
    assert_eq!(code, Some(2), "a second experiment of that name is refused: {out}");
    assert!(out.contains("exists"), "{out}");
    let (code, out) = raed(&[
        "experiment",
        "create",
        "bad",
        "--schema",
        "x:f32[1];action:f32[1]",
        "--samples-per-insert",
        "1e-9",
    ]);
    assert_eq!(code, Some(2), "{out}");
    assert!(out.contains("samples_per_insert"), "{out}");
    // A ratio with nothing to mix in is refused, not ignored.
    let (code, out) = raed(&[
        "experiment",
        "create",
        "bad",
        "--schema",
        "x:f32[1];action:f32[1]",
        "--ratio",
        "1/2",
    ]);
    assert_eq!(code, Some(2), "{out}");
    assert!(out.contains("--offline"), "{out}");
    result_of(child("actor", root.path(), &["cli".into(), "1".into(), "3".into()]));
    let (code, out) = raed(&["status"]);
    assert_eq!(code, Some(0), "{out}");
    assert!(out.contains("experiment cli") && out.contains("steps"), "{out}");
    // Where the daemon's faces write: TensorBoard files by default.
    let tb = root.path().join("tensorboard");
    assert!(out.contains(&format!("TensorBoard files in {}", tb.display())), "{out}");
    let (code, out) = raed(&["status", "--json"]);
    assert_eq!(code, Some(0));
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let steps: u64 = (0..3).map(|e| len_of(ep_id(1, e))).sum();
    assert_eq!(v["experiments"][0]["steps_ingested"].as_u64(), Some(steps));
    let (code, out) = raed(&["experiment", "list"]);
    assert_eq!((code, out.contains("\"cli\"")), (Some(0), true), "{out}");
    let (code, out) = raed(&["experiment", "close", "cli"]);
    assert_eq!(code, Some(0), "{out}");
    assert!(out.contains("\"episodes\": 3"), "{out}");
    d.stop();
    // With no daemon, the commands say so.
    let (code, out) = raed(&["status"]);
    assert_eq!(code, Some(2));
    assert!(out.contains("no raed daemon"), "{out}");
}

/// A writer that syncs or closes after its experiment was closed, every
/// episode of it archived, is answered from what the experiment took and
/// archived: its close passes (before, it failed with "no experiment").
#[test]
fn a_writer_closing_after_its_experiment_closed_is_told_its_episodes_are_archived() {
    let root = Root::new();
    let d = Daemon::start(root.path());
    let c = d.control();
    c.call(&ControlRequest::CreateExperiment(spec(
        "late",
        Selection::default(),
        Schedule::OnlineOnly,
    )))
    .unwrap();
    let mut w = ActorWriter::connect(&c, "late").unwrap();
    let schema = w.schema().clone();
    let mut vals = Vec::new();
    let ep = ep_id(3, 0);
    for s in 0..len_of(ep) {
        testing::step_values(&schema, ep, s, &mut vals);
        let refs: Vec<&[u8]> = vals.iter().map(Vec::as_slice).collect();
        w.append_step(&refs).unwrap();
    }
    w.end_episode(EpisodeEnd::Terminal).unwrap();
    w.sync().unwrap();
    let closed = c.call(&ControlRequest::CloseExperiment { name: "late".into() }).unwrap();
    w.close().unwrap();
    let id = closed["archive"].as_str().unwrap();
    assert_eq!(check_archive(root.path(), id, &[(3, 1)]), 1);
    d.stop();
}

/// A rate limit that admits fewer steps than the writers send shares them
/// out: two actors held back by one slow learner progress together (before,
/// the daemon always took the first publisher's chunks first, and a second
/// actor waited until the first was done; on a slow pixel learner it gave
/// up after a minute).
#[test]
fn a_rate_limit_shares_ingest_among_writers() {
    let root = Root::new();
    let d = Daemon::start(root.path());
    let c = d.control();
    let mut s = spec("fair", Selection::default(), Schedule::OnlineOnly);
    // Each batch of 8 lets 2 steps in, past a slack of 32 steps.
    s.rate = RateLimits {
        min_size_to_sample: 16,
        samples_per_insert: Some(4.0),
        error_buffer: 128.0,
        max_wait_ms: 500,
        ..RateLimits::default()
    };
    c.call(&ControlRequest::CreateExperiment(s)).unwrap();
    let mut actors: Vec<Child> = (1..=2)
        .map(|a| {
            child(
                "actor",
                root.path(),
                &["fair".into(), a.to_string(), "60".into(), "wait=2".into()],
            )
        })
        .collect();
    let spec = StreamSpec {
        experiment: "fair".into(),
        sampler: SamplerConfig {
            batch_size: 8,
            item: ItemSpec::nstep(1, 0.9),
            seed: 1,
            ..SamplerConfig::default()
        },
        prefetch: 1,
        priorities: None,
        held: None,
    };
    let mut stream = BatchStream::open(&c, spec, WATCHDOG).unwrap();
    let until = Instant::now() + WATCHDOG;
    let mut shares = None;
    while actors.iter_mut().any(|a| a.try_wait().unwrap().is_none()) {
        assert!(Instant::now() < until, "the actors ran past the watchdog");
        match stream.next() {
            Ok(b) => drop(b),
            // Once both actors' last steps are in, sampling waits for
            // inserts that never come: ask again while an actor runs.
            Err(raed_client::ipc::IpcError::NoBatch { status, .. }) if status.is_transient() => {}
            Err(e) => panic!("{e}"),
        }
        let finished = actors.iter_mut().filter_map(|a| a.try_wait().unwrap()).count();
        if finished > 0 && shares.is_none() {
            // The moment the first is done: how far the other got.
            let status = c.call(&ControlRequest::Status).unwrap();
            let chunks: Vec<u64> = status["experiments"][0]["last_chunk_by_actor"]
                .as_object()
                .unwrap()
                .values()
                .map(|v| v.as_u64().unwrap())
                .collect();
            shares = Some(chunks);
        }
    }
    let chunks = shares.unwrap();
    assert_eq!(chunks.len(), 2, "{chunks:?}");
    let (lo, hi) = (chunks.iter().min().unwrap(), chunks.iter().max().unwrap());
    // Round-robin keeps them within a few chunks; the old order left the
    // second with at most its 32-chunk window.
    assert!(3 * lo >= 2 * hi, "chunks taken per actor when the first finished: {chunks:?}");
    for a in actors {
        let r = result_of(a);
        assert!(r["steps"].as_u64().unwrap() > 0, "{r}");
    }
    drop(c);
    d.stop();
}

/// Eight actors, four learner streams and four sampler workers at once,
/// on a ring that wraps while they sample: every item of every batch
/// matches what the actors wrote (and the archive holds every episode once);
/// a learner stopped with SIGSTOP for seconds does not slow the other three
/// below half their rate before it (its requests simply wait).
#[test]
fn eight_actors_four_streams_four_workers_and_a_stopped_learner() {
    let root = Root::new();
    let d = Daemon::start_with(root.path(), &["--sampler-workers", "4"]);
    let c = d.control();
    c.call(&ControlRequest::CreateExperiment(spec(
        "prior",
        Selection::default(),
        Schedule::OnlineOnly,
    )))
    .unwrap();
    result_of(child("actor", root.path(), &["prior".into(), "100".into(), "12".into()]));
    c.call(&ControlRequest::CloseExperiment { name: "prior".into() }).unwrap();
    let sel = Selection {
        sources: vec![SourceSpec {
            archives: ArchiveSelector::Lineage("prior".into()),
            episodes: EpisodeFilter::All,
            weight: None,
        }],
    };
    let mut s = spec("stress", sel, Schedule::Constant { ratio: Ratio::HALF });
    s.ring_capacity = 4000;
    let id = c.call(&ControlRequest::CreateExperiment(s)).unwrap()["archive"]
        .as_str()
        .unwrap()
        .to_string();
    let actors: Vec<Child> = (0..8u64)
        .map(|k| {
            child(
                "actor",
                root.path(),
                &["stress".into(), k.to_string(), "150".into(), "pace=10".into()],
            )
        })
        .collect();
    // Learners start once there is online data.
    let until = Instant::now() + WATCHDOG;
    while c.call(&ControlRequest::Status).unwrap()["experiments"][0]["steps_ingested"]
        .as_u64()
        .unwrap_or(0)
        < 500
    {
        assert!(Instant::now() < until, "no data arrived");
        std::thread::sleep(Duration::from_millis(20));
    }
    let learners: Vec<Child> = (0..4u64)
        .map(|k| {
            child(
                "timed",
                root.path(),
                &["stress".into(), "9000".into(), "64".into(), k.to_string(), "32".into()],
            )
        })
        .collect();
    std::thread::sleep(Duration::from_secs(3));
    let stopped_at = unix_ms();
    // SAFETY: signalling our own child.
    unsafe { libc::kill(learners[0].id() as i32, libc::SIGSTOP) };
    std::thread::sleep(Duration::from_secs(3));
    let resumed_at = unix_ms();
    // SAFETY: as above.
    unsafe { libc::kill(learners[0].id() as i32, libc::SIGCONT) };
    let window = resumed_at - stopped_at;
    let mut rates = Vec::new();
    for (k, l) in learners.into_iter().enumerate() {
        let v = result_of(l);
        rates.push((
            k,
            batches_within(&v, stopped_at - window, stopped_at),
            batches_within(&v, stopped_at, resumed_at),
        ));
    }
    for &(k, before, during) in &rates[1..] {
        assert!(before > 0, "learner {k} received nothing before the stop: {rates:?}");
        assert!(
            2 * during >= before,
            "learner {k} slowed below half its rate while learner 0 was \
            stopped (batches before, during): {rates:?}"
        );
    }
    let mut steps = 0;
    for a in actors {
        steps += result_of(a)["steps"].as_u64().unwrap();
    }
    assert!(steps > 4000, "the ring wrapped: {steps} steps into 4000 slots");
    let e = c.call(&ControlRequest::Status).unwrap()["experiments"][0].clone();
    assert!(e["rejected_chunks"].as_object().unwrap().is_empty(), "{e}");
    c.call(&ControlRequest::CloseExperiment { name: "stress".into() }).unwrap();
    let actors: Vec<(u64, u64)> = (0..8).map(|k| (k, 150)).collect();
    assert_eq!(check_archive(root.path(), &id, &actors), 8 * 150);
    drop(c);
    d.stop();
}

/// Streams share the daemon's mappings of an archive: three streams
/// replaying one archive map its files no more often than one stream does
/// (before, every stream mapped every selected archive again). The
/// daemon maps every file here (`--archive-resident-kib 0`): this small
/// archive would be read into memory otherwise.
#[test]
fn streams_share_the_daemons_archive_mappings() {
    let root = Root::new();
    let d = Daemon::start_with(root.path(), &["--archive-resident-kib", "0"]);
    let c = d.control();
    c.call(&ControlRequest::CreateExperiment(spec(
        "prior",
        Selection::default(),
        Schedule::OnlineOnly,
    )))
    .unwrap();
    result_of(child("actor", root.path(), &["prior".into(), "100".into(), "6".into()]));
    let id = c.call(&ControlRequest::CloseExperiment { name: "prior".into() }).unwrap()["archive"]
        .as_str()
        .unwrap()
        .to_string();
    let sel = Selection {
        sources: vec![SourceSpec {
            archives: ArchiveSelector::Ids(vec![id.clone()]),
            episodes: EpisodeFilter::All,
            weight: None,
        }],
    };
    c.call(&ControlRequest::CreateExperiment(spec("replay", sel, Schedule::OfflineOnly))).unwrap();
    let maps = || {
        std::fs::read_to_string(format!("/proc/{}/maps", d.child.id()))
            .unwrap()
            .lines()
            .filter(|l| l.contains(&id))
            .count()
    };
    let open = || open_stream(root.path(), "replay", 16, 1);
    let mut one = open();
    one.next().unwrap();
    let with_one = maps();
    assert!(with_one > 0, "the archive is mapped");
    let mut more: Vec<BatchStream> = (0..2).map(|_| open()).collect();
    for s in &mut more {
        s.next().unwrap();
    }
    assert_eq!(maps(), with_one, "three streams map the archive as often as one");
    assert_eq!(
        c.call(&ControlRequest::Status).unwrap()["daemon"]["archives_mapped"].as_u64(),
        Some(1)
    );
    drop((one, more));
    drop(c);
    d.stop();
}

/// Actors and learners of a daemon killed with SIGKILL notice within
/// seconds (about 1 s here) and exit with the reason, instead of waiting
/// out their timeouts.
#[test]
fn a_killed_daemon_is_noticed_by_its_actors_and_learners() {
    let root = Root::new();
    let mut d = Daemon::start(root.path());
    let c = d.control();
    c.call(&ControlRequest::CreateExperiment(spec(
        "dead",
        Selection::default(),
        Schedule::OnlineOnly,
    )))
    .unwrap();
    drop(c);
    // They wait a second for a new daemon, then give up.
    let env = [("RAED_RECONNECT_S", "1")];
    let actor = child_with_env(
        "actor",
        root.path(),
        &["dead".into(), "3".into(), "100000".into(), "pace=20".into()],
        &env,
    );
    let learner = child_with_env(
        "learner",
        root.path(),
        &["dead".into(), "100000000".into(), "8".into(), "1".into(), "-1".into()],
        &env,
    );
    // Both under way: data in, a batch out.
    let until = Instant::now() + WATCHDOG;
    loop {
        let s = d.control().call(&ControlRequest::Status).unwrap();
        if s["experiments"][0]["batches_served"].as_u64().unwrap_or(0) > 0 {
            break;
        }
        assert!(Instant::now() < until, "nothing happened: {s}");
        std::thread::sleep(Duration::from_millis(20));
    }
    d.child.kill().unwrap();
    d.child.wait().unwrap();
    // The promise is 2 s; the bound leaves room for a loaded machine and
    // stays far below the clients' 20-60 s timeouts.
    let killed = Instant::now();
    for (name, mut kid) in [("actor", actor), ("learner", learner)] {
        let status = common::wait_within(&mut kid, Duration::from_secs(8));
        eprintln!("the {name} exited {:?} after the daemon's death", killed.elapsed());
        assert!(!status.success(), "the {name} cannot have finished its work");
    }
}

/// A daemon killed with SIGKILL while actors publish and a learner samples,
/// and a new one started on the root: it resumes the experiment in the
/// same archive, the actors reconnect and send again what the dead daemon
/// had not archived, the learner's stream opens again and its items still
/// match the data. At the close, every episode of every actor is in the
/// archive exactly once, with its values.
#[test]
fn a_restarted_daemon_resumes_the_experiment_and_its_clients_reconnect() {
    let root = Root::new();
    let mut d = Daemon::start(root.path());
    let c = d.control();
    let created = c
        .call(&ControlRequest::CreateExperiment(spec(
            "re",
            Selection::default(),
            Schedule::OnlineOnly,
        )))
        .unwrap();
    let id = created["archive"].as_str().unwrap().to_string();
    drop(c);
    let actors: Vec<(u64, Child)> = (0..3u64)
        .map(|a| {
            (
                a,
                child(
                    "actor",
                    root.path(),
                    &["re".into(), a.to_string(), "120".into(), "pace=15".into()],
                ),
            )
        })
        .collect();
    let learner = child(
        "learner",
        root.path(),
        &["re".into(), "40".into(), "16".into(), "5".into(), "-1".into(), "reconnect".into()],
    );
    let until = Instant::now() + WATCHDOG;
    loop {
        let s = d.control().call(&ControlRequest::Status).unwrap();
        let e = &s["experiments"][0];
        if e["episodes"].as_u64().unwrap_or(0) >= 30
            && e["batches_served"].as_u64().unwrap_or(0) > 0
        {
            break;
        }
        assert!(Instant::now() < until, "nothing happened: {s}");
        std::thread::sleep(Duration::from_millis(20));
    }
    d.child.kill().unwrap();
    d.child.wait().unwrap();
    let d = Daemon::start(root.path());
    let v = result_of(learner);
    assert_eq!(v["reconnects"].as_u64(), Some(1), "{v}");
    for (a, kid) in actors {
        let r = result_of(kid);
        assert_eq!(r["reconnects"].as_u64(), Some(1), "actor {a}: {r}");
    }
    let c = d.control();
    let s = c.call(&ControlRequest::Status).unwrap();
    let closed = c.call(&ControlRequest::CloseExperiment { name: "re".into() }).unwrap();
    assert_eq!(
        closed["archive"].as_str(),
        Some(id.as_str()),
        "the experiment went on in its archive"
    );
    let n = check_archive(root.path(), &id, &[(0, 120), (1, 120), (2, 120)]);
    assert_eq!(n, 360, "{s}");
    let a = Archive::open(&archive::archive_dir(root.path(), &id)).unwrap();
    assert!(a.is_sealed() && !a.seal().unwrap().recovered);
    assert!(a.records().unwrap().iter().all(|r| r.origin != 0));
    assert!(
        !root.path().join("live").join(format!("{id}.json")).exists(),
        "the live record outlived the seal"
    );
    drop(c);
    d.stop();
}

/// A uid with no account: what another local user of the workstation runs as.
const OTHER_UID: u32 = 61_234;

/// Runs `program args` as [`OTHER_UID`].
fn as_other_user(program: &str, args: &[&std::ffi::OsStr]) -> std::process::Output {
    use std::os::unix::process::CommandExt;
    Command::new(program)
        .args(args)
        .uid(OTHER_UID)
        .gid(OTHER_UID)
        .env("HOME", "/tmp")
        .output()
        .unwrap()
}

/// `raed start` refuses a root another user could change under it: one of
/// another user's, one writable by others, one under a directory writable
/// by others; each refusal names the fix (issue 36, item 8: before, a root
/// of another user's with mode 0777 was taken without a word).
#[test]
fn a_root_others_can_change_is_refused_naming_the_fix() {
    use std::os::unix::fs::PermissionsExt;
    let base = Root::new();
    let start = |root: &Path| {
        let mut child = Command::new(env!("CARGO_BIN_EXE_raed"))
            .args(["start", "--root"])
            .arg(root)
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let status = common::wait_within(&mut child, WATCHDOG);
        let mut err = String::new();
        std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut err).unwrap();
        (status.code(), err)
    };
    let mode = |p: &Path, m: u32| std::fs::set_permissions(p, std::fs::Permissions::from_mode(m));
    let open = base.path().join("open");
    std::fs::create_dir(&open).unwrap();
    mode(&open, 0o777).unwrap();
    let (code, err) = start(&open);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("writable by others") && err.contains("chmod go-w"), "{err}");
    // Under a directory others can write (not the superuser's sticky /tmp).
    let inner = open.join("root");
    std::fs::create_dir(&inner).unwrap();
    mode(&inner, 0o700).unwrap();
    let (code, err) = start(&inner);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains(&format!("{} is writable by others", open.display())), "{err}");
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } == 0 {
        let theirs = base.path().join("theirs");
        std::fs::create_dir(&theirs).unwrap();
        mode(&theirs, 0o700).unwrap();
        std::os::unix::fs::chown(&theirs, Some(OTHER_UID), Some(OTHER_UID)).unwrap();
        let (code, err) = start(&theirs);
        assert_eq!(code, Some(2), "{err}");
        assert!(
            err.contains(&format!("belongs to uid {OTHER_UID}")) && err.contains("chown"),
            "{err}"
        );
    } else {
        eprintln!("(a root of another user's: skipped, chown needs root; CI runs as root)");
    }
    // Nothing was made in the refused roots.
    assert!(!open.join("daemon.lock").exists() && !inner.join("daemon.lock").exists());
}

/// Every path under `dir` (itself included), not following links.
fn walk(dir: &Path, out: &mut Vec<PathBuf>) {
    out.push(dir.to_path_buf());
    for e in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        match e.file_type() {
            Ok(t) if t.is_dir() => walk(&e.path(), out),
            _ => out.push(e.path()),
        }
    }
}

/// Another local user can neither read, write nor deny service: not before
/// the owner's first daemon (the root's names cannot be predicted), not
/// while it runs (every file raed and iceoryx2 make is owner-only or under
/// the owner-only runtime directory), not across a restart; and what it is
/// refused is told as a permission problem. Needs root to act as the other
/// user (CI runs as root); elsewhere it says so and passes.
#[test]
fn another_local_user_can_neither_read_write_nor_deny_service() {
    use std::os::unix::fs::{DirBuilderExt, PermissionsExt};
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } != 0 {
        eprintln!("skipped: acting as a second user needs root (CI runs as root)");
        return;
    }
    let base = Root::new();
    std::fs::set_permissions(base.path(), std::fs::Permissions::from_mode(0o755)).unwrap();
    // A root others can list, as an existing root may be.
    let root = base.path().join("root");
    std::fs::DirBuilder::new().mode(0o755).create(&root).unwrap();
    let raed = env!("CARGO_BIN_EXE_raed");
    let shm_before: std::collections::HashSet<_> =
        std::fs::read_dir("/dev/shm").unwrap().flatten().map(|e| e.path()).collect();

    // Before the owner's first daemon: the other user tries to take the root.
    let out = as_other_user(raed, &["--root".as_ref(), root.as_os_str(), "start".as_ref()]);
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("Permission denied"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );

    let d = Daemon::start(&root);
    let c = d.control();
    c.call(&ControlRequest::CreateExperiment(spec(
        "mine",
        Selection::default(),
        Schedule::OnlineOnly,
    )))
    .unwrap();
    let mut w = ActorWriter::connect(&c, "mine").unwrap();
    let schema = w.schema().clone();
    let mut vals = Vec::new();
    for s in 0..len_of(1) {
        testing::step_values(&schema, 1, s, &mut vals);
        let refs: Vec<&[u8]> = vals.iter().map(Vec::as_slice).collect();
        w.append_step(&refs).unwrap();
    }
    w.end_episode(end_of(1)).unwrap();
    w.sync().unwrap();

    // While it runs, with an actor connected: the other user's client is
    // told it lacks permission, not an iceoryx2 error.
    for cmd in [&["status"][..], &["archives", "list"], &["archives", "verify"]] {
        let mut args: Vec<&std::ffi::OsStr> = vec!["--root".as_ref(), root.as_os_str()];
        args.extend(cmd.iter().map(std::ffi::OsStr::new));
        let out = as_other_user(raed, &args);
        let text = format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(!out.status.success(), "{cmd:?} as another user succeeded: {text}");
        assert!(text.to_lowercase().contains("permission denied"), "{cmd:?}: {text}");
        assert!(
            !text.contains("damaged:")
                && !text.contains("DAMAGED")
                && !text.contains("InternalError"),
            "{cmd:?}: {text}"
        );
    }
    // Every file of the root, of its runtime directory and new in /dev/shm:
    // the other user can open none for reading or writing, nor make a file
    // in any of its folders.
    let runtime = raed_client::ipc::runtime(&root).unwrap();
    let mut paths = Vec::new();
    walk(&runtime.dir, &mut paths);
    walk(&root, &mut paths);
    // (The daemon's log is this test's file, made by its harness.)
    paths.retain(|p| p.file_name() != Some("daemon.log".as_ref()));
    paths.extend(
        std::fs::read_dir("/dev/shm")
            .unwrap()
            .flatten()
            .map(|e| e.path())
            .filter(|p| !shm_before.contains(p)),
    );
    assert!(paths.len() > 20, "too few files to mean anything: {paths:?}");
    // (Files of tests running beside this one may vanish meanwhile: the
    // writes never create.)
    let script = r#"for f; do
        if [ -d "$f" ]; then
            ls "$f" >/dev/null 2>&1 && [ "$f" != "$RAED_ROOT" ] && echo "listed $f"
            touch "$f/intruder" 2>/dev/null && echo "created in $f"
        else
            cat "$f" >/dev/null 2>&1 && echo "read $f"
            dd if=/dev/null of="$f" conv=notrunc,nocreat status=none 2>/dev/null && echo "opened for writing $f"
        fi
    done; true"#;
    let mut args: Vec<&std::ffi::OsStr> = vec!["-c".as_ref(), script.as_ref(), "sh".as_ref()];
    args.extend(paths.iter().map(|p| p.as_os_str()));
    use std::os::unix::process::CommandExt;
    let out = Command::new("sh")
        .args(&args)
        .env("RAED_ROOT", &root)
        .uid(OTHER_UID)
        .gid(OTHER_UID)
        .output()
        .unwrap();
    let found = String::from_utf8_lossy(&out.stdout);
    assert!(found.trim().is_empty(), "another user reached the owner's files:\n{found}");

    // The owner's root still serves: a new client and actor, and a daemon
    // started again on it.
    w.close().unwrap();
    c.call(&ControlRequest::CloseExperiment { name: "mine".into() }).unwrap();
    drop(c);
    d.stop();
    let d = Daemon::start(&root);
    let c = d.control();
    c.call(&ControlRequest::CreateExperiment(spec(
        "again",
        Selection::default(),
        Schedule::OnlineOnly,
    )))
    .unwrap();
    assert_eq!(
        c.call(&ControlRequest::Status).unwrap()["experiments"].as_array().unwrap().len(),
        1
    );
    drop(c);
    d.stop();
    raed_client::ipc::remove_runtime_of(&root).unwrap();
}

/// A small filesystem (tmpfs) mounted for a test, unmounted on drop.
struct Mounted(PathBuf);

impl Mounted {
    /// None where mounting is not permitted (not root, no CAP_SYS_ADMIN).
    fn tmpfs(at: &Path, size: &str) -> Option<Mounted> {
        std::fs::create_dir_all(at).unwrap();
        let st = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size},mode=0700"), "tmpfs"])
            .arg(at)
            .status()
            .ok()?;
        st.success().then(|| Mounted(at.to_path_buf()))
    }
}

impl Drop for Mounted {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.0).status();
    }
}

/// Fills the filesystem of `dir` to the last page with `dir/filler`.
fn fill(dir: &Path) {
    use std::io::Write;
    let mut f = std::fs::File::create(dir.join("filler")).unwrap();
    for chunk in [1 << 20, 4096, 512] {
        let buf = vec![7u8; chunk];
        while f.write_all(&buf).is_ok() {}
    }
}

/// The bytes free to an unprivileged writer on the filesystem of `dir`.
fn room(dir: &Path) -> u64 {
    let c = std::ffi::CString::new(dir.as_os_str().as_encoded_bytes()).unwrap();
    // SAFETY: statvfs is plain integers, for which all zeros is a value.
    let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
    // SAFETY: a NUL-terminated path, and a struct statvfs to write.
    let rc = unsafe { libc::statvfs(c.as_ptr(), &mut st) };
    assert_eq!(rc, 0, "statvfs {}", dir.display());
    st.f_bavail as u64 * st.f_frsize as u64
}

/// Removes `dir/filler` and waits until the filesystem has its room back.
/// (A process another test forks while the filler is open holds it until
/// its exec; the pages come back only then.)
fn unfill(dir: &Path) {
    let filler = dir.join("filler");
    let want = std::fs::metadata(&filler).unwrap().len() & !4095;
    std::fs::remove_file(&filler).unwrap();
    let until = Instant::now() + WATCHDOG;
    while room(dir) < want {
        assert!(
            Instant::now() < until,
            "{} bytes free after removing a filler of {want}",
            room(dir)
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// Publishes episodes `from..from + n` and asks for a flush barrier.
fn publish(w: &mut ActorWriter, from: u64, n: u64) -> Result<(), raed_client::ipc::IpcError> {
    let schema = w.schema().clone();
    let mut vals = Vec::new();
    for ep in from..from + n {
        for s in 0..len_of(ep) {
            testing::step_values(&schema, ep, s, &mut vals);
            let refs: Vec<&[u8]> = vals.iter().map(Vec::as_slice).collect();
            w.append_step(&refs)?;
        }
        w.end_episode(end_of(ep))?;
    }
    w.sync()
}

/// A full disk under the root: control and status still answer (every
/// process meets under /dev/shm, not on the full disk); the episodes that
/// find no room are lost and said lost (flush barriers fail, status
/// counts them, the log has a few lines, not one per episode); once there
/// is room again the archive takes episodes and its error clears; a close
/// whose seal fails leaves the archive known to the daemon, and a second
/// close seals it. Needs root to mount a small filesystem (CI runs as
/// root); elsewhere it says so and passes.
#[test]
fn a_full_disk_cuts_no_client_off_and_loses_only_what_finds_no_room() {
    let base = Root::new();
    let root = base.path().join("small");
    let Some(_mount) = Mounted::tmpfs(&root, "4m") else {
        eprintln!("skipped: mounting a small filesystem needs root (CI runs as root)");
        return;
    };
    let log = base.path().join("daemon.log");
    let d = Daemon::start_logging_to(&root, &log, &[]);
    let c = d.control();
    c.call(&ControlRequest::CreateExperiment(spec(
        "full",
        Selection::default(),
        Schedule::OnlineOnly,
    )))
    .unwrap();
    let mut w = ActorWriter::connect(&c, "full").unwrap();
    let exp = |c: &Control| c.call(&ControlRequest::Status).unwrap()["experiments"][0].clone();
    publish(&mut w, 0, 5).unwrap();
    assert_eq!(exp(&c)["archived_episodes"], 5);

    fill(&root);
    let e = publish(&mut w, 100, 40).unwrap_err().to_string();
    assert!(e.contains("lost") && e.contains("space"), "{e}");
    // (The barrier fails at the first loss; the writer goes on through
    // the queue. Pages the files already had take a few episodes.)
    let until = Instant::now() + WATCHDOG;
    let s = loop {
        let s = exp(&c);
        if s["archive_backlog_bytes"] == 0 {
            break s;
        }
        assert!(Instant::now() < until, "the archive writer does not drain: {s}");
        std::thread::sleep(Duration::from_millis(20));
    };
    let (archived, lost) =
        (s["archived_episodes"].as_u64().unwrap(), s["archive_lost_episodes"].as_u64().unwrap());
    assert!(archived >= 5 && lost > 20 && archived + lost == 45, "{s}");
    assert!(s["archive_error"].as_str().is_some_and(|e| e.contains("space")), "{s}");
    // No acknowledgement passed a loss no barrier had reported: the
    // writer's `archived_through` stops before its first lost episode
    // (before, the daemon said lost episodes were archived, and the
    // writer let go of their copies).
    let told = w.archived_through().map_or(0, |e| e + 1);
    assert!(told <= archived, "the writer was told {told} episodes are archived, of {archived}");
    // Clients on the full disk: a new control client, the command line.
    let out = Command::new(env!("CARGO_BIN_EXE_raed"))
        .arg("--root")
        .arg(&root)
        .arg("status")
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && text.contains("ARCHIVE FAILING"),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let lines = std::fs::read_to_string(&log)
        .unwrap()
        .lines()
        .filter(|l| l.contains("could not be archived"))
        .count();
    assert!((1..=3).contains(&lines), "{lines} log lines for {lost} lost episodes");

    // Room again: the archive takes episodes, its error clears.
    unfill(&root);
    publish(&mut w, 200, 5).unwrap();
    let s = exp(&c);
    assert_eq!(s["archived_episodes"].as_u64().unwrap(), archived + 5, "{s}");
    assert!(s["archive_error"].is_null(), "{s}");
    assert_eq!(s["archive_lost_episodes"].as_u64().unwrap(), lost, "{s}");
    w.close().unwrap();

    // A close on a full disk: the seal fails, the daemon keeps the archive.
    fill(&root);
    let e =
        c.call(&ControlRequest::CloseExperiment { name: "full".into() }).unwrap_err().to_string();
    assert!(e.contains("could not be sealed"), "{e}");
    let st = c.call(&ControlRequest::Status).unwrap();
    assert_eq!(st["unsealed"][0]["name"], "full", "{st}");
    unfill(&root);
    let v = c.call(&ControlRequest::CloseExperiment { name: "full".into() }).unwrap();
    assert_eq!(v["seal"]["episodes"].as_u64().unwrap(), archived + 5, "{v}");
    assert!(c.call(&ControlRequest::Status).unwrap()["unsealed"].as_array().unwrap().is_empty());
    let dir = archive::list_archive_dirs(&root).unwrap().pop().unwrap();
    let a = Archive::open(&dir).unwrap();
    assert!(a.is_sealed());
    assert_eq!(a.episodes(), archived + 5);
    assert!(archive::verify(&dir).ok());
    drop(c);
    d.stop();
    raed_client::ipc::remove_runtime_of(&root).unwrap();
}

/// The episode ids (step 0's `id`) an archive holds.
fn archived_ids(dir: &Path) -> std::collections::HashSet<u64> {
    let a = Archive::open(dir).unwrap();
    let ids = a.column_by_name("id").unwrap();
    ids.chunks_exact(16)
        .filter(|b| i64::from_le_bytes(b[8..16].try_into().unwrap()) == 0)
        .map(|b| i64::from_le_bytes(b[..8].try_into().unwrap()) as u64)
        .collect()
}

/// Every episode whose flush barrier passed is in the sealed archive, with
/// many writers each syncing after every episode while the disk fills and
/// empties again: a barrier spanning a lost episode of its writer fails,
/// however close the loss came before the barrier (issue 36, item 1).
/// Needs root to mount a small filesystem, as the test above.
#[test]
fn every_episode_a_barrier_acknowledged_on_a_filling_disk_is_archived() {
    let base = Root::new();
    let root = base.path().join("small");
    let Some(_mount) = Mounted::tmpfs(&root, "4m") else {
        eprintln!("skipped: mounting a small filesystem needs root (CI runs as root)");
        return;
    };
    let d = Daemon::start_logging_to(&root, &base.path().join("daemon.log"), &[]);
    let c = d.control();
    let name = "filling";
    c.call(&ControlRequest::CreateExperiment(spec(
        name,
        Selection::default(),
        Schedule::OnlineOnly,
    )))
    .unwrap();
    const WRITERS: u64 = 4;
    // Phases: room, a full disk, room again; the main thread turns them.
    let phases = std::sync::Arc::new(std::sync::Barrier::new(WRITERS as usize + 1));
    let per_phase = [10u64, 40, 10];
    let writers: Vec<_> = (0..WRITERS)
        .map(|k| {
            let (root, phases) = (root.clone(), phases.clone());
            std::thread::spawn(move || {
                let c = Control::connect(&root).unwrap();
                let mut w = ActorWriter::connect(&c, name).unwrap();
                let (mut acked, mut failed) = (Vec::new(), 0u64);
                let mut ep = ep_id(k + 1, 0);
                for n in per_phase {
                    phases.wait();
                    for _ in 0..n {
                        match publish(&mut w, ep, 1) {
                            Ok(()) => acked.push(ep),
                            Err(_) => failed += 1,
                        }
                        ep += 1;
                    }
                    phases.wait();
                }
                w.close().unwrap();
                (acked, failed)
            })
        })
        .collect();
    for phase in 0..per_phase.len() {
        match phase {
            1 => fill(&root),
            2 => unfill(&root),
            _ => {}
        }
        phases.wait();
        phases.wait();
    }
    let (mut acked, mut failed) = (Vec::new(), 0);
    for t in writers {
        let (a, f) = t.join().unwrap();
        acked.extend(a);
        failed += f;
    }
    let v = c.call(&ControlRequest::CloseExperiment { name: name.into() }).unwrap();
    let sealed = v["seal"]["episodes"].as_u64().unwrap();
    let dir = archive::list_archive_dirs(&root).unwrap().pop().unwrap();
    let ids = archived_ids(&dir);
    let missing: Vec<u64> = acked.iter().copied().filter(|e| !ids.contains(e)).collect();
    assert!(failed > 0, "the full disk failed no barrier ({sealed} archived)");
    assert!(
        missing.is_empty(),
        "{} of {} acknowledged episodes are not in the archive ({failed} barriers failed): \
            {missing:?}",
        missing.len(),
        acked.len()
    );
    drop(c);
    d.stop();
    raed_client::ipc::remove_runtime_of(&root).unwrap();
}

/// A hostile writer that keeps writing NaN over the chunks it has already
/// sent (shared memory it still maps) gets no NaN to a learner nor into the
/// archive: the daemon checks and serves its own copy of the checked
/// columns (issue 36, item 3). Every sampled item is checked.
#[test]
fn a_writer_scribbling_over_sent_chunks_gets_no_nan_past_validation() {
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
    use std::sync::Arc;
    let root = Root::new();
    let d = Daemon::start(root.path());
    let c = d.control();
    let name = "scribbled";
    c.call(&ControlRequest::CreateExperiment(spec(
        name,
        Selection::default(),
        Schedule::OnlineOnly,
    )))
    .unwrap();
    // The reward slots of the last steps written, as addresses in the
    // chunks' shared memory; a second thread writes NaN into them.
    const SLOTS: usize = 512;
    let slots: Arc<Vec<AtomicUsize>> = Arc::new((0..SLOTS).map(|_| AtomicUsize::new(0)).collect());
    let done = Arc::new(AtomicBool::new(false));
    let scribbler = {
        let (slots, done) = (slots.clone(), done.clone());
        std::thread::spawn(move || {
            let mut writes = 0u64;
            while !done.load(Ordering::Acquire) {
                for s in slots.iter() {
                    let p = s.load(Ordering::Acquire);
                    if p != 0 {
                        // SAFETY: a deliberate race, as a hostile actor
                        // writes: `p` is a 4-byte-aligned reward slot of a
                        // chunk in the writer's publisher segment, which
                        // stays mapped (and writable) while the writer
                        // lives; the writer thread may be filling it.
                        unsafe { std::ptr::write_volatile(p as *mut f32, f32::NAN) };
                        writes += 1;
                    }
                }
                std::thread::yield_now();
            }
            writes
        })
    };
    let writer = {
        let (root, slots, done) = (root.path().to_path_buf(), slots.clone(), done.clone());
        std::thread::spawn(move || {
            let c = Control::connect(&root).unwrap();
            let mut w = ActorWriter::connect(&c, name).unwrap();
            let schema = w.schema().clone();
            let reward = schema.column_index("reward").unwrap();
            let mut vals = Vec::new();
            let (mut k, mut refused) = (0usize, 0u64);
            let until = Instant::now() + Duration::from_secs(4);
            let mut ep = 0;
            while Instant::now() < until {
                for s in 0..len_of(ep) {
                    testing::step_values(&schema, ep, s, &mut vals);
                    let slot = w.next_step();
                    let Ok(mut slot) = slot else {
                        refused += 1;
                        continue;
                    };
                    for (i, v) in vals.iter().enumerate() {
                        slot.column(i).copy_from_slice(v);
                    }
                    slots[k % SLOTS]
                        .store(slot.column(reward).as_mut_ptr() as usize, Ordering::Release);
                    k += 1;
                }
                // A refusal of the writer's own check (its step was
                // scribbled on before it went) takes that step back.
                if w.end_episode(end_of(ep)).is_err() {
                    refused += 1;
                }
                ep += 1;
            }
            done.store(true, Ordering::Release);
            let _ = w.sync();
            (ep, refused)
        })
    };
    let mut s = open_stream(root.path(), name, 64, 3);
    let (mut items, mut bad) = (0usize, 0usize);
    while !done.load(Ordering::Acquire) {
        let got = s.next().unwrap();
        let Ok(b) = got.batch() else { continue };
        for field in ["reward", "discount"] {
            let (v, _) = b.array::<f32>(field).unwrap();
            bad += v.iter().filter(|x| !x.is_finite()).count();
        }
        items += b.array::<f32>("reward").unwrap().0.len();
    }
    let (episodes, refused) = writer.join().unwrap();
    let writes = scribbler.join().unwrap();
    drop(s);
    assert!(writes > 0 && items > 1000, "{writes} scribbles, {items} items");
    assert_eq!(
        bad, 0,
        "{bad} non-finite values in {items} items ({episodes} episodes, {refused} refused)"
    );
    let st = c.call(&ControlRequest::Status).unwrap();
    let e = &st["experiments"][0];
    assert_eq!(e["archive_lost_episodes"], 0, "{e}");
    let v = c.call(&ControlRequest::CloseExperiment { name: name.into() }).unwrap();
    assert!(v.get("episodes_lost").is_none(), "{v}");
    let dir = archive::list_archive_dirs(root.path()).unwrap().pop().unwrap();
    let a = Archive::open(&dir).unwrap();
    let rewards = a.column_by_name("reward").unwrap();
    assert!(rewards.chunks_exact(4).all(|b| f32::from_le_bytes(b.try_into().unwrap()).is_finite()));
    drop(c);
    d.stop();
}

/// The writer checks every step by the daemon's rule (finite floats, a
/// discount in [0, 1]) at the call: `append_step` refuses a bad step at
/// once, a step filled in place is refused at the next call; neither is
/// sent, and the episode around them arrives whole, with no chunk
/// rejected (issue 36, item 3a).
#[test]
fn a_bad_step_is_refused_at_the_call_and_nothing_else_is_lost() {
    let root = Root::new();
    let d = Daemon::start(root.path());
    let c = d.control();
    c.call(&ControlRequest::CreateExperiment(spec(
        "bad",
        Selection::default(),
        Schedule::OnlineOnly,
    )))
    .unwrap();
    let mut w = ActorWriter::connect(&c, "bad").unwrap();
    let schema = w.schema().clone();
    let (reward, discount) =
        (schema.column_index("reward").unwrap(), schema.column_index("discount").unwrap());
    let mut vals = Vec::new();
    let step = |vals: &mut Vec<Vec<u8>>, s: u64| testing::step_values(&schema, 7, s, vals);
    for s in 0..4 {
        step(&mut vals, s);
        let refs: Vec<&[u8]> = vals.iter().map(Vec::as_slice).collect();
        w.append_step(&refs).unwrap();
    }
    step(&mut vals, 4);
    vals[reward] = f32::NAN.to_le_bytes().to_vec();
    let refs: Vec<&[u8]> = vals.iter().map(Vec::as_slice).collect();
    let e = w.append_step(&refs).unwrap_err().to_string();
    assert!(e.contains("`reward`") && e.contains("not finite") && e.contains("not sent"), "{e}");
    // In place: refused by the next call, which does not happen.
    step(&mut vals, 4);
    let mut slot = w.next_step().unwrap();
    for (i, v) in vals.iter().enumerate() {
        slot.column(i).copy_from_slice(v);
    }
    slot.column(discount).copy_from_slice(&5.0f32.to_le_bytes());
    // The episode ends at the step before it; the call says why it failed.
    let e = w.end_episode(EpisodeEnd::Terminal).unwrap_err().to_string();
    assert!(e.contains("discount") && e.contains("outside [0, 1]"), "{e}");
    for s in 4..9 {
        step(&mut vals, s);
        let refs: Vec<&[u8]> = vals.iter().map(Vec::as_slice).collect();
        w.append_step(&refs).unwrap();
    }
    w.end_episode(EpisodeEnd::Terminal).unwrap();
    w.close().unwrap();
    let st = c.call(&ControlRequest::Status).unwrap();
    assert_eq!(st["experiments"][0]["rejected_chunks"], serde_json::json!({}), "{st}");
    let v = c.call(&ControlRequest::CloseExperiment { name: "bad".into() }).unwrap();
    assert_eq!((&v["seal"]["episodes"], &v["seal"]["steps"]), (&2.into(), &9.into()), "{v}");
    let dir = archive::list_archive_dirs(root.path()).unwrap().pop().unwrap();
    let a = Archive::open(&dir).unwrap();
    let ids: Vec<i64> = a
        .column_by_name("id")
        .unwrap()
        .chunks_exact(8)
        .skip(1)
        .step_by(2)
        .map(|b| i64::from_le_bytes(b.try_into().unwrap()))
        .collect();
    assert_eq!(ids, (0..9).collect::<Vec<_>>());
    drop(c);
    d.stop();
}

/// Seals `n` small archives of 3 episodes each on `root`.
fn sealed_archives(root: &Path, n: u64) {
    use raed_client::archive::{ArchiveWriter, ExperimentInfo, WriterOptions};
    let schema = small_schema();
    for a in 0..n {
        let info = ExperimentInfo { name: format!("old{a}"), ..ExperimentInfo::default() };
        let mut w =
            ArchiveWriter::create(root, info, schema.clone(), WriterOptions::new(false)).unwrap();
        for e in 0..3 {
            w.append_episode(
                &testing::episode(&schema, a * 10 + e, len_of(e), end_of(e)).as_steps(),
                0,
            )
            .unwrap();
        }
        w.seal().unwrap();
    }
}

/// A selection of every archive where one archive's index is damaged and
/// another's metadata is unreadable: both are left out alike, the answer
/// names each with why, and the stream serves from the rest (issue 36,
/// item 14: the damaged index refused the whole selection, the
/// unreadable metadata was dropped without a word).
#[test]
fn damaged_archives_are_left_out_of_a_selection_and_named() {
    let root = Root::new();
    sealed_archives(root.path(), 3);
    let dirs = archive::list_archive_dirs(root.path()).unwrap();
    let named = |n: &str| {
        dirs.iter().find(|d| Archive::open(d).unwrap().meta().experiment.name == n).unwrap().clone()
    };
    let (bad_index, bad_meta) = (named("old0"), named("old1"));
    let index = bad_index.join("index.bin");
    let len = std::fs::metadata(&index).unwrap().len();
    std::fs::OpenOptions::new().write(true).open(&index).unwrap().set_len(len - 7).unwrap();
    std::fs::write(bad_meta.join("meta.json"), b"{ not json").unwrap();
    let d = Daemon::start(root.path());
    let c = d.control();
    let all = Selection {
        sources: vec![SourceSpec {
            archives: ArchiveSelector::All,
            episodes: EpisodeFilter::All,
            weight: None,
        }],
    };
    let created: raed_client::ipc::control::Created = c
        .call_as(&ControlRequest::CreateExperiment(spec("rest", all, Schedule::OfflineOnly)))
        .unwrap();
    let id = |p: &PathBuf| p.file_name().unwrap().to_string_lossy().into_owned();
    assert_eq!(created.skipped.len(), 2, "{:?}", created.skipped);
    assert!(created.skipped.iter().any(|w| w.contains(&id(&bad_index)) && w.contains("left out")));
    assert!(created.skipped.iter().any(|w| w.contains(&id(&bad_meta)) && w.contains("unreadable")));
    let mut s = open_stream(root.path(), "rest", 16, 1);
    for _ in 0..5 {
        let got = s.next().unwrap();
        let (ids, _) = got.batch().unwrap().array::<i64>("obs/id").unwrap();
        // Only old2's episodes (20, 21, 22).
        assert!(ids.chunks(2).all(|p| (20..23).contains(&p[0])), "{ids:?}");
    }
    drop((s, c));
    d.stop();
}

/// A sealed archive's mapped column cut short (truncated) under 4 streams:
/// the reads that fault (SIGBUS) are caught, the daemon lives, the streams
/// of that archive fail naming it as damaged, the streams of another
/// archive go on, and status reports it (issue 36, item 4). Before, the
/// daemon died of the SIGBUS with rc 135 and every experiment with it.
#[test]
fn a_column_truncated_under_its_streams_is_reported_damaged_and_the_daemon_lives() {
    let root = Root::new();
    sealed_archives(root.path(), 2);
    // Every file mapped (none read into memory), so that the cut faults.
    let d = Daemon::start_with(root.path(), &["--archive-resident-kib", "0"]);
    let c = d.control();
    let dirs = archive::list_archive_dirs(root.path()).unwrap();
    for (name, old) in [("hurt", "old0"), ("whole", "old1")] {
        let sel = Selection {
            sources: vec![SourceSpec {
                archives: ArchiveSelector::Names(vec![old.into()]),
                episodes: EpisodeFilter::All,
                weight: None,
            }],
        };
        c.call(&ControlRequest::CreateExperiment(spec(name, sel, Schedule::OfflineOnly))).unwrap();
    }
    let mut streams: Vec<(&str, BatchStream)> = Vec::new();
    for (k, name) in ["hurt", "hurt", "whole", "whole"].into_iter().enumerate() {
        let mut s = open_stream(root.path(), name, 16, k as u64);
        s.next().unwrap();
        streams.push((name, s));
    }
    let hurt = dirs
        .iter()
        .find(|d| Archive::open(d).unwrap().meta().experiment.name == "old0")
        .unwrap()
        .clone();
    let hurt_id = hurt.file_name().unwrap().to_string_lossy().into_owned();
    let col = std::fs::read_dir(&hurt)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.file_name().unwrap().to_string_lossy().contains("img"))
        .unwrap();
    std::fs::OpenOptions::new().write(true).open(&col).unwrap().set_len(0).unwrap();
    for (name, s) in &mut streams {
        let mut refused = None;
        for _ in 0..50 {
            match s.next() {
                Ok(got) => {
                    let b = got.batch().unwrap();
                    let (ids, _) = b.array::<i64>("obs/id").unwrap();
                    assert!(ids.chunks(2).all(|p| p[0] < 100), "{name}: a batch of wrong data");
                }
                Err(e) => {
                    refused = Some(e.to_string());
                    break;
                }
            }
        }
        match *name {
            "hurt" => {
                let e = refused.expect("a stream of the cut archive keeps serving batches");
                assert!(e.contains("damaged") && e.contains(&hurt_id), "{e}");
            }
            _ => assert_eq!(refused, None, "a stream of another archive failed"),
        }
    }
    let st = c.call(&ControlRequest::Status).unwrap();
    assert_eq!(st["damaged_archives"], serde_json::json!([hurt_id]), "{st}");
    drop(streams);
    drop(c);
    let log = d.stop();
    assert!(log.contains("damaged"), "{log}");
}

/// A root of more archives than the mapping budget could hold mapped:
/// choosing reads only their metadata, and only the archives the streams'
/// experiments select are mapped. Here 400 archives (some 3 200 files)
/// under a budget of 2 000 mappings serve 16 experiments of one archive
/// each, a stream on each.
#[test]
fn only_the_selected_archives_of_a_large_root_are_mapped() {
    let root = Root::new();
    sealed_archives(root.path(), 400);
    let d = Daemon::start_with(root.path(), &["--max-mappings", "2000"]);
    let c = d.control();
    let mut streams = Vec::new();
    for k in 0..16u64 {
        let sel = Selection {
            sources: vec![SourceSpec {
                archives: ArchiveSelector::Names(vec![format!("old{}", k * 25)]),
                episodes: EpisodeFilter::All,
                weight: None,
            }],
        };
        let name = format!("few{k}");
        c.call(&ControlRequest::CreateExperiment(spec(&name, sel, Schedule::OfflineOnly))).unwrap();
        let mut s = open_stream(root.path(), &name, 8, k);
        let got = s.next().unwrap();
        let b = got.batch().unwrap();
        let (ids, _) = b.array::<i64>("obs/id").unwrap();
        assert!(
            ids.chunks(2).all(|p| p[0] as u64 / 10 == k * 25),
            "stream {k} sampled another archive: {ids:?}"
        );
        drop(got);
        streams.push(s);
    }
    let st = c.call(&ControlRequest::Status).unwrap();
    assert_eq!(st["daemon"]["archives_mapped"].as_u64(), Some(16), "{}", st["daemon"]);
    let listed = c.call(&ControlRequest::ListArchives).unwrap();
    assert_eq!(listed["archives"].as_array().unwrap().len(), 400 + 16);
    drop((streams, c));
    d.stop();
}

/// Offline data across daemons (docs/SCALE.md): a sealed archive copied,
/// as plain files, from one root into another is selected, verified and
/// sampled by the daemon of the second root.
#[test]
fn a_sealed_archive_copied_into_another_root_is_replayed_there() {
    let (from, to) = (Root::new(), Root::new());
    sealed_archives(from.path(), 2);
    let listed = std::fs::read_dir(from.path().join("archives")).unwrap();
    let ids: Vec<PathBuf> = listed.map(|e| e.unwrap().path()).collect();
    assert_eq!(ids.len(), 2, "{ids:?}");
    let dest = to.path().join("archives");
    std::fs::create_dir(&dest).unwrap();
    std::fs::set_permissions(&dest, std::os::unix::fs::PermissionsExt::from_mode(0o700)).unwrap();
    for dir in &ids {
        let out = Command::new("cp").arg("-a").arg(dir).arg(&dest).output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    }
    let verify = raed_cli(&["archives", "verify", "--root", to.path().to_str().unwrap()]);
    eprintln!("{}", String::from_utf8_lossy(&verify.stdout));
    let d = Daemon::start(to.path());
    let c = d.control();
    let listed = c.call(&ControlRequest::ListArchives).unwrap();
    assert_eq!(listed["archives"].as_array().unwrap().len(), 2, "{listed}");
    let sel = Selection {
        sources: vec![SourceSpec {
            archives: ArchiveSelector::Names(vec!["old1".into()]),
            episodes: EpisodeFilter::All,
            weight: None,
        }],
    };
    c.call(&ControlRequest::CreateExperiment(spec("copied", sel, Schedule::OfflineOnly))).unwrap();
    let mut s = open_stream(to.path(), "copied", 8, 1);
    for _ in 0..10 {
        let got = s.next().unwrap();
        let b = got.batch().unwrap();
        let (ids, _) = b.array::<i64>("obs/id").unwrap();
        assert!(ids.chunks(2).all(|p| p[0] as u64 / 10 == 1), "not the copied old1: {ids:?}");
    }
    drop((s, c));
    d.stop();
}

/// Small archives are read into memory, not mapped: a stream selects all
/// 400 archives of a root (some 3 200 files) under a budget of 2 000
/// mappings, and samples from all of them. With every file mapped
/// (`--archive-resident-kib 0`) the same selection is refused, naming the
/// limit, before a mapping fails; the daemon goes on, and a smaller
/// selection works.
#[test]
fn a_selection_of_more_small_archives_than_mappings_is_served() {
    let root = Root::new();
    sealed_archives(root.path(), 400);
    let all = Selection {
        sources: vec![SourceSpec {
            archives: ArchiveSelector::All,
            episodes: EpisodeFilter::All,
            weight: None,
        }],
    };
    {
        let d = Daemon::start_with(root.path(), &["--max-mappings", "2000"]);
        let c = d.control();
        c.call(&ControlRequest::CreateExperiment(spec("all", all.clone(), Schedule::OfflineOnly)))
            .unwrap();
        let mut s = open_stream(root.path(), "all", 256, 1);
        let mut seen = std::collections::BTreeSet::new();
        for _ in 0..40 {
            let got = s.next().unwrap();
            let (ids, _) = got.batch().unwrap().array::<i64>("obs/id").unwrap();
            seen.extend(ids.iter().map(|&i| i as u64 / 10));
        }
        assert!(
            seen.len() > 350 && seen.iter().all(|&a| a < 400),
            "sampled {} archives",
            seen.len()
        );
        let st = c.call(&ControlRequest::Status).unwrap();
        let daemon = &st["daemon"];
        assert_eq!(daemon["archives_mapped"].as_u64(), Some(400), "{daemon}");
        assert!(daemon["mappings"].as_u64().unwrap() < 1500, "{daemon}");
        assert!(daemon["archives_resident_bytes"].as_u64().unwrap() > 0, "{daemon}");
        drop((s, c));
        d.stop();
    }
    let d =
        Daemon::start_with(root.path(), &["--max-mappings", "2000", "--archive-resident-kib", "0"]);
    let c = d.control();
    let e = c
        .call(&ControlRequest::CreateExperiment(spec("all", all, Schedule::OfflineOnly)))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("memory mappings")
            && e.contains("vm.max_map_count")
            && e.contains("--max-mappings"),
        "{e}"
    );
    // The refused selection keeps none of the archives it opened mapped
    // (issue 36, item 14: they stayed until the next selection that
    // succeeded).
    let st = c.call(&ControlRequest::Status).unwrap();
    assert_eq!(st["daemon"]["archives_mapped"].as_u64(), Some(0), "{}", st["daemon"]);
    let names = (0..20).map(|j| format!("old{j}")).collect();
    let few = Selection {
        sources: vec![SourceSpec {
            archives: ArchiveSelector::Names(names),
            episodes: EpisodeFilter::All,
            weight: None,
        }],
    };
    c.call(&ControlRequest::CreateExperiment(spec("few", few, Schedule::OfflineOnly))).unwrap();
    open_stream(root.path(), "few", 8, 2).next().unwrap();
    drop(c);
    d.stop();
}

/// The same at full scale, outside CI (it writes 10 000 archives, some
/// 100 000 files): `cargo test -p raed --test daemon -- --ignored
/// ten_thousand`. 16 experiments of 10 archives each, a stream on each,
/// and one more that selects all 10 000 archives, with 16 streams on it,
/// under the kernel's own mapping limit.
#[test]
#[ignore]
fn ten_thousand_archives_and_sixteen_streams() {
    let root = Root::new();
    let t = Instant::now();
    sealed_archives(root.path(), 10_000);
    eprintln!("10 000 archives written in {:.0} s", t.elapsed().as_secs_f64());
    let d = Daemon::start(root.path());
    let c = d.control();
    let mut streams = Vec::new();
    for k in 0..16u64 {
        let names = (0..10).map(|j| format!("old{}", k * 600 + j * 7)).collect();
        let sel = Selection {
            sources: vec![SourceSpec {
                archives: ArchiveSelector::Names(names),
                episodes: EpisodeFilter::All,
                weight: None,
            }],
        };
        let name = format!("few{k}");
        let t = Instant::now();
        c.call(&ControlRequest::CreateExperiment(spec(&name, sel, Schedule::OfflineOnly))).unwrap();
        let mut s = open_stream(root.path(), &name, 64, k);
        s.next().unwrap();
        eprintln!("experiment and stream {k}: {:.0} ms", t.elapsed().as_secs_f64() * 1e3);
        streams.push(s);
    }
    for s in &mut streams {
        s.next().unwrap();
    }
    let st = c.call(&ControlRequest::Status).unwrap();
    eprintln!("daemon: {}", st["daemon"]);
    assert_eq!(st["daemon"]["archives_mapped"].as_u64(), Some(160));
    let all = Selection {
        sources: vec![SourceSpec {
            archives: ArchiveSelector::All,
            episodes: EpisodeFilter::All,
            weight: None,
        }],
    };
    let t = Instant::now();
    c.call(&ControlRequest::CreateExperiment(spec("every", all, Schedule::OfflineOnly))).unwrap();
    eprintln!("experiment of all 10 000 archives: {:.0} ms", t.elapsed().as_secs_f64() * 1e3);
    let mut every = Vec::new();
    for k in 0..16u64 {
        let t = Instant::now();
        let mut s = open_stream(root.path(), "every", 256, 100 + k);
        s.next().unwrap();
        eprintln!("stream {k} of all 10 000 archives: {:.0} ms", t.elapsed().as_secs_f64() * 1e3);
        every.push(s);
    }
    let mut seen = std::collections::BTreeSet::new();
    for s in &mut every {
        for _ in 0..20 {
            let got = s.next().unwrap();
            let (ids, _) = got.batch().unwrap().array::<i64>("obs/id").unwrap();
            seen.extend(ids.iter().map(|&i| i as u64 / 10));
        }
    }
    let st = c.call(&ControlRequest::Status).unwrap();
    eprintln!("daemon with 32 streams: {}", st["daemon"]);
    assert_eq!(st["daemon"]["archives_mapped"].as_u64(), Some(10_000));
    assert!(seen.len() > 9_000, "the streams of all archives sampled {} of them", seen.len());
    drop(every);
    let t = Instant::now();
    let listed = c.call(&ControlRequest::ListArchives).unwrap();
    assert_eq!(listed["archives"].as_array().unwrap().len(), 10_017);
    eprintln!("list of 10 017 archives: {:.0} ms", t.elapsed().as_secs_f64() * 1e3);
    drop((streams, c));
    d.stop();
}

/// Many archives × many streams under a lowered mapping budget: new
/// streams are refused, naming the limit, before the daemon runs out;
/// the daemon and its open streams go on; closing streams gives the room
/// back. No signal, whatever the count.
#[test]
fn streams_past_the_mapping_budget_are_refused_naming_it() {
    let root = Root::new();
    sealed_archives(root.path(), 40);
    let all = Selection {
        sources: vec![SourceSpec {
            archives: ArchiveSelector::All,
            episodes: EpisodeFilter::All,
            weight: None,
        }],
    };
    // The cost of a stream, measured on this machine first.
    let (base, per_stream) = {
        let d = Daemon::start(root.path());
        let c = d.control();
        c.call(&ControlRequest::CreateExperiment(spec(
            "probe",
            all.clone(),
            Schedule::OfflineOnly,
        )))
        .unwrap();
        let maps = |c: &Control| {
            c.call(&ControlRequest::Status).unwrap()["daemon"]["mappings"].as_u64().unwrap()
        };
        let mut s1 = open_stream(root.path(), "probe", 8, 1);
        s1.next().unwrap();
        let m1 = maps(&c);
        let mut s2 = open_stream(root.path(), "probe", 8, 2);
        s2.next().unwrap();
        let m2 = maps(&c);
        drop((s1, s2, c));
        d.stop();
        (m1, m2.saturating_sub(m1).max(1))
    };
    let budget = base + 512 + 3 * per_stream;
    let d = Daemon::start_with(root.path(), &["--max-mappings", &budget.to_string()]);
    let c = d.control();
    c.call(&ControlRequest::CreateExperiment(spec("replay", all, Schedule::OfflineOnly))).unwrap();
    let mut open = Vec::new();
    let refusal = loop {
        let spec = StreamSpec {
            experiment: "replay".into(),
            sampler: SamplerConfig {
                batch_size: 8,
                item: ItemSpec::nstep(1, 0.9),
                seed: open.len() as u64,
                ..SamplerConfig::default()
            },
            prefetch: 1,
            priorities: None,
            held: None,
        };
        match BatchStream::open(&c, spec, Duration::from_secs(60)) {
            Ok(mut s) => {
                s.next().unwrap();
                open.push(s);
            }
            Err(e) => break e.to_string(),
        }
        assert!(
            open.len() < raed_client::ipc::MAX_STREAMS,
            "no refusal under a budget of {budget} mappings (base {base}, {per_stream} per stream)"
        );
    };
    assert!(!open.is_empty(), "not even one stream: {refusal}");
    assert!(
        refusal.contains("vm.max_map_count") && refusal.contains("--max-mappings"),
        "{refusal}"
    );
    // The daemon goes on: status, and batches from every open stream.
    assert!(c.call(&ControlRequest::Status).is_ok());
    for s in &mut open {
        s.next().unwrap();
    }
    // Room comes back with the streams closed.
    let n = open.len();
    drop(open);
    let until = Instant::now() + WATCHDOG;
    loop {
        let spec = StreamSpec {
            experiment: "replay".into(),
            sampler: SamplerConfig {
                batch_size: 8,
                item: ItemSpec::nstep(1, 0.9),
                seed: 99,
                ..SamplerConfig::default()
            },
            prefetch: 1,
            priorities: None,
            held: None,
        };
        if let Ok(mut s) = BatchStream::open(&c, spec, Duration::from_secs(60)) {
            s.next().unwrap();
            break;
        }
        assert!(Instant::now() < until, "no room after closing {n} streams");
        std::thread::sleep(Duration::from_millis(50));
    }
    drop(c);
    d.stop();
}

/// Under `ulimit -n 256`, experiments past the descriptor limit are
/// refused, naming it; the daemon goes on serving what it has, and
/// closing an experiment gives the room back.
#[test]
fn experiments_past_the_descriptor_limit_are_refused_naming_it() {
    let root = Root::new();
    let d = Daemon::start_with_nofile(root.path(), 256);
    let c = d.control();
    c.call(&ControlRequest::CreateExperiment(spec(
        "first",
        Selection::default(),
        Schedule::OnlineOnly,
    )))
    .unwrap();
    let mut w = ActorWriter::connect(&c, "first").unwrap();
    publish(&mut w, 0, 3).unwrap();
    let mut s = open_stream(root.path(), "first", 4, 1);
    s.next().unwrap();
    let mut made = 0;
    let refusal = loop {
        match c.call(&ControlRequest::CreateExperiment(spec(
            &format!("e{made}"),
            Selection::default(),
            Schedule::OnlineOnly,
        ))) {
            Ok(_) => made += 1,
            Err(e) => break e.to_string(),
        }
        assert!(made < 200, "no refusal under 256 descriptors");
    };
    assert!(made > 0, "not even a second experiment: {refusal}");
    assert!(refusal.contains("RLIMIT_NOFILE"), "{refusal}");
    assert_eq!(
        c.call(&ControlRequest::Status).unwrap()["experiments"].as_array().unwrap().len(),
        made + 1
    );
    // What the daemon has goes on: steps in, batches out.
    publish(&mut w, 10, 3).unwrap();
    s.next().unwrap();
    // Room comes back with experiments closed.
    for i in 0..made {
        c.call(&ControlRequest::CloseExperiment { name: format!("e{i}") }).unwrap();
    }
    c.call(&ControlRequest::CreateExperiment(spec(
        "later",
        Selection::default(),
        Schedule::OnlineOnly,
    )))
    .unwrap();
    drop((s, w, c));
    d.stop();
}

/// A daemon killed with SIGKILL while its clients live: a new daemon
/// starts on the root at once (the control service the clients hold open
/// is taken over, not refused as "AlreadyExists"), and new clients work.
#[test]
fn a_daemon_starts_after_a_kill_while_old_clients_live() {
    let root = Root::new();
    for round in 0..3 {
        let mut d = Daemon::start(root.path());
        let c = d.control();
        let name = format!("r{round}");
        c.call(&ControlRequest::CreateExperiment(spec(
            &name,
            Selection::default(),
            Schedule::OnlineOnly,
        )))
        .unwrap();
        let mut w = ActorWriter::connect(&c, &name).unwrap();
        publish(&mut w, 0, 2).unwrap();
        d.child.kill().unwrap();
        d.child.wait().unwrap();
        // The old clients are still here while the next daemon starts.
        let next = Daemon::start(root.path());
        let c2 = next.control();
        if let Err(e) = c2.call(&ControlRequest::Status) {
            panic!(
                "round {round}: {e}: {}",
                std::fs::read_to_string(&next.log).unwrap_or_default()
            );
        }
        drop((w, c, c2));
        next.stop();
        // A clean stop with no client left takes the root's files out of
        // /dev/shm, the killed daemon's with them.
        let dir = std::fs::read_to_string(root.path().join("ipc.key"))
            .map(|k| PathBuf::from(format!("/dev/shm/raed-{}", k.trim())))
            .unwrap();
        assert!(!dir.exists(), "round {round}: {} outlived the daemon", dir.display());
    }
}

/// `kill -9 $D; raed start`: the new daemon waits for the killed one's
/// lock to go rather than take it for a daemon that runs (issue 36, item
/// 6: before, "another raed daemon runs" in 11 of 20 tries).
///
/// Its clients go on across each restart while the killed daemon is still
/// a zombie (not yet waited for by its parent, as under a supervisor that
/// reaps late): before, they took the zombie for a live daemon, the
/// learner's stream ended with "the daemon closed the stream" and the
/// actor failed with "chunk reached no daemon" instead of reconnecting
/// (`raed soak`, restarting at once, found it).
#[test]
fn a_daemon_started_at_once_after_a_kill_takes_the_root() {
    let root = Root::new();
    let mut d = Daemon::start(root.path());
    let c = d.control();
    c.call(&ControlRequest::CreateExperiment(spec(
        "z",
        Selection::default(),
        Schedule::OnlineOnly,
    )))
    .unwrap();
    let mut w = ActorWriter::connect(&c, "z").unwrap();
    publish(&mut w, 0, 3).unwrap();
    let mut s = open_stream(root.path(), "z", 8, 1);
    s.next().unwrap();
    for round in 0..8 {
        // SIGKILL, not waited for: the next start races the exit.
        d.child.kill().unwrap();
        let next = Daemon::start(root.path());
        next.control().call(&ControlRequest::Status).unwrap();
        // The killed daemon is a zombie until the wait below.
        publish(&mut w, 10 * (round + 1), 3).unwrap_or_else(|e| panic!("round {round}: {e}"));
        s.next().unwrap_or_else(|e| panic!("round {round}: {e}"));
        d.child.wait().unwrap();
        d = next;
    }
    drop((s, w, c));
    d.stop();
}

/// A daemon killed by SIGKILL that no daemon follows: `raed clean` frees
/// what it left in /dev/shm. With a client of the root still alive, the
/// dead daemon's ring goes and the client's files stay; once no process of
/// the root is left, the whole runtime directory goes. It refuses while a
/// daemon runs (issue 36, item 4: a killed daemon left 812 MB there).
#[test]
fn raed_clean_frees_what_a_killed_daemon_left_in_dev_shm() {
    let root = Root::new();
    let clean = || {
        let out = Command::new(env!("CARGO_BIN_EXE_raed"))
            .arg("--root")
            .arg(root.path())
            .arg("clean")
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout).into_owned()
            + &String::from_utf8_lossy(&out.stderr);
        (out.status.success(), text)
    };
    let mut d = Daemon::start(root.path());
    let c = d.control();
    c.call(&ControlRequest::CreateExperiment(spec(
        "k",
        Selection::default(),
        Schedule::OnlineOnly,
    )))
    .unwrap();
    let (ok, said) = clean();
    assert!(!ok && said.contains("another raed daemon runs"), "{said}");
    let dir = raed_client::ipc::runtime(root.path()).unwrap().dir;
    let rings = |pid: u32| -> Vec<PathBuf> {
        std::fs::read_dir(&dir)
            .map(|rd| rd.flatten().map(|e| e.path()).collect::<Vec<_>>())
            .unwrap_or_default()
            .into_iter()
            .filter(|p: &PathBuf| {
                p.file_name().unwrap().to_string_lossy().starts_with(&format!("raed-{pid}-"))
            })
            .collect()
    };
    let pid = d.child.id();
    assert_eq!(rings(pid).len(), 1, "the daemon's ring of `k`");
    d.child.kill().unwrap();
    d.child.wait().unwrap();
    // This process, a client of the root, lives on.
    let (ok, said) = clean();
    assert!(ok && said.contains("of live processes"), "{said}");
    assert!(rings(pid).is_empty(), "the dead daemon's ring outlived `raed clean`");
    assert!(dir.exists());
    drop(c);
    let (ok, said) = clean();
    assert!(ok && said.contains("no process of the root was left"), "{said}");
    assert!(!dir.exists(), "{} outlived `raed clean`", dir.display());
    let (ok, said) = clean();
    assert!(ok && said.contains("nothing in /dev/shm"), "{said}");
}

/// A stream its client closes frees its slot at once (the client tells
/// the daemon), and past `--max-streams` the refusal names the flag
/// (issue 36, item 7: before, a dropped stream held one of the 32 slots
/// for seconds).
#[test]
fn streams_closed_by_their_clients_free_their_slots_at_once() {
    let root = Root::new();
    let d = Daemon::start_with(root.path(), &["--max-streams", "2"]);
    let c = d.control();
    c.call(&ControlRequest::CreateExperiment(spec(
        "few",
        Selection::default(),
        Schedule::OnlineOnly,
    )))
    .unwrap();
    let mut w = ActorWriter::connect(&c, "few").unwrap();
    publish(&mut w, 0, 4).unwrap();
    let spec_of = |seed| StreamSpec {
        experiment: "few".into(),
        sampler: SamplerConfig {
            batch_size: 4,
            item: ItemSpec::nstep(1, 0.9),
            seed,
            ..SamplerConfig::default()
        },
        prefetch: 2,
        priorities: None,
        held: None,
    };
    let keep = BatchStream::open(&c, spec_of(0), Duration::from_secs(60)).unwrap();
    for round in 0..20 {
        let mut s = BatchStream::open(&c, spec_of(round + 1), Duration::from_secs(60))
            .unwrap_or_else(|e| panic!("round {round}: {e}"));
        s.next().unwrap();
        let e = BatchStream::open(&c, spec_of(99), Duration::from_secs(60)).err().unwrap();
        assert!(e.to_string().contains("--max-streams 2"), "{e}");
        s.close().unwrap();
    }
    drop((keep, w, c));
    d.stop();
}

/// A free TCP port on loopback (bound and let go: nobody else takes it in
/// the instant before the daemon does, on a test machine).
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// The daemon's remote side: actors and learners in other processes that
/// reach it only through `RAED_CONNECT` (Zenoh over TCP, a real session),
/// next to local ones. Every episode is archived once with its values;
/// remote batches mix at the ratio and are checked item by item; a remote
/// writer killed mid-episode has that episode end truncated; requests not
/// served remotely are refused and counted; garbage on the port changes
/// nothing.
#[test]
fn remote_actors_and_learners_through_the_gateway() {
    let root = Root::new();
    let at = format!("tcp/127.0.0.1:{}", free_port());
    let d = Daemon::start_with(root.path(), &["--listen", &at, "--insecure"]);
    let remote = [("RAED_CONNECT", at.as_str())];
    let c = d.control();
    c.call(&ControlRequest::CreateExperiment(spec(
        "prior",
        Selection::default(),
        Schedule::OnlineOnly,
    )))
    .unwrap();
    let actors: Vec<Child> = (100..102u64)
        .map(|k| {
            child_with_env(
                "actor",
                root.path(),
                &["prior".into(), k.to_string(), "8".into()],
                &remote,
            )
        })
        .collect();
    for a in actors {
        assert!(result_of(a)["steps"].as_u64().unwrap() > 0);
    }
    let closed = c.call(&ControlRequest::CloseExperiment { name: "prior".into() }).unwrap();
    let prior_id = closed["archive"].as_str().unwrap().to_string();
    assert_eq!(check_archive(root.path(), &prior_id, &[(100, 8), (101, 8)]), 16);
    // 50/50 replay of it; two remote actors and a local one, a remote and
    // a local learner.
    let sel = Selection {
        sources: vec![SourceSpec {
            archives: ArchiveSelector::Lineage("prior".into()),
            episodes: EpisodeFilter::All,
            weight: None,
        }],
    };
    let created = c
        .call(&ControlRequest::CreateExperiment(spec(
            "main",
            sel,
            Schedule::Constant { ratio: Ratio::HALF },
        )))
        .unwrap();
    let main_id = created["archive"].as_str().unwrap().to_string();
    let mut actors: Vec<Child> = (0..2u64)
        .map(|k| {
            child_with_env(
                "actor",
                root.path(),
                &["main".into(), k.to_string(), "10".into()],
                &remote,
            )
        })
        .collect();
    actors.push(child("actor", root.path(), &["main".into(), "2".into(), "10".into()]));
    let learner_args: Vec<String> =
        ["main", "30", "64", "5", "32", "per"].map(String::from).to_vec();
    let far = child_with_env("learner", root.path(), &learner_args, &remote);
    let near = child("learner", root.path(), &learner_args);
    // Batches of 4096 items arrive in Zenoh's fragments: each is copied
    // into one buffer, the buffers of dropped batches used again.
    let big_args: Vec<String> = ["main", "12", "4096", "6", "2048"].map(String::from).to_vec();
    let big = child_with_env("learner", root.path(), &big_args, &remote);
    for a in actors {
        assert!(result_of(a)["steps"].as_u64().unwrap() > 0);
    }
    let v = result_of(big);
    assert_eq!((v["batches"].as_u64(), v["remote_copies"].as_u64()), (Some(12), Some(12)), "{v}");
    for l in [far, near] {
        let v = result_of(l);
        eprintln!("learner: {v}");
        assert_eq!(
            (v["offline"].as_u64(), v["online"].as_u64()),
            (Some(30 * 32), Some(30 * 32)),
            "{v}"
        );
        assert!(v["updates_accounted"].as_u64() >= v["updates_sent"].as_u64(), "{v}");
    }
    // A remote writer killed with an episode open: the gateway sees its
    // token go and ends the episode, truncated.
    let mut stalled = child_with_env(
        "actor",
        root.path(),
        &["main".into(), "7".into(), "2".into(), "stall".into()],
        &remote,
    );
    let mut out = BufReader::new(stalled.stdout.take().unwrap());
    let mut line = String::new();
    while !line.contains("RESULT") {
        line.clear();
        assert!(out.read_line(&mut line).unwrap() > 0, "the stalling actor ended early");
    }
    stalled.kill().unwrap();
    stalled.wait().unwrap();
    // Garbage on the listening port: Zenoh drops the connection.
    {
        use std::io::Write;
        let mut tcp = std::net::TcpStream::connect(at.trim_start_matches("tcp/")).unwrap();
        let _ = tcp.write_all(&[0xff; 4096]);
        let _ = tcp.write_all(b"GET / HTTP/1.1\r\n\r\n");
    }
    // A remote control client: the daemon's status, with the gateway's
    // counters; what only local clients may ask is refused.
    let rc = Control::connect_to(&raed_client::remote::Endpoint::Remote(
        raed_client::remote::Locator::parse(&at).unwrap(),
    ))
    .unwrap();
    let refused = rc.call(&ControlRequest::Shutdown).unwrap_err().to_string();
    assert!(refused.contains("local clients only"), "{refused}");
    let until = Instant::now() + WATCHDOG;
    let st = loop {
        let st = rc.status().unwrap();
        let e = st.experiments.iter().find(|e| e.name == "main").unwrap();
        if e.open_episodes == 0 && st.remote.as_ref().is_some_and(|r| r.writers_gone >= 5) {
            break st;
        }
        assert!(Instant::now() < until, "the killed remote writer was not noticed: {st:?}");
        std::thread::sleep(Duration::from_millis(50));
    };
    let r = st.remote.unwrap();
    eprintln!("gateway: {r:?}");
    assert_eq!(r.listen, vec![at.clone()]);
    assert!(r.chunks > 0 && r.batches >= 30 && r.streams_opened >= 1, "{r:?}");
    assert!(r.refused >= 1, "{r:?}");
    assert_eq!((r.chunks_duplicate, r.chunks_after_gap), (0, 0), "{r:?}");
    let e = st.experiments.iter().find(|e| e.name == "main").unwrap();
    assert!(e.rejected_chunks.is_empty(), "{:?}", e.rejected_chunks);
    drop(rc);
    c.call(&ControlRequest::CloseExperiment { name: "main".into() }).unwrap();
    // Every actor's episodes once, and the killed one's two (its second
    // ended truncated at the cut).
    assert_eq!(check_archive(root.path(), &main_id, &[(0, 10), (1, 10), (2, 10), (7, 2)]), 32);
    let log = d.stop();
    assert!(log.contains("remote clients on"), "{log}");
}

/// args: experiment: what a remote client may and may not do with the
/// credentials it was given (`RAED_CREDENTIALS`): each outcome, as text.
fn probe_role(root: &Path, args: &[String]) -> serde_json::Value {
    let outcome = |r: Result<serde_json::Value, raed_client::ipc::IpcError>| match r {
        Ok(_) => "ok".to_string(),
        Err(e) => e.to_string(),
    };
    let c = match Control::connect(root) {
        Ok(c) => c,
        Err(e) => return serde_json::json!({ "connect": e.to_string() }),
    };
    let status = outcome(c.call(&ControlRequest::Status));
    let create = outcome(c.call(&ControlRequest::CreateExperiment(spec(
        "intruder",
        Selection::default(),
        Schedule::OnlineOnly,
    ))));
    let close = outcome(c.call(&ControlRequest::CloseExperiment { name: args[0].clone() }));
    serde_json::json!({ "connect": "ok", "status": status, "create": create, "close": close })
}

/// args: experiment, the daemon's TLS address (HOST:PORT): what a hostile
/// client holding an actor's credentials sends. Bytes that are not TLS on
/// the port; then, through its Zenoh session, chunks that are garbage, cut
/// short, of a foreign schema and oversized (16 MiB), and a control
/// request that is not JSON. Prints the control answer.
fn garbage_role(root: &Path, args: &[String]) -> serde_json::Value {
    use raed_client::ipc::control::WriterInfo;
    use raed_client::remote::{keys, Link, Locator};
    use raed_client::wire::{schema_hash, ChunkLayout};
    use std::io::Write;
    use zenoh::Wait;
    const ACTOR: u64 = 0xbad;
    let (exp, addr) = (&args[0], &args[1]);
    for bytes in
        [vec![0xffu8; 4096], vec![0x16, 0x03, 0x01, 0xff, 0xff], b"GET / HTTP/1.1\r\n\r\n".to_vec()]
    {
        if let Ok(mut t) = std::net::TcpStream::connect(addr) {
            let _ = t.write_all(&bytes);
        }
    }
    let control = Control::connect(root).unwrap();
    let open =
        ControlRequest::OpenWriter { experiment: exp.clone(), actor: Some(ACTOR), seq: Some(0) };
    let info: WriterInfo = control.call_as(&open).unwrap();
    let layout = ChunkLayout::new(&info.schema, info.chunk_steps).unwrap();
    let header = |seq: u64, hash: u64| ChunkHeader {
        kind: ChunkKind::Steps,
        schema_hash: hash,
        actor: ACTOR,
        episode: 0,
        first_pos: 0,
        steps: 1,
        capacity: layout.capacity,
        end: ChunkEnd::Open,
        seq,
        pid: std::process::id(),
        policy: None,
    };
    let hash = schema_hash(&info.schema);
    let chunk = |len: usize, seq: u64, hash: u64| {
        let mut v = vec![0u8; len];
        header(seq, hash).encode(&mut v);
        v
    };
    let link = Link::to(&Locator::parse(&std::env::var("RAED_CONNECT").unwrap()).unwrap()).unwrap();
    let key = keys::steps(exp, ACTOR);
    for bytes in [
        vec![0xab; 1000],
        chunk(layout.total_len / 2, 0, hash),
        chunk(layout.total_len, 1, hash ^ 1),
        chunk(16 << 20, 2, hash),
    ] {
        // Blocking, as the real writer's puts: Zenoh's default (drop when
        // the queue is full) lost the 16 MiB one now and then.
        let put = link.session().put(&key, bytes);
        put.congestion_control(zenoh::qos::CongestionControl::Block).wait().unwrap();
    }
    // A put is queued, not yet sent, when it returns: this session stays
    // until the gateway has seen all four (relayed or refused).
    let until = Instant::now() + WATCHDOG;
    loop {
        let r = control.status().unwrap().remote.unwrap();
        if r.chunks + r.refused >= 4 {
            break;
        }
        assert!(Instant::now() < until, "the gateway did not see the four chunks: {r:?}");
        std::thread::sleep(Duration::from_millis(50));
    }
    let replies = link
        .session()
        .get(keys::control(link.role()))
        .payload(b"{not json".to_vec())
        .wait()
        .unwrap();
    let reply = replies.recv().unwrap().into_result().unwrap();
    let answer = String::from_utf8_lossy(&reply.payload().to_bytes()).into_owned();
    serde_json::json!({ "control": answer })
}

fn raed_cli(args: &[&str]) -> std::process::Output {
    let out = Command::new(env!("CARGO_BIN_EXE_raed")).args(args).output().unwrap();
    assert!(out.status.success(), "raed {args:?}: {}", String::from_utf8_lossy(&out.stderr));
    out
}

/// A daemon's live page on a client's host (`raed page`), from the
/// daemon's control service over Zenoh with TLS and a client certificate
/// (of role actor: any role may read it): the daemon's experiments, the
/// lineage of its root and its studies, as its own page shows them, in
/// Chromium too; without credentials `raed page` does not start. (On
/// loopback; the tests across network namespaces below run the same
/// sessions between hosts.)
#[test]
fn raed_page_shows_a_remote_daemons_page_behind_its_credentials() {
    let root = Root::new();
    let r = root.path().to_str().unwrap();
    raed_cli(&["remote", "init", "--root", r, "--host", "127.0.0.1"]);
    let creds = root.path().join("creds-v1");
    let cr = creds.to_str().unwrap();
    raed_cli(&["remote", "client", "v1", "--role", "actor", "--out", cr, "--root", r]);
    let at = format!("tls/127.0.0.1:{}", free_port());
    let d = Daemon::start_with(root.path(), &["--listen", &at]);
    let c = d.control();
    c.call(&ControlRequest::CreateExperiment(spec(
        "prior",
        Selection::default(),
        Schedule::OnlineOnly,
    )))
    .unwrap();
    let mut w = ActorWriter::connect(&c, "prior").unwrap();
    publish(&mut w, 0, 5).unwrap();
    w.close().unwrap();
    let prior = c.call(&ControlRequest::CloseExperiment { name: "prior".into() }).unwrap();
    let sel = Selection {
        sources: vec![SourceSpec {
            archives: ArchiveSelector::Names(vec!["prior".into()]),
            episodes: EpisodeFilter::All,
            weight: None,
        }],
    };
    let rae = c
        .call(&ControlRequest::CreateExperiment(spec(
            "rae",
            sel,
            Schedule::Constant { ratio: Ratio::HALF },
        )))
        .unwrap();
    let port = free_port();
    let page = |creds: Option<&str>| {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_raed"));
        cmd.args(["page", "--http", &format!("127.0.0.1:{port}")]).env("RAED_CONNECT", &at);
        match creds {
            Some(dir) => cmd.env("RAED_CREDENTIALS", dir),
            None => cmd.env_remove("RAED_CREDENTIALS"),
        };
        cmd.stdout(Stdio::null()).stderr(Stdio::piped()).spawn().unwrap()
    };
    let out = page(None).wait_with_output().unwrap();
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && e.contains("RAED_CREDENTIALS"), "{e}");

    let mut p = page(Some(cr));
    let until = Instant::now() + WATCHDOG;
    let body = loop {
        if let Some((200, body)) = common::http_get(port, "/api/status") {
            break body;
        }
        assert!(Instant::now() < until, "raed page never served its status");
        std::thread::sleep(Duration::from_millis(100));
    };
    let st: raed_client::status::DaemonStatus = serde_json::from_str(&body).unwrap();
    assert_eq!(st.daemon.pid, c.status().unwrap().daemon.pid);
    assert_eq!(st.experiments.iter().map(|e| e.name.as_str()).collect::<Vec<_>>(), ["rae"]);
    let (code, lineage) = common::http_get(port, "/api/lineage").unwrap();
    let l: serde_json::Value = serde_json::from_str(&lineage).unwrap();
    let (from, to) = (prior["archive"].as_str().unwrap(), rae["archive"].as_str().unwrap());
    assert_eq!(code, 200);
    assert!(
        l["edges"].as_array().unwrap().iter().any(|e| e["from"] == from && e["to"] == to),
        "{l}"
    );
    let (_, svg) = common::http_get(port, "/api/lineage.svg").unwrap();
    assert!(svg.starts_with("<svg") && svg.contains(&format!("#archive-row-{from}")), "{svg}");
    assert_eq!(common::http_get(port, "/api/studies").unwrap(), (200, "[]".to_string()));
    assert_eq!(common::http_get(port, "/metrics").unwrap().0, 404);
    let dom = common::chromium_dom(&format!("http://127.0.0.1:{port}/"));
    assert!(dom.contains(r#"data-name="rae""#), "{dom}");
    assert!(dom.contains(&format!(r#"data-from="{from}" data-to="{to}""#)), "{dom}");
    // SAFETY: signalling our own child.
    unsafe { libc::kill(p.id() as i32, libc::SIGTERM) };
    assert!(wait_with_watchdog(&mut p).success());
    drop(c);
    d.stop();
}

/// Two hosts (network namespaces joined by a veth pair): the daemon on
/// one, listening on TLS; an actor and a learner on the other with their
/// own credentials and roles. The link is cut for 10 s mid-ingest and
/// mid-stream: every episode is archived once with its values, the stream
/// goes on. Clients outside their role, without credentials, or with a
/// certificate of another CA are refused.
#[test]
fn tls_roles_and_a_cut_link_across_network_namespaces() {
    let Some(net) = Netns::new("tls") else { return };
    let root = Root::new();
    let r = root.path().to_str().unwrap();
    raed_cli(&["remote", "init", "--root", r, "--host", &net.ip_a]);
    let creds = |name: &str, role: &str| {
        let dir = root.path().join(format!("creds-{name}"));
        raed_cli(&[
            "remote",
            "client",
            name,
            "--role",
            role,
            "--out",
            dir.to_str().unwrap(),
            "--root",
            r,
        ]);
        dir.to_str().unwrap().to_string()
    };
    let (actor, learner) = (creds("a1", "actor"), creds("l1", "learner"));
    // A certificate of another root's CA.
    let other = Root::new();
    let o = other.path().to_str().unwrap();
    raed_cli(&["remote", "init", "--root", o, "--host", &net.ip_a]);
    let foreign = other.path().join("creds-x");
    raed_cli(&[
        "remote",
        "client",
        "x",
        "--role",
        "admin",
        "--out",
        foreign.to_str().unwrap(),
        "--root",
        o,
    ]);
    let at = format!("tls/{}:7447", net.ip_a);
    let d = Daemon::start_in(&net.a, root.path(), &["--listen", &at]);
    let c = d.control();
    let created = c
        .call(&ControlRequest::CreateExperiment(spec(
            "far",
            Selection::default(),
            Schedule::OnlineOnly,
        )))
        .unwrap();
    let id = created["archive"].as_str().unwrap().to_string();
    let env =
        |creds: &str| vec![("RAED_CONNECT", at.clone()), ("RAED_CREDENTIALS", creds.to_string())];
    let with = |v: &Vec<(&'static str, String)>| -> Vec<(&str, String)> { v.clone() };
    let run = |role: &str, args: &[&str], e: Vec<(&str, String)>| {
        let e: Vec<(&str, &str)> = e.iter().map(|(k, v)| (*k, v.as_str())).collect();
        let args: Vec<String> = args.iter().map(|a| a.to_string()).collect();
        child_in(Some(&net.b), role, root.path(), &args, &e)
    };
    let a = run("actor", &["far", "0", "30", "pace=100"], with(&env(&actor)));
    let l = run("learner", &["far", "40", "32", "5", "-1", "pace=100"], with(&env(&learner)));
    // The cut comes once both are under way: steps ingested, batches served.
    let until = Instant::now() + WATCHDOG;
    loop {
        let st = c.status().unwrap();
        let e = &st.experiments[0];
        if e.steps_ingested > 0 && e.batches_served > 0 {
            break;
        }
        assert!(Instant::now() < until, "the remote actor and learner did not start: {e:?}");
        std::thread::sleep(Duration::from_millis(20));
    }
    net.link(false);
    // The cut itself lasts 10 s: the case under test.
    std::thread::sleep(Duration::from_secs(10));
    net.link(true);
    let av = result_of(a);
    let lv = result_of(l);
    eprintln!("actor: {av}\nlearner: {lv}");
    assert_eq!(lv["online"].as_u64(), Some(40 * 32), "{lv}");
    // The stream spanned the cut: its last batch saw steps sent after it.
    assert!(lv["env_steps"].as_u64() > Some(100), "{lv}");
    // Roles: an actor may not create or close experiments; no credentials,
    // or another CA's, reach nothing.
    let p = result_of(run("probe", &["far"], with(&env(&actor))));
    assert_eq!(p["status"], "ok", "{p}");
    for k in ["create", "close"] {
        assert!(p[k].as_str().unwrap().contains("role `actor` may not"), "{p}");
    }
    let p = result_of(run("probe", &["far"], vec![("RAED_CONNECT", at.clone())]));
    assert!(p["connect"].as_str().unwrap().contains("RAED_CREDENTIALS"), "{p}");
    let p = result_of(run("probe", &["far"], with(&env(foreign.to_str().unwrap()))));
    assert!(p["connect"].as_str().unwrap().contains("unreachable"), "{p}");
    let st = c.status().unwrap();
    let rs = st.remote.clone().unwrap();
    eprintln!("gateway: {rs:?}");
    assert!(rs.refused >= 2, "{rs:?}");
    c.call(&ControlRequest::CloseExperiment { name: "far".into() }).unwrap();
    assert_eq!(check_archive(root.path(), &id, &[(0, 30)]), 30);
    d.stop();
}

/// A hostile client across hosts (network namespaces, TLS): bytes that are
/// not TLS on the port, a certificate that has expired, and, from a client
/// with an actor's credentials, chunks that are garbage, cut short, of a
/// foreign schema and oversized, and a control request that is not JSON.
/// Each is refused and counted, and the daemon serves the next actor as
/// before: its episodes are archived once, with their values.
#[test]
fn garbage_and_expired_credentials_on_a_tls_port_are_refused_and_counted() {
    let Some(net) = Netns::new("gbg") else { return };
    let root = Root::new();
    let r = root.path().to_str().unwrap();
    raed_cli(&["remote", "init", "--root", r, "--host", &net.ip_a]);
    let creds = root.path().join("creds-a1");
    let actor = creds.to_str().unwrap();
    raed_cli(&["remote", "client", "a1", "--role", "actor", "--out", actor, "--root", r]);
    // An admin's certificate that expired yesterday.
    let expired = root.path().join("creds-old");
    let now = unix_ms() as i64 / 1000;
    let role = raed_client::remote::Role::Admin;
    raed_server::credentials::issue_valid(
        root.path(),
        "old",
        role,
        &expired,
        now - 2 * 86_400,
        now - 86_400,
    )
    .unwrap();
    let addr = format!("{}:7447", net.ip_a);
    let at = format!("tls/{addr}");
    let d = Daemon::start_in(&net.a, root.path(), &["--listen", &at]);
    let c = d.control();
    let created = c
        .call(&ControlRequest::CreateExperiment(spec(
            "gbg",
            Selection::default(),
            Schedule::OnlineOnly,
        )))
        .unwrap();
    let id = created["archive"].as_str().unwrap().to_string();
    let run = |role: &str, args: &[&str], creds: &str| {
        let env = [("RAED_CONNECT", at.as_str()), ("RAED_CREDENTIALS", creds)];
        let args: Vec<String> = args.iter().map(|a| a.to_string()).collect();
        child_in(Some(&net.b), role, root.path(), &args, &env)
    };
    let g = result_of(run("garbage", &["gbg", &addr], actor));
    eprintln!("garbage: {g}");
    assert!(g["control"].as_str().unwrap().contains("refused"), "{g}");
    let p = result_of(run("probe", &["gbg"], expired.to_str().unwrap()));
    assert!(p["connect"].as_str().unwrap().contains("unreachable"), "an expired certificate: {p}");
    // Refused and counted: the chunks by the daemon's validation, the
    // control request by the gateway.
    let until = Instant::now() + WATCHDOG;
    let st = loop {
        let st = c.status().unwrap();
        let rejected: u64 = st.experiments[0].rejected_chunks.values().sum();
        let refused = st.remote.as_ref().unwrap().refused;
        // The garbage, the cut and the foreign chunk by validation; the
        // oversized one and the request that is not JSON by the gateway.
        if rejected >= 3 && refused >= 2 {
            break st;
        }
        assert!(Instant::now() < until, "the garbage was not all counted: {st:?}");
        std::thread::sleep(Duration::from_millis(50));
    };
    eprintln!("rejected: {:?}, gateway: {:?}", st.experiments[0].rejected_chunks, st.remote);
    let reasons: Vec<&str> = st.experiments[0].rejected_chunks.keys().map(|k| k.as_str()).collect();
    assert_eq!(reasons, ["malformed header", "wrong schema", "wrong sizes"], "{st:?}");
    // The daemon as before: a real actor's episodes archived once.
    assert!(result_of(run("actor", &["gbg", "1", "12"], actor))["steps"].as_u64() > Some(0));
    c.call(&ControlRequest::CloseExperiment { name: "gbg".into() }).unwrap();
    assert_eq!(check_archive(root.path(), &id, &[(1, 12)]), 12);
    d.stop();
}

/// Remote learners on another host (network namespaces, TLS), one of them
/// SIGSTOPped for 20 s, past Zenoh's lease: the other two keep at least
/// half their rate, ingest from two paced remote actors does not slow
/// below half its rate, and the stopped learner, which the gateway took
/// for gone, opens its stream again when it resumes and goes on; every
/// episode is archived once.
#[test]
fn a_stopped_remote_learner_slows_neither_ingest_nor_the_other_learners() {
    let Some(net) = Netns::new("stp") else { return };
    let root = Root::new();
    let r = root.path().to_str().unwrap();
    raed_cli(&["remote", "init", "--root", r, "--host", &net.ip_a]);
    let creds = |name: &str, role: &str| {
        let dir = root.path().join(format!("creds-{name}"));
        let out = dir.to_str().unwrap();
        raed_cli(&["remote", "client", name, "--role", role, "--out", out, "--root", r]);
        out.to_string()
    };
    let (actor, learner) = (creds("a1", "actor"), creds("l1", "learner"));
    let at = format!("tls/{}:7447", net.ip_a);
    let d = Daemon::start_in(&net.a, root.path(), &["--listen", &at]);
    let c = d.control();
    let created = c
        .call(&ControlRequest::CreateExperiment(spec(
            "stp",
            Selection::default(),
            Schedule::OnlineOnly,
        )))
        .unwrap();
    let id = created["archive"].as_str().unwrap().to_string();
    let run = |role: &str, args: &[String], creds: &str| {
        let env = [("RAED_CONNECT", at.as_str()), ("RAED_CREDENTIALS", creds)];
        child_in(Some(&net.b), role, root.path(), args, &env)
    };
    let episodes = 1000;
    let actors: Vec<Child> = (0..2u64)
        .map(|k| {
            let args = ["stp".into(), k.to_string(), episodes.to_string(), "pace=50".into()];
            run("actor", &args, &actor)
        })
        .collect();
    let ingested = || c.status().unwrap().experiments[0].steps_ingested;
    let until = Instant::now() + WATCHDOG;
    while ingested() < 500 {
        assert!(Instant::now() < until, "no data arrived");
        std::thread::sleep(Duration::from_millis(20));
    }
    let learners: Vec<Child> = (0..3u64)
        .map(|k| {
            let args: Vec<String> =
                ["stp", "40000", "32", &k.to_string(), "-1"].map(String::from).to_vec();
            run("timed", &args, &learner)
        })
        .collect();
    let (t0, steps0) = (unix_ms(), ingested());
    std::thread::sleep(Duration::from_secs(10));
    let (stopped_at, steps_at_stop) = (unix_ms(), ingested());
    // SAFETY: signalling our own child.
    unsafe { libc::kill(learners[0].id() as i32, libc::SIGSTOP) };
    // Past the lease (15 s) and the gateway's grace after it (5 s): the
    // case under test.
    std::thread::sleep(Duration::from_secs(20));
    let (resumed_at, steps_at_resume) = (unix_ms(), ingested());
    // SAFETY: as above.
    unsafe { libc::kill(learners[0].id() as i32, libc::SIGCONT) };
    let mut results: Vec<serde_json::Value> = learners.into_iter().map(result_of).collect();
    let before = |v: &serde_json::Value| batches_within(v, stopped_at - 10_000, stopped_at);
    let during = |v: &serde_json::Value| batches_within(v, stopped_at, resumed_at);
    let rates: Vec<(u64, u64)> = results.iter().map(|v| (before(v), during(v))).collect();
    eprintln!("learners (batches in the 10 s before, the 20 s during): {rates:?}");
    for (k, &(b, d)) in rates.iter().enumerate().skip(1) {
        assert!(b > 0, "learner {k} received nothing before the stop: {rates:?}");
        // Half the rate: during (20 s) >= 0.5 * 2 * before (10 s).
        assert!(
            d >= b,
            "learner {k} slowed below half its rate while learner 0 was stopped: {rates:?}"
        );
    }
    // The stopped learner goes on once resumed (on its stream, or on one
    // opened again if the gateway took it for gone).
    let stopped = results.remove(0);
    let after = batches_within(&stopped, resumed_at, resumed_at + 5_000);
    eprintln!(
        "the stopped learner: {after} batches in the 5 s after it resumed, {} reconnects",
        stopped["reconnects"]
    );
    assert!(after > 0, "the stopped learner received nothing after it resumed: {stopped}");
    // Ingest, at the actors' pace: steps per ms before and during the
    // stop, at least half as many during.
    let (ingest_before, ingest_during) = (steps_at_stop - steps0, steps_at_resume - steps_at_stop);
    let (ms_before, ms_during) = (stopped_at - t0, resumed_at - stopped_at);
    eprintln!(
        "ingest: {ingest_before} steps in {ms_before} ms before the stop, {ingest_during} in \
        the {ms_during} ms of it"
    );
    assert!(
        2 * ingest_during * ms_before >= ingest_before * ms_during,
        "ingest slowed below half its rate while a remote learner was stopped"
    );
    for a in actors {
        assert_eq!(result_of(a)["steps"].as_u64().map(|s| s > 0), Some(true));
    }
    let st = c.status().unwrap();
    eprintln!("gateway: {:?}", st.remote);
    c.call(&ControlRequest::CloseExperiment { name: "stp".into() }).unwrap();
    assert_eq!(check_archive(root.path(), &id, &[(0, episodes), (1, episodes)]), 2 * episodes);
    d.stop();
}

/// The daemon SIGKILLed and restarted on its host while remote writers
/// and a remote learner on another host (network namespaces, TLS) are
/// attached: they see the new daemon's token, reopen the experiment and
/// the stream on it, the writers send again what it lacks, and every
/// episode is archived exactly once.
#[test]
fn remote_clients_reconnect_to_a_restarted_daemon_across_network_namespaces() {
    let Some(net) = Netns::new("rst") else { return };
    let root = Root::new();
    let r = root.path().to_str().unwrap();
    raed_cli(&["remote", "init", "--root", r, "--host", &net.ip_a]);
    let creds = root.path().join("creds-admin");
    raed_cli(&[
        "remote",
        "client",
        "box",
        "--role",
        "admin",
        "--out",
        creds.to_str().unwrap(),
        "--root",
        r,
    ]);
    let at = format!("tls/{}:7447", net.ip_a);
    let mut d = Daemon::start_in(&net.a, root.path(), &["--listen", &at]);
    let c = d.control();
    let created = c
        .call(&ControlRequest::CreateExperiment(spec(
            "re",
            Selection::default(),
            Schedule::OnlineOnly,
        )))
        .unwrap();
    let id = created["archive"].as_str().unwrap().to_string();
    drop(c);
    let env = [("RAED_CONNECT", at.as_str()), ("RAED_CREDENTIALS", creds.to_str().unwrap())];
    let actors: Vec<(u64, Child)> = (0..2u64)
        .map(|a| {
            let args = ["re".into(), a.to_string(), "120".into(), "pace=15".into()];
            (a, child_in(Some(&net.b), "actor", root.path(), &args, &env))
        })
        .collect();
    let args: Vec<String> = ["re", "40", "16", "5", "-1", "reconnect"].map(String::from).to_vec();
    let learner = child_in(Some(&net.b), "learner", root.path(), &args, &env);
    let until = Instant::now() + WATCHDOG;
    loop {
        let s = d.control().call(&ControlRequest::Status).unwrap();
        let e = &s["experiments"][0];
        if e["episodes"].as_u64().unwrap_or(0) >= 30
            && e["batches_served"].as_u64().unwrap_or(0) > 0
        {
            break;
        }
        assert!(Instant::now() < until, "nothing happened: {s}");
        std::thread::sleep(Duration::from_millis(20));
    }
    d.child.kill().unwrap();
    d.child.wait().unwrap();
    let d = Daemon::start_in(&net.a, root.path(), &["--listen", &at]);
    let v = result_of(learner);
    assert_eq!(v["reconnects"].as_u64(), Some(1), "{v}");
    for (a, kid) in actors {
        let r = result_of(kid);
        assert_eq!(r["reconnects"].as_u64(), Some(1), "actor {a}: {r}");
    }
    let c = d.control();
    let closed = c.call(&ControlRequest::CloseExperiment { name: "re".into() }).unwrap();
    assert_eq!(
        closed["archive"].as_str(),
        Some(id.as_str()),
        "the experiment went on in its archive"
    );
    assert_eq!(check_archive(root.path(), &id, &[(0, 120), (1, 120)]), 240);
    d.stop();
}
