//! `anyd pseudolabel …`

use std::process::ExitCode;

use clap::Subcommand;

#[derive(Debug, Subcommand)]
pub enum PseudolabelCommand {}

pub fn run(cmd: PseudolabelCommand) -> anyhow::Result<ExitCode> {
    match cmd {}
}
