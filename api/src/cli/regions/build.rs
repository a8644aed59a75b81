//! `anyd regions build`

use std::process::ExitCode;

use clap::Args;

#[derive(Debug, Args)]
pub struct BuildArgs {}

pub fn run(_args: BuildArgs) -> anyhow::Result<ExitCode> {
    anyhow::bail!("`anyd regions build` is not built yet")
}
