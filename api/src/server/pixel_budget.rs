//! [`PixelBudget`]: the decoded pixels of all requests together, bounded. The waypoint handlers
//! hold a frame's pixels here before decoding it; the state owns the one budget of the process.

use std::sync::Arc;

use tokio::sync::{OwnedSemaphorePermit, Semaphore};

/// Pixels per permit of [`PixelBudget`]: a tokio semaphore counts in `u32`, too few for pixels.
const PIXELS_PER_PERMIT: usize = 4096;

/// The pixels the whole process may be decoding at once (`max_decoding_pixels`): a frame waits
/// for its pixels before its decode starts, so concurrent requests cannot together hold more
/// decoded images than this, however many decoding threads the runtime would start.
///
/// ```
/// # tokio::runtime::Runtime::new().unwrap().block_on(async {
/// let budget = anyd::PixelBudget::new(200 * 4096);
/// let held = budget.hold(150 * 4096 - 10).await; // counted in whole 4096-pixel permits
/// assert_eq!(budget.available(), 50 * 4096);
/// drop(held);
/// assert_eq!(budget.available(), 200 * 4096);
/// # });
/// ```
#[derive(Debug, Clone)]
pub struct PixelBudget {
    semaphore: Arc<Semaphore>,
    permits: usize,
}

impl PixelBudget {
    pub fn new(pixels: usize) -> Self {
        let permits = (pixels / PIXELS_PER_PERMIT).clamp(1, Semaphore::MAX_PERMITS);
        Self {
            semaphore: Arc::new(Semaphore::new(permits)),
            permits,
        }
    }

    /// Waits until `pixels` of the budget are free, and holds them until the permit is dropped.
    /// More than the whole budget waits for the whole budget (the waypoint routes refuse such
    /// frames, by their headers' sizes, before they get here).
    pub async fn hold(&self, pixels: usize) -> OwnedSemaphorePermit {
        let n = pixels.div_ceil(PIXELS_PER_PERMIT).clamp(1, self.permits);
        // At most `MAX_PERMITS` (`usize::MAX >> 3`) by `new`; a `u32` is what tokio takes.
        let n = u32::try_from(n).unwrap_or(u32::MAX);
        self.semaphore
            .clone()
            .acquire_many_owned(n)
            .await
            .expect("the pixel budget's semaphore is never closed")
    }

    /// Pixels free now (in whole permits).
    pub fn available(&self) -> usize {
        self.semaphore.available_permits() * PIXELS_PER_PERMIT
    }
}
