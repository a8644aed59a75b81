//! `anyd pseudolabel merge`: the shard directories of one job, checked to be complete and
//! consistent, finalised together into one output.

use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::Deserialize;

use super::chunks::{for_each_line, parse_line};
use super::finalise::finalise;
use super::{run_dir, PipelineError};
use crate::convention::COMMANDS;
use crate::filter::{Calibration, Filter};
use crate::schema::{Summary, Throughput};
use crate::shard::Shard;
use crate::write::{Journal, WriteError};

/// `anyd pseudolabel merge`: checks that shard directories are the complete, finished shards of one
/// job (same job hash, every shard index once, every chunk journaled, no frame id twice, item counts
/// adding up) and writes the filtered outputs over all of them to `out`.
///
/// [`Filter::Calibrated`] here means the filter the shards ran with (each shard's `summary.json`;
/// they must agree), so that shards merged without a filter flag give the labels of one unsharded
/// run: a fraction or a calibration is applied again over all shards, as one run would. Any other
/// filter replaces theirs.
pub fn merge(shards: &[PathBuf], out: &Path, filter: &Filter) -> Result<Summary, PipelineError> {
    let started = Instant::now();
    if shards.is_empty() {
        return Err(PipelineError::Config(
            "merge needs at least one shard directory".into(),
        ));
    }
    filter.validate()?;
    let mut manifests = Vec::new();
    for dir in shards {
        if !dir.is_dir() {
            return Err(PipelineError::Config(format!(
                "shard directory {} does not exist{}",
                dir.display(),
                if dir.exists() {
                    " (it is not a directory)"
                } else {
                    ""
                }
            )));
        }
        if !run_dir::run_json(dir).is_file() {
            return Err(PipelineError::Config(format!(
                "{} is not a shard's run directory: it has no run.json (was it the --out of `anyd \
                 pseudolabel run`, and did that run start?)",
                dir.display()
            )));
        }
        let (path, manifest) = run_dir::read_manifest(dir)?;
        manifests.push(manifest.map_err(|e| {
            PipelineError::Config(format!("{}: not a run manifest: {e}", path.display()))
        })?);
    }
    let first = &manifests[0];
    let mut seen_shards = BTreeMap::new();
    let mut count = None;
    for (dir, m) in shards.iter().zip(&manifests) {
        if m.job != first.job {
            return Err(PipelineError::Config(format!(
                "{} is from another job than {} ({})",
                dir.display(),
                shards[0].display(),
                first.describe_diff(m)
            )));
        }
        let shard: Shard = m.shard.parse().map_err(PipelineError::Config)?;
        if *count.get_or_insert(shard.count) != shard.count {
            return Err(PipelineError::Config(format!(
                "{} is shard {} but others are of {}",
                dir.display(),
                m.shard,
                count.unwrap()
            )));
        }
        if let Some(other) = seen_shards.insert(shard.index, dir.clone()) {
            return Err(PipelineError::Config(format!(
                "shard {} appears twice: {} and {}",
                m.shard,
                other.display(),
                dir.display()
            )));
        }
    }
    let count = count.unwrap();
    if let Some(missing) = (0..count).find(|i| !seen_shards.contains_key(i)) {
        return Err(PipelineError::Config(format!(
            "shard {missing}/{count} is missing"
        )));
    }
    // Completeness: every chunk of every shard is journaled with its files present.
    let mut n_chunks = Vec::new();
    let mut items = 0usize;
    for (dir, m) in shards.iter().zip(&manifests) {
        let n = m.items.div_ceil(m.chunk_size);
        let (_, done) = Journal::open(&run_dir::journal(dir))?;
        for c in 0..n {
            let problem = match run_dir::chunk_state(dir, &done, c) {
                run_dir::ChunkState::Finished => continue,
                run_dir::ChunkState::Unfinished => "is unfinished".to_string(),
                run_dir::ChunkState::Damaged(why) => format!("has a damaged chunk ({why})"),
            };
            return Err(PipelineError::Config(format!(
                "{} (shard {}) {problem}: chunk {c} of {n} is not done; run that shard again to finish it",
                dir.display(),
                m.shard
            )));
        }
        let journaled: usize = done.values().filter(|e| e.chunk < n).map(|e| e.items).sum();
        if journaled != m.items {
            return Err(PipelineError::Config(format!(
                "{}: journal covers {journaled} of {} items",
                dir.display(),
                m.items
            )));
        }
        items += m.items;
        n_chunks.push(n);
    }
    if items != first.total_items {
        return Err(PipelineError::Config(format!(
            "the shards hold {items} frames but the job's work order has {}",
            first.total_items
        )));
    }
    // No frame twice, across labelled and failed records of all shards.
    let mut ids: HashSet<String> = HashSet::with_capacity(items);
    for_each_line(shards, &n_chunks, |line| {
        #[derive(Deserialize)]
        struct Id {
            id: String,
            #[serde(default)]
            command: Option<String>,
        }
        let r: Id = parse_line(&line)?;
        if !line.failed && r.command.as_deref() != Some(COMMANDS[0]) {
            return Ok(());
        }
        if !ids.insert(r.id.clone()) {
            return Err(WriteError::Invalid(format!(
                "frame {} appears more than once across the shards (again in {})",
                r.id,
                line.origin.display()
            )));
        }
        Ok(())
    })?;
    if ids.len() != items {
        return Err(PipelineError::Config(format!(
            "the shards' records name {} frames, expected {items}",
            ids.len()
        )));
    }
    drop(ids);
    let (filter, calibration) = shards_filter(shards, filter)?;
    // Creates `out`; two merges into it at once would interleave their files.
    let _lock = run_dir::lock(out)?;
    let elapsed = started.elapsed().as_secs_f64();
    let throughput = Throughput {
        frames: 0,
        seconds: elapsed,
        frames_per_s: 0.0,
        resumed_chunks: 0,
    };
    finalise(
        shards,
        out,
        &filter,
        calibration.as_ref(),
        throughput,
        &n_chunks,
        first,
    )
}

/// The filter of a merge and the ensemble's calibration, from the shards' `summary.json`: with
/// [`Filter::Calibrated`] (no filter flag) the filter every shard ran with, which must be the same
/// in all of them; otherwise `requested`. Each shard's summary is written when its run finishes.
fn shards_filter(
    shards: &[PathBuf],
    requested: &Filter,
) -> Result<(Filter, Option<Calibration>), PipelineError> {
    let mut ran: Vec<(&PathBuf, Filter, Option<Calibration>)> = Vec::new();
    for dir in shards {
        let path = dir.join("summary.json");
        let text = std::fs::read_to_string(&path).map_err(|e| {
            PipelineError::Config(format!(
                "{} has no summary.json ({e}): its run did not finish; run that shard again to \
                 finish it",
                dir.display()
            ))
        })?;
        let summary: Summary = serde_json::from_str(&text).map_err(|e| {
            PipelineError::Config(format!("{}: not a run summary: {e}", path.display()))
        })?;
        ran.push((dir, summary.filter, summary.ensemble_calibration));
    }
    let (first_dir, first_filter, first_calibration) = &ran[0];
    for (dir, f, c) in &ran[1..] {
        if c != first_calibration {
            return Err(PipelineError::Config(format!(
                "{} and {} were labelled by ensembles with different calibrations",
                first_dir.display(),
                dir.display()
            )));
        }
        if *requested == Filter::Calibrated && f != first_filter {
            return Err(PipelineError::Config(format!(
                "the shards ran with different filters: {} with {}, {} with {}; merge them with \
                 an explicit filter flag (--max-variance, --keep or --calibrate)",
                first_dir.display(),
                describe(first_filter),
                dir.display(),
                describe(f)
            )));
        }
    }
    let filter = match requested {
        Filter::Calibrated => first_filter.clone(),
        other => other.clone(),
    };
    Ok((
        filter.resolve(first_calibration.as_ref()),
        first_calibration.clone(),
    ))
}

/// A filter in the words of its flag, for error messages.
fn describe(filter: &Filter) -> String {
    match filter {
        Filter::Calibrated => "the ensemble's calibrated threshold".into(),
        Filter::MaxVariance(v) => format!("--max-variance {v}"),
        Filter::Keep { fraction, per_city } => format!(
            "--keep {fraction}{}",
            if *per_city { " --per city" } else { "" }
        ),
        Filter::Calibrate {
            labelled,
            target_ade,
        } => format!(
            "--calibrate {} --target-ade {target_ade}",
            labelled.display()
        ),
    }
}
