//! Decoding, on the decode threads: the work items of each batch → model inputs with their speed
//! and region. A frame that cannot be used becomes a failure with its reason, not an error.

use std::sync::mpsc::SyncSender;
use std::sync::Arc;

use anyd_regions::RegionIndex;
use rayon::prelude::*;
use rayon::ThreadPool;

use super::order::WorkOrder;
use super::{PipelineError, RunConfig};
use crate::frames::{FrameKind, WorkItem};
use crate::pixels::load_image;
use crate::video::VideoStreams;

/// A decoded frame ready for the ensemble (its pixels are in its batch's [`DecodedBatch::pixels`]).
pub(super) struct Prepared {
    /// Index into the work order's items.
    pub(super) item: usize,
    pub(super) speed: f32,
    pub(super) speed_imputed: bool,
    pub(super) region: usize,
    pub(super) region_source: &'static str,
}

/// A batch of one chunk, decoded.
pub(super) struct DecodedBatch {
    pub(super) chunk: usize,
    pub(super) last_of_chunk: bool,
    pub(super) items: usize,
    /// In work order, as are the failures (item index, reason).
    pub(super) ready: Vec<Prepared>,
    /// The ready frames' model inputs, one after another: the ensemble's batch tensor, assembled
    /// here on a decode thread so that the inference thread only runs the models.
    pub(super) pixels: Vec<f32>,
    pub(super) failed: Vec<(usize, String)>,
}

/// How many nice steps below the job's own the decode threads run. The models are the bottleneck
/// and decoding only has to stay a few batches ahead, so on a small machine the decode threads
/// should take the CPU the members leave idle (while the last member of a batch finishes), not
/// the CPU they need: at +10, a decode thread gets about a tenth of a core it shares with a member.
/// When the queue runs dry the members wait and decoding gets the cores. Measured in
/// `pseudolabel/README.md` ("Performance"). The ffmpeg processes that decode videos are not
/// niced: on video, decoding is the bottleneck, so they and their reader threads are started
/// at the job's priority (`video::Launcher`), not from these threads.
const DECODE_NICENESS: i32 = 10;

/// Lowers the calling thread's scheduling priority by `steps` nice steps (Linux: nice is a
/// per-thread attribute). Best effort: without it the job is as fast as before, so a refusal is
/// ignored.
fn lower_priority(steps: i32) {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: gettid, getpriority and setpriority take and return plain integers, and
        // act on the calling thread only.
        unsafe {
            let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
            let now = libc::getpriority(libc::PRIO_PROCESS, tid);
            libc::setpriority(libc::PRIO_PROCESS, tid, (now + steps).min(19));
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = steps;
}

/// The decode threads, at [`DECODE_NICENESS`] below the job's priority.
pub(super) fn decode_pool(threads: usize) -> Result<ThreadPool, PipelineError> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("anyd-decode-{i}"))
        .start_handler(|_| lower_priority(DECODE_NICENESS))
        .build()
        .map_err(|e| PipelineError::Config(format!("starting {threads} decode threads: {e}")))
}

/// Decodes the pending chunks batch by batch on `pool` and sends the batches to `tx`, in order;
/// stops early when the receiver is gone (it stopped on an error).
#[allow(clippy::too_many_arguments)]
pub(super) fn decode_chunks(
    config: &RunConfig,
    order: &WorkOrder,
    pending: &[usize],
    size: (usize, usize),
    index: &RegionIndex,
    streams: &VideoStreams,
    pool: &ThreadPool,
    tx: SyncSender<DecodedBatch>,
) {
    for &chunk in pending {
        let items = order.chunk(chunk);
        let mut b = items.start;
        while b < items.end {
            let e = (b + config.options.batch_size).min(items.end);
            let (ready, pixels, failed) =
                pool.install(|| decode_batch(&order.items, b..e, size, config, index, streams));
            let batch = DecodedBatch {
                chunk,
                last_of_chunk: e == items.end,
                items: e - b,
                ready,
                pixels,
                failed,
            };
            if tx.send(batch).is_err() {
                return;
            }
            b = e;
        }
    }
}

/// Decodes items `range` of the work order (in parallel, on the pool it is installed in) and finds
/// each frame's region and speed; returns the ready frames, their pixels one after another, and
/// the failures.
fn decode_batch(
    items: &[WorkItem],
    range: std::ops::Range<usize>,
    size: (usize, usize),
    config: &RunConfig,
    index: &RegionIndex,
    streams: &VideoStreams,
) -> (Vec<Prepared>, Vec<f32>, Vec<(usize, String)>) {
    // Units of decoding work: single images, or runs of consecutive frames of one video (read from
    // that video's ffmpeg process, which stays open for the next batch).
    let range_len = range.len();
    let mut units: Vec<Vec<usize>> = Vec::new();
    for i in range {
        let same_video = match (&items[i].kind, units.last().and_then(|u| u.last())) {
            (FrameKind::VideoFrame { video, .. }, Some(&prev)) => {
                matches!(&items[prev].kind, FrameKind::VideoFrame { video: pv, .. } if Arc::ptr_eq(pv, video))
            }
            _ => false,
        };
        if same_video {
            units.last_mut().unwrap().push(i);
        } else {
            units.push(vec![i]);
        }
    }
    type Decoded = Vec<(usize, Result<Vec<f32>, String>)>;
    let decoded: Vec<Decoded> = units
        .par_iter()
        .map(|unit| match &items[unit[0]].kind {
            FrameKind::Image { dir } => {
                let path = dir.join(&items[unit[0]].source);
                vec![(
                    unit[0],
                    load_image(&path, size, config.options.decode.jpeg_decoding),
                )]
            }
            FrameKind::Broken { reason } => vec![(unit[0], Err(reason.clone()))],
            FrameKind::VideoFrame { video, .. } => {
                let indices: Vec<usize> = unit
                    .iter()
                    .map(|&i| match &items[i].kind {
                        FrameKind::VideoFrame { index, .. } => *index,
                        _ => unreachable!(),
                    })
                    .collect();
                unit.iter()
                    .copied()
                    .zip(streams.read(video, &indices, size))
                    .collect()
            }
        })
        .collect();
    let mut ready = Vec::new();
    let mut batch_pixels = Vec::new();
    let mut failed = Vec::new();
    for (i, result) in decoded.into_iter().flatten() {
        let item = &items[i];
        let outcome = result.and_then(|pixels| {
            let (region, region_source) = region_of(item, index)?;
            let (speed, speed_imputed) = match item.speed {
                // The models take f32: 1e39 is a finite f64 but an infinite f32.
                Some(s) if (s as f32).is_finite() => (s as f32, false),
                Some(s) => return Err(format!("speed {s} is not a finite 32-bit number")),
                None => (config.options.default_speed, true),
            };
            Ok((
                Prepared {
                    item: i,
                    speed,
                    speed_imputed,
                    region,
                    region_source,
                },
                pixels,
            ))
        });
        match outcome {
            Ok((p, pixels)) => {
                if batch_pixels.is_empty() {
                    batch_pixels.reserve_exact(pixels.len() * range_len);
                }
                batch_pixels.extend_from_slice(&pixels);
                ready.push(p);
            }
            Err(reason) => failed.push((i, reason)),
        }
    }
    (ready, batch_pixels, failed)
}

/// The frame's region (an index into the map's vocabulary) and how it was found.
fn region_of(item: &WorkItem, index: &RegionIndex) -> Result<(usize, &'static str), String> {
    // Without GPS (or outside the map) the city-level id; a map without city-level ids (before
    // anyd 0.2) gives the region nearest the city's origin, and the source says so.
    let city = |outside: bool| {
        index
            .city_region(&item.city)
            .map(|hit| (hit.region, index.city_source(&hit, outside)))
    };
    if let (Some(lat), Some(lon)) = (item.lat, item.lon) {
        if let Some(hit) = index.lookup(lat, lon) {
            return Ok((hit.region, "gps"));
        }
        return city(true).ok_or_else(|| {
            format!(
                "GPS {lat},{lon} is outside the region map and city {:?} is not in it",
                item.city
            )
        });
    }
    city(false).ok_or_else(|| {
        format!(
            "city {:?} is not in the region map and the frame has no GPS",
            item.city
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[cfg(target_os = "linux")]
    fn nice_of_this_thread() -> i32 {
        // SAFETY: as in `lower_priority`.
        unsafe {
            let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
            libc::getpriority(libc::PRIO_PROCESS, tid)
        }
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn decode_threads_run_below_the_callers_priority() {
        let caller = nice_of_this_thread();
        let pool = decode_pool(2).unwrap();
        let nice: Vec<i32> = pool.broadcast(|_| nice_of_this_thread());
        assert_eq!(nice.len(), 2);
        for n in nice {
            assert_eq!(n, (caller + DECODE_NICENESS).min(19), "caller at {caller}");
        }
        // The caller's own priority is untouched: the models run at the job's.
        assert_eq!(nice_of_this_thread(), caller);
    }
}
