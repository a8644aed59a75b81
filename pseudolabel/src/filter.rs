//! Which pseudo-labels to keep: an absolute variance threshold, the lowest-variance fraction
//! (globally or per city), or a threshold calibrated on labelled frames to a target ADE.
//!
//! Filtering runs at finalisation over the scores stored with every chunk record, so a fraction
//! can see all scores, and re-running with another filter only redoes this step.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use crate::eval::{self, RiskRow, Scored};

/// The filter of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Filter {
    /// Keep labels with score ≤ this variance (m²).
    MaxVariance(f32),
    /// Keep the lowest-score `fraction` of labels, over all labels or within each city.
    Keep { fraction: f64, per_city: bool },
    /// Keep labels with score ≤ the largest threshold whose labelled frames have ADE ≤ `target_ade`.
    Calibrate { labelled: PathBuf, target_ade: f64 },
}

impl Default for Filter {
    fn default() -> Self {
        Filter::Keep {
            fraction: 0.5,
            per_city: false,
        }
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
/// use anyd_pseudolabel::filter::{decide, Filter};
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
    let by_threshold = |t: f32| labels.iter().map(|(s, _)| *s <= t).collect::<Vec<bool>>();
    match filter {
        Filter::MaxVariance(t) => {
            if !(t.is_finite() && *t >= 0.0) {
                return Err(FilterError(format!(
                    "--max-variance {t} must be a non-negative number (m²)"
                )));
            }
            Ok(Decision {
                keep: by_threshold(*t),
                threshold: Some(*t),
                city_thresholds: vec![],
                calibration: None,
            })
        }
        Filter::Keep { fraction, per_city } => {
            if !(0.0..=1.0).contains(fraction) {
                return Err(FilterError(format!(
                    "--keep {fraction} must be a fraction in [0, 1]"
                )));
            }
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
            let chosen = eval::calibrate(points, *target_ade);
            let table = eval::risk_coverage(points);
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
