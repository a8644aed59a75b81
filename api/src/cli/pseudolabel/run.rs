//! `anyd pseudolabel run`: every flag is a field of [`anyd_pseudolabel::RunConfig`], its settings
//! those of [`anyd_pseudolabel::RunOptions`] (declared there, with their defaults).

use std::path::PathBuf;
use std::process::ExitCode;

use anyd_io::flags::integer;
use anyd_io::{ColumnMap, MANIFEST_COLUMNS};
use anyd_pseudolabel::{Progress, RunConfig, RunOptions, Shard, Source};
use anyhow::Context;
use clap::Args;

use super::filter_args::{self, FilterArgs};

/// Label frames and videos with a three-seed ONNX ensemble and keep the confident labels.
///
/// With only --out it runs on the embedded default: the models in data/models, the sample frames
/// and videos in data/, and data/regions.json. Killed at any moment and run again with the same
/// arguments, it resumes and finishes with the same output as an uninterrupted run.
///
/// Writes to --out: labels.jsonl (kept, one per frame and command), rejected.jsonl, failed.jsonl,
/// labels.parquet and rejected.parquet (the same rows as the JSONL, in the same order, as flat typed
/// columns with x0..x4/y0..y4 waypoints), summary.json, histogram.png, and the run's chunks/ +
/// journal.jsonl.
#[derive(Debug, Args)]
pub struct RunArgs {
    /// Output directory (created; an existing one is resumed).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Model file (repeat for each member), or one directory / ensemble.toml [default: <data>/models].
    #[arg(long = "model", value_name = "PATH")]
    pub models: Vec<PathBuf>,
    /// Frame/video manifest, JSONL or CSV (path, city, optional id, lat, lon, speed, command,
    /// timestamp; videos: video, fps, per-frame lat/lon/speed arrays). Repeatable.
    #[arg(long = "manifest", value_name = "PATH")]
    pub manifests: Vec<PathBuf>,
    /// Name the columns of CSV manifests whose names are not recognised, e.g. --columns
    /// path=frame_file,city=town,lat=y,lon=x,speed_kmh=v (fields: path, city, lat, lon, speed,
    /// command, timestamp, id, video, fps; speed_mph=/speed_kmh=/speed_kph= give the speed's unit).
    /// Without it, and for the fields it does not name, columns are found by name, ignoring case:
    /// latitude, lng/long/longitude, file/filename/image, capture_time/ts, speed_mph and
    /// speed_kmh/speed_kph (converted to m/s), and more (README, "CSV columns"). JSONL keys are
    /// never aliased.
    #[arg(long, value_name = "FIELD=COLUMN,...", value_parser = parse_manifest_columns)]
    pub columns: Option<ColumnMap>,
    /// Directory tree of images/videos, the city taken from a path component. Repeatable.
    #[arg(long = "frames-dir", value_name = "DIR")]
    pub frames_dirs: Vec<PathBuf>,
    /// Which directory level below --frames-dir names the city (0 = DIR/<CITY>/...) [range: 0 to 64].
    #[arg(long, value_name = "N", default_value_t = 0, value_parser = integer::<usize>(0, 64))]
    pub city_component: usize,
    /// Region map the models were trained on [default: <data>/regions.json].
    #[arg(long, value_name = "PATH")]
    pub regions: Option<PathBuf>,
    #[command(flatten)]
    pub filter: FilterArgs,
    #[command(flatten)]
    pub options: RunOptions,
    /// This job's shard I/N (frames by a stable hash of their id) [default: from
    /// JOB_COMPLETION_INDEX/JOB_COMPLETIONS (Kubernetes Indexed Job) or
    /// SLURM_ARRAY_TASK_ID/SLURM_ARRAY_TASK_COUNT, else 0/1].
    #[arg(long, value_name = "I/N")]
    pub shard: Option<Shard>,
    /// Progress display.
    #[arg(long, value_enum, default_value_t = Progress::default())]
    pub progress: Progress,
    /// Exit 0 rather than 3 when some frames failed (each is listed, with why, in failed.jsonl):
    /// for schedulers that would retry a non-zero exit (a Kubernetes Job, `sbatch --requeue`),
    /// where a finished shard with failed frames is a finished shard.
    #[arg(long)]
    pub failed_frames_ok: bool,
}

/// `--columns` of `anyd pseudolabel run`, checked against the CSV manifest fields.
fn parse_manifest_columns(spec: &str) -> Result<ColumnMap, String> {
    ColumnMap::parse(spec, &MANIFEST_COLUMNS)
        .map_err(|e| e.to_string().trim_start_matches("--columns: ").to_string())
}

pub fn run(args: RunArgs) -> anyhow::Result<ExitCode> {
    let mut config = RunConfig::with_defaults(args.out.clone());
    if !args.models.is_empty() {
        config.models = args.models.clone();
    }
    if !args.manifests.is_empty() || !args.frames_dirs.is_empty() {
        config.sources = args
            .manifests
            .iter()
            .cloned()
            .map(Source::Manifest)
            .collect();
        config
            .sources
            .extend(args.frames_dirs.iter().map(|d| Source::Dir {
                root: d.clone(),
                city_component: args.city_component,
            }));
    }
    if let Some(c) = &args.columns {
        config.columns = c.clone();
    }
    if let Some(r) = &args.regions {
        config.region_map = r.clone();
    }
    config.filter = args.filter.filter()?;
    config.options = args.options.clone();
    config.shard = match args.shard {
        Some(s) => s,
        None => Shard::from_env(anyd_pseudolabel::recorded_shard(&config.out))
            .map_err(anyhow::Error::msg)
            .context("shard from the environment")?
            .unwrap_or_default(),
    };
    config.progress = args.progress;
    let report = anyd_pseudolabel::run(&config)
        .with_context(|| format!("pseudolabel run into {}", config.out.display()))?;
    filter_args::report(&report.summary);
    eprintln!(
        "{:.1} frames/s this invocation; outputs in {}",
        report.summary.throughput.frames_per_s,
        report.out.display()
    );
    filter_args::warn(&report.summary);
    Ok(if report.partial() && !args.failed_frames_ok {
        ExitCode::from(super::EXIT_PARTIAL)
    } else {
        ExitCode::SUCCESS
    })
}
