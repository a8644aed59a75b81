//! # anyd-regions
//!
//! OpenStreetMap GPS traces in, a versioned region map out, and fast lat/lon → region lookup.
//!
//! The modules follow the data's path (every module is private; what they export is re-exported
//! here, so each item has one path, `anyd_regions::Item`):
//!
//! `fetch` (OSM API trackpoints → `OUT/<CITY>/*.gpx`, [`fetch()`]) → `ingest` (GPX/CSV →
//! validated points, [`read_city`]; CSV column names via [`anyd_io::resolve_columns`]) →
//! `project` (lat/lon → local metres, [`LocalProjection`]) → `features` (position, traffic
//! patterns) → `cluster` (per-city K-means, [`GridKMeans`]) → `map` (the `anyd.regions/1` file,
//! [`RegionMap`]), with `build` running the whole path per city of the `city` table
//! ([`CityTable`]; stable ids via `hungarian` matching, [`build()`]) and `sweep` comparing K
//! values ([`sweep()`]) → `lookup` ([`RegionIndex`]) → `export` (GeoJSON, PNG).
//!
//! **Cargo features.** `pipeline` (on by default) is everything but the map and its lookup: fetch,
//! ingest, cluster, build, sweep, export, http and their dependencies (tokio, reqwest, linfa,
//! plotters, …). Without it the crate is `map`, `lookup`, `project` and `coord` on serde/sha2:
//! what the Python package `anyd` (python/) is built from, so its maturin build compiles a few
//! crates rather than a second copy of the whole pipeline.
//!
//! Shared by all stages (and by the other crates): `coord` ([`valid_lat_lon`], the ±90/±180
//! limits, [`CoordinateError`]: the message a refused coordinate gets) and [`http_client`] (the
//! one way to build an HTTP client: rustls with the ring provider). The tools that are not about
//! maps (the atomic write, CSV column aliases, times, the data directory) are `anyd-io`'s.

#[cfg(feature = "pipeline")]
mod build;
#[cfg(feature = "pipeline")]
mod builder;
#[cfg(feature = "pipeline")]
mod city;
#[cfg(feature = "pipeline")]
mod cluster;
#[cfg(feature = "pipeline")]
mod compare;
mod coord;
#[cfg(feature = "pipeline")]
mod export;
#[cfg(feature = "pipeline")]
mod features;
#[cfg(feature = "pipeline")]
mod fetch;
#[cfg(feature = "pipeline")]
mod http;
#[cfg(feature = "pipeline")]
mod hungarian;
#[cfg(feature = "pipeline")]
mod ingest;
mod lookup;
mod map;
mod project;
#[cfg(feature = "pipeline")]
mod sweep;

#[cfg(feature = "pipeline")]
pub use build::{
    build, check_fetch_complete, BuildError, BuildOptions, BuildOutput, IdChange, Refine,
};
#[cfg(feature = "pipeline")]
pub use builder::{best_k, Builder, ChosenK, ClassBy, KScores, SpeedCells};
#[cfg(feature = "pipeline")]
pub use city::{CityEntry, CityError, CityTable, DrivingSide, UnknownCity};
#[cfg(feature = "pipeline")]
pub use cluster::{
    silhouette_sampled, ClusterError, Clusterer, Clustering, GridKMeans, LinfaKMeans, Seeding,
    WeightedPoints,
};
#[cfg(feature = "pipeline")]
pub use compare::{
    best_map, compare_maps, format_compare_table, mean_bits, CompareOptions, MapScore,
};
pub use coord::{
    check_lat_lon, coordinate_text, parse_coordinate, valid_lat_lon, CoordinateAxis,
    CoordinateError, LAT_LIMIT, LON_LIMIT,
};
#[cfg(feature = "pipeline")]
pub use export::{
    cells_of, city_cells, city_geojson, city_position, geojson_of, palette_colour, png_of,
    render_png, ExportError, GeoJsonOptions, PngOptions, RegionCell, Rgb,
};
#[cfg(feature = "pipeline")]
pub use features::{feature_points, projected_positions};
#[cfg(feature = "pipeline")]
pub use fetch::{
    check_bbox, default_user_agent, fetch, page_points, parse_bbox, parse_page, plan_tiles,
    FetchConfig, FetchError, FetchEvent, FetchManifest, FetchProgress, FetchReport, PageError,
    PageRecord, Tile, TileRecord, FETCH_MANIFEST_FILE, FETCH_MANIFEST_SCHEMA, MAX_BODY_BYTES,
    MAX_PAGE_POINTS, MAX_REQUEST_AREA_DEG2, MAX_RETRY_AFTER, OSM_API,
};
#[cfg(feature = "pipeline")]
pub use http::http_client;
#[cfg(feature = "pipeline")]
pub use hungarian::min_cost_assignment;
#[cfg(feature = "pipeline")]
pub use ingest::{
    city_dirs, city_trace_points, read_city, read_city_with, read_csv, read_csv_with, read_gpx,
    read_trace_file, read_trace_file_with, trace_files, CityTraces, IngestError, TraceFile,
    TracePoint,
};
pub use lookup::{RegionHit, RegionIndex, GRID_MARGIN_M2};
pub use map::{
    BuildConfig, City, Extent, Features, InputFile, LatLon, MapError, MapProblem, PointCounts,
    Region, RegionMap, MAP_SCHEMA,
};
pub use project::{haversine_m, LocalProjection, EARTH_RADIUS_M};
#[cfg(feature = "pipeline")]
pub use sweep::{format_sweep_table, sweep, SweepOptions, SweepRow};
