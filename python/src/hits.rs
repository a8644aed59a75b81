//! The answers: `Hit` (one point) and `Lookups` (NumPy arrays, one element per point).

use pyo3::prelude::*;

use crate::{py_bool, py_repr};

/// The answer of a single lookup.
#[pyclass(module = "anyd", name = "Hit", frozen, eq)]
#[derive(Clone, PartialEq)]
pub(crate) struct PyHit {
    /// Code of the city the point is in.
    #[pyo3(get)]
    pub(crate) city: String,
    /// Region id, e.g. `MIA-1` (or the city code for a city-level hit).
    #[pyo3(get)]
    pub(crate) id: String,
    /// Vocabulary index of the region: the model's region input `g`.
    #[pyo3(get)]
    pub(crate) index: usize,
    /// Distance from the point to the region's centroid, metres, in the city's projection
    /// (0 for a city-level hit).
    #[pyo3(get)]
    pub(crate) distance_m: f64,
    /// True when the point is outside every city and the nearest city within `within_m` was used.
    #[pyo3(get)]
    pub(crate) fallback: bool,
    /// True for the city-level id (`city_region`, or a point of a known city without a
    /// position), False for a neighbourhood.
    #[pyo3(get)]
    pub(crate) city_level: bool,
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
/// `city` (int64: position in `RegionMap.city_codes`, -1 for none), `fallback` and `city_level`
/// (bool) are made by the lookup (or are the `out=` arrays); `ids` and `city_codes` (object
/// arrays of str, None for no region) are computed from `index` and `city` when read (a NumPy
/// `take` from the vocabulary), so a caller that only needs indices pays nothing for them.
#[pyclass(module = "anyd", name = "Lookups", frozen)]
pub(crate) struct PyLookups {
    /// Vocabulary index per point (int64), -1 where the point has no region.
    #[pyo3(get)]
    pub(crate) index: Py<PyAny>,
    /// Distance to the region's centroid per point, metres (float64), NaN where no region, 0 for
    /// a city-level id.
    #[pyo3(get)]
    pub(crate) distance_m: Py<PyAny>,
    /// Position of the point's city in `RegionMap.city_codes` (int64), -1 where none.
    #[pyo3(get)]
    pub(crate) city: Py<PyAny>,
    /// Whether the point was placed by the `within_m` fallback (bool).
    #[pyo3(get)]
    pub(crate) fallback: Py<PyAny>,
    /// Whether the answer is the city-level id of the point's city (bool): a point of a known
    /// city without a position (NaN lat or lon).
    #[pyo3(get)]
    pub(crate) city_level: Py<PyAny>,
    /// Vocabulary as an object array with None appended, so that `take(-1)` is None.
    pub(crate) id_table: Py<PyAny>,
    pub(crate) code_table: Py<PyAny>,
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
