//! `raed run STUDY.toml`: the study's plan, end to end. It starts a daemon
//! if none runs on the root, and for every run creates an experiment,
//! spawns its learner and actor processes, shows live progress, stops it
//! at its budget, seals its archive and leaves the run's config, metrics,
//! checkpoint and archive id in its directory. Conditions that replay data
//! name earlier conditions (`from`), whose archives are found through
//! their runs' `run.json`. A failed run is recorded and the others go on;
//! a rerun skips complete runs (and retries the rest); Ctrl-C stops
//! cleanly (runs in flight end `interrupted` and rerun from the start next
//! time).

use crate::child::{sigterm, terminate};
use crate::daemon::DaemonHandle;
use crate::file::Study;
use crate::plan::{Phase, RunPlan};
use crate::progress::Progress;
use crate::record::{read_record, write_record, RunRecord, RunStatus};
use crate::spawn::{check_agent, program, spawn_actor, task_schema, ACTOR_RESTARTS};
use anyhow::{anyhow, bail, Context, Result};
use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};
use raed_client::ipc::control::Closed;
use raed_client::ipc::control::{Control, ControlRequest, ExperimentSpec, RateLimits};
use raed_client::select::{ArchiveSelector, Selection, SourceSpec};
use raed_client::status::{ExperimentStatus, RunProgress};
use serde_json::{json, Value};
use std::io::{Read, Seek, SeekFrom};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Set by SIGINT or SIGTERM while a study runs.
static STOP: std::sync::LazyLock<std::sync::Arc<AtomicBool>> =
    std::sync::LazyLock::new(Default::default);

/// Options of `raed run`.
pub struct RunOptions {
    pub study: PathBuf,
    pub root: PathBuf,
    pub root_given: bool,
    pub out: Option<PathBuf>,
    /// Print the plan and exit.
    pub dry_run: bool,
    /// The live page's address for the daemon the study starts.
    pub http: Option<String>,
}

/// Follows a learner's metrics file.
#[derive(Default)]
struct Tail {
    offset: u64,
    partial: Vec<u8>,
    update: u64,
    env_steps: u64,
    eval: Option<f64>,
    share: Option<f64>,
    seconds: f64,
    new_eval: bool,
    /// Every evaluation: (env steps, return).
    curve: Vec<(u64, f64)>,
}

impl Tail {
    fn poll(&mut self, path: &Path) {
        let Ok(mut f) = std::fs::File::open(path) else { return };
        if f.seek(SeekFrom::Start(self.offset)).is_err() {
            return;
        }
        let mut buf = Vec::new();
        if f.read_to_end(&mut buf).is_err() {
            return;
        }
        self.offset += buf.len() as u64;
        self.partial.extend_from_slice(&buf);
        while let Some(nl) = self.partial.iter().position(|&b| b == b'\n') {
            let line: Vec<u8> = self.partial.drain(..=nl).collect();
            let Ok(v) = serde_json::from_slice::<Value>(&line) else { continue };
            self.update = v["update"].as_u64().unwrap_or(self.update);
            self.env_steps = v["env_steps"].as_u64().unwrap_or(self.env_steps);
            self.seconds = v["seconds"].as_f64().unwrap_or(self.seconds);
            if let Some(s) = v["offline_share"].as_f64() {
                self.share = Some(s);
            }
            if let Some(r) = v["eval_return"].as_f64() {
                self.eval = Some(r);
                self.new_eval = true;
                self.curve.push((self.env_steps, r));
            }
        }
    }
}

impl Tail {
    /// What the live page shows of a run from its metrics so far.
    fn fill(&self, r: &mut RunProgress, online: bool) {
        r.progress = if online { self.env_steps } else { self.update };
        r.updates = self.update;
        r.offline_share = self.share;
        r.curve.clone_from(&self.curve);
    }
}

/// A run in flight.
struct Active {
    plan: RunPlan,
    learner: Child,
    actors: Vec<Child>,
    started: Instant,
    actors_done_at: Option<Instant>,
    tail: Tail,
    bar: ProgressBar,
    sources: Vec<String>,
    init_from: Option<PathBuf>,
    actor_restarts: u64,
}

/// The archive ids a run replays: the complete runs of the labels it
/// names (all seeds, or its own), as one source with its episode filter,
/// plus its explicit sources.
fn sources_of(plan: &RunPlan, groups: &[Vec<RunPlan>]) -> Result<(Selection, Vec<String>)> {
    let mut ids = Vec::new();
    for label in &plan.from {
        for r in groups
            .iter()
            .flatten()
            .filter(|r| &r.label == label && (!plan.same_seed || r.seed == plan.seed))
        {
            let rec = read_record(&r.dir)
                .filter(|x| x.status == RunStatus::Complete)
                .ok_or_else(|| anyhow!("run {} is not complete", r.dir.display()))?;
            let id =
                rec.archive.ok_or_else(|| anyhow!("run {} has no archive", r.dir.display()))?;
            if rec.seal.as_ref().and_then(|s| s["episodes"].as_u64()).unwrap_or(0) > 0 {
                ids.push(id);
            }
        }
    }
    let mut sources = Vec::new();
    if !ids.is_empty() {
        sources.push(SourceSpec {
            archives: ArchiveSelector::Ids(ids.clone()),
            episodes: plan.episodes,
            weight: None,
        });
    }
    sources.extend(plan.select.iter().cloned());
    if plan.schedule.uses_offline() && sources.is_empty() {
        bail!("{} replays data but its sources hold no episodes", plan.experiment);
    }
    Ok((Selection { sources }, ids))
}

/// The checkpoint of the label's best complete run (by its final
/// evaluation return).
fn best_checkpoint(label: &str, groups: &[Vec<RunPlan>]) -> Result<PathBuf> {
    let mut best: Option<(f64, PathBuf)> = None;
    for r in groups.iter().flatten().filter(|r| r.label == label) {
        let rec = read_record(&r.dir)
            .filter(|x| x.status == RunStatus::Complete)
            .ok_or_else(|| anyhow!("run {} is not complete", r.dir.display()))?;
        let ret = rec
            .summary
            .as_ref()
            .and_then(|s| s["last_eval_return"].as_f64())
            .unwrap_or(f64::NEG_INFINITY);
        if best.as_ref().is_none_or(|(b, _)| ret > *b) {
            best = Some((ret, r.dir.join("checkpoint")));
        }
    }
    best.map(|b| b.1).ok_or_else(|| anyhow!("no run of `{label}`"))
}

fn start_run(
    study: &Study,
    plan: &RunPlan,
    groups: &[Vec<RunPlan>],
    root: &Path,
    mp: &MultiProgress,
) -> Result<Active> {
    if plan.dir.exists() {
        std::fs::remove_dir_all(&plan.dir)
            .with_context(|| format!("cannot clear {}", plan.dir.display()))?;
    }
    std::fs::create_dir_all(&plan.dir)?;
    let (selection, sources) = sources_of(plan, groups)?;
    let init_from =
        plan.init_from_best_of.as_deref().map(|l| best_checkpoint(l, groups)).transpose()?;
    let schema = task_schema(study, &plan.task, &plan.model_set)?;
    let online = plan.phase == Phase::Online;
    let spi = study.batch_size as f64 * study.updates_per_step;
    // Paced: the learner samples `updates_per_step` batches per inserted
    // step; either side may run 200 steps (plus a chunk) ahead.
    let rate = if online {
        RateLimits {
            min_size_to_sample: study.min_size,
            samples_per_insert: Some(spi),
            error_buffer: spi * 232.0 + study.batch_size as f64,
            max_wait_ms: 60_000,
            ..RateLimits::default()
        }
    } else {
        RateLimits::default()
    };
    let spec = ExperimentSpec {
        name: plan.experiment.clone(),
        task: plan.task.clone(),
        algorithm: plan.algorithm.clone(),
        seed: plan.seed,
        tags: vec![
            format!("study={}", plan.study),
            format!("condition={}", plan.condition),
            format!("{}/{}", plan.study, plan.label),
            format!("seed={}", plan.seed),
            format!("iteration={}", plan.iteration),
        ],
        schema,
        ring_capacity: if online {
            study.ring_capacity.unwrap_or(plan.budget + 10_000)
        } else {
            1024
        },
        selection,
        schedule: plan.schedule,
        rate,
        chunk_steps: 32,
        model_edits: plan.model_set.clone(),
        action_repeat: study.action_repeat,
    };
    let ctl = Control::connect(root)?;
    if let Err(e) = ctl.call(&ControlRequest::CreateExperiment(spec.clone())) {
        if !e.to_string().contains("exists") {
            return Err(anyhow!("creating experiment {}: {e}", plan.experiment));
        }
        // Left open by an earlier, interrupted runner: seal it, start anew.
        ctl.call(&ControlRequest::CloseExperiment { name: plan.experiment.clone() })?;
        ctl.call(&ControlRequest::CreateExperiment(spec.clone()))
            .with_context(|| format!("creating experiment {}", plan.experiment))?;
    }
    std::fs::write(plan.dir.join("agent.toml"), &plan.agent_config)?;
    std::fs::write(
        plan.dir.join("config.json"),
        serde_json::to_vec_pretty(&json!({
            "plan": plan,
            "experiment": spec,
            "sources": sources,
            "init_from": init_from,
        }))?,
    )?;
    let mut learner = Command::new(program("rae-learner")?);
    learner
        .arg("--root")
        .arg(root)
        .args(["-x", &plan.experiment, "--task", &plan.task, "--algo", &plan.algorithm])
        .arg("--config")
        .arg(plan.dir.join("agent.toml"))
        .args(["--seed", &plan.seed.to_string(), "--threads", &study.threads.to_string()])
        .args(study.device.as_deref().map(|d| ["--device", d]).into_iter().flatten())
        .args([
            "--batch-size",
            &study.batch_size.to_string(),
            "--nstep",
            &study.nstep.to_string(),
            "--gamma",
            &study.gamma.to_string(),
        ])
        .args([
            "--eval-episodes",
            &plan.eval_episodes.to_string(),
            "--eval-seed",
            &(1_000_000 + plan.seed).to_string(),
        ])
        .arg("--metrics")
        .arg(plan.dir.join("metrics.jsonl"))
        .arg("--checkpoint-dir")
        .arg(plan.dir.join("checkpoint"))
        .args(["--progress-secs", "60"]);
    for e in &plan.model_set {
        learner.args(["--model-set", e]);
    }
    if study.action_repeat != 1 {
        learner.args(["--action-repeat", &study.action_repeat.to_string()]);
    }
    if online {
        learner.args([
            "--max-env-steps",
            &plan.budget.to_string(),
            "--eval-every-steps",
            &plan.eval_every_steps.to_string(),
        ]);
    } else {
        // Offline: no environment steps; one evaluation, at the end.
        learner.args([
            "--max-updates",
            &plan.budget.to_string(),
            "--eval-every-steps",
            &u64::MAX.to_string(),
        ]);
    }
    if plan.reset_every > 0 {
        learner.args(["--reset-every", &plan.reset_every.to_string()]);
    }
    if let Some(s) = &plan.selector {
        learner.args(["--selector", s]);
    }
    if let Some(c) = &init_from {
        learner.arg("--init-from").arg(c);
    }
    if let Some(camera) = study
        .pixels
        .as_deref()
        .and_then(|p| p.split_once(':'))
        .map(|(_, c)| c)
        .filter(|c| !c.is_empty())
    {
        learner.args(["--camera", camera]); // evaluation renders what the actors see
    }
    let learner = learner
        .stdin(Stdio::null())
        .stdout(std::fs::File::create(plan.dir.join("learner.json"))?)
        .stderr(std::fs::File::create(plan.dir.join("learner.log"))?)
        .process_group(0)
        .spawn()
        .context("cannot start the learner")?;
    let mut actors = Vec::new();
    if online {
        for k in 0..study.actors {
            actors.push(spawn_actor(study, plan, root, k, 0)?);
        }
    }
    let bar = mp.add(ProgressBar::new(plan.budget));
    bar.set_style(
        ProgressStyle::with_template("{prefix:<28} [{bar:24}] {pos:>7}/{len:7} {msg}")
            .expect("a valid template")
            .progress_chars("=> "),
    );
    bar.set_prefix(format!("{}/seed{}", plan.label, plan.seed));
    bar.set_message(if online { "starting" } else { "offline updates" });
    Ok(Active {
        plan: plan.clone(),
        learner,
        actors,
        started: Instant::now(),
        actors_done_at: None,
        tail: Tail::default(),
        bar,
        sources,
        init_from,
        actor_restarts: 0,
    })
}

/// Polls a run; `Some` once it has ended.
fn poll_run(
    study: &Study,
    a: &mut Active,
    root: &Path,
    mp: &MultiProgress,
    hidden: bool,
) -> Result<Option<RunRecord>> {
    a.tail.poll(&a.plan.dir.join("metrics.jsonl"));
    let online = a.plan.phase == Phase::Online;
    a.bar.set_position(if online {
        a.tail.env_steps.min(a.plan.budget)
    } else {
        a.tail.update.min(a.plan.budget)
    });
    let ups = if a.tail.seconds > 0.0 { a.tail.update as f64 / a.tail.seconds } else { 0.0 };
    let eval = a.tail.eval.map(|r| format!("{r:.1}")).unwrap_or_else(|| "-".into());
    let share = a.tail.share.map(|s| format!("{s:.3}")).unwrap_or_else(|| "-".into());
    a.bar.set_message(format!(
        "updates {} ({ups:.0}/s) | eval {eval} | offline share {share}",
        a.tail.update
    ));
    if a.tail.new_eval {
        a.tail.new_eval = false;
        if hidden {
            eprintln!(
                "raed run: {}/seed{}: env steps {} | updates {} | eval return {eval} | \
                offline share {share}",
                a.plan.label, a.plan.seed, a.tail.env_steps, a.tail.update
            );
        }
    }
    let stopping = STOP.load(Ordering::SeqCst);
    let status = match a.learner.try_wait()? {
        Some(s) => Some(s),
        None if stopping => {
            terminate(&mut a.learner, Duration::from_secs(5));
            None
        }
        None => {
            // An actor that failed (a crash, a lost daemon connection) while
            // the run goes on is replaced, a few times at most; one that
            // ended its step budget is not.
            for k in 0..a.actors.len() {
                if let Ok(Some(st)) = a.actors[k].try_wait() {
                    if !st.success()
                        && a.actor_restarts < ACTOR_RESTARTS
                        && a.tail.env_steps < a.plan.budget
                    {
                        a.actor_restarts += 1;
                        let line = format!(
                            "raed run: {}/seed{}: actor {k} exited ({st}); starting a replacement",
                            a.plan.label, a.plan.seed
                        );
                        if mp.println(&line).is_err() || hidden {
                            eprintln!("{line}");
                        }
                        a.actors[k] = spawn_actor(study, &a.plan, root, k, a.actor_restarts)?;
                    }
                }
            }
            if online && a.actors.iter_mut().all(|c| matches!(c.try_wait(), Ok(Some(_)))) {
                let since = *a.actors_done_at.get_or_insert_with(Instant::now);
                if since.elapsed() > Duration::from_secs(120) {
                    terminate(&mut a.learner, Duration::from_secs(5));
                    return finish(
                        a,
                        root,
                        mp,
                        RunStatus::Failed,
                        Some(
                            "every actor exited before the budget was reached; see actor-*.log"
                                .into(),
                        ),
                    )
                    .map(Some);
                }
            }
            return Ok(None);
        }
    };
    let (state, err) = match status {
        _ if stopping => (RunStatus::Interrupted, Some("stopped by a signal".to_string())),
        Some(s) if s.success() => (RunStatus::Complete, None),
        Some(s) => (
            RunStatus::Failed,
            Some(format!(
                "the learner exited with {s}: {}",
                log_tail(&a.plan.dir.join("learner.log"))
            )),
        ),
        None => (RunStatus::Interrupted, None),
    };
    finish(a, root, mp, state, err).map(Some)
}

fn log_tail(p: &Path) -> String {
    let t = std::fs::read_to_string(p).unwrap_or_default();
    let lines: Vec<&str> = t.lines().collect();
    lines[lines.len().saturating_sub(5)..].join(" / ")
}

fn finish(
    a: &mut Active,
    root: &Path,
    mp: &MultiProgress,
    status: RunStatus,
    error: Option<String>,
) -> Result<RunRecord> {
    // Actors stop on SIGTERM and flush; the limiter may hold their last
    // chunks (the learner has stopped sampling), so after a moment the
    // experiment is closed (its open episodes end truncated and are
    // archived), which ends any wait of theirs, and stragglers are killed.
    a.actors.iter_mut().for_each(sigterm);
    let deadline = Instant::now() + Duration::from_secs(3);
    while Instant::now() < deadline
        && !a.actors.iter_mut().all(|c| matches!(c.try_wait(), Ok(Some(_))))
    {
        std::thread::sleep(Duration::from_millis(20));
    }
    let ctl = Control::connect(root)?;
    let daemon_status = ctl
        .call_as::<Vec<ExperimentStatus>>(&ControlRequest::ListExperiments)
        .ok()
        .and_then(|list| list.into_iter().find(|e| e.name == a.plan.experiment))
        .and_then(|e| serde_json::to_value(e).ok());
    let closed =
        ctl.call_as::<Closed>(&ControlRequest::CloseExperiment { name: a.plan.experiment.clone() });
    let (archive, seal) = match &closed {
        Ok(c) => (Some(c.archive.clone()), serde_json::to_value(&c.seal).ok()),
        Err(_) => (None, None),
    };
    for c in &mut a.actors {
        terminate(c, Duration::from_secs(10));
    }
    let summary = std::fs::read_to_string(a.plan.dir.join("learner.json"))
        .ok()
        .and_then(|t| t.lines().rev().find_map(|l| serde_json::from_str::<Value>(l).ok()))
        .map(|v| v["summary"].clone());
    let mut status = status;
    let mut error = error;
    if status == RunStatus::Complete {
        if let Err(e) = &closed {
            status = RunStatus::Failed;
            error = Some(format!("sealing the archive: {e}"));
        }
    }
    let rec = RunRecord {
        status,
        plan: a.plan.clone(),
        archive,
        sources: a.sources.clone(),
        init_from: a.init_from.clone(),
        summary,
        seal,
        daemon_status,
        actor_restarts: a.actor_restarts,
        wall_seconds: a.started.elapsed().as_secs_f64(),
        error,
    };
    write_record(&rec)?;
    let ret = rec
        .summary
        .as_ref()
        .and_then(|s| s["last_eval_return"].as_f64())
        .map(|r| format!("{r:.1}"))
        .unwrap_or_else(|| "-".into());
    a.bar.finish_and_clear();
    mp.remove(&a.bar);
    let line = format!(
        "raed run: {}/seed{} {status} in {:.0} s | final eval return {ret}",
        a.plan.label, a.plan.seed, rec.wall_seconds
    );
    if mp.println(&line).is_err() || a.bar.is_hidden() {
        eprintln!("{line}");
    }
    Ok(rec)
}

/// `raed run`: runs the study's plan; returns its output directory and
/// the runs that failed (a failed run does not stop the others).
pub fn run(o: &RunOptions) -> Result<(PathBuf, Vec<String>)> {
    let study = Study::load(&o.study)?;
    let out = o
        .out
        .clone()
        .or_else(|| study.out.clone())
        .unwrap_or_else(|| PathBuf::from("runs").join(&study.name));
    let root = if o.root_given {
        o.root.clone()
    } else {
        study.root.clone().unwrap_or_else(|| o.root.clone())
    };
    let plan = study.plan(&out)?;
    // What the runs' programs would refuse is told now, with the dry run
    // too: each task's schema from rae-actor, and each agent with its
    // settings, n-step item and task checked by rae-learner.
    let mut schemas = std::collections::BTreeMap::new();
    for (task, edits) in plan
        .groups
        .iter()
        .flatten()
        .map(|r| (r.task.clone(), r.model_set.clone()))
        .collect::<std::collections::BTreeSet<_>>()
    {
        let schema = task_schema(&study, &task, &edits)?;
        schemas.insert(task, schema);
    }
    let mut checked = std::collections::BTreeSet::new();
    for r in plan.groups.iter().flatten() {
        if checked.insert((r.task.clone(), r.algorithm.clone(), r.agent_config.clone())) {
            check_agent(&study, r, &schemas[&r.task])?;
        }
    }
    if o.dry_run {
        for g in &plan.groups {
            for r in g {
                println!(
                    "{:<28} {:?} {:?} algo {} budget {} from {:?} -> {}",
                    format!("{}/seed{}", r.label, r.seed),
                    r.phase,
                    r.schedule,
                    r.algorithm,
                    r.budget,
                    r.from,
                    r.dir.display()
                );
            }
        }
        return Ok((out, Vec::new()));
    }
    std::fs::create_dir_all(&out)?;
    std::fs::write(out.join("study.toml"), std::fs::read(&o.study)?)?;
    std::fs::write(
        out.join("study.json"),
        serde_json::to_vec_pretty(&json!({ "study": study, "root": root, "runs": plan.groups }))?,
    )?;
    STOP.store(false, Ordering::SeqCst);
    for signal in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(signal, std::sync::Arc::clone(&STOP))?;
    }
    let mut daemon = DaemonHandle::ensure(&root, &out.join("daemon.log"), o.http.as_deref())?;
    if let Some(page) = daemon.page() {
        eprintln!("raed run: the live page: {page}");
    }
    let mut progress =
        Progress::new(&root, &study.name, &out, &plan.groups.iter().flatten().collect::<Vec<_>>());
    progress.write(true);
    let mp = MultiProgress::with_draw_target(ProgressDrawTarget::stderr());
    let hidden = mp.is_hidden();
    let total: usize = plan.groups.iter().map(Vec::len).sum();
    let mut done = 0usize;
    let mut failures: Vec<String> = Vec::new();
    let result = (|| -> Result<()> {
        for g in &plan.groups {
            let mut queue: Vec<&RunPlan> = Vec::new();
            for r in g {
                if read_record(&r.dir).is_some_and(|x| x.status == RunStatus::Complete) {
                    done += 1;
                    let mut tail = Tail::default();
                    tail.poll(&r.dir.join("metrics.jsonl"));
                    progress.update(r, |p| {
                        tail.fill(p, r.phase == Phase::Online);
                        p.state = "complete".into();
                    });
                    eprintln!("raed run: {}/seed{} is complete: skipped", r.label, r.seed);
                } else {
                    queue.push(r);
                }
            }
            queue.reverse();
            let mut active: Vec<Active> = Vec::new();
            while !queue.is_empty() || !active.is_empty() {
                while active.len() < study.parallel && !STOP.load(Ordering::SeqCst) {
                    let Some(r) = queue.pop() else { break };
                    match start_run(&study, r, &plan.groups, &root, &mp) {
                        Ok(a) => {
                            progress.update(r, |p| p.state = "running".into());
                            active.push(a);
                        }
                        Err(e) => {
                            let line = format!("{}/seed{}: cannot start: {e:#}", r.label, r.seed);
                            progress.update(r, |p| {
                                p.state = "failed".into();
                                p.error = Some(format!("cannot start: {e:#}"));
                            });
                            eprintln!("raed run: {line}");
                            failures.push(line);
                        }
                    }
                }
                if STOP.load(Ordering::SeqCst) {
                    queue.clear();
                }
                let mut k = 0;
                while k < active.len() {
                    let polled = poll_run(&study, &mut active[k], &root, &mp, hidden);
                    let a = &mut active[k];
                    if polled.as_ref().is_ok_and(Option::is_some) {
                        // (The learner's last lines, written as it exited.)
                        a.tail.poll(&a.plan.dir.join("metrics.jsonl"));
                    }
                    progress.update(&a.plan, |p| {
                        a.tail.fill(p, a.plan.phase == Phase::Online);
                        match &polled {
                            Ok(Some(rec)) => {
                                p.state = rec.status.to_string();
                                p.error.clone_from(&rec.error);
                            }
                            Ok(None) => {}
                            Err(e) => {
                                (p.state, p.error) = ("failed".into(), Some(format!("{e:#}")))
                            }
                        }
                    });
                    match polled {
                        Ok(None) => k += 1,
                        Ok(Some(rec)) => {
                            active.remove(k);
                            done += usize::from(rec.status == RunStatus::Complete);
                            if rec.status == RunStatus::Failed {
                                failures.push(format!(
                                    "{}/seed{}: {}",
                                    rec.plan.label,
                                    rec.plan.seed,
                                    rec.error.unwrap_or_default()
                                ));
                            }
                        }
                        Err(e) => {
                            let a = active.remove(k);
                            failures.push(format!("{}/seed{}: {e:#}", a.plan.label, a.plan.seed));
                        }
                    }
                }
                std::thread::sleep(Duration::from_millis(250));
            }
            if STOP.load(Ordering::SeqCst) {
                bail!(
                    "interrupted: {done} of {total} runs complete; rerun the same command to \
                    continue"
                );
            }
        }
        Ok(())
    })();
    progress.finish(match &result {
        Err(_) if STOP.load(Ordering::SeqCst) => "interrupted",
        Err(_) => "failed",
        Ok(()) if failures.is_empty() => "complete",
        Ok(()) => "failed",
    });
    daemon.stop();
    result?;
    if !failures.is_empty() {
        // Later runs went on (those needing a failed run's data could not
        // start); a rerun retries every run that is not complete.
        eprintln!(
            "raed run: {} of {total} runs complete; {} failed:\n  {}",
            done,
            failures.len(),
            failures.join("\n  ")
        );
        return Ok((out, failures));
    }
    eprintln!("raed run: {total} runs complete in {}", out.display());
    Ok((out, failures))
}
