//! GPS traces (GPX 1.0/1.1 and CSV) → validated points, per city.
//!
//! A traces directory holds one subdirectory per city code (`DIR/MIA/*.gpx|*.csv`), which is
//! what `anyd regions fetch --out DIR` writes. Files are read in sorted name order so that a
//! build is deterministic; hidden files and directories, and other files (the fetch's
//! `fetch.json` manifest), are skipped.
//!
//! Every point read is counted exactly once: `invalid` (NaN, infinite, or latitude outside
//! [-90, 90] / longitude outside [-180, 180]), `outside` (valid but outside the city's extent) or
//! kept. Malformed input (truncated XML, a non-numeric coordinate, an unreadable time) is an
//! error naming the file and line, never silently dropped.
//!
//! CSV headers may spell their columns as real exports do (`Latitude`, `lng`, `capture_time`,
//! `trip_id`, …): see [`columns`](crate::columns) for the aliases and `--columns` mappings.
//!
//! GPX is read with a streaming pass of `xml-rs` (the XML parser under the `gpx` crate) rather
//! than `gpx::read`, because `gpx::read` rejects a whole file for one out-of-range coordinate
//! and its errors carry no line number; track/segment structure and `<time>` are kept.
//! Route points (`<rte>/<rtept>`) count as one segment per route; waypoints (`<wpt>`) are places,
//! not traces, and are skipped.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};
use time::format_description::well_known::{Iso8601, Rfc3339};
use xml::common::Position;
use xml::reader::{ParserConfig, XmlEvent};

use crate::city::CityEntry;
use crate::columns::{self, ColumnError, ColumnMap, TRACE_COLUMNS};
use crate::map::{Input, PointCounts};

/// One valid trace point; `time` is unix seconds, NaN when the point has none.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TracePoint {
    pub lat: f64,
    pub lon: f64,
    pub time: f64,
}

impl TracePoint {
    /// The point's time, if it has one.
    pub fn time(&self) -> Option<f64> {
        self.time.is_finite().then_some(self.time)
    }
}

/// Points of one file, grouped into segments (GPX `<trkseg>`, or one CSV `track` id).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TraceFile {
    /// Segments of valid points, in file order.
    pub segments: Vec<Vec<TracePoint>>,
    /// Points read, valid or not.
    pub read: u64,
    /// Points with NaN, infinite or out-of-range coordinates (not in `segments`).
    pub invalid: u64,
}

/// The traces of one city, filtered to its extent.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct CityTraces {
    /// City code.
    pub code: String,
    /// Segments of kept points, files in sorted order.
    pub segments: Vec<Vec<TracePoint>>,
    pub counts: PointCounts,
    /// The files read (`<CODE>/<file name>`), with point counts and hashes.
    pub inputs: Vec<Input>,
}

impl CityTraces {
    /// Number of kept points.
    pub fn len(&self) -> usize {
        self.segments.iter().map(Vec::len).sum()
    }

    /// True when no point was kept.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Kept points in order (segment by segment).
    pub fn points(&self) -> impl Iterator<Item = &TracePoint> {
        self.segments.iter().flatten()
    }
}

/// Why traces could not be read. Every variant names the file or directory.
#[derive(Debug, thiserror::Error)]
pub enum IngestError {
    #[error("reading {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// Malformed content at a 1-based line.
    #[error("{path}: line {line}: {problem}")]
    Malformed {
        path: PathBuf,
        line: u64,
        problem: String,
    },
    #[error("{path}: {problem}")]
    Format { path: PathBuf, problem: String },
    /// A CSV header whose columns could not be mapped (missing, ambiguous, not as `--columns` says).
    #[error("{path}: {source}")]
    Columns { path: PathBuf, source: ColumnError },
    #[error("traces directory {dir}: subdirectory {name:?} is not a city code of the city table (known: {known})")]
    UnknownCityDir {
        dir: PathBuf,
        name: String,
        known: String,
    },
}

fn is_valid(lat: f64, lon: f64) -> bool {
    // NaN fails both range checks, infinities fail them too.
    (-90.0..=90.0).contains(&lat) && (-180.0..=180.0).contains(&lon)
}

/// Parses unix seconds, RFC 3339 (`2018-05-09T18:13:56Z`, `2018-05-09 20:13:56.5+02:00`) or
/// another ISO 8601 date and time with an offset (`2018-05-09T20:13:56+0200`,
/// `20180509T181356Z`) into unix seconds. A time without an offset is not read (its zone is
/// unknown).
///
/// ```
/// use anyd_regions::ingest::parse_time;
/// assert_eq!(parse_time("1970-01-01T00:01:00Z"), Some(60.0));
/// assert_eq!(parse_time("1970-01-01T02:01:00+02:00"), Some(60.0));
/// assert_eq!(parse_time("1970-01-01 02:01:00+0200"), Some(60.0));
/// assert_eq!(parse_time("1525152000"), Some(1525152000.0));
/// assert_eq!(parse_time("1970-01-01T00:01:00"), None);
/// assert_eq!(parse_time("yesterday"), None);
/// ```
pub fn parse_time(text: &str) -> Option<f64> {
    let text = text.trim();
    if let Ok(secs) = text.parse::<f64>() {
        return secs.is_finite().then_some(secs);
    }
    let t = time::OffsetDateTime::parse(text, &Rfc3339)
        .or_else(|_| time::OffsetDateTime::parse(text, &Iso8601::DEFAULT))
        .or_else(|e| match text.split_once(' ') {
            // ISO 8601 separates date and time with `T`; exports often use a space.
            Some((date, rest)) => {
                time::OffsetDateTime::parse(&format!("{date}T{rest}"), &Iso8601::DEFAULT)
            }
            None => Err(e),
        })
        .ok()?;
    Some(t.unix_timestamp_nanos() as f64 / 1e9)
}

/// Reads one GPX (1.0 or 1.1) file's bytes. `path` is only used in errors.
///
/// ```
/// use anyd_regions::ingest::read_gpx;
/// let gpx = br#"<?xml version="1.0"?>
/// <gpx version="1.1" creator="x" xmlns="http://www.topografix.com/GPX/1/1">
///   <trk><trkseg>
///     <trkpt lat="25.77" lon="-80.19"><time>2020-01-01T00:00:00Z</time></trkpt>
///     <trkpt lat="NaN" lon="-80.19"/>
///   </trkseg></trk>
/// </gpx>"#;
/// let file = read_gpx(gpx, "a.gpx".as_ref()).unwrap();
/// assert_eq!((file.read, file.invalid, file.segments[0].len()), (2, 1, 1));
/// let err = read_gpx(&gpx[..120], "a.gpx".as_ref()).unwrap_err().to_string();
/// assert!(err.starts_with("a.gpx: line "), "{err}");
/// ```
pub fn read_gpx(bytes: &[u8], path: &Path) -> Result<TraceFile, IngestError> {
    let mut reader = ParserConfig::new()
        .trim_whitespace(true)
        .create_reader(bytes);
    let malformed = |line: u64, problem: String| IngestError::Malformed {
        path: path.to_path_buf(),
        line,
        problem,
    };
    let mut file = TraceFile::default();
    let mut segment: Option<Vec<TracePoint>> = None;
    // The point being read (between <trkpt> and </trkpt>), and whether we are inside its <time>.
    let mut point: Option<(TracePoint, bool)> = None;
    let mut in_time = false;
    let mut seen_root = false;
    loop {
        let event = reader
            .next()
            .map_err(|e| malformed(e.position().row + 1, format!("malformed XML: {}", e.msg())))?;
        let line = reader.position().row + 1;
        match event {
            XmlEvent::StartElement {
                name, attributes, ..
            } => {
                let tag = name.local_name.as_str();
                if !seen_root {
                    if tag != "gpx" {
                        return Err(malformed(
                            line,
                            format!("root element is <{tag}>, expected <gpx>"),
                        ));
                    }
                    let version = attributes
                        .iter()
                        .find(|a| a.name.local_name == "version")
                        .map(|a| a.value.as_str());
                    if !matches!(version, Some("1.0") | Some("1.1")) {
                        return Err(malformed(
                            line,
                            format!("GPX version {version:?} is not 1.0 or 1.1"),
                        ));
                    }
                    seen_root = true;
                    continue;
                }
                match tag {
                    "trkseg" | "rte" => segment = Some(Vec::new()),
                    "trkpt" | "rtept" => {
                        let attr = |key: &str| -> Result<f64, IngestError> {
                            let value = attributes
                                .iter()
                                .find(|a| a.name.local_name == key)
                                .ok_or_else(|| {
                                    malformed(line, format!("<{tag}> lacks the {key} attribute"))
                                })?;
                            value.value.trim().parse::<f64>().map_err(|_| {
                                malformed(
                                    line,
                                    format!("<{tag}> {key}={:?} is not a number", value.value),
                                )
                            })
                        };
                        let (lat, lon) = (attr("lat")?, attr("lon")?);
                        point = Some((
                            TracePoint {
                                lat,
                                lon,
                                time: f64::NAN,
                            },
                            false,
                        ));
                    }
                    "time" if point.is_some() => in_time = true,
                    _ => {}
                }
            }
            XmlEvent::Characters(text) if in_time => {
                let t = parse_time(&text).ok_or_else(|| {
                    malformed(line, format!("<time> {text:?} is not an RFC 3339 time"))
                })?;
                if let Some((p, _)) = point.as_mut() {
                    p.time = t;
                }
            }
            XmlEvent::EndElement { name } => match name.local_name.as_str() {
                "time" => in_time = false,
                "trkpt" | "rtept" => {
                    if let Some((p, _)) = point.take() {
                        file.read += 1;
                        if !is_valid(p.lat, p.lon) {
                            file.invalid += 1;
                        } else if let Some(seg) = segment.as_mut() {
                            seg.push(p);
                        } else {
                            return Err(malformed(
                                line,
                                "track point outside a <trkseg> or <rte>".into(),
                            ));
                        }
                    }
                }
                "trkseg" | "rte" => {
                    if let Some(seg) = segment.take() {
                        if !seg.is_empty() {
                            file.segments.push(seg);
                        }
                    }
                }
                _ => {}
            },
            XmlEvent::EndDocument => break,
            _ => {}
        }
    }
    if !seen_root {
        return Err(IngestError::Format {
            path: path.to_path_buf(),
            problem: "no <gpx> element".into(),
        });
    }
    Ok(file)
}

/// Reads one CSV file's bytes: a header naming lat and lon columns, optionally time and track
/// (any column order, extra columns ignored; the names `lat,lon,time,track` or their aliases, see
/// [`columns`](crate::columns)); times unix seconds or ISO 8601 with an offset ([`parse_time`]),
/// may be empty; rows with the same track form one segment (in row order), tracks in order of
/// first appearance.
///
/// ```
/// use anyd_regions::ingest::read_csv;
/// let csv = b"lat,lon,time,track\n25.77,-80.19,,a\n25.78,-80.18,,b\n95,0,,a\n25.79,-80.17,,a\n";
/// let file = read_csv(csv, "a.csv".as_ref()).unwrap();
/// assert_eq!((file.read, file.invalid), (4, 1));
/// assert_eq!(file.segments.iter().map(Vec::len).collect::<Vec<_>>(), [2, 1]);
/// let err = read_csv(b"lat,lon\n1,2\nx,3\n", "b.csv".as_ref()).unwrap_err().to_string();
/// assert!(err.contains("b.csv: line 3"), "{err}");
/// ```
pub fn read_csv(bytes: &[u8], path: &Path) -> Result<TraceFile, IngestError> {
    read_csv_with(bytes, path, &ColumnMap::default())
}

/// [`read_csv`] with explicit column names (`--columns`) for some fields; the others by alias.
///
/// ```
/// use anyd_regions::{columns::{ColumnMap, TRACE_COLUMNS}, ingest::read_csv_with};
/// let csv = b"Breite,Laenge,Zeit\n52.5,13.4,2020-01-01T01:00:00+01:00\n";
/// let map = ColumnMap::parse("lat=Breite,lon=Laenge,time=Zeit", &TRACE_COLUMNS).unwrap();
/// let file = read_csv_with(csv, "b.csv".as_ref(), &map).unwrap();
/// assert_eq!(file.segments[0][0].time, 1577836800.0);
/// ```
pub fn read_csv_with(
    bytes: &[u8],
    path: &Path,
    columns: &ColumnMap,
) -> Result<TraceFile, IngestError> {
    let mut reader = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .from_reader(bytes);
    let csv_err = |e: csv::Error| {
        let line = e.position().map(|p| p.line()).unwrap_or(1);
        IngestError::Malformed {
            path: path.to_path_buf(),
            line,
            problem: format!("malformed CSV: {e}"),
        }
    };
    let headers = reader.headers().map_err(csv_err)?.clone();
    let header: Vec<&str> = headers.iter().collect();
    let columns_err = |source| IngestError::Columns {
        path: path.to_path_buf(),
        source,
    };
    let found = columns::resolve(&TRACE_COLUMNS, &header, columns).map_err(columns_err)?;
    found.require(&["lat", "lon"]).map_err(columns_err)?;
    let (Some(lat_col), Some(lon_col)) = (found.index("lat"), found.index("lon")) else {
        unreachable!("required above");
    };
    let (lat_name, lon_name) = (
        found.header()[lat_col].clone(),
        found.header()[lon_col].clone(),
    );
    let time_name = found.column("time").unwrap_or("time").to_string();
    let (time_col, track_col) = (found.index("time"), found.index("track"));
    let mut file = TraceFile::default();
    let mut track_index: HashMap<String, usize> = HashMap::new();
    let mut record = csv::StringRecord::new();
    while reader.read_record(&mut record).map_err(csv_err)? {
        let line = record.position().map(|p| p.line()).unwrap_or(0);
        let malformed = |problem: String| IngestError::Malformed {
            path: path.to_path_buf(),
            line,
            problem,
        };
        let number = |col: usize, name: &str| -> Result<f64, IngestError> {
            let text = record.get(col).unwrap_or("");
            text.parse::<f64>()
                .map_err(|_| malformed(format!("{name} {text:?} is not a number")))
        };
        let (lat, lon) = (number(lat_col, &lat_name)?, number(lon_col, &lon_name)?);
        let time = match time_col.and_then(|c| record.get(c)).unwrap_or("") {
            "" => f64::NAN,
            text => parse_time(text).ok_or_else(|| {
                malformed(format!(
                    "{time_name} {text:?} is neither unix seconds nor an ISO 8601 time with an offset"
                ))
            })?,
        };
        file.read += 1;
        if !is_valid(lat, lon) {
            file.invalid += 1;
            continue;
        }
        let track = track_col.and_then(|c| record.get(c)).unwrap_or("");
        let next = track_index.len();
        let i = *track_index.entry(track.to_string()).or_insert(next);
        if i == file.segments.len() {
            file.segments.push(Vec::new());
        }
        file.segments[i].push(TracePoint { lat, lon, time });
    }
    Ok(file)
}

/// The trace files of a city directory, sorted by name: `*.gpx` and `*.csv`, not hidden.
pub fn trace_files(dir: &Path) -> Result<Vec<PathBuf>, IngestError> {
    let io = |source| IngestError::Io {
        path: dir.to_path_buf(),
        source,
    };
    let mut files = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(io)? {
        let path = entry.map_err(io)?.path();
        let name = path.file_name().unwrap_or_default().to_string_lossy();
        if name.starts_with('.') || !path.is_file() {
            continue;
        }
        let ext = path
            .extension()
            .map(|e| e.to_string_lossy().to_ascii_lowercase());
        match ext.as_deref() {
            Some("gpx") | Some("csv") => files.push(path),
            _ if name == "fetch.json" => {}
            _ => tracing::warn!("skipping {}: not a .gpx or .csv file", path.display()),
        }
    }
    files.sort();
    Ok(files)
}

/// The city subdirectories of a traces directory, sorted; a subdirectory that is not a known
/// city code is an error naming it.
pub fn city_dirs(dir: &Path, known: &[&str]) -> Result<Vec<String>, IngestError> {
    let io = |source| IngestError::Io {
        path: dir.to_path_buf(),
        source,
    };
    let mut codes = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(io)? {
        let path = entry.map_err(io)?.path();
        let name = path
            .file_name()
            .unwrap_or_default()
            .to_string_lossy()
            .into_owned();
        if name.starts_with('.') || !path.is_dir() {
            continue;
        }
        if !known.contains(&name.as_str()) {
            return Err(IngestError::UnknownCityDir {
                dir: dir.to_path_buf(),
                name,
                known: known.join(", "),
            });
        }
        codes.push(name);
    }
    codes.sort();
    Ok(codes)
}

/// Reads one trace file (by extension) and returns it with its [`Input`] record.
pub fn read_trace_file(path: &Path, name: &str) -> Result<(TraceFile, Input), IngestError> {
    read_trace_file_with(path, name, &ColumnMap::default())
}

/// [`read_trace_file`] with explicit CSV column names (unused for GPX).
pub fn read_trace_file_with(
    path: &Path,
    name: &str,
    columns: &ColumnMap,
) -> Result<(TraceFile, Input), IngestError> {
    let bytes = std::fs::read(path).map_err(|source| IngestError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let is_gpx = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("gpx"));
    let file = if is_gpx {
        read_gpx(&bytes, path)?
    } else {
        read_csv_with(&bytes, path, columns)?
    };
    let input = Input {
        file: name.to_string(),
        points: file.read,
        sha256: format!("sha256:{}", hex::encode(Sha256::digest(&bytes))),
    };
    Ok((file, input))
}

/// Reads all traces of `city` from `traces_dir/<CODE>/`, dropping (and counting) points outside
/// the city's extent. A missing city directory gives no points (the caller decides if that is
/// an error).
///
/// ```
/// use anyd_regions::{city::CityTable, default_data_dir, ingest::read_city};
/// let data = default_data_dir();
/// let table = CityTable::load(&data.join("cities.toml")).unwrap();
/// let den = read_city(&data.join("traces"), table.get("DEN").unwrap()).unwrap();
/// let c = den.counts;
/// assert_eq!(c.read, c.used + c.outside + c.invalid);
/// assert_eq!(c.used as usize, den.len());
/// ```
pub fn read_city(traces_dir: &Path, city: &CityEntry) -> Result<CityTraces, IngestError> {
    read_city_with(traces_dir, city, &ColumnMap::default())
}

/// [`read_city`] with explicit CSV column names (`--columns`), applied to every CSV file.
pub fn read_city_with(
    traces_dir: &Path,
    city: &CityEntry,
    columns: &ColumnMap,
) -> Result<CityTraces, IngestError> {
    let dir = traces_dir.join(&city.code);
    let mut traces = CityTraces {
        code: city.code.clone(),
        ..Default::default()
    };
    if !dir.is_dir() {
        return Ok(traces);
    }
    for path in trace_files(&dir)? {
        let name = format!(
            "{}/{}",
            city.code,
            path.file_name().unwrap_or_default().to_string_lossy()
        );
        let (file, input) = read_trace_file_with(&path, &name, columns)?;
        traces.counts.read += file.read;
        traces.counts.invalid += file.invalid;
        for segment in file.segments {
            let before = segment.len();
            let kept: Vec<TracePoint> = segment
                .into_iter()
                .filter(|p| city.extent.contains(p.lat, p.lon))
                .collect();
            traces.counts.outside += (before - kept.len()) as u64;
            traces.counts.used += kept.len() as u64;
            if !kept.is_empty() {
                traces.segments.push(kept);
            }
        }
        traces.inputs.push(input);
    }
    Ok(traces)
}

#[cfg(test)]
mod tests {
    use super::*;

    const GPX10: &str = r#"<?xml version="1.0" encoding="UTF-8"?>
<gpx version="1.0" creator="test">
<trk><trkseg>
<trkpt lat="25.7" lon="-80.2"></trkpt>
<trkpt lat="25.8" lon="-80.3"></trkpt>
</trkseg><trkseg>
<trkpt lat="inf" lon="-80.3"></trkpt>
<trkpt lat="25.9" lon="181"></trkpt>
<trkpt lat="-91" lon="0"></trkpt>
<trkpt lat="25.75" lon="-80.25"><ele>3</ele><time>2014-05-10T07:20:55Z</time></trkpt>
</trkseg></trk>
<wpt lat="1" lon="1"></wpt>
</gpx>
"#;

    #[test]
    fn gpx_keeps_segments_and_counts_invalid() {
        let f = read_gpx(GPX10.as_bytes(), Path::new("t.gpx")).unwrap();
        assert_eq!(f.read, 6);
        assert_eq!(f.invalid, 3);
        assert_eq!(f.segments.len(), 2);
        assert_eq!(f.segments[1][0].time(), Some(1_399_706_455.0));
        assert_eq!(f.segments[0][0].time(), None);
    }

    #[test]
    fn truncated_gpx_names_file_and_line() {
        let cut = &GPX10[..GPX10.find("<trkpt lat=\"-91\"").unwrap() + 8];
        let err = read_gpx(cut.as_bytes(), Path::new("cut.gpx")).unwrap_err();
        match err {
            IngestError::Malformed { path, line, .. } => {
                assert_eq!(path, Path::new("cut.gpx"));
                assert_eq!(line, 9);
            }
            other => panic!("unexpected {other}"),
        }
    }

    #[test]
    fn gpx_errors_name_the_line() {
        let bad = GPX10.replace(
            "lon=\"-80.3\"></trkpt>\n</trkseg>",
            "lon=\"west\"></trkpt>\n</trkseg>",
        );
        let err = read_gpx(bad.as_bytes(), Path::new("b.gpx"))
            .unwrap_err()
            .to_string();
        assert!(
            err.starts_with("b.gpx: line 5:") && err.contains("\"west\""),
            "{err}"
        );
        let bad = GPX10.replace("2014-05-10T07:20:55Z", "soon");
        let err = read_gpx(bad.as_bytes(), Path::new("b.gpx"))
            .unwrap_err()
            .to_string();
        assert!(
            err.starts_with("b.gpx: line 10:") && err.contains("RFC 3339"),
            "{err}"
        );
        let bad = GPX10.replace("version=\"1.0\" creator", "version=\"2.0\" creator");
        let err = read_gpx(bad.as_bytes(), Path::new("b.gpx"))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("line 2") && err.contains("not 1.0 or 1.1"),
            "{err}"
        );
        let mismatched = GPX10.replace("</trkseg><trkseg>", "</trk><trkseg>");
        let err = read_gpx(mismatched.as_bytes(), Path::new("m.gpx"))
            .unwrap_err()
            .to_string();
        assert!(err.starts_with("m.gpx: line 6: malformed XML"), "{err}");
    }

    #[test]
    fn csv_times_and_errors() {
        let text =
            "lon,lat,time\n-80.1,25.7,2018-05-09T18:13:56Z\n-80.1,NaN,\n-80.1,25.7,1525889636\n";
        let f = read_csv(text.as_bytes(), Path::new("a.csv")).unwrap();
        assert_eq!((f.read, f.invalid), (3, 1));
        assert_eq!(f.segments[0][0].time, f.segments[0][1].time);
        let err = read_csv(b"x,y\n1,2\n", Path::new("h.csv"))
            .unwrap_err()
            .to_string();
        assert_eq!(
            err,
            "h.csv: no latitude or longitude column (columns: \"x\", \"y\"); name them with --columns lat=<column>,lon=<column>"
        );
        let err = read_csv(b"lat,lon,time\n1,2,noon\n", Path::new("t.csv"))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("t.csv: line 2") && err.contains("\"noon\""),
            "{err}"
        );
        let err = read_csv(b"lat,lon\n1,2\n3\n", Path::new("r.csv"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("r.csv: line 3"), "{err}");
    }

    fn lens(f: &TraceFile) -> Vec<usize> {
        f.segments.iter().map(Vec::len).collect()
    }

    #[test]
    fn csv_latitude_longitude_timestamp_trip_id() {
        let text = "Latitude,Longitude,timestamp,trip_id,speed_mph\n\
                    25.70,-80.20,1525889636,t1,30\n\
                    25.71,-80.21,1525889637,t2,31\n\
                    25.72,-80.22,1525889638,t1,32\n";
        let f = read_csv(text.as_bytes(), Path::new("a.csv")).unwrap();
        assert_eq!(f.read, 3);
        assert_eq!(lens(&f), [2, 1]);
        assert_eq!(f.segments[0][1].lat, 25.72);
        assert_eq!(f.segments[0][1].lon, -80.22);
        assert_eq!(f.segments[0][1].time(), Some(1_525_889_638.0));
    }

    #[test]
    fn csv_lat_lng_lat_deg_and_bom() {
        for header in [
            "Lat,Lng",
            "lat_deg,lon_deg",
            "\u{feff}latitude,LONG",
            " LAT , Lng ",
        ] {
            let text = format!("{header}\n25.7,-80.2\n");
            let f = read_csv(text.as_bytes(), Path::new("a.csv")).unwrap();
            assert_eq!(lens(&f), [1], "{header}");
            let p = f.segments[0][0];
            assert_eq!((p.lat, p.lon, p.time()), (25.7, -80.2, None), "{header}");
        }
        // The BOM is dropped before matching (the csv crate keeps it in the first header).
        let f = read_csv(b"\xef\xbb\xbflat,lon\n1,2\n", Path::new("bom.csv")).unwrap();
        assert_eq!((f.segments[0][0].lat, f.segments[0][0].lon), (1.0, 2.0));
    }

    #[test]
    fn csv_capture_time_iso8601_with_offsets() {
        let text = "lat,lon,capture_time,journey_id\n\
                    25.7,-80.2,2018-05-09T20:13:56+02:00,j\n\
                    25.7,-80.2,2018-05-09 13:13:56-05:00,j\n\
                    25.7,-80.2,2018-05-09T18:13:56.500Z,j\n\
                    25.7,-80.2,2018-05-09T20:13:56+0200,j\n\
                    25.7,-80.2,,j\n";
        let f = read_csv(text.as_bytes(), Path::new("c.csv")).unwrap();
        let times: Vec<Option<f64>> = f.segments[0].iter().map(TracePoint::time).collect();
        let t = 1_525_889_636.0;
        assert_eq!(times, [Some(t), Some(t), Some(t + 0.5), Some(t), None]);
        let err = read_csv(
            b"lat,lon,capture_time\n1,2,2018-05-09T20:13:56\n",
            Path::new("c.csv"),
        )
        .unwrap_err()
        .to_string();
        assert!(
            err.starts_with("c.csv: line 2: capture_time \"2018-05-09T20:13:56\"")
                && err.contains("with an offset"),
            "{err}"
        );
    }

    #[test]
    fn csv_header_problems_name_the_file_and_the_columns() {
        let err = read_csv(b"lat,lon,latitude\n1,2,3\n", Path::new("d.csv"))
            .unwrap_err()
            .to_string();
        assert!(
            err.starts_with("d.csv: columns \"lat\" and \"latitude\" both")
                && err.contains("--columns lat=<column>"),
            "{err}"
        );
        let err = read_csv(b"Latitude_x,Lng,ts\n1,2,3\n", Path::new("traces/MIA/a.csv"))
            .unwrap_err()
            .to_string();
        assert_eq!(
            err,
            "traces/MIA/a.csv: no latitude column (columns: \"Latitude_x\", \"Lng\", \"ts\"); name it with --columns lat=<column>"
        );
    }

    #[test]
    fn csv_explicit_columns() {
        let text = "Latitude_x,Lng,ts,vehicle_id,trip_id\n\
                    25.7,-80.2,1,v,a\n25.8,-80.3,2,v,b\n";
        let map = ColumnMap::parse("lat=Latitude_x,track=trip_id", &TRACE_COLUMNS).unwrap();
        let f = read_csv_with(text.as_bytes(), Path::new("e.csv"), &map).unwrap();
        assert_eq!(lens(&f), [1, 1]);
        assert_eq!(f.segments[1][0].time(), Some(2.0));
        // Without track=…, the trip is the track (not the vehicle).
        let map = ColumnMap::parse("lat=Latitude_x", &TRACE_COLUMNS).unwrap();
        let f = read_csv_with(text.as_bytes(), Path::new("e.csv"), &map).unwrap();
        assert_eq!(lens(&f), [1, 1]);
        let map = ColumnMap::parse("lat=Breite", &TRACE_COLUMNS).unwrap();
        let err = read_csv_with(text.as_bytes(), Path::new("e.csv"), &map)
            .unwrap_err()
            .to_string();
        assert_eq!(
            err,
            "e.csv: --columns lat=Breite: no column \"Breite\" in the header (columns: \"Latitude_x\", \"Lng\", \"ts\", \"vehicle_id\", \"trip_id\")"
        );
        // Values are named by their column in errors.
        let bad = "Latitude_x,Lng\nnorth,1\n";
        let map = ColumnMap::parse("lat=Latitude_x", &TRACE_COLUMNS).unwrap();
        let err = read_csv_with(bad.as_bytes(), Path::new("e.csv"), &map)
            .unwrap_err()
            .to_string();
        assert_eq!(err, "e.csv: line 2: Latitude_x \"north\" is not a number");
    }

    #[test]
    fn gpx_with_garmin_and_strava_extensions() {
        let gpx = r#"<?xml version="1.0" encoding="UTF-8"?>
<gpx creator="StravaGPX" version="1.1" xmlns="http://www.topografix.com/GPX/1/1"
     xmlns:gpxtpx="http://www.garmin.com/xmlschemas/TrackPointExtension/v1"
     xmlns:gpxx="http://www.garmin.com/xmlschemas/GpxExtensions/v3">
 <metadata><time>2020-05-01T07:00:00Z</time></metadata>
 <trk>
  <name>Morning Drive</name>
  <type>driving</type>
  <extensions><gpxx:TrackExtension><gpxx:DisplayColor>Red</gpxx:DisplayColor></gpxx:TrackExtension></extensions>
  <trkseg>
   <trkpt lat="25.7700" lon="-80.1900">
    <ele>2.0</ele>
    <time>2020-05-01T07:00:01Z</time>
    <extensions>
     <gpxtpx:TrackPointExtension>
      <gpxtpx:atemp>27</gpxtpx:atemp>
      <gpxtpx:hr>140</gpxtpx:hr>
      <gpxtpx:cad>80</gpxtpx:cad>
     </gpxtpx:TrackPointExtension>
     <power>210</power>
    </extensions>
   </trkpt>
   <trkpt lat="25.7710" lon="-80.1910">
    <time>2020-05-01T07:00:02Z</time>
    <extensions><gpxtpx:TrackPointExtension><gpxtpx:hr>141</gpxtpx:hr></gpxtpx:TrackPointExtension></extensions>
   </trkpt>
  </trkseg>
 </trk>
</gpx>
"#;
        let f = read_gpx(gpx.as_bytes(), Path::new("strava.gpx")).unwrap();
        assert_eq!((f.read, f.invalid), (2, 0));
        assert_eq!(lens(&f), [2]);
        let p = f.segments[0][1];
        assert_eq!(
            (p.lat, p.lon, p.time()),
            (25.771, -80.191, Some(1_588_316_402.0))
        );
    }
}
