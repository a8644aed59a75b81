//! Value parsers of the numeric flags of every `anyd` command (and of the `ANYD_*` variables and
//! the TOML file that `anyd serve` also reads them from, through these same parsers): a value out
//! of range is a usage error that names the flag, exit code 2, before the command starts, never a
//! panic later on.
//!
//! Every numeric flag takes one of these two, with its range: [`integer`] (a whole number, as the
//! flag's unsigned type) and [`number`] (a finite `f32`/`f64`, so no NaN or infinity). The
//! `api/tests/numeric_flags.rs` test gives every numeric flag 0, -1, NaN, inf, 1e30 and 1e-30.
//!
//! ```
//! use clap::Parser;
//! #[derive(Debug, Parser)]
//! struct Cli {
//!     #[arg(long, value_name = "N", value_parser = anyd_io::flags::integer::<usize>(1, 64))]
//!     n: usize,
//!     #[arg(long, value_name = "SECS", value_parser = anyd_io::flags::number::<f64>(0.001, 60.0))]
//!     secs: f64,
//! }
//! let cli = Cli::try_parse_from(["x", "--n", "8", "--secs", "0.5"]).unwrap();
//! assert_eq!((cli.n, cli.secs), (8, 0.5));
//! let e = Cli::try_parse_from(["x", "--n", "0", "--secs", "1"]).unwrap_err();
//! assert_eq!(e.exit_code(), 2);
//! assert!(e.to_string().starts_with(
//!     "error: invalid value '0' for '--n <N>': must be a whole number from 1 to 64"
//! ), "{e}");
//! let e = Cli::try_parse_from(["x", "--n", "1", "--secs=NaN"]).unwrap_err().to_string();
//! assert!(e.contains("'--secs <SECS>': must be a finite number from 0.001 to 60"), "{e}");
//! ```

use std::any::TypeId;
use std::ffi::OsStr;
use std::fmt;
use std::marker::PhantomData;
use std::str::FromStr;

use clap::builder::TypedValueParser;

/// Shortest duration a seconds flag takes (1 ms): a timeout below it could never be met.
pub const MIN_SECONDS: f64 = 0.001;

/// Largest pseudo-label variance threshold a flag takes, m²: far above any ensemble's scores
/// (waypoints within tens of metres), so it still keeps everything.
pub const MAX_VARIANCE_M2: f64 = 1e6;

/// Whether `arg` takes a number: the type its value parser makes is one of Rust's integer or
/// floating-point types (those [`integer`] and [`number`] make among them). What `anyd serve`
/// reads a TOML value as, and what `api/tests/numeric_flags.rs` gives odd numbers to.
///
/// ```
/// let arg = clap::Arg::new("n").value_parser(anyd_io::flags::integer::<usize>(1, 64));
/// assert!(anyd_io::flags::takes_number(&arg));
/// assert!(!anyd_io::flags::takes_number(&clap::Arg::new("path")));
/// ```
pub fn takes_number(arg: &clap::Arg) -> bool {
    let made = arg.get_value_parser().type_id();
    [
        TypeId::of::<u8>(),
        TypeId::of::<u16>(),
        TypeId::of::<u32>(),
        TypeId::of::<u64>(),
        TypeId::of::<u128>(),
        TypeId::of::<usize>(),
        TypeId::of::<i8>(),
        TypeId::of::<i16>(),
        TypeId::of::<i32>(),
        TypeId::of::<i64>(),
        TypeId::of::<i128>(),
        TypeId::of::<isize>(),
        TypeId::of::<f32>(),
        TypeId::of::<f64>(),
    ]
    .iter()
    .any(|t| made == *t)
}

/// A whole number from `min` to `max` (both included), held as `T`.
pub fn integer<T>(min: u64, max: u64) -> Integer<T> {
    assert!(min <= max, "empty range {min}..={max}");
    Integer {
        min,
        max,
        target: PhantomData,
    }
}

/// A finite number from `min` to `max` (both included), held as `T` (`f32` or `f64`).
pub fn number<T>(min: f64, max: f64) -> Number<T> {
    assert!(
        min.is_finite() && max.is_finite() && min <= max,
        "bad range {min}..={max}"
    );
    Number {
        min,
        max,
        target: PhantomData,
    }
}

/// The parser [`integer`] makes.
pub struct Integer<T> {
    min: u64,
    max: u64,
    target: PhantomData<fn() -> T>,
}

/// The parser [`number`] makes.
pub struct Number<T> {
    min: f64,
    max: f64,
    target: PhantomData<fn() -> T>,
}

// By hand: the derives would ask `T: Clone` (`Copy`, `Debug`) of the type parameter.
impl<T> Clone for Integer<T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T> Copy for Integer<T> {}
impl<T> Clone for Number<T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T> Copy for Number<T> {}
impl<T> fmt::Debug for Integer<T> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "integer({}..={})", self.min, self.max)
    }
}
impl<T> fmt::Debug for Number<T> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "number({}..={})", self.min, self.max)
    }
}

impl<T: TryFrom<u64>> Integer<T> {
    fn check(&self, text: &str) -> Result<T, String> {
        let range = || format!("must be a whole number from {} to {}", self.min, self.max);
        let value: u64 = text.parse().map_err(|_| range())?;
        if !(self.min..=self.max).contains(&value) {
            return Err(range());
        }
        // Only a range wider than the type could fail here (e.g. u64 bounds for a u32 flag).
        T::try_from(value).map_err(|_| range())
    }
}

impl<T: FromStr + Into<f64> + Copy> Number<T> {
    fn check(&self, text: &str) -> Result<T, String> {
        let range = || format!("must be a finite number from {} to {}", self.min, self.max);
        let value: T = text.parse().map_err(|_| range())?;
        let v: f64 = value.into();
        if !(v.is_finite() && self.min <= v && v <= self.max) {
            return Err(range());
        }
        Ok(value)
    }
}

// Both go through clap's own parser for `Fn(&str) -> Result<T, String>`, so that their errors read
// like every other invalid value: "invalid value 'X' for '--flag <V>': must be ...". One body for
// both: they differ only in their bounds.
macro_rules! value_parser_by_check {
    ($parser:ident where T: $($bound:tt)+) => {
        impl<T> TypedValueParser for $parser<T>
        where
            T: $($bound)+ + Send + Sync + 'static,
        {
            type Value = T;

            fn parse_ref(
                &self,
                cmd: &clap::Command,
                arg: Option<&clap::Arg>,
                value: &OsStr,
            ) -> Result<T, clap::Error> {
                let this = *self;
                (move |text: &str| this.check(text)).parse_ref(cmd, arg, value)
            }
        }
    };
}
value_parser_by_check!(Integer where T: TryFrom<u64> + Clone);
value_parser_by_check!(Number where T: FromStr + Into<f64> + Copy);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_hold_and_nothing_odd_gets_through() {
        let n = integer::<u32>(1, 10);
        assert_eq!(n.check("10"), Ok(10));
        for bad in [
            "0",
            "11",
            "-1",
            "1e3",
            "NaN",
            "inf",
            "1.5",
            "",
            " 3",
            "18446744073709551616",
        ] {
            assert!(n.check(bad).is_err(), "{bad:?}");
        }
        // A range wider than the type: the type's limit still holds.
        assert!(integer::<u8>(0, 1000).check("256").is_err());
        let x = number::<f32>(0.0, 1e6);
        assert_eq!(x.check("1e-30"), Ok(1e-30));
        for bad in [
            "-1", "NaN", "nan", "inf", "-inf", "infinity", "1e30", "1e39", "x",
        ] {
            assert!(x.check(bad).is_err(), "{bad:?}");
        }
        assert_eq!(
            number::<f64>(MIN_SECONDS, 60.0).check("1e-30"),
            Err("must be a finite number from 0.001 to 60".to_string())
        );
    }
}
