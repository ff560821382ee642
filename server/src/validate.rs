//! What ingest checks of an actor's chunk before any of it reaches the
//! ring or the archive, as one pure function of the chunk's bytes and the
//! experiment's schema: ingest calls it on every chunk, and the chunk fuzz
//! target (`raed_tests::fuzz::chunk`) calls the same function. What needs
//! the ingest thread's state (the open episodes, positions, duplicates)
//! and the ring's own checks (`RingWriter::append`) come after it.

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

/// Checks one chunk: its header, the schema hash (`hash`, the experiment's
/// [`raed_client::wire::schema_hash`]), the layout its capacity asks for,
/// the steps' sizes, that a steps chunk holds steps, and that every value
/// is finite.
pub fn validate<'p>(
    schema: &Schema,
    hash: u64,
    layouts: &mut Layouts,
    header: Result<ChunkHeader, WireError>,
    payload: &'p [u8],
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
    if let Err(e) = steps.check_finite(schema) {
        return Err(refuse("non-finite value", e.to_string(), true, true));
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
        )
        .unwrap_err();
        assert_eq!((r.kind, r.from_writer, r.in_episode), ("malformed header", false, false));
    }
}
