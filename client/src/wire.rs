//! The step-chunk wire layout: what an actor writes into a loaned
//! shared-memory chunk and the daemon reads in place. A chunk holds up to
//! `capacity` consecutive steps of one episode of one actor, columnar: a
//! 64-byte header, then every schema column (flags last) at a 64-byte
//! aligned offset that depends only on the schema and the capacity. Nothing
//! is serialised: fields are written straight into their column.
//!
//! All multi-byte integers are little-endian.

use crate::le::{u16_at, u32_at, u64_at};
use crate::schema::Schema;
use crate::steps::Steps;
use thiserror::Error;

pub const CHUNK_MAGIC: u32 = u32::from_le_bytes(*b"RCHK");
pub const CHUNK_VERSION: u16 = 1;
pub const CHUNK_HEADER_LEN: usize = 64;

// Header fields, each after the previous.
const C_MAGIC: usize = 0;
const C_VERSION: usize = C_MAGIC + 4;
const C_KIND: usize = C_VERSION + 2;
const C_SCHEMA: usize = C_KIND + 2;
const C_ACTOR: usize = C_SCHEMA + 8;
const C_EPISODE: usize = C_ACTOR + 8;
const C_FIRST_POS: usize = C_EPISODE + 8;
const C_STEPS: usize = C_FIRST_POS + 4;
const C_CAPACITY: usize = C_STEPS + 4;
const C_END: usize = C_CAPACITY + 4;
const C_SEQ: usize = C_END + 4;
const C_PID: usize = C_SEQ + 8;
const _: () = assert!(C_PID + 4 <= CHUNK_HEADER_LEN);

/// What a chunk carries.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ChunkKind {
    /// Steps (possibly ending the episode).
    Steps = 1,
    /// No steps: ends the episode at its last step already sent.
    End = 2,
}

/// How the chunk ends its episode, if it does.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ChunkEnd {
    Open = 0,
    Terminal = 1,
    Truncated = 2,
}

#[derive(Debug, Error, PartialEq, Eq)]
#[non_exhaustive]
pub enum WireError {
    #[error("chunk of {len} bytes is shorter than its {CHUNK_HEADER_LEN}-byte header")]
    Short { len: usize },
    #[error("bad chunk magic {0:#010x}")]
    Magic(u32),
    #[error("chunk version {0}, this build reads {CHUNK_VERSION}")]
    Version(u16),
    #[error("unknown chunk kind {0}")]
    Kind(u16),
    #[error("chunk schema hash {got:#018x} is not the experiment's ({want:#018x})")]
    Schema { got: u64, want: u64 },
    #[error("chunk says {steps} steps with room for {capacity}")]
    Steps { steps: u32, capacity: u32 },
    #[error("chunk of {len} bytes cannot hold {capacity} steps ({need} bytes needed)")]
    Size { len: usize, capacity: u32, need: usize },
    #[error("unknown episode end code {0}")]
    End(u32),
}

/// The decoded header of a chunk.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ChunkHeader {
    pub kind: ChunkKind,
    pub schema_hash: u64,
    /// Actor id, unique per actor process and writer.
    pub actor: u64,
    /// The actor's episode number.
    pub episode: u64,
    /// Position in the episode of the chunk's first step.
    pub first_pos: u32,
    pub steps: u32,
    pub capacity: u32,
    pub end: ChunkEnd,
    /// The actor's chunk sequence number (0, 1, 2, ...).
    pub seq: u64,
    /// The actor's process id (for liveness checks).
    pub pid: u32,
}


impl ChunkHeader {
    pub fn encode(&self, b: &mut [u8]) {
        let b = &mut b[..CHUNK_HEADER_LEN];
        b.fill(0);
        b[C_MAGIC..C_MAGIC + 4].copy_from_slice(&CHUNK_MAGIC.to_le_bytes());
        b[C_VERSION..C_VERSION + 2].copy_from_slice(&CHUNK_VERSION.to_le_bytes());
        b[C_KIND..C_KIND + 2].copy_from_slice(&(self.kind as u16).to_le_bytes());
        b[C_SCHEMA..C_SCHEMA + 8].copy_from_slice(&self.schema_hash.to_le_bytes());
        b[C_ACTOR..C_ACTOR + 8].copy_from_slice(&self.actor.to_le_bytes());
        b[C_EPISODE..C_EPISODE + 8].copy_from_slice(&self.episode.to_le_bytes());
        b[C_FIRST_POS..C_FIRST_POS + 4].copy_from_slice(&self.first_pos.to_le_bytes());
        b[C_STEPS..C_STEPS + 4].copy_from_slice(&self.steps.to_le_bytes());
        b[C_CAPACITY..C_CAPACITY + 4].copy_from_slice(&self.capacity.to_le_bytes());
        b[C_END..C_END + 4].copy_from_slice(&(self.end as u32).to_le_bytes());
        b[C_SEQ..C_SEQ + 8].copy_from_slice(&self.seq.to_le_bytes());
        b[C_PID..C_PID + 4].copy_from_slice(&self.pid.to_le_bytes());
    }

    pub fn decode(b: &[u8]) -> Result<ChunkHeader, WireError> {
        if b.len() < CHUNK_HEADER_LEN {
            return Err(WireError::Short { len: b.len() });
        }
        let magic = u32_at(b, C_MAGIC);
        if magic != CHUNK_MAGIC {
            return Err(WireError::Magic(magic));
        }
        let v = u16_at(b, C_VERSION);
        if v != CHUNK_VERSION {
            return Err(WireError::Version(v));
        }
        let kind = match u16_at(b, C_KIND) {
            1 => ChunkKind::Steps,
            2 => ChunkKind::End,
            k => return Err(WireError::Kind(k)),
        };
        let end = match u32_at(b, C_END) {
            0 => ChunkEnd::Open,
            1 => ChunkEnd::Terminal,
            2 => ChunkEnd::Truncated,
            e => return Err(WireError::End(e)),
        };
        let h = ChunkHeader {
            kind,
            schema_hash: u64_at(b, C_SCHEMA),
            actor: u64_at(b, C_ACTOR),
            episode: u64_at(b, C_EPISODE),
            first_pos: u32_at(b, C_FIRST_POS),
            steps: u32_at(b, C_STEPS),
            capacity: u32_at(b, C_CAPACITY),
            end,
            seq: u64_at(b, C_SEQ),
            pid: u32_at(b, C_PID),
        };
        if h.steps > h.capacity {
            return Err(WireError::Steps { steps: h.steps, capacity: h.capacity });
        }
        Ok(h)
    }
}

/// FNV-1a (64-bit) of a schema's text form: chunks name their schema by it.
pub fn schema_hash(schema: &Schema) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in schema.to_string().bytes() {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x100_0000_01b3);
    }
    h
}

/// Column offsets of a chunk with room for `capacity` steps.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ChunkLayout {
    pub capacity: u32,
    pub strides: Vec<usize>,
    pub offsets: Vec<usize>,
    pub total_len: usize,
}

impl ChunkLayout {
    /// The layout, or None when it would not fit in memory (a hostile
    /// capacity).
    pub fn new(schema: &Schema, capacity: u32) -> Option<ChunkLayout> {
        let strides: Vec<usize> = schema.columns().iter().map(|f| f.stride()).collect();
        let mut offsets = Vec::with_capacity(strides.len());
        let mut off = CHUNK_HEADER_LEN;
        for &s in &strides {
            offsets.push(off);
            off = off.checked_add(s.checked_mul(capacity as usize)?)?.div_ceil(64).checked_mul(64)?;
        }
        Some(ChunkLayout { capacity, strides, offsets, total_len: off })
    }

    /// The `steps` steps of a received chunk, read in place.
    pub fn steps<'a>(&self, chunk: &'a [u8], steps: u32) -> Result<Steps<'a>, WireError> {
        if steps > self.capacity {
            return Err(WireError::Steps { steps, capacity: self.capacity });
        }
        if chunk.len() < self.total_len {
            return Err(WireError::Size { len: chunk.len(), capacity: self.capacity, need: self.total_len });
        }
        let n = steps as usize;
        let columns = self.offsets.iter().zip(&self.strides).map(|(&o, &s)| &chunk[o..o + n * s]).collect();
        Ok(Steps { len: n, columns })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::small_schema;

    #[test]
    fn header_round_trip_and_rejects() {
        let h = ChunkHeader { kind: ChunkKind::Steps, schema_hash: 9, actor: 3, episode: 4, first_pos: 5, steps: 6, capacity: 8, end: ChunkEnd::Terminal, seq: 11, pid: 77 };
        let mut b = vec![0u8; 64];
        h.encode(&mut b);
        assert_eq!(ChunkHeader::decode(&b).unwrap(), h);
        assert_eq!(ChunkHeader::decode(&b[..10]), Err(WireError::Short { len: 10 }));
        let mut bad = b.clone();
        bad[C_STEPS] = 9;
        assert!(matches!(ChunkHeader::decode(&bad), Err(WireError::Steps { .. })));
        bad = b.clone();
        bad[0] = 0;
        assert!(matches!(ChunkHeader::decode(&bad), Err(WireError::Magic(_))));
        bad = b.clone();
        bad[C_KIND] = 7;
        assert_eq!(ChunkHeader::decode(&bad), Err(WireError::Kind(7)));
    }

    #[test]
    fn layout_is_aligned() {
        let s = small_schema();
        let l = ChunkLayout::new(&s, 10).unwrap();
        assert!(ChunkLayout::new(&s, u32::MAX).is_some_and(|l| l.total_len > 0) || cfg!(target_pointer_width = "32"));
        assert!(l.offsets.iter().all(|o| o % 64 == 0));
        assert_eq!(l.offsets[0], 64);
        assert!(l.steps(&vec![0u8; l.total_len - 1], 1).is_err());
        let buf = vec![0u8; l.total_len];
        let st = l.steps(&buf, 3).unwrap();
        st.check(&s).unwrap();
        assert!(matches!(l.steps(&buf, 11), Err(WireError::Steps { .. })));
        assert_ne!(schema_hash(&s), schema_hash(&crate::Schema::parse("a:u8[1];action:f32[1]").unwrap()));
    }
}
