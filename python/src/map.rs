//! The map classes: `RegionMap` (a checked map and its lookup index), `City`, `Region`; the
//! scalar and vectorised lookups.

use std::path::PathBuf;

use anyd_regions::{check_lat_lon, CoordinateError, RegionHit, RegionIndex, RegionMap as Map};
use numpy::prelude::*;
use numpy::PyArray1;
use pyo3::exceptions::PyTypeError;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyString};

use crate::batch::{self, Answer, CityChoice, Sinks};
use crate::convert::{check_out, AnswerArray, Coords};
use crate::errors::{check_within, map_err, point_name, shape_text, with_origin};
use crate::hits::{PyHit, PyLookups};
use crate::py_repr;

/// One region of a city: a K-means neighbourhood, or a refinement of one (`parent` set).
#[pyclass(module = "anyd", name = "Region", frozen, eq)]
#[derive(Clone, PartialEq)]
pub(crate) struct PyRegion {
    /// Stable id, e.g. `MIA-1` (`MIA-1.0` for a refinement of `MIA-1`).
    #[pyo3(get)]
    id: String,
    /// Vocabulary index of the id: the model's region input `g`.
    #[pyo3(get)]
    index: usize,
    /// Id of the region this one refines, or None for a top-level neighbourhood.
    #[pyo3(get)]
    parent: Option<String>,
    /// Centroid latitude, degrees.
    #[pyo3(get)]
    lat: f64,
    /// Centroid longitude, degrees.
    #[pyo3(get)]
    lon: f64,
    /// Trace points the build assigned to this region.
    #[pyo3(get)]
    points: u64,
    /// (lat, lon) of the region's further centroids, degrees: empty but for a region drawn with
    /// several (`anyd regions build --builder speed-classes`, `area-classes` or
    /// `speed-likelihood`), the union of their cells.
    #[pyo3(get)]
    sites: Vec<(f64, f64)>,
}

#[pymethods]
impl PyRegion {
    fn __repr__(&self) -> String {
        let sites = if self.sites.is_empty() {
            String::new()
        } else {
            format!(", sites={}", self.sites.len())
        };
        format!(
            "Region(id={}, index={}, parent={}, lat={:?}, lon={:?}, points={}{sites})",
            py_repr(&self.id),
            self.index,
            self.parent.as_deref().map_or("None".to_string(), py_repr),
            self.lat,
            self.lon,
            self.points
        )
    }
}

/// One city of a region map: its extent, projection origin and regions.
#[pyclass(module = "anyd", name = "City", frozen)]
#[derive(Clone)]
pub(crate) struct PyCity {
    /// City code, e.g. `MIA`.
    #[pyo3(get)]
    code: String,
    /// City name, e.g. `Miami`.
    #[pyo3(get)]
    name: String,
    /// Position of the city in the map (`RegionMap.city_codes[position]` is this city): what
    /// `Lookups.city` holds.
    #[pyo3(get)]
    position: usize,
    /// (lat, lon) of the origin of the city's local projection (its centre), degrees.
    #[pyo3(get)]
    origin: (f64, f64),
    /// (west, south, east, north), degrees: the rectangle a point must be in to be in the city.
    #[pyo3(get)]
    extent: (f64, f64, f64, f64),
    /// Number of top-level clusters.
    #[pyo3(get)]
    k: usize,
    /// Vocabulary index of the city-level id (the code itself): the region of a frame whose city
    /// is known but not its position. None in maps from before anyd 0.2.
    #[pyo3(get)]
    city_level: Option<usize>,
    /// Ids this city had in an earlier map but no longer has a cluster for: they keep their
    /// vocabulary index, and no lookup returns them.
    #[pyo3(get)]
    retired: Vec<String>,
    regions: Vec<PyRegion>,
}

#[pymethods]
impl PyCity {
    /// All regions of the city in map order: top-level neighbourhoods first, refinements after
    /// their parent.
    #[getter]
    fn regions(&self) -> Vec<PyRegion> {
        self.regions.clone()
    }

    /// The top-level neighbourhoods (`parent` is None), in map order: the regions the city-level
    /// id is the parent of.
    #[getter]
    fn neighbourhoods(&self) -> Vec<PyRegion> {
        self.regions
            .iter()
            .filter(|r| r.parent.is_none())
            .cloned()
            .collect()
    }

    fn __repr__(&self) -> String {
        format!(
            "City(code={}, name={}, k={}, regions={})",
            py_repr(&self.code),
            py_repr(&self.name),
            self.k,
            self.regions.len()
        )
    }
}

/// A region map (`regions.json`, schema `anyd.regions/1`), read fully and checked on open, with
/// its lookup index. Immutable and safe to share between threads.
///
/// Open one with `RegionMap.open(path)`. The file is read once: changing or deleting it later
/// does not affect the open map.
#[pyclass(module = "anyd", name = "RegionMap", frozen)]
pub(crate) struct PyRegionMap {
    index: RegionIndex,
    /// Where the map came from, as messages name it: the path, or `<json>`.
    origin: String,
    path: Option<PathBuf>,
    cities: Vec<PyCity>,
    /// `vocabulary + [None]` and `city_codes + [None]` as object arrays (for `Lookups`).
    id_table: Py<PyAny>,
    code_table: Py<PyAny>,
    /// Per city, the answer for one of its points without a position (its `city_region`).
    no_position: Vec<Answer>,
}

fn object_table<'py>(py: Python<'py>, items: &[String]) -> PyResult<Py<PyAny>> {
    let mut objects: Vec<Py<PyAny>> = items
        .iter()
        .map(|s| PyString::new(py, s).into_any().unbind())
        .collect();
    objects.push(py.None());
    Ok(PyArray1::from_vec(py, objects).into_any().unbind())
}

impl PyRegionMap {
    fn new(py: Python<'_>, map: Map, origin: String, path: Option<PathBuf>) -> PyResult<Self> {
        let index = py.detach(|| RegionIndex::new(&map));
        let map = index.map();
        let cities: Vec<PyCity> = map
            .cities
            .iter()
            .enumerate()
            .map(|(position, c)| PyCity {
                code: c.code.clone(),
                name: c.name.clone(),
                position,
                origin: (c.origin.lat, c.origin.lon),
                extent: (c.extent.west, c.extent.south, c.extent.east, c.extent.north),
                k: c.k,
                city_level: index.region_index(&c.code),
                retired: c.retired.clone(),
                regions: c
                    .regions
                    .iter()
                    .map(|r| PyRegion {
                        id: r.id.clone(),
                        // check_vocabulary: every region id is in the vocabulary.
                        index: index.region_index(&r.id).unwrap_or(usize::MAX),
                        parent: r.parent.clone(),
                        lat: r.centroid.lat,
                        lon: r.centroid.lon,
                        points: r.points,
                        sites: r.sites.iter().map(|s| (s.lat, s.lon)).collect(),
                    })
                    .collect(),
            })
            .collect();
        let codes: Vec<String> = cities.iter().map(|c| c.code.clone()).collect();
        let no_position = codes
            .iter()
            .map(|code| Answer::without_position(&index, code))
            .collect();
        Ok(Self {
            no_position,
            id_table: object_table(py, &map.vocabulary)?,
            code_table: object_table(py, &codes)?,
            cities,
            origin,
            path,
            index,
        })
    }

    fn map(&self) -> &Map {
        self.index.map()
    }

    fn city_position(&self, code: &str) -> PyResult<usize> {
        self.index.city_index(code).ok_or_else(|| {
            map_err(format!(
                "city '{code}' is not in region map {} (cities: {})",
                self.origin,
                self.cities
                    .iter()
                    .map(|c| c.code.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            ))
        })
    }

    /// `city_region` of the city at `position`.
    fn city_region_of(&self, position: usize) -> PyResult<PyHit> {
        let code = &self.cities[position].code;
        let hit = self.index.city_region(code).ok_or_else(|| {
            map_err(format!(
                "city '{code}' of region map {} has no regions and no city-level id",
                self.origin
            ))
        })?;
        Ok(self.hit(&hit))
    }

    fn hit(&self, hit: &RegionHit) -> PyHit {
        PyHit {
            city: self.index.city_code(hit).to_string(),
            id: self.index.region_id(hit).to_string(),
            index: hit.region,
            distance_m: hit.distance_m,
            fallback: hit.fallback,
            city_level: self.index.is_city_level(hit),
        }
    }

    fn city_choice(
        &self,
        py: Python<'_>,
        city: Option<&Bound<'_, PyAny>>,
        within_m: Option<f64>,
        shape: &[usize],
    ) -> PyResult<CityChoice> {
        let Some(city) = city.filter(|c| !c.is_none()) else {
            return Ok(CityChoice::Extent(within_m));
        };
        if let Ok(code) = city.cast::<PyString>() {
            return Ok(CityChoice::One(self.city_position(code.to_str()?)?));
        }
        let numpy = py.import("numpy")?;
        let codes = numpy.call_method1("asarray", (city,))?;
        let city_shape: Vec<usize> = codes.getattr("shape")?.extract()?;
        if city_shape != shape {
            return Err(map_err(format!(
                "city has shape {} but lat and lon have shape {}",
                shape_text(&city_shape),
                shape_text(shape)
            )));
        }
        let kwargs = PyDict::new(py);
        kwargs.set_item("return_inverse", true)?;
        let (unique, inverse): (Bound<'_, PyAny>, Bound<'_, PyAny>) = numpy
            .call_method("unique", (codes.call_method0("ravel")?,), Some(&kwargs))?
            .extract()?;
        let mut table = Vec::new();
        for code in unique.try_iter()? {
            let code = code?;
            let code = code.cast::<PyString>().map_err(|_| {
                PyTypeError::new_err(format!(
                    "city must be a str or an array of city codes (str), got an element {}",
                    code.repr().map_or("?".to_string(), |r| r.to_string())
                ))
            })?;
            table.push(self.city_position(code.to_str()?)?);
        }
        let inverse = inverse
            .call_method1("astype", ("int64",))?
            .call_method1("reshape", (-1,))?;
        let inverse = inverse.cast::<PyArray1<i64>>()?.readonly();
        let cities = inverse
            .as_array()
            .iter()
            .map(|&u| table[u as usize] as u32)
            .collect();
        Ok(CityChoice::Many(cities))
    }
}

#[pymethods]
impl PyRegionMap {
    /// Open and check a region map file (`regions.json`): schema `anyd.regions/1`, a consistent
    /// vocabulary and a content hash that matches the content, as `anyd regions lookup` does.
    ///
    /// The file is read fully, once. Raises RegionMapError (with the CLI's message) for a missing,
    /// unreadable, corrupt, edited or future-schema map.
    #[staticmethod]
    fn open(py: Python<'_>, path: PathBuf) -> PyResult<Self> {
        let map = py.detach(|| Map::load(&path)).map_err(map_err)?;
        let origin = path.display().to_string();
        Self::new(py, map, origin, Some(path))
    }

    /// A region map from the text of a `regions.json`, checked as `open` checks a file; `origin`
    /// names it in messages.
    #[staticmethod]
    #[pyo3(signature = (text, origin = "<json>"))]
    fn from_json(py: Python<'_>, text: &str, origin: &str) -> PyResult<Self> {
        let map = py
            .detach(|| Map::from_json(text))
            .map_err(|err| map_err(with_origin(err, origin)))?;
        Self::new(py, map, origin.to_string(), None)
    }

    /// The map as the exact text of its `regions.json` (sealed, pretty JSON).
    fn to_json(&self) -> String {
        self.map().to_json()
    }

    fn __reduce__<'py>(slf: &Bound<'py, Self>) -> PyResult<(Bound<'py, PyAny>, (String, String))> {
        let this = slf.get();
        let from_json = slf.get_type().getattr("from_json")?;
        Ok((from_json, (this.to_json(), this.origin.clone())))
    }

    /// The map's version: its content hash, `sha256:…` over the canonical JSON (what models
    /// record as `anyd.region_map_hash`).
    #[getter]
    fn version(&self) -> String {
        self.map().content_hash.clone()
    }

    /// The same as `version` (the name the file uses).
    #[getter]
    fn content_hash(&self) -> String {
        self.map().content_hash.clone()
    }

    /// The schema tag, `anyd.regions/1`.
    #[getter]
    fn schema(&self) -> String {
        self.map().schema.clone()
    }

    /// The tool that wrote the map, e.g. `anyd 0.1.0`.
    #[getter]
    fn generator(&self) -> String {
        self.map().generator.clone()
    }

    /// The file the map was opened from (None for `from_json`).
    #[getter]
    fn path(&self) -> Option<PathBuf> {
        self.path.clone()
    }

    /// How messages name the map: its path, or the `origin` given to `from_json`.
    #[getter]
    fn origin(&self) -> String {
        self.origin.clone()
    }

    /// All region ids in index order (a new list each time): `vocabulary[g]` is the id of the
    /// model's region input `g`. Holds the regions, retired ids and the city-level ids.
    #[getter]
    fn vocabulary(&self) -> Vec<String> {
        self.map().vocabulary.clone()
    }

    /// City code → City, in map order.
    #[getter]
    fn cities<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let dict = PyDict::new(py);
        for c in &self.cities {
            dict.set_item(&c.code, c.clone())?;
        }
        Ok(dict)
    }

    /// City codes in map order (`Lookups.city` indexes this list).
    #[getter]
    fn city_codes(&self) -> Vec<String> {
        self.cities.iter().map(|c| c.code.clone()).collect()
    }

    /// Region id → trace points the build assigned to it, for every region of every city (not
    /// retired or city-level ids).
    #[getter]
    fn points<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let dict = PyDict::new(py);
        for r in self.cities.iter().flat_map(|c| &c.regions) {
            dict.set_item(&r.id, r.points)?;
        }
        Ok(dict)
    }

    /// City code → vocabulary index of its city-level id, for the cities that have one (all of
    /// them in maps built by anyd 0.2 or later).
    fn city_levels<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let dict = PyDict::new(py);
        for c in &self.cities {
            if let Some(level) = c.city_level {
                dict.set_item(&c.code, level)?;
            }
        }
        Ok(dict)
    }

    /// The city with this code; RegionMapError if the map has none.
    fn city(&self, code: &str) -> PyResult<PyCity> {
        Ok(self.cities[self.city_position(code)?].clone())
    }

    /// Vocabulary index of a region id (or city-level id); RegionMapError if it is not in the
    /// vocabulary.
    fn index_of(&self, id: &str) -> PyResult<usize> {
        self.index.region_index(id).ok_or_else(|| {
            map_err(format!(
                "region id '{id}' is not in the vocabulary of region map {}",
                self.origin
            ))
        })
    }

    /// The region of one point, or None if it is in no city.
    ///
    /// Without `city`: the city whose extent contains the point (the nearest origin where
    /// extents overlap), then the nearest centroid in the city's projection, descending into
    /// refinements — `anyd regions lookup`'s answer. With `within_m`, a point outside every city
    /// goes to the nearest city whose extent is within that many metres (`fallback` set).
    /// With `city` (a code): the point is taken to be in that city, whatever its extent (how a
    /// frame of a known city is placed).
    ///
    /// NaN lat or lon is no position: None, or with `city` that city's `city_region` (the
    /// city-level id, `city_level` True), as `lookup_many` answers it. A value beyond ±90 / ±180
    /// (infinities included) raises RegionMapError with the CLI's message, e.g.
    /// `invalid latitude "95": must be within [-90, 90] degrees`; so does an unknown city. Holds
    /// the GIL (a single lookup takes less time than releasing it).
    #[pyo3(signature = (lat, lon, city = None, *, within_m = None))]
    fn lookup(
        &self,
        lat: f64,
        lon: f64,
        city: Option<&str>,
        within_m: Option<f64>,
    ) -> PyResult<Option<PyHit>> {
        let within_m = check_within(within_m)?;
        let city = city.map(|code| self.city_position(code)).transpose()?;
        // NaN passes the check as a position (the other coordinate is still checked).
        let check = |v: f64| if v.is_nan() { 0.0 } else { v };
        check_lat_lon(check(lat), check(lon)).map_err(map_err)?;
        if lat.is_nan() || lon.is_nan() {
            // As lookup_many: a city without regions or city-level id has no answer either.
            let code = city.map(|c| self.cities[c].code.as_str());
            let hit = code.and_then(|code| self.index.city_region(code));
            return Ok(hit.map(|h| self.hit(&h)));
        }
        let hit = match (city, within_m) {
            (Some(c), _) => self.index.lookup_in_city(c, lat, lon),
            (None, Some(m)) => self.index.lookup_within(lat, lon, m),
            (None, None) => self.index.lookup(lat, lon),
        };
        Ok(hit.map(|h| self.hit(&h)))
    }

    /// The regions of many points at once: `lat` and `lon` are NumPy arrays of one shape (any
    /// shape) and any real dtype — float16/32/64, signed or unsigned integers, either byte
    /// order, any strides — read where they lie (C-contiguous float64 without any conversion,
    /// others converted a chunk at a time; lists and scalars go through `numpy.asarray`).
    /// Returns `Lookups`, arrays of that shape: `index` (int64, -1 for no region), `distance_m`
    /// (NaN for no region), `city`, `fallback`, `city_level`, and `ids` / `city_codes` computed
    /// from them when read.
    ///
    /// `city` is None (each point's city from the extents, as `lookup`; `within_m` as there), a
    /// code for all points, or an array of codes of the points' shape. The lookup runs without
    /// the GIL, one thread per call, and makes no Python object per point.
    ///
    /// NaN lat or lon is no position (a gap in a GPS column): index -1, or where the point's city
    /// is given, the city's `city_region` (its city-level id, `city_level` True, distance 0), as
    /// the pseudo-labeller places a frame without GPS. A value beyond ±90 / ±180 (infinities
    /// included) raises RegionMapError naming the first such point, `point {i}: invalid latitude
    /// "95": …` (i = flat index in C order, and the N-d index for N-d arrays), as
    /// `anyd regions lookup -` names the line. Mismatched shapes raise RegionMapError too.
    ///
    /// `out` (optional) is a dict of arrays for some or all of the fields `index`, `distance_m`,
    /// `city` (int64), `fallback`, `city_level` (bool), of the points' shape, any strides: the
    /// answers are written there and the returned `Lookups` holds those arrays (the others are
    /// new), so a loop over chunks allocates nothing. A wrong dtype is a TypeError, a wrong
    /// shape, a read-only array or one sharing memory with the input a ValueError. After an
    /// error `out` may hold the answers of the points before the refused one.
    #[pyo3(signature = (lat, lon, city = None, *, within_m = None, out = None))]
    fn lookup_many<'py>(
        &self,
        py: Python<'py>,
        lat: &Bound<'py, PyAny>,
        lon: &Bound<'py, PyAny>,
        city: Option<&Bound<'py, PyAny>>,
        within_m: Option<f64>,
        out: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<PyLookups> {
        let within_m = check_within(within_m)?;
        let out = check_out(out)?;
        let lat = Coords::new(py, "lat", lat)?;
        let lon = Coords::new(py, "lon", lon)?;
        let shape = lat.shape().to_vec();
        if lon.shape() != shape.as_slice() {
            return Err(map_err(format!(
                "lat and lon have different shapes: {} and {}",
                shape_text(&shape),
                shape_text(lon.shape())
            )));
        }
        let choice = self.city_choice(py, city, within_m, &shape)?;
        let out = out.as_ref();
        let mut index = AnswerArray::<i64>::new(py, out, "index", &shape)?;
        let mut distance_m = AnswerArray::<f64>::new(py, out, "distance_m", &shape)?;
        let mut city = AnswerArray::<i64>::new(py, out, "city", &shape)?;
        let mut fallback = AnswerArray::<bool>::new(py, out, "fallback", &shape)?;
        let mut city_level = AnswerArray::<bool>::new(py, out, "city_level", &shape)?;
        let n = shape.iter().product();
        let sinks = Sinks {
            index: index.sink(),
            distance_m: distance_m.sink(),
            city: city.sink(),
            fallback: fallback.sink(),
            city_level: city_level.sink(),
        };
        let (lat_column, lon_column) = (lat.column(), lon.column());
        let (map_index, no_position) = (&self.index, &self.no_position[..]);
        py.detach(|| {
            batch::run(
                map_index,
                lat_column,
                lon_column,
                n,
                &choice,
                no_position,
                sinks,
            )
        })
        .map_err(|refused| {
            let coords = match refused.axis {
                anyd_regions::CoordinateAxis::Latitude => &lat,
                anyd_regions::CoordinateAxis::Longitude => &lon,
            };
            let err = CoordinateError::OutOfRange {
                axis: refused.axis,
                text: coords.text_at(refused.flat),
            };
            map_err(format!("{}: {err}", point_name(refused.flat, &shape)))
        })?;
        Ok(PyLookups {
            index: index.into_array(),
            distance_m: distance_m.into_array(),
            city: city.into_array(),
            fallback: fallback.into_array(),
            city_level: city_level.into_array(),
            id_table: self.id_table.clone_ref(py),
            code_table: self.code_table.clone_ref(py),
        })
    }

    /// The region of a frame whose city is known but not its position (no GPS): the city-level
    /// id (the code, `city_level` True), or in a map from before anyd 0.2 the region a lookup of
    /// the city's origin gives. RegionMapError for an unknown city.
    fn city_region(&self, city: &str) -> PyResult<PyHit> {
        self.city_region_of(self.city_position(city)?)
    }

    fn __len__(&self) -> usize {
        self.map().vocabulary.len()
    }

    fn __repr__(&self) -> String {
        format!(
            "RegionMap({}, version={}, cities={}, vocabulary={})",
            py_repr(&self.origin),
            py_repr(&self.map().content_hash),
            self.cities.len(),
            self.map().vocabulary.len()
        )
    }
}
