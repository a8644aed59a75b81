//! Parquet copies of `labels.jsonl` and `rejected.jsonl`, for training pipelines that read columnar
//! data (`pd.read_parquet`, pyarrow, polars, DuckDB, Spark).
//!
//! The files are made from the finished JSONL, record by record, so they hold the same rows in the
//! same order and inherit its guarantees: the same run gives the same bytes (no timestamps or random
//! ids in the file; `created_by` is the parquet-rs version, fixed by `Cargo.lock`), and a resumed run
//! rewrites them whole. Rows are buffered one row group at a time, so memory does not grow with the
//! number of labels.
//!
//! The schema is flat and typed, one column per JSONL field; the waypoints are fixed columns
//! `x0, y0, …, x4, y4` (metres, ego frame) and `var0 … var4` (m²), the layout every dataframe
//! library reads as plain float columns. See [`PARQUET_SCHEMA`].

use std::io::Write;
use std::path::Path;
use std::sync::Arc;

use parquet::basic::Compression;
use parquet::data_type::{BoolType, ByteArray, ByteArrayType, DataType, DoubleType, FloatType};
use parquet::data_type::{Int32Type, Int64Type};
use parquet::errors::ParquetError;
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use parquet::file::writer::{SerializedFileWriter, SerializedRowGroupWriter};
use parquet::schema::parser::parse_message_type;

use anyd_io::AtomicFile;

use super::{read_jsonl, WriteError};
use crate::convention::WAYPOINTS;
use crate::schema::LabelRecord;

/// The Parquet schema of `labels.parquet` and `rejected.parquet`, in the JSONL's field order.
///
/// `recorded_command` and `timestamp` are the only nullable columns (absent in the JSONL when the
/// source did not say). `models` is a standard three-level `LIST` of strings.
pub const PARQUET_SCHEMA: &str = "message anyd_pseudolabel {
  required int64 seq;
  required binary id (STRING);
  required binary source (STRING);
  required binary city (STRING);
  required binary region (STRING);
  required int32 region_index;
  required binary region_source (STRING);
  required binary command (STRING);
  optional binary recorded_command (STRING);
  required float speed;
  required boolean speed_imputed;
  optional double timestamp;
  required float x0;
  required float y0;
  required float x1;
  required float y1;
  required float x2;
  required float y2;
  required float x3;
  required float y3;
  required float x4;
  required float y4;
  required float var0;
  required float var1;
  required float var2;
  required float var3;
  required float var4;
  required float score;
  required float max_variance;
  required group models (LIST) {
    repeated group list {
      required binary element (STRING);
    }
  }
}";

/// Rows per row group: about 10 MB of column data, so a million labels never sit in memory at once.
pub const PARQUET_ROW_GROUP_ROWS: usize = 65_536;

/// What produced the rows, written as key-value metadata in the file footer (`anyd.*` keys).
///
/// Every value is a function of the run's inputs and settings, so the footer is as reproducible as
/// the rows.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FooterMetadata {
    /// `kept` (labels.parquet) or `rejected` (rejected.parquet).
    pub subset: String,
    /// The filter as in `summary.json` (JSON).
    pub filter: String,
    /// The score threshold applied, m² (none for a per-city fraction).
    pub threshold: Option<f32>,
    /// Per-city thresholds of a per-city fraction.
    pub city_thresholds: Vec<(String, Option<f32>)>,
    /// `content_hash` of the region map (its version).
    pub region_map_hash: String,
    /// `sha256:` of each member model.
    pub models: Vec<String>,
    /// `exact` or `draft` (the run's `--jpeg-decoding`).
    pub jpeg_decoding: String,
    /// The preprocessing version (`pipeline::PREPROCESSING_VERSION` of the binary).
    pub preprocessing: u32,
}

impl FooterMetadata {
    /// The footer's key-value pairs, in a fixed order.
    ///
    /// ```
    /// use anyd_pseudolabel::FooterMetadata;
    /// let m = FooterMetadata { subset: "kept".into(), threshold: Some(0.1), ..Default::default() };
    /// let kv = m.key_values();
    /// assert_eq!(kv[0], ("anyd.schema".to_string(), "anyd.pseudolabel-labels/1".to_string()));
    /// assert!(kv.contains(&("anyd.threshold".to_string(), "0.1".to_string())));
    /// ```
    pub fn key_values(&self) -> Vec<(String, String)> {
        // serde_json writes an f32 as its shortest text (0.1, not 0.10000000149011612), as summary.json does.
        fn json<T: serde::Serialize + ?Sized>(v: &T) -> String {
            serde_json::to_string(v).expect("footer values serialise")
        }
        let thresholds: std::collections::BTreeMap<&str, Option<f32>> = self
            .city_thresholds
            .iter()
            .map(|(c, t)| (c.as_str(), *t))
            .collect();
        [
            ("anyd.schema", PARQUET_FILE_SCHEMA.to_string()),
            ("anyd.subset", self.subset.clone()),
            ("anyd.filter", self.filter.clone()),
            ("anyd.threshold", json(&self.threshold)),
            ("anyd.city_thresholds", json(&thresholds)),
            ("anyd.region_map_hash", self.region_map_hash.clone()),
            ("anyd.models", json(&self.models)),
            ("anyd.jpeg_decoding", self.jpeg_decoding.clone()),
            ("anyd.preprocessing", self.preprocessing.to_string()),
            (
                "anyd.waypoints",
                "x0..x4, y0..y4: ensemble mean, metres, ego frame (x right, y forward), every 0.5 s; \
                 var0..var4: var(x)+var(y) across members, m²"
                    .to_string(),
            ),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect()
    }
}

/// The `anyd.schema` footer value: bumped when the columns change.
pub const PARQUET_FILE_SCHEMA: &str = "anyd.pseudolabel-labels/1";

/// Writes [`LabelRecord`]s as Parquet, one row group per [`PARQUET_ROW_GROUP_ROWS`] records.
///
/// ```
/// use anyd_pseudolabel::{FooterMetadata, LabelParquetWriter, LabelRecord};
/// use parquet::file::reader::{FileReader, SerializedFileReader};
///
/// let record = LabelRecord {
///     seq: 0, id: "MIA-000001".into(), source: "MIA/MIA-000001.jpg".into(), city: "MIA".into(),
///     region: "MIA-0".into(), region_index: 0, region_source: "gps".into(), command: "forward".into(),
///     recorded_command: None, speed: 8.0, speed_imputed: true, timestamp: None,
///     waypoints: [[0.0, 4.0], [0.1, 8.0], [0.2, 12.0], [0.3, 16.0], [0.4, 20.0]],
///     variance: [0.01, 0.02, 0.03, 0.04, 0.05], score: 0.03, max_variance: 0.05,
///     models: vec!["sha256:ab".into(), "sha256:cd".into(), "sha256:ef".into()],
/// };
/// let dir = tempfile::tempdir()?;
/// let path = dir.path().join("labels.parquet");
/// let mut w = LabelParquetWriter::new(std::fs::File::create(&path)?, &FooterMetadata::default())?;
/// w.push(record)?;
/// w.finish()?;
/// let reader = SerializedFileReader::new(std::fs::File::open(&path)?)?;
/// assert_eq!(reader.metadata().file_metadata().num_rows(), 1);
/// assert_eq!(reader.metadata().file_metadata().schema_descr().num_columns(), 30);
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
pub struct LabelParquetWriter<W: Write + Send> {
    writer: SerializedFileWriter<W>,
    columns: Columns,
    row_group_rows: usize,
    rows: usize,
}

impl<W: Write + Send> LabelParquetWriter<W> {
    /// A writer with [`PARQUET_ROW_GROUP_ROWS`] rows per row group.
    pub fn new(out: W, footer: &FooterMetadata) -> Result<Self, ParquetError> {
        Self::with_row_group_rows(out, footer, PARQUET_ROW_GROUP_ROWS)
    }

    /// A writer with `row_group_rows` (at least 1) rows per row group.
    pub fn with_row_group_rows(
        out: W,
        footer: &FooterMetadata,
        row_group_rows: usize,
    ) -> Result<Self, ParquetError> {
        let schema = Arc::new(parse_message_type(PARQUET_SCHEMA)?);
        let kv = footer
            .key_values()
            .into_iter()
            .map(|(k, v)| KeyValue::new(k, v))
            .collect();
        // Snappy: the codec every Parquet reader has; the parquet-rs default `created_by` is kept,
        // as readers use it to recognise writer versions (and it is fixed by Cargo.lock).
        let props = WriterProperties::builder()
            .set_compression(Compression::SNAPPY)
            .set_key_value_metadata(Some(kv))
            .build();
        Ok(LabelParquetWriter {
            writer: SerializedFileWriter::new(out, schema, Arc::new(props))?,
            columns: Columns::default(),
            row_group_rows: row_group_rows.max(1),
            rows: 0,
        })
    }

    /// Appends one row; writes a row group when one is full.
    pub fn push(&mut self, record: LabelRecord) -> Result<(), ParquetError> {
        self.columns.push(record)?;
        self.rows += 1;
        if self.columns.len() >= self.row_group_rows {
            self.flush()?;
        }
        Ok(())
    }

    /// Rows pushed so far.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Writes the last row group and the footer, and returns the underlying writer.
    pub fn finish(mut self) -> Result<W, ParquetError> {
        // An empty file still gets its schema and footer (readers see 0 rows, all columns).
        if !self.columns.is_empty() {
            self.flush()?;
        }
        self.writer.into_inner()
    }

    fn flush(&mut self) -> Result<(), ParquetError> {
        let columns = std::mem::take(&mut self.columns);
        let mut group = self.writer.next_row_group()?;
        columns.write(&mut group)?;
        group.close()?;
        Ok(())
    }
}

/// One row group's values, column by column.
#[derive(Default)]
struct Columns {
    seq: Vec<i64>,
    id: Vec<ByteArray>,
    source: Vec<ByteArray>,
    city: Vec<ByteArray>,
    region: Vec<ByteArray>,
    region_index: Vec<i32>,
    region_source: Vec<ByteArray>,
    command: Vec<ByteArray>,
    /// Non-null values, and one definition level per row (1: present).
    recorded_command: (Vec<ByteArray>, Vec<i16>),
    speed: Vec<f32>,
    speed_imputed: Vec<bool>,
    timestamp: (Vec<f64>, Vec<i16>),
    /// `[x0, y0, …, x4, y4]`, one vector per column.
    points: [Vec<f32>; 2 * WAYPOINTS],
    variance: [Vec<f32>; WAYPOINTS],
    score: Vec<f32>,
    max_variance: Vec<f32>,
    /// Every row's model hashes, with repetition levels (0: first of a row) and definition levels.
    models: (Vec<ByteArray>, Vec<i16>, Vec<i16>),
}

fn bytes(s: String) -> ByteArray {
    s.into_bytes().into()
}

impl Columns {
    fn len(&self) -> usize {
        self.seq.len()
    }

    fn is_empty(&self) -> bool {
        self.seq.is_empty()
    }

    fn push(&mut self, r: LabelRecord) -> Result<(), ParquetError> {
        let int = |what: &str, v: usize| {
            ParquetError::General(format!(
                "record {} ({}): {what} {v} does not fit the column",
                r.seq, r.id
            ))
        };
        let seq = i64::try_from(r.seq).map_err(|_| int("seq", r.seq))?;
        let region_index =
            i32::try_from(r.region_index).map_err(|_| int("region_index", r.region_index))?;
        if r.models.is_empty() {
            // A list needs at least one element for the levels below; every real label has three.
            return Err(ParquetError::General(format!(
                "record {} ({}) names no model",
                r.seq, r.id
            )));
        }
        self.seq.push(seq);
        self.id.push(bytes(r.id));
        self.source.push(bytes(r.source));
        self.city.push(bytes(r.city));
        self.region.push(bytes(r.region));
        self.region_index.push(region_index);
        self.region_source.push(bytes(r.region_source));
        self.command.push(bytes(r.command));
        match r.recorded_command {
            Some(c) => {
                self.recorded_command.0.push(bytes(c));
                self.recorded_command.1.push(1);
            }
            None => self.recorded_command.1.push(0),
        }
        self.speed.push(r.speed);
        self.speed_imputed.push(r.speed_imputed);
        match r.timestamp {
            Some(t) => {
                self.timestamp.0.push(t);
                self.timestamp.1.push(1);
            }
            None => self.timestamp.1.push(0),
        }
        for (i, p) in r.waypoints.iter().enumerate() {
            self.points[2 * i].push(p[0]);
            self.points[2 * i + 1].push(p[1]);
        }
        for (col, v) in self.variance.iter_mut().zip(r.variance) {
            col.push(v);
        }
        self.score.push(r.score);
        self.max_variance.push(r.max_variance);
        for (k, m) in r.models.into_iter().enumerate() {
            self.models.0.push(bytes(m));
            self.models.1.push(if k == 0 { 0 } else { 1 });
            self.models.2.push(1);
        }
        Ok(())
    }

    /// Writes the columns in [`PARQUET_SCHEMA`] order.
    fn write<W: Write + Send>(
        self,
        group: &mut SerializedRowGroupWriter<'_, W>,
    ) -> Result<(), ParquetError> {
        column::<Int64Type, W>(group, &self.seq, None, None)?;
        for strings in [self.id, self.source, self.city, self.region] {
            column::<ByteArrayType, W>(group, &strings, None, None)?;
        }
        column::<Int32Type, W>(group, &self.region_index, None, None)?;
        for strings in [self.region_source, self.command] {
            column::<ByteArrayType, W>(group, &strings, None, None)?;
        }
        let (values, def) = &self.recorded_command;
        column::<ByteArrayType, W>(group, values, Some(def), None)?;
        column::<FloatType, W>(group, &self.speed, None, None)?;
        column::<BoolType, W>(group, &self.speed_imputed, None, None)?;
        let (values, def) = &self.timestamp;
        column::<DoubleType, W>(group, values, Some(def), None)?;
        for floats in self
            .points
            .iter()
            .chain(&self.variance)
            .chain([&self.score, &self.max_variance])
        {
            column::<FloatType, W>(group, floats, None, None)?;
        }
        let (values, rep, def) = &self.models;
        column::<ByteArrayType, W>(group, values, Some(def), Some(rep))
    }
}

fn column<T: DataType, W: Write + Send>(
    group: &mut SerializedRowGroupWriter<'_, W>,
    values: &[T::T],
    def: Option<&[i16]>,
    rep: Option<&[i16]>,
) -> Result<(), ParquetError> {
    let mut col = group
        .next_column()?
        .ok_or_else(|| ParquetError::General("more columns written than the schema has".into()))?;
    col.typed::<T>().write_batch(values, def, rep)?;
    col.close()
}

/// Writes `parquet` from the label records of `jsonl` (same rows, same order), atomically: a
/// temporary file, fsynced, renamed into place. Returns the number of rows.
///
/// ```
/// use anyd_pseudolabel::{jsonl_to_parquet, FooterMetadata};
/// let dir = tempfile::tempdir()?;
/// std::fs::write(dir.path().join("labels.jsonl"), "")?;
/// let rows = jsonl_to_parquet(
///     &dir.path().join("labels.jsonl"),
///     &dir.path().join("labels.parquet"),
///     &FooterMetadata::default(),
/// )?;
/// assert_eq!(rows, 0);
/// assert!(dir.path().join("labels.parquet").is_file());
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
pub fn jsonl_to_parquet(
    jsonl: &Path,
    parquet: &Path,
    footer: &FooterMetadata,
) -> Result<usize, WriteError> {
    jsonl_to_parquet_with(jsonl, parquet, footer, PARQUET_ROW_GROUP_ROWS)
}

/// [`jsonl_to_parquet`] with `row_group_rows` rows per row group.
pub fn jsonl_to_parquet_with(
    jsonl: &Path,
    parquet: &Path,
    footer: &FooterMetadata,
    row_group_rows: usize,
) -> Result<usize, WriteError> {
    let io = |source| WriteError::Io {
        path: parquet.to_path_buf(),
        source,
    };
    let pq = |source: ParquetError| WriteError::Parquet {
        path: parquet.to_path_buf(),
        source,
    };
    let file = AtomicFile::create(parquet).map_err(io)?;
    let mut writer =
        LabelParquetWriter::with_row_group_rows(file, footer, row_group_rows).map_err(pq)?;
    read_jsonl(jsonl, |record: LabelRecord| writer.push(record).map_err(pq))?;
    let rows = writer.rows();
    writer.finish().map_err(pq)?.commit().map_err(io)?;
    Ok(rows)
}

#[cfg(test)]
mod tests {
    use super::*;
    use parquet::file::reader::{FileReader, SerializedFileReader};
    use parquet::record::{ListAccessor, RowAccessor};
    use std::fs::File;

    fn record(seq: usize) -> LabelRecord {
        let f = seq as f32;
        LabelRecord {
            seq,
            id: format!("F-{seq:06}"),
            source: format!("F/{seq}.jpg"),
            city: ["MIA", "PIT", "ATX"][seq % 3].into(),
            region: format!("R{}", seq % 7),
            region_index: seq % 7,
            region_source: "gps".into(),
            command: crate::convention::COMMANDS[seq % 3].into(),
            recorded_command: seq.is_multiple_of(2).then(|| "forward".to_string()),
            speed: f * 0.25,
            speed_imputed: seq.is_multiple_of(5),
            timestamp: (!seq.is_multiple_of(4)).then_some(1.7e9 + seq as f64 * 0.5),
            waypoints: std::array::from_fn(|i| [f * 0.01 + i as f32, f * 0.02 - i as f32]),
            variance: std::array::from_fn(|i| f * 1e-3 * (i + 1) as f32),
            score: f * 3e-3,
            max_variance: f * 5e-3,
            models: (0..1 + seq % 3).map(|m| format!("sha256:{m}")).collect(),
        }
    }

    #[test]
    fn row_groups_split_and_rows_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("l.parquet");
        let records: Vec<LabelRecord> = (0..1000).map(record).collect();
        let mut w = LabelParquetWriter::with_row_group_rows(
            File::create(&path).unwrap(),
            &Default::default(),
            300,
        )
        .unwrap();
        for r in records.clone() {
            w.push(r).unwrap();
        }
        w.finish().unwrap();
        let reader = SerializedFileReader::new(File::open(&path).unwrap()).unwrap();
        let groups: Vec<i64> = reader
            .metadata()
            .row_groups()
            .iter()
            .map(|g| g.num_rows())
            .collect();
        assert_eq!(groups, [300, 300, 300, 100]);
        let rows: Vec<_> = reader
            .get_row_iter(None)
            .unwrap()
            .map(|r| r.unwrap())
            .collect();
        assert_eq!(rows.len(), records.len());
        for (row, r) in rows.iter().zip(&records) {
            assert_eq!(row.get_long(0).unwrap(), r.seq as i64);
            assert_eq!(row.get_string(1).unwrap(), &r.id);
            assert_eq!(row.get_int(5).unwrap(), r.region_index as i32);
            assert_eq!(row.get_string(8).ok(), r.recorded_command.as_ref());
            assert_eq!(row.get_bool(10).unwrap(), r.speed_imputed);
            assert_eq!(row.get_double(11).ok(), r.timestamp);
            assert_eq!(row.get_float(18).unwrap(), r.waypoints[3][0]);
            assert_eq!(row.get_float(21).unwrap(), r.waypoints[4][1]);
            assert_eq!(row.get_float(26).unwrap(), r.variance[4]);
            let models: Vec<String> = {
                let list = row.get_list(29).unwrap();
                (0..list.len())
                    .map(|i| list.get_string(i).unwrap().clone())
                    .collect()
            };
            assert_eq!(models, r.models);
        }
    }

    #[test]
    fn the_same_records_give_the_same_bytes() {
        let write = || {
            let mut w = LabelParquetWriter::new(Vec::new(), &FooterMetadata::default()).unwrap();
            for r in (0..50).map(record) {
                w.push(r).unwrap();
            }
            w.finish().unwrap()
        };
        let a = write();
        assert!(a.starts_with(b"PAR1") && a.ends_with(b"PAR1"));
        assert_eq!(a, write());
    }

    #[test]
    fn a_record_without_models_is_refused_with_its_id() {
        let mut r = record(3);
        r.models.clear();
        let mut w = LabelParquetWriter::new(Vec::new(), &FooterMetadata::default()).unwrap();
        let err = w.push(r).unwrap_err().to_string();
        assert!(
            err.contains("F-000003") && err.contains("no model"),
            "{err}"
        );
    }

    #[test]
    fn bad_jsonl_is_reported_with_its_line() {
        let dir = tempfile::tempdir().unwrap();
        let jsonl = dir.path().join("labels.jsonl");
        std::fs::write(&jsonl, "{\"seq\": 1}\n").unwrap();
        let err = jsonl_to_parquet(&jsonl, &dir.path().join("l.parquet"), &Default::default())
            .unwrap_err()
            .to_string();
        assert!(err.contains("labels.jsonl:1"), "{err}");
        assert!(!dir.path().join("l.parquet").exists());
    }
}
