//! Times in inputs (trace points, manifest rows) → unix seconds.

use time::format_description::well_known::{Iso8601, Rfc3339};

/// Parses unix seconds, RFC 3339 (`2018-05-09T18:13:56Z`, `2018-05-09 20:13:56.5+02:00`) or
/// another ISO 8601 date and time with an offset (`2018-05-09T20:13:56+0200`,
/// `20180509T181356Z`) into unix seconds. A time without an offset is not read (its zone is
/// unknown).
///
/// ```
/// use anyd_io::parse_time;
/// assert_eq!(parse_time("1970-01-01T00:01:00Z"), Some(60.0));
/// assert_eq!(parse_time("1970-01-01T02:01:00+02:00"), Some(60.0));
/// assert_eq!(parse_time("1970-01-01 02:01:00+0200"), Some(60.0));
/// assert_eq!(parse_time("1525152000"), Some(1525152000.0));
/// assert_eq!(parse_time("1970-01-01T00:01:00"), None);
/// assert_eq!(parse_time("yesterday"), None);
/// ```
pub fn parse_time(text: &str) -> Option<f64> {
    let text = text.trim();
    if let Ok(secs) = text.parse::<f64>() {
        return secs.is_finite().then_some(secs);
    }
    let t = time::OffsetDateTime::parse(text, &Rfc3339)
        .or_else(|_| time::OffsetDateTime::parse(text, &Iso8601::DEFAULT))
        .or_else(|e| match text.split_once(' ') {
            // ISO 8601 separates date and time with `T`; exports often use a space.
            Some((date, rest)) => {
                time::OffsetDateTime::parse(&format!("{date}T{rest}"), &Iso8601::DEFAULT)
            }
            None => Err(e),
        })
        .ok()?;
    Some(t.unix_timestamp_nanos() as f64 / 1e9)
}
