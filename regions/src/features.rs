//! What K-means sees for each point: projected position, optionally with traffic patterns.
//!
//! [`Features::Traffic`] follows the paper, whose neighbourhoods came from traffic patterns:
//! per point, the speed and heading of the track at that point, from the previous (or, for a
//! segment's first point, the next) point with a time. The five features are
//! `[x/s, y/s, (v − v̄)/σv, cos h, sin h]`, where `s` is the RMS spread of positions (one scale
//! for x and y, so distances stay isotropic) — each group then has unit scale and none
//! dominates. Heading is a unit vector because it is circular (359° is next to 1°).
//! A point with no usable time (none, a gap over 60 s, or zero time step) gets the neutral values
//! `v = v̄` and heading `(0, 0)`, so it is clustered by position alone. Speeds are capped at
//! 70 m/s (252 km/h) to keep GPS jumps from dominating the scale.

use crate::cluster::{ClusterError, WeightedPoints};
use crate::ingest::CityTraces;
use crate::map::Features;
use crate::project::LocalProjection;

/// Longest time step (s) over which a speed is still taken as the speed at a point.
const MAX_STEP_S: f64 = 60.0;
/// Speed cap (m/s).
const MAX_SPEED: f64 = 70.0;

/// Speed distributions (`speed-likelihood`'s classes, `sweep --maps`' regions) are histograms of
/// this many bins of [`SPEED_BIN`] m/s, the last holding every faster speed, each bin starting
/// from [`BIN_PRIOR`] so that a speed a region has not shown yet is unlikely, not impossible.
pub(crate) const SPEED_BINS: usize = 41;
pub(crate) const SPEED_BIN: f64 = 1.0;
pub(crate) const BIN_PRIOR: f64 = 0.5;

/// The histogram bin of a speed (m/s).
pub(crate) fn speed_bin(v: f64) -> usize {
    ((v.max(0.0) / SPEED_BIN) as usize).min(SPEED_BINS - 1)
}

/// ln P(`bin`) under the speed histogram `counts` ([`SPEED_BINS`] counts), each bin plus
/// [`BIN_PRIOR`].
pub(crate) fn speed_log_p(counts: &[f64], bin: usize) -> f64 {
    let total: f64 = counts.iter().sum::<f64>() + BIN_PRIOR * SPEED_BINS as f64;
    ((counts[bin] + BIN_PRIOR) / total).ln()
}

/// Projected positions (x east, y north, metres) of the kept points, in [`CityTraces::points`]
/// order.
///
/// ```
/// use anyd_regions::{projected_positions, CityTraces, LatLon, LocalProjection, TracePoint};
/// let traces = CityTraces { segments: vec![vec![TracePoint { lat: 1.0, lon: 2.0, time: f64::NAN }]],
///     ..Default::default() };
/// let xy = projected_positions(&traces, &LocalProjection::new(LatLon { lat: 1.0, lon: 2.0 })).unwrap();
/// assert_eq!(xy.point(0), &[0.0, 0.0][..]);
/// ```
pub fn projected_positions(
    traces: &CityTraces,
    projection: &LocalProjection,
) -> Result<WeightedPoints, ClusterError> {
    let mut xy = Vec::with_capacity(2 * traces.len());
    for p in traces.points() {
        let (x, y) = projection.to_xy(p.lat, p.lon);
        xy.extend([x, y]);
    }
    WeightedPoints::new(2, xy)
}

/// The clustering input for `features`: `positions` itself for [`Features::Position`], the
/// scaled five traffic features otherwise (see the module docs).
pub fn feature_points(
    traces: &CityTraces,
    positions: &WeightedPoints,
    features: Features,
) -> Result<WeightedPoints, ClusterError> {
    match features {
        Features::Position => Ok(positions.clone()),
        Features::Traffic => traffic(traces, positions),
    }
}

/// Speed (m/s, NaN = unknown) and heading (rad, clockwise from north) of each point, from the
/// previous (or, for a segment's first point, the next) point with a time (see the module docs).
pub(crate) fn speeds_and_headings(
    traces: &CityTraces,
    positions: &WeightedPoints,
) -> (Vec<f64>, Vec<f64>) {
    let n = positions.len();
    let mut speed = vec![f64::NAN; n];
    let mut heading = vec![0.0; n];
    let mut base = 0;
    for segment in &traces.segments {
        let step = |a: usize, b: usize| -> Option<(f64, f64)> {
            let dt = segment[b].time - segment[a].time;
            if !(dt > 0.0 && dt <= MAX_STEP_S) {
                return None; // also false for NaN times
            }
            let (pa, pb) = (positions.point(base + a), positions.point(base + b));
            let (dx, dy) = (pb[0] - pa[0], pb[1] - pa[1]);
            Some(((dx.hypot(dy) / dt).min(MAX_SPEED), dx.atan2(dy)))
        };
        for i in 0..segment.len() {
            let s = if i > 0 { step(i - 1, i) } else { None };
            let s = s.or_else(|| (i + 1 < segment.len()).then(|| step(i, i + 1)).flatten());
            if let Some((v, h)) = s {
                speed[base + i] = v;
                heading[base + i] = h;
            }
        }
        base += segment.len();
    }
    (speed, heading)
}

fn traffic(
    traces: &CityTraces,
    positions: &WeightedPoints,
) -> Result<WeightedPoints, ClusterError> {
    let n = positions.len();
    let (speed, heading) = speeds_and_headings(traces, positions);
    let known: Vec<f64> = speed.iter().copied().filter(|v| v.is_finite()).collect();
    let (v_mean, v_std) = mean_std(&known);
    let (mut mx, mut my) = (0.0, 0.0);
    for i in 0..n {
        mx += positions.point(i)[0];
        my += positions.point(i)[1];
    }
    let (mx, my) = (mx / n.max(1) as f64, my / n.max(1) as f64);
    let mut ss = 0.0;
    for i in 0..n {
        let p = positions.point(i);
        ss += (p[0] - mx).powi(2) + (p[1] - my).powi(2);
    }
    let s = (ss / (2.0 * n.max(1) as f64)).sqrt();
    let s = if s > 0.0 { s } else { 1.0 };
    let mut out = Vec::with_capacity(5 * n);
    for i in 0..n {
        let p = positions.point(i);
        out.extend([p[0] / s, p[1] / s]);
        if speed[i].is_finite() {
            out.extend([
                (speed[i] - v_mean) / v_std,
                heading[i].cos(),
                heading[i].sin(),
            ]);
        } else {
            out.extend([0.0, 0.0, 0.0]);
        }
    }
    WeightedPoints::new(5, out)
}

fn mean_std(values: &[f64]) -> (f64, f64) {
    if values.is_empty() {
        return (0.0, 1.0);
    }
    let mean = values.iter().sum::<f64>() / values.len() as f64;
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / values.len() as f64;
    let std = var.sqrt();
    (mean, if std > 0.0 { std } else { 1.0 })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ingest::TracePoint;
    use crate::map::LatLon;

    #[test]
    fn traffic_features_carry_speed_and_heading() {
        // North-bound at ~11 m/s (0.0001° lat per second), then an untimed point.
        let seg: Vec<TracePoint> = (0..4)
            .map(|i| TracePoint {
                lat: 10.0 + 0.0001 * i as f64,
                lon: 20.0,
                time: if i < 3 { i as f64 } else { f64::NAN },
            })
            .collect();
        let fast: Vec<TracePoint> = (0..3)
            .map(|i| TracePoint {
                lat: 10.0,
                lon: 20.0 + 0.001 * i as f64,
                time: i as f64,
            })
            .collect();
        let traces = CityTraces {
            segments: vec![seg, fast],
            ..Default::default()
        };
        let proj = LocalProjection::new(LatLon {
            lat: 10.0,
            lon: 20.0,
        });
        let xy = projected_positions(&traces, &proj).unwrap();
        let f = feature_points(&traces, &xy, Features::Traffic).unwrap();
        assert_eq!((f.dim(), f.len()), (5, 7));
        // Heading north: cos = 1, sin = 0; east: cos = 0, sin = 1.
        assert!((f.point(1)[3] - 1.0).abs() < 1e-9 && f.point(1)[4].abs() < 1e-9);
        assert!(f.point(5)[3].abs() < 1e-9 && (f.point(5)[4] - 1.0).abs() < 1e-9);
        // The untimed point is neutral; the slow track has negative standardised speed.
        assert_eq!(&f.point(3)[2..], &[0.0, 0.0, 0.0]);
        assert!(f.point(0)[2] < 0.0 && f.point(4)[2] > 0.0);
        let same = feature_points(&traces, &xy, Features::Position).unwrap();
        assert_eq!(same, xy);
    }
}
