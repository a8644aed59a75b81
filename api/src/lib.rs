//! The `anyd` command and HTTP service.
//!
//! The library half of the `anyd` package: the axum service behind `anyd serve` (and what
//! `anyd demo` starts in-process), exported at the crate root: [`ServeConfig`] → [`spawn`] or
//! [`serve`]. The command line lives in the binary; the value parsers of its numeric flags are
//! [`anyd_io::flags`] (shared with [`ServeFlags`], the flags of `anyd serve`, and its TOML file).

mod server;

// The server's exports are the crate's: `server/mod.rs` lists them, so each type has one path.
pub use server::*;
