//! A CSV header → the column (and unit) of each field of a schema.

use super::schema::shown;
use super::{normalise_column, ColumnError, ColumnField, ColumnMap, ColumnSchema};

/// Where one field is in a header.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FoundColumn {
    /// Column index (0-based).
    pub index: usize,
    /// Factor from the column's unit to the field's (1 unless a unit alias or key matched).
    pub scale: f64,
}

/// The columns of one header, per field of a [`ColumnSchema`].
#[derive(Debug, Clone, PartialEq)]
pub struct ResolvedColumns {
    schema: ColumnSchema,
    /// The header as shown in messages.
    header: Vec<String>,
    found: Vec<Option<FoundColumn>>,
}

impl ResolvedColumns {
    /// The column of field `key`, if the header has one.
    pub fn get(&self, key: &str) -> Option<FoundColumn> {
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
        let missing: Vec<&ColumnField> = self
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
pub fn resolve_columns(
    schema: &ColumnSchema,
    header: &[&str],
    columns: &ColumnMap,
) -> Result<ResolvedColumns, ColumnError> {
    let shown_header: Vec<String> = header.iter().map(|h| shown(h).to_string()).collect();
    let normalised: Vec<String> = header.iter().map(|h| normalise_column(h)).collect();
    let mut found: Vec<Option<FoundColumn>> = vec![None; schema.fields.len()];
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
                let want = normalise_column(column);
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
        found[field] = Some(FoundColumn { index, scale });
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
                found[field] = Some(FoundColumn { index: i, scale });
            }
        }
    }
    for (field, hits) in hits.iter().enumerate() {
        let spec = &schema.fields[field];
        if hits.len() > 1 && spec.ranked {
            let rank = |i: &usize| spec.aliases.iter().position(|a| *a == normalised[*i]);
            let index = *hits.iter().min_by_key(|i| rank(i)).expect("several");
            found[field] = Some(FoundColumn { index, scale: 1.0 });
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
    Ok(ResolvedColumns {
        schema: *schema,
        header: shown_header,
        found,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::columns::{MANIFEST_COLUMNS, TRACE_COLUMNS};

    fn trace(header: &[&str]) -> Result<ResolvedColumns, ColumnError> {
        resolve_columns(&TRACE_COLUMNS, header, &ColumnMap::default())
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
        let r = resolve_columns(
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
    fn explicit_columns_override_aliases_and_must_exist() {
        let header = ["lat", "lon", "Lat2", "Lon2", "time"];
        let map = ColumnMap::parse("lat=Lat2,lon=lon2", &TRACE_COLUMNS).unwrap();
        let r = resolve_columns(&TRACE_COLUMNS, &header, &map).unwrap();
        assert_eq!(
            (r.index("lat"), r.index("lon"), r.index("time")),
            (Some(2), Some(3), Some(4))
        );
        assert_eq!(r.column("lon"), Some("Lon2"));
        // A named column is never an alias of another field: time=lat takes `lat` away from lat.
        let map = ColumnMap::parse("time=lat,lat=Lat2", &TRACE_COLUMNS).unwrap();
        let r = resolve_columns(&TRACE_COLUMNS, &header, &map).unwrap();
        assert_eq!((r.index("lat"), r.index("time")), (Some(2), Some(0)));
        let map = ColumnMap::parse("lat=Breite", &TRACE_COLUMNS).unwrap();
        let err = resolve_columns(&TRACE_COLUMNS, &header, &map)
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
            resolve_columns(&MANIFEST_COLUMNS, header, &map)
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
            resolve_columns(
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
                    assert_eq!(normalise_column(name), *name);
                    assert!(seen.insert(*name), "{name} is an alias of two fields");
                }
            }
        }
    }
}
