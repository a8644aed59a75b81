//! `anyd pseudolabel eval`: pseudo-labels of a run directory against held-back truth.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;

/// ADE/FDE (metres) of the kept labels against ground truth, overall and per city, and the
/// risk–coverage table over kept and rejected labels.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Ground truth (truth.jsonl format: id, city, waypoints per command).
    #[arg(long, value_name = "TRUTH.jsonl")]
    pub labels: PathBuf,
    /// The --out directory of `anyd pseudolabel run` or `merge`.
    #[arg(value_name = "OUT")]
    pub out: PathBuf,
    /// Print JSON instead of text.
    #[arg(long)]
    pub json: bool,
    /// Where to draw the risk–coverage figure (PNG) [default: OUT/eval_risk_coverage.png].
    #[arg(long, value_name = "FILE")]
    pub plot: Option<PathBuf>,
}

pub fn run(args: EvalArgs) -> anyhow::Result<ExitCode> {
    let report = anyd_pseudolabel::evaluate(&args.out, &args.labels).with_context(|| {
        format!(
            "evaluating {} against {}",
            args.out.display(),
            args.labels.display()
        )
    })?;
    let plot = args
        .plot
        .clone()
        .unwrap_or_else(|| args.out.join("eval_risk_coverage.png"));
    // The run's single threshold, if it had one, marks its kept labels on the figure.
    let threshold = std::fs::read(args.out.join("summary.json"))
        .ok()
        .and_then(|b| serde_json::from_slice::<anyd_pseudolabel::Summary>(&b).ok())
        .and_then(|s| s.threshold);
    let png = report.risk_coverage_png(threshold)?;
    anyd_io::write_atomic(&plot, &png)
        .with_context(|| format!("writing the risk–coverage figure {}", plot.display()))?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(ExitCode::SUCCESS);
    }
    println!("risk–coverage figure: {}", plot.display());
    let m = &report.overall;
    println!(
        "kept labels: {}  ADE {:.4} m  FDE {:.4} m",
        m.labels, m.ade, m.fde
    );
    println!(
        "all labels:  {}  ADE {:.4} m  FDE {:.4} m",
        report.all_labels.labels, report.all_labels.ade, report.all_labels.fde
    );
    for (city, m) in &report.per_city {
        println!(
            "  {city:<6} {:>7}  ADE {:.4} m  FDE {:.4} m",
            m.labels, m.ade, m.fde
        );
    }
    if report.without_truth > 0 {
        println!(
            "{} labels have no truth and were not scored",
            report.without_truth
        );
    }
    for (title, c) in [
        ("commanded branch, kept and rejected", &report.commanded),
        ("commanded branch, kept", &report.commanded_kept),
    ] {
        let Some(c) = c else { continue };
        println!(
            "{title}: {} frames, balanced ADE {:.4} m FDE {:.4} m (plain mean ADE {:.4} m)",
            c.frames, c.ade, c.fde, c.ade_mean
        );
        for row in &c.risk_coverage {
            println!(
                "  keep {:>5.1}%  {:>7} frames  ADE {:.4} m  max variance {:.6} m²",
                row.coverage * 100.0,
                row.frames,
                row.ade,
                row.max_variance
            );
        }
    }
    println!("risk–coverage (all labels, every command):");
    print!(
        "{}",
        anyd_pseudolabel::format_risk_coverage(&report.risk_coverage)
    );
    Ok(ExitCode::SUCCESS)
}
