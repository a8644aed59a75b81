//! `anyd demo`: the README's main job on the embedded default data.
//!
//! It runs the same commands a user would type, in order, so what it prints is what they print:
//! 1. `anyd regions build` — the region map from the embedded GPS traces, then a few lookups;
//! 2. `anyd pseudolabel run` — the three-seed ensemble over the sample frames and videos;
//! 3. `anyd serve` — the HTTP API over both, queried once with the example requests it prints.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, Parser};

use super::Cli;

/// Run the whole pipeline on the embedded default data: build the region map, pseudo-label the
/// sample frames and videos, then serve the API over both and print example queries.
///
/// Outputs go to --out (the map, and the pseudo-labels in <out>/pseudolabels, which each run
/// starts afresh).
#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Where the region map and the pseudo-labels are written.
    #[arg(long, value_name = "DIR", default_value = ".anyd/demo")]
    pub out: PathBuf,
    /// Address the API listens on.
    #[arg(long, value_name = "ADDR", default_value = "127.0.0.1:8080")]
    pub listen: SocketAddr,
    /// Stop after the example queries instead of serving until Ctrl-C / SIGTERM.
    #[arg(long)]
    pub no_serve: bool,
}

/// Points the demo looks up: one per kind of embedded trace (simulated drives, real vehicle
/// traces, a real GPX route) and one outside every city.
const LOOKUPS: [(f64, f64); 4] = [
    (25.7617, -80.1918),
    (-0.5477, 166.9209),
    (51.3380, 0.7330),
    (0.0, 0.0),
];

/// A pseudo-labelling run directory: it has a `run.json`, or it is what a run killed before writing
/// one leaves (nothing but an empty `chunks/`).
fn is_run_dir(dir: &std::path::Path) -> bool {
    if dir.join("run.json").is_file() {
        return true;
    }
    let names: Option<Vec<_>> = std::fs::read_dir(dir).ok().map(|entries| {
        entries
            .filter_map(|e| e.ok())
            .map(|e| e.file_name())
            .collect()
    });
    let empty = |d: std::path::PathBuf| std::fs::read_dir(d).is_ok_and(|mut e| e.next().is_none());
    match names.as_deref() {
        Some([]) => true,
        Some([only]) => only == "chunks" && empty(dir.join("chunks")),
        _ => false,
    }
}

pub fn run(args: DemoArgs) -> anyhow::Result<ExitCode> {
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating the demo directory {}", args.out.display()))?;
    let map = args.out.join("regions.json");
    let labels = args.out.join("pseudolabels");
    let data = anyd_io::default_data_dir();

    step("1/3", "region map from the embedded GPS traces");
    let map_arg = map.display().to_string();
    sub(&["regions", "build", "--out", &map_arg])?;
    for (lat, lon) in LOOKUPS {
        let (lat, lon) = (lat.to_string(), lon.to_string());
        println!("$ anyd regions lookup --map {map_arg} {lat} {lon}");
        // Exit code 1 means "no region", which is one of the answers the demo shows.
        sub(&["regions", "lookup", "--map", &map_arg, &lat, &lon])?;
    }

    let map_png = args.out.join("regions-MIA.png");
    let map_png_arg = map_png.display().to_string();
    sub(&[
        "regions",
        "map",
        "--map",
        &map_arg,
        "--city",
        "MIA",
        "--png",
        &map_png_arg,
    ])?;
    println!("region map figure: {map_png_arg}");

    step(
        "2/3",
        "pseudo-labels: three-seed ensemble over the sample frames and videos",
    );
    let labels_arg = labels.display().to_string();
    // A fresh run each time: step 1 has just rebuilt the map, and a run directory left by another
    // version of anyd would be refused (resuming needs the same inputs and settings). Only a
    // pseudo-labelling run directory ([`is_run_dir`]) is removed, never anything else.
    if labels.exists() {
        anyhow::ensure!(
            is_run_dir(&labels),
            "{} exists and is not a pseudo-labelling run; choose another --out",
            labels.display()
        );
        std::fs::remove_dir_all(&labels)
            .with_context(|| format!("removing the previous demo run {}", labels.display()))?;
    }
    let code = sub(&[
        "pseudolabel",
        "run",
        "--regions",
        &map_arg,
        "--out",
        &labels_arg,
        "--progress",
        "log",
    ])?;
    println!(
        "labels: {}  rejected: {}  summary: {}",
        labels.join("labels.jsonl").display(),
        labels.join("rejected.jsonl").display(),
        labels.join("summary.json").display()
    );
    println!(
        "figures: {}  {}",
        labels.join("histogram.png").display(),
        labels.join("kept_by_city.png").display()
    );
    // The sample frames' held-back truth: how good the kept labels are, and the risk–coverage
    // figure (eval_risk_coverage.png).
    let truth = data.join("frames").join("truth.jsonl");
    if truth.is_file() {
        let truth_arg = truth.display().to_string();
        sub(&["pseudolabel", "eval", "--labels", &truth_arg, &labels_arg])?;
    }

    step("3/3", "the HTTP API over the map and the ensemble");
    let frame = first_sample_frame(&data)?;
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    runtime.block_on(serve_and_query(&args, &map, &frame))?;
    Ok(code)
}

/// Runs one `anyd` subcommand in-process and returns its exit code.
fn sub(argv: &[&str]) -> anyhow::Result<ExitCode> {
    let cli = Cli::try_parse_from(std::iter::once("anyd").chain(argv.iter().copied()))
        .with_context(|| format!("demo: bad arguments for `anyd {}`", argv.join(" ")))?;
    super::run(cli).with_context(|| format!("`anyd {}`", argv.join(" ")))
}

fn step(n: &str, what: &str) {
    println!("\n== {n} {what}");
}

/// A sample frame with GPS and speed, for the waypoints example.
struct SampleFrame {
    path: PathBuf,
    lat: f64,
    lon: f64,
    speed: f64,
}

fn first_sample_frame(data: &Path) -> anyhow::Result<SampleFrame> {
    let manifest = data.join("frames").join("manifest.jsonl");
    let text = std::fs::read_to_string(&manifest)
        .with_context(|| format!("reading {}", manifest.display()))?;
    let line = text
        .lines()
        .find(|l| l.contains("\"MIA\""))
        .or_else(|| text.lines().next())
        .with_context(|| format!("{} has no frames", manifest.display()))?;
    let v: serde_json::Value =
        serde_json::from_str(line).with_context(|| format!("{}: line 1", manifest.display()))?;
    let field = |k: &str| {
        v[k].as_f64()
            .with_context(|| format!("{}: frame without `{k}`", manifest.display()))
    };
    let rel = v["path"]
        .as_str()
        .with_context(|| format!("{}: frame without `path`", manifest.display()))?;
    let path = data.join("frames").join(rel);
    // Shown in a curl line the user can paste: relative to where they are when possible.
    let path = std::env::current_dir()
        .ok()
        .and_then(|cwd| path.strip_prefix(cwd).ok().map(Path::to_path_buf))
        .unwrap_or(path);
    Ok(SampleFrame {
        path,
        lat: field("lat")?,
        lon: field("lon")?,
        speed: field("speed")?,
    })
}

async fn serve_and_query(args: &DemoArgs, map: &Path, frame: &SampleFrame) -> anyhow::Result<()> {
    let config = anyd::ServeConfig {
        listen: args.listen,
        map: map.to_owned(),
        ..Default::default()
    };
    let server = anyd::spawn(config)
        .await
        .with_context(|| format!("starting the API on {}", args.listen))?;
    let base = format!("http://{}", server.addr);
    println!("serving on {base} (map page: {base}/)");
    let client = anyd_regions::http_client()
        .build()
        .context("building the HTTP client")?;

    let region_url = format!("{base}/v1/region?lat=25.7617&lon=-80.1918");
    println!("\n$ curl '{region_url}'");
    let body = client.get(&region_url).send().await?.text().await?;
    println!("{}", pretty(&body));

    let image =
        std::fs::read(&frame.path).with_context(|| format!("reading {}", frame.path.display()))?;
    let waypoints_url = format!("{base}/v1/waypoints");
    println!(
        "\n$ curl -F image=@{} -F speed={} -F lat={} -F lon={} -F command=forward {waypoints_url}",
        frame.path.display(),
        frame.speed,
        frame.lat,
        frame.lon
    );
    let form = reqwest::multipart::Form::new()
        .part(
            "image",
            reqwest::multipart::Part::bytes(image).file_name("frame.jpg"),
        )
        .text("speed", frame.speed.to_string())
        .text("lat", frame.lat.to_string())
        .text("lon", frame.lon.to_string())
        .text("command", "forward");
    let body = client
        .post(&waypoints_url)
        .multipart(form)
        .send()
        .await?
        .text()
        .await?;
    println!("{}", pretty(&body));

    if args.no_serve {
        server.shutdown().await?;
        return Ok(());
    }
    println!(
        "\nmore: curl {base}/v1/regions | curl {base}/v1/regions/MIA.geojson | curl {base}/metrics"
    );
    println!("serving until Ctrl-C / SIGTERM");
    anyd::shutdown_signal().await;
    server.shutdown().await?;
    Ok(())
}

/// Pretty-prints a JSON body; anything else is shown as it came.
fn pretty(body: &str) -> String {
    serde_json::from_str::<serde_json::Value>(body)
        .and_then(|v| serde_json::to_string_pretty(&v))
        .unwrap_or_else(|_| body.to_string())
}

#[cfg(test)]
mod tests {
    use super::is_run_dir;

    #[test]
    fn only_pseudolabelling_run_directories_count_as_the_demos() {
        let d = tempfile::tempdir().unwrap();
        let dir = d.path().join("pseudolabels");
        std::fs::create_dir(&dir).unwrap();
        assert!(is_run_dir(&dir), "empty");
        std::fs::create_dir(dir.join("chunks")).unwrap();
        assert!(is_run_dir(&dir), "a run killed before run.json");
        std::fs::write(dir.join("chunks/notes.txt"), "mine").unwrap();
        assert!(!is_run_dir(&dir), "something in chunks/ but no run.json");
        std::fs::write(dir.join("run.json"), "{}").unwrap();
        assert!(is_run_dir(&dir), "a run");
        let other = d.path().join("photos");
        std::fs::create_dir(&other).unwrap();
        std::fs::write(other.join("a.jpg"), "x").unwrap();
        assert!(!is_run_dir(&other), "someone's files");
    }
}
