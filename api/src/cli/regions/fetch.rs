//! `anyd regions fetch`: public GPS traces of a city from the OpenStreetMap API, resumable.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyd_io::flags::{integer, number, MIN_SECONDS};
use anyd_regions::{
    fetch, parse_bbox, CityTable, Extent, FetchConfig, FetchEvent, FetchProgress, MAX_PAGE_POINTS,
    OSM_API,
};
use anyhow::Context;
use clap::Args;

/// Arguments of `anyd regions fetch`; `--help` spells out the OSM rules it follows.
#[derive(Debug, Args)]
#[command(after_long_help = OSM_RULES)]
pub struct FetchArgs {
    /// City code; names the output directory. Its extent in the city table is the default bbox.
    #[arg(long)]
    pub city: String,
    /// Bounding box west,south,east,north in degrees [default: the city's extent in data/cities.toml].
    #[arg(long, value_name = "W,S,E,N", allow_hyphen_values = true)]
    pub bbox: Option<String>,
    /// Output directory; pages go to OUT/<CITY>/.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// City table to take the default bbox from [default: data/cities.toml of the default data dir].
    #[arg(long, value_name = "FILE")]
    pub cities: Option<PathBuf>,
    /// OSM API root (a mirror, or a local server in tests).
    #[arg(long, value_name = "URL", default_value = OSM_API)]
    pub base_url: String,
    /// Requests started per second at most, retries included [range: 0.001 to 1000].
    #[arg(long, value_name = "R", default_value_t = 1.0, value_parser = number::<f64>(0.001, 1000.0))]
    pub rate: f64,
    /// Requests in flight at most (the OSM usage policy asks for no more than 2) [range: 1 to 64].
    #[arg(long, value_name = "N", default_value_t = 2, value_parser = integer::<usize>(1, 64))]
    pub max_in_flight: usize,
    /// Retries of a page after its first attempt [range: 0 to 100].
    #[arg(long, value_name = "N", default_value_t = 5, value_parser = integer::<u32>(0, 100))]
    pub retries: u32,
    /// Whole-request timeout in seconds [range: 0.001 to 86400].
    #[arg(long, value_name = "SECS", default_value_t = 120.0, value_parser = number::<f64>(MIN_SECONDS, 86_400.0))]
    pub timeout: f64,
    /// Tile side in degrees, at most 0.5 (0.25 square degrees per request) [range: 0.001 to 0.5].
    #[arg(long, value_name = "DEG", default_value_t = 0.5, value_parser = number::<f64>(0.001, 0.5))]
    pub tile_size: f64,
    /// Points per page of the server; only a server other than OSM's (a test server) differs
    /// [range: 1 to 1000000].
    #[arg(long, value_name = "N", default_value_t = MAX_PAGE_POINTS, hide = true, value_parser = integer::<usize>(1, 1_000_000))]
    pub page_size: usize,
    /// First backoff between retries in seconds, doubled per retry up to 60 s [range: 0 to 3600].
    #[arg(long, value_name = "SECS", default_value_t = 1.0, hide = true, value_parser = number::<f64>(0.0, 3600.0))]
    pub backoff: f64,
}

/// Shown by `--help` (the one-line summary comes from the subcommand list).
const OSM_RULES: &str = "\
Output: OUT/<CITY>/tile-<i>-page-<n>.gpx, each page exactly as the API returned it (identifiable
traces with <time> in their own <trk> and <trkseg>s, anonymous points untimed in one sorted
segment), and OUT/<CITY>/fetch.json, the manifest `anyd regions build` reads. JSON report on stdout,
progress on stderr.

OpenStreetMap API rules it follows (GET /api/0.6/trackpoints?bbox=left,bottom,right,top&page=N):
  - a request covers at most 0.25 square degrees: larger boxes are split into tiles of at most
    --tile-size degrees a side, with edges half-way between the API's 1e-7 degree grid values, so
    every point falls into exactly one tile;
  - pages start at 0 and hold at most 5000 points; a tile ends at a page with fewer;
  - every request names anyd and its version in its User-Agent;
  - at most 2 requests in flight (--max-in-flight), started at most --rate per second;
  - 429, 5xx, timeouts and truncated or malformed GPX are retried with exponential backoff
    (1 s doubling up to 60 s, --retries times), honouring Retry-After; any other 4xx stops the
    fetch with the server's message.

Every file is written atomically (temp file, fsync, rename): after an interruption, the same
command resumes where it stopped without downloading any page twice.

Example: anyd regions fetch --city MIA --bbox -80.32,25.65,-80.05,25.86 --out traces/";

pub fn run(args: FetchArgs) -> anyhow::Result<ExitCode> {
    let (city, bbox) = match &args.bbox {
        Some(text) => (args.city.clone(), parse_bbox(text)?),
        None => city_extent(&args)?,
    };
    let seconds = |what: &str, v: f64| {
        Duration::try_from_secs_f64(v)
            .map_err(|_| anyhow::anyhow!("--{what} {v}: not a non-negative number of seconds"))
    };
    let defaults = FetchConfig::default();
    let backoff_base = seconds("backoff", args.backoff)?;
    let config = FetchConfig {
        base_url: args.base_url.clone(),
        requests_per_second: args.rate,
        max_in_flight: args.max_in_flight,
        max_retries: args.retries,
        timeout: seconds("timeout", args.timeout)?,
        tile_size_deg: args.tile_size,
        page_size: args.page_size,
        backoff_base,
        backoff_cap: defaults.backoff_cap.max(backoff_base),
        ..defaults
    };
    config.validate()?;

    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    let report = runtime
        .block_on(fetch(&config, &city, &bbox, &args.out, print_progress))
        .with_context(|| {
            format!(
                "fetching {} into {} (run again to resume)",
                city,
                args.out.join(&city).display()
            )
        })?;
    eprintln!(
        "anyd: {}: {} points in {} tiles ({} pages fetched, {} cached, {} retries) -> {}",
        report.city,
        report.points,
        report.tiles,
        report.pages_fetched,
        report.pages_cached,
        report.retries,
        report.dir.display()
    );
    println!("{}", serde_json::to_string(&report)?);
    Ok(ExitCode::SUCCESS)
}

/// One stderr line per page and per retry; stdout carries only the final JSON report.
fn print_progress(p: &FetchProgress) {
    let totals = format!(
        "[{}/{} tiles, {} pages, {} points]",
        p.tiles_complete, p.tiles_total, p.pages_done, p.points_done
    );
    match &p.event {
        FetchEvent::PageCached { tile, page, points } => {
            eprintln!("tile-{tile} page {page}: {points} points (cached) {totals}")
        }
        FetchEvent::PageFetched {
            tile, page, points, ..
        } => eprintln!("tile-{tile} page {page}: {points} points {totals}"),
        FetchEvent::Retrying {
            tile,
            page,
            attempt,
            delay,
            reason,
        } => eprintln!(
            "tile-{tile} page {page}: attempt {attempt} failed ({reason}); retrying in {:.1} s",
            delay.as_secs_f64()
        ),
        FetchEvent::TileComplete { .. } => {}
    }
}

/// The city's code as the table spells it, and its extent.
fn city_extent(args: &FetchArgs) -> anyhow::Result<(String, Extent)> {
    let path = args
        .cities
        .clone()
        .unwrap_or_else(|| anyd_io::default_data_dir().join("cities.toml"));
    let table = CityTable::load(&path).context("no --bbox given, so the city table is needed")?;
    let city = table
        .require(&args.city.to_ascii_uppercase(), &path.display().to_string())
        .context("give --bbox W,S,E,N for a place outside the city table")?;
    Ok((city.code.clone(), city.extent))
}
