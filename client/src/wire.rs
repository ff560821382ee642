//! The step-chunk wire layout: what an actor writes into a loaned
//! shared-memory chunk and the daemon reads in place. A chunk holds up to
//! `capacity` consecutive steps of one episode of one actor, columnar: a
//! 64-byte header, then every schema column (flags last) at a 64-byte
//! aligned offset that depends only on the schema and the capacity. Nothing
//! is serialised: fields are written straight into their column.
//!
//! All multi-byte integers are little-endian.

use crate::schema::Schema;
use crate::steps::Steps;
use raed_core::le::{put_u32, put_u64, u16_at, u32_at, u64_at};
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
const C_POLICY: usize = C_PID + 4;
const _: () = assert!(C_POLICY + 4 <= CHUNK_HEADER_LEN);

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
    #[error("chunk of {len} bytes is not one of {capacity} steps ({need} bytes)")]
    Size { len: usize, capacity: u32, need: usize },
    #[error("unknown episode end code {0}")]
    End(u32),
    #[error("batch request: {0}")]
    Request(String),
    #[error("batch response of {len} bytes is shorter than its {RESPONSE_HEADER_LEN}-byte header")]
    ResponseShort { len: usize },
    #[error("bad batch-response magic {0:#010x}")]
    ResponseMagic(u32),
    #[error("unknown batch-response status {0}")]
    Status(u32),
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
    /// The params version the actor's policy acted with, low 32 bits
    /// (None: not given, as by writers before this field and actors with
    /// no learner's policy). On the wire, that plus one, wrapping; 0 for
    /// none, the bytes every earlier writer left zero.
    pub policy: Option<u32>,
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
        let policy = self.policy.map_or(0, |v| v.wrapping_add(1));
        b[C_POLICY..C_POLICY + 4].copy_from_slice(&policy.to_le_bytes());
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
            policy: u32_at(b, C_POLICY).checked_sub(1),
        };
        if h.steps > h.capacity {
            return Err(WireError::Steps { steps: h.steps, capacity: h.capacity });
        }
        Ok(h)
    }
}

/// The origin key of episode `episode` of the actor writer `actor`, as the
/// daemon records it in the episode's archive record
/// ([`crate::archive::EpisodeRecord::origin`]): a splitmix64 finaliser of
/// the pair, never 0 (0 means "no origin"). A daemon that resumes an
/// archive after a crash skips an episode whose origin the archive holds
/// (an actor sends again what it does not know to be archived).
pub fn episode_origin(actor: u64, episode: u64) -> u64 {
    let mut z = actor ^ episode.wrapping_add(0x9e37_79b9_7f4a_7c15).rotate_left(29);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    (z ^ (z >> 31)).max(1)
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
            off =
                off.checked_add(s.checked_mul(capacity as usize)?)?.div_ceil(64).checked_mul(64)?;
        }
        Some(ChunkLayout { capacity, strides, offsets, total_len: off })
    }

    /// The `steps` steps of a received chunk, read in place.
    pub fn steps<'a>(&self, chunk: &'a [u8], steps: u32) -> Result<Steps<'a>, WireError> {
        if steps > self.capacity {
            return Err(WireError::Steps { steps, capacity: self.capacity });
        }
        // Exactly: a longer one would have the gateway (or a shared-memory
        // loan) carry bytes nothing reads.
        if chunk.len() != self.total_len {
            return Err(WireError::Size {
                len: chunk.len(),
                capacity: self.capacity,
                need: self.total_len,
            });
        }
        let n = steps as usize;
        let columns =
            self.offsets.iter().zip(&self.strides).map(|(&o, &s)| &chunk[o..o + n * s]).collect();
        Ok(Steps { len: n, columns })
    }
}

/// The batch-response header: what the daemon writes in front of every
/// batch it answers a learner's request with (then `pad` bytes, so that
/// the batch starts 64-byte aligned, then the batch), or in front of the
/// reason it could not serve one.
pub(crate) const RESPONSE_MAGIC: u32 = u32::from_le_bytes(*b"RBAT");
pub const RESPONSE_HEADER_LEN: usize = 64;

// Response header fields, each after the previous.
const R_MAGIC: usize = 0;
const R_STATUS: usize = R_MAGIC + 4;
const R_INDEX: usize = R_STATUS + 4;
const R_OFFLINE: usize = R_INDEX + 8;
const R_ONLINE: usize = R_OFFLINE + 4;
const R_PAD: usize = R_ONLINE + 4;
const R_LEN: usize = R_PAD + 4;
const R_MSG_LEN: usize = R_LEN + 8;
const R_ENV_STEPS: usize = R_MSG_LEN + 4;
const _: () = assert!(R_ENV_STEPS + 8 <= RESPONSE_HEADER_LEN);

/// Why a batch request was answered the way it was. Learners act on the
/// code, never on the text that comes with it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize)]
#[non_exhaustive]
pub enum BatchStatus {
    /// A batch follows the header.
    Ok = 0,
    /// Anything else (the reason says what); the stream stays usable.
    Error = 1,
    /// The rate limiter held the request past `max_wait_ms`; ask again.
    RateLimited = 2,
    /// No complete online item yet; ask again.
    NoData = 3,
    /// The stream or its experiment is closed: no more batches will come.
    Closed = 4,
    /// The daemon could not take the request now (no response buffer);
    /// ask again.
    Busy = 5,
}

impl BatchStatus {
    pub fn from_code(code: u32) -> Option<BatchStatus> {
        Some(match code {
            0 => BatchStatus::Ok,
            1 => BatchStatus::Error,
            2 => BatchStatus::RateLimited,
            3 => BatchStatus::NoData,
            4 => BatchStatus::Closed,
            5 => BatchStatus::Busy,
            _ => return None,
        })
    }

    /// Whether asking again may get a batch.
    pub fn is_transient(self) -> bool {
        matches!(self, BatchStatus::RateLimited | BatchStatus::NoData | BatchStatus::Busy)
    }
}

/// A decoded batch-response header.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ResponseHeader {
    pub status: BatchStatus,
    /// The batch's index in its stream.
    pub index: u64,
    pub offline: u32,
    pub online: u32,
    /// Bytes between the header and the batch.
    pub pad: u32,
    /// Bytes of the batch.
    pub len: u64,
    /// Bytes of the reason that follows the header when status is not Ok.
    pub msg_len: u32,
    /// The experiment's environment steps when the batch was sampled.
    pub env_steps: u64,
}

impl ResponseHeader {
    /// The header of a response that carries `reason` instead of a batch.
    pub fn refusal(status: BatchStatus, reason: &str) -> ResponseHeader {
        ResponseHeader {
            status,
            index: 0,
            offline: 0,
            online: 0,
            pad: 0,
            len: 0,
            msg_len: reason.len() as u32,
            env_steps: 0,
        }
    }

    /// Writes the header into `b[..RESPONSE_HEADER_LEN]` (unused bytes zero).
    pub fn encode(&self, b: &mut [u8]) {
        let b = &mut b[..RESPONSE_HEADER_LEN];
        b.fill(0);
        put_u32(b, R_MAGIC, RESPONSE_MAGIC);
        put_u32(b, R_STATUS, self.status as u32);
        put_u64(b, R_INDEX, self.index);
        put_u32(b, R_OFFLINE, self.offline);
        put_u32(b, R_ONLINE, self.online);
        put_u32(b, R_PAD, self.pad);
        put_u64(b, R_LEN, self.len);
        put_u32(b, R_MSG_LEN, self.msg_len);
        put_u64(b, R_ENV_STEPS, self.env_steps);
    }

    pub fn decode(b: &[u8]) -> Result<ResponseHeader, WireError> {
        if b.len() < RESPONSE_HEADER_LEN {
            return Err(WireError::ResponseShort { len: b.len() });
        }
        let magic = u32_at(b, R_MAGIC);
        if magic != RESPONSE_MAGIC {
            return Err(WireError::ResponseMagic(magic));
        }
        let code = u32_at(b, R_STATUS);
        let status = BatchStatus::from_code(code).ok_or(WireError::Status(code))?;
        Ok(ResponseHeader {
            status,
            index: u64_at(b, R_INDEX),
            offline: u32_at(b, R_OFFLINE),
            online: u32_at(b, R_ONLINE),
            pad: u32_at(b, R_PAD),
            len: u64_at(b, R_LEN),
            msg_len: u32_at(b, R_MSG_LEN),
            env_steps: u64_at(b, R_ENV_STEPS),
        })
    }

    /// The reason that follows a refusal's header in `b`.
    pub fn reason(&self, b: &[u8]) -> String {
        b.get(RESPONSE_HEADER_LEN..RESPONSE_HEADER_LEN + self.msg_len as usize)
            .map(|m| String::from_utf8_lossy(m).into_owned())
            .unwrap_or_default()
    }
}

/// A batch request: what a learner sends for each batch. A plain request
/// is 8 zero bytes. A request that carries priority updates (made since
/// the learner's previous request, applied by the daemon right before it
/// plans this request's batch) is a 16-byte header, then `n` keys (i64),
/// `n` sources (i32) and `n` priorities (f32), each array after the
/// previous, little-endian.
pub(crate) const REQUEST_MAGIC: u32 = u32::from_le_bytes(*b"RPRI");
pub(crate) const REQUEST_HEADER_LEN: usize = 16;
/// Most priority updates one request carries.
pub(crate) const MAX_REQUEST_UPDATES: usize = 1 << 24;

// Request header fields, each after the previous.
const Q_MAGIC: usize = 0;
const Q_COUNT: usize = Q_MAGIC + 4;
const Q_RESERVED: usize = Q_COUNT + 4;
const _: () = assert!(Q_RESERVED + 8 == REQUEST_HEADER_LEN);

/// Priority updates by item, as a batch's `source` and `key` arrays name
/// items.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PriorityUpdates {
    pub sources: Vec<i32>,
    pub keys: Vec<i64>,
    pub priorities: Vec<f32>,
}

impl PriorityUpdates {
    pub fn len(&self) -> usize {
        self.keys.len()
    }
    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }
    pub fn clear(&mut self) {
        self.sources.clear();
        self.keys.clear();
        self.priorities.clear();
    }

    /// The request carrying these updates (a plain request when empty).
    pub fn encode_request(&self, out: &mut Vec<u8>) {
        out.clear();
        if self.is_empty() {
            out.extend_from_slice(&0u64.to_le_bytes());
            return;
        }
        let n = self.len();
        out.resize(REQUEST_HEADER_LEN, 0);
        put_u32(out, Q_MAGIC, REQUEST_MAGIC);
        put_u32(out, Q_COUNT, n as u32);
        out.reserve(n * 16);
        self.keys.iter().for_each(|k| out.extend_from_slice(&k.to_le_bytes()));
        self.sources.iter().for_each(|s| out.extend_from_slice(&s.to_le_bytes()));
        self.priorities.iter().for_each(|p| out.extend_from_slice(&p.to_le_bytes()));
    }

    /// The updates a request carries (none for a plain request).
    pub fn decode_request(b: &[u8]) -> Result<PriorityUpdates, WireError> {
        let bad = |what: String| WireError::Request(what);
        if b.len() == 8 && b.iter().all(|&x| x == 0) {
            return Ok(PriorityUpdates::default());
        }
        if b.len() < REQUEST_HEADER_LEN || u32_at(b, Q_MAGIC) != REQUEST_MAGIC {
            return Err(bad(format!(
                "a request of {} bytes is neither plain nor a priority update",
                b.len()
            )));
        }
        let n = u32_at(b, Q_COUNT) as usize;
        if n > MAX_REQUEST_UPDATES || b.len() != REQUEST_HEADER_LEN + 16 * n {
            return Err(bad(format!(
                "a request of {} bytes cannot hold {n} priority updates",
                b.len()
            )));
        }
        let (keys, rest) = b[REQUEST_HEADER_LEN..].split_at(8 * n);
        let (sources, prios) = rest.split_at(4 * n);
        Ok(PriorityUpdates {
            keys: keys
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().expect("8 bytes")))
                .collect(),
            sources: sources
                .chunks_exact(4)
                .map(|c| i32::from_le_bytes(c.try_into().expect("4 bytes")))
                .collect(),
            priorities: prios
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
                .collect(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use raed_core::testing::small_schema;

    #[test]
    fn header_round_trip_and_rejects() {
        let h = ChunkHeader {
            kind: ChunkKind::Steps,
            schema_hash: 9,
            actor: 3,
            episode: 4,
            first_pos: 5,
            steps: 6,
            capacity: 8,
            end: ChunkEnd::Terminal,
            seq: 11,
            pid: 77,
            policy: Some(0),
        };
        let mut b = vec![0u8; 64];
        h.encode(&mut b);
        assert_eq!(ChunkHeader::decode(&b).unwrap(), h);
        // Version 0 is given (a one on the wire); none is the zero earlier
        // writers left.
        assert_eq!(b[C_POLICY], 1);
        let none = ChunkHeader { policy: None, ..h };
        none.encode(&mut b);
        assert_eq!(&b[C_POLICY..], &[0; 4]);
        assert_eq!(ChunkHeader::decode(&b).unwrap(), none);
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
        assert!(
            ChunkLayout::new(&s, u32::MAX).is_some_and(|l| l.total_len > 0)
                || cfg!(target_pointer_width = "32")
        );
        assert!(l.offsets.iter().all(|o| o % 64 == 0));
        assert_eq!(l.offsets[0], 64);
        assert!(l.steps(&vec![0u8; l.total_len - 1], 1).is_err());
        assert!(l.steps(&vec![0u8; l.total_len + 1], 1).is_err());
        let buf = vec![0u8; l.total_len];
        let st = l.steps(&buf, 3).unwrap();
        st.check(&s).unwrap();
        assert!(matches!(l.steps(&buf, 11), Err(WireError::Steps { .. })));
        assert_ne!(
            schema_hash(&s),
            schema_hash(&crate::schema::Schema::parse("a:u8[1];action:f32[1]").unwrap())
        );
    }

    #[test]
    fn response_headers_round_trip_and_refuse_garbage() {
        use super::{BatchStatus, ResponseHeader, WireError, RESPONSE_HEADER_LEN};
        let h = ResponseHeader {
            status: BatchStatus::Ok,
            index: 7,
            offline: 3,
            online: 5,
            pad: 16,
            len: 1 << 33,
            msg_len: 0,
            env_steps: 99,
        };
        let mut b = [0xffu8; RESPONSE_HEADER_LEN];
        h.encode(&mut b);
        assert_eq!(ResponseHeader::decode(&b), Ok(h));
        // The layout docs/FORMAT.md documents ("Batch responses").
        let u32_at = |o: usize| u32::from_le_bytes(b[o..o + 4].try_into().unwrap());
        let u64_at = |o: usize| u64::from_le_bytes(b[o..o + 8].try_into().unwrap());
        assert_eq!(&b[0..4], b"RBAT");
        assert_eq!(
            (
                u32_at(4),
                u64_at(8),
                u32_at(16),
                u32_at(20),
                u32_at(24),
                u64_at(28),
                u32_at(36),
                u64_at(40)
            ),
            (0, 7, 3, 5, 16, 1 << 33, 0, 99)
        );
        assert!(b[48..].iter().all(|&x| x == 0));
        let r = ResponseHeader::refusal(BatchStatus::Closed, "gone");
        r.encode(&mut b);
        assert_eq!(ResponseHeader::decode(&b).unwrap().status, BatchStatus::Closed);
        assert!(BatchStatus::RateLimited.is_transient() && !BatchStatus::Closed.is_transient());
        b[4] = 77;
        assert_eq!(ResponseHeader::decode(&b), Err(WireError::Status(77)));
        b[0] ^= 1;
        assert!(matches!(ResponseHeader::decode(&b), Err(WireError::ResponseMagic(_))));
        assert!(matches!(
            ResponseHeader::decode(&b[..10]),
            Err(WireError::ResponseShort { len: 10 })
        ));
    }

    #[test]
    fn requests_round_trip_and_refuse_garbage() {
        let mut b = Vec::new();
        let none = PriorityUpdates::default();
        none.encode_request(&mut b);
        assert_eq!(b, [0u8; 8]);
        assert_eq!(PriorityUpdates::decode_request(&b).unwrap(), none);
        let u = PriorityUpdates {
            sources: vec![0, 3],
            keys: vec![-1, 1 << 40],
            priorities: vec![0.5, f32::NAN],
        };
        u.encode_request(&mut b);
        assert_eq!(b.len(), REQUEST_HEADER_LEN + 32);
        assert_eq!(&b[0..4], b"RPRI");
        let d = PriorityUpdates::decode_request(&b).unwrap();
        assert_eq!(
            (d.sources.clone(), d.keys.clone(), d.priorities[0]),
            (u.sources.clone(), u.keys.clone(), 0.5)
        );
        assert!(d.priorities[1].is_nan());
        assert!(PriorityUpdates::decode_request(&b[..b.len() - 1]).is_err());
        assert!(PriorityUpdates::decode_request(&[1u8; 8]).is_err());
        b[4] = 0xff;
        assert!(PriorityUpdates::decode_request(&b).is_err());
    }
}
