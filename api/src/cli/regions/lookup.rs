//! `anyd regions lookup`: lat/lon → city, region id, region index `g`, distance to the centroid.
//!
//! Exit codes: 0 every point has a region, 1 some point has none, 2 bad arguments or map (and,
//! in stdin mode, some line could not be read; every line still gets its answer row).

use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyd::MAX_WITHIN_M;
use anyd_io::flags::number;
use anyd_regions::{parse_coordinate, CoordinateAxis, RegionHit, RegionIndex, RegionMap};
use anyhow::{bail, Context};
use clap::Args;
use serde_json::json;

#[derive(Debug, Args)]
pub struct LookupArgs {
    /// Region map to query [default: <data>/regions.json].
    #[arg(long, value_name = "PATH")]
    pub map: Option<PathBuf>,
    /// Latitude in degrees (negative numbers need no `--`), or `-` to read `lat,lon` lines from
    /// stdin and write one CSV (or, with --json, JSON) answer per line.
    #[arg(value_name = "LAT", allow_negative_numbers = true)]
    pub lat: String,
    /// Longitude in degrees.
    #[arg(value_name = "LON", allow_negative_numbers = true)]
    pub lon: Option<String>,
    /// Outside every city, fall back to the nearest city whose extent is within this many metres
    /// [range: 0 to 20037508, half the Earth's circumference].
    #[arg(long, value_name = "M", value_parser = number::<f64>(0.0, MAX_WITHIN_M))]
    pub within_m: Option<f64>,
    /// Print JSON instead of text.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: LookupArgs) -> anyhow::Result<ExitCode> {
    let map_path = args
        .map
        .clone()
        .unwrap_or_else(|| anyd_io::default_data_dir().join("regions.json"));
    let map = RegionMap::load(&map_path).context("loading the region map")?;
    let index = RegionIndex::new(&map);

    if args.lat == "-" {
        if args.lon.is_some() {
            bail!("`-` reads points from stdin: give no LON");
        }
        let stdin = std::io::stdin().lock();
        let stdout = std::io::stdout().lock();
        return lookup_stream(&index, stdin, stdout, args.within_m, args.json);
    }

    let Some(lon) = &args.lon else {
        bail!("missing LON: give `LAT LON`, or `-` to read lat,lon lines from stdin");
    };
    let lat = parse_coordinate(CoordinateAxis::Latitude, &args.lat)?;
    let lon = parse_coordinate(CoordinateAxis::Longitude, lon)?;
    let hit = lookup(&index, lat, lon, args.within_m);
    let mut out = std::io::stdout().lock();
    match hit {
        Some(hit) if args.json => writeln!(out, "{}", hit_json(&index, lat, lon, &hit))?,
        Some(hit) => {
            let city = &map.cities[hit.city];
            write!(
                out,
                "city {} ({})  region {}  index {}  distance {:.0} m",
                city.code,
                city.name,
                index.region_id(&hit),
                hit.region,
                hit.distance_m
            )?;
            if hit.fallback {
                write!(
                    out,
                    "  (outside every city: nearest city within the radius)"
                )?;
            }
            writeln!(out)?;
        }
        None if args.json => writeln!(out, "{}", json!({"lat": lat, "lon": lon, "region": null}))?,
        None => writeln!(
            out,
            "{}",
            no_region_message(lat, lon, &map_path, args.within_m)
        )?,
    }
    Ok(if hit.is_some() {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    })
}

fn lookup(index: &RegionIndex, lat: f64, lon: f64, within_m: Option<f64>) -> Option<RegionHit> {
    match within_m {
        Some(m) => index.lookup_within(lat, lon, m),
        None => index.lookup(lat, lon),
    }
}

fn no_region_message(lat: f64, lon: f64, map: &Path, within_m: Option<f64>) -> String {
    let mut msg = format!(
        "no region: ({lat}, {lon}) is outside every city in {}",
        map.display()
    );
    if let Some(m) = within_m {
        msg.push_str(&format!(" and more than {m} m from every city's extent"));
    }
    msg
}

fn hit_json(index: &RegionIndex, lat: f64, lon: f64, hit: &RegionHit) -> serde_json::Value {
    json!({
        "lat": lat,
        "lon": lon,
        "city": index.city_code(hit),
        "region": index.region_id(hit),
        "index": hit.region,
        "distance_m": hit.distance_m,
        "fallback": hit.fallback,
    })
}

/// One answer per input line, in order, so `paste` can join answers to inputs. A first line of
/// `lat,lon…` is taken as a header; other unreadable lines get an answer row with an error.
fn lookup_stream(
    index: &RegionIndex,
    input: impl BufRead,
    mut out: impl Write,
    within_m: Option<f64>,
    json_lines: bool,
) -> anyhow::Result<ExitCode> {
    let (mut any_missing, mut any_invalid) = (false, false);
    if !json_lines {
        writeln!(out, "lat,lon,city,region,index,distance_m,fallback,error")?;
    }
    for (i, line) in input.lines().enumerate() {
        let line = line.with_context(|| format!("reading stdin line {}", i + 1))?;
        if i == 0 && line.trim_start().to_ascii_lowercase().starts_with("lat") {
            continue;
        }
        let mut fields = line.split(',');
        let parsed = match (fields.next(), fields.next()) {
            (Some(lat), Some(lon)) => parse_coordinate(CoordinateAxis::Latitude, lat)
                .and_then(|lat| Ok((lat, parse_coordinate(CoordinateAxis::Longitude, lon)?)))
                .map_err(anyhow::Error::from),
            _ => Err(anyhow::anyhow!("expected `lat,lon`, got {line:?}")),
        };
        match parsed {
            Ok((lat, lon)) => {
                let hit = lookup(index, lat, lon, within_m);
                any_missing |= hit.is_none();
                match (hit, json_lines) {
                    (Some(h), true) => writeln!(out, "{}", hit_json(index, lat, lon, &h))?,
                    (None, true) => {
                        writeln!(out, "{}", json!({"lat": lat, "lon": lon, "region": null}))?
                    }
                    (Some(h), false) => writeln!(
                        out,
                        "{lat},{lon},{},{},{},{:.3},{},",
                        index.city_code(&h),
                        index.region_id(&h),
                        h.region,
                        h.distance_m,
                        h.fallback
                    )?,
                    (None, false) => writeln!(out, "{lat},{lon},,,,,,no region")?,
                }
            }
            Err(err) => {
                any_invalid = true;
                let err = format!("line {}: {err:#}", i + 1);
                if json_lines {
                    writeln!(
                        out,
                        "{}",
                        json!({"line": i + 1, "input": line, "error": err})
                    )?;
                } else {
                    // Quote the error: it may contain commas.
                    writeln!(out, ",,,,,,,\"{}\"", err.replace('"', "\"\""))?;
                }
            }
        }
    }
    out.flush()?;
    Ok(if any_invalid {
        ExitCode::from(2)
    } else if any_missing {
        ExitCode::from(1)
    } else {
        ExitCode::SUCCESS
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stream_answers_every_line_in_order() {
        let index = RegionIndex::new(&RegionMap::example());
        let input = "lat,lon\n25.80,-80.19\n40.7,-74.0\nnot,a point\n25.7,-80.3\n";
        let mut out = Vec::new();
        let code = lookup_stream(&index, input.as_bytes(), &mut out, None, false).unwrap();
        let text = String::from_utf8(out).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 5, "{text}");
        assert!(
            lines[1].starts_with("25.8,-80.19,MIA,MIA-0,0,"),
            "{}",
            lines[1]
        );
        assert!(lines[2].ends_with("no region"));
        assert!(
            lines[3].contains(r#"line 4: invalid latitude ""not"""#),
            "{}",
            lines[3]
        );
        assert!(lines[4].contains(",MIA,MIA-1,1,"));
        assert_eq!(code, ExitCode::from(2));
    }

    #[test]
    fn coordinates_out_of_range_are_rejected_by_name() {
        // The shared parser (anyd_regions::parse_coordinate), as both of this command's
        // inputs use it.
        let err = parse_coordinate(CoordinateAxis::Latitude, "95").unwrap_err();
        assert!(err.to_string().contains("invalid latitude \"95\""));
        assert!(parse_coordinate(CoordinateAxis::Longitude, "NaN").is_err());
        assert_eq!(
            parse_coordinate(CoordinateAxis::Longitude, " -80.19").unwrap(),
            -80.19
        );
    }

    #[test]
    fn negative_longitude_parses_without_double_dash() {
        use clap::Parser;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("regions.json");
        RegionMap::example().save(&path).unwrap();
        let cli = crate::cli::Cli::try_parse_from([
            "anyd",
            "regions",
            "lookup",
            "--map",
            path.to_str().unwrap(),
            "25.7617",
            "-80.1918",
        ])
        .unwrap();
        let crate::cli::Command::Regions(super::super::RegionsCommand::Lookup(args)) = cli.command
        else {
            panic!("parsed as another command");
        };
        assert_eq!(
            (args.lat.as_str(), args.lon.as_deref()),
            ("25.7617", Some("-80.1918"))
        );
        assert_eq!(run(args).unwrap(), ExitCode::SUCCESS);
    }
}
