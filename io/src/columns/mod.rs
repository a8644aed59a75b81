//! CSV column names as real exports spell them, and explicit `--columns` mappings.
//!
//! The one alias table of anyd: the trace CSVs of `anyd regions build` ([`TRACE_COLUMNS`]) and the
//! frame manifests of `anyd pseudolabel run` ([`MANIFEST_COLUMNS`]) both find their columns here.
//! A header name matches an alias after [`normalise_column`]: surrounding whitespace and a UTF-8 BOM are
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
//! use anyd_io::{resolve_columns, ColumnMap, TRACE_COLUMNS};
//! let header = ["\u{feff}Latitude", "Lng", "capture_time", "trip_id"];
//! let found = resolve_columns(&TRACE_COLUMNS, &header, &ColumnMap::default()).unwrap();
//! assert_eq!((found.index("lat"), found.index("lon")), (Some(0), Some(1)));
//! assert_eq!((found.index("time"), found.index("track")), (Some(2), Some(3)));
//!
//! // Odd names: map them explicitly.
//! let header = ["Latitude_x", "Longitude_x", "ts"];
//! let err = resolve_columns(&TRACE_COLUMNS, &header, &ColumnMap::default()).unwrap().require(&["lat", "lon"]);
//! assert!(err.unwrap_err().to_string().contains("--columns lat=<column>,lon=<column>"));
//! let map = ColumnMap::parse("lat=Latitude_x,lon=Longitude_x", &TRACE_COLUMNS).unwrap();
//! let found = resolve_columns(&TRACE_COLUMNS, &header, &map).unwrap();
//! assert_eq!((found.index("lat"), found.index("lon"), found.index("time")), (Some(0), Some(1), Some(2)));
//! ```

//!
//! Files: `schema` (the fields and their aliases), `column_map` (`--columns`), `resolve` (a header
//! → the column of each field), `errors`.

mod column_map;
mod errors;
mod resolve;
mod schema;

pub use column_map::ColumnMap;
pub use errors::ColumnError;
pub use resolve::{resolve_columns, FoundColumn, ResolvedColumns};
pub use schema::{normalise_column, ColumnField, ColumnSchema, MANIFEST_COLUMNS, TRACE_COLUMNS};
