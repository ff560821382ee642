//! Updates per second of an agent on fixed random batches (the update
//! alone: batches are on the device before timing), for the speed
//! comparison with PyTorch (scripts/bench-learner.sh).
//!
//! ```text
//! cargo run --release -p raed-learner --example updates -- \
//!     --algo sac --obs 5 --act 1 --batch 256 --hidden 256,256 --threads 1 \
//!     --updates 300 --warmup 20 --reps 3 [--pixels 64x64] [--set 'num_samples = 8'] \
//!     [--device cpu|cuda:N|wgpu|vulkan]
//! ```
//! `--device` needs the example built with that feature (`--features cuda`).
//! `--set TOML` appends agent settings to the config (e.g. for profiling).
//! `--pixels WxH` adds a frame `u8[H,W,3]` to the state (the agents' IMPALA
//! encoder, default sizes; frames in the batch as `f32[B,3,H,W]`).
//! Prints one JSON line: updates/s per repetition and the median.

use raed_client::schema::{DType, Field, Schema};
use raed_learner::data::{Features, HostBatch};
use raed_learner::factory;
use std::time::Instant;

fn arg<T: std::str::FromStr>(args: &[String], name: &str, default: T) -> T {
    match args.iter().position(|a| a == name) {
        Some(i) => args
            .get(i + 1)
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| panic!("{name} takes a value")),
        None => default,
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let algo: String = arg(&args, "--algo", "sac".to_string());
    let (d, a, b): (usize, usize, usize) =
        (arg(&args, "--obs", 5), arg(&args, "--act", 1), arg(&args, "--batch", 256));
    let hidden: String = arg(&args, "--hidden", "256,256".to_string());
    let threads: usize = arg(&args, "--threads", 1);
    let (updates, warmup, reps): (usize, usize, usize) =
        (arg(&args, "--updates", 300), arg(&args, "--warmup", 20), arg(&args, "--reps", 3));
    let pixels: String = arg(&args, "--pixels", String::new());
    let frame: Option<(usize, usize)> = (!pixels.is_empty()).then(|| {
        let (w, h) = pixels.split_once('x').expect("--pixels WxH");
        (h.parse().expect("a height"), w.parse().expect("a width"))
    });
    let mut fields = vec![Field::new("state", DType::F32, &[d])];
    if let Some((h, w)) = frame {
        fields.push(Field::new("pixels", DType::U8, &[h, w, 3]));
    }
    let schema = Schema::new(fields, (DType::F32, &[a])).expect("a valid schema");
    let features =
        Features::new(&schema, frame.map(|_| ("pixels", 1)), &vec![-1.0; a], &vec![1.0; a])
            .expect("features");
    let plane = frame.map_or(0, |(h, w)| 3 * h * w);
    let choice: raed_learner::device::DeviceChoice =
        arg(&args, "--device", raed_learner::device::DeviceChoice::Cpu);
    let device = raed_learner::device::open(choice, threads, 0).unwrap_or_else(|e| panic!("{e}"));
    // BC has no critic.
    let config = if algo == "bc" {
        format!("policy_hidden = [{hidden}]\n")
    } else {
        format!("policy_hidden = [{hidden}]\ncritic_hidden = [{hidden}]\n")
    };
    let config = format!("{config}{}\n", arg(&args, "--set", String::new()));
    let mut agent = factory::make(&algo, &config, features.clone(), &device)
        .unwrap_or_else(|e| panic!("{algo}: {e:#}"));
    let mut rng = raed_client::rng::Rng::new(1);
    let mut u = |n: usize, lo: f32, hi: f32| -> Vec<f32> {
        (0..n).map(|_| lo + (hi - lo) * rng.unit() as f32).collect()
    };
    let batches: Vec<_> = (0..8)
        .map(|_| {
            let h = HostBatch {
                size: b,
                obs: u(b * d, -1.0, 1.0),
                next_obs: u(b * d, -1.0, 1.0),
                action: u(b * a, -1.0, 1.0),
                reward: u(b, 0.0, 1.0),
                discount: vec![0.95; b],
                pixels: u(b * plane, 0.0, 1.0),
                next_pixels: u(b * plane, 0.0, 1.0),
                ..HostBatch::default()
            };
            h.to_device(&features, &device)
        })
        .collect();
    for i in 0..warmup {
        agent.update(&batches[i % 8]);
    }
    let mut rates = Vec::new();
    for _ in 0..reps {
        let t = Instant::now();
        for i in 0..updates {
            agent.update(&batches[i % 8]);
        }
        rates.push(updates as f64 / t.elapsed().as_secs_f64());
    }
    let mut sorted = rates.clone();
    sorted.sort_by(f64::total_cmp);
    let line = serde_json::json!({
        "impl": "burn",
        "algo": algo,
        "threads": threads,
        "device": choice.to_string(),
        "batch": b,
        "obs": d,
        "act": a,
        "hidden": hidden,
        "pixels": pixels,
        "updates_per_s": rates,
        "median": sorted[sorted.len() / 2],
    });
    println!("{line}");
}
