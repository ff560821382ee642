//! `raed archives list|inspect|verify|graph`: read-only views of the archives
//! under a data root. Damage is reported, never fatal to the listing.

use anyhow::{bail, Context, Result};
use raed_client::archive::{self, verify as verify_dir, Archive, ArchiveError};
use serde::Serialize;
use serde_json::json;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// Finds an archive directory by id, unique id prefix, or experiment name.
pub fn resolve(root: &Path, id: &str) -> Result<PathBuf> {
    let dirs = archive::list_archive_dirs(root)
        .with_context(|| format!("cannot list archives under {}", root.display()))?;
    let name_of =
        |d: &PathBuf| d.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    if let Some(d) = dirs.iter().find(|d| name_of(d) == id) {
        return Ok(d.clone());
    }
    let by_prefix: Vec<&PathBuf> = dirs.iter().filter(|d| name_of(d).starts_with(id)).collect();
    if by_prefix.len() == 1 {
        return Ok(by_prefix[0].clone());
    }
    let by_name: Vec<&PathBuf> = dirs
        .iter()
        .filter(|d| {
            std::fs::read(d.join(archive::META_FILE))
                .ok()
                .and_then(|t| serde_json::from_slice::<serde_json::Value>(&t).ok())
                .and_then(|v| {
                    v.pointer("/experiment/name").and_then(|n| n.as_str()).map(|n| n == id)
                })
                .unwrap_or(false)
        })
        .collect();
    let candidates = if by_prefix.len() > 1 { by_prefix } else { by_name };
    match candidates.len() {
        0 => bail!("no archive `{id}` under {}", root.display()),
        1 => Ok(candidates[0].clone()),
        _ => bail!(
            "`{id}` names {} archives: {}",
            candidates.len(),
            candidates.iter().map(|d| name_of(d)).collect::<Vec<_>>().join(", ")
        ),
    }
}

fn state(a: &Archive) -> &'static str {
    match a.seal() {
        Some(s) if s.recovered => "recovered",
        Some(_) => "sealed",
        None => "open",
    }
}

/// One archive of `raed archives list` (and `inspect`'s `summary`).
#[derive(Serialize)]
struct Summary<'a> {
    id: &'a str,
    name: &'a str,
    task: &'a str,
    algorithm: &'a str,
    seed: u64,
    tags: &'a [String],
    model_edits: &'a [String],
    action_repeat: u32,
    source: &'a Option<archive::DataSource>,
    steps: u64,
    episodes: u64,
    return_mean: f64,
    return_min: f64,
    return_max: f64,
    state: &'static str,
    sources: Vec<&'a str>,
}

fn summary(a: &Archive) -> Result<Summary<'_>> {
    let r = a.return_stats()?;
    let e = &a.meta().experiment;
    Ok(Summary {
        id: a.id(),
        name: &e.name,
        task: &e.task,
        algorithm: &e.algorithm,
        seed: e.seed,
        tags: &e.tags,
        model_edits: &e.model_edits,
        action_repeat: e.action_repeat,
        source: &a.meta().source,
        steps: a.steps(),
        episodes: a.episodes(),
        return_mean: r.mean,
        return_min: r.min,
        return_max: r.max,
        state: state(a),
        sources: e.sources.iter().map(|s| s.archive_id.as_str()).collect(),
    })
}

/// An archive the listing could not open.
#[derive(Serialize)]
struct Unopened {
    dir: String,
    /// `damaged` or `unreadable`.
    state: &'static str,
    error: String,
}

fn unopened(dir: &Path, e: &ArchiveError) -> Unopened {
    let state = if e.is_permission_denied() { "unreadable" } else { "damaged" };
    Unopened { dir: dir.display().to_string(), state, error: e.to_string() }
}

pub fn list(root: &Path, as_json: bool) -> Result<ExitCode> {
    let dirs = archive::list_archive_dirs(root)
        .with_context(|| format!("cannot list archives under {}", root.display()))?;
    // Opened first, all of them: the rows borrow from the archives.
    let opened: Vec<(&PathBuf, Result<Archive, ArchiveError>)> =
        dirs.iter().map(|d| (d, Archive::open(d))).collect();
    let rows: Vec<Result<Summary<'_>, Unopened>> = opened
        .iter()
        .map(|(d, a)| match a {
            Ok(a) => summary(a)
                .map_err(|e| unopened(d, &ArchiveError::InvalidEpisode { what: e.to_string() })),
            Err(e) => Err(unopened(d, e)),
        })
        .collect();
    let damaged = rows.iter().any(|r| r.is_err());
    if as_json {
        // Through JSON values, whose maps keep their keys sorted.
        let values = rows
            .iter()
            .map(|r| match r {
                Ok(s) => serde_json::to_value(s),
                Err(u) => serde_json::to_value(u),
            })
            .collect::<Result<Vec<_>, _>>()?;
        println!("{}", serde_json::to_string_pretty(&values)?);
    } else if rows.is_empty() {
        println!("no archives under {}", root.display());
    } else {
        println!(
            "{:<44} {:<16} {:>10} {:>8} {:>10} {:<9}",
            "ID", "EXPERIMENT", "STEPS", "EPISODES", "RETURN", "STATE"
        );
        for r in &rows {
            match r {
                Err(u) => {
                    let why = match u.state {
                        "damaged" => "damaged",
                        _ => "unreadable (permission denied)",
                    };
                    println!("{:<44} {why}: {}", u.dir, u.error);
                }
                Ok(s) => println!(
                    "{:<44} {:<16} {:>10} {:>8} {:>10.2} {:<9}",
                    s.id, s.name, s.steps, s.episodes, s.return_mean, s.state
                ),
            }
        }
    }
    Ok(if damaged { ExitCode::from(1) } else { ExitCode::SUCCESS })
}

pub fn inspect(root: &Path, id: &str, as_json: bool) -> Result<ExitCode> {
    let dir = resolve(root, id)?;
    let a =
        Archive::open(&dir).with_context(|| format!("cannot open archive {}", dir.display()))?;
    let records = a.records()?;
    let summary = summary(&a)?;
    if as_json {
        let v = json!({
            "summary": summary,
            "dir": dir.display().to_string(),
            "meta": a.meta(),
            "seal": a.seal(),
            "episodes": records,
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(ExitCode::SUCCESS);
    }
    let m = a.meta();
    let e = &m.experiment;
    println!("archive    {}", m.id);
    println!("dir        {}", dir.display());
    println!(
        "experiment {} (task {:?}, algorithm {:?}, seed {})",
        e.name, e.task, e.algorithm, e.seed
    );
    println!("tags       {}", if e.tags.is_empty() { "-".into() } else { e.tags.join(", ") });
    if !e.model_edits.is_empty() {
        println!("dynamics   {} (model edits the actors ran with)", e.model_edits.join(", "));
    }
    if e.action_repeat != 1 {
        println!(
            "repeat     {} control steps per action (each step of the archive spans them)",
            e.action_repeat
        );
    }
    println!("state      {} (format version {})", state(&a), m.format_version);
    println!("steps      {}   episodes {}", a.steps(), a.episodes());
    let r = a.return_stats()?;
    println!("returns    mean {:.3}  std {:.3}  min {:.3}  max {:.3}", r.mean, r.std, r.min, r.max);
    if let Some(src) = &m.source {
        let said: Vec<String> =
            [("dataset", &src.dataset), ("version", &src.version), ("license", &src.license)]
                .iter()
                .filter_map(|(k, v)| v.as_ref().map(|v| format!("{k} {v}")))
                .collect();
        println!(
            "imported   {} {} ({}episodes {})",
            src.format,
            src.path,
            said.iter().map(|x| format!("{x}; ")).collect::<String>(),
            src.episodes
        );
    } else if e.sources.is_empty() {
        println!("replayed   nothing (trained from scratch)");
    }
    for s in &e.sources {
        println!(
            "replayed   {} ({}; episodes: {}; weight {:.3})",
            s.archive_id, s.name, s.episodes, s.weight
        );
    }
    println!("schema     {}", m.schema);
    println!("columns");
    for c in &m.columns {
        println!(
            "  {:<22} {:<4} {:<14} stride {:>7}  offset {}  ({})",
            c.field,
            c.dtype.to_string(),
            format!("{:?}", c.shape),
            c.stride,
            c.offset,
            c.file
        );
    }
    let show = 5.min(records.len());
    println!("episodes (first and last {show})");
    let mut shown: Vec<usize> = (0..show).collect();
    shown.extend(records.len().saturating_sub(show).max(show)..records.len());
    for i in shown {
        let rec = &records[i];
        println!(
            "  #{:<6} steps {:>8}..{:<8} return {:>9.3}  {:?}  actor {}",
            rec.position,
            rec.first_step,
            rec.first_step + rec.length,
            rec.episode_return,
            rec.end,
            rec.actor
        );
    }
    Ok(ExitCode::SUCCESS)
}

pub fn verify(root: &Path, id: Option<&str>, as_json: bool) -> Result<ExitCode> {
    let dirs = match id {
        Some(id) => vec![resolve(root, id)?],
        None => archive::list_archive_dirs(root)
            .with_context(|| format!("cannot list archives under {}", root.display()))?,
    };
    let mut damaged = 0usize;
    let mut reports = Vec::new();
    for d in &dirs {
        let rep = verify_dir(d);
        if !rep.ok() {
            damaged += 1;
        }
        if !as_json {
            let name = rep.id.clone().unwrap_or_else(|| d.display().to_string());
            if rep.ok() && rep.live {
                println!(
                    "ok       {name}: {} episodes, {} steps, every checksum holds (live: its \
                        writer is appending; the tail past these is in progress)",
                    rep.episodes_checked, rep.steps
                );
            } else if rep.ok() {
                println!(
                    "ok       {name}: {} episodes, {} steps, every checksum holds",
                    rep.episodes_checked, rep.steps
                );
            } else if let Some(why) = &rep.unreadable {
                println!("UNREADABLE {name}: {why}");
            } else {
                println!("DAMAGED  {name}:");
                for dmg in &rep.damage {
                    println!("  {dmg}");
                }
            }
        }
        reports.push(rep);
    }
    if as_json {
        println!("{}", serde_json::to_string_pretty(&reports)?);
    } else if dirs.is_empty() {
        println!("no archives under {}", root.display());
    } else {
        let unreadable = reports.iter().filter(|r| r.unreadable.is_some()).count();
        if unreadable > 0 {
            println!(
                "{} archive(s) checked, {} damaged, {unreadable} unreadable (permission denied)",
                dirs.len(),
                damaged - unreadable
            );
        } else {
            println!("{} archive(s) checked, {damaged} damaged", dirs.len());
        }
    }
    Ok(if damaged > 0 { ExitCode::from(1) } else { ExitCode::SUCCESS })
}

/// How `raed archives graph` draws the lineage.
#[derive(clap::ValueEnum, Clone, Copy, Debug)]
pub enum GraphFormat {
    Dot,
    Svg,
    Json,
}

/// Prints the root's lineage; exit code 1 if an archive's metadata could
/// not be read (named on standard error; the rest is drawn).
pub fn graph(root: &Path, format: GraphFormat) -> Result<ExitCode> {
    let l = raed_client::lineage::Lineage::read(root)
        .with_context(|| format!("cannot list archives under {}", root.display()))?;
    match format {
        GraphFormat::Dot => print!("{}", l.dot()),
        GraphFormat::Svg => print!("{}", l.svg(None)),
        GraphFormat::Json => println!("{}", serde_json::to_string_pretty(&l)?),
    }
    for u in &l.unreadable {
        eprintln!("raed archives graph: unreadable: {u}");
    }
    Ok(if l.unreadable.is_empty() { ExitCode::SUCCESS } else { ExitCode::from(1) })
}
