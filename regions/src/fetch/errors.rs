//! Why a fetch stops ([`FetchError`]) and why a page body is unusable ([`PageError`]).

use std::io;
use std::path::PathBuf;

/// Everything that stops a fetch, each naming what it concerns.
#[derive(Debug, thiserror::Error)]
pub enum FetchError {
    #[error("bad bbox {bbox:?}: {reason}")]
    Bbox { bbox: String, reason: String },
    #[error("bad fetch configuration: {0}")]
    Config(String),
    #[error(
        "bad city code {0:?}: use letters, digits, '-' or '_' (it names the output directory)"
    )]
    City(String),
    #[error("building the HTTP client: {0}")]
    Client(#[source] reqwest::Error),
    /// The server refused the request for good (a 4xx other than 429).
    #[error("{tile} page {page}: GET {url}: HTTP {status}: {message}")]
    Refused {
        tile: String,
        page: u32,
        url: String,
        status: u16,
        message: String,
    },
    /// Every attempt failed in a retryable way.
    #[error("{tile} page {page}: GET {url}: gave up after {attempts} attempts; last: {last}")]
    RetriesExhausted {
        tile: String,
        page: u32,
        url: String,
        attempts: u32,
        last: String,
    },
    /// A page held more points than `page_size`: the page size does not match the server.
    #[error("{tile} page {page}: GET {url}: {points} points, more than the page size {page_size}")]
    PageTooLarge {
        tile: String,
        page: u32,
        url: String,
        points: usize,
        page_size: usize,
    },
    #[error("{}: {reason}", path.display())]
    Manifest { path: PathBuf, reason: String },
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: io::Error,
    },
}

/// Why a page body is not a usable trackpoints response.
#[derive(Debug, thiserror::Error)]
pub enum PageError {
    /// Not valid UTF-8 (the API always sends UTF-8).
    #[error("not UTF-8 text: {0}")]
    Encoding(#[from] std::str::Utf8Error),
    /// Not a complete GPX document: truncated, malformed XML or not GPX.
    #[error("not a complete GPX document ({bytes} bytes): {source}")]
    Gpx {
        bytes: usize,
        #[source]
        source: gpx::errors::GpxError,
    },
}
