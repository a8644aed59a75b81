//! `anyd regions sweep`

use std::process::ExitCode;

use clap::Args;

#[derive(Debug, Args)]
pub struct SweepArgs {}

pub fn run(_args: SweepArgs) -> anyhow::Result<ExitCode> {
    anyhow::bail!("`anyd regions sweep` is not built yet")
}
