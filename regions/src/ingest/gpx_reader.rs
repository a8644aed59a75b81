//! GPX 1.0/1.1 → [`TraceFile`], in one streaming `xml-rs` pass (see the module docs for why).

use std::path::Path;

use xml::common::Position;
use xml::reader::{ParserConfig, XmlEvent};

use anyd_io::parse_time;

use super::{IngestError, TraceFile, TracePoint};
use crate::coord::valid_lat_lon;

/// Reads one GPX (1.0 or 1.1) file's bytes. `path` is only used in errors.
///
/// ```
/// use anyd_regions::read_gpx;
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
                        if !valid_lat_lon(p.lat, p.lon) {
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ingest::lens;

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
