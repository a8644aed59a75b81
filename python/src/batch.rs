//! The GIL-free loop of `lookup_many`: coordinates read a chunk at a time (converted into a
//! small buffer unless they are C-contiguous float64), each chunk checked, looked up and written
//! to the answer arrays. Nothing is allocated per point and no Python object is touched.

use std::mem::MaybeUninit;

use anyd_regions::{CoordinateAxis, RegionHit, RegionIndex, LAT_LIMIT, LON_LIMIT};

use crate::convert::{Column, Sink};

/// Points per chunk: the converted coordinates and the staging of strided outputs stay in L1/L2.
const CHUNK: usize = 1024;

/// Per-point city of `lookup_many`.
pub(crate) enum CityChoice {
    /// No city: the one whose extent contains the point (with the `within_m` fallback).
    Extent(Option<f64>),
    /// Every point in this city (position in the map).
    One(usize),
    /// Point `i` in city `cities[i]`.
    Many(Vec<u32>),
}

/// One point's answer, as the five columns of `Lookups` hold it.
#[derive(Clone, Copy)]
pub(crate) struct Answer {
    index: i64,
    distance_m: f64,
    city: i64,
    fallback: bool,
    city_level: bool,
}

impl Answer {
    pub(crate) const NONE: Answer = Answer {
        index: -1,
        distance_m: f64::NAN,
        city: -1,
        fallback: false,
        city_level: false,
    };

    #[inline]
    fn of(hit: Option<RegionHit>) -> Answer {
        match hit {
            Some(h) => Answer {
                index: h.region as i64,
                distance_m: h.distance_m,
                city: h.city as i64,
                fallback: h.fallback,
                city_level: false,
            },
            None => Answer::NONE,
        }
    }

    /// The answer for a point of a known city without a position (NaN): the city's
    /// `city_region`, as the pseudo-labeller places a frame without GPS.
    pub(crate) fn without_position(index: &RegionIndex, code: &str) -> Answer {
        match index.city_region(code) {
            Some(hit) => Answer {
                city_level: index.is_city_level(&hit),
                ..Answer::of(Some(hit))
            },
            None => Answer::NONE,
        }
    }
}

/// The answer arrays, written in C order.
pub(crate) struct Sinks<'a> {
    pub(crate) index: Sink<'a, i64>,
    pub(crate) distance_m: Sink<'a, f64>,
    pub(crate) city: Sink<'a, i64>,
    pub(crate) fallback: Sink<'a, bool>,
    pub(crate) city_level: Sink<'a, bool>,
}

/// Staging for the chunks of strided answer arrays.
#[derive(Default)]
struct Staging {
    index: Vec<MaybeUninit<i64>>,
    distance_m: Vec<MaybeUninit<f64>>,
    city: Vec<MaybeUninit<i64>>,
    fallback: Vec<MaybeUninit<bool>>,
    city_level: Vec<MaybeUninit<bool>>,
}

/// Where the answers of one chunk go (every element is written).
struct Chunk<'b> {
    index: &'b mut [MaybeUninit<i64>],
    distance_m: &'b mut [MaybeUninit<f64>],
    city: &'b mut [MaybeUninit<i64>],
    fallback: &'b mut [MaybeUninit<bool>],
    city_level: &'b mut [MaybeUninit<bool>],
}

/// A coordinate that is neither NaN nor within ±90 / ±180: point `flat` (C order), and which.
pub(crate) struct Refused {
    pub(crate) flat: usize,
    pub(crate) axis: CoordinateAxis,
}

/// Look up the `n` points of `lat`/`lon` into `out`; `no_position[c]` is the answer for a point
/// of city `c` without a position. Stops at the first refused coordinate (the chunks before it
/// are written).
pub(crate) fn run(
    index: &RegionIndex,
    mut lat: Column<'_>,
    mut lon: Column<'_>,
    n: usize,
    choice: &CityChoice,
    no_position: &[Answer],
    mut out: Sinks<'_>,
) -> Result<(), Refused> {
    let mut lat_buf = vec![0.0; CHUNK.min(n)];
    let mut lon_buf = vec![0.0; CHUNK.min(n)];
    let mut staging = Staging::default();
    let mut pos = 0;
    while pos < n {
        let m = CHUNK.min(n - pos);
        let la = lat.read(pos, &mut lat_buf[..m]);
        let lo = lon.read(pos, &mut lon_buf[..m]);
        if let Some((k, axis)) = first_refused(la, lo) {
            return Err(Refused {
                flat: pos + k,
                axis,
            });
        }
        let chunk = Chunk {
            index: out.index.chunk(pos, m, &mut staging.index),
            distance_m: out.distance_m.chunk(pos, m, &mut staging.distance_m),
            city: out.city.chunk(pos, m, &mut staging.city),
            fallback: out.fallback.chunk(pos, m, &mut staging.fallback),
            city_level: out.city_level.chunk(pos, m, &mut staging.city_level),
        };
        // One monomorphised loop per kind of query. A NaN coordinate is no position: `lookup`
        // and `lookup_within` answer None for it by contract; a known city answers its
        // `no_position`.
        match choice {
            CityChoice::Extent(None) => {
                fill(la, lo, chunk, |_, a, b| Answer::of(index.lookup(a, b)))
            }
            CityChoice::Extent(Some(m)) => fill(la, lo, chunk, |_, a, b| {
                Answer::of(index.lookup_within(a, b, *m))
            }),
            &CityChoice::One(c) => {
                let none = no_position[c];
                fill(la, lo, chunk, |_, a, b| {
                    if a.is_nan() | b.is_nan() {
                        none
                    } else {
                        Answer::of(index.lookup_in_city(c, a, b))
                    }
                })
            }
            CityChoice::Many(cities) => {
                let cities = &cities[pos..pos + m];
                fill(la, lo, chunk, |k, a, b| {
                    let c = cities[k] as usize;
                    if a.is_nan() | b.is_nan() {
                        no_position[c]
                    } else {
                        Answer::of(index.lookup_in_city(c, a, b))
                    }
                })
            }
        }
        out.index.flush(&staging.index);
        out.distance_m.flush(&staging.distance_m);
        out.city.flush(&staging.city);
        out.fallback.flush(&staging.fallback);
        out.city_level.flush(&staging.city_level);
        pos += m;
    }
    Ok(())
}

/// The first point of a chunk with a coordinate beyond its limit (±inf included; NaN is not
/// refused: it is no position), and which coordinate (the latitude first, as the CLI checks).
#[inline]
fn first_refused(lat: &[f64], lon: &[f64]) -> Option<(usize, CoordinateAxis)> {
    // NaN compares false: it passes. A branch-free pass first (it vectorises), the search only
    // when something is refused.
    let refused = |a: f64, b: f64| (a.abs() > LAT_LIMIT) | (b.abs() > LON_LIMIT);
    let any = lat
        .iter()
        .zip(lon)
        .fold(false, |any, (&a, &b)| any | refused(a, b));
    if !any {
        return None;
    }
    let k = lat.iter().zip(lon).position(|(&a, &b)| refused(a, b))?;
    let axis = if lat[k].abs() > LAT_LIMIT {
        CoordinateAxis::Latitude
    } else {
        CoordinateAxis::Longitude
    };
    Some((k, axis))
}

#[inline]
fn fill(lat: &[f64], lon: &[f64], out: Chunk<'_>, answer: impl Fn(usize, f64, f64) -> Answer) {
    let n = lat.len();
    // Equal lengths up front, so the loop below has no bounds checks.
    let (lon, index, distance_m) = (&lon[..n], &mut out.index[..n], &mut out.distance_m[..n]);
    let (city, fallback, city_level) = (
        &mut out.city[..n],
        &mut out.fallback[..n],
        &mut out.city_level[..n],
    );
    for k in 0..n {
        let a = answer(k, lat[k], lon[k]);
        index[k].write(a.index);
        distance_m[k].write(a.distance_m);
        city[k].write(a.city);
        fallback[k].write(a.fallback);
        city_level[k].write(a.city_level);
    }
}
