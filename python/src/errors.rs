//! `RegionMapError` and the messages of refused queries: every map and query error carries the
//! Rust (CLI) message, so Python and `anyd regions lookup` say the same thing.

use anyd_regions::MapError;
use pyo3::create_exception;
use pyo3::exceptions::PyValueError;
use pyo3::PyErr;

create_exception!(
    anyd,
    RegionMapError,
    PyValueError,
    "A region map that cannot be read (missing, not JSON, another schema, an inconsistent \
     vocabulary, a content hash that does not match), or a query it cannot answer (an invalid \
     coordinate, an unknown city or region id, mismatched array shapes). The message is the one \
     the `anyd` CLI prints for the same problem."
);

pub(crate) fn map_err(err: impl std::fmt::Display) -> PyErr {
    RegionMapError::new_err(err.to_string())
}

/// A map read from text gets the given origin in its messages (a path, `<json>`).
pub(crate) fn with_origin(err: MapError, origin: &str) -> MapError {
    match err {
        MapError::Invalid { problem, .. } => MapError::Invalid {
            origin: origin.to_string(),
            problem,
        },
        other => other,
    }
}

pub(crate) fn check_within(within_m: Option<f64>) -> Result<Option<f64>, PyErr> {
    match within_m {
        // The CLI's --within-m check and message.
        Some(m) if m.is_nan() || m < 0.0 => Err(map_err(format!(
            "invalid within_m {m}: must be a distance in metres, >= 0"
        ))),
        other => Ok(other),
    }
}

/// `(3,)`, `(2, 4)`, `()`: a shape as NumPy prints it.
pub(crate) fn shape_text(shape: &[usize]) -> String {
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

/// The refused point `flat` (an index in C order) of an array of `shape`: `point 17` for 1-D
/// and 0-d arrays (as `anyd regions lookup -` names a line), `point 5 (index (1, 2))` otherwise.
pub(crate) fn point_name(flat: usize, shape: &[usize]) -> String {
    if shape.len() <= 1 {
        return format!("point {flat}");
    }
    let mut rest = flat;
    let mut at = vec![0; shape.len()];
    for (axis, &n) in shape.iter().enumerate().rev() {
        if n > 0 {
            at[axis] = rest % n;
            rest /= n;
        }
    }
    format!("point {flat} (index {})", shape_text(&at))
}
