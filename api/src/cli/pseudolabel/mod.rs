//! `anyd pseudolabel …`: one module per subcommand, each with its clap `Args` and a `run`.
//!
//! Exit codes: 0 ok, 3 partial (some frames or videos failed: see failed.jsonl), 2 error.

use std::process::ExitCode;

use clap::Subcommand;

mod eval;
mod filter_args;
mod merge;
mod run;

/// Exit code of a run where some frames failed but the rest were labelled.
pub const EXIT_PARTIAL: u8 = 3;

#[derive(Debug, Subcommand)]
pub enum PseudolabelCommand {
    /// Label frames and videos with the ensemble, filter by variance, write JSONL + summary (resumable, shardable).
    Run(Box<run::RunArgs>),
    /// ADE/FDE of pseudo-labels against held-back ground truth, overall, per city, and the risk–coverage table.
    Eval(eval::EvalArgs),
    /// Join the outputs of the shards of one job, checking that no frame is missing or duplicated.
    Merge(merge::MergeArgs),
}

pub fn run(cmd: PseudolabelCommand) -> anyhow::Result<ExitCode> {
    match cmd {
        PseudolabelCommand::Run(a) => run::run(*a),
        PseudolabelCommand::Eval(a) => eval::run(a),
        PseudolabelCommand::Merge(a) => merge::run(a),
    }
}
