//! [`FetchConfig`]: which server, how politely, how persistently, in which tiles.

use std::time::Duration;

use super::page::MAX_PAGE_POINTS;
use super::tiles::check_tile_size;
use super::FetchError;

/// The production OSM API.
pub const OSM_API: &str = "https://api.openstreetmap.org";

/// Everything [`fetch`](super::fetch) needs besides the city, bbox and output directory.
///
/// ```
/// use anyd_regions::FetchConfig;
/// let config = FetchConfig::default();
/// assert_eq!(config.max_in_flight, 2);
/// assert_eq!(config.page_size, 5000);
/// assert!(config.user_agent.starts_with("anyd/"));
/// config.validate().unwrap();
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct FetchConfig {
    /// API root, without `/api/0.6` (tests point it at a local server).
    pub base_url: String,
    /// Sent with every request; the OSM usage policy asks for one naming the application.
    pub user_agent: String,
    /// Requests in flight at most (OSM asks for no more than 2).
    pub max_in_flight: usize,
    /// Requests started per second at most, retries included.
    pub requests_per_second: f64,
    /// Retries of one page after its first attempt.
    pub max_retries: u32,
    /// Backoff before the first retry; doubled for each further one.
    pub backoff_base: Duration,
    /// Longest backoff between retries (a `Retry-After` may ask for more).
    pub backoff_cap: Duration,
    /// Whole-request timeout (connect, send, read the body).
    pub timeout: Duration,
    /// Tile side in degrees; tiles are at most this wide and tall, so `tile_size_deg²` may not
    /// exceed [`MAX_REQUEST_AREA_DEG2`](super::MAX_REQUEST_AREA_DEG2).
    pub tile_size_deg: f64,
    /// Points per page of the server: a page with fewer ends a tile. Only a server with another
    /// limit than OSM's 5000 (a test server) needs a different value.
    pub page_size: usize,
}

impl Default for FetchConfig {
    fn default() -> Self {
        FetchConfig {
            base_url: OSM_API.to_string(),
            user_agent: default_user_agent(),
            max_in_flight: 2,
            requests_per_second: 1.0,
            max_retries: 5,
            backoff_base: Duration::from_secs(1),
            backoff_cap: Duration::from_secs(60),
            timeout: Duration::from_secs(120),
            tile_size_deg: 0.5,
            page_size: MAX_PAGE_POINTS,
        }
    }
}

impl FetchConfig {
    /// Checks every field, naming the first bad one.
    ///
    /// ```
    /// use anyd_regions::FetchConfig;
    /// let config = FetchConfig { tile_size_deg: 0.6, ..FetchConfig::default() };
    /// assert!(config.validate().unwrap_err().to_string().contains("tile size"));
    /// ```
    pub fn validate(&self) -> Result<(), FetchError> {
        let bad = |what: &str| Err(FetchError::Config(what.to_string()));
        match reqwest::Url::parse(&self.base_url) {
            Ok(url) if matches!(url.scheme(), "http" | "https") => {}
            _ => {
                return bad(&format!(
                    "base URL {:?} is not an http(s) URL",
                    self.base_url
                ))
            }
        }
        if self.user_agent.trim().is_empty() {
            return bad("user agent is empty");
        }
        if self.max_in_flight == 0 {
            return bad("max in flight must be at least 1");
        }
        if !(self.requests_per_second.is_finite() && self.requests_per_second > 0.0) {
            return bad(&format!(
                "rate {} requests/s must be a positive number",
                self.requests_per_second
            ));
        }
        // The limiter waits 1/rate seconds between requests: that must be a Duration.
        if Duration::try_from_secs_f64(1.0 / self.requests_per_second).is_err() {
            return bad(&format!(
                "rate {} requests/s is too low: the wait between two requests overflows",
                self.requests_per_second
            ));
        }
        check_tile_size(self.tile_size_deg)?;
        if self.page_size == 0 {
            return bad("page size must be at least 1");
        }
        if self.backoff_base > self.backoff_cap {
            return bad("backoff base exceeds backoff cap");
        }
        Ok(())
    }
}

/// `anyd/<version> (+<repository>)`: who is asking, as the OSM usage policy requires.
///
/// ```
/// let ua = anyd_regions::default_user_agent();
/// assert!(ua.starts_with(&format!("anyd/{}", env!("CARGO_PKG_VERSION"))));
/// ```
pub fn default_user_agent() -> String {
    format!(
        "anyd/{} (+{})",
        env!("CARGO_PKG_VERSION"),
        env!("CARGO_PKG_REPOSITORY")
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_rejects_tiles_over_the_area_limit() {
        let config = FetchConfig {
            tile_size_deg: 0.51,
            ..FetchConfig::default()
        };
        assert!(config.validate().is_err());
        for rate in [0.0, 1e-30, f64::NAN] {
            assert!(FetchConfig {
                requests_per_second: rate,
                ..FetchConfig::default()
            }
            .validate()
            .is_err());
        }
        assert!(FetchConfig {
            base_url: "ftp://x".into(),
            ..FetchConfig::default()
        }
        .validate()
        .unwrap_err()
        .to_string()
        .contains("ftp://x"));
    }
}
