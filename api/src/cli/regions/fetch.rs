//! `anyd regions fetch`

use std::process::ExitCode;

use clap::Args;

#[derive(Debug, Args)]
pub struct FetchArgs {}

pub fn run(_args: FetchArgs) -> anyhow::Result<ExitCode> {
    anyhow::bail!("`anyd regions fetch` is not built yet")
}
