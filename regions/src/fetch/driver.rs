//! The download of the pages still missing: `max_in_flight` workers take tiles off one queue and
//! fetch their pages in order; this loop is the manifest's one writer, recording each page the
//! workers report.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use tokio::sync::mpsc;

use super::client::Client;
use super::manifest::write_file;
use super::page::{self, Downloaded};
use super::progress::Progress;
use super::{FetchConfig, FetchError, FetchEvent, FetchManifest, FetchProgress, Tile};

/// What all workers share.
struct Shared {
    client: Client,
    page_size: usize,
    dir: PathBuf,
    /// Tiles not yet done, with the first page to request.
    queue: Mutex<VecDeque<(Tile, u32)>>,
    /// Set on the first fatal error: workers finish their current page and take no more.
    stop: AtomicBool,
}

/// Downloads the `pending` tiles' pages into `dir`, rewriting the manifest at `manifest_path`
/// after each. On the first error the other workers finish their current page, and that error is
/// returned once all have stopped.
pub(super) async fn download_pending(
    config: &FetchConfig,
    dir: &Path,
    pending: VecDeque<(Tile, u32)>,
    manifest: &mut FetchManifest,
    manifest_path: &Path,
    progress: &mut Progress<impl FnMut(&FetchProgress)>,
) -> Result<(), FetchError> {
    let shared = Arc::new(Shared {
        client: Client::new(config)?,
        page_size: config.page_size,
        dir: dir.to_path_buf(),
        queue: Mutex::new(pending),
        stop: AtomicBool::new(false),
    });
    let (tx, mut rx) = mpsc::unbounded_channel();
    let mut workers = tokio::task::JoinSet::new();
    for _ in 0..config.max_in_flight {
        let (shared, tx) = (shared.clone(), tx.clone());
        workers.spawn(async move { work(&shared, &tx).await });
    }
    drop(tx);

    // One writer for the manifest: workers report, this loop records and tells the caller.
    while let Some(event) = rx.recv().await {
        if let FetchEvent::PageFetched {
            tile, page, points, ..
        } = &event
        {
            manifest.add_page(*tile, *page, *points);
            manifest.write(manifest_path).await?;
        }
        progress.report(event);
    }

    let mut first_error = None;
    while let Some(joined) = workers.join_next().await {
        let result = joined.unwrap_or_else(|e| panic!("fetch worker panicked: {e}"));
        if let Err(e) = result {
            first_error.get_or_insert(e);
        }
    }
    first_error.map_or(Ok(()), Err)
}

/// One worker: takes tiles off the queue and fetches their pages in order (a page's point count
/// decides whether there is a next one, so pages of a tile cannot overlap).
async fn work(shared: &Shared, tx: &mpsc::UnboundedSender<FetchEvent>) -> Result<(), FetchError> {
    loop {
        let next = shared.queue.lock().expect("queue lock").pop_front();
        let Some((tile, mut page)) = next else {
            return Ok(());
        };
        loop {
            if shared.stop.load(Ordering::SeqCst) {
                return Ok(());
            }
            let downloaded = page::download(
                &shared.client,
                &tile,
                page,
                shared.page_size,
                tx,
                &shared.stop,
            )
            .await;
            let Downloaded {
                body,
                points,
                attempts,
            } = match downloaded {
                Ok(Some(ok)) => ok,
                Ok(None) => return Ok(()), // stopped by another worker's error
                Err(e) => {
                    shared.stop.store(true, Ordering::SeqCst);
                    return Err(e);
                }
            };
            if let Err(e) = write_file(shared.dir.join(tile.page_file(page)), body).await {
                shared.stop.store(true, Ordering::SeqCst);
                return Err(e);
            }
            // The receiver lives until every worker is done, so sends cannot fail.
            let _ = tx.send(FetchEvent::PageFetched {
                tile: tile.index,
                page,
                points,
                attempts,
            });
            if points < shared.page_size {
                let _ = tx.send(FetchEvent::TileComplete { tile: tile.index });
                break;
            }
            page += 1;
        }
    }
}
