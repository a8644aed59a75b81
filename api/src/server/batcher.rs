//! Dynamic batching: frames from concurrent requests are collected into one inference call.
//!
//! A dedicated OS thread owns the model call, so inference never blocks the async runtime's
//! workers. The first frame of a batch waits at most `max_wait` for company; a batch is cut at
//! `max_batch` frames. The queue is bounded: when it is full, [`Batcher::submit`] fails at once
//! (the service answers 503) instead of letting latency grow without bound.

use std::sync::mpsc::{self, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::sync::oneshot;

use super::metrics::Metrics;

/// Why a frame got no answer.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum BatchError {
    #[error("the inference queue is full ({0} frames waiting)")]
    QueueFull(usize),
    #[error("inference failed: {0}")]
    Inference(String),
    #[error("the inference thread stopped")]
    Stopped,
}

struct Job<I, O> {
    input: I,
    reply: oneshot::Sender<Result<O, BatchError>>,
}

/// A handle to one inference thread; cloning shares the thread. The thread ends when the last
/// handle is dropped and the queue is drained, so a reload never drops queued frames.
///
/// ```
/// use anyd::{Batcher, Metrics};
/// use std::{sync::Arc, time::Duration};
/// let metrics = Arc::new(Metrics::new(Vec::<String>::new()));
/// let double = |xs: Vec<i32>| Ok(xs.into_iter().map(|x| x * 2).collect());
/// let batcher = Batcher::spawn("double", double, 8, Duration::from_millis(1), 16, metrics).unwrap();
/// let rt = tokio::runtime::Builder::new_current_thread().build().unwrap();
/// assert_eq!(rt.block_on(batcher.submit(21)).unwrap(), 42);
/// ```
pub struct Batcher<I, O> {
    tx: SyncSender<Job<I, O>>,
    capacity: usize,
}

impl<I, O> Clone for Batcher<I, O> {
    fn clone(&self) -> Self {
        Self {
            tx: self.tx.clone(),
            capacity: self.capacity,
        }
    }
}

impl<I, O> std::fmt::Debug for Batcher<I, O> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Batcher")
            .field("capacity", &self.capacity)
            .finish()
    }
}

impl<I: Send + 'static, O: Send + 'static> Batcher<I, O> {
    /// Starts the inference thread. `predict` gets up to `max_batch` inputs and must return one
    /// output per input, in order.
    pub fn spawn<F>(
        name: &str,
        predict: F,
        max_batch: usize,
        max_wait: Duration,
        queue: usize,
        metrics: Arc<Metrics>,
    ) -> std::io::Result<Self>
    where
        F: Fn(Vec<I>) -> Result<Vec<O>, String> + Send + 'static,
    {
        let (tx, rx) = mpsc::sync_channel::<Job<I, O>>(queue);
        let max_batch = max_batch.max(1);
        std::thread::Builder::new()
            .name(format!("anyd-infer-{name}"))
            .spawn(move || {
                while let Ok(first) = rx.recv() {
                    let deadline = Instant::now() + max_wait;
                    let mut jobs = vec![first];
                    while jobs.len() < max_batch {
                        let left = deadline.saturating_duration_since(Instant::now());
                        match rx.recv_timeout(left) {
                            Ok(job) => jobs.push(job),
                            Err(RecvTimeoutError::Timeout | RecvTimeoutError::Disconnected) => {
                                break
                            }
                        }
                    }
                    run_batch(&predict, jobs, &metrics);
                }
            })?;
        Ok(Self {
            tx,
            capacity: queue,
        })
    }

    /// Queues one input and waits for its output.
    pub async fn submit(&self, input: I) -> Result<O, BatchError> {
        self.enqueue(input)?
            .await
            .map_err(|_| BatchError::Stopped)?
    }

    /// Queues one input; the returned receiver gets its output. Fails at once when full.
    pub fn enqueue(
        &self,
        input: I,
    ) -> Result<oneshot::Receiver<Result<O, BatchError>>, BatchError> {
        let (reply, rx) = oneshot::channel();
        match self.tx.try_send(Job { input, reply }) {
            Ok(()) => Ok(rx),
            Err(TrySendError::Full(_)) => Err(BatchError::QueueFull(self.capacity)),
            Err(TrySendError::Disconnected(_)) => Err(BatchError::Stopped),
        }
    }
}

fn run_batch<I, O, F>(predict: &F, mut jobs: Vec<Job<I, O>>, metrics: &Metrics)
where
    F: Fn(Vec<I>) -> Result<Vec<O>, String>,
{
    // Frames whose request has ended (timed out, disconnected) are not worth a model call.
    let waiting = jobs.len();
    jobs.retain(|j| !j.reply.is_closed());
    let skipped = (waiting - jobs.len()) as u64;
    metrics
        .inference_skipped
        .fetch_add(skipped, std::sync::atomic::Ordering::Relaxed);
    if jobs.is_empty() {
        return;
    }
    let n = jobs.len();
    let (inputs, replies): (Vec<I>, Vec<_>) = jobs.into_iter().map(|j| (j.input, j.reply)).unzip();
    let started = Instant::now();
    // A panicking model call must not take the thread (and every later request) down with it.
    let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| predict(inputs)))
        .unwrap_or_else(|_| Err("the model call panicked".to_string()));
    metrics
        .inference_seconds
        .observe(started.elapsed().as_secs_f64());
    metrics.inference_batch_size.observe(n as f64);
    match result {
        Ok(outputs) if outputs.len() == n => {
            for (reply, out) in replies.into_iter().zip(outputs) {
                // The requester may have gone (timeout, disconnect); that is not an error here.
                let _ = reply.send(Ok(out));
            }
        }
        Ok(outputs) => {
            metrics
                .inference_errors
                .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            let msg = format!(
                "the model returned {} outputs for {n} inputs",
                outputs.len()
            );
            for reply in replies {
                let _ = reply.send(Err(BatchError::Inference(msg.clone())));
            }
        }
        Err(msg) => {
            metrics
                .inference_errors
                .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            for reply in replies {
                let _ = reply.send(Err(BatchError::Inference(msg.clone())));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicUsize, Ordering};

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn concurrent_frames_share_calls_and_keep_their_order() {
        let calls = Arc::new(AtomicUsize::new(0));
        let largest = Arc::new(AtomicUsize::new(0));
        let (c, l) = (calls.clone(), largest.clone());
        let metrics = Arc::new(Metrics::new(Vec::<String>::new()));
        let batcher = Batcher::spawn(
            "test",
            move |xs: Vec<u64>| {
                c.fetch_add(1, Ordering::SeqCst);
                l.fetch_max(xs.len(), Ordering::SeqCst);
                Ok(xs.into_iter().map(|x| x * x).collect())
            },
            16,
            Duration::from_millis(20),
            256,
            metrics,
        )
        .unwrap();
        let tasks: Vec<_> = (0..64u64)
            .map(|i| {
                let b = batcher.clone();
                tokio::spawn(async move { (i, b.submit(i).await) })
            })
            .collect();
        for t in tasks {
            let (i, out) = t.await.unwrap();
            assert_eq!(out.unwrap(), i * i);
        }
        assert!(calls.load(Ordering::SeqCst) < 64, "no batching happened");
        assert!(
            largest.load(Ordering::SeqCst) <= 16,
            "batch exceeded max_batch"
        );
    }

    #[tokio::test]
    async fn a_failed_call_fails_every_frame_of_it_and_the_next_call_works() {
        let metrics = Arc::new(Metrics::new(Vec::<String>::new()));
        let batcher = Batcher::spawn(
            "test",
            |xs: Vec<i32>| {
                if xs.contains(&-1) {
                    Err("negative input".into())
                } else {
                    Ok(xs)
                }
            },
            4,
            Duration::from_millis(1),
            8,
            metrics,
        )
        .unwrap();
        assert_eq!(
            batcher.submit(-1).await,
            Err(BatchError::Inference("negative input".into()))
        );
        assert_eq!(batcher.submit(5).await, Ok(5));
    }

    #[test]
    fn a_full_queue_refuses_at_once() {
        let metrics = Arc::new(Metrics::new(Vec::<String>::new()));
        let (gate_tx, gate_rx) = std::sync::mpsc::channel::<()>();
        let gate = std::sync::Mutex::new(gate_rx);
        let batcher = Batcher::spawn(
            "test",
            move |xs: Vec<i32>| {
                let _ = gate.lock().unwrap().recv();
                Ok(xs)
            },
            1,
            Duration::ZERO,
            2,
            metrics,
        )
        .unwrap();
        // One frame is taken by the blocked thread, two fill the queue; then the next is refused.
        let mut held = Vec::new();
        let mut refused = None;
        for i in 0..10 {
            match batcher.enqueue(i) {
                Ok(rx) => held.push(rx),
                Err(e) => {
                    refused = Some(e);
                    break;
                }
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        assert_eq!(refused, Some(BatchError::QueueFull(2)));
        assert!(held.len() <= 3);
        drop(gate_tx);
    }
}
