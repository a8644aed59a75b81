//! A frame's answer: each command branch's waypoints, variance, score and filter verdict.

use anyd_pseudolabel::COMMANDS;
use serde_json::{json, Value};

use super::super::models::{BranchStats, FrameStats};
use super::place::UsedRegion;

fn branch_json(b: &BranchStats, max_variance: f32) -> Value {
    json!({
        "waypoints": b.mean,
        "variance": b.variance,
        "score": b.score,
        "max_variance": b.max_variance,
        "passes_filter": b.score <= max_variance,
    })
}

pub(super) fn answer_json(
    out: &FrameStats,
    used: &UsedRegion,
    command: Option<usize>,
    max_variance: f32,
) -> Value {
    let mut branches = serde_json::Map::new();
    for (name, b) in COMMANDS.iter().zip(&out.branches) {
        branches.insert(name.to_string(), branch_json(b, max_variance));
    }
    // With a command, the label would be that branch; without, every branch must pass.
    let passes = match command {
        Some(c) => out.branches[c].score <= max_variance,
        None => out.branches.iter().all(|b| b.score <= max_variance),
    };
    json!({
        "region": {"id": used.id, "index": used.index, "city": used.city, "source": used.source, "distance_m": used.distance_m},
        "command": command.map(|c| COMMANDS[c]),
        "branches": branches,
        "passes_filter": passes,
    })
}
