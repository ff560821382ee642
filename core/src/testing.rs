//! Deterministic synthetic episodes for tests and benchmarks. Every value
//! is a function of (episode, step, column), so a test can check any item
//! it is handed against the data it came from. Field `id` (`i64[2]`), where a
//! schema has it, holds (episode, step) exactly.

use crate::archive::{Archive, ArchiveWriter, EpisodeEnd, ExperimentInfo, WriterOptions};
use crate::schema::{DType, Field, Schema, FLAG_FIRST, FLAG_LAST, FLAG_TERMINAL};
use crate::select::{OfflineSet, Selection, SourceSpec};
use crate::steps::StepBuf;
use std::path::Path;
use std::sync::Arc;

/// A small schema with an `id` field, a float vector and a byte image.
pub fn small_schema() -> Schema {
    Schema::new(
        vec![
            Field::new("id", DType::I64, &[2]),
            Field::new("x", DType::F32, &[3]),
            Field::new("img", DType::U8, &[4, 4, 3]),
        ],
        (DType::F32, &[2]),
    )
    .expect("valid schema")
}

/// Mixes (episode, step, salt) into 64 bits.
pub fn hash3(a: u64, b: u64, c: u64) -> u64 {
    let mut s = a.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ b.rotate_left(21) ^ c.rotate_left(42);
    crate::rng::splitmix64(&mut s)
}

/// The reward of a step (first element; element e adds e).
pub fn reward(ep: u64, step: u64) -> f32 {
    (hash3(ep, step, 1) % 21) as f32 / 4.0 - 2.5
}

/// The discount of a step: 1, except 0.5 on every 7th step.
pub fn discount(_ep: u64, step: u64) -> f32 {
    if step % 7 == 6 {
        0.5
    } else {
        1.0
    }
}

/// Byte `i` of column `col` at (ep, step), for fields other than id,
/// reward and discount.
pub fn byte(ep: u64, step: u64, col: usize, i: usize) -> u8 {
    (hash3(ep, step, col as u64 + 7) >> (8 * (i % 8))) as u8 ^ (i / 8) as u8
}

/// Fills one step of every column but flags into `vals`.
pub fn step_values(schema: &Schema, ep: u64, step: u64, vals: &mut Vec<Vec<u8>>) {
    let cols = schema.columns();
    vals.resize(cols.len() - 1, Vec::new());
    for (c, f) in cols[..cols.len() - 1].iter().enumerate() {
        let v = &mut vals[c];
        v.clear();
        match f.name.as_str() {
            "id" if f.dtype == DType::I64 && f.shape == [2] => {
                v.extend_from_slice(&(ep as i64).to_le_bytes());
                v.extend_from_slice(&(step as i64).to_le_bytes());
            }
            "reward" => {
                for e in 0..f.elements() {
                    v.extend_from_slice(&(reward(ep, step) + e as f32).to_le_bytes());
                }
            }
            "discount" => v.extend_from_slice(&discount(ep, step).to_le_bytes()),
            _ if f.dtype == DType::F32 => {
                for e in 0..f.elements() {
                    let x = (hash3(ep, step, (c * 1000 + e) as u64) % 1000) as f32 / 100.0;
                    v.extend_from_slice(&x.to_le_bytes());
                }
            }
            _ => v.extend((0..f.stride()).map(|i| byte(ep, step, c, i))),
        }
    }
}

/// The flags of step `step` of an episode of `len` steps.
pub fn flags(step: u64, len: u64, end: EpisodeEnd) -> u8 {
    let mut f = 0;
    if step == 0 {
        f |= FLAG_FIRST;
    }
    if step + 1 == len {
        f |= FLAG_LAST;
        if end == EpisodeEnd::Terminal {
            f |= FLAG_TERMINAL;
        }
    }
    f
}

/// Steps `from..to` of episode `ep` (of `len` steps in all).
pub fn steps(schema: &Schema, ep: u64, from: u64, to: u64, len: u64, end: EpisodeEnd) -> StepBuf {
    let mut buf = StepBuf::new(schema);
    let mut vals = Vec::new();
    for s in from..to {
        step_values(schema, ep, s, &mut vals);
        let refs: Vec<&[u8]> = vals.iter().map(Vec::as_slice).collect();
        buf.push(&refs, flags(s, len, end)).expect("values match the schema");
    }
    buf
}

/// A whole episode.
pub fn episode(schema: &Schema, ep: u64, len: u64, end: EpisodeEnd) -> StepBuf {
    steps(schema, ep, 0, len, len, end)
}

/// Reference N-step return (per reward element), discount and steps used
/// for step `t` of an episode of `len` steps.
pub fn nstep_reference(
    ep: u64,
    t: u64,
    len: u64,
    end: EpisodeEnd,
    n: u64,
    gamma: f32,
    reward_elems: usize,
) -> (Vec<f32>, f32, u64) {
    let n_eff = n.min(len - 1 - t);
    let mut ret = vec![0f32; reward_elems];
    let mut scale = 1f32;
    for k in 0..n_eff {
        for (e, r) in ret.iter_mut().enumerate() {
            *r += scale * (reward(ep, t + k) + e as f32);
        }
        scale *= gamma * discount(ep, t + k);
    }
    let hits_terminal = t + n_eff == len - 1 && end == EpisodeEnd::Terminal;
    (ret, if hits_terminal { 0.0 } else { scale }, n_eff)
}

/// Writes episodes (ep ids `base..`, given lengths and ends) into a sealed
/// archive; returns it opened.
pub fn make_archive(root: &Path, name: &str, base: u64, eps: &[(u64, EpisodeEnd)]) -> Arc<Archive> {
    let schema = small_schema();
    let info = ExperimentInfo { name: name.into(), ..ExperimentInfo::default() };
    let mut w =
        ArchiveWriter::create(root, info, schema.clone(), WriterOptions::new(false)).unwrap();
    for (i, &(len, end)) in eps.iter().enumerate() {
        w.append_episode(&episode(&schema, base + i as u64, len, end).as_steps(), 0).unwrap();
    }
    let dir = w.dir().to_path_buf();
    w.seal().unwrap();
    Arc::new(Archive::open(&dir).unwrap())
}

pub fn offline_set(archives: &[Arc<Archive>]) -> OfflineSet {
    OfflineSet::resolve(&Selection { sources: vec![SourceSpec::all()] }, archives).unwrap()
}
