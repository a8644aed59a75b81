//! # anyd-regions
//!
//! OpenStreetMap GPS traces in, a versioned region map out, and fast lat/lon → region lookup.
//!
//! The modules follow the data's path:
//! [`fetch`] (OSM API trackpoints) → [`ingest`] (GPX/CSV → validated points; CSV column
//! names via [`columns`]) →
//! [`project`] (lat/lon → local metres) → [`features`] (position, traffic patterns) →
//! [`cluster`] (per-city K-means) → [`map`] (the `anyd.regions/1` file), with [`build`]
//! running the whole path per city of the [`city`] table (stable ids via [`hungarian`]
//! matching) and [`sweep`] comparing K values → [`lookup`] → [`export`] (GeoJSON, PNG).

pub mod build;
pub mod city;
pub mod cluster;
pub mod columns;
pub mod export;
pub mod features;
pub mod fetch;
pub mod hungarian;
pub mod ingest;
pub mod lookup;
pub mod map;
pub mod project;
pub mod sweep;

use std::path::PathBuf;

/// The embedded default data directory (`data/` of the anyd checkout), or `$ANYD_DATA` when set.
///
/// ```
/// let dir = anyd_regions::default_data_dir();
/// assert!(dir.ends_with("data") || std::env::var_os("ANYD_DATA").is_some());
/// ```
pub fn default_data_dir() -> PathBuf {
    match std::env::var_os("ANYD_DATA") {
        Some(dir) => PathBuf::from(dir),
        None => {
            let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
                .join("..")
                .join("data");
            // Canonical when it exists, so messages show `/repo/data/...`, not `/repo/regions/../data`.
            dir.canonicalize().unwrap_or(dir)
        }
    }
}
