//! Byte layout of the archive files: column headers, the index header and
//! index records. docs/FORMAT.md describes the same bytes for people; every
//! offset here is built from the previous field. All multi-byte integers are
//! little-endian.

use crate::le::{put_u32, put_u64, u32_at, u64_at};
use crate::schema::{DType, Field, MAX_RANK};

/// Version of the archive format this code writes and reads.
pub const FORMAT_VERSION: u32 = 1;
/// Name of the format, as stored in `meta.json`.
pub(crate) const FORMAT_NAME: &str = "raed-archive";

/// Length of every file header; column data starts here, 64-byte aligned.
pub const HEADER_LEN: usize = 64;
/// Length of one index record.
pub const RECORD_LEN: usize = 64;

pub(crate) const COLUMN_MAGIC: [u8; 8] = *b"RAEDCOL\0";
pub(crate) const INDEX_MAGIC: [u8; 8] = *b"RAEDIDX\0";
pub(crate) const SUMS_MAGIC: [u8; 8] = *b"RAEDSUM\0";

// Column header.
pub(crate) const COL_MAGIC: usize = 0;
pub(crate) const COL_VERSION: usize = COL_MAGIC + 8;
pub(crate) const COL_DTYPE: usize = COL_VERSION + 4;
pub(crate) const COL_STRIDE: usize = COL_DTYPE + 4;
pub(crate) const COL_RANK: usize = COL_STRIDE + 8;
pub(crate) const COL_SHAPE: usize = COL_RANK + 4;
pub(crate) const COL_TAG: usize = COL_SHAPE + 4 * MAX_RANK;
pub(crate) const COL_CRC: usize = COL_TAG + 8;
const _: () = assert!(COL_CRC + 4 == HEADER_LEN);

// Index header; the checksum file (`sums.bin`) has the same header with
// its own magic and record length (4 bytes per column).
pub(crate) const IDX_MAGIC: usize = 0;
pub(crate) const IDX_VERSION: usize = IDX_MAGIC + 8;
pub(crate) const IDX_RECORD_LEN: usize = IDX_VERSION + 4;
pub(crate) const IDX_TAG: usize = IDX_RECORD_LEN + 4;
pub(crate) const IDX_RESERVED: usize = IDX_TAG + 8;
pub(crate) const IDX_CRC: usize = HEADER_LEN - 4;
const _: () = assert!(IDX_RESERVED <= IDX_CRC);

// Index record.
pub(crate) const REC_FIRST_STEP: usize = 0;
pub(crate) const REC_LENGTH: usize = REC_FIRST_STEP + 8;
pub(crate) const REC_POSITION: usize = REC_LENGTH + 8;
pub(crate) const REC_RETURN: usize = REC_POSITION + 8;
pub(crate) const REC_COMMIT_US: usize = REC_RETURN + 8;
pub(crate) const REC_ACTOR: usize = REC_COMMIT_US + 8;
pub(crate) const REC_END: usize = REC_ACTOR + 4;
pub(crate) const REC_DATA_CRC: usize = REC_END + 4;
pub(crate) const REC_ORIGIN: usize = REC_DATA_CRC + 4;
pub(crate) const REC_CRC: usize = RECORD_LEN - 4;
const _: () = assert!(REC_ORIGIN + 8 <= REC_CRC);

/// How an episode ended, as stored in a record's `end` word.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EpisodeEnd {
    /// The last step is a terminal state: nothing is bootstrapped from it.
    Terminal,
    /// The episode was cut (time limit, actor gone): its last observation is
    /// bootstrapped from.
    Truncated,
}

impl EpisodeEnd {
    pub fn code(self) -> u32 {
        match self {
            EpisodeEnd::Terminal => 1,
            EpisodeEnd::Truncated => 2,
        }
    }
    pub fn from_code(c: u32) -> Option<EpisodeEnd> {
        match c {
            1 => Some(EpisodeEnd::Terminal),
            2 => Some(EpisodeEnd::Truncated),
            _ => None,
        }
    }
}

/// Checksum of a header or record: CRC-32C of every byte before its last four.
pub(crate) fn block_crc(block: &[u8]) -> u32 {
    crc32c::crc32c(&block[..block.len() - 4])
}

/// Decoded column header.
#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) struct ColumnHeader {
    pub version: u32,
    pub dtype: DType,
    pub stride: u64,
    pub shape: Vec<usize>,
    pub tag: u64,
}

impl ColumnHeader {
    pub(crate) fn for_field(f: &Field, tag: u64) -> ColumnHeader {
        ColumnHeader {
            version: FORMAT_VERSION,
            dtype: f.dtype,
            stride: f.stride() as u64,
            shape: f.shape.clone(),
            tag,
        }
    }

    pub(crate) fn encode(&self) -> [u8; HEADER_LEN] {
        let mut b = [0u8; HEADER_LEN];
        b[COL_MAGIC..COL_MAGIC + 8].copy_from_slice(&COLUMN_MAGIC);
        put_u32(&mut b, COL_VERSION, self.version);
        put_u32(&mut b, COL_DTYPE, self.dtype.code());
        put_u64(&mut b, COL_STRIDE, self.stride);
        put_u32(&mut b, COL_RANK, self.shape.len() as u32);
        for (i, d) in self.shape.iter().enumerate() {
            put_u32(&mut b, COL_SHAPE + 4 * i, *d as u32);
        }
        put_u64(&mut b, COL_TAG, self.tag);
        let crc = block_crc(&b);
        put_u32(&mut b, COL_CRC, crc);
        b
    }

    /// Decodes a header; the error says what is wrong and at which offset
    /// within the header.
    pub(crate) fn decode(b: &[u8]) -> Result<ColumnHeader, (usize, String)> {
        if b.len() < HEADER_LEN {
            return Err((
                b.len(),
                format!("file is {} bytes, shorter than its {HEADER_LEN}-byte header", b.len()),
            ));
        }
        let b = &b[..HEADER_LEN];
        if b[COL_MAGIC..COL_MAGIC + 8] != COLUMN_MAGIC {
            return Err((COL_MAGIC, "bad magic: not a raed column file".into()));
        }
        let crc = u32_at(b, COL_CRC);
        if crc != block_crc(b) {
            return Err((
                COL_CRC,
                format!(
                    "header checksum {crc:#010x} does not match its bytes ({:#010x})",
                    block_crc(b)
                ),
            ));
        }
        let version = u32_at(b, COL_VERSION);
        if version != FORMAT_VERSION {
            return Err((
                COL_VERSION,
                format!("format version {version}; this build reads version {FORMAT_VERSION}"),
            ));
        }
        let code = u32_at(b, COL_DTYPE);
        let dtype =
            DType::from_code(code).ok_or((COL_DTYPE, format!("unknown dtype code {code}")))?;
        let rank = u32_at(b, COL_RANK) as usize;
        if rank > MAX_RANK {
            return Err((COL_RANK, format!("rank {rank} exceeds {MAX_RANK}")));
        }
        let shape = (0..rank).map(|i| u32_at(b, COL_SHAPE + 4 * i) as usize).collect();
        Ok(ColumnHeader {
            version,
            dtype,
            stride: u64_at(b, COL_STRIDE),
            shape,
            tag: u64_at(b, COL_TAG),
        })
    }
}

/// Encodes the header of the index (`INDEX_MAGIC`, `RECORD_LEN`) or of the
/// checksum file (`SUMS_MAGIC`, 4 bytes per column).
pub(crate) fn encode_table_header(magic: [u8; 8], record_len: u32, tag: u64) -> [u8; HEADER_LEN] {
    let mut b = [0u8; HEADER_LEN];
    b[IDX_MAGIC..IDX_MAGIC + 8].copy_from_slice(&magic);
    put_u32(&mut b, IDX_VERSION, FORMAT_VERSION);
    put_u32(&mut b, IDX_RECORD_LEN, record_len);
    put_u64(&mut b, IDX_TAG, tag);
    let crc = block_crc(&b);
    put_u32(&mut b, IDX_CRC, crc);
    b
}

/// Decodes an index or checksum-file header, returning the archive tag.
pub(crate) fn decode_table_header(
    b: &[u8],
    magic: [u8; 8],
    record_len: u32,
) -> Result<u64, (usize, String)> {
    let kind = if magic == INDEX_MAGIC { "index" } else { "checksum" };
    if b.len() < HEADER_LEN {
        return Err((
            b.len(),
            format!("file is {} bytes, shorter than its {HEADER_LEN}-byte header", b.len()),
        ));
    }
    let b = &b[..HEADER_LEN];
    if b[IDX_MAGIC..IDX_MAGIC + 8] != magic {
        return Err((IDX_MAGIC, format!("bad magic: not a raed {kind} file")));
    }
    let crc = u32_at(b, IDX_CRC);
    if crc != block_crc(b) {
        return Err((
            IDX_CRC,
            format!(
                "header checksum {crc:#010x} does not match its bytes ({:#010x})",
                block_crc(b)
            ),
        ));
    }
    let version = u32_at(b, IDX_VERSION);
    if version != FORMAT_VERSION {
        return Err((
            IDX_VERSION,
            format!("format version {version}; this build reads version {FORMAT_VERSION}"),
        ));
    }
    let rl = u32_at(b, IDX_RECORD_LEN);
    if rl != record_len {
        return Err((IDX_RECORD_LEN, format!("record length {rl}, expected {record_len}")));
    }
    Ok(u64_at(b, IDX_TAG))
}

/// One committed episode, as an index record holds it.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct EpisodeRecord {
    /// Index of the episode's first step in every column.
    pub first_step: u64,
    /// Steps in the episode, the final observation included (>= 1).
    pub length: u64,
    /// Order of the episode in the experiment (0, 1, 2, ...).
    pub position: u64,
    /// Undiscounted sum of the rewards of the episode (first reward
    /// component where the reward is a vector).
    pub episode_return: f64,
    /// Unix time of the commit, in microseconds.
    pub commit_us: u64,
    /// Which actor produced the episode.
    pub actor: u32,
    pub end: EpisodeEnd,
    /// CRC-32C of the episode's entry in `sums.bin` (its per-column
    /// checksums), which ties that entry to this record.
    pub data_crc: u32,
    /// The episode's origin: a key its writer gave it (raed's daemon: a
    /// hash of the actor writer's id and episode number), by which a
    /// daemon resuming the archive after a crash recognises an episode an
    /// actor sends again. 0: none given (archives written before the key
    /// existed read it as 0).
    pub origin: u64,
}

impl EpisodeRecord {
    pub fn encode(&self, tag: u64) -> [u8; RECORD_LEN] {
        let mut b = [0u8; RECORD_LEN];
        put_u64(&mut b, REC_FIRST_STEP, self.first_step);
        put_u64(&mut b, REC_LENGTH, self.length);
        put_u64(&mut b, REC_POSITION, self.position);
        b[REC_RETURN..REC_RETURN + 8].copy_from_slice(&self.episode_return.to_le_bytes());
        put_u64(&mut b, REC_COMMIT_US, self.commit_us);
        put_u32(&mut b, REC_ACTOR, self.actor);
        put_u32(&mut b, REC_END, self.end.code());
        put_u32(&mut b, REC_DATA_CRC, self.data_crc);
        put_u64(&mut b, REC_ORIGIN, self.origin);
        let crc = record_crc(&b, tag);
        put_u32(&mut b, REC_CRC, crc);
        b
    }

    /// Decodes a record, checking its checksum (which covers the archive
    /// tag, so a record of another archive never passes).
    pub fn decode(b: &[u8], tag: u64) -> Result<EpisodeRecord, (usize, String)> {
        if b.len() < RECORD_LEN {
            return Err((b.len(), format!("record is {} bytes, expected {RECORD_LEN}", b.len())));
        }
        let b = &b[..RECORD_LEN];
        let crc = u32_at(b, REC_CRC);
        let want = record_crc(b, tag);
        if crc != want {
            return Err((
                REC_CRC,
                format!("record checksum {crc:#010x} does not match its bytes ({want:#010x})"),
            ));
        }
        let code = u32_at(b, REC_END);
        let end =
            EpisodeEnd::from_code(code).ok_or((REC_END, format!("unknown episode end {code}")))?;
        let mut r = [0u8; 8];
        r.copy_from_slice(&b[REC_RETURN..REC_RETURN + 8]);
        Ok(EpisodeRecord {
            first_step: u64_at(b, REC_FIRST_STEP),
            length: u64_at(b, REC_LENGTH),
            position: u64_at(b, REC_POSITION),
            episode_return: f64::from_le_bytes(r),
            commit_us: u64_at(b, REC_COMMIT_US),
            actor: u32_at(b, REC_ACTOR),
            end,
            data_crc: u32_at(b, REC_DATA_CRC),
            origin: u64_at(b, REC_ORIGIN),
        })
    }
}

/// A record's checksum: CRC-32C of the archive tag's 8 bytes followed by the
/// record's first 60 bytes.
fn record_crc(b: &[u8], tag: u64) -> u32 {
    let c = crc32c::crc32c(&tag.to_le_bytes());
    crc32c::crc32c_append(c, &b[..REC_CRC])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn column_header_round_trip_and_damage() {
        let f = Field::new("camera", DType::U8, &[84, 84, 3]);
        let h = ColumnHeader::for_field(&f, 0xdead_beef);
        let mut b = h.encode();
        assert_eq!(ColumnHeader::decode(&b).unwrap(), h);
        b[COL_STRIDE] ^= 1;
        assert_eq!(ColumnHeader::decode(&b).unwrap_err().0, COL_CRC);
        b[0] = b'X';
        assert_eq!(ColumnHeader::decode(&b).unwrap_err().0, COL_MAGIC);
        assert_eq!(ColumnHeader::decode(&b[..10]).unwrap_err().0, 10);
    }

    #[test]
    fn record_round_trip_and_tag() {
        let r = EpisodeRecord {
            first_step: 10,
            length: 5,
            position: 2,
            episode_return: -1.5,
            commit_us: 7,
            actor: 3,
            end: EpisodeEnd::Truncated,
            data_crc: 99,
            origin: 0x0123_4567_89ab_cdef,
        };
        let b = r.encode(1);
        assert_eq!(EpisodeRecord::decode(&b, 1).unwrap(), r);
        assert_eq!(b[REC_ORIGIN..REC_ORIGIN + 8], r.origin.to_le_bytes());
        assert_eq!(EpisodeRecord::decode(&b, 2).unwrap_err().0, REC_CRC);
        assert_eq!(
            decode_table_header(
                &encode_table_header(INDEX_MAGIC, RECORD_LEN as u32, 5),
                INDEX_MAGIC,
                RECORD_LEN as u32
            )
            .unwrap(),
            5
        );
        assert!(
            decode_table_header(&encode_table_header(SUMS_MAGIC, 8, 5), INDEX_MAGIC, 8).is_err()
        );
    }
}
