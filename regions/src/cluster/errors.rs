//! Why clustering failed.

/// Why clustering failed.
#[derive(Debug, thiserror::Error)]
pub enum ClusterError {
    #[error("K must be at least 1, got 0")]
    ZeroK,
    #[error("{points} points are fewer than K = {k}")]
    TooFewPoints { points: usize, k: usize },
    #[error("invalid points: {0}")]
    BadInput(String),
    #[error("linfa k-means: {0}")]
    Linfa(String),
}
