//! `anyd regions lookup`

use std::process::ExitCode;

use clap::Args;

#[derive(Debug, Args)]
pub struct LookupArgs {}

pub fn run(_args: LookupArgs) -> anyhow::Result<ExitCode> {
    anyhow::bail!("`anyd regions lookup` is not built yet")
}
