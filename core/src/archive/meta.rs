//! Archive metadata: `meta.json`, written once when an archive is created,
//! and `seal.json`, written once when it is sealed. Both are plain JSON so a
//! person or numpy can read the column layout without this crate.

use super::format::{EpisodeRecord, FORMAT_NAME, FORMAT_VERSION, HEADER_LEN, RECORD_LEN};
use crate::schema::{DType, Schema};
use serde::{Deserialize, Serialize};

/// What the creator of an archive says about its experiment.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExperimentInfo {
    pub name: String,
    #[serde(default)]
    pub task: String,
    #[serde(default)]
    pub algorithm: String,
    #[serde(default)]
    pub seed: u64,
    #[serde(default)]
    pub tags: Vec<String>,
    /// The archives this experiment replayed, so iterations form a lineage.
    #[serde(default)]
    pub sources: Vec<SourceRef>,
    /// Edits of the task's model parameters the actors ran with (changed
    /// dynamics), as `FIELD:NAME=VALUE`; absent when none.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub model_edits: Vec<String>,
    /// Control steps the actors held each action for (1, the task's own
    /// control step, is left out): a step of the archive spans this many.
    #[serde(default = "default_action_repeat", skip_serializing_if = "is_default_action_repeat")]
    pub action_repeat: u32,
}

/// The most control steps an action may be held for: the one bound of
/// `rae-actor --action-repeat`, `rae-learner --action-repeat`, a study's
/// `action_repeat` and an experiment's metadata.
pub const MAX_ACTION_REPEAT: u32 = 1000;

/// Checks an action repeat against `1..=`[`MAX_ACTION_REPEAT`].
pub fn check_action_repeat(n: u32) -> Result<(), String> {
    if (1..=MAX_ACTION_REPEAT).contains(&n) {
        Ok(())
    } else {
        Err(format!("action_repeat = {n}: must be in 1..={MAX_ACTION_REPEAT}"))
    }
}

/// 1, the default of `action_repeat` (the task's own control step).
pub fn default_action_repeat() -> u32 {
    1
}

/// Whether an `action_repeat` is the default (left out of the JSON).
pub fn is_default_action_repeat(n: &u32) -> bool {
    *n == 1
}

impl Default for ExperimentInfo {
    fn default() -> ExperimentInfo {
        ExperimentInfo {
            name: String::new(),
            task: String::new(),
            algorithm: String::new(),
            seed: 0,
            tags: Vec::new(),
            sources: Vec::new(),
            model_edits: Vec::new(),
            action_repeat: 1,
        }
    }
}

/// One archive an experiment replayed, and how.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SourceRef {
    pub archive_id: String,
    pub name: String,
    /// The episode selection, in words (e.g. `last 50%`).
    pub episodes: String,
    /// The share of offline items it was given.
    pub weight: f64,
}

/// Where and how one column is stored: enough to open it with
/// `numpy.memmap(dir/file, dtype=numpy_dtype, mode="r", offset=offset,
/// shape=(steps, *shape))`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ColumnMeta {
    pub field: String,
    pub file: String,
    pub dtype: DType,
    pub numpy_dtype: String,
    pub shape: Vec<usize>,
    pub offset: usize,
    pub stride: usize,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IndexMeta {
    pub file: String,
    pub header_len: usize,
    pub record_len: usize,
    /// The checksum file: per episode, one CRC-32C (u32) per column.
    pub sums_file: String,
    pub sums_record_len: usize,
}

/// Contents of `meta.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArchiveMeta {
    pub format: String,
    pub format_version: u32,
    pub id: String,
    /// Random 64-bit tag (hex) stored in every file header of this archive.
    pub tag: String,
    pub experiment: ExperimentInfo,
    pub schema: Schema,
    pub created_unix_ms: u64,
    pub columns: Vec<ColumnMeta>,
    pub index: IndexMeta,
    /// Where the data came from when it was imported from another
    /// format (`raed import`); absent for experiments' own archives.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source: Option<DataSource>,
}

/// The dataset an imported archive was made from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataSource {
    /// `d4rl`, `minari`, `rlds`.
    pub format: String,
    /// The file or directory read.
    pub path: String,
    /// The dataset's name and version where the source says them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dataset: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub version: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub license: Option<String>,
    /// Which of its episodes were taken, in words (`all`, `0..100`).
    pub episodes: String,
    /// Observation fields: raed's name → the source's.
    #[serde(default)]
    pub fields: std::collections::BTreeMap<String, String>,
}

impl ArchiveMeta {
    pub(crate) fn new(
        id: String,
        tag: u64,
        experiment: ExperimentInfo,
        schema: Schema,
        now_ms: u64,
    ) -> ArchiveMeta {
        let sums_record_len = 4 * schema.columns().len();
        let columns = schema
            .columns()
            .iter()
            .enumerate()
            .map(|(i, f)| ColumnMeta {
                field: f.name.clone(),
                file: column_file_name(i, &f.name),
                dtype: f.dtype,
                numpy_dtype: f.dtype.numpy().to_string(),
                shape: f.shape.clone(),
                offset: HEADER_LEN,
                stride: f.stride(),
            })
            .collect();
        ArchiveMeta {
            format: FORMAT_NAME.to_string(),
            format_version: FORMAT_VERSION,
            id,
            tag: format!("{tag:016x}"),
            experiment,
            schema,
            created_unix_ms: now_ms,
            columns,
            index: IndexMeta {
                file: "index.bin".into(),
                header_len: HEADER_LEN,
                record_len: RECORD_LEN,
                sums_file: "sums.bin".into(),
                sums_record_len,
            },
            source: None,
        }
    }

    /// The tag as a number.
    pub fn tag_value(&self) -> Option<u64> {
        u64::from_str_radix(&self.tag, 16).ok()
    }

    /// Checks that the column list is the one the schema implies.
    pub(crate) fn consistent(&self) -> Result<(), String> {
        if self.format != FORMAT_NAME {
            return Err(format!("format `{}`, expected `{FORMAT_NAME}`", self.format));
        }
        if self.format_version != FORMAT_VERSION {
            return Err(format!(
                "format version {}; this build reads version {FORMAT_VERSION}",
                self.format_version
            ));
        }
        self.schema.validate().map_err(|e| e.to_string())?;
        let cols = self.schema.columns();
        if cols.len() != self.columns.len() {
            return Err(format!(
                "{} columns listed, the schema has {}",
                self.columns.len(),
                cols.len()
            ));
        }
        for (i, (f, c)) in cols.iter().zip(&self.columns).enumerate() {
            if c.field != f.name
                || c.dtype != f.dtype
                || c.shape != f.shape
                || c.stride != f.stride()
                || c.offset != HEADER_LEN
                || c.file != column_file_name(i, &f.name)
            {
                return Err(format!("column {i} (`{}`) disagrees with the schema", c.field));
            }
        }
        if self.index.header_len != HEADER_LEN
            || self.index.record_len != RECORD_LEN
            || self.index.file != "index.bin"
            || self.index.sums_file != "sums.bin"
            || self.index.sums_record_len != 4 * cols.len()
        {
            return Err("index layout disagrees with this format version".into());
        }
        self.tag_value().ok_or_else(|| format!("tag `{}` is not hex", self.tag))?;
        Ok(())
    }
}

/// File name of column `i`.
pub(crate) fn column_file_name(i: usize, field: &str) -> String {
    format!("col-{i:02}-{field}.bin")
}

/// Return statistics over an archive's episodes.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReturnStats {
    pub episodes: u64,
    pub mean: f64,
    pub std: f64,
    pub min: f64,
    pub max: f64,
}

impl ReturnStats {
    pub fn from_records<'a>(records: impl IntoIterator<Item = &'a EpisodeRecord>) -> ReturnStats {
        let mut n = 0u64;
        let (mut sum, mut sq) = (0.0f64, 0.0f64);
        let (mut min, mut max) = (f64::INFINITY, f64::NEG_INFINITY);
        for r in records {
            n += 1;
            sum += r.episode_return;
            sq += r.episode_return * r.episode_return;
            min = min.min(r.episode_return);
            max = max.max(r.episode_return);
        }
        if n == 0 {
            return ReturnStats::default();
        }
        let mean = sum / n as f64;
        ReturnStats {
            episodes: n,
            mean,
            std: (sq / n as f64 - mean * mean).max(0.0).sqrt(),
            min,
            max,
        }
    }
}

/// Contents of `seal.json`: written once, when the archive is sealed.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SealInfo {
    pub sealed_unix_ms: u64,
    pub steps: u64,
    pub episodes: u64,
    pub terminal_episodes: u64,
    pub returns: ReturnStats,
    /// True where the archive was sealed by recovery after its writer died.
    pub recovered: bool,
}
