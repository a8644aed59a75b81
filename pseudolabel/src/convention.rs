//! anyd's model convention in two numbers: the command branches, in order, and the waypoints per
//! branch. `model` checks a model against them, `interface` maps another codebase's models onto
//! them, and the outputs, metrics and evaluation are shaped by them.

/// The command order of the convention: one-hot index and branch index.
pub const COMMANDS: [&str; 3] = ["left", "forward", "right"];

/// Number of waypoints per branch in the convention (every 0.5 s, 2.5 s ahead).
pub const WAYPOINTS: usize = 5;
