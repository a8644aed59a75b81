//! # anyd-py: the Python package `anyd`
//!
//! A thin PyO3 layer over `anyd-regions`: the map is read and checked by
//! [`anyd_regions::RegionMap::load`] and every lookup is [`anyd_regions::RegionIndex`]'s, so Python,
//! the CLI, the HTTP service and the pseudo-labeller give the same answer for the same point.
//! The vectorised lookup ([`PyRegionMap::lookup_many`]) reads NumPy float64 arrays in place, runs
//! without the GIL and writes its answers into new NumPy arrays: no Python object per point.
//!
//! The Python API and its types are in `anyd.pyi` (shipped in the wheel as `anyd/__init__.pyi`,
//! with `py.typed`); the docstrings below are what `help()` shows.

use std::borrow::Cow;
use std::path::PathBuf;

use anyd_regions::{
    check_lat_lon, valid_lat_lon, CoordinateError, MapError, RegionHit, RegionIndex,
    RegionMap as Map, LAT_LIMIT, LON_LIMIT, MAP_SCHEMA,
};
use numpy::ndarray::{ArrayD, IxDyn};
use numpy::prelude::*;
use numpy::{PyArray1, PyArrayDyn, PyReadonlyArrayDyn, PyUntypedArray};
use pyo3::create_exception;
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyString};

create_exception!(
    anyd,
    RegionMapError,
    PyValueError,
    "A region map that cannot be read (missing, not JSON, another schema, an inconsistent \
     vocabulary, a content hash that does not match), or a query it cannot answer (an invalid \
     coordinate, an unknown city or region id, mismatched array shapes). The message is the one \
     the `anyd` CLI prints for the same problem."
);

/// `s` as Python's repr() writes a str (single quotes), for the __repr__s.
fn py_repr(s: &str) -> String {
    format!("'{}'", s.replace('\\', "\\\\").replace('\'', "\\'"))
}

fn py_bool(b: bool) -> &'static str {
    if b {
        "True"
    } else {
        "False"
    }
}

fn map_err(err: impl std::fmt::Display) -> PyErr {
    RegionMapError::new_err(err.to_string())
}

/// A map read from text gets the given origin in its messages (a path, `<json>`).
fn with_origin(err: MapError, origin: &str) -> MapError {
    match err {
        MapError::Invalid { problem, .. } => MapError::Invalid {
            origin: origin.to_string(),
            problem,
        },
        other => other,
    }
}

fn check_within(within_m: Option<f64>) -> PyResult<Option<f64>> {
    match within_m {
        // The CLI's --within-m check and message.
        Some(m) if m.is_nan() || m < 0.0 => Err(map_err(format!(
            "invalid within_m {m}: must be a distance in metres, >= 0"
        ))),
        other => Ok(other),
    }
}

/// One region of a city: a K-means neighbourhood, or a refinement of one (`parent` set).
#[pyclass(module = "anyd", name = "Region", frozen, eq)]
#[derive(Clone, PartialEq)]
struct PyRegion {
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
}

#[pymethods]
impl PyRegion {
    fn __repr__(&self) -> String {
        format!(
            "Region(id={}, index={}, parent={}, lat={:?}, lon={:?}, points={})",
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
struct PyCity {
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

/// The answer of a single lookup.
#[pyclass(module = "anyd", name = "Hit", frozen, eq)]
#[derive(Clone, PartialEq)]
struct PyHit {
    /// Code of the city the point is in.
    #[pyo3(get)]
    city: String,
    /// Region id, e.g. `MIA-1` (or the city code for a city-level hit).
    #[pyo3(get)]
    id: String,
    /// Vocabulary index of the region: the model's region input `g`.
    #[pyo3(get)]
    index: usize,
    /// Distance from the point to the region's centroid, metres, in the city's projection
    /// (0 for a city-level hit).
    #[pyo3(get)]
    distance_m: f64,
    /// True when the point is outside every city and the nearest city within `within_m` was used.
    #[pyo3(get)]
    fallback: bool,
    /// True for the city-level id of `city_region`, False for a neighbourhood.
    #[pyo3(get)]
    city_level: bool,
}

#[pymethods]
impl PyHit {
    fn __repr__(&self) -> String {
        format!(
            "Hit(city={}, id={}, index={}, distance_m={:?}, fallback={}, city_level={})",
            py_repr(&self.city),
            py_repr(&self.id),
            self.index,
            self.distance_m,
            py_bool(self.fallback),
            py_bool(self.city_level)
        )
    }
}

/// The answers of `RegionMap.lookup_many`, one per point, as NumPy arrays of the input's shape.
///
/// `index` (int64: vocabulary index, -1 for no region), `distance_m` (float64, NaN for no region),
/// `city` (int64: position in `RegionMap.city_codes`, -1 for none) and `fallback` (bool) are made by
/// the lookup; `ids` and `city_codes` (object arrays of str, None for no region) are computed from
/// `index` and `city` when read (a NumPy `take` from the vocabulary), so a caller that only
/// needs indices pays nothing for them.
#[pyclass(module = "anyd", name = "Lookups", frozen)]
struct PyLookups {
    /// Vocabulary index per point (int64), -1 where the point has no region.
    #[pyo3(get)]
    index: Py<PyAny>,
    /// Distance to the region's centroid per point, metres (float64), NaN where no region.
    #[pyo3(get)]
    distance_m: Py<PyAny>,
    /// Position of the point's city in `RegionMap.city_codes` (int64), -1 where none.
    #[pyo3(get)]
    city: Py<PyAny>,
    /// Whether the point was placed by the `within_m` fallback (bool).
    #[pyo3(get)]
    fallback: Py<PyAny>,
    /// Vocabulary as an object array with None appended, so that `take(-1)` is None.
    id_table: Py<PyAny>,
    code_table: Py<PyAny>,
}

#[pymethods]
impl PyLookups {
    /// Region id per point (object array of str), None where the point has no region:
    /// `vocabulary[index]`, computed when read.
    #[getter]
    fn ids<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        self.id_table
            .bind(py)
            .call_method1("take", (self.index.bind(py),))
    }

    /// City code per point (object array of str), None where the point is in no city.
    #[getter]
    fn city_codes<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        self.code_table
            .bind(py)
            .call_method1("take", (self.city.bind(py),))
    }

    fn __len__(&self, py: Python<'_>) -> PyResult<usize> {
        self.index.bind(py).len()
    }

    fn __repr__(&self, py: Python<'_>) -> PyResult<String> {
        let shape = self.index.bind(py).getattr("shape")?.repr()?.to_string();
        Ok(format!("Lookups(shape={shape})"))
    }
}

/// A region map (`regions.json`, schema `anyd.regions/1`), read fully and checked on open, with
/// its lookup index. Immutable and safe to share between threads.
///
/// Open one with `RegionMap.open(path)`. The file is read once: changing or deleting it later
/// does not affect the open map.
#[pyclass(module = "anyd", name = "RegionMap", frozen)]
struct PyRegionMap {
    index: RegionIndex,
    /// Where the map came from, as messages name it: the path, or `<json>`.
    origin: String,
    path: Option<PathBuf>,
    cities: Vec<PyCity>,
    /// `vocabulary + [None]` and `city_codes + [None]` as object arrays (for `Lookups`).
    id_table: Py<PyAny>,
    code_table: Py<PyAny>,
}

/// Per-point city of `lookup_many`.
enum CityChoice {
    /// No city: the one whose extent contains the point.
    Extent(Option<f64>),
    /// Every point in this city (position in the map).
    One(usize),
    /// Point `i` in city `table[which[i]]`.
    Many { table: Vec<usize>, which: Vec<i64> },
}

/// Output columns of a vectorised lookup.
struct Columns {
    index: Vec<i64>,
    distance_m: Vec<f64>,
    city: Vec<i64>,
    fallback: Vec<bool>,
}

impl Columns {
    fn fill(
        lat: &[f64],
        lon: &[f64],
        mut lookup: impl FnMut(usize, f64, f64) -> Option<RegionHit>,
    ) -> Columns {
        let n = lat.len();
        let mut out = Columns {
            index: Vec::with_capacity(n),
            distance_m: Vec::with_capacity(n),
            city: Vec::with_capacity(n),
            fallback: Vec::with_capacity(n),
        };
        for (i, (&la, &lo)) in lat.iter().zip(lon).enumerate() {
            match lookup(i, la, lo) {
                Some(hit) => {
                    out.index.push(hit.region as i64);
                    out.distance_m.push(hit.distance_m);
                    out.city.push(hit.city as i64);
                    out.fallback.push(hit.fallback);
                }
                None => {
                    out.index.push(-1);
                    out.distance_m.push(f64::NAN);
                    out.city.push(-1);
                    out.fallback.push(false);
                }
            }
        }
        out
    }
}

/// The lookups of all points, after checking every coordinate (the first invalid one is the error).
fn lookup_columns(
    index: &RegionIndex,
    lat: &[f64],
    lon: &[f64],
    choice: &CityChoice,
) -> Result<Columns, (usize, CoordinateError)> {
    if let Some(i) = lat
        .iter()
        .zip(lon)
        .position(|(&la, &lo)| !valid_lat_lon(la, lo))
    {
        let err = check_lat_lon(lat[i], lon[i]).expect_err("invalid point");
        return Err((i, err));
    }
    Ok(match choice {
        CityChoice::Extent(None) => Columns::fill(lat, lon, |_, la, lo| index.lookup(la, lo)),
        CityChoice::Extent(Some(m)) => {
            Columns::fill(lat, lon, |_, la, lo| index.lookup_within(la, lo, *m))
        }
        CityChoice::One(c) => Columns::fill(lat, lon, |_, la, lo| index.lookup_in_city(*c, la, lo)),
        CityChoice::Many { table, which } => Columns::fill(lat, lon, |i, la, lo| {
            let c = table[which[i] as usize];
            index.lookup_in_city(c, la, lo)
        }),
    })
}

/// A float64 NumPy array argument: an ndarray of another dtype is a TypeError (float32 would lose
/// ~0.1 m of precision, ints and objects are a mistake); anything else (a list, a float) goes
/// through `numpy.asarray(x, dtype=float64)`.
fn float64_array<'py>(
    py: Python<'py>,
    name: &str,
    value: &Bound<'py, PyAny>,
) -> PyResult<PyReadonlyArrayDyn<'py, f64>> {
    let array = match value.cast::<PyUntypedArray>() {
        Ok(array) => array.clone(),
        Err(_) => {
            let kwargs = PyDict::new(py);
            kwargs.set_item("dtype", "float64")?;
            let converted = py
                .import("numpy")?
                .call_method("asarray", (value,), Some(&kwargs))
                .map_err(|err| {
                    PyTypeError::new_err(format!(
                        "{name} must be a NumPy array of float64 (or a sequence of floats): {err}"
                    ))
                })?;
            converted.cast_into::<PyUntypedArray>()?
        }
    };
    let dtype = array.dtype();
    if !dtype.is_equiv_to(&numpy::dtype::<f64>(py)) {
        return Err(PyTypeError::new_err(format!(
            "{name} must be an array of float64 (native byte order), got dtype {}; convert it with \
             {name}.astype(numpy.float64)",
            dtype.str()?
        )));
    }
    let typed = array.cast_into::<PyArrayDyn<f64>>()?;
    typed
        .try_readonly()
        .map_err(|err| PyValueError::new_err(format!("{name}: {err}")))
}

/// The elements of a read-only array in C order, borrowed when the array is C-contiguous.
fn c_order<'a>(array: &'a PyReadonlyArrayDyn<'_, f64>) -> Cow<'a, [f64]> {
    let view = array.as_array();
    match view.to_slice() {
        Some(slice) => Cow::Borrowed(slice),
        None => Cow::Owned(view.iter().copied().collect()),
    }
}

fn shape_text(shape: &[usize]) -> String {
    match shape {
        [n] => format!("({n},)"),
        _ => format!(
            "({})",
            shape
                .iter()
                .map(|n| n.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    }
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
                    })
                    .collect(),
            })
            .collect();
        let codes: Vec<String> = cities.iter().map(|c| c.code.clone()).collect();
        Ok(Self {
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
        let which: Vec<i64> = inverse
            .call_method1("astype", ("int64",))?
            .call_method1("reshape", (-1,))?
            .extract()?;
        Ok(CityChoice::Many { table, which })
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
    /// An invalid coordinate (NaN, infinite, beyond ±90 / ±180) raises RegionMapError with the
    /// CLI's message, e.g. `invalid latitude "95": must be within [-90, 90] degrees`; so does an
    /// unknown city. Holds the GIL (a single lookup takes less time than releasing it).
    #[pyo3(signature = (lat, lon, city = None, *, within_m = None))]
    fn lookup(
        &self,
        lat: f64,
        lon: f64,
        city: Option<&str>,
        within_m: Option<f64>,
    ) -> PyResult<Option<PyHit>> {
        let within_m = check_within(within_m)?;
        check_lat_lon(lat, lon).map_err(map_err)?;
        let hit = match (city, within_m) {
            (Some(code), _) => self
                .index
                .lookup_in_city(self.city_position(code)?, lat, lon),
            (None, Some(m)) => self.index.lookup_within(lat, lon, m),
            (None, None) => self.index.lookup(lat, lon),
        };
        Ok(hit.map(|h| self.hit(&h)))
    }

    /// The regions of many points at once: `lat` and `lon` are NumPy float64 arrays of one shape
    /// (any shape; other dtypes are a TypeError, lists are converted). Returns `Lookups`, arrays
    /// of that shape: `index` (int64, -1 for no region), `distance_m` (NaN for no region), `city`,
    /// `fallback`, and `ids` / `city_codes` computed from them when read.
    ///
    /// `city` is None (each point's city from the extents, as `lookup`; `within_m` as there), a
    /// code for all points, or an array of codes of the points' shape. The lookup runs without
    /// the GIL, one thread per call, and makes no Python object per point.
    ///
    /// Every coordinate is checked first: the first invalid one raises RegionMapError
    /// `point {i}: invalid latitude "NaN": …` (i = flat index), as `anyd regions lookup -` names
    /// the line. Mismatched shapes raise RegionMapError too.
    #[pyo3(signature = (lat, lon, city = None, *, within_m = None))]
    fn lookup_many<'py>(
        &self,
        py: Python<'py>,
        lat: &Bound<'py, PyAny>,
        lon: &Bound<'py, PyAny>,
        city: Option<&Bound<'py, PyAny>>,
        within_m: Option<f64>,
    ) -> PyResult<PyLookups> {
        let within_m = check_within(within_m)?;
        let lat = float64_array(py, "lat", lat)?;
        let lon = float64_array(py, "lon", lon)?;
        let shape = lat.shape().to_vec();
        if lon.shape() != shape.as_slice() {
            return Err(map_err(format!(
                "lat and lon have different shapes: {} and {}",
                shape_text(&shape),
                shape_text(lon.shape())
            )));
        }
        let choice = self.city_choice(py, city, within_m, &shape)?;
        let (lat_c, lon_c) = (c_order(&lat), c_order(&lon));
        let index = &self.index;
        let columns = py
            .detach(|| lookup_columns(index, &lat_c, &lon_c, &choice))
            .map_err(|(i, err)| map_err(format!("point {i}: {err}")))?;
        let shaped = |v: Vec<i64>| -> PyResult<Py<PyAny>> {
            Ok(ArrayD::from_shape_vec(IxDyn(&shape), v)
                .map_err(|e| PyValueError::new_err(e.to_string()))?
                .into_pyarray(py)
                .into_any()
                .unbind())
        };
        let distance = ArrayD::from_shape_vec(IxDyn(&shape), columns.distance_m)
            .map_err(|e| PyValueError::new_err(e.to_string()))?
            .into_pyarray(py)
            .into_any()
            .unbind();
        let fallback = ArrayD::from_shape_vec(IxDyn(&shape), columns.fallback)
            .map_err(|e| PyValueError::new_err(e.to_string()))?
            .into_pyarray(py)
            .into_any()
            .unbind();
        Ok(PyLookups {
            index: shaped(columns.index)?,
            distance_m: distance,
            city: shaped(columns.city)?,
            fallback,
            id_table: self.id_table.clone_ref(py),
            code_table: self.code_table.clone_ref(py),
        })
    }

    /// The region of a frame whose city is known but not its position (no GPS): the city-level
    /// id (the code, `city_level` True), or in a map from before anyd 0.2 the region a lookup of
    /// the city's origin gives. RegionMapError for an unknown city.
    fn city_region(&self, city: &str) -> PyResult<PyHit> {
        self.city_position(city)?;
        let hit = self.index.city_region(city).ok_or_else(|| {
            map_err(format!(
                "city '{city}' of region map {} has no regions and no city-level id",
                self.origin
            ))
        })?;
        Ok(self.hit(&hit))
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

/// The text of a region map made by hand (a test fixture, a derived map), sealed as
/// `anyd regions build` writes one: floats rounded to the file's precision and `content_hash`
/// set. The schema and vocabulary are checked (RegionMapError), the recorded hash is not.
#[pyfunction]
fn seal(py: Python<'_>, text: &str) -> PyResult<String> {
    py.detach(|| Map::from_json_unsealed(text).map(|m| m.to_json()))
        .map_err(map_err)
}

/// Region maps from anyd in Python: open a `regions.json`, look up points one by one or as
/// NumPy arrays. One implementation with the `anyd` CLI and service (the Rust crate
/// anyd-regions), so answers agree to the bit.
///
/// >>> import anyd, numpy as np
/// >>> m = anyd.RegionMap.open("data/regions.json")
/// >>> m.lookup_many(np.array([25.7617]), np.array([-80.1918])).ids
/// array(['MIA-1'], dtype=object)
#[pymodule(name = "anyd")]
fn anyd_module(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("RegionMapError", m.py().get_type::<RegionMapError>())?;
    m.add_class::<PyRegionMap>()?;
    m.add_class::<PyCity>()?;
    m.add_class::<PyRegion>()?;
    m.add_class::<PyHit>()?;
    m.add_class::<PyLookups>()?;
    m.add_function(wrap_pyfunction!(seal, m)?)?;
    m.add("MAP_SCHEMA", MAP_SCHEMA)?;
    m.add("LAT_LIMIT", LAT_LIMIT)?;
    m.add("LON_LIMIT", LON_LIMIT)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add("BUILD_PROFILE", env!("ANYD_PY_PROFILE"))?;
    Ok(())
}
