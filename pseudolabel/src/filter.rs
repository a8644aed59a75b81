//! Which pseudo-labels to keep: an absolute variance threshold, the lowest-variance fraction
//! (globally or per city), or a threshold calibrated on labelled frames to a target ADE. The
//! default is the threshold calibrated into the ensemble itself ([`Calibration`], the
//! `[calibration]` table of `ensemble.toml`), an absolute threshold that does not move with
//! whatever frames a run is given.
//!
//! Filtering runs at finalisation over the scores stored with every chunk record, so a fraction
//! can see all scores, and re-running with another filter only redoes this step.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::metrics::{self, RiskRow, Scored};

/// The filter of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Filter {
    /// The ensemble's calibrated threshold ([`Calibration::max_variance`]); an ensemble without
    /// one keeps the lowest-variance half ([`Filter::default`]). [`Filter::resolve`] turns it into
    /// one of the others before anything is decided.
    Calibrated,
    /// Keep labels with score ≤ this variance (m²).
    MaxVariance(f32),
    /// Keep the lowest-score `fraction` of labels, over all labels or within each city.
    Keep { fraction: f64, per_city: bool },
    /// Keep labels with score ≤ the largest threshold whose labelled frames have ADE ≤ `target_ade`.
    Calibrate { labelled: PathBuf, target_ade: f64 },
}

impl Default for Filter {
    /// The filter of an ensemble without a calibration, and of `merge`: the lowest-variance half.
    fn default() -> Self {
        Filter::Keep {
            fraction: 0.5,
            per_city: false,
        }
    }
}

impl Filter {
    /// [`Filter::Calibrated`] becomes `MaxVariance` of the calibration, or the default fraction
    /// without one; every other filter is itself.
    ///
    /// ```
    /// use anyd_pseudolabel::{Calibration, Filter};
    /// let c = Calibration { max_variance: 0.02, target_ade: 0.3, score_p50: 0.01, score_p90: 0.05, ..Default::default() };
    /// assert_eq!(Filter::Calibrated.resolve(Some(&c)), Filter::MaxVariance(0.02));
    /// assert_eq!(Filter::Calibrated.resolve(None), Filter::default());
    /// assert_eq!(Filter::MaxVariance(1.0).resolve(Some(&c)), Filter::MaxVariance(1.0));
    /// ```
    pub fn resolve(&self, calibration: Option<&Calibration>) -> Filter {
        match (self, calibration) {
            (Filter::Calibrated, Some(c)) => Filter::MaxVariance(c.max_variance),
            (Filter::Calibrated, None) => Filter::default(),
            (f, _) => f.clone(),
        }
    }

    /// Every parameter in its range, or what is wrong, in the words of the flag it comes from
    /// (`run` checks it before any frame is read, `merge` before any shard is).
    ///
    /// ```
    /// use anyd_pseudolabel::Filter;
    /// assert!(Filter::MaxVariance(0.1).validate().is_ok());
    /// let err = Filter::Keep { fraction: 1.5, per_city: false }.validate().unwrap_err();
    /// assert_eq!(err.to_string(), "invalid --keep 1.5: must be a fraction between 0 and 1");
    /// ```
    pub fn validate(&self) -> Result<(), FilterError> {
        match self {
            Filter::MaxVariance(v) if !(v.is_finite() && *v >= 0.0) => Err(FilterError(format!(
                "invalid --max-variance {v}: must be a variance in m², >= 0"
            ))),
            Filter::Keep { fraction, .. } if !(0.0..=1.0).contains(fraction) => Err(FilterError(
                format!("invalid --keep {fraction}: must be a fraction between 0 and 1"),
            )),
            Filter::Calibrate { target_ade, .. }
                if !(target_ade.is_finite() && *target_ade > 0.0) =>
            {
                Err(FilterError(format!(
                    "invalid --target-ade {target_ade}: must be a distance in metres, > 0"
                )))
            }
            _ => Ok(()),
        }
    }
}

/// A run whose median score is more than this many times the calibration frames' median is
/// warned that its frames are unlike them. Measured (`training/README.md`, semi-supervised loop):
/// the benchmark's unlabelled pool is at 1.2×, frames of the other benchmark variant (another
/// look, the same rules) at 2.8×, where the kept labels' ADE was 2.4× the calibrated target.
pub const OUT_OF_DISTRIBUTION_FACTOR: f64 = 2.0;

/// The default filter of an ensemble, chosen on labelled frames when the models were exported
/// (`python -m anyd_train.export --calibration`): the `[calibration]` table of `ensemble.toml`.
///
/// `max_variance` is the largest score threshold whose kept labels among those frames have ADE
/// at most `target_ade`. The score quantiles of those frames tell how far a run's frames are from
/// them: a run whose median score is more than [`OUT_OF_DISTRIBUTION_FACTOR`] × `score_p50` gets a
/// warning ([`Calibration::warning`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct Calibration {
    /// Keep labels with score ≤ this (m²).
    pub max_variance: f32,
    /// The ADE (m) the kept calibration labels stay within.
    pub target_ade: f64,
    /// Median and 90th percentile of the calibration labels' scores (m²).
    pub score_p50: f64,
    pub score_p90: f64,
    /// What the threshold was chosen on (e.g. "validation split of …, without GPS").
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub source: String,
    /// Calibration labels, and the fraction of them the threshold keeps, with their ADE (m).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub labels: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kept_fraction: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kept_ade: Option<f64>,
}

impl Calibration {
    /// Every number in its range, or what is wrong (the caller names the file).
    ///
    /// ```
    /// use anyd_pseudolabel::Calibration;
    /// let ok = Calibration { max_variance: 0.02, target_ade: 0.3, score_p50: 0.01, score_p90: 0.05, ..Default::default() };
    /// assert!(ok.validate().is_ok());
    /// assert!(Calibration { target_ade: -1.0, ..ok.clone() }.validate().unwrap_err().contains("target_ade"));
    /// assert!(Calibration { score_p90: 0.001, ..ok }.validate().unwrap_err().contains("score_p90"));
    /// ```
    pub fn validate(&self) -> Result<(), String> {
        let finite_non_negative = |v: f64| v.is_finite() && v >= 0.0;
        if !finite_non_negative(self.max_variance as f64) {
            return Err(format!(
                "max_variance {} must be a variance in m², >= 0",
                self.max_variance
            ));
        }
        if !(self.target_ade.is_finite() && self.target_ade > 0.0) {
            return Err(format!(
                "target_ade {} must be a distance in metres, > 0",
                self.target_ade
            ));
        }
        if !finite_non_negative(self.score_p50) || !finite_non_negative(self.score_p90) {
            return Err(format!(
                "score_p50 {} and score_p90 {} must be variances in m², >= 0",
                self.score_p50, self.score_p90
            ));
        }
        if self.score_p90 < self.score_p50 {
            return Err(format!(
                "score_p90 {} is below score_p50 {}",
                self.score_p90, self.score_p50
            ));
        }
        if let Some(f) = self.kept_fraction {
            if !(0.0..=1.0).contains(&f) {
                return Err(format!("kept_fraction {f} must be a fraction in [0, 1]"));
            }
        }
        Ok(())
    }

    /// A warning when a run's median score is more than [`OUT_OF_DISTRIBUTION_FACTOR`] times the
    /// calibration frames' median: its frames are then probably unlike the ones the models were
    /// trained and calibrated on, and the threshold's ADE promise does not carry over.
    ///
    /// ```
    /// use anyd_pseudolabel::Calibration;
    /// let c = Calibration { max_variance: 0.02, target_ade: 0.3, score_p50: 0.01, score_p90: 0.05, ..Default::default() };
    /// assert!(c.warning(0.015).is_none());
    /// assert!(c.warning(0.1).unwrap().contains("10.0× the median"));
    /// ```
    pub fn warning(&self, run_median: f64) -> Option<String> {
        if run_median.is_nan() || run_median <= OUT_OF_DISTRIBUTION_FACTOR * self.score_p50 {
            return None;
        }
        let ratio = if self.score_p50 > 0.0 {
            format!("{:.1}×", run_median / self.score_p50)
        } else {
            "above".to_string()
        };
        Some(format!(
            "the median score {run_median:.6} m² is {ratio} the median {:.6} m² of the frames the \
             ensemble was calibrated on{} (more than {OUT_OF_DISTRIBUTION_FACTOR}× is flagged): these \
             frames are probably unlike the training data, and the kept labels may be far worse than \
             the calibrated {:.3} m ADE",
            self.score_p50,
            if self.source.is_empty() {
                String::new()
            } else {
                format!(" ({})", self.source)
            },
            self.target_ade
        ))
    }
}

/// What the filter decided.
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    /// One flag per label, in record order.
    pub keep: Vec<bool>,
    /// The score threshold applied (for `--keep`: the largest kept score; per city: one per city).
    pub threshold: Option<f32>,
    pub city_thresholds: Vec<(String, Option<f32>)>,
    /// The risk–coverage table of the calibration labels and the chosen row (`--calibrate`).
    pub calibration: Option<(Vec<RiskRow>, Option<RiskRow>)>,
}

/// Errors deciding (calibration without usable labelled frames).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct FilterError(pub String);

/// Decides over `(score, city index)` per label; `calibration` holds the scored labels with truth.
///
/// ```
/// use anyd_pseudolabel::{decide, Filter};
/// let labels = [(0.3, 0), (0.1, 0), (0.2, 1), (0.9, 1)];
/// let d = decide(&Filter::Keep { fraction: 0.5, per_city: false }, &labels, &["A".into(), "B".into()], None).unwrap();
/// assert_eq!(d.keep, [false, true, true, false]);
/// let d = decide(&Filter::Keep { fraction: 0.5, per_city: true }, &labels, &["A".into(), "B".into()], None).unwrap();
/// assert_eq!(d.keep, [false, true, true, false]);
/// let d = decide(&Filter::MaxVariance(0.25), &labels, &["A".into(), "B".into()], None).unwrap();
/// assert_eq!(d.keep, [false, true, true, false]);
/// ```
pub fn decide(
    filter: &Filter,
    labels: &[(f32, u32)],
    cities: &[String],
    calibration: Option<&mut [Scored]>,
) -> Result<Decision, FilterError> {
    filter.validate()?;
    let by_threshold = |t: f32| labels.iter().map(|(s, _)| *s <= t).collect::<Vec<bool>>();
    match filter {
        Filter::Calibrated => Err(FilterError(
            "the calibrated filter must be resolved against the ensemble first (Filter::resolve)"
                .into(),
        )),
        Filter::MaxVariance(t) => Ok(Decision {
            keep: by_threshold(*t),
            threshold: Some(*t),
            city_thresholds: vec![],
            calibration: None,
        }),
        Filter::Keep { fraction, per_city } => {
            let mut keep = vec![false; labels.len()];
            let mut pick = |members: &mut Vec<usize>| -> Option<f32> {
                // Stable order by (score, record order): ties are broken the same way on every run.
                members.sort_by(|&a, &b| labels[a].0.total_cmp(&labels[b].0).then(a.cmp(&b)));
                let k = (fraction * members.len() as f64).round() as usize;
                for &i in &members[..k] {
                    keep[i] = true;
                }
                k.checked_sub(1).map(|last| labels[members[last]].0)
            };
            if *per_city {
                let mut city_thresholds = Vec::new();
                for (c, name) in cities.iter().enumerate() {
                    let mut members: Vec<usize> = (0..labels.len())
                        .filter(|&i| labels[i].1 as usize == c)
                        .collect();
                    city_thresholds.push((name.clone(), pick(&mut members)));
                }
                Ok(Decision {
                    keep,
                    threshold: None,
                    city_thresholds,
                    calibration: None,
                })
            } else {
                let mut members: Vec<usize> = (0..labels.len()).collect();
                let threshold = pick(&mut members);
                Ok(Decision {
                    keep,
                    threshold,
                    city_thresholds: vec![],
                    calibration: None,
                })
            }
        }
        Filter::Calibrate {
            labelled,
            target_ade,
        } => {
            let points = calibration.filter(|p| !p.is_empty()).ok_or_else(|| {
                FilterError(format!(
                    "--calibrate {}: none of its frames are among the labelled frames of this run; \
                     list them in the manifest too so their predictions can be compared",
                    labelled.display()
                ))
            })?;
            let chosen = metrics::calibrate(points, *target_ade);
            let table = metrics::risk_coverage(points);
            // No threshold reaches the target: keep nothing rather than silently keep bad labels.
            let threshold = chosen.map(|r| r.threshold);
            let keep = match threshold {
                Some(t) => by_threshold(t),
                None => vec![false; labels.len()],
            };
            Ok(Decision {
                keep,
                threshold,
                city_thresholds: vec![],
                calibration: Some((table, chosen)),
            })
        }
    }
}
