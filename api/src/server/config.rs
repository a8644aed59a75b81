//! [`ServeConfig`]: every setting of `anyd serve`, from defaults, a TOML file, `ANYD_*` environment
//! variables and flags (later ones win), and [`ConfigArgs`], the command line that mirrors it.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use anyd_pseudolabel::{EnsembleOptions, GraphOptimization, JpegDecoding};
use clap::{Args, ValueEnum};
use serde::{Deserialize, Serialize};

use anyd_io::flags::{integer, number, MAX_VARIANCE_M2, MIN_SECONDS};

/// Log line format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum LogFormat {
    /// Human-readable lines.
    #[default]
    Text,
    /// One JSON object per line, for log collectors.
    Json,
}

/// The service's whole configuration. Every field has a default, so `ServeConfig::default()`
/// serves the embedded default data on 127.0.0.1:8080.
///
/// ```
/// let config = anyd::ServeConfig::from_toml_str("listen = \"127.0.0.1:0\"\nmax_batch = 8").unwrap();
/// assert_eq!(config.max_batch, 8);
/// assert_eq!(config.max_image_bytes, 8 << 20);
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServeConfig {
    /// Address to listen on.
    pub listen: SocketAddr,
    /// Region map (`regions.json`).
    pub map: PathBuf,
    /// Models: a directory holding `ensemble.toml`, an `ensemble.toml`, or `.onnx` member files.
    pub models: Vec<PathBuf>,
    /// ONNX Runtime shared library; `None` uses `ORT_DYLIB_PATH`.
    pub ort_library: Option<PathBuf>,
    /// Most frames in one ONNX Runtime call.
    pub max_batch: usize,
    /// How long the first frame of a batch waits for company, milliseconds.
    pub max_wait_ms: u64,
    /// Frames waiting for inference before new ones are refused with 503.
    pub queue: usize,
    /// ONNX Runtime intra-op threads per ensemble member; 0 lets ONNX Runtime choose (one per
    /// core). One keeps the members from competing with the request and image-decoding threads
    /// on a small machine. (The ONNX Runtime settings have the names of `anyd pseudolabel run`'s
    /// flags and of [`EnsembleOptions`]' fields.)
    pub ort_threads: usize,
    /// Run the ensemble members one after another instead of side by side.
    pub sequential_members: bool,
    /// Whether idle ONNX Runtime workers busy-wait before sleeping: lower latency when ONNX
    /// Runtime has the cores to itself, CPU taken from request handling when it has not.
    pub ort_spinning: bool,
    /// ONNX Runtime graph optimisation level: disable, basic, extended, layout or all.
    pub graph_optimization: GraphOptimization,
    /// How uploaded JPEGs are decoded: `exact` (the training code's PIL pixels) or `draft`
    /// (libjpeg shrinks large pictures while decoding, PIL's `Image.draft`: less CPU per frame,
    /// pixels the models were not trained on). The pseudo-labeller's `--jpeg-decoding`.
    pub jpeg_decoding: JpegDecoding,
    /// Longest time one request may take, seconds.
    pub request_timeout_s: f64,
    /// Largest request body, bytes.
    pub max_body_bytes: usize,
    /// Largest image file in a request, bytes: the JPEG or PNG as sent (after base64 decoding
    /// in JSON), not its decoded pixels, which `max_pixels_per_request` and
    /// `max_decoding_pixels` bound (over it: 413).
    pub max_image_bytes: usize,
    /// Most points in one `POST /v1/regions/lookup`.
    pub max_lookup_batch: usize,
    /// Most frames in one `POST /v1/waypoints/batch`.
    pub max_frames_per_request: usize,
    /// Most pixels (width × height, as the image headers declare) of all the frames of one
    /// request together (over it: 413).
    pub max_pixels_per_request: usize,
    /// Most pixels the whole server decodes at once; a frame waits for its pixels before its
    /// decode starts, and a frame larger than this is refused (413).
    pub max_decoding_pixels: usize,
    /// Most requests served at once; more are answered 503 with `Retry-After` at once.
    pub max_concurrent_requests: usize,
    /// Most bytes of request bodies held at once, all requests together; a body that would go
    /// over it is answered 503. At least `max_body_bytes`.
    pub max_buffered_body_bytes: usize,
    /// Most open connections; further clients wait in the listen backlog until one closes.
    pub max_connections: usize,
    /// Seconds a client has to send a whole request head, on a new connection or between the
    /// requests of a kept-alive one; then the connection is closed.
    pub header_read_timeout_s: f64,
    /// A branch's prediction passes the pseudo-label filter when its score (the ensemble variance
    /// averaged over the waypoints, m²) is at most this: the pseudo-labeller's `--max-variance`.
    /// `None`: the ensemble's calibrated default filter (`[calibration]` in its `ensemble.toml`,
    /// the pseudo-labeller's default too), or 0.5 m² for an ensemble without one.
    pub filter_max_variance: Option<f32>,
    /// Bearer token for `/v1/admin/*`; without one the admin routes are off (404).
    pub admin_token: Option<String>,
    /// Tile URL template for the map page (e.g. `https://tile.example/{z}/{x}/{y}.png`); none: plain background.
    pub tile_url: Option<String>,
    /// The tile layer's attribution, shown in the map's corner (most tile servers require one).
    pub tile_attribution: Option<String>,
    /// GPS traces drawn on the map page: a directory with one sub-directory of `.gpx`/`.csv`
    /// files per city (the layout of `data/traces`), read when the map is (re)loaded, at most
    /// [`MAX_PAGE_TRACE_POINTS`] points per city; none, or a missing directory: no traces layer.
    pub traces: Option<PathBuf>,
    /// Log line format.
    pub log_format: LogFormat,
    /// Adds `GET /bench/constant` (a constant answer: the benchmark's bare-axum peer).
    pub bench_constant_route: bool,
}

/// The most trace points per city kept for the map page (an even stride through them).
pub const MAX_PAGE_TRACE_POINTS: usize = 50_000;

/// Upper bounds of [`ServeConfig::validate`]: far above any useful setting, below where the value
/// would overflow what it sizes. The value parsers of [`ConfigArgs`] ([`crate::flags`]) check the
/// same ranges, so a bad flag or `ANYD_*` value is a usage error naming the flag.
const MAX_BATCH_LIMIT: usize = 4096;
const MAX_QUEUE_LIMIT: usize = 1 << 20;
const MAX_LOOKUP_BATCH_LIMIT: usize = 10_000_000;
const MAX_BYTES_LIMIT: usize = 1 << 32;
const MAX_ORT_THREADS: usize = 1024;
const MAX_WAIT_MS_LIMIT: u64 = 60_000;
const MAX_REQUEST_TIMEOUT_S: f64 = 86_400.0;
const MAX_CONNECTIONS_LIMIT: usize = 1 << 20;
const MAX_PIXELS_LIMIT: usize = 1 << 40;
const MAX_BUFFERED_BYTES_LIMIT: usize = 1 << 40;
const MAX_HEADER_READ_TIMEOUT_S: f64 = 3_600.0;

impl Default for ServeConfig {
    fn default() -> Self {
        let data = anyd_io::default_data_dir();
        // The pseudo-labeller's measured defaults (one thread per member, members side by side,
        // no spinning) suit a server on a small machine too: decoding needs the other cores.
        let ort = EnsembleOptions::default();
        Self {
            listen: SocketAddr::from(([127, 0, 0, 1], 8080)),
            map: data.join("regions.json"),
            models: vec![data.join("models")],
            ort_library: None,
            max_batch: 32,
            max_wait_ms: 2,
            queue: 1024,
            ort_threads: ort.ort_threads.unwrap_or(0),
            sequential_members: ort.sequential_members,
            ort_spinning: ort.ort_spinning,
            graph_optimization: ort.graph_optimization,
            jpeg_decoding: JpegDecoding::Exact,
            request_timeout_s: 30.0,
            max_body_bytes: 32 << 20,
            max_image_bytes: 8 << 20,
            max_lookup_batch: 100_000,
            max_frames_per_request: 64,
            max_pixels_per_request: 128 << 20,
            max_decoding_pixels: 128 << 20,
            max_concurrent_requests: 512,
            max_buffered_body_bytes: 256 << 20,
            max_connections: 1024,
            header_read_timeout_s: 10.0,
            filter_max_variance: None,
            admin_token: None,
            tile_url: None,
            tile_attribution: None,
            traces: Some(data.join("traces")),
            log_format: LogFormat::Text,
            bench_constant_route: false,
        }
    }
}

/// A configuration that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("reading config file {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("config file {path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("config field `{field}`: {message}")]
    Invalid {
        field: &'static str,
        message: String,
    },
}

impl ServeConfig {
    /// The ONNX Runtime session settings of the ensemble, from the `ort_*` fields.
    ///
    /// ```
    /// let config = anyd::ServeConfig::from_toml_str("ort_threads = 0").unwrap();
    /// assert_eq!(config.ensemble_options().ort_threads, None); // ONNX Runtime's choice
    /// ```
    // The update keeps the pseudo-labeller's defaults for any setting this config does not name.
    #[allow(clippy::needless_update)]
    pub fn ensemble_options(&self) -> EnsembleOptions {
        EnsembleOptions {
            ort_threads: (self.ort_threads > 0).then_some(self.ort_threads),
            ort_spinning: self.ort_spinning,
            sequential_members: self.sequential_members,
            graph_optimization: self.graph_optimization,
            ..EnsembleOptions::default()
        }
    }

    /// Parses a TOML document; absent fields keep their defaults, unknown ones are an error.
    pub fn from_toml_str(text: &str) -> Result<Self, ConfigError> {
        let config: Self = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: PathBuf::from("<string>"),
            message: e.to_string(),
        })?;
        config.validate()?;
        Ok(config)
    }

    /// Reads a TOML file (see [`ServeConfig::from_toml_str`]).
    pub fn from_toml_file(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_owned(),
            source,
        })?;
        let config: Self = toml::from_str(&text).map_err(|e| ConfigError::Parse {
            path: path.to_owned(),
            message: e.to_string(),
        })?;
        config.validate()?;
        Ok(config)
    }

    /// Checks the ranges that the types cannot express.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let invalid = |field, message: &str| {
            Err(ConfigError::Invalid {
                field,
                message: message.to_owned(),
            })
        };
        // Every number into the range the server can use: a value that passes here never
        // overflows a Duration, an Instant or an allocation later.
        let counts: [(&'static str, usize, usize); 12] = [
            ("max_batch", self.max_batch, MAX_BATCH_LIMIT),
            ("queue", self.queue, MAX_QUEUE_LIMIT),
            (
                "max_lookup_batch",
                self.max_lookup_batch,
                MAX_LOOKUP_BATCH_LIMIT,
            ),
            (
                "max_frames_per_request",
                self.max_frames_per_request,
                MAX_BATCH_LIMIT,
            ),
            ("max_body_bytes", self.max_body_bytes, MAX_BYTES_LIMIT),
            ("max_image_bytes", self.max_image_bytes, MAX_BYTES_LIMIT),
            ("ort_threads", self.ort_threads.max(1), MAX_ORT_THREADS),
            (
                "max_pixels_per_request",
                self.max_pixels_per_request,
                MAX_PIXELS_LIMIT,
            ),
            (
                "max_decoding_pixels",
                self.max_decoding_pixels,
                MAX_PIXELS_LIMIT,
            ),
            (
                "max_concurrent_requests",
                self.max_concurrent_requests,
                MAX_CONNECTIONS_LIMIT,
            ),
            (
                "max_buffered_body_bytes",
                self.max_buffered_body_bytes,
                MAX_BUFFERED_BYTES_LIMIT,
            ),
            (
                "max_connections",
                self.max_connections,
                MAX_CONNECTIONS_LIMIT,
            ),
        ];
        for (field, value, max) in counts {
            if !(1..=max).contains(&value) {
                return invalid(field, &format!("must be between 1 and {max}, got {value}"));
            }
        }
        if self.max_wait_ms > MAX_WAIT_MS_LIMIT {
            return invalid(
                "max_wait_ms",
                &format!(
                    "must be at most {MAX_WAIT_MS_LIMIT} ms, got {}",
                    self.max_wait_ms
                ),
            );
        }
        if !(MIN_SECONDS..=MAX_REQUEST_TIMEOUT_S).contains(&self.request_timeout_s) {
            return invalid(
                "request_timeout_s",
                &format!(
                    "must be a number of seconds from {MIN_SECONDS} to {MAX_REQUEST_TIMEOUT_S}, got {}",
                    self.request_timeout_s
                ),
            );
        }
        if self.max_buffered_body_bytes < self.max_body_bytes {
            return invalid(
                "max_buffered_body_bytes",
                &format!(
                    "must be at least max_body_bytes = {}, got {}: a body of the largest size could never be read",
                    self.max_body_bytes, self.max_buffered_body_bytes
                ),
            );
        }
        if !(MIN_SECONDS..=MAX_HEADER_READ_TIMEOUT_S).contains(&self.header_read_timeout_s) {
            return invalid(
                "header_read_timeout_s",
                &format!(
                    "must be a number of seconds from {MIN_SECONDS} to {MAX_HEADER_READ_TIMEOUT_S}, got {}",
                    self.header_read_timeout_s
                ),
            );
        }
        if let Some(v) = self.filter_max_variance {
            if !(0.0..=MAX_VARIANCE_M2).contains(&f64::from(v)) {
                return invalid(
                    "filter_max_variance",
                    &format!("must be a variance in m² from 0 to {MAX_VARIANCE_M2}, got {v}"),
                );
            }
        }
        if self
            .admin_token
            .as_deref()
            .is_some_and(|t| t.trim().is_empty())
        {
            return invalid(
                "admin_token",
                "must not be empty (leave it out to turn admin off)",
            );
        }
        if self.models.is_empty() {
            return invalid("models", "needs at least one path");
        }
        Ok(())
    }
}

/// The command line of `anyd serve`: one flag per [`ServeConfig`] field, each also read from an
/// `ANYD_*` environment variable. Precedence: flag > environment > `--config` file > default.
#[derive(Debug, Clone, Default, Args)]
pub struct ConfigArgs {
    /// TOML file with any of the fields below (snake_case names, e.g. `max_batch = 16`).
    #[arg(long, env = "ANYD_CONFIG", value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Address to listen on [default: 127.0.0.1:8080].
    #[arg(long, env = "ANYD_LISTEN", value_name = "ADDR")]
    pub listen: Option<SocketAddr>,
    /// Region map file (regions.json) [default: data/regions.json].
    #[arg(long, env = "ANYD_MAP", value_name = "FILE")]
    pub map: Option<PathBuf>,
    /// Models: a directory with ensemble.toml, an ensemble.toml, or .onnx files (repeatable; comma-separated in the env) [default: data/models].
    #[arg(long, env = "ANYD_MODELS", value_name = "PATH", value_delimiter = ',')]
    pub models: Option<Vec<PathBuf>>,
    /// ONNX Runtime shared library (libonnxruntime.so) [default: $ORT_DYLIB_PATH].
    #[arg(long, env = "ANYD_ORT_LIBRARY", value_name = "FILE")]
    pub ort_library: Option<PathBuf>,
    /// Most frames in one ONNX Runtime call [range: 1 to 4096] [default: 32].
    #[arg(long, env = "ANYD_MAX_BATCH", value_name = "N", value_parser = integer::<usize>(1, MAX_BATCH_LIMIT as u64))]
    pub max_batch: Option<usize>,
    /// Milliseconds the first frame of a batch waits for more frames [range: 0 to 60000] [default: 2].
    #[arg(long, env = "ANYD_MAX_WAIT_MS", value_name = "MS", value_parser = integer::<u64>(0, MAX_WAIT_MS_LIMIT))]
    pub max_wait_ms: Option<u64>,
    /// Frames queued for inference before new requests get 503 [range: 1 to 1048576] [default: 1024].
    #[arg(long, env = "ANYD_QUEUE", value_name = "N", value_parser = integer::<usize>(1, MAX_QUEUE_LIMIT as u64))]
    pub queue: Option<usize>,
    /// ONNX Runtime intra-op threads per ensemble member; 0: ONNX Runtime's choice, one per core [range: 0 to 1024] [default: 1].
    #[arg(long, env = "ANYD_ORT_THREADS", value_name = "N", value_parser = integer::<usize>(0, MAX_ORT_THREADS as u64))]
    pub ort_threads: Option<usize>,
    /// Run the ensemble members one after another instead of side by side (--sequential-members, or =true/=false) [default: false].
    #[arg(long, env = "ANYD_SEQUENTIAL_MEMBERS", value_name = "BOOL", num_args = 0..=1, require_equals = true, default_missing_value = "true")]
    pub sequential_members: Option<bool>,
    /// Let idle ONNX Runtime workers spin before sleeping: faster wake-up on an idle machine, CPU taken from request handling on a busy one (--ort-spinning, or =true/=false) [default: false].
    #[arg(long, env = "ANYD_ORT_SPINNING", value_name = "BOOL", num_args = 0..=1, require_equals = true, default_missing_value = "true")]
    pub ort_spinning: Option<bool>,
    /// ONNX Runtime graph optimisation level: disable, basic, extended, layout, all [default: all].
    #[arg(long, env = "ANYD_GRAPH_OPTIMIZATION", value_name = "LEVEL")]
    pub graph_optimization: Option<GraphOptimization>,
    /// How uploaded JPEGs are decoded: exact (the training code's PIL pixels) or draft (libjpeg shrinks large pictures while decoding, as PIL's Image.draft: less CPU, other pixels) [default: exact].
    #[arg(long, env = "ANYD_JPEG_DECODING", value_name = "MODE", value_parser = str::parse::<JpegDecoding>)]
    pub jpeg_decoding: Option<JpegDecoding>,
    /// Longest time one request may take, seconds (then 503) [range: 0.001 to 86400] [default: 30].
    #[arg(long, env = "ANYD_REQUEST_TIMEOUT_S", value_name = "SECONDS", value_parser = number::<f64>(MIN_SECONDS, MAX_REQUEST_TIMEOUT_S))]
    pub request_timeout_s: Option<f64>,
    /// Largest request body in bytes (then 413) [range: 1 to 4294967296] [default: 33554432].
    #[arg(long, env = "ANYD_MAX_BODY_BYTES", value_name = "BYTES", value_parser = integer::<usize>(1, MAX_BYTES_LIMIT as u64))]
    pub max_body_bytes: Option<usize>,
    /// Largest image file in bytes, as sent (then 413); decoded pixels are bounded by --max-pixels-per-request and --max-decoding-pixels [range: 1 to 4294967296] [default: 8388608].
    #[arg(long, env = "ANYD_MAX_IMAGE_BYTES", value_name = "BYTES", value_parser = integer::<usize>(1, MAX_BYTES_LIMIT as u64))]
    pub max_image_bytes: Option<usize>,
    /// Most points in one POST /v1/regions/lookup (then 413) [range: 1 to 10000000] [default: 100000].
    #[arg(long, env = "ANYD_MAX_LOOKUP_BATCH", value_name = "N", value_parser = integer::<usize>(1, MAX_LOOKUP_BATCH_LIMIT as u64))]
    pub max_lookup_batch: Option<usize>,
    /// Most frames in one POST /v1/waypoints/batch (then 413) [range: 1 to 4096] [default: 64].
    #[arg(long, env = "ANYD_MAX_FRAMES_PER_REQUEST", value_name = "N", value_parser = integer::<usize>(1, MAX_BATCH_LIMIT as u64))]
    pub max_frames_per_request: Option<usize>,
    /// Most pixels (width x height from the image headers) of one request's frames together (then 413) [range: 1 to 1099511627776] [default: 134217728].
    #[arg(long, env = "ANYD_MAX_PIXELS_PER_REQUEST", value_name = "PIXELS", value_parser = integer::<usize>(1, MAX_PIXELS_LIMIT as u64))]
    pub max_pixels_per_request: Option<usize>,
    /// Most pixels decoded at once by the whole server: frames wait for them; a larger frame gets 413 [range: 1 to 1099511627776] [default: 134217728].
    #[arg(long, env = "ANYD_MAX_DECODING_PIXELS", value_name = "PIXELS", value_parser = integer::<usize>(1, MAX_PIXELS_LIMIT as u64))]
    pub max_decoding_pixels: Option<usize>,
    /// Most requests served at once; more get 503 with Retry-After [range: 1 to 1048576] [default: 512].
    #[arg(long, env = "ANYD_MAX_CONCURRENT_REQUESTS", value_name = "N", value_parser = integer::<usize>(1, MAX_CONNECTIONS_LIMIT as u64))]
    pub max_concurrent_requests: Option<usize>,
    /// Most request-body bytes held at once by all requests; a body that would exceed it gets 503 [range: 1 to 1099511627776, and at least --max-body-bytes] [default: 268435456].
    #[arg(long, env = "ANYD_MAX_BUFFERED_BODY_BYTES", value_name = "BYTES", value_parser = integer::<usize>(1, MAX_BUFFERED_BYTES_LIMIT as u64))]
    pub max_buffered_body_bytes: Option<usize>,
    /// Most open connections; more wait in the listen backlog [range: 1 to 1048576] [default: 1024].
    #[arg(long, env = "ANYD_MAX_CONNECTIONS", value_name = "N", value_parser = integer::<usize>(1, MAX_CONNECTIONS_LIMIT as u64))]
    pub max_connections: Option<usize>,
    /// Seconds a client has to send a whole request head (also the idle time allowed between requests on a connection) [range: 0.001 to 3600] [default: 10].
    #[arg(long, env = "ANYD_HEADER_READ_TIMEOUT_S", value_name = "SECONDS", value_parser = number::<f64>(MIN_SECONDS, MAX_HEADER_READ_TIMEOUT_S))]
    pub header_read_timeout_s: Option<f64>,
    /// Pseudo-label filter (the pseudo-labeller's --max-variance): a branch passes when its score, the mean waypoint variance in m², is at most this [range: 0 to 1000000] [default: the ensemble's calibrated threshold, 0.5 without one].
    #[arg(long, env = "ANYD_FILTER_MAX_VARIANCE", value_name = "M2", value_parser = number::<f32>(0.0, MAX_VARIANCE_M2))]
    pub filter_max_variance: Option<f32>,
    /// Bearer token for /v1/admin/* (reload); unset: admin routes are off.
    #[arg(
        long,
        env = "ANYD_ADMIN_TOKEN",
        value_name = "TOKEN",
        hide_env_values = true
    )]
    pub admin_token: Option<String>,
    /// Tile URL template for the map page, e.g. https://tile.example/{z}/{x}/{y}.png; unset: plain background.
    #[arg(long, env = "ANYD_TILE_URL", value_name = "URL")]
    pub tile_url: Option<String>,
    /// Attribution text of the tile layer, shown on the map.
    #[arg(long, env = "ANYD_TILE_ATTRIBUTION", value_name = "TEXT")]
    pub tile_attribution: Option<String>,
    /// GPS traces for the map page's traces layer: a directory of <CITY>/*.gpx|*.csv [default: data/traces].
    #[arg(long, env = "ANYD_TRACES", value_name = "DIR")]
    pub traces: Option<PathBuf>,
    /// Log format [default: text].
    #[arg(long, env = "ANYD_LOG_FORMAT", value_name = "FORMAT")]
    pub log_format: Option<LogFormat>,
    /// Benchmark only: add GET /bench/constant, a route that answers a constant.
    #[arg(long, hide = true)]
    pub bench_constant_route: bool,
}

impl ConfigArgs {
    /// Resolves the final configuration: defaults, then the `--config` file, then flags/env.
    ///
    /// ```
    /// use clap::Parser;
    /// #[derive(Parser)]
    /// struct Cli {
    ///     #[command(flatten)]
    ///     config: anyd::ConfigArgs,
    /// }
    /// let cli = Cli::parse_from(["anyd", "--max-batch", "4", "--listen", "127.0.0.1:0"]);
    /// let config = cli.config.resolve().unwrap();
    /// assert_eq!(config.max_batch, 4);
    /// assert_eq!(config.max_lookup_batch, 100_000);
    /// ```
    pub fn resolve(&self) -> Result<ServeConfig, ConfigError> {
        let mut c = match &self.config {
            Some(path) => ServeConfig::from_toml_file(path)?,
            None => ServeConfig::default(),
        };
        macro_rules! over {
            ($($field:ident),*) => {$(
                if let Some(v) = &self.$field { c.$field = v.clone(); }
            )*};
        }
        over!(
            listen,
            map,
            models,
            max_batch,
            max_wait_ms,
            queue,
            ort_threads,
            sequential_members,
            ort_spinning,
            graph_optimization,
            jpeg_decoding,
            request_timeout_s,
            max_body_bytes,
            max_image_bytes,
            max_lookup_batch,
            max_frames_per_request,
            max_pixels_per_request,
            max_decoding_pixels,
            max_concurrent_requests,
            max_buffered_body_bytes,
            max_connections,
            header_read_timeout_s,
            log_format
        );
        if let Some(v) = self.filter_max_variance {
            c.filter_max_variance = Some(v);
        }
        if let Some(v) = &self.ort_library {
            c.ort_library = Some(v.clone());
        }
        if let Some(v) = &self.admin_token {
            c.admin_token = Some(v.clone());
        }
        if let Some(v) = &self.tile_url {
            c.tile_url = Some(v.clone());
        }
        if let Some(v) = &self.tile_attribution {
            c.tile_attribution = Some(v.clone());
        }
        if let Some(v) = &self.traces {
            c.traces = Some(v.clone());
        }
        c.bench_constant_route |= self.bench_constant_route;
        c.validate()?;
        Ok(c)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        config: ConfigArgs,
    }

    #[test]
    fn flags_beat_environment_beats_file_beats_defaults() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("serve.toml");
        std::fs::write(&file, "max_batch = 3\nmax_wait_ms = 7\nqueue = 99\n").unwrap();
        // The only test that sets ANYD_* variables, so no other test can see them.
        std::env::set_var("ANYD_MAX_WAIT_MS", "9");
        std::env::set_var("ANYD_MAX_BATCH", "4");
        let cli = Cli::parse_from([
            "anyd",
            "--config",
            file.to_str().unwrap(),
            "--max-batch",
            "5",
        ]);
        std::env::remove_var("ANYD_MAX_WAIT_MS");
        std::env::remove_var("ANYD_MAX_BATCH");
        let c = cli.config.resolve().unwrap();
        assert_eq!(c.max_batch, 5, "flag");
        assert_eq!(c.max_wait_ms, 9, "environment");
        assert_eq!(c.queue, 99, "file");
        assert_eq!(c.max_image_bytes, 8 << 20, "default");

        // The ONNX Runtime settings from each source in turn (parsing happens in `parse_from`,
        // so each variable is set only around it).
        assert_eq!(c.ort_threads, 1, "default");
        assert_eq!(c.ensemble_options(), EnsembleOptions::default(), "default");
        std::fs::write(
            &file,
            "ort_threads = 3\nsequential_members = true\ngraph_optimization = \"basic\"\n",
        )
        .unwrap();
        let from_file = Cli::parse_from(["anyd", "--config", file.to_str().unwrap()]);
        let c = from_file.config.resolve().unwrap();
        assert_eq!(c.ort_threads, 3, "file");
        assert!(c.sequential_members, "file");
        assert_eq!(c.graph_optimization, GraphOptimization::Basic, "file");
        std::env::set_var("ANYD_ORT_THREADS", "2");
        std::env::set_var("ANYD_GRAPH_OPTIMIZATION", "extended");
        let from_env = Cli::parse_from(["anyd", "--config", file.to_str().unwrap()]);
        let from_flag = Cli::parse_from([
            "anyd",
            "--config",
            file.to_str().unwrap(),
            "--ort-threads",
            "0",
            "--ort-spinning",
            "--sequential-members=false",
        ]);
        std::env::remove_var("ANYD_ORT_THREADS");
        std::env::remove_var("ANYD_GRAPH_OPTIMIZATION");
        let c = from_env.config.resolve().unwrap();
        assert_eq!(c.ort_threads, 2, "environment");
        assert_eq!(
            c.graph_optimization,
            GraphOptimization::Extended,
            "environment"
        );
        assert!(c.sequential_members, "file, under the environment");
        let options = from_flag.config.resolve().unwrap().ensemble_options();
        assert_eq!(options.ort_threads, None, "flag 0: ONNX Runtime's choice");
        assert!(options.ort_spinning, "bare flag: true");
        assert!(
            !options.sequential_members,
            "flag =false over the file's true"
        );
        assert_eq!(
            options.graph_optimization,
            GraphOptimization::Extended,
            "environment"
        );

        // JPEG decoding: default, file, then a flag over the file; a bad value names itself.
        assert_eq!(c.jpeg_decoding, JpegDecoding::Exact, "default");
        std::fs::write(&file, "jpeg_decoding = \"draft\"\n").unwrap();
        let from_file = Cli::parse_from(["anyd", "--config", file.to_str().unwrap()]);
        assert_eq!(
            from_file.config.resolve().unwrap().jpeg_decoding,
            JpegDecoding::Draft,
            "file"
        );
        let flag = Cli::parse_from([
            "anyd",
            "--config",
            file.to_str().unwrap(),
            "--jpeg-decoding",
            "exact",
        ]);
        assert_eq!(
            flag.config.resolve().unwrap().jpeg_decoding,
            JpegDecoding::Exact
        );
        let err = Cli::try_parse_from(["anyd", "--jpeg-decoding", "fast"])
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("\"fast\"") && err.contains("draft"), "{err}");
    }

    #[test]
    fn bad_files_and_values_are_errors_naming_them() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("serve.toml");
        std::fs::write(&file, "max_bacth = 3\n").unwrap();
        let e = ServeConfig::from_toml_file(&file).unwrap_err().to_string();
        assert!(e.contains("serve.toml") && e.contains("max_bacth"), "{e}");
        let e = ServeConfig::from_toml_str("max_batch = 0")
            .unwrap_err()
            .to_string();
        assert_eq!(
            e,
            "config field `max_batch`: must be between 1 and 4096, got 0"
        );
        let e = ServeConfig::from_toml_str("admin_token = \" \"")
            .unwrap_err()
            .to_string();
        assert!(e.contains("admin_token"), "{e}");
        let e = ServeConfig::from_toml_file(&dir.path().join("absent.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("absent.toml"), "{e}");
    }

    /// Values the types allow but the server cannot use (each panicked at start-up or on the
    /// first request before they were checked: a Duration overflow, an Instant overflow, a
    /// capacity overflow) are refused with the field and its range.
    #[test]
    fn out_of_range_numbers_are_refused_at_start_up() {
        for (toml, field, range) in [
            (
                "request_timeout_s = 1e300",
                "request_timeout_s",
                "from 0.001 to 86400",
            ),
            (
                "request_timeout_s = nan",
                "request_timeout_s",
                "from 0.001 to 86400",
            ),
            (
                "header_read_timeout_s = 1e-30",
                "header_read_timeout_s",
                "from 0.001 to 3600",
            ),
            (
                "filter_max_variance = inf",
                "filter_max_variance",
                "from 0 to 1000000",
            ),
            (
                "max_wait_ms = 9223372036854775807",
                "max_wait_ms",
                "at most 60000 ms",
            ),
            (
                "max_batch = 9223372036854775807",
                "max_batch",
                "between 1 and 4096",
            ),
            (
                "queue = 9223372036854775807",
                "queue",
                "between 1 and 1048576",
            ),
            (
                "max_frames_per_request = 100000",
                "max_frames_per_request",
                "between 1 and 4096",
            ),
            (
                "max_image_bytes = 0",
                "max_image_bytes",
                "between 1 and 4294967296",
            ),
            ("ort_threads = 100000", "ort_threads", "between 1 and 1024"),
        ] {
            let e = ServeConfig::from_toml_str(toml).unwrap_err().to_string();
            assert!(
                e.starts_with(&format!("config field `{field}`: must be")) && e.contains(range),
                "{toml}: {e}"
            );
        }
        // The edges themselves are usable.
        ServeConfig::from_toml_str(
            "request_timeout_s = 86400
max_wait_ms = 60000
queue = 1048576",
        )
        .unwrap();
    }
}
