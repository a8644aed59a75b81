//! Splitting the work order across parallel jobs by a stable hash of each frame id.

use std::fmt;

/// Shard `index` of `count` (0-based).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl Default for Shard {
    fn default() -> Self {
        Shard { index: 0, count: 1 }
    }
}

impl fmt::Display for Shard {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

impl std::str::FromStr for Shard {
    type Err = String;
    /// `I/N` with `0 <= I < N`.
    fn from_str(s: &str) -> Result<Self, String> {
        let (i, n) = s
            .split_once('/')
            .ok_or_else(|| format!("shard {s:?} is not I/N (e.g. 0/4)"))?;
        let index: usize = i
            .trim()
            .parse()
            .map_err(|_| format!("shard {s:?}: {i:?} is not a number"))?;
        let count: usize = n
            .trim()
            .parse()
            .map_err(|_| format!("shard {s:?}: {n:?} is not a number"))?;
        Shard::new(index, count).map_err(|e| format!("shard {s:?}: {e}"))
    }
}

impl Shard {
    /// ```
    /// use anyd_pseudolabel::Shard;
    /// assert!(Shard::new(3, 4).is_ok());
    /// assert!(Shard::new(4, 4).is_err());
    /// ```
    pub fn new(index: usize, count: usize) -> Result<Shard, String> {
        if count == 0 {
            return Err("the shard count must be at least 1".into());
        }
        if index >= count {
            return Err(format!(
                "shard index {index} is not below the count {count}"
            ));
        }
        Ok(Shard { index, count })
    }

    /// The shard of a Kubernetes Indexed Job (`JOB_COMPLETION_INDEX` of `JOB_COMPLETIONS`) or a
    /// Slurm array (`SLURM_ARRAY_TASK_ID` of `SLURM_ARRAY_TASK_COUNT`), if either is set.
    /// `recorded` is the shard that the run directory already holds, if any ([`Shard::from_vars`]).
    pub fn from_env(recorded: Option<Shard>) -> Result<Option<Shard>, String> {
        Self::from_vars(|k| std::env::var(k).ok(), recorded)
    }

    /// [`Shard::from_env`] over any variable lookup.
    ///
    /// A task resubmitted alone (`sbatch --array=2`) sees its own index but a count of 1: when the
    /// run directory already records a shard with this index, that shard is resumed, whatever the
    /// count variable says now.
    ///
    /// ```
    /// use anyd_pseudolabel::Shard;
    /// let vars = |k: &str| match k {
    ///     "SLURM_ARRAY_TASK_ID" => Some("2".to_string()),
    ///     "SLURM_ARRAY_TASK_COUNT" => Some("1".to_string()),
    ///     _ => None,
    /// };
    /// assert!(Shard::from_vars(vars, None).is_err());
    /// let recorded = Shard { index: 2, count: 4 };
    /// assert_eq!(Shard::from_vars(vars, Some(recorded)).unwrap(), Some(recorded));
    /// ```
    pub fn from_vars(
        get: impl Fn(&str) -> Option<String>,
        recorded: Option<Shard>,
    ) -> Result<Option<Shard>, String> {
        for (i_key, n_key) in [
            ("JOB_COMPLETION_INDEX", "JOB_COMPLETIONS"),
            ("SLURM_ARRAY_TASK_ID", "SLURM_ARRAY_TASK_COUNT"),
        ] {
            if let Some(i) = get(i_key) {
                let n = get(n_key).ok_or_else(|| format!("{i_key} is set but {n_key} is not"))?;
                let index = i
                    .trim()
                    .parse()
                    .map_err(|_| format!("{i_key}={i:?} is not a number"))?;
                let count = n
                    .trim()
                    .parse()
                    .map_err(|_| format!("{n_key}={n:?} is not a number"))?;
                if let Some(r) = recorded.filter(|r| r.index == index) {
                    if r.count != count {
                        tracing::info!(
                            "{i_key}={index} of {n_key}={count}: resuming shard {r} as recorded \
                             in the run directory"
                        );
                    }
                    return Ok(Some(r));
                }
                return Shard::new(index, count).map(Some).map_err(|e| {
                    format!(
                        "{i_key}={index} of {n_key}={count}: {e} (a task resubmitted alone resumes \
                         the shard its --out directory records; for a new directory pass --shard \
                         {index}/N)"
                    )
                });
            }
        }
        Ok(None)
    }

    /// Whether a frame belongs to this shard.
    ///
    /// ```
    /// use anyd_pseudolabel::Shard;
    /// let owners: Vec<usize> = (0..4).filter(|&i| Shard { index: i, count: 4 }.contains("MIA-000123")).collect();
    /// assert_eq!(owners.len(), 1);
    /// ```
    pub fn contains(&self, id: &str) -> bool {
        (stable_hash(id) % self.count as u64) as usize == self.index
    }
}

/// FNV-1a (64-bit) of the id's bytes: stable across runs, machines and Rust versions, unlike
/// `std`'s `DefaultHasher`.
pub fn stable_hash(id: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in id.as_bytes() {
        h ^= *b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}
