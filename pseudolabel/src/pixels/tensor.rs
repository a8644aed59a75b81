//! Decoded pixels → the model input: the one home of the image → tensor step, shared by image
//! files, video frames and the server's uploads.

use std::path::Path;

use image::RgbImage;

use super::{resize_bilinear, JpegDecoding};

/// The model input of a decoded picture: resized to `(height, width)` with [`resize_bilinear`]
/// (not at all when it already has that size, like the training code), then CHW floats in [0, 1]
/// (`value / 255`).
///
/// ```
/// let img = image::RgbImage::from_pixel(40, 30, image::Rgb([255, 0, 51]));
/// let px = anyd_pseudolabel::model_input(&img, (2, 3));
/// assert_eq!(px.len(), 3 * 2 * 3);
/// assert_eq!(&px[..6], &[1.0; 6]); // the red plane
/// assert!((px[12] - 0.2).abs() < 1e-6); // the blue plane
/// ```
pub fn model_input(image: &RgbImage, (height, width): (usize, usize)) -> Vec<f32> {
    if image.width() as usize == width && image.height() as usize == height {
        return rgb8_to_chw(image.as_raw(), (height, width));
    }
    let resized = resize_bilinear(image, width as u32, height as u32);
    rgb8_to_chw(resized.as_raw(), (height, width))
}

/// Interleaved RGB8 bytes (`H·W·3`, already at the model size) to CHW floats in [0, 1].
fn rgb8_to_chw(bytes: &[u8], (height, width): (usize, usize)) -> Vec<f32> {
    let plane = height * width;
    let mut out = vec![0f32; 3 * plane];
    let (r, rest) = out.split_at_mut(plane);
    let (g, b) = rest.split_at_mut(plane);
    for (i, px) in bytes.chunks_exact(3).take(plane).enumerate() {
        r[i] = px[0] as f32 / 255.0;
        g[i] = px[1] as f32 / 255.0;
        b[i] = px[2] as f32 / 255.0;
    }
    out
}

/// Decodes and resizes one image file to `(h, w)`, CHW floats in [0, 1]. With
/// [`JpegDecoding::Exact`] these are the training code's PIL pixels ([`crate::pixels`]).
pub fn load_image(
    path: &Path,
    size: (usize, usize),
    decoding: JpegDecoding,
) -> Result<Vec<f32>, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("reading {}: {e}", path.display()))?;
    let rgb = decoding
        .decode(&bytes, super::MAX_IMAGE_SIDE, size)
        .map_err(|e| format!("decoding {}: {e}", path.display()))?;
    Ok(model_input(&rgb, size))
}
