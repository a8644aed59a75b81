//! Lat/lon → local metres about a city's centre.
//!
//! K-means minimises squared Euclidean distance, so it must run on coordinates where a unit means
//! the same distance in every direction. Raw degrees do not: a degree of longitude is
//! `cos(lat)` times shorter than a degree of latitude (0.90× in Miami, 0.62× in London), and
//! clustering degrees would stretch every region north–south.
//!
//! [`LocalProjection`] is the local equirectangular projection about an origin:
//! `x = R·Δlon·cos(lat0)`, `y = R·Δlat`. Its relative distance error grows with the north–south
//! offset from the origin, about `(Δy/R)·tan(lat0)`: at ±50 km that is 0.4% in Miami, 1.0% in
//! London and 1.4% at 60° (the test below measures it against haversine). For clustering this
//! moves region boundaries by tens of metres at the edge of a city — far below a region's size.

use crate::map::LatLon;

/// Mean Earth radius (IUGG), metres.
pub const EARTH_RADIUS_M: f64 = 6_371_008.8;

/// Metres per degree of latitude (R·π/180).
pub(crate) const M_PER_DEG_LAT: f64 = EARTH_RADIUS_M * std::f64::consts::PI / 180.0;

/// Local equirectangular projection about `origin`; `x` metres east, `y` metres north.
///
/// ```
/// use anyd_regions::{LatLon, LocalProjection};
/// let miami = LocalProjection::new(LatLon { lat: 25.7617, lon: -80.1918 });
/// let (x, y) = miami.to_xy(25.7617 + 0.01, -80.1918 + 0.01);
/// assert!((y - 1111.95).abs() < 0.1);          // 0.01° of latitude ≈ 1.1 km
/// assert!((x - 1111.95 * 0.9006).abs() < 0.5); // longitude shrinks by cos(25.76°)
/// let back = miami.to_latlon(x, y);
/// assert!((back.lat - 25.7717).abs() < 1e-12 && (back.lon + 80.1818).abs() < 1e-12);
/// ```
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LocalProjection {
    /// The point projected to (0, 0).
    pub origin: LatLon,
    /// Metres per degree of latitude.
    m_per_deg_lat: f64,
    /// Metres per degree of longitude at the origin's latitude.
    m_per_deg_lon: f64,
}

impl LocalProjection {
    /// The projection about `origin` (a city centre).
    pub fn new(origin: LatLon) -> Self {
        Self {
            origin,
            m_per_deg_lat: M_PER_DEG_LAT,
            m_per_deg_lon: M_PER_DEG_LAT * origin.lat.to_radians().cos(),
        }
    }

    /// Projects a position to (x east, y north) metres from the origin.
    #[inline]
    pub fn to_xy(&self, lat: f64, lon: f64) -> (f64, f64) {
        (
            (lon - self.origin.lon) * self.m_per_deg_lon,
            (lat - self.origin.lat) * self.m_per_deg_lat,
        )
    }

    /// Inverse of [`LocalProjection::to_xy`].
    #[inline]
    pub fn to_latlon(&self, x: f64, y: f64) -> LatLon {
        LatLon {
            lat: self.origin.lat + y / self.m_per_deg_lat,
            lon: self.origin.lon + x / self.m_per_deg_lon,
        }
    }
}

/// Great-circle distance in metres (haversine), the reference the projection is measured against.
///
/// ```
/// use anyd_regions::{haversine_m, LatLon};
/// let d = haversine_m(LatLon { lat: 0.0, lon: 0.0 }, LatLon { lat: 0.0, lon: 1.0 });
/// assert!((d - 111_195.0).abs() < 1.0);
/// ```
pub fn haversine_m(a: LatLon, b: LatLon) -> f64 {
    let (la, lb) = (a.lat.to_radians(), b.lat.to_radians());
    let dlat = lb - la;
    let dlon = (b.lon - a.lon).to_radians();
    let h = (dlat / 2.0).sin().powi(2) + la.cos() * lb.cos() * (dlon / 2.0).sin().powi(2);
    2.0 * EARTH_RADIUS_M * h.sqrt().asin()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The documented bound: within ±50 km of the origin the relative distance error (pairs more
    /// than 1 km apart) stays within 1.2·(50 km/R)·tan|lat0| (+ a small floor at the equator).
    #[test]
    fn city_scale_distance_error_matches_documented_bound() {
        for lat0 in [-60.0f64, -33.9, 0.0, 25.76, 51.5, 60.0] {
            let mut worst: f64 = 0.0;
            let origin = LatLon {
                lat: lat0,
                lon: 10.0,
            };
            let p = LocalProjection::new(origin);
            let span_lat = 50_000.0 / p.m_per_deg_lat;
            let span_lon = 50_000.0 / p.m_per_deg_lon;
            let steps = [-1.0, -0.5, 0.0, 0.5, 1.0];
            let pts: Vec<LatLon> = steps
                .iter()
                .flat_map(|a| {
                    steps.iter().map(move |b| LatLon {
                        lat: lat0 + a * span_lat,
                        lon: 10.0 + b * span_lon,
                    })
                })
                .collect();
            for a in &pts {
                for b in &pts {
                    let truth = haversine_m(*a, *b);
                    if truth < 1000.0 {
                        continue;
                    }
                    let (ax, ay) = p.to_xy(a.lat, a.lon);
                    let (bx, by) = p.to_xy(b.lat, b.lon);
                    let planar = ((ax - bx).powi(2) + (ay - by).powi(2)).sqrt();
                    worst = worst.max((planar - truth).abs() / truth);
                }
            }
            let bound = 1.2 * 50_000.0 / EARTH_RADIUS_M * lat0.to_radians().tan().abs() + 5e-4;
            assert!(worst < bound, "lat0 {lat0}: worst error {worst} > {bound}");
            if (lat0 - 25.76).abs() < 1e-9 {
                assert!(worst < 0.005, "Miami: {worst}");
            }
        }
    }

    #[test]
    fn round_trip_is_exact_to_nanodegrees() {
        let p = LocalProjection::new(LatLon {
            lat: 51.5072,
            lon: -0.1276,
        });
        for (lat, lon) in [(51.3, -0.5), (51.7, 0.3), (51.5072, -0.1276)] {
            let (x, y) = p.to_xy(lat, lon);
            let back = p.to_latlon(x, y);
            assert!((back.lat - lat).abs() < 1e-9 && (back.lon - lon).abs() < 1e-9);
        }
        assert_eq!(p.to_xy(51.5072, -0.1276), (0.0, 0.0));
    }
}
