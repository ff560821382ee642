//! The `raed` commands beside the server: archives, experiments, the
//! storage demo, benchmarks, the study runner and its report. None links
//! burn or MuJoCo: the study runner starts `rae-actor` and `rae-learner`
//! as processes.

pub mod archives;
pub mod bench;
pub mod benchipc;
pub mod benchpeers;
pub mod demo;
pub mod expcmd;
pub mod report;
pub mod study;
