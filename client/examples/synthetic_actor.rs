//! A synthetic actor: publishes episodes of deterministic synthetic steps
//! (any schema; a field `id: i64[2]` holds (episode id, step)) to an
//! experiment of a running daemon.
//!
//! `synthetic_actor ROOT EXPERIMENT [--episodes N] [--len L] [--actor K] [--terminal-every M] [--flush-every F]`
//! Episode e of actor K has id K·1_000_000 + e and L steps (the last is the
//! final observation). Prints one JSON line when done.

use raed_client::archive::EpisodeEnd;
use raed_client::ipc::actor::ActorWriter;
use raed_client::ipc::control::Control;
use raed_core::testing;
use std::path::PathBuf;

fn arg(args: &[String], name: &str, default: u64) -> u64 {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 3 {
        eprintln!(
            "usage: synthetic_actor ROOT EXPERIMENT [--episodes N] [--len L] [--actor K] \
            [--terminal-every M] [--flush-every F]"
        );
        std::process::exit(2);
    }
    let root = PathBuf::from(&args[1]);
    let (episodes, len, actor) =
        (arg(&args, "--episodes", 10), arg(&args, "--len", 50).max(1), arg(&args, "--actor", 0));
    let (terminal_every, flush_every) =
        (arg(&args, "--terminal-every", 3).max(1), arg(&args, "--flush-every", 0));
    let run = || -> Result<u64, raed_client::ipc::IpcError> {
        let control = Control::connect(&root)?;
        let mut w = ActorWriter::connect(&control, &args[2])?;
        drop(control);
        let schema = w.schema().clone();
        let mut vals = Vec::new();
        let mut steps = 0;
        for e in 0..episodes {
            let ep = actor * 1_000_000 + e;
            for s in 0..len {
                testing::step_values(&schema, ep, s, &mut vals);
                let refs: Vec<&[u8]> = vals.iter().map(Vec::as_slice).collect();
                w.append_step(&refs)?;
                steps += 1;
                if flush_every > 0 && steps % flush_every == 0 {
                    w.flush()?;
                }
            }
            let end = if (e + 1) % terminal_every == 0 {
                EpisodeEnd::Terminal
            } else {
                EpisodeEnd::Truncated
            };
            w.end_episode(end)?;
        }
        w.close()?;
        Ok(steps)
    };
    match run() {
        Ok(steps) => {
            println!("{{\"actor\": {actor}, \"episodes\": {episodes}, \"steps\": {steps}}}")
        }
        Err(e) => {
            eprintln!("synthetic_actor: {e}");
            std::process::exit(1);
        }
    }
}
