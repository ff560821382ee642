//! `raed demo`: the storage layer end to end on a toy task. Experiment A
//! runs a random policy from scratch and archives every episode. Experiment
//! B runs a scripted controller on two interleaved actors whose steps
//! stream through an online ring and into B's own archive, while a sampler
//! draws 50/50 mixed batches from A's archive and the ring. Both archives
//! are then reopened, verified, and replayed with an episode selection.
//!
//! The task and policies are scripted: no learning happens yet (the learner
//! arrives with its own issue).

use anyhow::{Context, Result};
use raed_client::archive::{
    self, Archive, ArchiveWriter, EpisodeEnd, ExperimentInfo, SourceRef, WriterOptions,
};
use raed_client::batch::{BatchBuf, ItemSpec};
use raed_client::mix::{Ratio, Schedule};
use raed_client::ring::{RingReader, RingWriter};
use raed_client::rng::Rng;
use raed_client::sampler::{Sampler, SamplerConfig};
use raed_client::schema::{DType, Field, Schema, FLAG_FIRST, FLAG_LAST, FLAG_TERMINAL};
use raed_client::select::{ArchiveSelector, EpisodeFilter, OfflineSet, Selection, SourceSpec};
use raed_client::steps::StepBuf;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;

#[derive(clap::Args, Debug)]
pub struct DemoArgs {
    /// Episodes of experiment A (random policy).
    #[arg(long, default_value_t = 40)]
    episodes_a: u64,
    /// Episodes of experiment B (scripted controller, two actors).
    #[arg(long, default_value_t = 40)]
    episodes_b: u64,
    /// Seed of everything random in the demo.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

const IMG: usize = 16;
const MAX_STEPS: u32 = 60;
/// Actors of experiment B. Episode keys of actor k are k, k + ACTORS, ...
const ACTORS: u64 = 2;

fn schema() -> Schema {
    Schema::new(
        vec![
            Field::new("position", DType::F32, &[2]),
            Field::new("velocity", DType::F32, &[2]),
            Field::new("camera", DType::U8, &[IMG, IMG, 3]),
        ],
        (DType::F32, &[2]),
    )
    .expect("the demo schema is valid")
}

/// A point mass on a plane: push it (action = force in [-1, 1]^2) onto the
/// target; reward 1 per step within 0.15 of it; leaving the unit square
/// ends the episode as terminal; 60 steps truncate it.
struct PointMass {
    pos: [f32; 2],
    vel: [f32; 2],
    target: [f32; 2],
    t: u32,
    rng: Rng,
}

impl PointMass {
    fn new(seed: u64) -> PointMass {
        PointMass { pos: [0.0; 2], vel: [0.0; 2], target: [0.5, 0.5], t: 0, rng: Rng::new(seed) }
    }

    fn uniform(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.rng.unit() as f32
    }

    fn reset(&mut self) {
        self.pos = [self.uniform(-0.8, 0.8), self.uniform(-0.8, 0.8)];
        self.vel = [0.0; 2];
        self.target = [self.uniform(-0.6, 0.6), self.uniform(-0.6, 0.6)];
        self.t = 0;
    }

    /// Returns (reward, terminal, truncated).
    fn step(&mut self, a: [f32; 2]) -> (f32, bool, bool) {
        const DT: f32 = 0.1;
        for ((v, p), a) in self.vel.iter_mut().zip(&mut self.pos).zip(a) {
            *v = 0.9 * *v + DT * a.clamp(-1.0, 1.0);
            *p += DT * *v;
        }
        self.t += 1;
        let d = ((self.pos[0] - self.target[0]).powi(2) + (self.pos[1] - self.target[1]).powi(2))
            .sqrt();
        let reward = if d < 0.15 { 1.0 } else { 0.0 };
        let out = self.pos.iter().any(|p| p.abs() > 1.0);
        (reward, out, !out && self.t >= MAX_STEPS)
    }

    /// Renders the mass (white) and the target (red) into a 16x16 image.
    fn render(&self, img: &mut [u8]) {
        img.fill(20);
        let px =
            |v: f32| (((v + 1.0) * 0.5 * IMG as f32) as isize).clamp(0, IMG as isize - 1) as usize;
        let (tx, ty) = (px(self.target[0]), px(self.target[1]));
        img[(ty * IMG + tx) * 3] = 255;
        let (x, y) = (px(self.pos[0]), px(self.pos[1]));
        img[(y * IMG + x) * 3..(y * IMG + x) * 3 + 3].fill(255);
    }

    fn observe(&self, vals: &mut [Vec<u8>]) {
        vals[0].clear();
        vals[1].clear();
        self.pos.iter().for_each(|v| vals[0].extend_from_slice(&v.to_le_bytes()));
        self.vel.iter().for_each(|v| vals[1].extend_from_slice(&v.to_le_bytes()));
        vals[2].resize(IMG * IMG * 3, 0);
        self.render(&mut vals[2]);
    }
}

enum Policy {
    Random,
    /// A noisy proportional-derivative controller.
    Controller,
}

/// One actor: an environment, a policy and its current episode.
struct Actor {
    env: PointMass,
    policy: Policy,
    episode_key: u64,
    /// The whole current episode (for the archive).
    episode: StepBuf,
    vals: Vec<Vec<u8>>,
    fresh: bool,
}

impl Actor {
    fn new(schema: &Schema, seed: u64, policy: Policy, key: u64) -> Actor {
        Actor {
            env: PointMass::new(seed),
            policy,
            episode_key: key,
            episode: StepBuf::new(schema),
            vals: vec![Vec::new(); 6],
            fresh: true,
        }
    }

    fn action(&mut self) -> [f32; 2] {
        let noise = [self.env.uniform(-1.0, 1.0), self.env.uniform(-1.0, 1.0)];
        match self.policy {
            Policy::Random => noise,
            Policy::Controller => {
                let e = &self.env;
                let mut a = [0.0; 2];
                for k in 0..2 {
                    a[k] = 2.0 * (e.target[k] - e.pos[k]) - 1.5 * e.vel[k] + 0.3 * noise[k];
                }
                a
            }
        }
    }

    /// Runs up to `n` steps into `chunk` (RLDS: the step's observation, the
    /// action taken in it, the reward and discount that followed). Returns
    /// Some(end) when the episode ended within the chunk.
    fn run(&mut self, n: usize, chunk: &mut StepBuf) -> Option<EpisodeEnd> {
        chunk.clear();
        for _ in 0..n {
            if self.fresh {
                self.env.reset();
                self.episode.clear();
                self.fresh = false;
            }
            self.env.observe(&mut self.vals);
            let first = self.env.t == 0;
            let a = self.action();
            let (r, terminal, truncated) = self.env.step(a);
            self.vals[3].clear();
            a.iter().for_each(|v| self.vals[3].extend_from_slice(&v.to_le_bytes()));
            self.vals[4] = r.to_le_bytes().to_vec();
            self.vals[5] = (if terminal { 0.0f32 } else { 1.0 }).to_le_bytes().to_vec();
            let refs: Vec<&[u8]> = self.vals.iter().map(Vec::as_slice).collect();
            let flags = if first { FLAG_FIRST } else { 0 };
            chunk.push(&refs, flags).expect("schema-shaped values");
            self.episode.push(&refs, flags).expect("schema-shaped values");
            if terminal || truncated {
                // The final observation, with padding action/reward/discount.
                self.env.observe(&mut self.vals);
                self.vals[3] = vec![0; 8];
                self.vals[4] = vec![0; 4];
                self.vals[5] = vec![0; 4];
                let refs: Vec<&[u8]> = self.vals.iter().map(Vec::as_slice).collect();
                let f = FLAG_LAST | if terminal { FLAG_TERMINAL } else { 0 };
                chunk.push(&refs, f).expect("schema-shaped values");
                self.episode.push(&refs, f).expect("schema-shaped values");
                self.fresh = true;
                return Some(if terminal { EpisodeEnd::Terminal } else { EpisodeEnd::Truncated });
            }
        }
        None
    }
}

fn info(name: &str, algorithm: &str, seed: u64, sources: Vec<SourceRef>) -> ExperimentInfo {
    ExperimentInfo {
        name: name.into(),
        task: "demo.point_mass".into(),
        algorithm: algorithm.into(),
        seed,
        tags: vec!["demo".into()],
        sources,
        ..ExperimentInfo::default()
    }
}

/// Step 1 of 4, experiment A: random policy, from scratch; every episode archived.
/// Returns its archive's id and folder.
fn experiment_a(root: &Path, schema: &Schema, args: &DemoArgs) -> Result<(String, PathBuf)> {
    let mut wa = ArchiveWriter::create(
        root,
        info("demo-a", "random", args.seed, vec![]),
        schema.clone(),
        WriterOptions::default(),
    )
    .with_context(|| format!("cannot create an archive under {}", root.display()))?;
    let mut actor = Actor::new(schema, args.seed, Policy::Random, 0);
    let mut chunk = StepBuf::new(schema);
    let mut done = 0;
    while done < args.episodes_a {
        if actor.run(usize::MAX, &mut chunk).is_some() {
            wa.append_episode(&actor.episode.as_steps(), 0)?;
            done += 1;
        }
    }
    let a_id = wa.id().to_string();
    let a_dir = wa.dir().to_path_buf();
    let seal_a = wa.seal()?;
    println!(
        "[1/4] experiment demo-a (random policy, from scratch): {} episodes, {} steps, mean return \
            {:.2} -> archive {a_id}",
        seal_a.episodes, seal_a.steps, seal_a.returns.mean
    );
    Ok((a_id, a_dir))
}

/// Step 2 of 4, experiment B: two actors stream steps into a ring and B's archive,
/// while a sampler mixes A's archive and the ring 50/50. Returns B's
/// archive id.
fn experiment_b(
    root: &Path,
    schema: &Schema,
    args: &DemoArgs,
    a_id: &str,
    a_dir: &Path,
) -> Result<String> {
    let a = Arc::new(Archive::open(a_dir)?);
    let sel = Selection {
        sources: vec![SourceSpec {
            archives: ArchiveSelector::Ids(vec![a_id.to_string()]),
            episodes: EpisodeFilter::All,
            weight: None,
        }],
    };
    let offline = OfflineSet::resolve(&sel, std::slice::from_ref(&a))?;
    let sources = vec![SourceRef {
        archive_id: a_id.to_string(),
        name: "demo-a".into(),
        episodes: EpisodeFilter::All.to_string(),
        weight: 1.0,
    }];
    let mut wb = ArchiveWriter::create(
        root,
        info("demo-b", "scripted-controller", args.seed.wrapping_add(1), sources),
        schema.clone(),
        WriterOptions::default(),
    )?;
    let shm = Path::new("/dev/shm");
    let ring_dir = if shm.is_dir() { shm.to_path_buf() } else { std::env::temp_dir() };
    let ring_path = ring_dir.join(format!("raed-demo-{}", std::process::id()));
    let _ = std::fs::remove_file(&ring_path);
    let mut ring = RingWriter::create(&ring_path, schema, 2048)?;
    let spec = ItemSpec::nstep(5, 0.99).with_frames("camera", 2);
    let cfg = SamplerConfig {
        batch_size: 256,
        item: spec,
        schedule: Schedule::Constant { ratio: Ratio::HALF },
        seed: args.seed,
        selectors: Default::default(),
    };
    let mut sampler =
        Sampler::new(cfg, schema, Some(offline), Some(RingReader::open(&ring_path)?))?;
    let mut buf = BatchBuf::for_layout(sampler.layout());
    let mut actors: Vec<Actor> = (0..ACTORS)
        .map(|k| Actor::new(schema, args.seed.wrapping_add(100 + k), Policy::Controller, k))
        .collect();
    let mut chunk = StepBuf::new(schema);
    let (mut episodes_b, mut steps_since, mut example) = (0u64, 0usize, None);
    let mut turn = 0usize;
    while episodes_b < args.episodes_b {
        let k = turn % actors.len();
        turn += 1;
        let act = &mut actors[k];
        let ended = act.run(8, &mut chunk);
        ring.append(act.episode_key, &chunk.as_steps())?;
        steps_since += chunk.len();
        if ended.is_some() {
            wb.append_episode(&act.episode.as_steps(), k as u32)?;
            episodes_b += 1;
            act.episode_key += ACTORS;
        }
        if ring.committed() >= 256 && steps_since >= 100 {
            steps_since = 0;
            let b = sampler.sample(&mut buf)?;
            if example.is_none() {
                let (src, _) = b.array::<i32>("source")?;
                let (rew, _) = b.array::<f32>("reward")?;
                let (disc, _) = b.array::<f32>("discount")?;
                let (used, _) = b.array::<i32>("steps")?;
                let last = src.len() - 1;
                example = Some(format!(
                    "item 0 (offline, archive {}): 5-step return {:.3}, discount {:.4}, {} steps | \
                        item {last} (online): return {:.3}, discount {:.4}, {} steps",
                    src[0], rew[0], disc[0], used[0], rew[last], disc[last], used[last]
                ));
            }
        }
    }
    let b_id = wb.id().to_string();
    let seal_b = wb.seal()?;
    let st = sampler.stats().clone();
    let served = st.offline_items + st.online_items;
    println!(
        "[2/4] experiment demo-b (scripted controller, 2 actors, replays demo-a at 1/2): {} \
            episodes, {} steps, mean return {:.2} -> archive {b_id}",
        seal_b.episodes, seal_b.steps, seal_b.returns.mean
    );
    println!(
        "      every step went through the online ring {} (capacity {}) and into the archive",
        ring_path.display(),
        ring.capacity()
    );
    println!(
        "      while it ran: {} batches of 256 5-step items (gamma 0.99, camera stacked 2 frames): \
            {} offline + {} online = realised offline share {:.4}",
        st.batches,
        st.offline_items,
        st.online_items,
        st.offline_items as f64 / served.max(1) as f64
    );
    if let Some(e) = example {
        println!("      {e}");
    }
    println!(
        "      online redraws (item not complete yet, or overwritten while read): {}",
        st.online_redraws
    );
    drop(sampler);
    drop(ring);
    Ok(b_id)
}

/// Step 3 of 4: reopens and verifies both archives.
fn verify_both(root: &Path, ids: [&str; 2]) -> Result<()> {
    println!("[3/4] reopened and verified:");
    for id in ids {
        let dir = archive::archive_dir(root, id);
        let a = Archive::open(&dir)?;
        let rep = archive::verify(&dir);
        println!(
            "      {id}: {} steps, {} episodes, sealed={}, verify: {}",
            a.steps(),
            a.episodes(),
            a.is_sealed(),
            if rep.ok() {
                format!("ok ({} episodes checked)", rep.episodes_checked)
            } else {
                format!("{} problems", rep.damage.len())
            }
        );
    }
    Ok(())
}

/// Step 4 of 4, the next iteration's view: the lineage of demo-b, best half of
/// episodes by return, offline only.
fn next_iteration(root: &Path, schema: &Schema, args: &DemoArgs, b_id: &str) -> Result<()> {
    let (all, _bad) = archive::open_all(root)?;
    let sel = Selection {
        sources: vec![SourceSpec {
            archives: ArchiveSelector::Lineage(b_id.to_string()),
            episodes: EpisodeFilter::ReturnQuantile { lo: 0.5, hi: 1.0 },
            weight: None,
        }],
    };
    let set = OfflineSet::resolve(&sel, &all)?;
    let per: Vec<String> = set
        .sources
        .iter()
        .map(|s| {
            format!(
                "{}: {} episodes, weight {:.3}",
                set.archives[s.archive].meta().experiment.name,
                s.episodes.len(),
                s.weight
            )
        })
        .collect();
    let cfg = SamplerConfig {
        batch_size: 256,
        item: ItemSpec::nstep(5, 0.99),
        schedule: Schedule::OfflineOnly,
        seed: args.seed,
        selectors: Default::default(),
    };
    let mut s = Sampler::new(cfg, schema, Some(set), None)?;
    let mut buf = BatchBuf::for_layout(s.layout());
    for _ in 0..20 {
        s.sample(&mut buf)?;
    }
    let st = s.stats();
    println!(
        "[4/4] next iteration: lineage of demo-b, top half of episodes by return ({})",
        per.join("; ")
    );
    let names: Vec<String> = s
        .offline()
        .map(|o| o.archives.iter().map(|a| a.meta().experiment.name.clone()).collect())
        .unwrap_or_default();
    let counts: Vec<String> =
        names.iter().zip(&st.per_archive).map(|(n, c)| format!("{n} {c}")).collect();
    println!("      20 offline batches: items per archive: {}", counts.join(", "));
    println!(
        "done. `raed archives list --root {}` shows every archive kept so far.",
        root.display()
    );
    Ok(())
}

pub fn run(root: &Path, args: &DemoArgs) -> Result<ExitCode> {
    let schema = schema();
    println!("raed demo: data root {}", root.display());
    println!("schema    {schema}");
    let (a_id, a_dir) = experiment_a(root, &schema, args)?;
    let b_id = experiment_b(root, &schema, args, &a_id, &a_dir)?;
    verify_both(root, [&a_id, &b_id])?;
    next_iteration(root, &schema, args, &b_id)?;
    Ok(ExitCode::SUCCESS)
}
