//! A traces directory (`DIR/<CODE>/*.gpx|*.csv`) → its cities, their trace files, and one
//! city's points within its extent.

use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

use super::{read_csv_with, read_gpx, CityTraces, IngestError, TraceFile, TracePoint};
use crate::city::{CityEntry, UnknownCity};
use crate::fetch::FETCH_MANIFEST_FILE;
use crate::map::InputFile;
use anyd_io::ColumnMap;

/// Every valid point of city `code`'s trace files under `root`: those of `root/<CODE>/`, or when
/// there is no such directory, of `root` itself; none when `root` is no directory. For drawing
/// (`regions map`, the map page), where file boundaries and times do not matter.
///
/// ```
/// let root = anyd_io::default_data_dir().join("traces");
/// let points = anyd_regions::city_trace_points(&root, "MIA").unwrap();
/// assert!(points.len() > 100);
/// assert!(anyd_regions::city_trace_points(&root.join("none"), "MIA").unwrap().is_empty());
/// ```
pub fn city_trace_points(root: &Path, code: &str) -> Result<Vec<crate::map::LatLon>, IngestError> {
    let city_dir = root.join(code);
    let dir = if city_dir.is_dir() {
        city_dir
    } else if root.is_dir() {
        root.to_path_buf()
    } else {
        return Ok(Vec::new());
    };
    let mut points = Vec::new();
    for path in trace_files(&dir)? {
        let name = path.display().to_string();
        let (file, _) = read_trace_file(&path, &name)?;
        points.extend(file.segments.iter().flatten().map(|p| crate::map::LatLon {
            lat: p.lat,
            lon: p.lon,
        }));
    }
    Ok(points)
}

/// The trace files of a city directory, sorted by name: `*.gpx` and `*.csv`, not hidden.
pub fn trace_files(dir: &Path) -> Result<Vec<PathBuf>, IngestError> {
    let mut files = Vec::new();
    for (path, name) in visible_entries(dir)? {
        if !path.is_file() {
            continue;
        }
        let ext = path
            .extension()
            .map(|e| e.to_string_lossy().to_ascii_lowercase());
        match ext.as_deref() {
            Some("gpx") | Some("csv") => files.push(path),
            _ if name == FETCH_MANIFEST_FILE => {}
            _ => tracing::warn!("skipping {}: not a .gpx or .csv file", path.display()),
        }
    }
    files.sort();
    Ok(files)
}

/// The city subdirectories of a traces directory, sorted; a subdirectory that is not a known
/// city code is an error naming it.
pub fn city_dirs(dir: &Path, known: &[&str]) -> Result<Vec<String>, IngestError> {
    let mut codes = Vec::new();
    for (path, name) in visible_entries(dir)? {
        if !path.is_dir() {
            continue;
        }
        if !known.contains(&name.as_str()) {
            return Err(IngestError::UnknownCityDir {
                dir: dir.to_path_buf(),
                city: UnknownCity::new(&name, known.iter().copied()),
            });
        }
        codes.push(name);
    }
    codes.sort();
    Ok(codes)
}

/// The entries of `dir` that are not hidden (no leading `.`), with their names, in directory
/// order.
fn visible_entries(dir: &Path) -> Result<Vec<(PathBuf, String)>, IngestError> {
    let io = |source| IngestError::Io {
        path: dir.to_path_buf(),
        source,
    };
    let mut entries = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(io)? {
        let path = entry.map_err(io)?.path();
        let name = path
            .file_name()
            .unwrap_or_default()
            .to_string_lossy()
            .into_owned();
        if !name.starts_with('.') {
            entries.push((path, name));
        }
    }
    Ok(entries)
}

/// Reads one trace file (by extension) and returns it with its [`InputFile`] record.
pub fn read_trace_file(path: &Path, name: &str) -> Result<(TraceFile, InputFile), IngestError> {
    read_trace_file_with(path, name, &ColumnMap::default())
}

/// [`read_trace_file`] with explicit CSV column names (unused for GPX).
pub fn read_trace_file_with(
    path: &Path,
    name: &str,
    columns: &ColumnMap,
) -> Result<(TraceFile, InputFile), IngestError> {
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
    let input = InputFile {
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
/// use anyd_io::default_data_dir;
/// use anyd_regions::{read_city, CityTable};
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
