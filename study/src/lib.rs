//! raed-study: the study workflow. Study files (conditions × seeds of the
//! paper's comparisons), their plans, the runner that drives a daemon and
//! `rae-actor`/`rae-learner` processes through them, the run records, and
//! the report with its statistics. It links neither burn nor MuJoCo.
//!
//! - [`file`](mod@file): the study file and its checks;
//! - [`plan`]: every run of a study, in the groups it runs in;
//! - [`runner`]: `raed run`, with [`daemon`] (the root's daemon, started if
//!   none runs) and [`spawn`] (the actor and learner processes);
//! - [`record`]: what a run leaves in `run.json`;
//! - [`report`]: tables and learning curves of complete runs (`raed
//!   report`), with [`stats`] (IQM, bootstrap intervals, probability of
//!   improvement, performance profiles);
//! - [`child`]: supervising child processes (terminate, wait, guard),
//!   shared by the runner, the benchmarks and the tests.
#![deny(unsafe_op_in_unsafe_fn)]

pub mod child;
pub mod daemon;
pub mod file;
pub mod plan;
mod progress;
pub mod record;
pub mod report;
pub mod runner;
pub mod spawn;
pub mod stats;

use file::Study;
use plan::MAX_ITERATIONS;
use plan::{MAX_CONDITIONS, MAX_SEEDS};
use std::path::Path;

/// The `study` fuzz target (`fuzz/`): any bytes as a study file are parsed,
/// checked and planned without a panic; a study that plans has at most the
/// runs the limits allow.
pub fn fuzz_parse(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else { return };
    let Ok(study) = Study::parse(text) else { return };
    if let Ok(plan) = study.plan(Path::new("/nonexistent/raed-fuzz")) {
        let runs: usize = plan.groups.iter().map(Vec::len).sum();
        assert!(
            runs <= MAX_CONDITIONS * MAX_SEEDS * MAX_ITERATIONS as usize * 2,
            "{runs} runs planned"
        );
    }
}
