//! Error metrics of predicted paths: ADE/FDE, and the risk–coverage table of scored labels (how
//! the error grows as a looser score threshold keeps more of them). The filter's `--calibrate` and
//! `anyd pseudolabel eval` both use them.

use serde::{Deserialize, Serialize};

use crate::convention::WAYPOINTS;

/// Waypoints of one path: `[x, y]` metres at 0.5, 1.0, …, 2.5 s.
pub type Path5 = [[f32; 2]; WAYPOINTS];

/// Average and final displacement error (metres) of a predicted path.
///
/// ```
/// let pred = [[0.0, 1.0], [0.0, 2.0], [0.0, 3.0], [0.0, 4.0], [0.0, 5.0]];
/// let truth = [[0.0, 1.0], [0.0, 2.0], [0.0, 3.0], [0.0, 4.0], [3.0, 9.0]];
/// let (ade, fde) = anyd_pseudolabel::ade_fde(&pred, &truth);
/// assert_eq!(fde, 5.0);
/// assert_eq!(ade, 1.0);
/// ```
pub fn ade_fde(pred: &Path5, truth: &Path5) -> (f64, f64) {
    let d: Vec<f64> = pred
        .iter()
        .zip(truth)
        .map(|(p, t)| {
            ((p[0] as f64 - t[0] as f64).powi(2) + (p[1] as f64 - t[1] as f64).powi(2)).sqrt()
        })
        .collect();
    (d.iter().sum::<f64>() / WAYPOINTS as f64, d[WAYPOINTS - 1])
}

/// Error of a set of labels.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct ErrorMetrics {
    /// Labels scored (frame, command pairs with truth).
    pub labels: usize,
    pub ade: f64,
    pub fde: f64,
}

/// One row of the risk–coverage table: keeping labels with score ≤ `threshold`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RiskRow {
    pub threshold: f32,
    /// Fraction of the scored labels kept.
    pub coverage: f64,
    pub kept: usize,
    pub ade: f64,
    pub fde: f64,
}

/// A scored label: `(score, ade, fde)`.
pub type Scored = (f32, f64, f64);

/// Sorts by score and returns the cumulative error after each label (ties are kept together: a
/// threshold keeps every label with that score).
fn cumulative(points: &mut [Scored]) -> Vec<RiskRow> {
    points.sort_by(|a, b| a.0.total_cmp(&b.0));
    let n = points.len();
    let (mut sa, mut sf) = (0f64, 0f64);
    let mut rows = Vec::new();
    for (i, p) in points.iter().enumerate() {
        sa += p.1;
        sf += p.2;
        if i + 1 < n && points[i + 1].0 == p.0 {
            continue;
        }
        let k = i + 1;
        rows.push(RiskRow {
            threshold: p.0,
            coverage: k as f64 / n as f64,
            kept: k,
            ade: sa / k as f64,
            fde: sf / k as f64,
        });
    }
    rows
}

/// The risk–coverage table at coverages 10 %, 20 %, …, 100 % (the first threshold reaching each).
///
/// ```
/// use anyd_pseudolabel::risk_coverage;
/// let mut pts: Vec<(f32, f64, f64)> = (1..=10).map(|i| (i as f32, i as f64, 2.0 * i as f64)).collect();
/// let table = risk_coverage(&mut pts);
/// assert_eq!(table.len(), 10);
/// assert_eq!(table[0].kept, 1);
/// assert_eq!(table[9].ade, 5.5); // all ten kept: mean of 1..=10
/// ```
pub fn risk_coverage(points: &mut [Scored]) -> Vec<RiskRow> {
    let rows = cumulative(points);
    let mut out = Vec::new();
    for decile in 1..=10 {
        let want = decile as f64 / 10.0;
        if let Some(r) = rows.iter().find(|r| r.coverage + 1e-12 >= want) {
            if out.last() != Some(r) {
                out.push(*r);
            }
        }
    }
    out
}

/// The largest threshold whose kept labels have mean ADE ≤ `target` (None if no threshold does).
pub(crate) fn calibrate(points: &mut [Scored], target: f64) -> Option<RiskRow> {
    cumulative(points)
        .into_iter()
        .filter(|r| r.ade <= target)
        .max_by(|a, b| a.threshold.total_cmp(&b.threshold))
}

/// A risk–coverage table as aligned text.
pub fn format_risk_coverage(rows: &[RiskRow]) -> String {
    let mut s = format!(
        "{:>12} {:>9} {:>8} {:>9} {:>9}\n",
        "threshold", "coverage", "kept", "ADE (m)", "FDE (m)"
    );
    for r in rows {
        s.push_str(&format!(
            "{:>12.6} {:>8.1}% {:>8} {:>9.4} {:>9.4}\n",
            r.threshold,
            r.coverage * 100.0,
            r.kept,
            r.ade,
            r.fde
        ));
    }
    s
}
