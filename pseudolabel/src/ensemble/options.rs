//! How ONNX Runtime runs the members: [`EnsembleOptions`], and the session builder they give.
//!
//! Each setting is declared once, here: its name, its help, its range and its default are the
//! same in `anyd pseudolabel run`'s flags (`--ort-threads`, `--ort-spinning`,
//! `--sequential-members`, `--graph-optimization`), in `anyd serve`'s flags, `ANYD_*` variables
//! and TOML file (both flatten this struct, with the `clap` feature), and in this struct.

use ort::session::builder::{GraphOptimizationLevel, SessionBuilder};
use ort::session::Session;
use serde::{Deserialize, Serialize};

/// The most intra-op threads per member a flag takes.
#[cfg(feature = "clap")]
const MAX_ORT_THREADS: u64 = 1024;

/// How ONNX Runtime runs the members: threads, spinning, member concurrency, graph optimisation.
///
/// The defaults are the fastest measured settings for the pseudo-labelling job on a small CPU
/// machine (see `pseudolabel/README.md`, "Performance"): the members run side by side, each on one
/// intra-op thread, and ONNX Runtime's worker threads block instead of spinning, so they leave the
/// cores to the decode threads (or, in `anyd serve`, to the request and decoding threads).
/// `anyd pseudolabel run` and `anyd serve` build their ensembles from this struct.
///
/// ```
/// use anyd_pseudolabel::{EnsembleOptions, GraphOptimization};
/// let defaults = EnsembleOptions::default();
/// assert!(!defaults.sequential_members && !defaults.ort_spinning);
/// assert_eq!(defaults.intra_op_threads(), Some(1));
/// // Members in turn, without a thread count: ONNX Runtime's choice (one per core).
/// let in_turn = EnsembleOptions { sequential_members: true, ..defaults };
/// assert_eq!(in_turn.intra_op_threads(), None);
/// // The settings ONNX Runtime itself would pick (one member at a time on every core, spinning):
/// let ort = EnsembleOptions::ort_defaults();
/// assert_eq!((ort.intra_op_threads(), ort.sequential_members), (None, true));
/// assert_eq!(ort.graph_optimization, GraphOptimization::All);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::Args))]
#[serde(from = "OptionsFields")]
pub struct EnsembleOptions {
    /// ONNX Runtime intra-op threads per ensemble member; 0: ONNX Runtime's choice, one per core
    /// [range: 0 to 1024] [default: 1 with the members side by side, ONNX Runtime's choice with
    /// --sequential-members].
    #[cfg_attr(
        feature = "clap",
        arg(long, value_name = "N", value_parser = anyd_io::flags::integer::<usize>(0, MAX_ORT_THREADS))
    )]
    pub ort_threads: Option<usize>,
    /// Let idle ONNX Runtime intra-op workers spin (busy-wait) before sleeping: faster wake-up
    /// when ONNX Runtime has the cores to itself, CPU taken from the decoding (or request) threads
    /// when it has not; only matters with more than one intra-op thread (--ort-spinning, or
    /// =true/=false).
    #[cfg_attr(
        feature = "clap",
        arg(
            long, value_name = "BOOL", action = clap::ArgAction::Set, num_args = 0..=1,
            require_equals = true, default_missing_value = "true",
            default_value_t = EnsembleOptions::default().ort_spinning
        )
    )]
    pub ort_spinning: bool,
    /// Run the ensemble members one after another instead of side by side (--sequential-members,
    /// or =true/=false).
    ///
    /// Small convolutions scale badly across intra-op threads and separate members scale well, so
    /// side by side is the default.
    #[cfg_attr(
        feature = "clap",
        arg(
            long, value_name = "BOOL", action = clap::ArgAction::Set, num_args = 0..=1,
            require_equals = true, default_missing_value = "true",
            default_value_t = EnsembleOptions::default().sequential_members
        )
    )]
    pub sequential_members: bool,
    /// ONNX Runtime graph optimisation level of each member's session: disable, basic, extended,
    /// layout or all.
    #[cfg_attr(
        feature = "clap",
        arg(long, value_name = "LEVEL", default_value_t = EnsembleOptions::default().graph_optimization)
    )]
    pub graph_optimization: GraphOptimization,
}

impl Default for EnsembleOptions {
    fn default() -> Self {
        EnsembleOptions {
            ort_threads: None,
            ort_spinning: false,
            sequential_members: false,
            graph_optimization: GraphOptimization::All,
        }
    }
}

impl EnsembleOptions {
    /// ONNX Runtime's own defaults: members in turn, each on all cores with spinning workers (what a
    /// straightforward onnxruntime user gets).
    pub fn ort_defaults() -> Self {
        EnsembleOptions {
            ort_threads: Some(0),
            ort_spinning: true,
            sequential_members: true,
            graph_optimization: GraphOptimization::All,
        }
    }

    /// The intra-op threads each member's session gets; `None` leaves ONNX Runtime's choice (one
    /// per core). `ort_threads` when given (`Some(0)`: ONNX Runtime's choice), else one with the members
    /// side by side (so that they do not compete for the cores) and ONNX Runtime's choice in turn
    /// (so that the one member running has them all).
    pub fn intra_op_threads(&self) -> Option<usize> {
        match self.ort_threads {
            Some(0) => None,
            Some(n) => Some(n),
            None if self.sequential_members => None,
            None => Some(1),
        }
    }

    /// How many batches a job runs through the ensemble at once. With the members side by side, a
    /// batch's last member to finish runs alone while the others' cores wait for the next batch;
    /// a second batch in flight gives those cores its members (each member's session still takes
    /// one batch at a time, so at most one thread per member runs). Members in turn already use
    /// every core on one batch: one then.
    ///
    /// ```
    /// use anyd_pseudolabel::EnsembleOptions;
    /// assert_eq!(EnsembleOptions::default().batches_in_flight(), 2);
    /// assert_eq!(EnsembleOptions::ort_defaults().batches_in_flight(), 1);
    /// ```
    pub fn batches_in_flight(&self) -> usize {
        if self.sequential_members {
            1
        } else {
            2
        }
    }

    /// One line for logs and benchmark output, e.g.
    /// `members in parallel, intra-op threads 1, spinning off, graph optimisation all`.
    pub fn describe(&self) -> String {
        format!(
            "members {}, intra-op threads {}, spinning {}, graph optimisation {}",
            if self.sequential_members {
                "in turn"
            } else {
                "in parallel"
            },
            self.intra_op_threads()
                .map_or("default (one per core)".to_string(), |n| n.to_string()),
            if self.ort_spinning { "on" } else { "off" },
            self.graph_optimization.name()
        )
    }

    /// A session builder with these settings.
    pub(super) fn session_builder(
        &self,
        env: &ort::environment::Environment,
    ) -> ort::Result<SessionBuilder> {
        let mut builder = Session::builder(env)?
            .with_optimization_level(self.graph_optimization.ort())?
            .with_intra_op_spinning(self.ort_spinning)?;
        if let Some(n) = self.intra_op_threads() {
            builder = builder.with_intra_threads(n)?;
        }
        Ok(builder)
    }
}

/// [`EnsembleOptions`] as read from TOML or JSON: missing fields take the defaults, and the names
/// the struct had before it took the flags' (`intra_threads`, `intra_op_spinning`,
/// `parallel_members`, `optimization`) are still read.
#[derive(Deserialize)]
#[serde(default, deny_unknown_fields)]
struct OptionsFields {
    #[serde(alias = "intra_threads")]
    ort_threads: Option<usize>,
    #[serde(alias = "intra_op_spinning")]
    ort_spinning: bool,
    sequential_members: Option<bool>,
    /// The old name, with the opposite sense, of `sequential_members`.
    parallel_members: Option<bool>,
    #[serde(alias = "optimization")]
    graph_optimization: GraphOptimization,
}

impl Default for OptionsFields {
    fn default() -> Self {
        let d = EnsembleOptions::default();
        OptionsFields {
            ort_threads: d.ort_threads,
            ort_spinning: d.ort_spinning,
            sequential_members: None,
            parallel_members: None,
            graph_optimization: d.graph_optimization,
        }
    }
}

impl From<OptionsFields> for EnsembleOptions {
    fn from(f: OptionsFields) -> Self {
        EnsembleOptions {
            ort_threads: f.ort_threads,
            ort_spinning: f.ort_spinning,
            sequential_members: f
                .sequential_members
                .or(f.parallel_members.map(|parallel| !parallel))
                .unwrap_or(EnsembleOptions::default().sequential_members),
            graph_optimization: f.graph_optimization,
        }
    }
}

/// ONNX Runtime graph optimisation levels (`GraphOptimizationLevel`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum GraphOptimization {
    /// No graph rewrites.
    Disable,
    /// Constant folding, redundant-node removal, simple fusions.
    Basic,
    /// Plus complex fusions (GEMM/attention/GELU…).
    Extended,
    /// Plus memory-layout optimisations (NCHWc).
    Layout,
    /// Everything (ONNX Runtime's default).
    All,
}

impl GraphOptimization {
    /// The lowercase name used in configuration files and flags.
    pub fn name(self) -> &'static str {
        match self {
            GraphOptimization::Disable => "disable",
            GraphOptimization::Basic => "basic",
            GraphOptimization::Extended => "extended",
            GraphOptimization::Layout => "layout",
            GraphOptimization::All => "all",
        }
    }

    fn ort(self) -> GraphOptimizationLevel {
        match self {
            GraphOptimization::Disable => GraphOptimizationLevel::Disable,
            GraphOptimization::Basic => GraphOptimizationLevel::Level1,
            GraphOptimization::Extended => GraphOptimizationLevel::Level2,
            GraphOptimization::Layout => GraphOptimizationLevel::Level3,
            GraphOptimization::All => GraphOptimizationLevel::All,
        }
    }
}

impl std::fmt::Display for GraphOptimization {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for GraphOptimization {
    type Err = String;

    /// ```
    /// use anyd_pseudolabel::GraphOptimization;
    /// assert_eq!("extended".parse::<GraphOptimization>(), Ok(GraphOptimization::Extended));
    /// assert!("fast".parse::<GraphOptimization>().unwrap_err().contains("disable, basic"));
    /// ```
    fn from_str(s: &str) -> Result<Self, String> {
        use GraphOptimization::*;
        [Disable, Basic, Extended, Layout, All]
            .into_iter()
            .find(|g| g.name() == s)
            .ok_or_else(|| {
                format!("unknown graph optimisation level {s:?} (disable, basic, extended, layout, all)")
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn options_read_from_toml_with_defaults_for_missing_fields() {
        let o: EnsembleOptions =
            toml::from_str("sequential_members = true\ngraph_optimization = \"basic\"").unwrap();
        assert_eq!(
            o,
            EnsembleOptions {
                sequential_members: true,
                graph_optimization: GraphOptimization::Basic,
                ..EnsembleOptions::default()
            }
        );
        let err = toml::from_str::<EnsembleOptions>("spin = true").unwrap_err();
        assert!(err.to_string().contains("spin"), "{err}");
    }

    #[test]
    fn the_names_before_the_flags_names_still_read() {
        let old: EnsembleOptions = toml::from_str(
            "intra_threads = 3\nintra_op_spinning = true\nparallel_members = false\n\
             optimization = \"basic\"",
        )
        .unwrap();
        assert_eq!(
            old,
            EnsembleOptions {
                ort_threads: Some(3),
                ort_spinning: true,
                sequential_members: true,
                graph_optimization: GraphOptimization::Basic,
            }
        );
        let parallel: EnsembleOptions = toml::from_str("parallel_members = true").unwrap();
        assert_eq!(parallel, EnsembleOptions::default());
    }
}
