//! Records, on the writer thread: each labelled batch into label and failure records in work
//! order; a finished chunk's records go to its files and then the journal.

use std::time::Duration;

use anyd_regions::RegionIndex;

use super::infer::LabelledBatch;
use super::{run_dir, PipelineError, RunConfig};
use crate::convention::COMMANDS;
use crate::frames::WorkItem;
use crate::schema::{FailedRecord, JournalEntry, LabelRecord};
use crate::write::{self, Journal};

/// Turns labelled batches into records and finished chunks.
pub(super) struct ChunkWriter<'a> {
    config: &'a RunConfig,
    items: &'a [WorkItem],
    journal: &'a mut Journal,
    /// Records name the map's region ids (the models were fed their own encoding of each region).
    vocabulary: &'a [String],
    /// The members' hashes, named in every record.
    models: Vec<String>,
    /// The chunk being filled.
    records: Vec<LabelRecord>,
    failed: Vec<FailedRecord>,
    chunk_items: usize,
    /// A pause after each chunk (`ANYD_PSEUDOLABEL_CHUNK_PAUSE_MS`), so tests can kill a run
    /// between chunks.
    pause: Option<Duration>,
}

impl<'a> ChunkWriter<'a> {
    pub(super) fn new(
        config: &'a RunConfig,
        models: Vec<String>,
        index: &'a RegionIndex,
        items: &'a [WorkItem],
        journal: &'a mut Journal,
    ) -> ChunkWriter<'a> {
        ChunkWriter {
            config,
            items,
            journal,
            vocabulary: &index.map().vocabulary,
            models,
            records: Vec::new(),
            failed: Vec::new(),
            chunk_items: 0,
            pause: std::env::var("ANYD_PSEUDOLABEL_CHUNK_PAUSE_MS")
                .ok()
                .and_then(|v| v.parse::<u64>().ok())
                .map(Duration::from_millis),
        }
    }

    /// Adds the batch's records to the chunk, and writes the chunk when this was its last batch.
    pub(super) fn add(&mut self, labelled: LabelledBatch) -> Result<(), PipelineError> {
        let LabelledBatch { batch, stats } = labelled;
        self.chunk_items += batch.items;
        // Records in work order: merge ready and failed by item index.
        let mut ready = batch.ready.iter().zip(stats).peekable();
        let mut bad = batch.failed.iter().peekable();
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
            }
        }
        if batch.last_of_chunk {
            self.finish_chunk(batch.chunk)?;
        }
        Ok(())
    }

    /// Writes the chunk's files, then records it in the journal: a chunk the journal names is
    /// always complete on disk.
    fn finish_chunk(&mut self, chunk: usize) -> Result<(), PipelineError> {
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
