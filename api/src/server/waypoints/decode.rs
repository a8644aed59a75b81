//! A frame's image, from bytes to the models' input: its size read from the header first and
//! held against the pixel budgets ([`PixelBudget`](crate::PixelBudget)), then decoded (blocking
//! CPU work) and preprocessed.

use std::io::Cursor;
use std::sync::atomic::Ordering::Relaxed;

use super::super::metrics::Metrics;
use super::super::models::Models;
use super::super::problem::ApiError;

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
