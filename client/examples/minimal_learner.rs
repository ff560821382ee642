//! A minimal learner: opens a batch stream on an experiment of a running
//! daemon, receives batches, and prints what it gets (the realised mix, and
//! the mean n-step return of each batch, read in place).
//!
//! `minimal_learner ROOT EXPERIMENT [--batches N] [--batch-size B] [--seed S]`

use raed_client::batch::ItemSpec;
use raed_client::ipc::control::{Control, StreamSpec};
use raed_client::ipc::learner::BatchStream;
use raed_client::sampler::SamplerConfig;
use std::path::PathBuf;
use std::time::{Duration, Instant};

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
            "usage: minimal_learner ROOT EXPERIMENT [--batches N] [--batch-size B] [--seed S]"
        );
        std::process::exit(2);
    }
    let root = PathBuf::from(&args[1]);
    let (batches, b, seed) = (
        arg(&args, "--batches", 20),
        arg(&args, "--batch-size", 256) as usize,
        arg(&args, "--seed", 0),
    );
    let run = || -> Result<(u64, u64, f64), raed_client::ipc::IpcError> {
        let control = Control::connect(&root)?;
        let spec = StreamSpec {
            experiment: args[2].clone(),
            sampler: SamplerConfig {
                batch_size: b,
                item: ItemSpec::nstep(5, 0.99),
                seed,
                ..SamplerConfig::default()
            },
            prefetch: 2,
            priorities: None,
            held: None,
        };
        let mut stream = BatchStream::open(&control, spec, Duration::from_secs(30))?;
        let (mut off, mut on) = (0u64, 0u64);
        let t0 = Instant::now();
        for _ in 0..batches {
            let got = stream.next()?;
            let batch = got.batch()?;
            let (reward, _) = batch.array::<f32>("reward")?;
            let mean = reward.iter().sum::<f32>() / reward.len().max(1) as f32;
            off += u64::from(got.offline);
            on += u64::from(got.online);
            eprintln!(
                "batch {:>4}: {} offline + {} online items, mean 5-step return {mean:.3}",
                got.index, got.offline, got.online
            );
        }
        Ok((off, on, t0.elapsed().as_secs_f64()))
    };
    match run() {
        Ok((off, on, secs)) => println!(
            "{{\"batches\": {batches}, \"offline_items\": {off}, \"online_items\": {on}, \"offline_share\": {:.4}, \"seconds\": {secs:.3}}}",
            off as f64 / (off + on).max(1) as f64
        ),
        Err(e) => {
            eprintln!("minimal_learner: {e}");
            std::process::exit(1);
        }
    }
}
