//! `raed run` and `raed report` end to end, as a user runs them: a tiny
//! study (a scratch condition, one seed, and an RaE condition replaying it,
//! two seeds, SAC on `cartpole.balance`) produces its tables and its plot
//! files (curves, performance profiles); the report's numbers are those of
//! the metrics files, its robust statistics those of the final returns; the RaE run receives
//! offline items from the scratch run's archive (the daemon's counters and
//! the batches' source tags say so); a second study selecting the first
//! study's archive by tag receives items from it; a rerun skips complete
//! runs.

use serde_json::Value;
use std::path::Path;
use std::process::Command;

mod common;
use common::Root;

const COMMON: &str = r#"
task = "cartpole.balance"
algorithm = "sac"
agent = { policy_hidden = [32, 32], critic_hidden = [32, 32] }
seeds = [0]
env_steps = 1500
batch_size = 32
min_size = 300
updates_per_step = 0.25
eval_every_steps = 500
eval_episodes = 1
"#;

fn raed(root: &Path, args: &[&str]) -> (bool, String) {
    common::ensure_programs();
    let out = Command::new(env!("CARGO_BIN_EXE_raed"))
        .arg("--root")
        .arg(root)
        .args(args)
        .output()
        .unwrap();
    let text =
        format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    (out.status.success(), text)
}

fn json(p: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display())))
        .unwrap()
}

/// Every evaluation line of a metrics file: (env steps, return, final).
fn evals(p: &Path) -> Vec<(u64, f64, bool)> {
    std::fs::read_to_string(p)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<Value>(l).unwrap())
        .filter(|v| v["eval_return"].is_f64())
        .map(|v| {
            (
                v["env_steps"].as_u64().unwrap(),
                v["eval_return"].as_f64().unwrap(),
                v["final"].as_bool().unwrap_or(false),
            )
        })
        .collect()
}

/// What the live page showed of study `tinya` while it ran (`seen`, the
/// answers of `/api/studies`; `dom`, the page once a run had evaluated),
/// and its progress file at the end: every run complete, its curve every
/// evaluation of its metrics file.
fn check_progress(root: &Path, out: &Path, seen: &[Value], dom: Option<&str>) {
    let runs = ["prior/seed0", "rae/seed0", "rae/seed1"];
    assert!(!seen.is_empty(), "the live page never answered");
    let mut last: std::collections::HashMap<String, u64> = Default::default();
    // An answer with a run running, and one with a run complete, while
    // the study ran (its runner live).
    let (mut running, mut complete) = (false, false);
    for v in seen {
        let s = &v[0];
        assert_eq!(s["name"], "tinya", "{v}");
        let names: Vec<&str> =
            s["runs"].as_array().unwrap().iter().map(|r| r["run"].as_str().unwrap()).collect();
        assert_eq!(names, runs, "{v}");
        for r in s["runs"].as_array().unwrap() {
            let (name, p) =
                (r["run"].as_str().unwrap().to_string(), r["progress"].as_u64().unwrap());
            assert!(p >= last.get(&name).copied().unwrap_or(0), "{name}'s progress fell: {v}");
            last.insert(name, p);
            let live = s["state"] == "running" && s["live"] == true;
            running |= live && r["state"] == "running";
            complete |= live && r["state"] == "complete" && p >= 1500;
        }
    }
    assert!(
        running && complete,
        "none of {} answers showed a run running, or one complete, while the study ran: {:?}",
        seen.len(),
        seen.last()
    );
    let dom = dom.expect("no run had evaluated while the study ran");
    assert!(dom.contains(r#"data-study="tinya""#), "{dom}");
    for r in runs {
        assert!(
            dom.contains(&format!(r#"class="run" data-run="{r}""#)),
            "{r} not on the page: {dom}"
        );
    }
    assert!(dom.contains(r#"class="curve" data-run=""#), "no curve drawn: {dom}");

    let dir = root.join(raed_client::status::STUDIES_DIR);
    let files: Vec<_> = std::fs::read_dir(&dir).unwrap().flatten().map(|e| e.path()).collect();
    assert_eq!(files.len(), 1, "{files:?}");
    let doc: raed_client::status::StudyProgress =
        serde_json::from_slice(&std::fs::read(&files[0]).unwrap()).unwrap();
    assert_eq!(doc.state, "complete");
    for r in &doc.runs {
        let e = evals(&out.join(&r.run).join("metrics.jsonl"));
        assert_eq!(r.state, "complete", "{r:?}");
        assert!(r.progress >= 1500, "{r:?}");
        let want: Vec<(u64, f64)> = e.iter().map(|x| (x.0, x.1)).collect();
        assert_eq!(r.curve, want, "{}: the page's curve is not the metrics file's", r.run);
    }
}

#[test]
fn a_study_runs_reports_replays_and_resumes() {
    let root = Root::new();
    let work = tempfile::tempdir().unwrap();
    let out_a = work.path().join("a");
    let study_a = work.path().join("a.toml");
    std::fs::write(
        &study_a,
        format!(
            "name = \"tinya\"\n{COMMON}\n[[condition]]\nname = \"prior\"\nkind = \
            \"scratch\"\n\n[[condition]]\nname = \"rae\"\nkind = \"rae\"\nseeds = [0, 1]\nfrom = \
            [\"prior\"]\n"
        ),
    )
    .unwrap();
    // The study runs with the live page on (`--http`): its progress is
    // read from the page's API and, once a run has evaluated, the page
    // itself in Chromium, while it runs.
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    common::ensure_programs();
    let log_path = work.path().join("run-a.log");
    let mut run = Command::new(env!("CARGO_BIN_EXE_raed"))
        .arg("--root")
        .arg(root.path())
        .args(["run", study_a.to_str().unwrap(), "--out", out_a.to_str().unwrap()])
        .args(["--http", &format!("127.0.0.1:{port}")])
        .stdout(std::fs::File::create(&log_path).unwrap())
        .stderr(std::fs::File::create(work.path().join("run-a.err")).unwrap())
        .spawn()
        .unwrap();
    let (mut seen, mut dom) = (Vec::<Value>::new(), None);
    let st = loop {
        if let Some(st) = run.try_wait().unwrap() {
            break st;
        }
        if let Some((200, body)) = common::http_get(port, "/api/studies") {
            let v: Value = serde_json::from_str(&body).unwrap();
            // (A run's learner trains for under a second here, its start
            // takes seconds: the study, not a run, is caught part way.)
            let evaluated = v[0]["state"] == "running"
                && v[0]["runs"]
                    .as_array()
                    .is_some_and(|r| r.iter().any(|r| !r["curve"].as_array().unwrap().is_empty()));
            if dom.is_none() && evaluated {
                dom = Some(common::chromium_dom(&format!("http://127.0.0.1:{port}/")));
            }
            // (Empty until the runner has written its first progress.)
            if v.as_array().is_some_and(|a| !a.is_empty()) {
                seen.push(v);
            }
        }
        std::thread::sleep(std::time::Duration::from_millis(250));
    };
    let log = std::fs::read_to_string(work.path().join("run-a.err")).unwrap();
    assert!(st.success(), "raed run failed:\n{log}");
    assert!(log.contains(&format!("the live page: http://127.0.0.1:{port}/")), "{log}");
    check_progress(root.path(), &out_a, &seen, dom.as_deref());

    // The table and both plots.
    let md = std::fs::read_to_string(out_a.join("report.md")).unwrap();
    assert!(md.contains("| prior | scratch |") && md.contains("| rae | rae |"), "{md}");
    let png = std::fs::read(out_a.join("curves.png")).unwrap();
    assert!(
        png.len() > 10_000 && png.starts_with(b"\x89PNG\r\n\x1a\n"),
        "not a PNG of a plot ({} bytes)",
        png.len()
    );
    let svg = std::fs::read_to_string(out_a.join("curves.svg")).unwrap();
    assert!(
        svg.starts_with("<svg") && svg.contains("polyline") && svg.contains("prior (1 seed)"),
        "not the curves' SVG"
    );

    // The report's numbers are the metrics files'.
    let report = json(&out_a.join("report.json"));
    let conditions = report["conditions"].as_array().unwrap();
    assert_eq!(conditions.len(), 2);
    let mut finals = Vec::new();
    let mut all_finals = Vec::new();
    for (c, seeds) in conditions.iter().zip([1, 2]) {
        let label = c["label"].as_str().unwrap();
        let fins: Vec<f64> = (0..seeds)
            .map(|s| {
                evals(&out_a.join(label).join(format!("seed{s}")).join("metrics.jsonl"))
                    .iter()
                    .rev()
                    .find(|x| x.2)
                    .expect("a final evaluation")
                    .1
            })
            .collect();
        // `tensorboard --logdir OUT` shows each condition and seed as the
        // run `label/seedN`, read here by TensorBoard's own reader: its
        // last `eval/return` is the seed's final evaluation.
        for (s, fin) in fins.iter().enumerate() {
            let run = out_a.join(label).join(format!("seed{s}"));
            let tb = common::tensorboard_run(&run)["scalars"].clone();
            let last = tb["eval/return"].as_array().and_then(|v| v.last()).cloned();
            let last = last.unwrap_or_else(|| panic!("{}: no eval/return: {tb}", run.display()));
            assert_eq!(last[1].as_f64().map(|x| x as f32), Some(*fin as f32), "{}", run.display());
        }
        let e = evals(&out_a.join(label).join("seed0").join("metrics.jsonl"));
        let fin = fins[0];
        let mean = fins.iter().sum::<f64>() / seeds as f64;
        assert_eq!(c["final_returns"], serde_json::json!(fins), "{label}");
        assert!(
            (c["mean"].as_f64().unwrap() - mean).abs() < 1e-9,
            "{label}: the mean of its seeds"
        );
        assert!(
            md.contains(&format!(
                "| {label} | {} | sac | {seeds} | {mean:.1} |",
                c["kind"].as_str().unwrap()
            )),
            "{label} row of\n{md}"
        );
        // Robust statistics: with one or two seeds the IQM is the mean
        // (nothing is trimmed), and the bootstrap's 95% interval spans the
        // seeds' values.
        let iqm = &c["robust"]["final_return"]["iqm"];
        let (lo, hi) = (
            fins.iter().copied().fold(f64::INFINITY, f64::min),
            fins.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        );
        assert!(
            (iqm["point"].as_f64().unwrap() - mean).abs() < 1e-9
                && iqm["lo"].as_f64().unwrap() == lo
                && iqm["hi"].as_f64().unwrap() == hi,
            "{label}: {iqm}"
        );
        all_finals.push(fins.clone());
        // Each curve point is the mean of the seeds' evaluations, on the
        // 500-step grid: the learner's clock is the env-step count the
        // daemon stamps on each batch, so every grid point gets its
        // evaluation however fast the actors run (pacing bounds how far
        // they run ahead), then the final. The run-average return is the
        // mean of a run's curve.
        let curve = c["curve"].as_array().unwrap();
        let xs: Vec<u64> = curve.iter().map(|p| p["env_steps"].as_u64().unwrap()).collect();
        assert_eq!(xs, [500, 1000, 1500], "{label}: {curve:?}");
        let mut per_seed = vec![Vec::new(); seeds];
        for p in curve {
            let x = p["env_steps"].as_u64().unwrap();
            let mut sum = 0.0;
            for (s, run) in per_seed.iter_mut().enumerate() {
                let e = if s == 0 {
                    e.clone()
                } else {
                    evals(&out_a.join(label).join(format!("seed{s}")).join("metrics.jsonl"))
                };
                let v = if x == 1500 {
                    fins[s]
                } else {
                    e.iter().rev().find(|v| !v.2 && v.0 / 500 * 500 == x).unwrap().1
                };
                run.push(v);
                sum += v;
            }
            assert!(
                (p["mean"].as_f64().unwrap() - sum / seeds as f64).abs() < 1e-9,
                "{label} at {x}"
            );
        }
        let averages: Vec<f64> =
            per_seed.iter().map(|r| r.iter().sum::<f64>() / r.len() as f64).collect();
        let got: Vec<f64> =
            c["average_returns"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        assert!(
            got.len() == seeds && got.iter().zip(&averages).all(|(a, b)| (a - b).abs() < 1e-9),
            "{label}: {got:?} vs {averages:?}"
        );
        finals.push(fin);
    }
    let pct = conditions[1]["percent_of_scratch"].as_f64().unwrap();
    let rae_mean = all_finals[1].iter().sum::<f64>() / 2.0;
    assert!((pct - 100.0 * rae_mean / finals[0]).abs() < 1e-9);
    // P(rae > prior): the share of (rae seed, prior seed) pairs rae wins,
    // ties counting half.
    let wins: f64 = all_finals[1]
        .iter()
        .map(|&x| {
            if x > finals[0] {
                1.0
            } else if x == finals[0] {
                0.5
            } else {
                0.0
            }
        })
        .sum::<f64>()
        / 2.0;
    let poi = &conditions[1]["robust"]["improvement"];
    assert_eq!(poi["over"], "prior");
    assert!((poi["final_return"]["point"].as_f64().unwrap() - wins).abs() < 1e-9, "{poi}");
    assert!(
        conditions[0]["robust"]["improvement"].is_null(),
        "the baseline is not compared with itself"
    );
    assert!(md.contains("| condition | seeds | IQM final [95% CI] |"), "{md}");
    let png = std::fs::read(out_a.join("profiles.png")).unwrap();
    assert!(
        png.len() > 10_000 && png.starts_with(b"\x89PNG\r\n\x1a\n"),
        "not a PNG of the profiles"
    );
    let profiles = report["profiles"].as_array().unwrap();
    assert_eq!(profiles.len(), 2);
    for p in profiles {
        let share = p["share"].as_array().unwrap();
        assert_eq!(share[0]["point"].as_f64().unwrap(), 1.0, "every return is above 0: {p}");
    }

    // The RaE run replayed the prior run's archive at 1/2.
    let prior = json(&out_a.join("prior/seed0/run.json"));
    let rae = json(&out_a.join("rae/seed0/run.json"));
    let prior_id = prior["archive"].as_str().unwrap().to_string();
    assert_eq!(prior["status"], "complete");
    assert!(prior["seal"]["steps"].as_u64().unwrap() >= 1500, "{prior}");
    assert_eq!(rae["sources"], serde_json::json!([prior_id]));
    let d = &rae["daemon_status"];
    let (off, on) = (d["offline_items"].as_u64().unwrap(), d["online_items"].as_u64().unwrap());
    assert!(
        off > 0 && (off as i64 - on as i64).abs() <= 1,
        "daemon counters: {off} offline, {on} online"
    );
    let by_archive = rae["summary"]["offline_items_by_archive"].as_object().unwrap();
    assert_eq!(
        by_archive.keys().collect::<Vec<_>>(),
        vec![&prior_id],
        "source tags name the prior archive only"
    );
    assert_eq!(
        by_archive[&prior_id].as_u64().unwrap(),
        rae["summary"]["offline_items"].as_u64().unwrap()
    );
    assert_eq!(prior["daemon_status"]["offline_items"], 0);

    // A second study selects the first study's archive by its tag.
    let out_b = work.path().join("b");
    let study_b = work.path().join("b.toml");
    std::fs::write(
        &study_b,
        format!(
            "name = \"tinyb\"\naction_repeat = 2\n{COMMON}\n[[condition]]\nname = \
            \"rae\"\nkind = \"rae\"\nmodel_set = [\"body_mass:pole_1=*1.5\"]\nratio = 0.25\nselect \
            = [{{ archives = {{ tags = [\"tinya/prior\"] }} }}]\n"
        ),
    )
    .unwrap();
    let (ok, log) =
        raed(root.path(), &["run", study_b.to_str().unwrap(), "--out", out_b.to_str().unwrap()]);
    assert!(ok, "second study failed:\n{log}");
    let rb = json(&out_b.join("rae/seed0/run.json"));
    let by_archive = rb["summary"]["offline_items_by_archive"].as_object().unwrap();
    assert_eq!(by_archive.keys().collect::<Vec<_>>(), vec![&prior_id], "{rb}");
    let d = &rb["daemon_status"];
    let (off, on) =
        (d["offline_items"].as_u64().unwrap() as f64, d["online_items"].as_u64().unwrap() as f64);
    assert!(
        off > 0.0 && (off / (off + on) - 0.25).abs() < 0.01,
        "realised share {}",
        off / (off + on)
    );
    // Its changed dynamics and its action repeat are in its archive's
    // metadata, and inspect shows them; the learner evaluated with them too.
    let id = rb["archive"].as_str().unwrap();
    let (ok, text) = raed(root.path(), &["archives", "inspect", id]);
    assert!(ok && text.contains("dynamics   body_mass:pole_1=*1.5"), "{text}");
    assert!(text.contains("repeat     2 control steps per action"), "{text}");
    let (ok, text) = raed(root.path(), &["archives", "inspect", &prior_id]);
    assert!(ok && !text.contains("dynamics") && !text.contains("repeat "), "{text}");
    let learner = std::fs::read_to_string(out_b.join("rae/seed0/learner.log")).unwrap();
    assert!(
        learner.contains("body_mass:pole_1"),
        "the learner does not say it evaluates on changed dynamics:\n{learner}"
    );
    assert!(learner.contains("evaluating with action repeat 2"), "{learner}");
    // Some 1500 actions of 2 control steps each: balance's episodes (1000
    // control steps) have 500 actions, so the run's archive holds at least
    // 3 (at the task's own control step, 1000 actions each, at most 2).
    assert!(rb["seal"]["episodes"].as_u64().unwrap() >= 3, "{rb}");

    // A rerun skips both complete runs and changes none of them.
    let before = std::fs::read(out_a.join("rae/seed0/run.json")).unwrap();
    let (ok, log) =
        raed(root.path(), &["run", study_a.to_str().unwrap(), "--out", out_a.to_str().unwrap()]);
    assert!(ok, "rerun failed:\n{log}");
    assert_eq!(log.matches("is complete: skipped").count(), 3, "{log}");
    assert_eq!(std::fs::read(out_a.join("rae/seed0/run.json")).unwrap(), before);
}

/// A study on pixels: actors render frames, the learner trains SAC through
/// the encoder and publishes pixel policies (encoder and MLP), the actors
/// decode and act with them (a policy they could not decode would end
/// them: no actor is replaced), the learner evaluates on rendered frames.
#[test]
fn a_pixel_study_runs_end_to_end() {
    let root = Root::new();
    let work = tempfile::tempdir().unwrap();
    let out = work.path().join("p");
    let study = work.path().join("p.toml");
    std::fs::write(
        &study,
        r#"name = "tinyp"
task = "cartpole.balance"
pixels = "24x24"
algorithm = "sac"
agent = { policy_hidden = [16], critic_hidden = [16], encoder = { channels = [4], blocks = [1], features = 16 } }
seeds = [0]
env_steps = 1000
batch_size = 16
min_size = 200
updates_per_step = 0.25
eval_every_steps = 500
eval_episodes = 1

[[condition]]
name = "scratch"
kind = "scratch"
"#,
    )
    .unwrap();
    let (ok, log) =
        raed(root.path(), &["run", study.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(ok, "raed run failed:\n{log}");
    let run = json(&out.join("scratch/seed0/run.json"));
    assert_eq!(run["status"], "complete", "{run}");
    assert_eq!(
        run["actor_restarts"], 0,
        "an actor failed (a pixel policy it could not use?): {run}"
    );
    assert!(run["summary"]["updates"].as_u64().unwrap() > 100, "{run}");
    let e = evals(&out.join("scratch/seed0/metrics.jsonl"));
    assert!(
        e.iter().any(|x| x.2) && e.iter().all(|x| x.1.is_finite() && x.1 > 0.0),
        "evaluations: {e:?}"
    );
    let learner = std::fs::read_to_string(out.join("scratch/seed0/learner.log")).unwrap();
    assert!(
        learner.contains("pixels 1x24x24x3 through the encoder"),
        "the learner did not train on frames:\n{learner}"
    );
}

/// What the real run would refuse, the dry run refuses first, with the
/// value named: numbers out of bounds, a plan that would be millions of
/// runs, a condition with no budget, an unknown task or agent, an agent
/// setting the agent does not have, model edits the task cannot take.
#[test]
fn bad_study_values_are_refused_by_the_dry_run() {
    let root = Root::new();
    let work = tempfile::tempdir().unwrap();
    let scratch = "[[condition]]\nname = \"s\"\nkind = \"scratch\"\n";
    let cases: &[(&str, &str, &str)] = &[
        ("gamma = nan\n", scratch, "gamma = NaN"),
        ("gamma = 5.0\n", scratch, "gamma = 5"),
        ("nstep = 0\n", scratch, "nstep = 0"),
        ("action_repeat = 0\n", scratch, "action_repeat = 0"),
        (
            "",
            "[[condition]]\nname = \"s\"\nkind = \"scratch\"\nenv_steps = 0\n",
            "env_steps must be > 0",
        ),
        (
            "",
            "[[condition]]\nname = \"s\"\nkind = \"scratch\"\n[[condition]]\nname = \"r\"\nkind = \
            \"rae\"\nfrom = [\"s\"]\niterations = 100000\n",
            "at most 100",
        ),
        (
            "",
            "[[condition]]\nname = \"s\"\nkind = \"scratch\"\nalgorithm = \"nosuch\"\n",
            "unknown algorithm",
        ),
        (
            "",
            "[[condition]]\nname = \"s\"\nkind = \"scratch\"\nagent = { no_such_setting = 1 }\n",
            "no_such_setting",
        ),
        ("model_set = [\"body_mass:no_such_body=+1\"]\n", scratch, "no_such_body"),
        (
            "",
            "[[condition]]\nname = \"s\"\nkind = \"scratch\"\nmodel_set = \
            [\"body_mass:pole_1=-5\"]\n",
            "a mass must be > 0",
        ),
        (
            "",
            "[[condition]]\nname = \"s\"\nkind = \"scratch\"\nmodel_set = [\"mass:pole_1=1\"]\n",
            "unknown field",
        ),
    ];
    let mut checked = 0;
    for (i, (top, conditions, want)) in cases.iter().enumerate() {
        let path = work.path().join(format!("bad{i}.toml"));
        std::fs::write(&path, format!("name = \"bad{i}\"\n{top}{COMMON}\n{conditions}")).unwrap();
        let (ok, text) = raed(root.path(), &["run", path.to_str().unwrap(), "--dry-run"]);
        assert!(!ok, "case {i} ({want}) was accepted: {text}");
        assert!(text.contains(want), "case {i}: wanted {want:?} in: {text}");
        checked += 1;
    }
    // An unknown task (COMMON names the task, so it is replaced).
    let path = work.path().join("badtask.toml");
    std::fs::write(
        &path,
        format!(
            "name = \"badtask\"\n{}\n{scratch}",
            COMMON.replace("cartpole.balance", "nosuch.task")
        ),
    )
    .unwrap();
    let (ok, text) = raed(root.path(), &["run", path.to_str().unwrap(), "--dry-run"]);
    assert!(!ok && text.contains("nosuch.task"), "{text}");
    // The same study with good values plans.
    let path = work.path().join("good.toml");
    std::fs::write(&path, format!("name = \"good\"\n{COMMON}\n{scratch}")).unwrap();
    let (ok, text) = raed(root.path(), &["run", path.to_str().unwrap(), "--dry-run"]);
    assert!(ok, "{text}");
    assert_eq!(checked, cases.len());
}

/// Every study file the fuzzer kept (`fuzz/corpus/study/`) and every crash
/// it found (`fuzz/regressions/study/`) parses, checks and plans without a
/// panic (the fuzzer itself runs outside CI: `fuzz/README.md`).
#[test]
fn every_kept_study_fuzz_input_runs_through_its_target() {
    let base = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz");
    let mut n = 0;
    for dir in [base.join("corpus/study"), base.join("regressions/study")] {
        let Ok(rd) = std::fs::read_dir(&dir) else { continue };
        for f in rd.flatten() {
            let data = std::fs::read(f.path()).unwrap();
            let r = std::panic::catch_unwind(|| raed_study::fuzz_parse(&data));
            assert!(r.is_ok(), "the study target panicked on {}", f.path().display());
            n += 1;
        }
    }
    assert!(n > 0, "no corpus for the study target");
}

/// Every study of `studies/` parses, passes the study checks and plans
/// (as `raed run --dry-run` does, but for the checks by `rae-actor` and
/// `rae-learner`, left out to keep this test light), so a study file a
/// commit breaks fails here, not hours into a run.
#[test]
fn every_study_of_the_repository_parses_and_plans() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../studies");
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .collect();
    files.sort();
    assert!(files.len() >= 10, "{} study files in {}", files.len(), dir.display());
    for f in &files {
        let text = std::fs::read_to_string(f).unwrap();
        let study = raed_study::file::Study::parse(&text)
            .unwrap_or_else(|e| panic!("{}: {e:#}", f.display()));
        let plan = study
            .plan(Path::new("/nonexistent/raed-studies"))
            .unwrap_or_else(|e| panic!("{}: {e:#}", f.display()));
        assert!(
            plan.groups.iter().map(Vec::len).sum::<usize>() > 0,
            "{}: no run planned",
            f.display()
        );
    }
}
