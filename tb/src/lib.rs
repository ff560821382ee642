//! TensorBoard event files: scalars and histograms, as the `tensorboard`
//! package (and W&B and Aim, which import its files) reads them.
//!
//! An event file is a sequence of TFRecords (a little-endian u64 length, the
//! masked CRC32C of those 8 bytes, the payload, the masked CRC32C of the
//! payload), each payload one `tensorflow.Event` protobuf message. The
//! messages are TensorFlow's own (`event.proto`, `summary.proto`,
//! `histogram.proto`), the fields raed writes declared here for `prost`'s
//! derive with the tags and types of the `.proto` files, so no protobuf
//! compiler runs at build time. The first record says the file's version
//! (`brain.Event:2`), as TensorFlow's writers do.

use prost::Message;
use std::fs::File;
use std::io::{self, BufWriter, Read, Write};
use std::os::unix::fs::{DirBuilderExt, OpenOptionsExt};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{SystemTime, UNIX_EPOCH};

/// `tensorflow.Event` (event.proto): the fields raed writes.
#[derive(Clone, PartialEq, Message)]
struct Event {
    #[prost(double, tag = "1")]
    wall_time: f64,
    #[prost(int64, tag = "2")]
    step: i64,
    #[prost(oneof = "What", tags = "3, 5")]
    what: Option<What>,
}

/// `Event.what` (the two of its cases raed writes).
#[derive(Clone, PartialEq, prost::Oneof)]
enum What {
    #[prost(string, tag = "3")]
    FileVersion(String),
    #[prost(message, tag = "5")]
    Summary(Summary),
}

/// `tensorflow.Summary` (summary.proto).
#[derive(Clone, PartialEq, Message)]
struct Summary {
    #[prost(message, repeated, tag = "1")]
    value: Vec<Value>,
}

/// `tensorflow.Summary.Value`: a tag and one of its value kinds.
#[derive(Clone, PartialEq, Message)]
struct Value {
    #[prost(string, tag = "1")]
    tag: String,
    #[prost(oneof = "Kind", tags = "2, 5")]
    kind: Option<Kind>,
}

#[derive(Clone, PartialEq, prost::Oneof)]
enum Kind {
    #[prost(float, tag = "2")]
    SimpleValue(f32),
    #[prost(message, tag = "5")]
    Histo(HistogramProto),
}

/// `tensorflow.HistogramProto` (histogram.proto): bucket `i` counts the
/// values in `[bucket_limit[i-1], bucket_limit[i])`.
#[derive(Clone, PartialEq, Message)]
struct HistogramProto {
    #[prost(double, tag = "1")]
    min: f64,
    #[prost(double, tag = "2")]
    max: f64,
    #[prost(double, tag = "3")]
    num: f64,
    #[prost(double, tag = "4")]
    sum: f64,
    #[prost(double, tag = "5")]
    sum_squares: f64,
    #[prost(double, repeated, tag = "6")]
    bucket_limit: Vec<f64>,
    #[prost(double, repeated, tag = "7")]
    bucket: Vec<f64>,
}

/// The version string TensorFlow's writers put first in every file.
pub const FILE_VERSION: &str = "brain.Event:2";

/// CRC32C masked as TFRecord frames it: rotated right by 15, plus a constant.
fn masked_crc(bytes: &[u8]) -> u32 {
    let c = crc32c::crc32c(bytes);
    (c.rotate_right(15)).wrapping_add(0xa282_ead8)
}

/// Frames one payload as a TFRecord.
fn record(payload: &[u8], out: &mut Vec<u8>) {
    let len = (payload.len() as u64).to_le_bytes();
    out.extend_from_slice(&len);
    out.extend_from_slice(&masked_crc(&len).to_le_bytes());
    out.extend_from_slice(payload);
    out.extend_from_slice(&masked_crc(payload).to_le_bytes());
}

fn now() -> f64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64())
}

/// Makes `dir` and any missing parent owner-only (0700; folders that exist
/// keep their mode): event files name experiments and hold their figures,
/// which a data root keeps from other users. The files are 0600.
pub fn create_private_dir(dir: &Path) -> io::Result<()> {
    std::fs::DirBuilder::new().recursive(true).mode(0o700).create(dir)
}

/// Files made by this process so far: the last part of their names, so two
/// writers in one directory within a second never share a file.
static FILES: AtomicU64 = AtomicU64::new(0);

/// One event file, appended to. Every write is framed whole in memory and
/// handed to the file in one call; `flush` makes it visible to readers.
pub struct EventWriter {
    out: BufWriter<File>,
    path: PathBuf,
    buf: Vec<u8>,
}

impl EventWriter {
    /// A new event file in `dir` (made if missing), named as TensorFlow
    /// names its own (`events.out.tfevents.<seconds>.<host>.<pid>.<n>`), so
    /// that `tensorboard --logdir` above it shows `dir` as one run.
    pub fn create(dir: &Path) -> io::Result<EventWriter> {
        create_private_dir(dir)?;
        let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
            .map(|h| h.trim().replace(['/', '.'], "_"))
            .unwrap_or_else(|_| "localhost".into());
        let name = format!(
            "events.out.tfevents.{}.{host}.{}.{}",
            now() as u64,
            std::process::id(),
            FILES.fetch_add(1, Ordering::Relaxed)
        );
        let path = dir.join(name);
        let file =
            std::fs::OpenOptions::new().create_new(true).append(true).mode(0o600).open(&path)?;
        let mut w = EventWriter { out: BufWriter::new(file), path, buf: Vec::new() };
        w.write(Event {
            wall_time: now(),
            step: 0,
            what: Some(What::FileVersion(FILE_VERSION.into())),
        })?;
        w.flush()?;
        Ok(w)
    }

    /// The file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn write(&mut self, e: Event) -> io::Result<()> {
        self.buf.clear();
        record(&e.encode_to_vec(), &mut self.buf);
        self.out.write_all(&self.buf)
    }

    fn summary(&mut self, step: i64, value: Vec<Value>) -> io::Result<()> {
        if value.is_empty() {
            return Ok(());
        }
        self.write(Event { wall_time: now(), step, what: Some(What::Summary(Summary { value })) })
    }

    /// Scalars at one step, one event holding them all.
    pub fn scalars(&mut self, step: i64, values: &[(&str, f64)]) -> io::Result<()> {
        let value = values
            .iter()
            .map(|(tag, v)| Value {
                tag: (*tag).to_string(),
                kind: Some(Kind::SimpleValue(*v as f32)),
            })
            .collect();
        self.summary(step, value)
    }

    /// One scalar.
    pub fn scalar(&mut self, tag: &str, step: i64, value: f64) -> io::Result<()> {
        self.scalars(step, &[(tag, value)])
    }

    /// A histogram; an empty one is not written.
    pub fn histogram(&mut self, tag: &str, step: i64, h: &Histogram) -> io::Result<()> {
        if h.num == 0 {
            return Ok(());
        }
        let kind = Kind::Histo(h.proto());
        self.summary(step, vec![Value { tag: tag.to_string(), kind: Some(kind) }])
    }

    /// Hands what was written to the file.
    pub fn flush(&mut self) -> io::Result<()> {
        self.out.flush()
    }
}

impl Drop for EventWriter {
    fn drop(&mut self) {
        let _ = self.out.flush();
    }
}

/// The bucket limits of TensorFlow's default histogram: ±1e-12 growing by
/// 1.1 up to 1e20, ±f64::MAX at the ends, and 0.
fn default_limits() -> &'static [f64] {
    static LIMITS: std::sync::OnceLock<Vec<f64>> = std::sync::OnceLock::new();
    LIMITS.get_or_init(|| {
        let mut pos = Vec::new();
        let mut v = 1e-12;
        while v < 1e20 {
            pos.push(v);
            v *= 1.1;
        }
        pos.push(f64::MAX);
        let mut all: Vec<f64> = pos.iter().rev().map(|x| -x).collect();
        all.push(0.0);
        all.extend_from_slice(&pos);
        all
    })
}

/// Values counted into TensorFlow's default buckets, with their exact
/// min, max, count, sum and sum of squares. Non-finite values are not
/// counted.
#[derive(Clone, Debug)]
pub struct Histogram {
    counts: Vec<u64>,
    num: u64,
    min: f64,
    max: f64,
    sum: f64,
    sum_squares: f64,
}

impl Default for Histogram {
    fn default() -> Histogram {
        Histogram {
            counts: vec![0; default_limits().len()],
            num: 0,
            min: f64::INFINITY,
            max: f64::NEG_INFINITY,
            sum: 0.0,
            sum_squares: 0.0,
        }
    }
}

impl Histogram {
    /// Counts one value.
    pub fn add(&mut self, x: f64) {
        // The first bucket whose limit is above x (TensorFlow's upper_bound).
        self.add_n(x, 1)
    }

    /// Counts a value `n` times (a histogram kept elsewhere in buckets,
    /// each given by a value that stands for it).
    pub fn add_n(&mut self, x: f64, n: u64) {
        if !x.is_finite() || n == 0 {
            return;
        }
        let i = default_limits().partition_point(|&l| l <= x);
        let last = self.counts.len() - 1;
        self.counts[i.min(last)] += n;
        self.num += n;
        self.min = self.min.min(x);
        self.max = self.max.max(x);
        self.sum += x * n as f64;
        self.sum_squares += x * x * n as f64;
    }

    /// Values counted.
    pub fn len(&self) -> u64 {
        self.num
    }

    pub fn is_empty(&self) -> bool {
        self.num == 0
    }

    /// The proto, runs of empty buckets collapsed into one (as TensorFlow
    /// encodes its own).
    fn proto(&self) -> HistogramProto {
        let limits = default_limits();
        let (mut bucket_limit, mut bucket) = (Vec::new(), Vec::new());
        let mut i = 0;
        while i < self.counts.len() {
            let (mut end, count) = (limits[i], self.counts[i]);
            i += 1;
            if count == 0 {
                while i < self.counts.len() && self.counts[i] == 0 {
                    end = limits[i];
                    i += 1;
                }
            }
            bucket_limit.push(end);
            bucket.push(count as f64);
        }
        HistogramProto {
            min: self.min,
            max: self.max,
            num: self.num as f64,
            sum: self.sum,
            sum_squares: self.sum_squares,
            bucket_limit,
            bucket,
        }
    }
}

/// A scalar read back from an event file.
#[derive(Clone, Debug, PartialEq)]
pub struct ScalarEvent {
    pub step: i64,
    pub tag: String,
    pub value: f32,
}

/// Reads an event file's scalars, checking every record's two checksums:
/// raed's own check of what it wrote (the tests also read the files with
/// TensorBoard's reader). A torn last record (a writer killed mid-write)
/// ends the read; a bad checksum is an error.
pub fn read_scalars(path: &Path) -> io::Result<Vec<ScalarEvent>> {
    let mut bytes = Vec::new();
    File::open(path)?.read_to_end(&mut bytes)?;
    let bad = |what: &str| {
        io::Error::new(io::ErrorKind::InvalidData, format!("{}: {what}", path.display()))
    };
    let mut out = Vec::new();
    let mut at = 0usize;
    let mut first = true;
    while bytes.len() - at >= 12 {
        let len = u64::from_le_bytes(bytes[at..at + 8].try_into().expect("8 bytes"));
        let crc = u32::from_le_bytes(bytes[at + 8..at + 12].try_into().expect("4 bytes"));
        if crc != masked_crc(&bytes[at..at + 8]) {
            return Err(bad("a record's length fails its checksum"));
        }
        let Some(end) = usize::try_from(len).ok().and_then(|l| (at + 12).checked_add(l)) else {
            return Err(bad("a record's length is past the file"));
        };
        if end.checked_add(4).is_none_or(|e| e > bytes.len()) {
            break;
        }
        let payload = &bytes[at + 12..end];
        let crc = u32::from_le_bytes(bytes[end..end + 4].try_into().expect("4 bytes"));
        if crc != masked_crc(payload) {
            return Err(bad("a record fails its checksum"));
        }
        let e = Event::decode(payload).map_err(|e| bad(&format!("not an Event: {e}")))?;
        match (&e.what, first) {
            (Some(What::FileVersion(v)), true) if v == FILE_VERSION => {}
            (_, true) => return Err(bad("the first record is not the file version")),
            (Some(What::Summary(s)), false) => {
                for v in &s.value {
                    if let Some(Kind::SimpleValue(x)) = v.kind {
                        out.push(ScalarEvent { step: e.step, tag: v.tag.clone(), value: x });
                    }
                }
            }
            _ => {}
        }
        first = false;
        at = end + 4;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    // TensorFlow's formula, written as crc32c.h writes it.
    #[allow(clippy::manual_rotate)]
    fn the_masked_crc_is_tensorflows() {
        // TensorFlow's crc32c_test: Mask(Value("foo")) and the masking
        // constant; CRC32C("123456789") is 0xe3069283.
        assert_eq!(crc32c::crc32c(b"123456789"), 0xe306_9283);
        let c = crc32c::crc32c(b"foo");
        assert_eq!(masked_crc(b"foo"), ((c >> 15) | (c << 17)).wrapping_add(0xa282_ead8));
    }

    #[test]
    fn scalars_are_read_back_and_a_flipped_byte_is_caught() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = EventWriter::create(dir.path()).unwrap();
        w.scalars(10, &[("loss/critic", 1.5), ("eval/return", -3.25)]).unwrap();
        w.scalar("replay/offline_share", 20, 0.5).unwrap();
        let mut h = Histogram::default();
        (1..=100).for_each(|x| h.add(f64::from(x)));
        w.histogram("priorities", 20, &h).unwrap();
        w.flush().unwrap();
        let path = w.path().to_path_buf();
        let got = read_scalars(&path).unwrap();
        let want = [
            (10, "loss/critic", 1.5),
            (10, "eval/return", -3.25),
            (20, "replay/offline_share", 0.5),
        ];
        assert_eq!(got.len(), 3);
        for (g, (s, t, v)) in got.iter().zip(want) {
            assert_eq!((g.step, g.tag.as_str(), g.value), (s, t, v));
        }
        let mut bytes = std::fs::read(&path).unwrap();
        let n = bytes.len();
        bytes[n - 30] ^= 1;
        std::fs::write(&path, &bytes).unwrap();
        assert!(read_scalars(&path).is_err());
    }

    #[test]
    fn a_histogram_counts_into_tensorflows_buckets() {
        let l = default_limits();
        assert_eq!((l[l.len() / 2], l[l.len() - 1], l[0]), (0.0, f64::MAX, -f64::MAX));
        let mut h = Histogram::default();
        for x in [0.0, 1.0, 1.0, -2.0, f64::NAN, 1e30] {
            h.add(x);
        }
        let p = h.proto();
        assert_eq!(p.num, 5.0);
        assert_eq!((p.min, p.max), (-2.0, 1e30));
        assert_eq!(p.bucket.iter().sum::<f64>(), 5.0);
        // Each non-empty bucket's limit is above its values and the limit
        // before it at or below them.
        let limits = default_limits();
        for x in [0.0, 1.0, -2.0, 1e30] {
            let i = limits.partition_point(|&l| l <= x);
            assert!(limits[i] > x && (i == 0 || limits[i - 1] <= x));
        }
        assert!(p.bucket_limit.windows(2).all(|w| w[0] < w[1]));
    }
}
