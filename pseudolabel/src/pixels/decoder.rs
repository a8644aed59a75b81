//! Bytes → 8-bit RGB as PIL's `Image.open(p).convert("RGB")` gives them: JPEGs through
//! libjpeg-turbo (at full size, or DCT-scaled as PIL's `draft`), everything else through the image
//! crate.

use image::RgbImage;

/// Why a picture could not be turned into pixels.
#[derive(Debug, thiserror::Error)]
pub enum PixelError {
    /// The bytes are not a JPEG, nor anything else the image crate can read.
    #[error("not a decodable JPEG or PNG: {0}")]
    NotAnImage(String),
    /// libjpeg-turbo refused the JPEG (corrupt or truncated data, unsupported coding).
    #[error("corrupt JPEG: {0}")]
    Jpeg(String),
    /// The picture is larger than the caller allows (checked from the header, before decoding).
    #[error("image is {width}×{height}, larger than the {max_side} px per side allowed")]
    TooLarge {
        /// Width in the header.
        width: usize,
        /// Height in the header.
        height: usize,
        /// The limit.
        max_side: usize,
    },
}

/// JPEG's SOI marker followed by the first marker's 0xFF.
const JPEG_MAGIC: &[u8] = &[0xFF, 0xD8, 0xFF];

/// Decodes a JPEG or PNG to 8-bit RGB exactly as PIL's `Image.open(p).convert("RGB")` does.
///
/// ```
/// let mut png = Vec::new();
/// image::RgbImage::from_pixel(3, 2, image::Rgb([10, 20, 30]))
///     .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)?;
/// let rgb = anyd_pseudolabel::decode(&png)?;
/// assert_eq!((rgb.width(), rgb.height()), (3, 2));
/// assert_eq!(rgb.get_pixel(2, 1).0, [10, 20, 30]);
/// assert!(anyd_pseudolabel::decode(b"not a picture").is_err());
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
pub fn decode(bytes: &[u8]) -> Result<RgbImage, PixelError> {
    decode_within(bytes, usize::MAX)
}

/// [`decode`], refusing pictures wider or taller than `max_side` pixels before allocating them.
///
/// ```
/// let mut png = Vec::new();
/// image::RgbImage::new(300, 20)
///     .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)?;
/// let err = anyd_pseudolabel::decode_within(&png, 256).unwrap_err();
/// assert!(err.to_string().contains("300×20"), "{err}");
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
pub fn decode_within(bytes: &[u8], max_side: usize) -> Result<RgbImage, PixelError> {
    decode_any(bytes, max_side, None)
}

/// JPEGs through libjpeg-turbo (at full size, or scaled towards `draft`'s (width, height) as
/// PIL's `draft` does), everything else through the image crate.
fn decode_any(
    bytes: &[u8],
    max_side: usize,
    draft: Option<(usize, usize)>,
) -> Result<RgbImage, PixelError> {
    if bytes.starts_with(JPEG_MAGIC) {
        return decode_jpeg(bytes, max_side, draft);
    }
    decode_other(bytes, max_side)
}

/// How JPEGs are decoded before the resize to the model input.
///
/// ```
/// use anyd_pseudolabel::JpegDecoding;
/// assert_eq!(JpegDecoding::default(), JpegDecoding::Exact);
/// assert_eq!("draft".parse::<JpegDecoding>(), Ok(JpegDecoding::Draft));
/// assert_eq!(JpegDecoding::Draft.to_string(), "draft");
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum JpegDecoding {
    /// Full size, then the bilinear resize: exactly the training code's pixels
    /// (`Image.open(p).convert("RGB").resize(size, Image.BILINEAR)`).
    #[default]
    Exact,
    /// libjpeg's DCT-domain downscale first, by the largest of 1/2, 1/4, 1/8 that keeps the
    /// picture at least the model input, then the same resize: PIL with `im.draft("RGB", size)`
    /// before `convert`, byte for byte (see [`decode_draft`]). Much less decoding work on frames
    /// two or more times the model input, but the pixels are not the ones the models were
    /// trained on, so labels move a little (`pseudolabel/README.md`, "Performance", gives the
    /// measured difference under "What draft decoding costs in accuracy").
    Draft,
}

impl JpegDecoding {
    /// Decodes a picture for a model whose input is `(height, width)`: [`decode_within`] when
    /// exact, [`decode_draft`] towards that size when draft.
    ///
    /// ```
    /// use anyd_pseudolabel::JpegDecoding;
    /// let mut jpeg = Vec::new();
    /// image::RgbImage::from_pixel(640, 384, image::Rgb([90, 120, 150]))
    ///     .write_to(&mut std::io::Cursor::new(&mut jpeg), image::ImageFormat::Jpeg)?;
    /// let exact = JpegDecoding::Exact.decode(&jpeg, usize::MAX, (48, 80))?;
    /// let draft = JpegDecoding::Draft.decode(&jpeg, usize::MAX, (48, 80))?;
    /// assert_eq!((exact.dimensions(), draft.dimensions()), ((640, 384), (80, 48)));
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn decode(
        self,
        bytes: &[u8],
        max_side: usize,
        (height, width): (usize, usize),
    ) -> Result<RgbImage, PixelError> {
        let draft = (self == JpegDecoding::Draft).then_some((width, height));
        decode_any(bytes, max_side, draft)
    }
}

impl std::fmt::Display for JpegDecoding {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            JpegDecoding::Exact => "exact",
            JpegDecoding::Draft => "draft",
        })
    }
}

impl std::str::FromStr for JpegDecoding {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "exact" => Ok(JpegDecoding::Exact),
            "draft" => Ok(JpegDecoding::Draft),
            other => Err(format!(
                "JPEG decoding {other:?}: expected \"exact\" or \"draft\""
            )),
        }
    }
}

/// How frames' pictures are decoded, the setting `anyd pseudolabel run` and `anyd serve` share
/// (both flatten this struct, with the `clap` feature: `--jpeg-decoding`, and `jpeg_decoding` in
/// the server's TOML file).
///
/// ```
/// let d = anyd_pseudolabel::DecodeOptions::default();
/// assert_eq!(d.jpeg_decoding, anyd_pseudolabel::JpegDecoding::Exact);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::Args))]
#[serde(default, deny_unknown_fields)]
pub struct DecodeOptions {
    /// How JPEG frames are decoded: exact gives the training code's pixels (PIL's full decode,
    /// then its bilinear resize); draft lets libjpeg shrink the picture by 1/2, 1/4 or 1/8 while
    /// decoding (PIL's Image.draft), several times faster on frames much larger than the model
    /// input, at the cost of pixels the models were not trained on.
    #[cfg_attr(
        feature = "clap",
        arg(
            long, value_name = "MODE", value_parser = str::parse::<JpegDecoding>,
            default_value_t = DecodeOptions::default().jpeg_decoding
        )
    )]
    pub jpeg_decoding: JpegDecoding,
}

/// The DCT scale denominator PIL's `draft` picks for a `width`×`height` JPEG and a `target`
/// (width, height): the largest of 8, 4, 2 that divides neither side below the target, else 1.
///
/// ```
/// use anyd_pseudolabel::draft_scale;
/// assert_eq!(draft_scale(1920, 1080, (80, 48)), 8);  // 240×135
/// assert_eq!(draft_scale(333, 201, (80, 48)), 4);    // 84×51
/// assert_eq!(draft_scale(160, 96, (80, 48)), 2);     // 80×48
/// assert_eq!(draft_scale(120, 72, (80, 48)), 1);
/// ```
pub fn draft_scale(width: usize, height: usize, (w, h): (usize, usize)) -> usize {
    let fits = (width / w.max(1)).min(height / h.max(1));
    [8, 4, 2].into_iter().find(|&s| fits >= s).unwrap_or(1)
}

/// Decodes like [`decode_within`], but a JPEG is scaled down in the DCT domain by
/// [`draft_scale`] as it is decoded (to ⌈width/s⌉×⌈height/s⌉), as PIL's
/// `im = Image.open(p); im.draft("RGB", target); im.convert("RGB")` does. Other formats decode
/// at full size.
///
/// ```
/// let mut jpeg = Vec::new();
/// image::RgbImage::from_pixel(640, 384, image::Rgb([90, 120, 150]))
///     .write_to(&mut std::io::Cursor::new(&mut jpeg), image::ImageFormat::Jpeg)?;
/// let rgb = anyd_pseudolabel::decode_draft(&jpeg, usize::MAX, (80, 48))?;
/// assert_eq!(rgb.dimensions(), (80, 48));
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
pub fn decode_draft(
    bytes: &[u8],
    max_side: usize,
    target: (usize, usize),
) -> Result<RgbImage, PixelError> {
    decode_any(bytes, max_side, Some(target))
}

/// libjpeg-turbo decoding, at full size or (`draft`: the target width, height) scaled as PIL's
/// `draft` does.
///
/// A fresh handle per image (≈ 0.35 µs against ≈ 110 µs for a 160×96 decode): a reused handle
/// keeps the previous image's quantisation tables, so an abbreviated JPEG would decode with
/// another frame's tables, and the error for a corrupt file would depend on which frame the
/// thread decoded before (PIL, too, starts each image afresh).
fn decode_jpeg(
    bytes: &[u8],
    max_side: usize,
    draft: Option<(usize, usize)>,
) -> Result<RgbImage, PixelError> {
    let jpeg = |e: turbojpeg::Error| PixelError::Jpeg(e.to_string());
    let mut decompressor = turbojpeg::Decompressor::new().map_err(jpeg)?;
    let header = decompressor.read_header(bytes).map_err(|e| match e {
        // libjpeg accepts a stream that ends before its first frame header as "tables only"
        // and leaves the size unset (-1), which the binding reports as an overflow.
        turbojpeg::Error::IntegerOverflow(_) => {
            PixelError::Jpeg("the data holds no image (truncated, or tables only)".into())
        }
        e => jpeg(e),
    })?;
    if header.width > max_side || header.height > max_side {
        return Err(PixelError::TooLarge {
            width: header.width,
            height: header.height,
            max_side,
        });
    }
    let scale = match draft {
        // libjpeg cannot scale lossless JPEGs, so they decode at full size (what PIL's draft
        // gives for them is untested: its size bookkeeping assumes the scaling happened).
        Some(t) if !header.is_lossless => draft_scale(header.width, header.height, t),
        _ => 1,
    };
    let (width, height) = if scale > 1 {
        let factor = turbojpeg::ScalingFactor::new(1, scale);
        decompressor.set_scaling_factor(factor).map_err(jpeg)?;
        // ⌈side / scale⌉, as libjpeg's scaled output and PIL's draft size.
        (factor.scale(header.width), factor.scale(header.height))
    } else {
        (header.width, header.height)
    };
    // Four-channel JPEGs (CMYK, and YCCK which libjpeg turns into CMYK) decode to CMYK and are
    // converted below as PIL does; everything else straight to RGB.
    let cmyk = matches!(
        header.colorspace,
        turbojpeg::Colorspace::CMYK | turbojpeg::Colorspace::YCCK
    );
    let (channels, format) = if cmyk {
        (4, turbojpeg::PixelFormat::CMYK)
    } else {
        (3, turbojpeg::PixelFormat::RGB)
    };
    let mut pixels = vec![0u8; channels * width * height];
    let image = turbojpeg::Image {
        pixels: pixels.as_mut_slice(),
        width,
        pitch: channels * width,
        height,
        format,
    };
    decompressor.decompress(bytes, image).map_err(jpeg)?;
    if cmyk {
        pixels = cmyk_to_rgb(&pixels);
    }
    let too_big = || PixelError::Jpeg(format!("{width}×{height} does not fit in u32"));
    let (w, h) = (
        u32::try_from(width).map_err(|_| too_big())?,
        u32::try_from(height).map_err(|_| too_big())?,
    );
    Ok(RgbImage::from_raw(w, h, pixels).expect("3·w·h bytes"))
}

/// CMYK as libjpeg stores it to RGB, as PIL's `Image.open(p).convert("RGB")` does: PIL reads
/// every CMYK JPEG as inverted ("CMYK;I", Adobe's convention, which is what Photoshop and PIL
/// write), then per channel `255 − k − c·(255 − k)/255` in its fixed-point rounding.
fn cmyk_to_rgb(raw: &[u8]) -> Vec<u8> {
    // (a·b + 128) / 255, rounded, as Pillow's MULDIV255.
    let muldiv255 = |a: i32, b: i32| {
        let t = a * b + 128;
        ((t >> 8) + t) >> 8
    };
    let mut out = Vec::with_capacity(raw.len() / 4 * 3);
    for px in raw.chunks_exact(4) {
        let [c, m, y, k] = [px[0], px[1], px[2], px[3]].map(|v| 255 - v as i32);
        let nk = 255 - k;
        for v in [c, m, y] {
            out.push((nk - muldiv255(v, nk)).clamp(0, 255) as u8);
        }
    }
    out
}

/// PNG and the rest through the image crate (lossless formats decode identically anywhere).
fn decode_other(bytes: &[u8], max_side: usize) -> Result<RgbImage, PixelError> {
    let not_image = |e: image::ImageError| PixelError::NotAnImage(e.to_string());
    let reader = image::ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| PixelError::NotAnImage(e.to_string()))?;
    if reader.format().is_none() {
        return Err(PixelError::NotAnImage(
            "the bytes are not a known image format".into(),
        ));
    }
    let decoder = reader.into_decoder().map_err(not_image)?;
    let (width, height) = image::ImageDecoder::dimensions(&decoder);
    if width as usize > max_side || height as usize > max_side {
        return Err(PixelError::TooLarge {
            width: width as usize,
            height: height as usize,
            max_side,
        });
    }
    Ok(image::DynamicImage::from_decoder(decoder)
        .map_err(not_image)?
        .into_rgb8())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_truncated_jpeg_is_an_error_not_a_partial_picture() {
        let jpeg = sample_jpeg();
        assert_eq!(decode(&jpeg).unwrap().dimensions(), (64, 48));
        let err = decode(&jpeg[..jpeg.len() / 2]).unwrap_err();
        assert!(matches!(err, PixelError::Jpeg(_)), "{err}");
    }

    fn sample_jpeg() -> Vec<u8> {
        let mut jpeg = Vec::new();
        let img = RgbImage::from_fn(64, 48, |x, y| image::Rgb([x as u8 * 4, y as u8 * 5, 99]));
        img.write_to(
            &mut std::io::Cursor::new(&mut jpeg),
            image::ImageFormat::Jpeg,
        )
        .unwrap();
        jpeg
    }

    /// The same JPEG with its DQT segments cut out: an "abbreviated" image that relies on
    /// tables from elsewhere.
    fn without_quant_tables(jpeg: &[u8]) -> Vec<u8> {
        let mut out = jpeg[..2].to_vec();
        let mut at = 2;
        while at + 4 <= jpeg.len() && jpeg[at] == 0xFF && jpeg[at + 1] != 0xDA {
            let len = u16::from_be_bytes([jpeg[at + 2], jpeg[at + 3]]) as usize;
            if jpeg[at + 1] != 0xDB {
                out.extend_from_slice(&jpeg[at..at + 2 + len]);
            }
            at += 2 + len;
        }
        out.extend_from_slice(&jpeg[at..]);
        assert!(out.len() < jpeg.len(), "the sample JPEG had no DQT segment");
        out
    }

    #[test]
    fn a_decode_does_not_depend_on_what_the_thread_decoded_before() {
        let garbage = b"\xff\xd8\xff\xe0 definitely not a JPEG";
        let jpeg = sample_jpeg();
        let abbreviated = without_quant_tables(&jpeg);
        // On a thread that has decoded nothing yet...
        let (first_garbage, first_abbreviated) = std::thread::spawn(move || {
            (
                decode(garbage).unwrap_err().to_string(),
                decode(&without_quant_tables(&sample_jpeg())).is_err(),
            )
        })
        .join()
        .unwrap();
        // ...and on one that has just decoded a full JPEG (whose tables it could reuse).
        decode(&jpeg).unwrap();
        assert_eq!(decode(garbage).unwrap_err().to_string(), first_garbage);
        decode(&jpeg).unwrap();
        assert!(
            first_abbreviated,
            "an image without tables decoded on a fresh thread"
        );
        let second = decode(&abbreviated).map(|_| "decoded with the previous frame's tables");
        assert!(matches!(second, Err(PixelError::Jpeg(_))), "{second:?}");
        assert!(first_garbage.contains("no image"), "{first_garbage}");
    }
}
