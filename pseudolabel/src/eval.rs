//! Scoring pseudo-labels against held-back ground truth: ADE/FDE overall, per city and on the
//! commanded branch, and the risk–coverage table over kept and rejected labels.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::convention::{COMMANDS, WAYPOINTS};
use crate::metrics::{ade_fde, risk_coverage, ErrorMetrics, Path5, RiskRow, Scored};
use crate::schema::LabelRecord;
use crate::write::{read_jsonl, WriteError};

/// Ground truth for one frame: a path per command (left, forward, right).
#[derive(Debug, Clone, PartialEq)]
pub struct TruthEntry {
    pub city: Option<String>,
    /// The command the frame was driven with (index into left, forward, right), when given.
    pub command: Option<usize>,
    pub paths: [Path5; 3],
}

#[derive(Deserialize)]
struct TruthLine {
    id: String,
    city: Option<String>,
    command: Option<String>,
    waypoints: HashMap<String, Vec<[f32; 2]>>,
}

/// Reads a truth file (`{"id", "city", "waypoints": {"left": [[x,y]×5], "forward": …, "right": …}}`).
pub fn load_truth(path: &Path) -> Result<HashMap<String, TruthEntry>, WriteError> {
    let mut out = HashMap::new();
    let mut line = 0usize;
    read_jsonl::<TruthLine>(path, |t| {
        line += 1;
        let mut paths = [[[0f32; 2]; WAYPOINTS]; 3];
        for (c, name) in COMMANDS.iter().enumerate() {
            let wp = t.waypoints.get(*name).ok_or_else(|| WriteError::Parse {
                path: path.to_path_buf(),
                line,
                problem: format!("frame {}: no `{name}` waypoints", t.id),
            })?;
            if wp.len() != WAYPOINTS {
                return Err(WriteError::Parse {
                    path: path.to_path_buf(),
                    line,
                    problem: format!(
                        "frame {}: `{name}` has {} waypoints, expected {WAYPOINTS}",
                        t.id,
                        wp.len()
                    ),
                });
            }
            paths[c].copy_from_slice(wp);
        }
        let command = match &t.command {
            None => None,
            Some(c) => {
                Some(
                    COMMANDS
                        .iter()
                        .position(|x| x == c)
                        .ok_or_else(|| WriteError::Parse {
                            path: path.to_path_buf(),
                            line,
                            problem: format!(
                                "frame {}: command {c:?} is not one of {COMMANDS:?}",
                                t.id
                            ),
                        })?,
                )
            }
        };
        let entry = TruthEntry {
            city: t.city,
            command,
            paths,
        };
        if out.insert(t.id.clone(), entry).is_some() {
            return Err(WriteError::Parse {
                path: path.to_path_buf(),
                line,
                problem: format!("frame {} appears twice", t.id),
            });
        }
        Ok(())
    })?;
    Ok(out)
}

/// `anyd pseudolabel eval`: kept labels against truth, overall and per city, and the risk–coverage
/// table over kept and rejected labels together.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    pub labels: PathBuf,
    pub truth: PathBuf,
    /// Kept labels (frame, command) scored against truth.
    pub overall: ErrorMetrics,
    pub per_city: BTreeMap<String, ErrorMetrics>,
    /// Over every label with truth, kept or rejected.
    pub all_labels: ErrorMetrics,
    pub risk_coverage: Vec<RiskRow>,
    /// Labels whose frame is not in the truth file.
    pub without_truth: usize,
    /// On each frame's commanded branch (the truth's `command`), over kept and rejected labels:
    /// the training code's evaluation (`anyd_train.metrics`), balanced over cities.
    pub commanded: Option<Commanded>,
    /// The same over kept labels only.
    pub commanded_kept: Option<Commanded>,
}

impl EvalReport {
    /// The risk–coverage figure of this evaluation (PNG): the ADE of the labels kept at each
    /// threshold against the fraction kept, with the run's own kept labels marked (at
    /// `threshold`, the run's `summary.json` threshold, when it had a single one).
    pub fn risk_coverage_png(&self, threshold: Option<f32>) -> Result<Vec<u8>, WriteError> {
        let run = RiskRow {
            threshold: threshold.unwrap_or(f32::NAN),
            coverage: self.overall.labels as f64 / self.all_labels.labels.max(1) as f64,
            kept: self.overall.labels,
            ade: self.overall.ade,
            fde: self.overall.fde,
        };
        let title = format!(
            "Risk–coverage of {} labels against {}",
            self.all_labels.labels,
            self.truth.file_name().map_or_else(
                || self.truth.display().to_string(),
                |f| f.to_string_lossy().into_owned()
            )
        );
        crate::write::risk_coverage_png(&self.risk_coverage, Some(&run), None, &title)
    }
}

/// ADE/FDE on the commanded branch, as `anyd_train.metrics.summary_commanded` and
/// `risk_coverage` compute them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Commanded {
    pub frames: usize,
    /// Mean of the per-city means (large cities do not dominate).
    pub ade: f64,
    pub fde: f64,
    /// Plain mean over frames.
    pub ade_mean: f64,
    pub cities: BTreeMap<String, ErrorMetrics>,
    /// Keeping the lowest-variance 10 %, 25 %, 50 %, 75 %, 100 % of frames.
    pub risk_coverage: Vec<CoverageRow>,
}

/// One row of the commanded-branch risk–coverage table.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CoverageRow {
    pub coverage: f64,
    pub frames: usize,
    pub ade: f64,
    pub max_variance: f32,
}

/// Coverages of the training code's risk–coverage table.
pub const COVERAGES: [f64; 5] = [0.10, 0.25, 0.50, 0.75, 1.00];

/// `(seq, city, score, ade, fde)` of one frame's commanded label.
type CommandedLabel = (usize, String, f32, f64, f64);

fn commanded(mut labels: Vec<CommandedLabel>) -> Option<Commanded> {
    if labels.is_empty() {
        return None;
    }
    let mut by_city: BTreeMap<String, (usize, f64, f64)> = BTreeMap::new();
    for (_, city, _, a, f) in &labels {
        let e = by_city.entry(city.clone()).or_default();
        e.0 += 1;
        e.1 += a;
        e.2 += f;
    }
    let cities: BTreeMap<String, ErrorMetrics> = by_city
        .into_iter()
        .map(|(c, (n, a, f))| {
            (
                c,
                ErrorMetrics {
                    labels: n,
                    ade: a / n as f64,
                    fde: f / n as f64,
                },
            )
        })
        .collect();
    let balanced =
        |g: fn(&ErrorMetrics) -> f64| cities.values().map(g).sum::<f64>() / cities.len() as f64;
    let n = labels.len();
    // Lowest variance first, ties by work order (numpy's stable argsort over the split order).
    labels.sort_by(|a, b| a.2.total_cmp(&b.2).then(a.0.cmp(&b.0)));
    let risk_coverage = COVERAGES
        .iter()
        .map(|&c| {
            // Python's round() rounds half to even.
            let k = ((c * n as f64).round_ties_even() as usize).clamp(1, n);
            let ade = labels[..k].iter().map(|l| l.3).sum::<f64>() / k as f64;
            CoverageRow {
                coverage: c,
                frames: k,
                ade,
                max_variance: labels[k - 1].2,
            }
        })
        .collect();
    Some(Commanded {
        frames: n,
        ade: balanced(|m| m.ade),
        fde: balanced(|m| m.fde),
        ade_mean: labels.iter().map(|l| l.3).sum::<f64>() / n as f64,
        cities,
        risk_coverage,
    })
}

/// Evaluates a run directory (its `labels.jsonl` and `rejected.jsonl`) against a truth file.
pub fn evaluate(out_dir: &Path, truth_path: &Path) -> Result<EvalReport, WriteError> {
    let truth = load_truth(truth_path)?;
    let labels = out_dir.join("labels.jsonl");
    if !labels.is_file() {
        return Err(WriteError::Invalid(format!(
            "{} has no labels.jsonl: is it the --out of a finished `anyd pseudolabel run`?",
            out_dir.display()
        )));
    }
    // Kept labels are summed per city as they stream by (no per-label copy of the city name).
    let mut kept: BTreeMap<String, (usize, f64, f64)> = BTreeMap::new();
    let mut kept_all = (0usize, 0f64, 0f64);
    let mut points: Vec<Scored> = Vec::new();
    let mut without_truth = 0usize;
    let mut cmd_all: Vec<CommandedLabel> = Vec::new();
    let mut cmd_kept: Vec<CommandedLabel> = Vec::new();
    let mut score = |r: LabelRecord, is_kept: bool| {
        let c = COMMANDS.iter().position(|c| *c == r.command);
        match (truth.get(&r.id), c) {
            (Some(t), Some(c)) => {
                let (a, f) = ade_fde(&r.waypoints, &t.paths[c]);
                points.push((r.score, a, f));
                if t.command == Some(c) {
                    let city = t.city.clone().unwrap_or_else(|| r.city.clone());
                    cmd_all.push((r.seq, city.clone(), r.score, a, f));
                    if is_kept {
                        cmd_kept.push((r.seq, city, r.score, a, f));
                    }
                }
                if is_kept {
                    let e = kept.entry(r.city).or_default();
                    e.0 += 1;
                    e.1 += a;
                    e.2 += f;
                    kept_all = (kept_all.0 + 1, kept_all.1 + a, kept_all.2 + f);
                }
            }
            _ => without_truth += 1,
        }
    };
    read_jsonl::<LabelRecord>(&labels, |r| {
        score(r, true);
        Ok(())
    })?;
    let rejected = out_dir.join("rejected.jsonl");
    if rejected.is_file() {
        read_jsonl::<LabelRecord>(&rejected, |r| {
            score(r, false);
            Ok(())
        })?;
    }
    let metrics = |(n, a, f): (usize, f64, f64)| ErrorMetrics {
        labels: n,
        ade: if n > 0 { a / n as f64 } else { f64::NAN },
        fde: if n > 0 { f / n as f64 } else { f64::NAN },
    };
    let overall = metrics(kept_all);
    let per_city = kept
        .iter()
        .map(|(c, &sums)| (c.clone(), metrics(sums)))
        .collect();
    let all_labels = metrics(
        points
            .iter()
            .fold((0, 0.0, 0.0), |s, p| (s.0 + 1, s.1 + p.1, s.2 + p.2)),
    );
    let risk_coverage = risk_coverage(&mut points);
    Ok(EvalReport {
        labels,
        truth: truth_path.to_path_buf(),
        overall,
        per_city,
        all_labels,
        risk_coverage,
        without_truth,
        commanded: commanded(cmd_all),
        commanded_kept: commanded(cmd_kept),
    })
}
