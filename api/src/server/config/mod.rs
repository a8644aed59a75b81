//! [`ServeConfig`]: every setting of `anyd serve`, declared once, as a field with its flag, its
//! range and its default; and [`ServeFlags`], the command line that fills it from flags, `ANYD_*`
//! environment variables and a `--config` TOML file (later ones lose).
//!
//! The TOML file is read through the same clap arguments as the flags (`settings`): each key is a
//! field's name (its flag in snake_case), and each value goes through that flag's own value
//! parser, so a file is refused for exactly the values a flag is, with the same words, and its
//! message names the file, the line and the key. The ensemble's ONNX Runtime settings
//! ([`EnsembleOptions`]) and the JPEG decoding ([`DecodeOptions`]) are the pseudo-labeller's,
//! flattened in: the same flags as `anyd pseudolabel run`'s, and the same keys in the file.

mod settings;

use std::ffi::OsString;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use anyd_io::flags::{integer, number, MAX_VARIANCE_M2, MIN_SECONDS};
use anyd_pseudolabel::{DecodeOptions, EnsembleOptions};
use clap::{ArgMatches, Args, Command, FromArgMatches, ValueEnum};
use serde::{Deserialize, Serialize};

use settings::Setting;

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

/// Upper bounds of the numeric settings: far above any useful setting, below where the value
/// would overflow what it sizes (a value that passes never overflows a Duration, an Instant or an
/// allocation later).
const MAX_BATCH_LIMIT: u64 = 4096;
const MAX_QUEUE_LIMIT: u64 = 1 << 20;
const MAX_LOOKUP_BATCH_LIMIT: u64 = 10_000_000;
const MAX_BYTES_LIMIT: u64 = 1 << 32;
const MAX_WAIT_MS_LIMIT: u64 = 60_000;
const MAX_REQUEST_TIMEOUT_S: f64 = 86_400.0;
const MAX_CONNECTIONS_LIMIT: u64 = 1 << 20;
const MAX_PIXELS_LIMIT: u64 = 1 << 40;
const MAX_BUFFERED_BYTES_LIMIT: u64 = 1 << 40;
const MAX_HEADER_READ_TIMEOUT_S: f64 = 3_600.0;

/// The most trace points per city kept for the map page (an even stride through them).
pub const MAX_PAGE_TRACE_POINTS: usize = 50_000;

/// The service's whole configuration: one field per setting, each the flag `--field-name` of
/// `anyd serve` (also `ANYD_FIELD_NAME`) and the key `field_name` of its TOML file. Every field has
/// a default, so `ServeConfig::default()` serves the embedded default data on 127.0.0.1:8080.
///
/// ```
/// let config = anyd::ServeConfig::from_toml_str("listen = \"127.0.0.1:0\"\nmax_batch = 8").unwrap();
/// assert_eq!(config.max_batch, 8);
/// assert_eq!(config.max_image_bytes, 8 << 20);
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Args)]
pub struct ServeConfig {
    /// Address to listen on.
    #[arg(long, value_name = "ADDR", default_value_t = ServeConfig::default().listen)]
    pub listen: SocketAddr,
    /// Region map file (regions.json).
    #[arg(long, value_name = "FILE", default_value_os_t = ServeConfig::default().map)]
    pub map: PathBuf,
    /// Models: a directory with ensemble.toml, an ensemble.toml, or .onnx member files
    /// (repeatable; comma-separated in the environment).
    #[arg(
        long, value_name = "PATH", value_delimiter = ',',
        default_values_os_t = ServeConfig::default().models
    )]
    pub models: Vec<PathBuf>,
    /// ONNX Runtime shared library (libonnxruntime.so) [default: $ORT_DYLIB_PATH].
    #[arg(long, value_name = "FILE")]
    pub ort_library: Option<PathBuf>,
    /// Most frames in one ONNX Runtime call [range: 1 to 4096].
    #[arg(
        long, value_name = "N", value_parser = integer::<usize>(1, MAX_BATCH_LIMIT),
        default_value_t = ServeConfig::default().max_batch
    )]
    pub max_batch: usize,
    /// Milliseconds the first frame of a batch waits for more frames [range: 0 to 60000].
    #[arg(
        long, value_name = "MS", value_parser = integer::<u64>(0, MAX_WAIT_MS_LIMIT),
        default_value_t = ServeConfig::default().max_wait_ms
    )]
    pub max_wait_ms: u64,
    /// Frames queued for inference before new requests get 503 [range: 1 to 1048576].
    #[arg(
        long, value_name = "N", value_parser = integer::<usize>(1, MAX_QUEUE_LIMIT),
        default_value_t = ServeConfig::default().queue
    )]
    pub queue: usize,
    /// How ONNX Runtime runs the ensemble members (the pseudo-labeller's settings and flags). The
    /// default, one intra-op thread per member with the members side by side and no spinning,
    /// leaves the other cores to the request and image-decoding threads on a small machine.
    #[command(flatten)]
    #[serde(flatten)]
    pub ensemble: EnsembleOptions,
    /// How uploaded JPEGs are decoded (the pseudo-labeller's `--jpeg-decoding`).
    #[command(flatten)]
    #[serde(flatten)]
    pub decode: DecodeOptions,
    /// Longest time one request may take, seconds (then 503) [range: 0.001 to 86400].
    #[arg(
        long, value_name = "SECONDS", value_parser = number::<f64>(MIN_SECONDS, MAX_REQUEST_TIMEOUT_S),
        default_value_t = ServeConfig::default().request_timeout_s
    )]
    pub request_timeout_s: f64,
    /// Largest request body in bytes (then 413) [range: 1 to 4294967296].
    #[arg(
        long, value_name = "BYTES", value_parser = integer::<usize>(1, MAX_BYTES_LIMIT),
        default_value_t = ServeConfig::default().max_body_bytes
    )]
    pub max_body_bytes: usize,
    /// Largest image file in bytes, as sent (after base64 decoding in JSON; then 413); decoded
    /// pixels are bounded by --max-pixels-per-request and --max-decoding-pixels [range: 1 to
    /// 4294967296].
    #[arg(
        long, value_name = "BYTES", value_parser = integer::<usize>(1, MAX_BYTES_LIMIT),
        default_value_t = ServeConfig::default().max_image_bytes
    )]
    pub max_image_bytes: usize,
    /// Most points in one POST /v1/regions/lookup (then 413) [range: 1 to 10000000].
    #[arg(
        long, value_name = "N", value_parser = integer::<usize>(1, MAX_LOOKUP_BATCH_LIMIT),
        default_value_t = ServeConfig::default().max_lookup_batch
    )]
    pub max_lookup_batch: usize,
    /// Most frames in one POST /v1/waypoints/batch (then 413) [range: 1 to 4096].
    #[arg(
        long, value_name = "N", value_parser = integer::<usize>(1, MAX_BATCH_LIMIT),
        default_value_t = ServeConfig::default().max_frames_per_request
    )]
    pub max_frames_per_request: usize,
    /// Most pixels (width x height, as the image headers declare) of one request's frames
    /// together (then 413) [range: 1 to 1099511627776].
    #[arg(
        long, value_name = "PIXELS", value_parser = integer::<usize>(1, MAX_PIXELS_LIMIT),
        default_value_t = ServeConfig::default().max_pixels_per_request
    )]
    pub max_pixels_per_request: usize,
    /// Most pixels decoded at once by the whole server: a frame waits for its pixels before its
    /// decode starts, and a frame larger than this gets 413 [range: 1 to 1099511627776].
    #[arg(
        long, value_name = "PIXELS", value_parser = integer::<usize>(1, MAX_PIXELS_LIMIT),
        default_value_t = ServeConfig::default().max_decoding_pixels
    )]
    pub max_decoding_pixels: usize,
    /// Most requests served at once; more get 503 with Retry-After at once [range: 1 to 1048576].
    #[arg(
        long, value_name = "N", value_parser = integer::<usize>(1, MAX_CONNECTIONS_LIMIT),
        default_value_t = ServeConfig::default().max_concurrent_requests
    )]
    pub max_concurrent_requests: usize,
    /// Most request-body bytes held at once by all requests together; a body that would exceed it
    /// gets 503 [range: 1 to 1099511627776, and at least --max-body-bytes].
    #[arg(
        long, value_name = "BYTES", value_parser = integer::<usize>(1, MAX_BUFFERED_BYTES_LIMIT),
        default_value_t = ServeConfig::default().max_buffered_body_bytes
    )]
    pub max_buffered_body_bytes: usize,
    /// Most open connections; more wait in the listen backlog until one closes [range: 1 to
    /// 1048576].
    #[arg(
        long, value_name = "N", value_parser = integer::<usize>(1, MAX_CONNECTIONS_LIMIT),
        default_value_t = ServeConfig::default().max_connections
    )]
    pub max_connections: usize,
    /// Seconds a client has to send a whole request head, on a new connection or between the
    /// requests of a kept-alive one; then the connection is closed [range: 0.001 to 3600].
    #[arg(
        long, value_name = "SECONDS", value_parser = number::<f64>(MIN_SECONDS, MAX_HEADER_READ_TIMEOUT_S),
        default_value_t = ServeConfig::default().header_read_timeout_s
    )]
    pub header_read_timeout_s: f64,
    /// Pseudo-label filter (the pseudo-labeller's --max-variance): a branch passes when its
    /// score, the mean waypoint variance in m², is at most this [range: 0 to 1000000] [default:
    /// the ensemble's calibrated threshold ([calibration] in its ensemble.toml), 0.5 without one].
    #[arg(long, value_name = "M2", value_parser = number::<f32>(0.0, MAX_VARIANCE_M2))]
    pub filter_max_variance: Option<f32>,
    /// Bearer token for /v1/admin/* (reload); unset: the admin routes are off (404).
    #[arg(long, value_name = "TOKEN", value_parser = admin_token, hide_env_values = true)]
    pub admin_token: Option<String>,
    /// Tile URL template for the map page, e.g. https://tile.example/{z}/{x}/{y}.png; unset: plain
    /// background.
    #[arg(long, value_name = "URL")]
    pub tile_url: Option<String>,
    /// Attribution text of the tile layer, shown in the map's corner (most tile servers require
    /// one).
    #[arg(long, value_name = "TEXT")]
    pub tile_attribution: Option<String>,
    /// GPS traces for the map page's traces layer: a directory of <CITY>/*.gpx|*.csv (the layout
    /// of data/traces), read when the map is (re)loaded, at most 50000 points per city; a missing
    /// directory: no traces layer.
    #[arg(
        long, value_name = "DIR",
        default_value = ServeConfig::default().traces.unwrap_or_default().into_os_string()
    )]
    pub traces: Option<PathBuf>,
    /// Log line format.
    #[arg(long, value_name = "FORMAT", value_enum, default_value_t = ServeConfig::default().log_format)]
    pub log_format: LogFormat,
    /// Benchmark only: add GET /bench/constant, a route that answers a constant (the
    /// benchmark's bare-axum peer).
    #[arg(
        long, hide = true, action = clap::ArgAction::Set, num_args = 0..=1, require_equals = true,
        default_missing_value = "true", default_value_t = ServeConfig::default().bench_constant_route
    )]
    pub bench_constant_route: bool,
}

impl Default for ServeConfig {
    fn default() -> Self {
        let data = anyd_io::default_data_dir();
        Self {
            listen: SocketAddr::from(([127, 0, 0, 1], 8080)),
            map: data.join("regions.json"),
            models: vec![data.join("models")],
            ort_library: None,
            max_batch: 32,
            max_wait_ms: 2,
            queue: 1024,
            ensemble: EnsembleOptions::default(),
            decode: DecodeOptions::default(),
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

/// `--admin-token`: a token of at least one character that is not whitespace.
fn admin_token(text: &str) -> Result<String, String> {
    if text.trim().is_empty() {
        return Err("must not be empty (leave it out to turn admin off)".into());
    }
    Ok(text.to_string())
}

/// A configuration that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("reading config file {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    /// The file is not TOML, or a setting in it is unknown, of the wrong type or out of range:
    /// `message` names the line and the key.
    #[error("config file {path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("config field `{field}`: {message}")]
    Invalid { field: String, message: String },
}

impl ServeConfig {
    /// The settings' arguments alone: no `--config`, no environment.
    fn settings_command() -> Command {
        settings::command::<Self>("anyd serve")
    }

    /// Parses a TOML document; absent fields keep their defaults, unknown ones are an error.
    pub fn from_toml_str(text: &str) -> Result<Self, ConfigError> {
        Self::from_toml(text, Path::new("<string>"))
    }

    /// Reads a TOML file (see [`ServeConfig::from_toml_str`]).
    pub fn from_toml_file(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_owned(),
            source,
        })?;
        Self::from_toml(&text, path)
    }

    fn from_toml(text: &str, path: &Path) -> Result<Self, ConfigError> {
        let command = Self::settings_command();
        let settings = file_settings(&command, text, path)?;
        Self::from_settings(&command, &settings)
    }

    /// The configuration of `settings` over the defaults, checked.
    fn from_settings(command: &Command, settings: &[Setting]) -> Result<Self, ConfigError> {
        let config: Self = settings::parse(command, settings)
            .map_err(|(field, message)| ConfigError::Invalid { field, message })?;
        config.validate()?;
        Ok(config)
    }

    /// Checks every setting as its flag would be checked (its value parser: the ranges, a
    /// non-empty admin token), then what no one flag can check (the buffered body bytes hold a
    /// whole body; at least one models path). A value that passes never overflows a Duration, an
    /// Instant or an allocation later.
    ///
    /// ```
    /// let config = anyd::ServeConfig { max_batch: 0, ..Default::default() };
    /// let e = config.validate().unwrap_err().to_string();
    /// assert_eq!(e, "config field `max_batch`: must be a whole number from 1 to 4096, got 0");
    /// ```
    pub fn validate(&self) -> Result<(), ConfigError> {
        settings::check(&Self::settings_command(), self)
            .map_err(|(field, message)| ConfigError::Invalid { field, message })?;
        let invalid = |field: &str, message: String| {
            Err(ConfigError::Invalid {
                field: field.to_string(),
                message,
            })
        };
        if self.max_buffered_body_bytes < self.max_body_bytes {
            return invalid(
                "max_buffered_body_bytes",
                format!(
                    "must be at least max_body_bytes = {}, got {}: a body of the largest size could never be read",
                    self.max_body_bytes, self.max_buffered_body_bytes
                ),
            );
        }
        if self.models.is_empty() {
            return invalid("models", "needs at least one path".into());
        }
        Ok(())
    }
}

/// The settings of a TOML file, each checked by its flag's value parser; the errors name the
/// file, the line and the key.
fn file_settings(command: &Command, text: &str, path: &Path) -> Result<Vec<Setting>, ConfigError> {
    settings::from_toml(command, text).map_err(|message| ConfigError::Parse {
        path: path.to_owned(),
        message,
    })
}

/// The name of `--config`'s argument.
const CONFIG_ARG: &str = "config";

/// The command line of `anyd serve`: [`ServeConfig`]'s fields as flags, each also read from its
/// `ANYD_*` environment variable (`--max-batch`, `ANYD_MAX_BATCH`), and `--config FILE` (or
/// `ANYD_CONFIG`), a TOML file of the same settings. Precedence: flag > environment > file >
/// default. It keeps what the command line and the environment gave, as given, so that those
/// settings, and only those, win over the file's ([`ServeFlags::resolve`]).
///
/// ```
/// use clap::Parser;
/// #[derive(Parser)]
/// struct Cli {
///     #[command(flatten)]
///     serve: anyd::ServeFlags,
/// }
/// let cli = Cli::parse_from(["anyd", "--max-batch", "4", "--listen", "127.0.0.1:0"]);
/// let config = cli.serve.resolve().unwrap();
/// assert_eq!(config.max_batch, 4);
/// assert_eq!(config.max_lookup_batch, 100_000);
/// ```
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ServeFlags {
    /// The `--config` file.
    pub config: Option<PathBuf>,
    /// The settings the command line and the environment gave.
    given: Vec<Setting>,
}

impl Args for ServeFlags {
    fn augment_args(command: Command) -> Command {
        let command = command.arg(
            clap::Arg::new(CONFIG_ARG)
                .long("config")
                .env("ANYD_CONFIG")
                .value_name("FILE")
                .value_parser(clap::value_parser!(PathBuf))
                .help("TOML file with any of the settings below, by their snake_case names (e.g. max_batch = 16)"),
        );
        let ids = settings::ids(&ServeConfig::settings_command());
        ServeConfig::augment_args(command).mut_args(|arg| {
            if ids.iter().any(|id| id == arg.get_id()) {
                let env = format!("ANYD_{}", arg.get_id().as_str().to_uppercase());
                arg.env(env)
            } else {
                arg
            }
        })
    }

    fn augment_args_for_update(command: Command) -> Command {
        Self::augment_args(command)
    }
}

impl FromArgMatches for ServeFlags {
    fn from_arg_matches(matches: &ArgMatches) -> Result<Self, clap::Error> {
        Ok(Self {
            config: matches.get_one::<PathBuf>(CONFIG_ARG).cloned(),
            given: settings::given(&ServeConfig::settings_command(), matches),
        })
    }

    fn update_from_arg_matches(&mut self, matches: &ArgMatches) -> Result<(), clap::Error> {
        *self = Self::from_arg_matches(matches)?;
        Ok(())
    }
}

impl ServeFlags {
    /// The flags and variables of `args` (which start with the program's name), as
    /// [`ServeFlags`] parses them.
    pub fn try_parse_from<I, T>(args: I) -> Result<Self, clap::Error>
    where
        I: IntoIterator<Item = T>,
        T: Into<OsString> + Clone,
    {
        let matches = Self::augment_args(Command::new("anyd serve")).try_get_matches_from(args)?;
        Self::from_arg_matches(&matches)
    }

    /// The final configuration: the defaults, then the `--config` file's settings, then those of
    /// the environment and the command line; checked ([`ServeConfig::validate`]).
    pub fn resolve(&self) -> Result<ServeConfig, ConfigError> {
        let command = ServeConfig::settings_command();
        let mut settings = match &self.config {
            Some(path) => {
                let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
                    path: path.to_owned(),
                    source,
                })?;
                file_settings(&command, &text, path)?
            }
            None => Vec::new(),
        };
        settings.retain(|s| !self.given.iter().any(|g| g.id == s.id));
        settings.extend(self.given.iter().cloned());
        ServeConfig::from_settings(&command, &settings)
    }
}

#[cfg(test)]
mod tests;
