//! `anyd regions map`: a city's region cells (and trace points) as GeoJSON and/or a PNG picture.

use std::path::PathBuf;
use std::process::ExitCode;

use anyd_io::flags::integer;
use anyd_regions::{
    cells_of, city_position, geojson_of, png_of, GeoJsonOptions, PngOptions, RegionIndex, RegionMap,
};
use anyhow::{bail, Context};
use clap::Args;

#[derive(Debug, Args)]
pub struct MapArgs {
    /// Region map to draw [default: <data>/regions.json].
    #[arg(long, value_name = "PATH")]
    pub map: Option<PathBuf>,
    /// City code, e.g. MIA.
    #[arg(long, value_name = "CODE")]
    pub city: String,
    /// Write the cells, centroids and trace points as GeoJSON (RFC 7946) here.
    #[arg(long, value_name = "FILE")]
    pub geojson: Option<PathBuf>,
    /// Write a PNG picture here.
    #[arg(long, value_name = "FILE")]
    pub png: Option<PathBuf>,
    /// Trace points to draw: a traces directory with a <CODE>/ subdirectory, or the city's own
    /// directory of .gpx/.csv files [default: <data>/traces].
    #[arg(long, value_name = "DIR")]
    pub traces: Option<PathBuf>,
    /// Draw no trace points.
    #[arg(long, conflicts_with = "traces")]
    pub no_traces: bool,
    /// PNG pixels along the longer side of the city [range: 64 to 6144].
    #[arg(long, value_name = "PX", default_value_t = PngOptions::default().size_px,
          value_parser = integer::<u32>(PngOptions::MIN_SIZE.into(), PngOptions::MAX_SIZE.into()))]
    pub size: u32,
    /// At most this many trace points per region in the GeoJSON (evenly sampled) [range: 0 to
    /// 10000000].
    #[arg(long, value_name = "N", default_value_t = GeoJsonOptions::default().max_points_per_region,
          value_parser = integer::<usize>(0, 10_000_000))]
    pub max_points: usize,
}

pub fn run(args: MapArgs) -> anyhow::Result<ExitCode> {
    if args.geojson.is_none() && args.png.is_none() {
        bail!("nothing to write: give --geojson FILE and/or --png FILE");
    }
    let map_path = args
        .map
        .clone()
        .unwrap_or_else(|| anyd_io::default_data_dir().join("regions.json"));
    let map = RegionMap::load(&map_path).context("loading the region map")?;
    let city = city_position(&map, &args.city)
        .with_context(|| format!("region map {}", map_path.display()))?;
    let index = RegionIndex::new(&map);
    let traces = if args.no_traces {
        None
    } else {
        let explicit = args.traces.is_some();
        let root = args
            .traces
            .clone()
            .unwrap_or_else(|| anyd_io::default_data_dir().join("traces"));
        let points = anyd_regions::city_trace_points(&root, &args.city)?;
        if points.is_empty() && explicit {
            bail!(
                "no trace points for {} in {} (looked for .gpx/.csv files in {0}/ and in the directory itself)",
                args.city,
                root.display()
            );
        }
        Some(points)
    };
    let cells = cells_of(&index, city)?;
    let extent = map.cities[city].extent;
    let inside = traces.as_ref().map_or(0, |t| {
        t.iter().filter(|p| extent.contains(p.lat, p.lon)).count()
    });

    if let Some(path) = &args.geojson {
        let options = GeoJsonOptions {
            max_points_per_region: args.max_points,
        };
        let fc = geojson_of(&index, city, traces.as_deref(), options)?;
        let text = serde_json::to_string(&fc)?;
        std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))?;
    }
    if let Some(path) = &args.png {
        let options = PngOptions { size_px: args.size };
        let bytes = png_of(&index, city, traces.as_deref(), options)?;
        std::fs::write(path, bytes).with_context(|| format!("writing {}", path.display()))?;
    }
    let written: Vec<String> = [&args.geojson, &args.png]
        .into_iter()
        .flatten()
        .map(|p| p.display().to_string())
        .collect();
    println!(
        "{}: {} cells, {} trace points ({inside} inside the extent) -> {}",
        args.city,
        cells.len(),
        traces.as_ref().map_or(0, Vec::len),
        written.join(", ")
    );
    Ok(ExitCode::SUCCESS)
}

/// Trace points of `code` under `root`: `root/<code>/` when it exists, else `root` itself.
#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_geojson_and_png_for_the_example_map() {
        let dir = tempfile::tempdir().unwrap();
        let map_path = dir.path().join("regions.json");
        RegionMap::example().save(&map_path).unwrap();
        let traces = dir.path().join("MIA");
        std::fs::create_dir(&traces).unwrap();
        std::fs::write(
            traces.join("a.csv"),
            "lat,lon\n25.9,-80.2\n25.6,-80.3\n40.0,-74.0\n",
        )
        .unwrap();
        let args = MapArgs {
            map: Some(map_path.clone()),
            city: "MIA".into(),
            geojson: Some(dir.path().join("out.geojson")),
            png: Some(dir.path().join("out.png")),
            traces: Some(dir.path().to_path_buf()),
            no_traces: false,
            size: 200,
            max_points: 10,
        };
        assert_eq!(run(args).unwrap(), ExitCode::SUCCESS);
        let fc: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.path().join("out.geojson")).unwrap())
                .unwrap();
        let traces: u64 = fc["features"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|f| f["properties"]["kind"] == "traces")
            .map(|f| f["properties"]["trace_points"].as_u64().unwrap())
            .sum();
        assert_eq!(traces, 2);
        let png =
            image::load_from_memory(&std::fs::read(dir.path().join("out.png")).unwrap()).unwrap();
        assert_eq!(
            (png.width() - PngOptions::FRAME_WIDTH).max(png.height() - PngOptions::FRAME_HEIGHT),
            200
        );

        // Unknown city: the error lists the map's codes.
        let err = run(MapArgs {
            map: Some(map_path),
            city: "XXX".into(),
            geojson: Some(dir.path().join("x.geojson")),
            png: None,
            traces: None,
            no_traces: true,
            size: 200,
            max_points: 10,
        })
        .unwrap_err();
        assert!(
            format!("{err:#}").contains("unknown city \"XXX\": the map has MIA"),
            "{err:#}"
        );
    }
}
