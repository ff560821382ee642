//! Shared helpers of raed's whole-system tests: the episode shapes the
//! crash-test writer produces, and a check that an archive holds exactly
//! them.

use raed_client::archive::{Archive, EpisodeEnd};
use raed_client::testing::{episode, small_schema};

pub mod fuzz;

/// Length of synthetic episode `i` (1 to 200 steps: appends of different sizes).
pub fn episode_len(i: u64) -> u64 {
    1 + (i * 37 + 11) % 200
}

/// How synthetic episode `i` ends.
pub fn episode_end(i: u64) -> EpisodeEnd {
    if i % 4 == 1 {
        EpisodeEnd::Terminal
    } else {
        EpisodeEnd::Truncated
    }
}

/// Checks that `a` holds exactly synthetic episodes `0..a.episodes()`,
/// byte for byte, and returns how many.
pub fn check_synthetic(a: &Archive) -> Result<u64, String> {
    let schema = small_schema();
    let records = a.records().map_err(|e| e.to_string())?;
    let cols = schema.columns();
    for (i, r) in records.iter().enumerate() {
        let i = i as u64;
        if r.length != episode_len(i) || r.end != episode_end(i) {
            return Err(format!("episode {i}: length {} end {:?}", r.length, r.end));
        }
        let want = episode(&schema, i, r.length, r.end);
        for (c, f) in cols.iter().enumerate() {
            let s = f.stride() as u64;
            let got =
                &a.column(c)[(r.first_step * s) as usize..((r.first_step + r.length) * s) as usize];
            if got != want.column(c) {
                return Err(format!("episode {i}, column {}: bytes differ", f.name));
            }
        }
    }
    Ok(records.len() as u64)
}
