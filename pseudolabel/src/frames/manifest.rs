//! Manifests, JSONL or CSV, read line by line into the order.

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::sync::Arc;

use anyd_io::{resolve_columns, ColumnMap, MANIFEST_COLUMNS};

use super::order::{ext_of, Entry, Found, OrderBuilder, Series};
use super::FramesError;

pub(super) fn read_manifest(
    path: &Path,
    order: &mut OrderBuilder,
    columns: &ColumnMap,
) -> Result<(), FramesError> {
    let base: Arc<Path> = Arc::from(path.parent().unwrap_or(Path::new(".")));
    let file = std::fs::File::open(path).map_err(|source| FramesError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    if ext_of(&path.to_string_lossy()) == "csv" {
        read_csv_manifest(file, path, &base, order, columns)?;
    } else {
        for (i, line) in BufReader::new(file).lines().enumerate() {
            let line = line.map_err(|source| FramesError::Read {
                path: path.to_path_buf(),
                source,
            })?;
            if line.trim().is_empty() {
                continue;
            }
            match serde_json::from_str::<Entry>(&line) {
                Ok(entry) => order.push(&base, path, i + 1, entry)?,
                Err(e) => order.push_unusable(
                    path,
                    i + 1,
                    Found::in_json(&line),
                    format!("not a manifest JSON object: {e}"),
                ),
            }
        }
    }
    Ok(())
}

/// A CSV manifest: the header's columns are found by alias or `columns` ([`MANIFEST_COLUMNS`]),
/// and speeds in other units (`speed_mph`, `speed_kmh`, …) converted to m/s.
fn read_csv_manifest(
    file: std::fs::File,
    path: &Path,
    base: &Arc<Path>,
    order: &mut OrderBuilder,
    columns: &ColumnMap,
) -> Result<(), FramesError> {
    let error = |line: usize, problem: String| FramesError::Manifest {
        path: path.to_path_buf(),
        line,
        problem,
    };
    // Flexible: a row with too few or too many cells is read, and fails alone if it lacks a field.
    let mut reader = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .flexible(true)
        .from_reader(file);
    let header = reader
        .headers()
        .map_err(|e| error(1, e.to_string()))?
        .clone();
    let names: Vec<&str> = header.iter().collect();
    let found = resolve_columns(&MANIFEST_COLUMNS, &names, columns)
        .and_then(|found| found.require(&["path", "city"]).map(|()| found))
        .map_err(|e| error(1, e.to_string()))?;
    // Each found column under its field's name, the others under none (so they are ignored).
    let mut canonical = vec![""; names.len()];
    for field in MANIFEST_COLUMNS.fields {
        if let Some(i) = found.index(field.key) {
            canonical[i] = field.key;
        }
    }
    let headers = csv::StringRecord::from(canonical);
    reader.set_headers(headers.clone());
    let byte_headers = headers.as_byte_record().clone();
    let speed_scale = found.get("speed").map_or(1.0, |f| f.scale);
    for (i, row) in reader.byte_records().enumerate() {
        // Only reading the file can fail here; a row whose cells are not an entry (bad UTF-8
        // included) fails alone.
        let row = row.map_err(|e| error(i + 2, e.to_string()))?;
        match row.deserialize::<Entry>(Some(&byte_headers)) {
            Ok(mut entry) => {
                if let Some(Series::One(v)) = entry.speed.as_mut() {
                    *v *= speed_scale;
                }
                order.push(base, path, i + 2, entry)?;
            }
            Err(e) => {
                order.push_unusable(path, i + 2, Found::in_csv(&row, &headers), e.to_string());
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod csv_manifest_tests {
    use super::*;
    use crate::frames::{work_order, Source, VideoOptions, WorkItem};

    fn items(name: &str, text: &str, columns: &str) -> Result<Vec<WorkItem>, FramesError> {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(name);
        std::fs::write(&path, text).unwrap();
        let columns = match columns {
            "" => ColumnMap::default(),
            spec => ColumnMap::parse(spec, &MANIFEST_COLUMNS).unwrap(),
        };
        work_order(
            &[Source::Manifest(path)],
            &VideoOptions::default(),
            &columns,
        )
    }

    #[test]
    fn latitude_lng_speed_mph_are_read_and_converted_to_m_s() {
        let text = "\u{feff}Path,City,latitude,lng,speed_mph,capture_time\n\
                    a.jpg,MIA,25.77,-80.19,30,2018-05-09T20:13:56+02:00\n\
                    b.jpg,PIT,,,,\n";
        let got = items("m.csv", text, "").unwrap();
        assert_eq!(got.len(), 2);
        let a = &got[0];
        assert_eq!((a.source.as_str(), &*a.city), ("a.jpg", "MIA"));
        assert_eq!((a.lat, a.lon), (Some(25.77), Some(-80.19)));
        assert!((a.speed.unwrap() - 13.4112).abs() < 1e-9, "{:?}", a.speed);
        assert_eq!(a.timestamp, Some(1_525_889_636.0));
        assert_eq!(
            (got[1].lat, got[1].speed, got[1].timestamp),
            (None, None, None)
        );
        // km/h and plain m/s.
        let got = items("k.csv", "path,city,speed_kmh\na.jpg,MIA,36\n", "").unwrap();
        assert!((got[0].speed.unwrap() - 10.0).abs() < 1e-9);
        let got = items("s.csv", "path,city,speed\na.jpg,MIA,36\n", "").unwrap();
        assert_eq!(got[0].speed, Some(36.0));
    }

    #[test]
    fn csv_manifest_columns_flag_and_header_errors() {
        let text = "file_name,town,y,x,v\na.jpg,MIA,25.77,-80.19,72\n";
        let got = items("m.csv", text, "city=town,lat=y,lon=x,speed_kmh=v").unwrap();
        assert_eq!(
            (&*got[0].city, got[0].lat, got[0].lon),
            ("MIA", Some(25.77), Some(-80.19))
        );
        assert!((got[0].speed.unwrap() - 20.0).abs() < 1e-9);
        let err = items("m.csv", text, "").unwrap_err().to_string();
        assert!(
            err.ends_with("m.csv:1: no city column (columns: \"file_name\", \"town\", \"y\", \"x\", \"v\"); name it with --columns city=<column>"),
            "{err}"
        );
        let err = items("m.csv", "path,city,lat,latitude\n", "")
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("\"lat\" and \"latitude\" both look like the latitude"),
            "{err}"
        );
        let err = items("m.csv", text, "city=Stadt").unwrap_err().to_string();
        assert!(
            err.contains("--columns city=Stadt: no column \"Stadt\""),
            "{err}"
        );
    }

    #[test]
    fn a_bad_row_fails_alone_and_the_rest_are_read() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.csv");
        let mut text = b"path,city,speed\na.jpg,MIA,3\nb.jpg\nc.jpg,MIA,fast\n".to_vec();
        text.extend_from_slice(b"d\xff.jpg,MIA,1\ne.jpg,PIT,2,extra\n");
        std::fs::write(&path, text).unwrap();
        let got = work_order(
            &[Source::Manifest(path.clone())],
            &VideoOptions::default(),
            &ColumnMap::default(),
        )
        .unwrap();
        let kinds: Vec<(&str, Option<&str>)> = got
            .iter()
            .map(|i| match &i.kind {
                crate::frames::FrameKind::Broken { reason } => {
                    (i.id.as_str(), Some(reason.as_str()))
                }
                _ => (i.id.as_str(), None),
            })
            .collect();
        assert_eq!(kinds.len(), 5, "{kinds:?}");
        assert_eq!(kinds[0], ("a.jpg", None));
        assert!(
            kinds[1]
                .1
                .unwrap()
                .ends_with("m.csv:3: b.jpg: has no `city`"),
            "{kinds:?}"
        );
        assert_eq!(kinds[1].0, "b.jpg");
        assert!(
            kinds[2].1.unwrap().contains("\"fast\" is not a number"),
            "{kinds:?}"
        );
        assert!(kinds[3].1.unwrap().contains("m.csv:5:"), "{kinds:?}");
        assert_eq!(kinds[4], ("e.jpg", None));
    }

    #[test]
    fn jsonl_keys_are_not_aliased() {
        let text = "{\"path\": \"a.jpg\", \"city\": \"MIA\", \"latitude\": 25.77, \"lat\": 1.5, \"speed_mph\": 30}\n";
        let got = items("m.jsonl", text, "").unwrap();
        assert_eq!((got[0].lat, got[0].speed), (Some(1.5), None));
    }
}
