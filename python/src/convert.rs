//! NumPy in and out of `lookup_many`: coordinate arrays of any real dtype, byte order and strides
//! read where they lie (converted to f64 a chunk at a time, never as a whole), and the answer
//! arrays, new or the caller's `out=`.

use anyd_regions::coordinate_text;
use numpy::ndarray::iter::{Iter, IterMut};
use std::mem::MaybeUninit;

use numpy::ndarray::{ArrayViewD, IxDyn};
use numpy::prelude::*;
use numpy::{
    BorrowError, Element, PyArrayDyn, PyReadonlyArrayDyn, PyReadwriteArrayDyn, PyUntypedArray,
};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::errors::shape_text;

/// How the stored bits of one element become an f64, per element width. Signed integers are
/// viewed as unsigned of their width and cast back.
#[derive(Clone, Copy)]
pub(crate) enum D1 {
    I8,
    U8,
}
#[derive(Clone, Copy)]
pub(crate) enum D2 {
    F16,
    I16,
    U16,
}
#[derive(Clone, Copy)]
pub(crate) enum D4 {
    F32,
    I32,
    U32,
}
#[derive(Clone, Copy)]
pub(crate) enum D8 {
    F64,
    I64,
    U64,
}

/// A coordinate argument (`lat` or `lon`) borrowed read-only from NumPy.
pub(crate) struct Coords<'py> {
    data: Data<'py>,
}

enum Data<'py> {
    /// float64 in the machine's byte order: read in place, nothing to convert.
    F64(PyReadonlyArrayDyn<'py, f64>),
    /// Any other real dtype, viewed (no copy) as unsigned integers of its width in the machine's
    /// byte order; `bool`: the array's byte order is the other one, so each element is swapped.
    B1(PyReadonlyArrayDyn<'py, u8>, D1),
    B2(PyReadonlyArrayDyn<'py, u16>, D2, bool),
    B4(PyReadonlyArrayDyn<'py, u32>, D4, bool),
    B8(PyReadonlyArrayDyn<'py, u64>, D8, bool),
}

/// The element width and decoding of a real dtype (`kind`, `itemsize`), None for anything else.
enum Real {
    W1(D1),
    W2(D2),
    W4(D4),
    W8(D8),
}

fn real(kind: u8, itemsize: usize) -> Option<Real> {
    Some(match (kind, itemsize) {
        (b'f', 2) => Real::W2(D2::F16),
        (b'f', 4) => Real::W4(D4::F32),
        (b'f', 8) => Real::W8(D8::F64),
        (b'i', 1) => Real::W1(D1::I8),
        (b'i', 2) => Real::W2(D2::I16),
        (b'i', 4) => Real::W4(D4::I32),
        (b'i', 8) => Real::W8(D8::I64),
        (b'u', 1) => Real::W1(D1::U8),
        (b'u', 2) => Real::W2(D2::U16),
        (b'u', 4) => Real::W4(D4::U32),
        (b'u', 8) => Real::W8(D8::U64),
        _ => return None,
    })
}

impl<'py> Coords<'py> {
    /// Read `value` as coordinates: an ndarray of any float or integer dtype (either byte order,
    /// any strides) as it is; anything else (a list, a scalar, a pandas Series) through
    /// `numpy.asarray`, and as float64 if that is not real (a list holding None: NaN).
    pub(crate) fn new(py: Python<'py>, name: &str, value: &Bound<'py, PyAny>) -> PyResult<Self> {
        let numpy = py.import("numpy")?;
        let convert_err = |err: PyErr| {
            PyTypeError::new_err(format!(
                "{name} must be a NumPy array of real numbers (or a sequence of numbers): {err}"
            ))
        };
        let mut array = match value.cast::<PyUntypedArray>() {
            Ok(array) => array.clone(),
            Err(_) => {
                let array = numpy
                    .call_method1("asarray", (value,))
                    .map_err(convert_err)?
                    .cast_into::<PyUntypedArray>()?;
                let dtype = array.dtype();
                if real(dtype.kind(), dtype.itemsize()).is_some() {
                    array
                } else {
                    let kwargs = PyDict::new(py);
                    kwargs.set_item("dtype", "float64")?;
                    numpy
                        .call_method("asarray", (value,), Some(&kwargs))
                        .map_err(convert_err)?
                        .cast_into::<PyUntypedArray>()?
                }
            }
        };
        let dtype = array.dtype();
        if dtype.kind() == b'f' && real(b'f', dtype.itemsize()).is_none() {
            // long double: no Rust type reads it; NumPy's conversion (a copy) does.
            array = array
                .call_method1("astype", ("float64",))?
                .cast_into::<PyUntypedArray>()?;
        }
        if !array.is_aligned() {
            // Unaligned memory (a packed record field) cannot be read as Rust values: an aligned
            // copy, in the same dtype.
            array = numpy
                .call_method1("ascontiguousarray", (&array,))?
                .cast_into::<PyUntypedArray>()?;
        }
        let dtype = array.dtype();
        let Some(real) = real(dtype.kind(), dtype.itemsize()) else {
            return Err(PyTypeError::new_err(format!(
                "{name} must be an array of real numbers (a float or integer dtype), got dtype \
                 {}; convert it with {name}.astype(numpy.float64)",
                dtype.str()?
            )));
        };
        let swap = dtype.is_native_byteorder() == Some(false);
        let data = match real {
            Real::W8(D8::F64) if !swap => Data::F64(readonly(name, array.as_any())?),
            real => {
                // The same memory as unsigned integers of the element's width, native order.
                let width = dtype.itemsize();
                let view = array.call_method1("view", (format!("=u{width}"),))?;
                match real {
                    Real::W1(d) => Data::B1(readonly(name, &view)?, d),
                    Real::W2(d) => Data::B2(readonly(name, &view)?, d, swap),
                    Real::W4(d) => Data::B4(readonly(name, &view)?, d, swap),
                    Real::W8(d) => Data::B8(readonly(name, &view)?, d, swap),
                }
            }
        };
        Ok(Self { data })
    }

    pub(crate) fn shape(&self) -> &[usize] {
        match &self.data {
            Data::F64(a) => a.shape(),
            Data::B1(a, _) => a.shape(),
            Data::B2(a, ..) => a.shape(),
            Data::B4(a, ..) => a.shape(),
            Data::B8(a, ..) => a.shape(),
        }
    }

    /// A reader of the elements in C order, for the GIL-free loop.
    pub(crate) fn column(&self) -> Column<'_> {
        match &self.data {
            Data::F64(a) => Column::F64(Src::of(a.as_array())),
            Data::B1(a, d) => Column::B1(Src::of(a.as_array()), *d),
            Data::B2(a, d, s) => Column::B2(Src::of(a.as_array()), *d, *s),
            Data::B4(a, d, s) => Column::B4(Src::of(a.as_array()), *d, *s),
            Data::B8(a, d, s) => Column::B8(Src::of(a.as_array()), *d, *s),
        }
    }

    /// Element `flat` (C order) as its dtype prints it, for the message of a refused value:
    /// integers exactly, float32/float16 in their own shortest form (`95.3`, not
    /// `95.30000305175781`), float64 as the CLI writes it.
    pub(crate) fn text_at(&self, flat: usize) -> String {
        fn nth<T: Copy>(view: ArrayViewD<'_, T>, flat: usize) -> Option<T> {
            view.into_iter().nth(flat).copied()
        }
        let text = match &self.data {
            Data::F64(a) => nth(a.as_array(), flat).map(coordinate_text),
            Data::B1(a, d) => nth(a.as_array(), flat).map(|u| match d {
                D1::I8 => (u as i8).to_string(),
                D1::U8 => u.to_string(),
            }),
            Data::B2(a, d, s) => nth(a.as_array(), flat).map(|u| {
                let u = if *s { u.swap_bytes() } else { u };
                match d {
                    D2::F16 => f32_text(f16_to_f64(u) as f32),
                    D2::I16 => (u as i16).to_string(),
                    D2::U16 => u.to_string(),
                }
            }),
            Data::B4(a, d, s) => nth(a.as_array(), flat).map(|u| {
                let u = if *s { u.swap_bytes() } else { u };
                match d {
                    D4::F32 => f32_text(f32::from_bits(u)),
                    D4::I32 => (u as i32).to_string(),
                    D4::U32 => u.to_string(),
                }
            }),
            Data::B8(a, d, s) => nth(a.as_array(), flat).map(|u| {
                let u = if *s { u.swap_bytes() } else { u };
                match d {
                    D8::F64 => coordinate_text(f64::from_bits(u)),
                    D8::I64 => (u as i64).to_string(),
                    D8::U64 => u.to_string(),
                }
            }),
        };
        text.unwrap_or_default()
    }
}

/// `view` (the coordinates as native unsigned integers of their width) borrowed read-only.
fn readonly<'py, T: Element>(
    name: &str,
    view: &Bound<'py, PyAny>,
) -> PyResult<PyReadonlyArrayDyn<'py, T>> {
    view.cast::<PyArrayDyn<T>>()?
        .try_readonly()
        .map_err(|err| PyValueError::new_err(format!("{name}: {err}")))
}

/// As `coordinate_text`, for a float32 (or float16) value: its own shortest form.
fn f32_text(value: f32) -> String {
    if value.is_finite() && value.abs() < 1e16 {
        format!("{value}")
    } else {
        format!("{value:?}")
    }
}

/// IEEE 754 binary16 → f64 (exact: every half value is a double).
fn f16_to_f64(h: u16) -> f64 {
    let sign = if h & 0x8000 != 0 { -1.0 } else { 1.0 };
    let exp = i32::from((h >> 10) & 0x1f);
    let frac = f64::from(h & 0x3ff);
    match exp {
        0 => sign * frac * 2f64.powi(-24),
        31 if frac == 0.0 => sign * f64::INFINITY,
        31 => f64::NAN,
        _ => sign * (1.0 + frac / 1024.0) * 2f64.powi(exp - 15),
    }
}

/// The elements of one array in C order: a slice when C-contiguous, else NumPy's strides walked.
pub(crate) enum Src<'a, T> {
    Slice(&'a [T]),
    Iter(Iter<'a, T, IxDyn>),
}

impl<'a, T> Src<'a, T> {
    fn of(view: ArrayViewD<'a, T>) -> Self {
        match view.to_slice() {
            Some(slice) => Src::Slice(slice),
            None => Src::Iter(view.into_iter()),
        }
    }
}

/// Elements `pos .. pos + buf.len()` of `src` (read in order: an `Iter` is at `pos`), decoded.
#[inline]
fn fill<T: Copy>(src: &mut Src<'_, T>, pos: usize, buf: &mut [f64], decode: impl Fn(T) -> f64) {
    match src {
        Src::Slice(s) => {
            let n = buf.len();
            for (o, &u) in buf.iter_mut().zip(&s[pos..pos + n]) {
                *o = decode(u);
            }
        }
        Src::Iter(it) => {
            // `buf` first: zip stops at its end without taking another element of `it`.
            for (o, &u) in buf.iter_mut().zip(it.by_ref()) {
                *o = decode(u);
            }
        }
    }
}

/// `fill` with the bytes of each element swapped first when `swap`, decoding with `decode`.
macro_rules! fill_order {
    ($src:expr, $pos:expr, $buf:expr, $swap:expr, $decode:expr) => {
        if $swap {
            fill($src, $pos, $buf, |u| $decode(u.swap_bytes()))
        } else {
            fill($src, $pos, $buf, $decode)
        }
    };
}

/// A coordinate column as the GIL-free loop reads it, a chunk at a time, in C order.
pub(crate) enum Column<'a> {
    F64(Src<'a, f64>),
    B1(Src<'a, u8>, D1),
    B2(Src<'a, u16>, D2, bool),
    B4(Src<'a, u32>, D4, bool),
    B8(Src<'a, u64>, D8, bool),
}

impl<'a> Column<'a> {
    /// Elements `pos .. pos + buf.len()` as f64: borrowed in place for C-contiguous native
    /// float64, else converted into `buf`. Chunks must be read in order.
    #[inline]
    pub(crate) fn read<'b>(&mut self, pos: usize, buf: &'b mut [f64]) -> &'b [f64]
    where
        'a: 'b,
    {
        match self {
            Column::F64(Src::Slice(s)) => return &s[pos..pos + buf.len()],
            Column::F64(src) => fill(src, pos, buf, |v| v),
            Column::B1(src, D1::I8) => fill(src, pos, buf, |u| f64::from(u as i8)),
            Column::B1(src, D1::U8) => fill(src, pos, buf, f64::from),
            Column::B2(src, D2::F16, s) => fill_order!(src, pos, buf, *s, f16_to_f64),
            Column::B2(src, D2::I16, s) => {
                fill_order!(src, pos, buf, *s, |u: u16| f64::from(u as i16))
            }
            Column::B2(src, D2::U16, s) => fill_order!(src, pos, buf, *s, f64::from),
            Column::B4(src, D4::F32, s) => {
                fill_order!(src, pos, buf, *s, |u| f64::from(f32::from_bits(u)))
            }
            Column::B4(src, D4::I32, s) => {
                fill_order!(src, pos, buf, *s, |u: u32| f64::from(u as i32))
            }
            Column::B4(src, D4::U32, s) => fill_order!(src, pos, buf, *s, f64::from),
            Column::B8(src, D8::F64, s) => fill_order!(src, pos, buf, *s, f64::from_bits),
            Column::B8(src, D8::I64, s) => fill_order!(src, pos, buf, *s, |u: u64| u as i64 as f64),
            Column::B8(src, D8::U64, s) => fill_order!(src, pos, buf, *s, |u: u64| u as f64),
        }
        buf
    }
}

/// The fields of `Lookups`, in order: the keys `out=` may have.
pub(crate) const FIELDS: [&str; 5] = ["index", "distance_m", "city", "fallback", "city_level"];

/// The `out=` argument: a dict from field names to arrays (fields it leaves out are allocated).
pub(crate) fn check_out<'py>(
    out: Option<&Bound<'py, PyAny>>,
) -> PyResult<Option<Bound<'py, PyDict>>> {
    let Some(out) = out.filter(|o| !o.is_none()) else {
        return Ok(None);
    };
    let dict = out.cast::<PyDict>().map_err(|_| {
        PyTypeError::new_err(format!(
            "out must be a dict of output arrays by field ({}), got {}",
            FIELDS.join(", "),
            type_name(out)
        ))
    })?;
    for key in dict.keys() {
        let known = key.extract::<&str>().is_ok_and(|k| FIELDS.contains(&k));
        if !known {
            return Err(PyTypeError::new_err(format!(
                "out has no field {}: its fields are {}",
                key.repr()?,
                FIELDS.join(", ")
            )));
        }
    }
    Ok(Some(dict.clone()))
}

fn type_name(value: &Bound<'_, PyAny>) -> String {
    value
        .get_type()
        .name()
        .map_or_else(|_| "?".to_string(), |n| n.to_string())
}

/// One answer array: the caller's `out[field]` (checked) or a new one.
pub(crate) struct AnswerArray<'py, T: Element> {
    array: Bound<'py, PyArrayDyn<T>>,
    /// The caller's array, borrowed writeable; None for a new array, which nothing else can see
    /// until it is returned.
    given: Option<PyReadwriteArrayDyn<'py, T>>,
}

impl<'py, T: Element + Copy> AnswerArray<'py, T> {
    /// `out[field]` checked (dtype, shape, writeable, not overlapping an input or another
    /// output), else a new array of `shape`, uninitialised: the loop writes every element before
    /// it is returned (and it is dropped on an error), so nothing is written twice.
    pub(crate) fn new(
        py: Python<'py>,
        out: Option<&Bound<'py, PyDict>>,
        field: &str,
        shape: &[usize],
    ) -> PyResult<Self> {
        let given = match out {
            Some(out) => out.get_item(field)?.filter(|v| !v.is_none()),
            None => None,
        };
        let Some(value) = given else {
            // SAFETY: uninitialised memory of a new array; see `sink`.
            let array = unsafe { PyArrayDyn::<T>::new(py, IxDyn(shape), false) };
            return Ok(Self { array, given: None });
        };
        let untyped = value.cast::<PyUntypedArray>().map_err(|_| {
            PyTypeError::new_err(format!(
                "out['{field}'] must be a NumPy array, got {}",
                type_name(&value)
            ))
        })?;
        let want = numpy::dtype::<T>(py);
        if !untyped.dtype().is_equiv_to(&want) {
            return Err(PyTypeError::new_err(format!(
                "out['{field}'] must have dtype {} (native byte order), got {}",
                want.str()?,
                untyped.dtype().str()?
            )));
        }
        if untyped.shape() != shape {
            return Err(PyValueError::new_err(format!(
                "out['{field}'] has shape {} but lat and lon have shape {}",
                shape_text(untyped.shape()),
                shape_text(shape)
            )));
        }
        let array = value.cast_into::<PyArrayDyn<T>>()?;
        let rw = array.try_readwrite().map_err(|err| match err {
            BorrowError::NotWriteable => {
                PyValueError::new_err(format!("out['{field}'] is read-only"))
            }
            _ => PyValueError::new_err(format!(
                "out['{field}'] shares memory with lat, lon or another out array"
            )),
        })?;
        Ok(Self {
            array,
            given: Some(rw),
        })
    }

    /// Where the GIL-free loop writes the answers, in C order.
    pub(crate) fn sink(&mut self) -> Sink<'_, T> {
        match &mut self.given {
            None => {
                let len = self.array.len();
                // SAFETY: a new C-contiguous array of `len` elements that no one else can reach
                // while `self` is borrowed; MaybeUninit makes no claim about its contents.
                let slots = unsafe {
                    std::slice::from_raw_parts_mut(self.array.data().cast::<MaybeUninit<T>>(), len)
                };
                Sink::Slice(slots)
            }
            Some(rw) => {
                let view = rw.as_array_mut();
                if view.is_standard_layout() {
                    // Standard layout: always a slice.
                    let slice = view.into_slice().unwrap_or_default();
                    // SAFETY: MaybeUninit<T> has T's layout, and the loop writes only
                    // initialised values through it.
                    let slots = unsafe {
                        std::slice::from_raw_parts_mut(
                            slice.as_mut_ptr().cast::<MaybeUninit<T>>(),
                            slice.len(),
                        )
                    };
                    Sink::Slice(slots)
                } else {
                    Sink::Iter(view.into_iter())
                }
            }
        }
    }

    /// The array, once the loop has written it.
    pub(crate) fn into_array(self) -> Py<PyAny> {
        drop(self.given);
        self.array.into_any().unbind()
    }
}

/// An answer array as the GIL-free loop writes it, in C order: slots in place, or a strided
/// array of the caller's.
pub(crate) enum Sink<'a, T> {
    Slice(&'a mut [MaybeUninit<T>]),
    Iter(IterMut<'a, T, IxDyn>),
}

impl<T: Copy> Sink<'_, T> {
    /// Where the loop writes elements `pos .. pos + n`: in place, or `buf` until
    /// [`flush`](Self::flush).
    #[inline]
    pub(crate) fn chunk<'b>(
        &'b mut self,
        pos: usize,
        n: usize,
        buf: &'b mut Vec<MaybeUninit<T>>,
    ) -> &'b mut [MaybeUninit<T>] {
        match self {
            Sink::Slice(s) => &mut s[pos..pos + n],
            Sink::Iter(_) => {
                buf.resize(n, MaybeUninit::uninit());
                &mut buf[..n]
            }
        }
    }

    /// Write a chunk that [`chunk`](Self::chunk) put in `buf` (all of it written) to the strided
    /// array.
    #[inline]
    pub(crate) fn flush(&mut self, buf: &[MaybeUninit<T>]) {
        if let Sink::Iter(it) = self {
            // `buf` first: zip stops at its end without taking another element of `it`.
            for (v, dst) in buf.iter().zip(it.by_ref()) {
                // SAFETY: the loop wrote every element of the chunk.
                *dst = unsafe { v.assume_init() };
            }
        }
    }
}
