//! The programs a study runs: `rae-actor` and `rae-learner`, found beside
//! `raed` or in `$RAED_BIN_DIR`, and spawned for a run (actors restarted
//! when they fail); the task's schema and the agent checked before any run.

use crate::file::Study;
use crate::plan::RunPlan;
use anyhow::{anyhow, bail, Context, Result};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::Ordering;

pub(crate) fn exe() -> Result<PathBuf> {
    std::env::current_exe().context("cannot find the raed executable")
}

/// Actor process `k` of a run; a replacement (`attempt` > 0) gets its own
/// seed and appends to the same log.
pub(crate) fn spawn_actor(
    study: &Study,
    plan: &RunPlan,
    root: &Path,
    k: usize,
    attempt: u64,
) -> Result<Child> {
    let per_actor = plan.budget.div_ceil(study.actors as u64) + 2000;
    let mut a = Command::new(program("rae-actor")?);
    a.arg("--root")
        .arg(root)
        .args(["-x", &plan.experiment, "--task", &plan.task, "--policy", "params", "-q"])
        .args(plan.model_set.iter().flat_map(|e| ["--model-set", e.as_str()]))
        .args(["--action-repeat", &study.action_repeat.to_string()])
        .args([
            "--seed",
            &(plan.seed * 1000 + k as u64 + 1 + 100 * attempt).to_string(),
            "--envs",
            &study.envs_per_actor.to_string(),
        ])
        .args([
            "--noise",
            &study.noise(&plan.algorithm).to_string(),
            "--steps",
            &per_actor.to_string(),
        ]);
    if let Some(p) = &study.pixels {
        a.args(["--pixels", p]);
        if study.pixels_only {
            a.arg("--pixels-only");
        }
    }
    let log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(plan.dir.join(format!("actor-{k}.log")))?;
    let out = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(plan.dir.join(format!("actor-{k}.jsonl")))?;
    a.stdin(Stdio::null())
        .stdout(out)
        .stderr(log)
        .process_group(0)
        .spawn()
        .context("cannot start an actor")
}

/// Replacements of failed actors a run may make.
pub(crate) const ACTOR_RESTARTS: u64 = 5;

/// The schema of `task`'s steps as the study's actors publish them (with
/// its pixels), from `rae-actor --print-schema` (which also checks the
/// task name, the pixel size and the model edits).
pub(crate) fn task_schema(
    study: &Study,
    task: &str,
    model_set: &[String],
) -> Result<raed_client::schema::Schema> {
    let mut c = Command::new(program("rae-actor")?);
    c.args(["--task", task, "--print-schema"]);
    for e in model_set {
        c.args(["--model-set", e]);
    }
    if let Some(p) = &study.pixels {
        c.args(["--pixels", p]);
        if study.pixels_only {
            c.arg("--pixels-only");
        }
    }
    let out = c.stdin(Stdio::null()).output().context("cannot run rae-actor --print-schema")?;
    if !out.status.success() {
        bail!("task {task}: {}", String::from_utf8_lossy(&out.stderr).trim());
    }
    let text = String::from_utf8_lossy(&out.stdout);
    raed_client::schema::Schema::parse(text.trim()).map_err(|e| {
        anyhow!("task {task}: rae-actor printed a schema that does not parse ({e}): {text}")
    })
}

/// Asks `rae-learner --check` whether a run's agent, settings, task and
/// n-step item would be taken.
pub(crate) fn check_agent(
    study: &Study,
    r: &RunPlan,
    schema: &raed_client::schema::Schema,
) -> Result<()> {
    let dir = tempfile_dir()?;
    let config = dir.join("agent.toml");
    std::fs::write(&config, &r.agent_config)?;
    let out = Command::new(program("rae-learner")?)
        .args(["--check", &schema.to_string(), "--task", &r.task, "--algo", &r.algorithm])
        .arg("--config")
        .arg(&config)
        .args([
            "--batch-size",
            &study.batch_size.to_string(),
            "--nstep",
            &study.nstep.to_string(),
            "--gamma",
            &study.gamma.to_string(),
        ])
        .args(r.selector.as_deref().map(|s| ["--selector", s]).into_iter().flatten())
        .args(study.device.as_deref().map(|d| ["--device", d]).into_iter().flatten())
        .stdin(Stdio::null())
        .output()
        .context("cannot run rae-learner --check");
    let _ = std::fs::remove_dir_all(&dir);
    let out = out?;
    if !out.status.success() {
        bail!(
            "condition `{}` ({} on {}): {}",
            r.condition,
            r.algorithm,
            r.task,
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    Ok(())
}

/// A private scratch directory for this process.
pub(crate) fn tempfile_dir() -> Result<PathBuf> {
    use std::os::unix::fs::DirBuilderExt;
    static N: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
    let dir = std::env::temp_dir().join(format!(
        "raed-check-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    ));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::DirBuilder::new()
        .mode(0o700)
        .create(&dir)
        .with_context(|| format!("cannot create {}", dir.display()))?;
    Ok(dir)
}

/// A raed program: `$RAED_BIN_DIR/NAME`, else beside this executable (where
/// cargo builds them), else NAME on the PATH.
pub fn program(name: &str) -> Result<PathBuf> {
    if let Some(dir) = std::env::var_os("RAED_BIN_DIR").filter(|d| !d.is_empty()) {
        return Ok(PathBuf::from(dir).join(name));
    }
    let beside = exe()?.parent().map(|d| d.join(name));
    match beside {
        Some(p) if p.is_file() => Ok(p),
        _ => Ok(PathBuf::from(name)),
    }
}
