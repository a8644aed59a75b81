//! The job's work order: every source's frames in order ([`crate::work_order`]), identified by the
//! hash of their ids, and the part of it this shard labels, cut into chunks.

use std::ops::Range;

use sha2::{Digest, Sha256};

use super::{PipelineError, RunConfig};
use crate::frames::{self, WorkItem};

/// What this invocation's shard has to label.
pub(super) struct WorkOrder {
    /// This shard's items, in work order.
    pub(super) items: Vec<WorkItem>,
    /// Items in the whole (unsharded) work order.
    pub(super) total_items: usize,
    /// `sha256:` of the whole work order's ids, in order.
    pub(super) sha256: String,
    /// Items per chunk (the unit of resumption); the last chunk may hold fewer.
    chunk_size: usize,
}

impl WorkOrder {
    /// Reads the sources (videos probed) and keeps this shard's items.
    pub(super) fn read(config: &RunConfig) -> Result<WorkOrder, PipelineError> {
        let all = frames::work_order(&config.sources, &config.options.video, &config.columns)?;
        let total_items = all.len();
        let mut ids = Sha256::new();
        for item in &all {
            ids.update(item.id.as_bytes());
            ids.update(b"\n");
        }
        let sha256 = format!("sha256:{}", hex::encode(ids.finalize()));
        let items = all
            .into_iter()
            .filter(|i| config.shard.contains(&i.id))
            .collect();
        Ok(WorkOrder {
            items,
            total_items,
            sha256,
            chunk_size: config.options.chunk_size,
        })
    }

    /// Chunks of this shard's items.
    pub(super) fn chunks(&self) -> usize {
        self.items.len().div_ceil(self.chunk_size)
    }

    /// The items of chunk `chunk`, as indices into [`WorkOrder::items`]: the same items on every
    /// run, which is what makes a chunk resumable.
    pub(super) fn chunk(&self, chunk: usize) -> Range<usize> {
        let start = chunk * self.chunk_size;
        start..(start + self.chunk_size).min(self.items.len())
    }
}
