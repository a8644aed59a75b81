//! # anyd-regions
//!
//! OpenStreetMap GPS traces in, a versioned region map out, and fast lat/lon → region lookup.
//!
//! The modules follow the data's path:
//! [`fetch`] (OSM API trackpoints) → [`ingest`] (GPX/CSV → validated points) →
//! [`project`] (lat/lon → local metres) → [`cluster`] (per-city K-means) →
//! [`map`] (the `anyd.regions/1` file, stable ids) → [`lookup`] → [`export`] (GeoJSON, PNG).

pub mod map;
