//! `anyd regions build`: cluster traces per city into a versioned region map.

use std::path::PathBuf;
use std::process::ExitCode;

use anyd_io::flags::{integer, number};
use anyd_io::{ColumnMap, TRACE_COLUMNS};
use anyd_regions::{
    build, BuildOptions, Builder, CityTable, Features, IdChange, Refine, RegionMap, SpeedCells,
};
use anyhow::Context;
use clap::{Args, ValueEnum};

/// Points sampled for kmeans-sweep's silhouette: `anyd regions sweep`'s default sample.
pub const SWEEP_SILHOUETTE_SAMPLE: usize = 2000;

/// Most regions per city, and most K-means runs, a flag of `build` or `sweep` takes.
pub const MAX_K: u64 = 1000;
pub const MAX_RUNS: u64 = 1000;

/// What K-means clusters per point.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum FeaturesArg {
    /// Projected position only.
    Position,
    /// Position plus speed and heading from timestamped tracks, scaled (the paper's "traffic
    /// patterns"); untimed points are clustered by position.
    Traffic,
}

impl From<FeaturesArg> for Features {
    fn from(f: FeaturesArg) -> Self {
        match f {
            FeaturesArg::Position => Features::Position,
            FeaturesArg::Traffic => Features::Traffic,
        }
    }
}

/// How the regions of each city are made (README, "Which region map").
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum BuilderArg {
    /// K-means on --features with --k regions in every city: the paper's map with K = 3.
    Kmeans,
    /// K-means on --features with K per city chosen from --sweep-k by the highest silhouette
    /// (the criterion `anyd regions sweep` prints).
    KmeansSweep,
    /// Cells classed by the speeds driven through them (90th percentile), smoothed, joined into
    /// connected areas, each drawn with as many centroids as its shape needs; needs timed tracks.
    SpeedCells,
    /// speed-cells' areas joined by speed class: one region per class (--classes) and city, the
    /// union of every area where people drive alike, drawn with all of their centroids.
    SpeedClasses,
    /// speed-cells' areas classed by each whole area's speeds (90th percentile of all of them)
    /// rather than by their cells', then joined by class like speed-classes.
    AreaClasses,
    /// speed-classes with the cells classed again by how likely their speeds are under each
    /// class's speed distribution, with their 8 neighbours' votes: a fast street's cells where
    /// cars brake for the crossings stay fast.
    SpeedLikelihood,
}

/// Where a build or sweep reads its cities and traces (shared by both commands).
#[derive(Debug, Args)]
pub struct TraceInputArgs {
    /// City table (TOML, [[city]] entries). [default: <data>/cities.toml]
    #[arg(long, value_name = "FILE")]
    pub cities: Option<PathBuf>,
    /// Traces directory: one subdirectory per city code with *.gpx / *.csv files
    /// (what `anyd regions fetch --out DIR` writes). [default: <data>/traces]
    #[arg(long, value_name = "DIR")]
    pub traces: Option<PathBuf>,
    /// Only these cities (comma-separated codes). Default: every city with a trace directory.
    #[arg(long, value_name = "CODES", value_delimiter = ',')]
    pub city: Option<Vec<String>>,
    /// Name the CSV columns of fields (lat, lon, time, track) whose column has no recognised name,
    /// e.g. --columns lat=Latitude_x,lon=Lng_x,time=ts,track=ride. Without it, and for the fields
    /// it does not name, columns are found by name, ignoring case: lat/latitude/lat_deg,
    /// lon/lng/long/longitude, time/timestamp/capture_time/ts, track/trip_id/journey_id/
    /// vehicle_id/segment, and more (README, "CSV columns").
    #[arg(long, value_name = "FIELD=COLUMN,...", value_parser = parse_trace_columns)]
    pub columns: Option<ColumnMap>,
    /// Use a city whose `anyd regions fetch` did not finish (its fetch.json says
    /// "complete": false), with a warning. Without it such a city is refused: whole tiles of it
    /// may be missing.
    #[arg(long)]
    pub allow_incomplete: bool,
}

/// `--columns` of `anyd regions build`/`sweep`, checked against the trace CSV fields.
fn parse_trace_columns(spec: &str) -> Result<ColumnMap, String> {
    ColumnMap::parse(spec, &TRACE_COLUMNS)
        .map_err(|e| e.to_string().trim_start_matches("--columns: ").to_string())
}

impl TraceInputArgs {
    /// The city table and traces directory, defaulting to the embedded data.
    pub fn load(&self) -> anyhow::Result<(CityTable, PathBuf)> {
        let data = anyd_io::default_data_dir();
        let cities = self
            .cities
            .clone()
            .unwrap_or_else(|| data.join("cities.toml"));
        let traces = self.traces.clone().unwrap_or_else(|| data.join("traces"));
        Ok((CityTable::load(&cities)?, traces))
    }
}

/// Cluster GPS traces per city into a region map (regions.json, schema anyd.regions/1).
///
/// With only --out, builds the embedded default map from the data directory. The same traces,
/// flags and seed always give a byte-identical file.
#[derive(Debug, Args)]
pub struct BuildArgs {
    #[command(flatten)]
    pub input: TraceInputArgs,
    /// Regions (clusters) per city [range: 1 to 1000].
    #[arg(long, default_value_t = 3, value_parser = integer::<usize>(1, MAX_K))]
    pub k: usize,
    /// Random seed of the k-means++ initialisation.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// K-means runs from different seeds; the lowest inertia wins [range: 1 to 1000].
    #[arg(long, default_value_t = 4, value_parser = integer::<usize>(1, MAX_RUNS))]
    pub runs: usize,
    /// Per-point features to cluster (kmeans, kmeans-sweep).
    #[arg(long, value_enum, default_value_t = FeaturesArg::Position)]
    pub features: FeaturesArg,
    /// How each city's regions are made.
    #[arg(long, value_enum, default_value_t = BuilderArg::Kmeans)]
    pub builder: BuilderArg,
    /// kmeans-sweep: the K values to choose from (comma-separated) [range: 1 to 1000 each].
    #[arg(long, value_delimiter = ',', default_value = "2,3,4,5,6,8,10,12", value_parser = integer::<usize>(1, MAX_K))]
    pub sweep_k: Vec<usize>,
    /// speed-cells and the builders on its cells: side of a cell in metres [range: 10 to 10000].
    #[arg(long, default_value_t = 150.0, value_parser = number::<f64>(10.0, 10_000.0))]
    pub cell_m: f64,
    /// speed-cells and the builders on its cells: speed classes [range: 1 to 20].
    #[arg(long, default_value_t = 3, value_parser = integer::<usize>(1, 20))]
    pub classes: usize,
    /// Previous map: keep its ids (matched by centroid distance) and vocabulary order, so
    /// models trained on it stay valid.
    #[arg(long, value_name = "FILE")]
    pub previous: Option<PathBuf>,
    /// Split a region again, e.g. --refine MIA-1 (children MIA-1.0 …); ID:K sets its own K.
    /// Repeatable.
    #[arg(long, value_name = "ID[:K]")]
    pub refine: Vec<String>,
    /// K for --refine entries without :K [range: 1 to 1000].
    #[arg(long, default_value_t = 3, value_parser = integer::<usize>(1, MAX_K))]
    pub refine_k: usize,
    /// Where to write the map (atomically).
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
}

pub fn run(args: BuildArgs) -> anyhow::Result<ExitCode> {
    let (table, traces) = args.input.load()?;
    let previous = match &args.previous {
        Some(p) => Some(RegionMap::load(p)?),
        None => None,
    };
    let refine = args
        .refine
        .iter()
        .map(|r| match r.rsplit_once(':') {
            Some((id, k)) => Ok(Refine {
                id: id.to_string(),
                k: k.parse()
                    .ok()
                    .filter(|k| (1..=MAX_K).contains(k))
                    .with_context(|| {
                        format!("--refine {r}: K {k:?} is not a whole number from 1 to {MAX_K}")
                    })? as usize,
            }),
            None => Ok(Refine {
                id: r.clone(),
                k: args.refine_k,
            }),
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let speed_cells = SpeedCells {
        cell_m: args.cell_m,
        classes: args.classes,
        ..SpeedCells::default()
    };
    let builder = match args.builder {
        BuilderArg::Kmeans => Builder::KMeans,
        BuilderArg::KmeansSweep => Builder::KMeansSweep {
            ks: args.sweep_k.clone(),
            silhouette_sample: SWEEP_SILHOUETTE_SAMPLE,
        },
        BuilderArg::SpeedCells => Builder::SpeedCells(speed_cells),
        BuilderArg::SpeedClasses => Builder::SpeedClasses(speed_cells),
        BuilderArg::AreaClasses => Builder::AreaClasses(speed_cells),
        BuilderArg::SpeedLikelihood => Builder::SpeedLikelihood(speed_cells),
    };
    let opts = BuildOptions {
        builder,
        k: args.k,
        seed: args.seed,
        n_runs: args.runs,
        features: args.features.into(),
        cities: args.input.city,
        refine,
        columns: args.input.columns.unwrap_or_default(),
        allow_incomplete: args.input.allow_incomplete,
    };
    let out = build(&table, &traces, &opts, previous.as_ref())?;
    let hash = out.map.save(&args.out)?;

    for city in out
        .map
        .cities
        .iter()
        .filter(|c| out.built.contains(&c.code))
    {
        let p = city.points;
        println!(
            "{:<5} points used {:>8}  outside {:>7}  invalid {:>6}  k {:>2}  inertia {:.4e} m²",
            city.code, p.used, p.outside, p.invalid, city.k, city.inertia
        );
    }
    for chosen in &out.chosen_k {
        let (code, k) = (&chosen.city, chosen.k);
        let scores: Vec<String> = chosen
            .scores
            .iter()
            .map(|(k, s)| s.map_or_else(|| format!("{k}:-"), |s| format!("{k}:{s:.3}")))
            .collect();
        println!(
            "{code:<5} kmeans-sweep chose k {k} (silhouette by k: {})",
            scores.join(" ")
        );
    }
    if previous.is_some() {
        for change in &out.changes {
            match change {
                IdChange::Moved { id, metres } => {
                    println!("  kept    {id:<12} moved {metres:.0} m")
                }
                IdChange::New { id } => println!("  new     {id}"),
                IdChange::Retired { id } => println!("  retired {id} (kept in the vocabulary)"),
            }
        }
    }
    println!(
        "wrote {} ({} regions in the vocabulary, builder {}, {hash})",
        args.out.display(),
        out.map.vocabulary.len(),
        opts.builder.name()
    );
    Ok(ExitCode::SUCCESS)
}
