//! `anyd regions …`

use std::process::ExitCode;

use clap::Subcommand;

#[derive(Debug, Subcommand)]
pub enum RegionsCommand {}

pub fn run(cmd: RegionsCommand) -> anyhow::Result<ExitCode> {
    match cmd {}
}
