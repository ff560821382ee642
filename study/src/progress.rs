//! A study's progress file: what `raed run` is doing, for the daemon's live
//! page (`ROOT/studies/NAME-HASH.json`, `raed_client::status::StudyProgress`).
//! Written whole (a temporary file renamed over it) at each change of a
//! run's state and at most once a second otherwise; a file that cannot be
//! written is said once and the study goes on.

use crate::plan::{Phase, RunPlan};
use raed_client::status::{RunProgress, StudyProgress, STUDIES_DIR};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

/// The most evaluation points a run's curve keeps (the oldest go first).
const CURVE_POINTS: usize = 2_000;

pub(crate) struct Progress {
    path: PathBuf,
    doc: StudyProgress,
    written: Option<Instant>,
    warned: bool,
}

fn now_ms() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_millis() as u64)
}

/// A run's name: its TensorBoard run and directory under the study.
pub(crate) fn run_name(plan: &RunPlan) -> String {
    format!("{}/seed{}", plan.label, plan.seed)
}

/// The file of study `name` writing to `out`: the name (its characters
/// other than letters, digits, `.`, `_` and `-` as `_`) and 8 hex digits
/// of the study directory's path.
pub(crate) fn path_of(root: &Path, name: &str, out: &Path) -> PathBuf {
    let out = std::fs::canonicalize(out).unwrap_or_else(|_| out.to_path_buf());
    let mut h: u32 = 0x811c_9dc5;
    for b in out.as_os_str().as_encoded_bytes() {
        h = (h ^ u32::from(*b)).wrapping_mul(0x0100_0193);
    }
    let safe: String = name
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() || "._-".contains(c) { c } else { '_' })
        .collect();
    root.join(STUDIES_DIR).join(format!("{safe}-{h:08x}.json"))
}

impl Progress {
    pub(crate) fn new(root: &Path, name: &str, out: &Path, runs: &[&RunPlan]) -> Progress {
        let t = now_ms();
        let doc = StudyProgress {
            name: name.to_string(),
            out: std::fs::canonicalize(out)
                .unwrap_or_else(|_| out.to_path_buf())
                .display()
                .to_string(),
            pid: std::process::id(),
            started_unix_ms: t,
            updated_unix_ms: t,
            state: "running".into(),
            live: false,
            runs: runs
                .iter()
                .map(|p| RunProgress {
                    run: run_name(p),
                    experiment: p.experiment.clone(),
                    phase: match p.phase {
                        Phase::Online => "online",
                        Phase::Offline => "offline",
                    }
                    .into(),
                    state: "queued".into(),
                    budget: p.budget,
                    progress: 0,
                    updates: 0,
                    offline_share: None,
                    curve: Vec::new(),
                    error: None,
                })
                .collect(),
        };
        Progress { path: path_of(root, name, out), doc, written: None, warned: false }
    }

    /// Changes run `plan`'s entry; a change of its state is written now.
    pub(crate) fn update(&mut self, plan: &RunPlan, f: impl FnOnce(&mut RunProgress)) {
        let name = run_name(plan);
        let Some(r) = self.doc.runs.iter_mut().find(|r| r.run == name) else { return };
        let state = r.state.clone();
        f(r);
        if r.curve.len() > CURVE_POINTS {
            let extra = r.curve.len() - CURVE_POINTS;
            r.curve.drain(..extra);
        }
        let changed = r.state != state;
        self.write(changed);
    }

    /// The study's end: `complete`, `failed` or `interrupted`.
    pub(crate) fn finish(&mut self, state: &str) {
        self.doc.state = state.into();
        for r in &mut self.doc.runs {
            if r.state == "running" || (r.state == "queued" && state == "interrupted") {
                r.state = "interrupted".into();
            }
        }
        self.write(true);
    }

    /// Writes the file (at most once a second unless `now`).
    pub(crate) fn write(&mut self, now: bool) {
        if !now && self.written.is_some_and(|t| t.elapsed() < Duration::from_secs(1)) {
            return;
        }
        self.written = Some(Instant::now());
        self.doc.updated_unix_ms = now_ms();
        let tmp = self.path.with_extension(format!("json.{}", std::process::id()));
        let r = (|| -> std::io::Result<()> {
            std::fs::create_dir_all(self.path.parent().expect("a file under the root"))?;
            std::fs::write(&tmp, serde_json::to_vec(&self.doc)?)?;
            std::fs::rename(&tmp, &self.path)
        })();
        if let Err(e) = r {
            let _ = std::fs::remove_file(&tmp);
            if !self.warned {
                self.warned = true;
                eprintln!(
                    "raed run: cannot write the progress file {} ({e}); the live page will not \
                        show this study",
                    self.path.display()
                );
            }
        }
    }
}
