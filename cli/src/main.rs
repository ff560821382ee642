//! `raed`: the daemon (`raed start`) and the command line of raed:
//! `raed status`, `raed experiment create|close|list`, `raed archives
//! list|inspect|verify`, `raed demo` (the storage layer end to end) and
//! `raed bench` (sampling and, with --ipc, the daemon, beside memcpy),
//! `raed run STUDY.toml` (a study: conditions × seeds of actor and learner
//! processes on the daemon) and `raed report RUN_DIR...` (its tables and
//! learning curves; it spawns `rae-actor` and `rae-learner` processes).
//! `raed` links neither burn nor MuJoCo.

mod archives;
mod datasets;
mod demo;
mod expcmd;
mod remotecmd;
mod start;
mod status;

use raed_bench::{bench, soak};
use raed_study::{report, runner, stats};

use clap::{Parser, Subcommand};
use std::path::PathBuf;
use std::process::ExitCode;

/// raed: keep every experiment's data and replay it in the next one
/// (Replay across Experiments).
#[derive(Parser, Debug)]
#[command(version, about, long_about = None)]
struct Cli {
    /// Data root holding `archives/`. Default: $RAED_ROOT, else
    /// $XDG_DATA_HOME/raed, else $HOME/.local/share/raed, else ./raed-data.
    #[arg(long, global = true, env = "RAED_ROOT")]
    root: Option<PathBuf>,
    /// Talk to the daemon at this Zenoh endpoint (tls/HOST:PORT with
    /// $RAED_CREDENTIALS, or tcp/HOST:PORT on loopback; a daemon
    /// started with `--listen`) instead of the local daemon of the root:
    /// for `status`, `experiment` and the processes of `run`.
    #[arg(long, global = true, env = "RAED_CONNECT", value_name = "tcp/HOST:PORT")]
    connect: Option<String>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// List, inspect and verify experiment archives.
    Archives {
        #[command(subcommand)]
        command: ArchivesCommand,
    },
    /// Write two experiments' archives (the second replaying the first
    /// while its own steps stream through an online ring), reopen them,
    /// sample mixed batches, and report what happened and the realised mix.
    Demo(demo::DemoArgs),
    /// Run the daemon in the foreground: ingest from actors, archive every
    /// step, serve mixed batches to learners. Works with no arguments.
    Start(start::StartArgs),
    /// TLS credentials for remote clients: the daemon's (`init`) and each
    /// client's (`client`).
    Remote {
        #[command(subcommand)]
        command: remotecmd::RemoteCommand,
    },
    /// Serve a daemon's live page on this host, from its control service:
    /// with RAED_CONNECT (or --connect) and RAED_CREDENTIALS, a daemon on
    /// another host, behind the same credentials as its other remote
    /// clients (any role may read it); without, the root's local daemon.
    /// Binds loopback only; runs until SIGINT or SIGTERM.
    Page {
        /// Where to serve it: ADDR:PORT on loopback, or a bare PORT.
        #[arg(long, value_name = "ADDR:PORT", default_value = "127.0.0.1:8080")]
        http: String,
    },
    /// Remove what dead processes of the root left in /dev/shm: a daemon
    /// killed by a signal leaves its rings and iceoryx2 files until the
    /// next daemon of the root starts; this frees them when none will.
    /// Refused while a daemon runs; live clients keep their own files.
    Clean,
    /// Create, close and list experiments on the running daemon.
    Experiment {
        #[command(subcommand)]
        command: expcmd::ExperimentCommand,
    },
    /// What the daemon of the root is doing (per experiment: steps,
    /// episodes, ring fill, batches, realised mix, rates, rejects).
    Status {
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Run a study: every condition and seed of STUDY.toml as actor and
    /// learner processes on the daemon of the root (started if none runs),
    /// with live progress; leaves per run its config, metrics, checkpoint
    /// and archive id, and at the end the report. A rerun skips complete
    /// runs. Actors and learners are `rae-actor` and `rae-learner` processes
    /// (beside `raed`, or in $RAED_BIN_DIR).
    Run {
        study: PathBuf,
        /// Output directory (default: the study's `out`, else runs/NAME).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Print the runs it would do and exit.
        #[arg(long)]
        dry_run: bool,
        /// Serve the live page, the study's progress and curves on it, at
        /// ADDR:PORT (or a bare PORT on loopback), from the daemon the
        /// study starts (`raed start --http`). A daemon already running
        /// on the root shows the study on its own page, if it serves one.
        #[arg(long, value_name = "ADDR:PORT")]
        http: Option<String>,
    },
    /// Tables (Markdown, JSON) and learning-curve plots (PNG, SVG) of the
    /// studies' complete runs.
    Report {
        #[arg(required = true)]
        dirs: Vec<PathBuf>,
        /// Where to write report.md, report.json, the curves and the
        /// performance profiles (default: the first directory).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Per-task normalisation of scores for the profiles and the
        /// across-task figures.
        #[arg(long, value_enum, default_value = "max")]
        normalize: report::Normalize,
        /// Bootstrap resamples behind every interval (100 to 1 000 000).
        #[arg(long, default_value_t = 10_000, value_parser = clap::value_parser!(u64).range(100..=1_000_000))]
        bootstrap_reps: u64,
        /// The bootstrap's seed: the same runs and seed give the same report.
        #[arg(long, default_value_t = 0)]
        bootstrap_seed: u64,
    },
    /// The reliability soak (not in CI): actors and learners on a scratch
    /// root, one process (the daemon included) killed and started again
    /// every ~20 s; at the end, every episode the daemon acknowledged must
    /// be in the archive exactly once with its bytes, and nothing of the
    /// root left in /dev/shm. Prints a JSON report with the daemon's
    /// footprint per life; exit code 1 when a check fails.
    Soak(soak::SoakArgs),
    /// Import a dataset into a new sealed archive, through the format's own
    /// library: `raed import d4rl FILE.hdf5` (h5py), `raed import minari
    /// DIR` (Minari) or `raed import rlds DIR` (TensorFlow Datasets).
    /// Options: --name, --tags a,b, --task, --fields name=key,... (select
    /// and rename observation fields), --episodes N or A:B, --split, -q. Bad input is an error naming the file and the record and
    /// leaves no archive. `raed import --help` for the module's own help.
    #[command(disable_help_flag = true)]
    Import {
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
    },
    /// Export an archive as a dataset: `raed export minari ARCHIVE DEST
    /// [--dataset-id ns/name-v0]` writes a Minari dataset under DEST
    /// (`minari.load_dataset` reads it with MINARI_DATASETS_PATH=DEST);
    /// `raed export rlds ARCHIVE DEST [--dataset-id NAME]` a TFDS dataset of
    /// RLDS episodes, DEST/NAME/1.0.0 (`tfds.builder_from_directory`).
    #[command(disable_help_flag = true)]
    Export {
        #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
        args: Vec<String>,
    },
    /// (internal) A worker process of `raed bench --ipc` and `raed soak`.
    #[command(hide = true)]
    BenchRole { args: Vec<String> },
    /// Measure sampling of 5-step batches from an archive and a ring, beside
    /// a random-gather memcpy of the same bytes; with --ipc, the daemon with
    /// real actor and learner processes.
    Bench(bench::BenchArgs),
}

#[derive(Subcommand, Debug)]
enum ArchivesCommand {
    /// One line per archive: id, experiment, steps, episodes, returns, state.
    List {
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Everything about one archive (id, unique id prefix, or name).
    Inspect {
        id: String,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// The lineage: which experiments replayed which archives, with the
    /// episodes selected and their weight, as Graphviz dot, SVG or JSON
    /// (on standard output).
    Graph {
        #[arg(long, value_enum, default_value_t = archives::GraphFormat::Dot)]
        format: archives::GraphFormat,
    },
    /// Check structure and every checksum; exit code 1 if anything is
    /// damaged, naming the file and byte offset.
    Verify {
        /// One archive (id, prefix or name); default: all.
        id: Option<String>,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
}

/// `raed clean`: says what it freed.
fn clean(root: &std::path::Path) -> anyhow::Result<ExitCode> {
    let c = raed_server::root::clean(root)?;
    let mib = |b: u64| b as f64 / (1 << 20) as f64;
    match (&c.dir, c.removed) {
        (None, _) => println!("{}: nothing in /dev/shm to clean", root.display()),
        (Some(d), true) => {
            println!(
                "removed {} ({:.1} MiB): no process of the root was left",
                d.display(),
                mib(c.bytes_before)
            )
        }
        (Some(d), false) => println!(
            "{}: freed {:.1} MiB of dead processes; {} node(s) of live processes of the root keep \
                {:.1} MiB there",
            d.display(),
            mib(c.bytes_before.saturating_sub(c.bytes_after)),
            c.live,
            mib(c.bytes_after)
        ),
    }
    Ok(ExitCode::SUCCESS)
}

/// `raed page`: the live page from the daemon's control service.
fn page(root: &std::path::Path, http: &str) -> anyhow::Result<ExitCode> {
    let addr = raed_server::settings::http_addr("http", http)?;
    let c =
        raed_client::ipc::control::Control::connect(root).map_err(|e| anyhow::anyhow!("{e}"))?;
    // Reachable, and these credentials may read it: said now, not on the page.
    c.status().map_err(|e| anyhow::anyhow!("{e}"))?;
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    for signal in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(signal, std::sync::Arc::clone(&stop))?;
    }
    raed_server::observe::http::serve_page(addr, &c, &stop)?;
    Ok(ExitCode::SUCCESS)
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    if let Some(at) = cli.connect.as_deref().filter(|s| !s.trim().is_empty()) {
        if let Err(e) = raed_client::remote::Locator::parse(at.trim()) {
            eprintln!("raed: --connect: {e}");
            return ExitCode::from(2);
        }
        // Every client of this process, and every process it starts
        // (`raed run`'s actors and learners), reads it from there.
        std::env::set_var(raed_client::remote::CONNECT_ENV, at.trim());
    }
    let root_given = cli.root.is_some();
    let root = cli.root.unwrap_or_else(raed_client::default_root);
    if matches!(
        cli.command,
        Command::Status { .. }
            | Command::Clean
            | Command::Archives { .. }
            | Command::Experiment { .. }
            | Command::Remote { .. }
            | Command::Report { .. }
    ) {
        // Commands that only print: a reader that stops early (`raed
        // status | head -1`) ends them as it ends `cat`, by SIGPIPE, not
        // with a panic on the closed pipe (Rust ignores SIGPIPE). The
        // commands that run or supervise processes keep ignoring it.
        // SAFETY: restores the default action of one signal, before any
        // thread is started.
        unsafe { libc::signal(libc::SIGPIPE, libc::SIG_DFL) };
    }
    let result = match cli.command {
        Command::Archives { command } => match command {
            ArchivesCommand::List { json } => archives::list(&root, json),
            ArchivesCommand::Inspect { id, json } => archives::inspect(&root, &id, json),
            ArchivesCommand::Verify { id, json } => archives::verify(&root, id.as_deref(), json),
            ArchivesCommand::Graph { format } => archives::graph(&root, format),
        },
        Command::Demo(args) => demo::run(&root, &args),
        Command::Start(args) => start::run(&root, &args),
        Command::Status { json } => status::run(&root, json),
        Command::Clean => clean(&root),
        Command::Page { http } => page(&root, &http),
        Command::Experiment { command } => expcmd::run(&root, &command),
        Command::Remote { command } => remotecmd::run(&root, &command),
        Command::Bench(args) => bench::run(&args),
        Command::Run { study, out, dry_run, http } => {
            runner::run(&runner::RunOptions { study, root, root_given, out, dry_run, http })
                .and_then(|(out, failures)| {
                    if dry_run {
                        return Ok(ExitCode::SUCCESS);
                    }
                    // The report of what is complete, failures or not.
                    let reported = report::run(&[out], None, &report::Options::default());
                    if !failures.is_empty() {
                        if let Err(e) = reported {
                            eprintln!("raed: report: {e:#}");
                        }
                        return Ok(ExitCode::from(1));
                    }
                    reported.map(|_| ExitCode::SUCCESS)
                })
        }
        Command::Report { dirs, out, normalize, bootstrap_reps, bootstrap_seed } => {
            let opts = report::Options {
                normalize,
                bootstrap: stats::Bootstrap { reps: bootstrap_reps as usize, seed: bootstrap_seed },
            };
            report::run(&dirs, out.as_deref(), &opts).map(|_| ExitCode::SUCCESS)
        }
        Command::Soak(args) => soak::run(&args),
        Command::Import { args } => datasets::run(&root, "import", &args),
        Command::Export { args } => datasets::run(&root, "export", &args),
        Command::BenchRole { args } => raed_bench::role(&args),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("raed: error: {e:#}");
            ExitCode::from(2)
        }
    }
}
