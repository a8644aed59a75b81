//! The valid range of a WGS 84 coordinate: the one home of the ±90 / ±180 limits that every
//! reader of points, boxes and queries checks against.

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
}
