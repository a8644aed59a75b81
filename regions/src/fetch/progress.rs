//! What a fetch tells its caller as it goes: each [`FetchEvent`] with the running totals.

use std::time::Duration;

/// What happened, as reported to the progress callback of [`fetch`](super::fetch).
#[derive(Debug, Clone, PartialEq)]
pub enum FetchEvent {
    /// A valid page was found on disk and will not be requested.
    PageCached {
        tile: usize,
        page: u32,
        points: usize,
    },
    /// A page was downloaded, validated and written.
    PageFetched {
        tile: usize,
        page: u32,
        points: usize,
        attempts: u32,
    },
    /// A request failed in a retryable way; the next attempt follows after `delay`.
    Retrying {
        tile: usize,
        page: u32,
        attempt: u32,
        delay: Duration,
        reason: String,
    },
    /// A tile's last page is on disk.
    TileComplete { tile: usize },
}

/// An event together with running totals.
#[derive(Debug, Clone, PartialEq)]
pub struct FetchProgress {
    pub event: FetchEvent,
    pub tiles_total: usize,
    pub tiles_complete: usize,
    pub pages_done: usize,
    pub points_done: usize,
}

/// The running totals of one fetch, and the caller's callback that hears of each event.
pub(super) struct Progress<F> {
    pub tiles_total: usize,
    pub tiles_complete: usize,
    pub pages_done: usize,
    pub points_done: usize,
    pub pages_fetched: usize,
    pub pages_cached: usize,
    pub retries: u32,
    callback: F,
}

impl<F: FnMut(&FetchProgress)> Progress<F> {
    pub(super) fn new(tiles_total: usize, callback: F) -> Self {
        Progress {
            tiles_total,
            tiles_complete: 0,
            pages_done: 0,
            points_done: 0,
            pages_fetched: 0,
            pages_cached: 0,
            retries: 0,
            callback,
        }
    }

    /// Counts `event` into the totals, then tells the caller.
    pub(super) fn report(&mut self, event: FetchEvent) {
        match &event {
            FetchEvent::PageCached { points, .. } => {
                self.pages_done += 1;
                self.points_done += points;
                self.pages_cached += 1;
            }
            FetchEvent::PageFetched { points, .. } => {
                self.pages_done += 1;
                self.points_done += points;
                self.pages_fetched += 1;
            }
            FetchEvent::Retrying { .. } => self.retries += 1,
            FetchEvent::TileComplete { .. } => self.tiles_complete += 1,
        }
        (self.callback)(&FetchProgress {
            event,
            tiles_total: self.tiles_total,
            tiles_complete: self.tiles_complete,
            pages_done: self.pages_done,
            points_done: self.points_done,
        })
    }
}
