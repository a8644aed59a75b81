//! `anyd pseudolabel merge`: join the shard outputs of one job.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;

use super::filter_args::{self, FilterArgs};

/// Join the shard directories of one job (`run --shard I/N`) into one output, after checking they
/// are the same job, every shard is present once and finished, and no frame is missing or
/// duplicated. Without a filter flag it applies the filter the shards ran with (they must agree),
/// so the merged labels are those of one unsharded run; a filter flag replaces it. Either way the
/// filter applies over all shards (a --keep fraction is global, not per shard).
#[derive(Debug, Args)]
pub struct MergeArgs {
    /// Output directory for the merged labels.jsonl + labels.parquet, rejected.jsonl + rejected.parquet,
    /// failed.jsonl, summary.json and histogram.png.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// The shards' --out directories.
    #[arg(value_name = "SHARD_DIR", required = true)]
    pub shards: Vec<PathBuf>,
    #[command(flatten)]
    pub filter: FilterArgs,
}

pub fn run(args: MergeArgs) -> anyhow::Result<ExitCode> {
    let filter = args.filter.filter()?;
    let summary = anyd_pseudolabel::merge(&args.shards, &args.out, &filter).with_context(|| {
        format!(
            "merging {} shards into {}",
            args.shards.len(),
            args.out.display()
        )
    })?;
    filter_args::report(&summary);
    filter_args::warn(&summary);
    Ok(if summary.failed > 0 {
        ExitCode::from(super::EXIT_PARTIAL)
    } else {
        ExitCode::SUCCESS
    })
}
