//! CSV column names as real exports spell them, and explicit `--columns` mappings.
//!
//! The one alias table of anyd: the trace CSVs of `anyd regions build` ([`TRACE_COLUMNS`]) and the
//! frame manifests of `anyd pseudolabel run` ([`MANIFEST_COLUMNS`]) both find their columns here.
//! A header name matches an alias after [`normalise`]: surrounding whitespace and a UTF-8 BOM are
//! dropped, ASCII letters compared case-insensitively, and spaces and hyphens read as `_`, so
//! `Latitude`, ` LAT ` and `lat-deg` all match. Two columns matching the same field is an error
//! (which one is meant is a guess); `--columns FIELD=COLUMN,...` ([`ColumnMap`]) names a field's
//! column explicitly, overriding the aliases for the fields it names.
//!
//! | field | also recognised |
//! |-------|-----------------|
//! | `lat` | `latitude`, `lat_deg`, `latitude_deg`, `lat_degrees`, `gps_lat`, `gps_latitude` |
//! | `lon` | `lng`, `long`, `longitude`, `lon_deg`, `lng_deg`, `longitude_deg`, `lon_degrees`, `gps_lon`, `gps_lng`, `gps_longitude` |
//! | `time` (traces), `timestamp` (manifests) | `time`, `timestamp`, `ts`, `datetime`, `date_time`, `capture_time`, `captured_at`, `recorded_at`, `gps_time`, `time_utc`, `timestamp_utc`, `unix_time` |
//! | `track` (traces; several matches: the first in this order) | `track_id`, `segment`, `segment_id`, `trip`, `trip_id`, `journey`, `journey_id`, `vehicle_id` |
//! | `speed` (manifests, m/s) | `speed_ms`, `speed_mps`, `speed_m_s`; converted: `speed_mph` (× 0.44704), `speed_kmh`, `speed_kph`, `speed_km_h` (÷ 3.6) |
//! | `path`, `city`, `command`, `id`, `video`, `fps` (manifests) | `file`, `file_path`, `filename`, `file_name`, `image`, `image_path`, `frame_path`; `city_code`; `cmd`; `frame_id`, `image_id`; `video_id`; `frame_rate`, `framerate` |
//!
//! ```
//! use anyd_regions::columns::{resolve, ColumnMap, TRACE_COLUMNS};
//! let header = ["\u{feff}Latitude", "Lng", "capture_time", "trip_id"];
//! let found = resolve(&TRACE_COLUMNS, &header, &ColumnMap::default()).unwrap();
//! assert_eq!((found.index("lat"), found.index("lon")), (Some(0), Some(1)));
//! assert_eq!((found.index("time"), found.index("track")), (Some(2), Some(3)));
//!
//! // Odd names: map them explicitly.
//! let header = ["Latitude_x", "Longitude_x", "ts"];
//! let err = resolve(&TRACE_COLUMNS, &header, &ColumnMap::default()).unwrap().require(&["lat", "lon"]);
//! assert!(err.unwrap_err().to_string().contains("--columns lat=<column>,lon=<column>"));
//! let map = ColumnMap::parse("lat=Latitude_x,lon=Longitude_x", &TRACE_COLUMNS).unwrap();
//! let found = resolve(&TRACE_COLUMNS, &header, &map).unwrap();
//! assert_eq!((found.index("lat"), found.index("lon"), found.index("time")), (Some(0), Some(1), Some(2)));
//! ```

use std::collections::BTreeMap;
use std::fmt;

/// One field a CSV reader looks for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Field {
    /// Canonical name, also the key in `--columns` (`lat`).
    pub key: &'static str,
    /// What the field is, in messages (`latitude`).
    pub noun: &'static str,
    /// Header names that mean this field, normalised ([`normalise`]), the key included.
    pub aliases: &'static [&'static str],
    /// Header names that mean this field in another unit, with the factor to the field's unit
    /// (`speed_kmh`: 1/3.6 to m/s). They are also accepted as `--columns` keys (`speed_kmh=v`).
    pub scaled: &'static [(&'static str, f64)],
    /// Whether `aliases` are in order of preference, so that several matching columns are not
    /// ambiguous: the track of a telematics export with `trip_id` and `vehicle_id` is the trip.
    pub ranked: bool,
}

/// The fields of one kind of CSV.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Schema {
    /// What is read, in messages.
    pub what: &'static str,
    pub fields: &'static [Field],
}

const LAT: &[&str] = &[
    "lat",
    "latitude",
    "lat_deg",
    "latitude_deg",
    "lat_degrees",
    "gps_lat",
    "gps_latitude",
];
const LON: &[&str] = &[
    "lon",
    "lng",
    "long",
    "longitude",
    "lon_deg",
    "lng_deg",
    "longitude_deg",
    "lon_degrees",
    "gps_lon",
    "gps_lng",
    "gps_longitude",
];
const TIME: &[&str] = &[
    "time",
    "timestamp",
    "ts",
    "datetime",
    "date_time",
    "capture_time",
    "captured_at",
    "recorded_at",
    "gps_time",
    "time_utc",
    "timestamp_utc",
    "unix_time",
];
/// Finest first: a segment is one continuous trace, a vehicle drives many trips.
const TRACK: &[&str] = &[
    "track",
    "track_id",
    "segment",
    "segment_id",
    "trip",
    "trip_id",
    "journey",
    "journey_id",
    "vehicle_id",
];
const MPH: f64 = 0.44704;
const KMH: f64 = 1.0 / 3.6;

const fn field(key: &'static str, noun: &'static str, aliases: &'static [&'static str]) -> Field {
    Field {
        key,
        noun,
        aliases,
        scaled: &[],
        ranked: false,
    }
}

/// Trace CSVs (`anyd regions build`): `lat` and `lon` required, `time` and `track` optional.
pub const TRACE_COLUMNS: Schema = Schema {
    what: "trace CSV",
    fields: &[
        field("lat", "latitude", LAT),
        field("lon", "longitude", LON),
        field("time", "time", TIME),
        Field {
            ranked: true,
            ..field("track", "track", TRACK)
        },
    ],
};

/// CSV frame manifests (`anyd pseudolabel run --manifest X.csv`); `speed` in m/s.
pub const MANIFEST_COLUMNS: Schema = Schema {
    what: "CSV manifest",
    fields: &[
        field(
            "path",
            "path",
            &[
                "path",
                "file",
                "file_path",
                "filename",
                "file_name",
                "image",
                "image_path",
                "frame_path",
            ],
        ),
        field("city", "city", &["city", "city_code"]),
        field("lat", "latitude", LAT),
        field("lon", "longitude", LON),
        Field {
            key: "speed",
            noun: "speed",
            aliases: &["speed", "speed_ms", "speed_mps", "speed_m_s"],
            scaled: &[
                ("speed_mph", MPH),
                ("speed_kmh", KMH),
                ("speed_kph", KMH),
                ("speed_km_h", KMH),
            ],
            ranked: false,
        },
        field("command", "command", &["command", "cmd"]),
        field("timestamp", "timestamp", TIME),
        field("id", "id", &["id", "frame_id", "image_id"]),
        field("video", "video", &["video", "video_id"]),
        field("fps", "frame rate", &["fps", "frame_rate", "framerate"]),
    ],
};

impl Schema {
    /// The field named `key`, or the field and factor of a unit key like `speed_kmh`.
    fn key(&self, key: &str) -> Option<(usize, Option<f64>)> {
        self.fields.iter().enumerate().find_map(|(i, f)| {
            if f.key == key {
                return Some((i, None));
            }
            f.scaled
                .iter()
                .find(|(name, _)| *name == key)
                .map(|(_, s)| (i, Some(*s)))
        })
    }

    fn keys(&self) -> String {
        let mut keys: Vec<&str> = Vec::new();
        for f in self.fields {
            keys.push(f.key);
            keys.extend(f.scaled.iter().map(|(n, _)| *n));
        }
        keys.join(", ")
    }

    /// Which field (and factor) a normalised header name is an alias of.
    fn alias(&self, name: &str) -> Option<(usize, f64)> {
        self.fields.iter().enumerate().find_map(|(i, f)| {
            if f.aliases.contains(&name) {
                return Some((i, 1.0));
            }
            f.scaled
                .iter()
                .find(|(n, _)| *n == name)
                .map(|(_, s)| (i, *s))
        })
    }
}

/// A header name as compared with the aliases: without a leading UTF-8 BOM and surrounding
/// whitespace, ASCII lowercase, spaces and hyphens as `_`.
///
/// ```
/// assert_eq!(anyd_regions::columns::normalise("\u{feff} Trip-ID "), "trip_id");
/// ```
pub fn normalise(name: &str) -> String {
    name.trim_start_matches('\u{feff}')
        .trim()
        .chars()
        .map(|c| match c {
            ' ' | '-' => '_',
            c => c.to_ascii_lowercase(),
        })
        .collect()
}

/// A header name as shown in messages: without the BOM and surrounding whitespace.
fn shown(name: &str) -> &str {
    name.trim_start_matches('\u{feff}').trim()
}

fn quoted(header: &[String]) -> String {
    header
        .iter()
        .map(|h| format!("{h:?}"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// `"a" and "b" both`, `"a", "b" and "c" all`.
fn several(columns: &[String]) -> String {
    let q: Vec<String> = columns.iter().map(|c| format!("{c:?}")).collect();
    match &q[..] {
        [] => String::new(),
        [one] => one.clone(),
        [rest @ .., last] => format!(
            "{} and {last} {}",
            rest.join(", "),
            if q.len() == 2 { "both" } else { "all" }
        ),
    }
}

fn missing(keys: &[&str], nouns: &[&str], header: &[String]) -> String {
    let flag: Vec<String> = keys.iter().map(|k| format!("{k}=<column>")).collect();
    format!(
        "no {} column (columns: {}); name {} with --columns {}",
        nouns.join(" or "),
        quoted(header),
        if keys.len() == 1 { "it" } else { "them" },
        flag.join(",")
    )
}

/// Why columns could not be mapped. Header problems are reported by the readers with the file.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ColumnError {
    #[error(
        "--columns: {entry:?} is not FIELD=COLUMN (e.g. --columns lat=Latitude,lon=Longitude)"
    )]
    Syntax { entry: String },
    #[error("--columns: unknown field {key:?} for a {what} (fields: {known})")]
    UnknownField {
        key: String,
        what: &'static str,
        known: String,
    },
    #[error("--columns: {key}= names no column")]
    EmptyColumn { key: String },
    #[error("--columns: the {key} field is given twice")]
    DuplicateField { key: String },
    #[error("--columns: column {column:?} is given for both {first} and {second}")]
    DuplicateColumn {
        column: String,
        first: String,
        second: String,
    },
    #[error("--columns {key}={column}: no column {column:?} in the header (columns: {})", quoted(.header))]
    NotInHeader {
        key: String,
        column: String,
        header: Vec<String>,
    },
    #[error("columns {} look like the {noun}; choose one with --columns {key}=<column>", several(.columns))]
    Ambiguous {
        key: &'static str,
        noun: &'static str,
        columns: Vec<String>,
    },
    #[error("{}", missing(.keys, .nouns, .header))]
    Missing {
        keys: Vec<&'static str>,
        nouns: Vec<&'static str>,
        header: Vec<String>,
    },
}

/// An explicit field → column mapping (`--columns lat=Latitude_x,lon=Lng`), checked against a
/// [`Schema`]'s fields. Empty (the default) means aliases only.
///
/// ```
/// use anyd_regions::columns::{ColumnMap, MANIFEST_COLUMNS, TRACE_COLUMNS};
/// let map = ColumnMap::parse(" lon = Lng , lat=Lat_x", &TRACE_COLUMNS).unwrap();
/// assert_eq!(map.to_string(), "lat=Lat_x,lon=Lng");
/// assert!(ColumnMap::parse("height=h", &TRACE_COLUMNS).is_err());
/// assert!(ColumnMap::parse("speed_kmh=v", &MANIFEST_COLUMNS).is_ok());
/// ```
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ColumnMap {
    /// (key as given, column), in schema field order.
    entries: Vec<(String, String)>,
}

impl ColumnMap {
    /// Parses `FIELD=COLUMN[,FIELD=COLUMN...]`; fields are the schema's keys (or a unit key like
    /// `speed_mph`), each at most once; a column at most once. Whitespace around names is dropped.
    pub fn parse(spec: &str, schema: &Schema) -> Result<ColumnMap, ColumnError> {
        let mut entries: Vec<(usize, String, String)> = Vec::new();
        for entry in spec.split(',') {
            let Some((key, column)) = entry.split_once('=') else {
                return Err(ColumnError::Syntax {
                    entry: entry.to_string(),
                });
            };
            let (key, column) = (key.trim(), column.trim());
            let Some((index, _)) = schema.key(key) else {
                return Err(if key.is_empty() {
                    ColumnError::Syntax {
                        entry: entry.to_string(),
                    }
                } else {
                    ColumnError::UnknownField {
                        key: key.to_string(),
                        what: schema.what,
                        known: schema.keys(),
                    }
                });
            };
            if column.is_empty() {
                return Err(ColumnError::EmptyColumn {
                    key: key.to_string(),
                });
            }
            if entries.iter().any(|(i, _, _)| *i == index) {
                return Err(ColumnError::DuplicateField {
                    key: schema.fields[index].key.to_string(),
                });
            }
            if let Some((_, first, _)) = entries.iter().find(|(_, _, c)| c == column) {
                return Err(ColumnError::DuplicateColumn {
                    column: column.to_string(),
                    first: first.clone(),
                    second: key.to_string(),
                });
            }
            entries.push((index, key.to_string(), column.to_string()));
        }
        entries.sort_by_key(|(i, _, _)| *i);
        Ok(ColumnMap {
            entries: entries.into_iter().map(|(_, k, c)| (k, c)).collect(),
        })
    }

    /// True when no field is mapped explicitly.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// `(key, column)` pairs, in the schema's field order.
    pub fn entries(&self) -> impl Iterator<Item = (&str, &str)> {
        self.entries.iter().map(|(k, c)| (k.as_str(), c.as_str()))
    }

    /// The mapping as a key → column map, to record it (e.g. in a build's config).
    pub fn to_map(&self) -> BTreeMap<String, String> {
        self.entries.iter().cloned().collect()
    }
}

impl fmt::Display for ColumnMap {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (i, (k, c)) in self.entries.iter().enumerate() {
            if i > 0 {
                f.write_str(",")?;
            }
            write!(f, "{k}={c}")?;
        }
        Ok(())
    }
}

/// Where one field is in a header.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Found {
    /// Column index (0-based).
    pub index: usize,
    /// Factor from the column's unit to the field's (1 unless a unit alias or key matched).
    pub scale: f64,
}

/// The columns of one header, per field of a [`Schema`].
#[derive(Debug, Clone, PartialEq)]
pub struct Resolved {
    schema: Schema,
    /// The header as shown in messages.
    header: Vec<String>,
    found: Vec<Option<Found>>,
}

impl Resolved {
    /// The column of field `key`, if the header has one.
    pub fn get(&self, key: &str) -> Option<Found> {
        let i = self.schema.fields.iter().position(|f| f.key == key)?;
        self.found[i]
    }

    /// The column index of field `key`.
    pub fn index(&self, key: &str) -> Option<usize> {
        self.get(key).map(|f| f.index)
    }

    /// The header name of field `key`'s column (as written, without BOM and whitespace).
    pub fn column(&self, key: &str) -> Option<&str> {
        self.index(key).map(|i| self.header[i].as_str())
    }

    /// The header (without BOM and surrounding whitespace).
    pub fn header(&self) -> &[String] {
        &self.header
    }

    /// An error naming the fields of `keys` that have no column, the header, and `--columns`.
    pub fn require(&self, keys: &[&str]) -> Result<(), ColumnError> {
        let missing: Vec<&Field> = self
            .schema
            .fields
            .iter()
            .filter(|f| keys.contains(&f.key))
            .filter(|f| self.get(f.key).is_none())
            .collect();
        if missing.is_empty() {
            return Ok(());
        }
        Err(ColumnError::Missing {
            keys: missing.iter().map(|f| f.key).collect(),
            nouns: missing.iter().map(|f| f.noun).collect(),
            header: self.header.clone(),
        })
    }
}

/// Finds each field of `schema` in `header`: the column `columns` names for it, else the one
/// column whose name is an alias of it. A named column is looked up as written, else by its
/// normalised name; columns named explicitly are not considered as aliases of other fields.
pub fn resolve(
    schema: &Schema,
    header: &[&str],
    columns: &ColumnMap,
) -> Result<Resolved, ColumnError> {
    let shown_header: Vec<String> = header.iter().map(|h| shown(h).to_string()).collect();
    let normalised: Vec<String> = header.iter().map(|h| normalise(h)).collect();
    let mut found: Vec<Option<Found>> = vec![None; schema.fields.len()];
    let mut explicit = vec![false; header.len()];
    for (key, column) in columns.entries() {
        let Some((field, key_scale)) = schema.key(key) else {
            return Err(ColumnError::UnknownField {
                key: key.to_string(),
                what: schema.what,
                known: schema.keys(),
            });
        };
        let index = match shown_header.iter().position(|h| h == column) {
            Some(i) => i,
            None => {
                let want = normalise(column);
                let hits: Vec<usize> = (0..header.len())
                    .filter(|&i| normalised[i] == want)
                    .collect();
                match hits[..] {
                    [i] => i,
                    [] => {
                        return Err(ColumnError::NotInHeader {
                            key: key.to_string(),
                            column: column.to_string(),
                            header: shown_header,
                        })
                    }
                    _ => {
                        return Err(ColumnError::Ambiguous {
                            key: schema.fields[field].key,
                            noun: schema.fields[field].noun,
                            columns: hits.iter().map(|&i| shown_header[i].clone()).collect(),
                        })
                    }
                }
            }
        };
        // The unit: the key's (speed_kmh=…), else the column name's (speed=Speed_MPH), else 1.
        let scale = key_scale
            .or_else(|| schema.alias(&normalised[index]).map(|(_, s)| s))
            .filter(|_| !schema.fields[field].scaled.is_empty())
            .unwrap_or(1.0);
        explicit[index] = true;
        found[field] = Some(Found { index, scale });
    }
    let named: Vec<bool> = found.iter().map(Option::is_some).collect();
    let mut hits: Vec<Vec<usize>> = vec![Vec::new(); schema.fields.len()];
    for (i, name) in normalised.iter().enumerate() {
        if explicit[i] {
            continue;
        }
        if let Some((field, scale)) = schema.alias(name) {
            if !named[field] {
                hits[field].push(i);
                found[field] = Some(Found { index: i, scale });
            }
        }
    }
    for (field, hits) in hits.iter().enumerate() {
        let spec = &schema.fields[field];
        if hits.len() > 1 && spec.ranked {
            let rank = |i: &usize| spec.aliases.iter().position(|a| *a == normalised[*i]);
            let index = *hits.iter().min_by_key(|i| rank(i)).expect("several");
            found[field] = Some(Found { index, scale: 1.0 });
            continue;
        }
        if hits.len() > 1 {
            return Err(ColumnError::Ambiguous {
                key: schema.fields[field].key,
                noun: schema.fields[field].noun,
                columns: hits.iter().map(|&i| shown_header[i].clone()).collect(),
            });
        }
    }
    Ok(Resolved {
        schema: *schema,
        header: shown_header,
        found,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn trace(header: &[&str]) -> Result<Resolved, ColumnError> {
        resolve(&TRACE_COLUMNS, header, &ColumnMap::default())
    }

    #[test]
    fn aliases_of_real_exports() {
        for (header, want) in [
            (
                &["latitude", "longitude"][..],
                [Some(0), Some(1), None, None],
            ),
            (
                &["Lat", "Lng", "timestamp"][..],
                [Some(0), Some(1), Some(2), None],
            ),
            (
                &["ts", "lat_deg", "lon_deg"][..],
                [Some(1), Some(2), Some(0), None],
            ),
            (
                &["LONG", "LAT", "trip_id"][..],
                [Some(1), Some(0), None, Some(2)],
            ),
            (
                &[
                    "\u{feff}latitude ",
                    " Longitude",
                    "Capture Time",
                    "journey-id",
                ][..],
                [Some(0), Some(1), Some(2), Some(3)],
            ),
            (
                &["vehicle_id", "lat", "lon", "segment_x"][..],
                [Some(1), Some(2), None, Some(0)],
            ),
        ] {
            let r = trace(header).unwrap();
            let got = ["lat", "lon", "time", "track"].map(|k| r.index(k));
            assert_eq!(got, want, "{header:?}");
        }
        // Not aliases: the field is absent, not guessed.
        let r = trace(&["Latitude_x", "Lng", "ts"]).unwrap();
        assert_eq!((r.index("lat"), r.index("lon")), (None, Some(1)));
    }

    #[test]
    fn two_columns_for_one_field_are_an_error_naming_both() {
        let err = trace(&["lat", "lon", "latitude"]).unwrap_err().to_string();
        assert_eq!(
            err,
            "columns \"lat\" and \"latitude\" both look like the latitude; choose one with --columns lat=<column>"
        );
        // The track's aliases are ranked: the trip, not the vehicle, and a segment before both.
        let r = trace(&["lat", "lon", "vehicle_id", "trip_id"]).unwrap();
        assert_eq!(r.index("track"), Some(3));
        let r = trace(&["segment_id", "lat", "lon", "trip_id"]).unwrap();
        assert_eq!(r.index("track"), Some(0));
        // An explicit mapping overrides the ranking.
        let map = ColumnMap::parse("track=vehicle_id", &TRACE_COLUMNS).unwrap();
        let r = resolve(
            &TRACE_COLUMNS,
            &["lat", "lon", "trip_id", "vehicle_id"],
            &map,
        )
        .unwrap();
        assert_eq!(r.index("track"), Some(3));
    }

    #[test]
    fn missing_lat_lon_names_the_columns_and_the_flag() {
        let r = trace(&["\u{feff}Latitude_x", "Lng", "ts"]).unwrap();
        assert_eq!(
            r.require(&["lat", "lon"]).unwrap_err().to_string(),
            "no latitude column (columns: \"Latitude_x\", \"Lng\", \"ts\"); name it with --columns lat=<column>"
        );
        let r = trace(&["x", "y"]).unwrap();
        assert_eq!(
            r.require(&["lat", "lon"]).unwrap_err().to_string(),
            "no latitude or longitude column (columns: \"x\", \"y\"); name them with --columns lat=<column>,lon=<column>"
        );
    }

    #[test]
    fn columns_flag_syntax() {
        let ok =
            ColumnMap::parse("track=Trip,lat=Latitude_x,lon= Lng ,time=t", &TRACE_COLUMNS).unwrap();
        assert_eq!(ok.to_string(), "lat=Latitude_x,lon=Lng,time=t,track=Trip");
        assert_eq!(ok.to_map().len(), 4);
        let err = |spec: &str| ColumnMap::parse(spec, &TRACE_COLUMNS).unwrap_err();
        assert!(matches!(err("lat"), ColumnError::Syntax { .. }));
        assert!(matches!(err("=x"), ColumnError::Syntax { .. }));
        assert!(matches!(err(""), ColumnError::Syntax { .. }));
        assert!(matches!(err("lat=a,,lon=b"), ColumnError::Syntax { .. }));
        assert!(matches!(err("lat="), ColumnError::EmptyColumn { .. }));
        assert!(matches!(
            err("lat=a,lat=b"),
            ColumnError::DuplicateField { .. }
        ));
        assert!(matches!(
            err("lat=a,lon=a"),
            ColumnError::DuplicateColumn { .. }
        ));
        let unknown = err("latt=a").to_string();
        assert_eq!(
            unknown,
            "--columns: unknown field \"latt\" for a trace CSV (fields: lat, lon, time, track)"
        );
        // Manifest fields are not trace fields.
        assert!(matches!(err("speed=v"), ColumnError::UnknownField { .. }));
        let m = ColumnMap::parse("speed_mph=v,speed=w", &MANIFEST_COLUMNS).unwrap_err();
        assert!(
            matches!(m, ColumnError::DuplicateField { ref key } if key == "speed"),
            "{m}"
        );
    }

    #[test]
    fn explicit_columns_override_aliases_and_must_exist() {
        let header = ["lat", "lon", "Lat2", "Lon2", "time"];
        let map = ColumnMap::parse("lat=Lat2,lon=lon2", &TRACE_COLUMNS).unwrap();
        let r = resolve(&TRACE_COLUMNS, &header, &map).unwrap();
        assert_eq!(
            (r.index("lat"), r.index("lon"), r.index("time")),
            (Some(2), Some(3), Some(4))
        );
        assert_eq!(r.column("lon"), Some("Lon2"));
        // A named column is never an alias of another field: time=lat takes `lat` away from lat.
        let map = ColumnMap::parse("time=lat,lat=Lat2", &TRACE_COLUMNS).unwrap();
        let r = resolve(&TRACE_COLUMNS, &header, &map).unwrap();
        assert_eq!((r.index("lat"), r.index("time")), (Some(2), Some(0)));
        let map = ColumnMap::parse("lat=Breite", &TRACE_COLUMNS).unwrap();
        let err = resolve(&TRACE_COLUMNS, &header, &map)
            .unwrap_err()
            .to_string();
        assert_eq!(
            err,
            "--columns lat=Breite: no column \"Breite\" in the header (columns: \"lat\", \"lon\", \"Lat2\", \"Lon2\", \"time\")"
        );
    }

    #[test]
    fn speed_units() {
        let speed = |header: &[&str], spec: &str| {
            let map = if spec.is_empty() {
                ColumnMap::default()
            } else {
                ColumnMap::parse(spec, &MANIFEST_COLUMNS).unwrap()
            };
            resolve(&MANIFEST_COLUMNS, header, &map)
                .unwrap()
                .get("speed")
        };
        let scale = |h: &[&str], s: &str| speed(h, s).map(|f| f.scale);
        assert_eq!(scale(&["speed"], ""), Some(1.0));
        assert_eq!(scale(&["Speed_MPS"], ""), Some(1.0));
        assert_eq!(scale(&["speed_mph"], ""), Some(0.44704));
        assert_eq!(scale(&["Speed KMH"], ""), Some(1.0 / 3.6));
        assert_eq!(scale(&["speed_kph"], ""), Some(1.0 / 3.6));
        assert_eq!(scale(&["v"], "speed_kmh=v"), Some(1.0 / 3.6));
        assert_eq!(scale(&["Speed_MPH"], "speed=Speed_MPH"), Some(0.44704));
        assert_eq!(scale(&["v"], "speed=v"), Some(1.0));
        assert!(matches!(
            resolve(
                &MANIFEST_COLUMNS,
                &["speed", "speed_kmh"],
                &ColumnMap::default()
            ),
            Err(ColumnError::Ambiguous { key: "speed", .. })
        ));
    }

    #[test]
    fn no_alias_means_two_fields() {
        for schema in [TRACE_COLUMNS, MANIFEST_COLUMNS] {
            let mut seen = std::collections::HashSet::new();
            for f in schema.fields {
                assert!(f.aliases.contains(&f.key), "{}", f.key);
                for name in f.aliases.iter().chain(f.scaled.iter().map(|(n, _)| n)) {
                    assert_eq!(normalise(name), *name);
                    assert!(seen.insert(*name), "{name} is an alias of two fields");
                }
            }
        }
    }
}
