//! The valid range of a WGS 84 coordinate: the one home of the ±90 / ±180 limits that every
//! reader of points, boxes and queries checks against, and of the message a refused coordinate
//! gets ([`CoordinateError`]).

/// Latitudes lie in `[-LAT_LIMIT, LAT_LIMIT]` degrees.
pub const LAT_LIMIT: f64 = 90.0;
/// Longitudes lie in `[-LON_LIMIT, LON_LIMIT]` degrees.
pub const LON_LIMIT: f64 = 180.0;

/// Whether `lat` is a finite latitude in `[-90, 90]`. `false` for NaN and infinities.
#[inline]
pub(crate) fn valid_lat(lat: f64) -> bool {
    (-LAT_LIMIT..=LAT_LIMIT).contains(&lat)
}

/// Whether `lon` is a finite longitude in `[-180, 180]`. `false` for NaN and infinities.
#[inline]
pub(crate) fn valid_lon(lon: f64) -> bool {
    (-LON_LIMIT..=LON_LIMIT).contains(&lon)
}

/// Whether `(lat, lon)` is a point on the globe: both finite, within ±[`LAT_LIMIT`] and
/// ±[`LON_LIMIT`] (the limits included). `false` for NaN and infinities.
///
/// ```
/// use anyd_regions::valid_lat_lon;
/// assert!(valid_lat_lon(25.77, -80.19));
/// assert!(valid_lat_lon(-90.0, 180.0));
/// assert!(!valid_lat_lon(90.000001, 0.0));
/// assert!(!valid_lat_lon(f64::NAN, 0.0));
/// ```
#[inline]
pub fn valid_lat_lon(lat: f64, lon: f64) -> bool {
    // A range check fails for NaN and for infinities, so no separate finiteness test.
    valid_lat(lat) && valid_lon(lon)
}

/// Which coordinate of a point: its name in messages (`latitude`, `longitude`) and its limit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CoordinateAxis {
    Latitude,
    Longitude,
}

impl CoordinateAxis {
    /// [`LAT_LIMIT`] or [`LON_LIMIT`].
    pub fn limit(self) -> f64 {
        match self {
            CoordinateAxis::Latitude => LAT_LIMIT,
            CoordinateAxis::Longitude => LON_LIMIT,
        }
    }
}

impl std::fmt::Display for CoordinateAxis {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            CoordinateAxis::Latitude => "latitude",
            CoordinateAxis::Longitude => "longitude",
        })
    }
}

/// A refused coordinate, with the message `anyd regions lookup` prints for it (and the Python
/// package `anyd` raises): `invalid latitude "95": must be within [-90, 90] degrees`. `text` is
/// the input as typed, or for a number [`coordinate_text`] of it.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CoordinateError {
    #[error("invalid {axis} {text:?}: not a number")]
    NotANumber { axis: CoordinateAxis, text: String },
    #[error("invalid {axis} {text:?}: must be within [-{limit}, {limit}] degrees", limit = .axis.limit())]
    OutOfRange { axis: CoordinateAxis, text: String },
}

/// How a refused number is written in a [`CoordinateError`]: as Rust prints it (`95`, `95.5`,
/// `NaN`, `inf`), which is also what the text a user typed parses back from; in exponent form
/// beyond 1e16, where the plain form would run to hundreds of digits.
pub fn coordinate_text(value: f64) -> String {
    if value.is_finite() && value.abs() < 1e16 {
        format!("{value}")
    } else {
        format!("{value:?}")
    }
}

/// A coordinate parsed from text (a command-line argument, a line of input): a number within
/// ±[`CoordinateAxis::limit`], else the error naming the axis and the text.
///
/// ```
/// use anyd_regions::{parse_coordinate, CoordinateAxis};
/// assert_eq!(parse_coordinate(CoordinateAxis::Longitude, " -80.19").unwrap(), -80.19);
/// let err = parse_coordinate(CoordinateAxis::Latitude, "95").unwrap_err();
/// assert_eq!(err.to_string(), "invalid latitude \"95\": must be within [-90, 90] degrees");
/// ```
pub fn parse_coordinate(axis: CoordinateAxis, text: &str) -> Result<f64, CoordinateError> {
    let value: f64 = text
        .trim()
        .parse()
        .map_err(|_| CoordinateError::NotANumber {
            axis,
            text: text.to_string(),
        })?;
    if !(-axis.limit()..=axis.limit()).contains(&value) {
        return Err(CoordinateError::OutOfRange {
            axis,
            text: text.to_string(),
        });
    }
    Ok(value)
}

/// A point's coordinates checked as [`valid_lat_lon`] does, the latitude first, with the error
/// [`parse_coordinate`] gives for the same numbers typed.
///
/// ```
/// use anyd_regions::check_lat_lon;
/// assert!(check_lat_lon(25.77, -80.19).is_ok());
/// let err = check_lat_lon(f64::NAN, 0.0).unwrap_err();
/// assert_eq!(err.to_string(), "invalid latitude \"NaN\": must be within [-90, 90] degrees");
/// let err = check_lat_lon(0.0, 180.5).unwrap_err();
/// assert_eq!(err.to_string(), "invalid longitude \"180.5\": must be within [-180, 180] degrees");
/// ```
pub fn check_lat_lon(lat: f64, lon: f64) -> Result<(), CoordinateError> {
    for (axis, value, ok) in [
        (CoordinateAxis::Latitude, lat, valid_lat(lat)),
        (CoordinateAxis::Longitude, lon, valid_lon(lon)),
    ] {
        if !ok {
            return Err(CoordinateError::OutOfRange {
                axis,
                text: coordinate_text(value),
            });
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn invalid_coordinates_are_rejected() {
        for (lat, lon) in [
            (f64::NAN, 0.0),
            (0.0, f64::NAN),
            (90.000001, 0.0),
            (0.0, -180.5),
            (f64::INFINITY, f64::NEG_INFINITY),
            (f64::INFINITY, 0.0),
        ] {
            assert!(!valid_lat_lon(lat, lon), "{lat}, {lon}");
        }
        assert!(valid_lat_lon(-90.0, 180.0));
        assert!(valid_lat_lon(90.0, -180.0));
    }

    #[test]
    fn checked_numbers_read_like_the_same_numbers_typed() {
        for (lat, lon) in [
            (95.0, 0.0),
            (f64::NAN, 0.0),
            (0.0, f64::NEG_INFINITY),
            (-90.5, 1.0),
            (1e300, 0.0),
        ] {
            let checked = check_lat_lon(lat, lon).unwrap_err();
            let (axis, value) = if valid_lat(lat) {
                (CoordinateAxis::Longitude, lon)
            } else {
                (CoordinateAxis::Latitude, lat)
            };
            let typed = parse_coordinate(axis, &coordinate_text(value)).unwrap_err();
            assert_eq!(checked, typed);
        }
        assert_eq!(coordinate_text(1e300), "1e300");
        let err = parse_coordinate(CoordinateAxis::Latitude, "north").unwrap_err();
        assert_eq!(err.to_string(), "invalid latitude \"north\": not a number");
    }
}
