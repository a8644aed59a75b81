//! One page of trackpoints: downloaded (with retries) until it is a complete GPX document of at
//! most a page of points, and parsed back from disk on resume.

use std::borrow::Cow;
use std::sync::atomic::AtomicBool;

use tokio::sync::mpsc;

use super::client::{Client, Failure, GaveUp};
use super::{FetchError, FetchEvent, PageError, Tile};

/// Points per page the trackpoints endpoint returns at most.
pub const MAX_PAGE_POINTS: usize = 5000;

/// A page as it arrived: the bytes to store, their point count, and the attempts it took.
pub(super) struct Downloaded {
    pub body: Vec<u8>,
    pub points: usize,
    pub attempts: u32,
}

/// Requests page `page` of `tile` until it arrives as valid GPX or the retries run out, sending a
/// [`FetchEvent::Retrying`] before each retry. A truncated or malformed body is retried like a
/// 5xx; a page over `page_size` points stops the fetch (the page size does not match the server).
/// `None` when the fetch was stopped while this page waited for a retry.
pub(super) async fn download(
    client: &Client,
    tile: &Tile,
    page: u32,
    page_size: usize,
    events: &mpsc::UnboundedSender<FetchEvent>,
    stop: &AtomicBool,
) -> Result<Option<Downloaded>, FetchError> {
    let url = tile.url(client.base_url(), page);
    let accept = |body: Vec<u8>| {
        let points = match parse_page(&body) {
            Ok(gpx) => page_points(&gpx),
            Err(e) => {
                return Err(Failure::Retry {
                    reason: e.to_string(),
                    retry_after: None,
                })
            }
        };
        if points > page_size {
            return Err(Failure::Fatal(FetchError::PageTooLarge {
                tile: tile.name.clone(),
                page,
                url: url.clone(),
                points,
                page_size,
            }));
        }
        Ok((body, points))
    };
    let on_retry = |attempt, delay, reason| {
        // The receiver lives until every worker is done, so sends cannot fail.
        let _ = events.send(FetchEvent::Retrying {
            tile: tile.index,
            page,
            attempt,
            delay,
            reason,
        });
    };
    match client.get_retrying(&url, accept, on_retry, stop).await {
        Ok(Some(((body, points), attempts))) => Ok(Some(Downloaded {
            body,
            points,
            attempts,
        })),
        Ok(None) => Ok(None),
        Err(GaveUp::Refused { status, message }) => Err(FetchError::Refused {
            tile: tile.name.clone(),
            page,
            url,
            status,
            message,
        }),
        Err(GaveUp::RetriesExhausted { attempts, last }) => Err(FetchError::RetriesExhausted {
            tile: tile.name.clone(),
            page,
            url,
            attempts,
            last,
        }),
        Err(GaveUp::Fatal(e)) => Err(e),
    }
}

/// Parses one trackpoints page (a complete GPX document) into [`gpx::Gpx`], keeping its tracks
/// and segments as the API sent them.
///
/// The API's GPX 1.0 puts `<url>` inside `<trk>`, which GPX 1.0 allows but the `gpx` crate
/// rejects; it is read as the track's link instead.
///
/// ```
/// let page = br#"<?xml version="1.0" encoding="UTF-8"?>
/// <gpx version="1.0" creator="OpenStreetMap.org" xmlns="http://www.topografix.com/GPX/1/0">
///   <trk>
///     <name>a.gpx</name>
///     <url>https://api.openstreetmap.org/user/x/traces/1</url>
///     <trkseg>
///       <trkpt lat="-0.5464958" lon="166.9425017"><time>2018-05-09T18:13:56Z</time></trkpt>
///     </trkseg>
///   </trk>
///   <trk><trkseg><trkpt lat="-0.55" lon="166.93"/></trkseg></trk>
/// </gpx>"#;
/// let gpx = anyd_regions::parse_page(page).unwrap();
/// assert_eq!(anyd_regions::page_points(&gpx), 2);
/// assert_eq!(gpx.tracks[0].links[0].href, "https://api.openstreetmap.org/user/x/traces/1");
/// assert!(gpx.tracks[1].segments[0].points[0].time.is_none());
/// assert!(anyd_regions::parse_page(&page[..200]).is_err());
/// ```
pub fn parse_page(body: &[u8]) -> Result<gpx::Gpx, PageError> {
    let text = std::str::from_utf8(body)?;
    let text = track_urls_as_links(text);
    gpx::read(text.as_bytes()).map_err(|source| PageError::Gpx {
        bytes: body.len(),
        source,
    })
}

/// Number of track points of a page, counted across all tracks as the API's page limit counts them.
///
/// ```
/// assert_eq!(anyd_regions::page_points(&gpx::Gpx::default()), 0);
/// ```
pub fn page_points(gpx: &gpx::Gpx) -> usize {
    gpx.tracks
        .iter()
        .flat_map(|t| &t.segments)
        .map(|s| s.points.len())
        .sum()
}

/// Rewrites `<url>…</url>` inside `<trk>` as `<link href="…"/>`. An unterminated `<url>` is left
/// alone, so a truncated body still fails to parse.
fn track_urls_as_links(text: &str) -> Cow<'_, str> {
    if !text.contains("<url>") {
        return Cow::Borrowed(text);
    }
    let mut out = String::with_capacity(text.len());
    let mut rest = text;
    let mut in_track = false;
    loop {
        let next = ["<trk>", "</trk>", "<url>"]
            .iter()
            .filter_map(|tag| rest.find(tag).map(|at| (at, *tag)))
            .min();
        let Some((at, tag)) = next else {
            out.push_str(rest);
            break;
        };
        out.push_str(&rest[..at]);
        let after = &rest[at + tag.len()..];
        match tag {
            "<url>" if in_track => match after.find("</url>") {
                Some(end) => {
                    // Element text is already escaped; only a bare quote needs escaping in an attribute.
                    let href = after[..end].trim().replace('"', "&quot;");
                    out.push_str(&format!("<link href=\"{href}\"/>"));
                    rest = &after[end + "</url>".len()..];
                    continue;
                }
                None => {
                    out.push_str(&rest[at..]);
                    break;
                }
            },
            "<trk>" => in_track = true,
            "</trk>" => in_track = false,
            _ => {}
        }
        out.push_str(tag);
        rest = after;
    }
    Cow::Owned(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn track_urls_become_links_only_inside_tracks() {
        let text =
            "<gpx><trk><url>https://a/b?x=1&amp;y=\"2\"</url><trkseg/></trk><url>root</url></gpx>";
        assert_eq!(
            track_urls_as_links(text),
            "<gpx><trk><link href=\"https://a/b?x=1&amp;y=&quot;2&quot;\"/><trkseg/></trk><url>root</url></gpx>"
        );
        let cut = "<gpx><trk><url>https://a/b";
        assert_eq!(track_urls_as_links(cut), cut);
    }

    #[test]
    fn api_track_urls_parse_although_the_gpx_crate_rejects_them() {
        let page = br#"<gpx version="1.0" creator="OpenStreetMap.org" xmlns="http://www.topografix.com/GPX/1/0">
  <trk><name>a.gpx</name><desc>d</desc><url>https://api.openstreetmap.org/user/u/traces/9</url>
    <trkseg><trkpt lat="1.0" lon="2.0"><time>2018-05-04T13:34:29Z</time></trkpt></trkseg>
  </trk>
</gpx>"#;
        assert!(
            gpx::read(&page[..]).is_err(),
            "gpx now reads <url> in <trk>: drop the rewrite"
        );
        let gpx = parse_page(page).unwrap();
        assert_eq!(gpx.tracks[0].name.as_deref(), Some("a.gpx"));
        assert_eq!(
            gpx.tracks[0].links[0].href,
            "https://api.openstreetmap.org/user/u/traces/9"
        );
    }

    #[test]
    fn truncated_and_malformed_pages_are_rejected() {
        let page = br#"<?xml version="1.0" encoding="UTF-8"?>
<gpx version="1.0" creator="OpenStreetMap.org" xmlns="http://www.topografix.com/GPX/1/0">
  <trk>
    <trkseg>
      <trkpt lat="-0.5510315" lon="166.9343456">
        <time>2018-05-04T13:34:29Z</time>
      </trkpt>
    </trkseg>
  </trk>
</gpx>
"#;
        assert_eq!(page_points(&parse_page(page).unwrap()), 1);
        for cut in [10, 100, page.len() / 2, page.len() - 8] {
            assert!(parse_page(&page[..cut]).is_err(), "cut at {cut} parsed");
        }
        assert!(parse_page(b"<html>502 Bad Gateway</html>").is_err());
        assert!(parse_page(&[0xff, 0xfe]).is_err());
    }
}
