//! Inference, on the inference lanes: each decoded batch through the ensemble. The statistics go on
//! with the batch to the writer thread ([`super::records`]), so the models never wait for a
//! chunk's records to be built, serialised and made durable.

use super::decode::DecodedBatch;
use super::PipelineError;
use crate::ensemble::{Ensemble, FrameStats};

/// A decoded batch with the ensemble's statistics of its ready frames, in the same order.
pub(super) struct LabelledBatch {
    pub(super) batch: DecodedBatch,
    pub(super) stats: Vec<FrameStats>,
}

/// Runs the batch's ready frames through the ensemble; `region_inputs` is what the models are fed
/// for each region of the map ([`Ensemble::region_inputs`]).
pub(super) fn infer(
    ensemble: &Ensemble,
    region_inputs: &[i64],
    mut batch: DecodedBatch,
) -> Result<LabelledBatch, PipelineError> {
    let speed: Vec<f32> = batch.ready.iter().map(|p| p.speed).collect();
    let region: Vec<i64> = batch
        .ready
        .iter()
        .map(|p| region_inputs[p.region])
        .collect();
    let stats = ensemble.predict_batch(&batch.pixels, &speed, &region)?;
    // The records need no pixels: free them here rather than queue them for the writer.
    batch.pixels = Vec::new();
    Ok(LabelledBatch { batch, stats })
}
