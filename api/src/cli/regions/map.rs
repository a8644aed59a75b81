//! `anyd regions map`

use std::process::ExitCode;

use clap::Args;

#[derive(Debug, Args)]
pub struct MapArgs {}

pub fn run(_args: MapArgs) -> anyhow::Result<ExitCode> {
    anyhow::bail!("`anyd regions map` is not built yet")
}
