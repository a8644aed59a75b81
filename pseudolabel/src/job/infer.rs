//! Inference, on the job's thread: each decoded batch through the ensemble, into label and failure
//! records in work order; a finished chunk's records go to its files and then the journal.

use std::time::Duration;

use anyd_regions::RegionIndex;

use super::decode::DecodedBatch;
use super::{run_dir, PipelineError, RunConfig};
use crate::ensemble::Ensemble;
use crate::frames::WorkItem;
use crate::model::COMMANDS;
use crate::schema::{FailedRecord, JournalEntry, LabelRecord};
use crate::write::{self, Journal};

/// Turns decoded batches into records and finished chunks.
pub(super) struct Labeller<'a> {
    config: &'a RunConfig,
    ensemble: &'a Ensemble,
    items: &'a [WorkItem],
    journal: &'a mut Journal,
    /// Records name the map's region ids; the models get their own encoding of each region.
    vocabulary: &'a [String],
    region_inputs: Vec<i64>,
    models: Vec<String>,
    /// The chunk being filled.
    records: Vec<LabelRecord>,
    failed: Vec<FailedRecord>,
    chunk_items: usize,
    /// The batch's pixels, contiguous (reused across batches).
    pixels: Vec<f32>,
    /// A pause after each chunk (`ANYD_PSEUDOLABEL_CHUNK_PAUSE_MS`), so tests can kill a run
    /// between chunks.
    pause: Option<Duration>,
}

impl<'a> Labeller<'a> {
    pub(super) fn new(
        config: &'a RunConfig,
        ensemble: &'a Ensemble,
        region_inputs: Vec<i64>,
        index: &'a RegionIndex,
        items: &'a [WorkItem],
        journal: &'a mut Journal,
    ) -> Labeller<'a> {
        Labeller {
            config,
            ensemble,
            items,
            journal,
            vocabulary: &index.map().vocabulary,
            region_inputs,
            models: ensemble.spec().model_hashes(),
            records: Vec::new(),
            failed: Vec::new(),
            chunk_items: 0,
            pixels: Vec::new(),
            pause: std::env::var("ANYD_PSEUDOLABEL_CHUNK_PAUSE_MS")
                .ok()
                .and_then(|v| v.parse::<u64>().ok())
                .map(Duration::from_millis),
        }
    }

    /// Runs the batch's frames through the ensemble and adds its records to the chunk; returns how
    /// many of its frames failed.
    pub(super) fn label(&mut self, batch: &DecodedBatch) -> Result<usize, PipelineError> {
        self.chunk_items += batch.items;
        self.pixels.clear();
        let speed: Vec<f32> = batch.ready.iter().map(|p| p.speed).collect();
        let region: Vec<i64> = batch
            .ready
            .iter()
            .map(|p| self.region_inputs[p.region])
            .collect();
        for p in &batch.ready {
            self.pixels.extend_from_slice(&p.pixels);
        }
        let stats = self.ensemble.predict_batch(&self.pixels, &speed, &region)?;
        // Records in work order: merge ready and failed by item index.
        let mut ready = batch.ready.iter().zip(stats).peekable();
        let mut bad = batch.failed.iter().peekable();
        let mut failed_now = 0usize;
        loop {
            let take_ready = match (ready.peek(), bad.peek()) {
                (Some((p, _)), Some((f, _))) => p.item < *f,
                (Some(_), None) => true,
                (None, Some(_)) => false,
                (None, None) => break,
            };
            if take_ready {
                let (p, s) = ready.next().unwrap();
                let item = &self.items[p.item];
                for (c, command) in COMMANDS.iter().enumerate() {
                    let b = &s.branches[c];
                    self.records.push(LabelRecord {
                        seq: item.seq,
                        id: item.id.clone(),
                        source: item.source.clone(),
                        city: item.city.to_string(),
                        region: self.vocabulary[p.region].clone(),
                        region_index: p.region,
                        region_source: p.region_source.to_string(),
                        command: command.to_string(),
                        recorded_command: item.command.as_deref().map(str::to_string),
                        speed: p.speed,
                        speed_imputed: p.speed_imputed,
                        timestamp: item.timestamp,
                        waypoints: b.mean,
                        variance: b.variance,
                        score: b.score,
                        max_variance: b.max_variance,
                        models: self.models.clone(),
                    });
                }
            } else {
                let (i, reason) = bad.next().unwrap();
                let item = &self.items[*i];
                self.failed.push(FailedRecord {
                    seq: item.seq,
                    id: item.id.clone(),
                    source: item.source.clone(),
                    city: item.city.to_string(),
                    reason: reason.clone(),
                });
                failed_now += 1;
            }
        }
        Ok(failed_now)
    }

    /// Writes the chunk's files, then records it in the journal: a chunk the journal names is
    /// always complete on disk.
    pub(super) fn finish_chunk(&mut self, chunk: usize) -> Result<(), PipelineError> {
        let out = &self.config.out;
        let (records, failed) = (write::jsonl(&self.records), write::jsonl(&self.failed));
        write::write_atomic(&run_dir::chunk_records(out, chunk), &records)?;
        write::write_atomic(&run_dir::chunk_failed(out, chunk), &failed)?;
        self.journal.append(&JournalEntry {
            chunk,
            items: self.chunk_items,
            records: self.records.len(),
            failed: self.failed.len(),
            records_sha256: Some(run_dir::sha256_hex(&records)),
            failed_sha256: Some(run_dir::sha256_hex(&failed)),
        })?;
        self.records.clear();
        self.failed.clear();
        self.chunk_items = 0;
        if let Some(pause) = self.pause {
            std::thread::sleep(pause);
        }
        Ok(())
    }
}
