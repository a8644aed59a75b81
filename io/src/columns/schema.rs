//! The fields each kind of CSV has, and the header names (aliases) that mean them.

/// One field a CSV reader looks for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ColumnField {
    /// Canonical name, also the key in `--columns` (`lat`).
    pub key: &'static str,
    /// What the field is, in messages (`latitude`).
    pub noun: &'static str,
    /// Header names that mean this field, normalised ([`normalise_column`]), the key included.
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
pub struct ColumnSchema {
    /// What is read, in messages.
    pub what: &'static str,
    pub fields: &'static [ColumnField],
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

const fn field(
    key: &'static str,
    noun: &'static str,
    aliases: &'static [&'static str],
) -> ColumnField {
    ColumnField {
        key,
        noun,
        aliases,
        scaled: &[],
        ranked: false,
    }
}

/// Trace CSVs (`anyd regions build`): `lat` and `lon` required, `time` and `track` optional.
pub const TRACE_COLUMNS: ColumnSchema = ColumnSchema {
    what: "trace CSV",
    fields: &[
        field("lat", "latitude", LAT),
        field("lon", "longitude", LON),
        field("time", "time", TIME),
        ColumnField {
            ranked: true,
            ..field("track", "track", TRACK)
        },
    ],
};

/// CSV frame manifests (`anyd pseudolabel run --manifest X.csv`); `speed` in m/s.
pub const MANIFEST_COLUMNS: ColumnSchema = ColumnSchema {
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
        ColumnField {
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

impl ColumnSchema {
    /// The field named `key`, or the field and factor of a unit key like `speed_kmh`.
    pub(super) fn key(&self, key: &str) -> Option<(usize, Option<f64>)> {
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

    pub(super) fn keys(&self) -> String {
        let mut keys: Vec<&str> = Vec::new();
        for f in self.fields {
            keys.push(f.key);
            keys.extend(f.scaled.iter().map(|(n, _)| *n));
        }
        keys.join(", ")
    }

    /// Which field (and factor) a normalised header name is an alias of.
    pub(super) fn alias(&self, name: &str) -> Option<(usize, f64)> {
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
/// assert_eq!(anyd_io::normalise_column("\u{feff} Trip-ID "), "trip_id");
/// ```
pub fn normalise_column(name: &str) -> String {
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
pub(super) fn shown(name: &str) -> &str {
    name.trim_start_matches('\u{feff}').trim()
}
