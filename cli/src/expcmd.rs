//! `raed experiment create|close|list`: the control service from the
//! command line.

use anyhow::{anyhow, bail, Result};
use raed_client::archive::MAX_ACTION_REPEAT;
use raed_client::ipc::control::{
    Closed, Control, ControlRequest, Created, ExperimentSpec, RateLimits,
};
use raed_client::ipc::IpcError;
use raed_client::mix::{Ratio, Schedule};
use raed_client::schema::Schema;
use raed_client::select::{ArchiveSelector, EpisodeFilter, Selection, SourceSpec};
use raed_client::status::ExperimentStatus;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// How long `raed experiment close` waits for a close to finish (asking
/// again after each control call's wait).
const CLOSE_WAIT: std::time::Duration = std::time::Duration::from_secs(3600);

// Parsed once from the command line.
#[allow(clippy::large_enum_variant)]
#[derive(clap::Subcommand, Debug)]
pub enum ExperimentCommand {
    /// Create an experiment on the running daemon.
    Create(CreateArgs),
    /// Close an experiment: its open episodes end truncated, its archive is sealed.
    Close { name: String },
    /// The running experiments (JSON).
    List,
}

#[derive(clap::Args, Debug)]
pub struct CreateArgs {
    /// Experiment name (1-64 of [A-Za-z0-9_.-]).
    name: String,
    /// A JSON or TOML file with the whole experiment spec (other flags are
    /// then ignored but the name).
    #[arg(long)]
    spec: Option<PathBuf>,
    /// Schema text: `obs:f32[24],camera:u8[64,64,3];action:f32[6]`.
    #[arg(long)]
    schema: Option<String>,
    #[arg(long, default_value = "")]
    task: String,
    #[arg(long, default_value = "")]
    algorithm: String,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Free-form tags (repeatable).
    #[arg(long)]
    tag: Vec<String>,
    /// Steps the online ring holds.
    #[arg(long, default_value_t = 100_000)]
    ring_capacity: u64,
    /// Steps per ingest chunk.
    #[arg(long, default_value_t = 32)]
    chunk_steps: u32,
    /// Edits of the task's model parameters the actors run with
    /// (`rae-actor --model-set`, e.g. `body_mass:left_foot=+0.5`), recorded
    /// in the archive's metadata (repeatable; the actors apply them).
    #[arg(long = "model-set", value_name = "EDIT")]
    model_set: Vec<String>,
    /// Control steps the actors hold each action for (`rae-actor
    /// --action-repeat`), recorded in the archive's metadata.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=i64::from(MAX_ACTION_REPEAT)))]
    action_repeat: u32,
    /// Offline data: `all`, `lineage:ID_OR_NAME`, `names:a,b`, `tags:a,b`,
    /// `ids:a,b` (default: none, online only).
    #[arg(long)]
    offline: Option<String>,
    /// Offline share of each batch (default 1/2 with offline data).
    #[arg(long)]
    ratio: Option<Ratio>,
    /// Steps in the ring before batches with online items are served.
    #[arg(long, default_value_t = 1)]
    min_size: u64,
    /// Items sampled per step inserted (Reverb's samples-per-insert).
    #[arg(long, value_parser = finite_positive)]
    samples_per_insert: Option<f64>,
    /// Lockstep rate limiting (reproducible streams; needs --samples-per-insert).
    #[arg(long)]
    lockstep: bool,
}

/// A finite number above 0 (clap's own f64 parser takes "nan" and "inf").
fn finite_positive(text: &str) -> Result<f64, String> {
    match text.parse::<f64>() {
        Ok(v) if v.is_finite() && v > 0.0 => Ok(v),
        Ok(v) => Err(format!("{v} is not a finite number above 0")),
        Err(e) => Err(e.to_string()),
    }
}

fn selector(text: &str) -> Result<ArchiveSelector> {
    let list = |s: &str| s.split(',').map(str::to_string).collect::<Vec<_>>();
    Ok(match text.split_once(':') {
        None if text == "all" => ArchiveSelector::All,
        Some(("lineage", v)) => ArchiveSelector::Lineage(v.to_string()),
        Some(("names", v)) => ArchiveSelector::Names(list(v)),
        Some(("tags", v)) => ArchiveSelector::Tags(list(v)),
        Some(("ids", v)) => ArchiveSelector::Ids(list(v)),
        _ => bail!("--offline {text}: use all, lineage:X, names:a,b, tags:a,b or ids:a,b"),
    })
}

fn spec_of(a: &CreateArgs) -> Result<ExperimentSpec> {
    if let Some(p) = &a.spec {
        let text = std::fs::read_to_string(p)?;
        let mut spec: ExperimentSpec = if p.extension().is_some_and(|e| e == "toml") {
            toml::from_str(&text)?
        } else {
            serde_json::from_str(&text)?
        };
        spec.name = a.name.clone();
        return Ok(spec);
    }
    let schema = Schema::parse(
        a.schema.as_deref().ok_or_else(|| anyhow!("--schema (or --spec) is required"))?,
    )?;
    let selection = match &a.offline {
        Some(t) => Selection {
            sources: vec![SourceSpec {
                archives: selector(t)?,
                episodes: EpisodeFilter::All,
                weight: None,
            }],
        },
        None => Selection::default(),
    };
    let schedule = match (&a.offline, a.ratio) {
        // Without offline data every batch is online: a ratio there would
        // be silently ignored.
        (None, Some(r)) if r != Ratio::ZERO => bail!(
            "--ratio {r} needs offline data to mix in: add --offline (all, lineage:X, names:..., \
                tags:..., ids:...)"
        ),
        (None, _) => Schedule::OnlineOnly,
        (Some(_), r) => Schedule::Constant { ratio: r.unwrap_or(Ratio::HALF) },
    };
    Ok(ExperimentSpec {
        name: a.name.clone(),
        task: a.task.clone(),
        algorithm: a.algorithm.clone(),
        seed: a.seed,
        tags: a.tag.clone(),
        schema,
        ring_capacity: a.ring_capacity,
        selection,
        schedule,
        rate: RateLimits {
            min_size_to_sample: a.min_size,
            samples_per_insert: a.samples_per_insert,
            lockstep: a.lockstep,
            ..RateLimits::default()
        },
        chunk_steps: a.chunk_steps,
        model_edits: a.model_set.clone(),
        action_repeat: a.action_repeat,
    })
}

pub fn run(root: &Path, cmd: &ExperimentCommand) -> Result<ExitCode> {
    let c = Control::connect(root).map_err(|e| anyhow!("{e}"))?;
    // Each answer parsed as its type (a key the daemon and the CLI disagree
    // on is an error), then printed through a JSON value (keys sorted).
    let e = |e: IpcError| anyhow!("{e}");
    let v = match cmd {
        ExperimentCommand::Create(a) => serde_json::to_value(
            c.call_as::<Created>(&ControlRequest::CreateExperiment(spec_of(a)?)).map_err(e)?,
        )?,
        ExperimentCommand::Close { name } => {
            // A close waits for the archive to take every episode queued:
            // behind a writer that syncs each one, that can outlast a
            // control call's wait. Asked again, the daemon answers it with
            // the close that runs.
            let req = ControlRequest::CloseExperiment { name: name.clone() };
            let start = std::time::Instant::now();
            let closed = loop {
                match c.call_as::<Closed>(&req) {
                    Err(IpcError::Timeout { .. }) if start.elapsed() < CLOSE_WAIT => eprintln!(
                        "raed: closing {name}: the archive is still taking its episodes ({:.0} s \
                            so far)",
                        start.elapsed().as_secs_f64()
                    ),
                    r => break r.map_err(e)?,
                }
            };
            if closed.episodes_lost > 0 {
                // Closed and sealed, but not whole: a script must not
                // take it for a clean close.
                println!("{}", serde_json::to_string_pretty(&closed)?);
                eprintln!(
                    "raed: experiment {name} is closed, but its archive lost {} episode(s) (a full \
                        disk; the daemon's log says why)",
                    closed.episodes_lost
                );
                return Ok(ExitCode::FAILURE);
            }
            serde_json::to_value(closed)?
        }
        ExperimentCommand::List => serde_json::to_value(
            c.call_as::<Vec<ExperimentStatus>>(&ControlRequest::ListExperiments).map_err(e)?,
        )?,
    };
    println!("{}", serde_json::to_string_pretty(&v)?);
    Ok(ExitCode::SUCCESS)
}
