//! `anyd regions …`: one module per subcommand, each with its clap `Args` and a `run`.

use std::process::ExitCode;

use clap::Subcommand;

mod build;
mod fetch;
mod lookup;
mod map;
mod sweep;

#[derive(Debug, Subcommand)]
pub enum RegionsCommand {
    /// Download public GPS traces from the OpenStreetMap API (trackpoints endpoint), resumable.
    Fetch(fetch::FetchArgs),
    /// Cluster traces per city into a versioned region map (regions.json).
    Build(build::BuildArgs),
    /// Look up the region of a lat/lon point.
    Lookup(lookup::LookupArgs),
    /// Export a city's region cells and points as GeoJSON and/or a PNG picture.
    Map(map::MapArgs),
    /// Compare K values per city: inertia, silhouette and cluster sizes.
    Sweep(sweep::SweepArgs),
}

pub fn run(cmd: RegionsCommand) -> anyhow::Result<ExitCode> {
    match cmd {
        RegionsCommand::Fetch(a) => fetch::run(a),
        RegionsCommand::Build(a) => build::run(a),
        RegionsCommand::Lookup(a) => lookup::run(a),
        RegionsCommand::Map(a) => map::run(a),
        RegionsCommand::Sweep(a) => sweep::run(a),
    }
}
