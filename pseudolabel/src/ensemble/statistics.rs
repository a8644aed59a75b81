//! The per-branch statistics over the members: mean waypoints, their variance, and the score.

use serde::{Deserialize, Serialize};

use crate::convention::WAYPOINTS;

/// Ensemble statistics of one command branch.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BranchStats {
    /// Mean over members of each waypoint `[x, y]`, metres, ego frame.
    pub mean: [[f32; 2]; WAYPOINTS],
    /// Per waypoint: population variance (ddof 0) across members of x plus that of y, m².
    pub variance: [f32; WAYPOINTS],
    /// The paper's confidence score: mean of `variance` over the waypoints (lower = more confident).
    pub score: f32,
    /// Largest entry of `variance`.
    pub max_variance: f32,
}

/// Ensemble statistics of one frame: one entry per command, in the order left, forward, right.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FrameStats {
    pub branches: [BranchStats; 3],
}

/// Ensemble statistics from member outputs `[members][N·3·5·2]`.
///
/// ```
/// use anyd_pseudolabel::member_statistics;
/// // Two members, one frame: member 0 predicts all zeros, member 1 all ones.
/// let outs = vec![vec![0.0f32; 30], vec![1.0f32; 30]];
/// let stats = member_statistics(&outs, 1);
/// let b = &stats[0].branches[0];
/// assert_eq!(b.mean[0], [0.5, 0.5]);
/// assert_eq!(b.variance[0], 0.5); // 0.25 for x + 0.25 for y
/// assert_eq!(b.score, 0.5);
/// ```
pub fn member_statistics(outputs: &[Vec<f32>], n: usize) -> Vec<FrameStats> {
    let m = outputs.len() as f64;
    (0..n)
        .map(|i| {
            let branch = |b: usize| {
                let mut mean = [[0f32; 2]; WAYPOINTS];
                let mut variance = [0f32; WAYPOINTS];
                for t in 0..WAYPOINTS {
                    let mut var = 0f64;
                    for (axis, slot) in mean[t].iter_mut().enumerate() {
                        let at = ((i * 3 + b) * WAYPOINTS + t) * 2 + axis;
                        // f64 accumulation: variances of nearly equal members are small differences.
                        let mu = outputs.iter().map(|o| o[at] as f64).sum::<f64>() / m;
                        var += outputs
                            .iter()
                            .map(|o| (o[at] as f64 - mu).powi(2))
                            .sum::<f64>()
                            / m;
                        *slot = mu as f32;
                    }
                    variance[t] = var as f32;
                }
                let score =
                    (variance.iter().map(|&v| v as f64).sum::<f64>() / WAYPOINTS as f64) as f32;
                let max_variance = variance.iter().copied().fold(0f32, f32::max);
                BranchStats {
                    mean,
                    variance,
                    score,
                    max_variance,
                }
            };
            FrameStats {
                branches: [branch(0), branch(1), branch(2)],
            }
        })
        .collect()
}
