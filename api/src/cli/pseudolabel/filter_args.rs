//! The filter flags shared by `run` and `merge`.

use std::path::PathBuf;

use anyd_io::flags::{number, MAX_VARIANCE_M2};
use anyd_pseudolabel::{format_risk_coverage, Filter, Summary};
use clap::{Args, ValueEnum};

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum KeepScope {
    /// One fraction over all labels.
    Global,
    /// The fraction within each city (every city contributes labels).
    City,
}

#[derive(Debug, Args)]
pub struct FilterArgs {
    /// Keep labels whose score (mean per-waypoint variance across the models, m²) is at most V
    /// [range: 0 to 1000000].
    #[arg(long, value_name = "V", conflicts_with_all = ["keep", "calibrate"],
          value_parser = number::<f32>(0.0, MAX_VARIANCE_M2))]
    pub max_variance: Option<f32>,
    /// Keep the lowest-variance fraction of labels (0..1). Without a filter flag, `run` keeps the
    /// labels under the threshold calibrated into the ensemble (the [calibration] table of its
    /// ensemble.toml, written by `python -m anyd_train.export --calibration`), and an ensemble
    /// without one the lowest-variance half (--keep 0.5); `merge` applies the filter its shards ran
    /// with, over all of them [range: 0 to 1].
    #[arg(long, value_name = "FRACTION", conflicts_with = "calibrate", value_parser = number::<f64>(0.0, 1.0))]
    pub keep: Option<f64>,
    /// With --keep: the fraction applies over all labels or within each city.
    #[arg(
        long,
        value_enum,
        value_name = "SCOPE",
        default_value = "global",
        requires = "keep"
    )]
    pub per: KeepScope,
    /// Truth file (truth.jsonl format) of frames that are also in the inputs: pick the largest
    /// variance threshold whose kept labels among them have ADE <= --target-ade; prints the
    /// risk–coverage table.
    #[arg(long, value_name = "LABELLED.jsonl", requires = "target_ade")]
    pub calibrate: Option<PathBuf>,
    /// Target ADE in metres for --calibrate [range: 0.001 to 1000].
    #[arg(long, value_name = "M", requires = "calibrate", value_parser = number::<f64>(0.001, 1000.0))]
    pub target_ade: Option<f64>,
}

impl FilterArgs {
    /// The filter the flags name, checked ([`Filter::validate`]).
    pub fn filter(&self) -> anyhow::Result<Filter> {
        let filter = match (
            self.max_variance,
            self.keep,
            &self.calibrate,
            self.target_ade,
        ) {
            (Some(v), _, _, _) => Filter::MaxVariance(v),
            (_, Some(f), _, _) => Filter::Keep {
                fraction: f,
                per_city: self.per == KeepScope::City,
            },
            (_, _, Some(path), Some(a)) => Filter::Calibrate {
                labelled: path.clone(),
                target_ade: a,
            },
            _ => Filter::Calibrated,
        };
        filter.validate()?;
        Ok(filter)
    }
}

/// Prints what the filter did (stderr: stdout stays for machine-readable output).
pub fn report(summary: &Summary) {
    if let Some(cal) = &summary.calibration {
        eprintln!("risk–coverage on {} calibration labels:", cal.labels);
        eprint!("{}", format_risk_coverage(&cal.risk_coverage));
        match summary.threshold {
            Some(t) => eprintln!("calibrated threshold: {t} m²"),
            None => eprintln!("no threshold reaches the target ADE: nothing kept"),
        }
    }
    eprintln!(
        "{} frames, {} labels: {} kept, {} rejected, {} failed (threshold {})",
        summary.frames,
        summary.labels,
        summary.kept,
        summary.rejected,
        summary.failed,
        summary
            .threshold
            .map(|t| format!("{t} m²"))
            .unwrap_or_else(|| "per city".into())
    );
    if let (Filter::MaxVariance(_), Some(c)) = (&summary.filter, &summary.ensemble_calibration) {
        if summary.threshold == Some(c.max_variance) {
            eprintln!(
                "filter: the ensemble's calibrated default (kept labels' ADE <= {} m on {})",
                c.target_ade,
                if c.source.is_empty() {
                    "its calibration frames"
                } else {
                    &c.source
                }
            );
        }
    }
}

/// Prints the summary's warnings; the CLI calls it last, so they are the run's last lines.
pub fn warn(summary: &Summary) {
    for w in &summary.warnings {
        eprintln!("warning: {w}");
    }
}
