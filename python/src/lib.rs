//! # anyd-py: the Python package `anyd`
//!
//! A thin PyO3 layer over `anyd-regions`: the map is read and checked by
//! [`anyd_regions::RegionMap::load`] and every lookup is [`anyd_regions::RegionIndex`]'s, so Python,
//! the CLI, the HTTP service and the pseudo-labeller give the same answer for the same point.
//! The vectorised lookup (`RegionMap.lookup_many`) reads NumPy arrays of any real dtype in place,
//! runs without the GIL and writes its answers into NumPy arrays (new, or the caller's `out=`):
//! no Python object per point.
//!
//! Modules: `map` (`RegionMap`, `City`, `Region` and the lookups), `hits` (`Hit`, `Lookups`),
//! `errors` (`RegionMapError`, messages), `convert` (NumPy arrays in and out), `batch` (the
//! GIL-free loop). The Python API and its types are in `anyd.pyi` (shipped in the wheel as
//! `anyd/__init__.pyi`, with `py.typed`, and checked against the module by `mypy.stubtest` in
//! python/tests); the docstrings are what `help()` shows.

mod batch;
mod convert;
mod errors;
mod hits;
mod map;

use anyd_regions::{RegionMap as Map, LAT_LIMIT, LON_LIMIT, MAP_SCHEMA};
use pyo3::prelude::*;

use errors::{map_err, RegionMapError};

/// `s` as Python's repr() writes a str (single quotes), for the __repr__s.
pub(crate) fn py_repr(s: &str) -> String {
    format!("'{}'", s.replace('\\', "\\\\").replace('\'', "\\'"))
}

pub(crate) fn py_bool(b: bool) -> &'static str {
    if b {
        "True"
    } else {
        "False"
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
    m.add_class::<map::PyRegionMap>()?;
    m.add_class::<map::PyCity>()?;
    m.add_class::<map::PyRegion>()?;
    m.add_class::<hits::PyHit>()?;
    m.add_class::<hits::PyLookups>()?;
    m.add_function(wrap_pyfunction!(seal, m)?)?;
    m.add("MAP_SCHEMA", MAP_SCHEMA)?;
    m.add("LAT_LIMIT", LAT_LIMIT)?;
    m.add("LON_LIMIT", LON_LIMIT)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add("BUILD_PROFILE", env!("ANYD_PY_PROFILE"))?;
    Ok(())
}
