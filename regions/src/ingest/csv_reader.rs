//! CSV → [`TraceFile`]: columns found by alias or `--columns`, tracks by id.

use std::collections::HashMap;
use std::path::Path;

use anyd_io::{parse_time, ColumnMap, TRACE_COLUMNS};

use super::{IngestError, TraceFile, TracePoint};
use crate::coord::valid_lat_lon;

/// Reads one CSV file's bytes: a header naming lat and lon columns, optionally time and track
/// (any column order, extra columns ignored; the names `lat,lon,time,track` or their aliases, see
/// [`anyd_io::resolve_columns`]); times unix seconds or ISO 8601 with an offset ([`parse_time`]),
/// may be empty; rows with the same track form one segment (in row order), tracks in order of
/// first appearance.
///
/// ```
/// use anyd_regions::read_csv;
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
/// use anyd_io::{ColumnMap, TRACE_COLUMNS};
/// use anyd_regions::read_csv_with;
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
    let found = anyd_io::resolve_columns(&TRACE_COLUMNS, &header, columns).map_err(columns_err)?;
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
        if !valid_lat_lon(lat, lon) {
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ingest::lens;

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
}
