//! The `anyd` command and HTTP service.
//!
//! The library half of the `anyd` package: [`server`] is the axum service behind `anyd serve`
//! (and what `anyd demo` starts in-process). The command line lives in the binary.

pub mod server;
