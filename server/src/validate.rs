//! What ingest checks of an actor's chunk before any of it reaches the
//! ring or the archive, as one pure function of the chunk's bytes and the
//! experiment's schema: ingest calls it on every chunk, and the chunk fuzz
//! target (`raed_tests::fuzz::chunk`) calls the same function. What needs
//! the ingest thread's state (the open episodes, positions, duplicates)
//! and the ring's own checks (`RingWriter::append`) come after it.
//!
//! The chunk lies in shared memory its writer can still write. So every
//! column whose values are checked (the flags, and every f32 and f64
//! column) is first copied into the daemon's own memory ([`Stable`]), and
//! the checks, the ring and the archive all read that copy: what was
//! checked is what is served and archived. The other columns (bytes and
//! integers: images, discrete actions) have no invalid values; they are
//! read from the chunk, once into the ring and once into the episode's
//! staging, so a writer that overwrites a sent chunk changes only its own
//! data, never its validity. For an image task that copies a few bytes per
//! step; for a state task, the whole chunk (a few hundred bytes per step).

use raed_client::schema::Schema;
use raed_client::steps::Steps;
use raed_client::wire::{ChunkEnd, ChunkHeader, ChunkKind, ChunkLayout, WireError};
use std::collections::HashMap;

/// A chunk that passed: an episode's end marker, or a run of steps.
#[derive(Debug)]
pub enum Valid<'p> {
    /// Ends episode `header.episode` (terminal or truncated).
    End { header: ChunkHeader, terminal: bool },
    /// At least one step, of the right sizes, every value finite where the
    /// schema asks for it.
    Steps { header: ChunkHeader, steps: Steps<'p> },
}

impl Valid<'_> {
    pub fn header(&self) -> &ChunkHeader {
        match self {
            Valid::End { header, .. } | Valid::Steps { header, .. } => header,
        }
    }
}

/// Why a chunk was refused, for the sender and the daemon's counters.
#[derive(Debug, Clone, PartialEq)]
pub struct Refusal {
    /// The sender and its sequence number (0 when the header did not
    /// decode).
    pub actor: u64,
    pub seq: u64,
    /// The episode the chunk belongs to (0 when the header did not decode).
    pub episode: u64,
    /// The counter it goes to (`malformed header`, `wrong schema`, `wrong
    /// sizes`, `non-finite value`).
    pub kind: &'static str,
    pub reason: String,
    /// The header decoded and names this experiment's schema: the chunk
    /// counts as the actor's latest, alive.
    pub from_writer: bool,
    /// Refused in the middle of an episode, which ends there, truncated.
    pub in_episode: bool,
}

/// The column layouts of the chunk capacities seen so far (a capacity
/// comes from a header: at most [`Layouts::KEPT`] are kept).
#[derive(Debug, Default)]
pub struct Layouts(HashMap<u32, Option<ChunkLayout>>);

impl Layouts {
    pub const KEPT: usize = 16;

    fn get(&mut self, schema: &Schema, capacity: u32) -> Option<ChunkLayout> {
        if self.0.len() > Self::KEPT && !self.0.contains_key(&capacity) {
            self.0.clear();
        }
        self.0.entry(capacity).or_insert_with(|| ChunkLayout::new(schema, capacity)).clone()
    }
}

/// The daemon's own copies of a chunk's checked columns (see the module's
/// documentation), reused from chunk to chunk.
#[derive(Debug, Default)]
pub struct Stable(Vec<Vec<u8>>);

impl Stable {
    /// `steps` with its checked columns (flags, f32, f64) read from copies
    /// made now; the other columns still borrow the chunk.
    fn copy<'p>(&'p mut self, schema: &Schema, steps: Steps<'p>) -> Steps<'p> {
        use raed_client::schema::DType;
        let fields = schema.columns();
        let checked =
            |c: usize| c + 1 == fields.len() || matches!(fields[c].dtype, DType::F32 | DType::F64);
        self.0.resize(fields.len(), Vec::new());
        for (c, col) in steps.columns.iter().enumerate() {
            if checked(c) {
                self.0[c].clear();
                self.0[c].extend_from_slice(col);
            }
        }
        let columns = steps
            .columns
            .into_iter()
            .enumerate()
            .map(|(c, col)| if checked(c) { self.0[c].as_slice() } else { col })
            .collect();
        Steps { len: steps.len, columns }
    }
}

/// Checks one chunk: its header, the schema hash (`hash`, the experiment's
/// [`raed_client::wire::schema_hash`]), the layout its capacity asks for,
/// the steps' sizes, that a steps chunk holds steps, and that every value
/// is as [`Steps::check_values`] demands, on the copies in `stable` that
/// the returned steps read.
pub fn validate<'p>(
    schema: &Schema,
    hash: u64,
    layouts: &mut Layouts,
    header: Result<ChunkHeader, WireError>,
    payload: &'p [u8],
    stable: &'p mut Stable,
) -> Result<Valid<'p>, Refusal> {
    let h = header.map_err(|e| Refusal {
        actor: 0,
        seq: 0,
        episode: 0,
        kind: "malformed header",
        reason: e.to_string(),
        from_writer: false,
        in_episode: false,
    })?;
    let refuse = |kind, reason, from_writer, in_episode| Refusal {
        actor: h.actor,
        seq: h.seq,
        episode: h.episode,
        kind,
        reason,
        from_writer,
        in_episode,
    };
    if h.schema_hash != hash {
        let why = format!("schema hash {:#018x}, the experiment's is {hash:#018x}", h.schema_hash);
        return Err(refuse("wrong schema", why, false, false));
    }
    let Some(layout) = layouts.get(schema, h.capacity) else {
        let why = format!("capacity {} is too large", h.capacity);
        return Err(refuse("wrong sizes", why, true, false));
    };
    if h.kind == ChunkKind::End {
        if h.end == ChunkEnd::Open {
            let why = "an end marker that ends nothing".to_string();
            return Err(refuse("malformed header", why, true, false));
        }
        return Ok(Valid::End { terminal: h.end == ChunkEnd::Terminal, header: h });
    }
    let steps = match layout.steps(payload, h.steps) {
        Ok(s) => s,
        Err(e) => return Err(refuse("wrong sizes", e.to_string(), true, true)),
    };
    if steps.len == 0 {
        let why = "a steps chunk with no steps".to_string();
        return Err(refuse("wrong sizes", why, true, true));
    }
    let steps = stable.copy(schema, steps);
    if let Err(e) = steps.check_values(schema) {
        let kind = match e {
            raed_client::steps::StepsError::OutOfRange { .. } => "value out of range",
            _ => "non-finite value",
        };
        return Err(refuse(kind, e.to_string(), true, true));
    }
    Ok(Valid::Steps { header: h, steps })
}

#[cfg(test)]
mod tests {
    use super::*;
    use raed_client::testing::small_schema;
    use raed_client::wire::{schema_hash, CHUNK_HEADER_LEN};

    #[test]
    fn bad_headers_and_schemas_are_refused_with_their_kind() {
        let schema = small_schema();
        let mut layouts = Layouts::default();
        let junk = vec![7u8; CHUNK_HEADER_LEN];
        let r = validate(
            &schema,
            schema_hash(&schema),
            &mut layouts,
            ChunkHeader::decode(&junk),
            &junk,
            &mut Stable::default(),
        )
        .unwrap_err();
        assert_eq!((r.kind, r.from_writer, r.in_episode), ("malformed header", false, false));
    }
}
