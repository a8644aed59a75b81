//! A frame's image, from bytes to the models' input: its size read from the header first and
//! held against the pixel budgets ([`PixelBudget`]), then decoded (blocking CPU work) and
//! preprocessed.

use std::io::Cursor;
use std::sync::atomic::Ordering::Relaxed;
use std::sync::Arc;

use tokio::sync::{OwnedSemaphorePermit, Semaphore};

use super::super::metrics::Metrics;
use super::super::models::Models;
use super::super::problem::ApiError;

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
    /// More than the whole budget waits for the whole budget ([`decode_size`] refuses such
    /// frames before they get here).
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

fn not_image(prefix: &str, detail: String) -> ApiError {
    ApiError::unprocessable(
        "invalid-image",
        format!("{prefix}image is not a decodable JPEG or PNG"),
        detail,
    )
}

/// The width × height a JPEG's or PNG's header declares, refused when no decode could be
/// allowed: over `max_pixels` (the process's decoding budget) it is 413.
pub(super) fn decode_size(
    bytes: &[u8],
    prefix: &str,
    max_pixels: usize,
) -> Result<usize, ApiError> {
    let reader = image::ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| not_image(prefix, e.to_string()))?;
    match reader.format() {
        Some(image::ImageFormat::Jpeg | image::ImageFormat::Png) => {}
        Some(other) => {
            return Err(not_image(
                prefix,
                format!("the bytes are {other:?}, not JPEG or PNG"),
            ))
        }
        None => {
            return Err(not_image(
                prefix,
                "the bytes are not a known image format".into(),
            ))
        }
    }
    let (w, h) = reader
        .into_dimensions()
        .map_err(|e| not_image(prefix, e.to_string()))?;
    let pixels = w as usize * h as usize;
    if pixels > max_pixels {
        return Err(ApiError::too_large(
            "image-too-many-pixels",
            format!("{prefix}image has too many pixels"),
            format!("{w}×{h} = {pixels} pixels; at most {max_pixels} (max_decoding_pixels)"),
        ));
    }
    Ok(pixels)
}

/// Decodes a JPEG/PNG within the side limit and preprocesses it for the models (blocking CPU
/// work: call it off the async workers).
pub(super) fn decode_and_preprocess(
    models: &Models,
    metrics: &Metrics,
    bytes: &[u8],
    prefix: &str,
) -> Result<Vec<f32>, ApiError> {
    // The pseudo-labeller's decoder (libjpeg-turbo for JPEG), so a frame served here gets the
    // same pixels as in `anyd pseudolabel run` with the same `jpeg_decoding` (exact: as in
    // training, PIL's, byte for byte).
    let [h, w] = models.info.input_size;
    let rgb = models
        .jpeg_decoding
        .decode(bytes, anyd_pseudolabel::MAX_IMAGE_SIDE, (h, w))
        .map_err(|e| not_image(prefix, e.to_string()))?;
    metrics.images_decoded.fetch_add(1, Relaxed);
    Ok(models.model_input(&rgb))
}
