//! [`ColumnMap`]: the `--columns FIELD=COLUMN,...` flag, checked against a schema.

use std::collections::BTreeMap;
use std::fmt;

use super::{ColumnError, ColumnSchema};

/// An explicit field → column mapping (`--columns lat=Latitude_x,lon=Lng`), checked against a
/// [`ColumnSchema`]'s fields. Empty (the default) means aliases only.
///
/// ```
/// use anyd_io::{ColumnMap, MANIFEST_COLUMNS, TRACE_COLUMNS};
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
    pub fn parse(spec: &str, schema: &ColumnSchema) -> Result<ColumnMap, ColumnError> {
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::columns::{MANIFEST_COLUMNS, TRACE_COLUMNS};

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
}
