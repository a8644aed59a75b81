//! Pillow-exact pixels: JPEG/PNG decoding and bilinear resizing that reproduce, byte for byte,
//! what the training code feeds its models (`anyd_train.data`:
//! `Image.open(p).convert("RGB").resize((w, h), Image.BILINEAR)`).
//!
//! Why not the image crate's decoder and a SIMD resizer: the models were trained on PIL's pixels,
//! and the ensemble's variance amplifies small input differences. The image crate's JPEG decoder
//! differs from PIL's libjpeg-turbo by up to 4 levels on 12 % of values, and a generic bilinear
//! resize differs from Pillow's fixed-point one by ±1 on 17 %; together they moved the issue's
//! evaluation by up to 3.6e-3 m (`bench/eval_parity.sh`). Here:
//!
//! - **JPEG** goes through libjpeg-turbo (the `turbojpeg` crate, built from its bundled 3.1 source)
//!   with TurboJPEG's defaults, which are PIL's: accurate integer IDCT (ISLOW) and fancy
//!   (triangle) chroma upsampling. Grayscale JPEGs are expanded to RGB by libjpeg, as PIL's
//!   `convert("RGB")` does (R = G = B = Y). CMYK JPEGs are decoded to CMYK and converted with
//!   PIL's formula (`cmyk_to_rgb`), tested against PIL; YCCK ones go through libjpeg's YCCK → CMYK
//!   step first, as in PIL's libjpeg (tested on YCCK JPEGs that TurboJPEG writes, since PIL cannot).
//! - **PNG** (and any other format the image crate reads) stays on the image crate: PNG is
//!   lossless, so 8-bit PNGs decode to the same bytes anywhere.
//! - **Resize** is Pillow's resampling algorithm, reimplemented: a separable convolution, the
//!   horizontal pass first into a `u8` intermediate, then the vertical pass, with 22-bit
//!   fixed-point weights (see [`resize_bilinear`]).
//! - **Draft** ([`decode_draft`], `--jpeg-decoding draft`, opt-in) is PIL's `Image.draft`: libjpeg
//!   scales the JPEG by 1/2, 1/4 or 1/8 while decoding. Byte-equal to PIL with `draft`, but not to
//!   the training code's pixels, so it trades some label accuracy for much less decoding work on
//!   large frames.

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
/// let rgb = anyd_pseudolabel::pixels::decode(&png)?;
/// assert_eq!((rgb.width(), rgb.height()), (3, 2));
/// assert_eq!(rgb.get_pixel(2, 1).0, [10, 20, 30]);
/// assert!(anyd_pseudolabel::pixels::decode(b"not a picture").is_err());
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
/// let err = anyd_pseudolabel::pixels::decode_within(&png, 256).unwrap_err();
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
/// use anyd_pseudolabel::pixels::JpegDecoding;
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
    /// trained on, so labels move a little (the README gives the measured difference).
    Draft,
}

impl JpegDecoding {
    /// Decodes a picture for a model whose input is `(height, width)`: [`decode_within`] when
    /// exact, [`decode_draft`] towards that size when draft.
    ///
    /// ```
    /// use anyd_pseudolabel::pixels::JpegDecoding;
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

/// The DCT scale denominator PIL's `draft` picks for a `width`×`height` JPEG and a `target`
/// (width, height): the largest of 8, 4, 2 that divides neither side below the target, else 1.
///
/// ```
/// use anyd_pseudolabel::pixels::draft_scale;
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
/// let rgb = anyd_pseudolabel::pixels::decode_draft(&jpeg, usize::MAX, (80, 48))?;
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

/// Pillow's fixed-point precision for 8-bit images: 32 bits, less 8 for the value and 2 spare
/// (negative lobes of other filters), so a sum of weighted `u8`s cannot overflow an `i32`.
const PRECISION_BITS: u32 = 32 - 8 - 2;

/// The bilinear (triangle) filter, Pillow's `BILINEAR`: support 1 source pixel at scale 1.
fn triangle(x: f64) -> f64 {
    let x = x.abs();
    if x < 1.0 {
        1.0 - x
    } else {
        0.0
    }
}
const TRIANGLE_SUPPORT: f64 = 1.0;

/// For one axis, the first source index, the tap count and the fixed-point weights of each
/// output index; taps are `ksize` apart in `weights`.
struct Taps {
    first: Vec<usize>,
    count: Vec<usize>,
    weights: Vec<i32>,
    ksize: usize,
}

impl Taps {
    /// Pillow's coefficients for resampling `in_size` samples to `out_size` (whole-image box).
    fn bilinear(in_size: usize, out_size: usize) -> Taps {
        let scale = in_size as f64 / out_size as f64;
        // Shrinking widens the filter to cover every source pixel (antialiasing); enlarging keeps
        // it at one source pixel.
        let filter_scale = scale.max(1.0);
        let support = TRIANGLE_SUPPORT * filter_scale;
        let ksize = support.ceil() as usize * 2 + 1;
        let mut first = Vec::with_capacity(out_size);
        let mut count = Vec::with_capacity(out_size);
        let mut weights = vec![0i32; out_size * ksize];
        let mut k = vec![0f64; ksize];
        for (o, row) in weights.chunks_exact_mut(ksize).enumerate() {
            let center = (o as f64 + 0.5) * scale;
            // Truncation toward zero, then clipping, as Pillow's `(int)` casts do.
            let lo = ((center - support + 0.5) as i64).max(0) as usize;
            let hi = ((center + support + 0.5) as i64).min(in_size as i64) as usize;
            let n = hi.saturating_sub(lo);
            let mut total = 0.0;
            for (x, w) in k.iter_mut().take(n).enumerate() {
                *w = triangle(((x + lo) as f64 - center + 0.5) / filter_scale);
                total += *w;
            }
            for (x, w) in k.iter().take(n).enumerate() {
                let w = if total != 0.0 { w / total } else { *w };
                let fixed = w * (1u32 << PRECISION_BITS) as f64;
                // Round half away from zero, as `(int)(0.5 + w)` / `(int)(-0.5 + w)` do.
                row[x] = if fixed < 0.0 {
                    (fixed - 0.5) as i32
                } else {
                    (fixed + 0.5) as i32
                };
            }
            first.push(lo);
            count.push(n);
        }
        Taps {
            first,
            count,
            weights,
            ksize,
        }
    }

    fn weights(&self, o: usize) -> &[i32] {
        &self.weights[o * self.ksize..o * self.ksize + self.count[o]]
    }
}

/// A fixed-point sum back to a byte: drop the fraction (the sum started at one half, so this
/// rounds), clip to 0..=255.
fn to_u8(sum: i32) -> u8 {
    (sum >> PRECISION_BITS).clamp(0, 255) as u8
}

/// Resizes RGB8 pixels to `width`×`height` exactly as Pillow's
/// `Image.resize((width, height), Image.BILINEAR)` does (Pillow 13, the training code's).
///
/// Pillow's algorithm: per axis, output pixel `i` is centred at `(i + 0.5)·scale` in the source
/// (`scale = in/out`); the triangle filter's support is 1 source pixel, widened to `scale` when
/// shrinking; taps span `[center − support, center + support)` clipped to the image; weights are
/// normalised to sum 1 and turned into integers with 22 fractional bits; each sum starts at one
/// half so the final shift rounds, and is clipped to a byte. The two passes go through a `u8`
/// intermediate, so their order changes the result: rows (horizontal) first, unless the height
/// shrinks by more than twice as many pixels as the width does (`h − H > 2·(w − W)`), then
/// columns first — Pillow 13's rule (python-pillow/Pillow#9549), found and checked here
/// empirically on 1,490 random size pairs where the two orders differ. An axis whose size does
/// not change is not filtered at all.
///
/// ```
/// use anyd_pseudolabel::pixels::resize_bilinear;
/// // A 4×1 ramp 0, 10, 20, 30 halved: the filter, widened to 2 source pixels, weighs pixels 0, 1
/// // and 2 by 0.75, 0.75 and 0.25 for the first output: 12.5 / 1.75 = 7.1 (PIL gives 7 and 23).
/// let ramp = image::RgbImage::from_fn(4, 1, |x, _| image::Rgb([x as u8 * 10, 0, 255]));
/// let half = resize_bilinear(&ramp, 2, 1);
/// assert_eq!(half.get_pixel(0, 0).0, [7, 0, 255]);
/// assert_eq!(half.get_pixel(1, 0).0, [23, 0, 255]);
/// // Same size: the pixels come back unchanged.
/// assert_eq!(resize_bilinear(&ramp, 4, 1), ramp);
/// ```
///
/// # Panics
/// If `width` or `height` is zero while the source is not empty (Pillow refuses those too).
pub fn resize_bilinear(src: &RgbImage, width: u32, height: u32) -> RgbImage {
    let (sw, sh) = (src.width() as usize, src.height() as usize);
    let (dw, dh) = (width as usize, height as usize);
    assert!(
        (dw > 0 && dh > 0) || sw * sh == 0,
        "resize_bilinear: target {width}×{height} is empty"
    );
    if sw * sh == 0 || dw * dh == 0 {
        return RgbImage::new(width, height);
    }
    let horizontal = (sw != dw).then(|| Taps::bilinear(sw, dw));
    let vertical = (sh != dh).then(|| Taps::bilinear(sh, dh));
    let src = src.as_raw();
    let out = match (&horizontal, &vertical) {
        (None, None) => src.clone(),
        (Some(h), None) => filter_rows(src, sw, 0..sh, h),
        (None, Some(v)) => filter_columns(src, sw, 0, v),
        (Some(h), Some(v)) if dh < sh && (sh - dh) as i64 > 2 * (sw as i64 - dw as i64) => {
            filter_rows(&filter_columns(src, sw, 0, v), sw, 0..dh, h)
        }
        (Some(h), Some(v)) => {
            // Only the source rows the vertical pass reads are filtered horizontally.
            let (first, last) = (v.first[0], v.first[dh - 1] + v.count[dh - 1]);
            filter_columns(&filter_rows(src, sw, first..last, h), dw, first, v)
        }
    };
    RgbImage::from_raw(width, height, out).expect("3·w·h bytes")
}

/// Runs `$call` (an `#[inline(always)]` function of plain integer code) compiled for AVX2 when the
/// CPU has it, else as built (baseline x86-64 has no 32-bit SIMD multiply). The code is the same
/// either way, and integer arithmetic gives the same bytes whatever instructions compute it
/// (`pixels::tests::avx2_and_portable_passes_agree` compares the two).
macro_rules! with_avx2 {
    ($call:expr) => {{
        #[cfg(target_arch = "x86_64")]
        {
            #[target_feature(enable = "avx2")]
            unsafe fn avx2<T>(f: impl FnOnce() -> T) -> T {
                f()
            }
            if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: a `target_feature` function may be called once the CPU is known to
                // have the feature, which the line above checks.
                return unsafe { avx2(|| $call) };
            }
        }
        $call
    }};
}

/// The horizontal pass over `rows` of an RGB8 image `width` pixels wide.
///
/// Every output pixel gets the same number of taps (the widest window, `ksize` at most): windows
/// near the right edge are moved left and windows are padded with zero weights. Integer sums do
/// not depend on the order or on added zeros, so the result is Pillow's, and the inner loop has a
/// fixed length with one bounds check per pixel (~10 % faster than each window's own length). The
/// pass stays integer code the compiler schedules itself (16-bit SIMD weights, Pillow-SIMD's
/// trick, would not give Pillow's bytes); on x86-64 CPUs with AVX2 the same code is compiled for
/// AVX2 ([`with_avx2`]), 1.3–1.7× faster here.
fn filter_rows(src: &[u8], width: usize, rows: std::ops::Range<usize>, h: &Taps) -> Vec<u8> {
    with_avx2!(filter_rows_portable(src, width, rows, h))
}

#[inline(always)]
fn filter_rows_portable(
    src: &[u8],
    width: usize,
    rows: std::ops::Range<usize>,
    h: &Taps,
) -> Vec<u8> {
    let out_width = h.first.len();
    let taps = h.count.iter().copied().max().unwrap_or(0).min(width);
    let mut start = Vec::with_capacity(out_width);
    let mut weights = vec![0i32; out_width * taps];
    for (x, padded) in weights.chunks_exact_mut(taps.max(1)).enumerate() {
        let s = h.first[x].min(width - taps);
        let shift = h.first[x] - s;
        padded[shift..shift + h.count[x]].copy_from_slice(h.weights(x));
        start.push(s * 3);
    }
    let mut out = vec![0u8; rows.len() * out_width * 3];
    for (y, out_row) in rows.zip(out.chunks_exact_mut(out_width * 3)) {
        let in_row = &src[y * width * 3..(y + 1) * width * 3];
        for ((px, &s), w) in out_row
            .chunks_exact_mut(3)
            .zip(&start)
            .zip(weights.chunks_exact(taps.max(1)))
        {
            let window = &in_row[s..s + 3 * taps];
            let half = 1i32 << (PRECISION_BITS - 1);
            let (mut r, mut g, mut b) = (half, half, half);
            for (p, &w) in window.chunks_exact(3).zip(w) {
                r += p[0] as i32 * w;
                g += p[1] as i32 * w;
                b += p[2] as i32 * w;
            }
            px[0] = to_u8(r);
            px[1] = to_u8(g);
            px[2] = to_u8(b);
        }
    }
    out
}

/// The vertical pass over an RGB8 image `width` pixels wide whose first row is source row
/// `first_row` (the horizontal pass may have kept only the rows this pass reads).
fn filter_columns(src: &[u8], width: usize, first_row: usize, v: &Taps) -> Vec<u8> {
    with_avx2!(filter_columns_portable(src, width, first_row, v))
}

#[inline(always)]
fn filter_columns_portable(src: &[u8], width: usize, first_row: usize, v: &Taps) -> Vec<u8> {
    let stride = width * 3;
    let mut out = vec![0u8; v.first.len() * stride];
    // Whole rows at a time (weight × source row added into a row of sums): the compiler
    // vectorises these loops, where a per-byte walk down a column does not.
    let mut sums = vec![0i32; stride];
    for (y, out_row) in out.chunks_exact_mut(stride).enumerate() {
        sums.fill(1 << (PRECISION_BITS - 1));
        let top = v.first[y] - first_row;
        for (k, &w) in v.weights(y).iter().enumerate() {
            let row = &src[(top + k) * stride..(top + k + 1) * stride];
            for (s, &p) in sums.iter_mut().zip(row) {
                *s += p as i32 * w;
            }
        }
        for (px, &s) in out_row.iter_mut().zip(&sums) {
            *px = to_u8(s);
        }
    }
    out
}

/// The model input of a decoded picture: resized to `(height, width)` with [`resize_bilinear`]
/// (not at all when it already has that size, like the training code), then CHW floats in [0, 1]
/// (`value / 255`).
///
/// ```
/// let img = image::RgbImage::from_pixel(40, 30, image::Rgb([255, 0, 51]));
/// let px = anyd_pseudolabel::pixels::model_input(&img, (2, 3));
/// assert_eq!(px.len(), 3 * 2 * 3);
/// assert_eq!(&px[..6], &[1.0; 6]); // the red plane
/// assert!((px[12] - 0.2).abs() < 1e-6); // the blue plane
/// ```
pub fn model_input(image: &RgbImage, (height, width): (usize, usize)) -> Vec<f32> {
    if image.width() as usize == width && image.height() as usize == height {
        return crate::ensemble::rgb8_to_chw(image.as_raw(), (height, width));
    }
    let resized = resize_bilinear(image, width as u32, height as u32);
    crate::ensemble::rgb8_to_chw(resized.as_raw(), (height, width))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_sum_to_one_in_fixed_point() {
        for (i, o) in [(160, 80), (97, 48), (20, 48), (640, 80), (3, 1), (1, 5)] {
            let t = Taps::bilinear(i, o);
            for x in 0..o {
                let sum: i64 = t.weights(x).iter().map(|&w| w as i64).sum();
                // Each weight is rounded on its own: the sum is 2^22 within one unit per tap.
                let slack = t.count[x] as i64;
                assert!(
                    (sum - (1 << PRECISION_BITS)).abs() <= slack,
                    "{i}->{o} at {x}: {sum}"
                );
                assert!(t.first[x] + t.count[x] <= i);
            }
        }
    }

    #[test]
    fn a_flat_image_stays_flat_at_any_size() {
        let flat = RgbImage::from_pixel(37, 23, image::Rgb([0, 128, 255]));
        for (w, h) in [(80, 48), (5, 3), (37, 50), (1, 1)] {
            let out = resize_bilinear(&flat, w, h);
            assert!(out.pixels().all(|p| p.0 == [0, 128, 255]), "{w}×{h}");
        }
    }

    #[test]
    fn a_truncated_jpeg_is_an_error_not_a_partial_picture() {
        let jpeg = sample_jpeg();
        assert_eq!(decode(&jpeg).unwrap().dimensions(), (64, 48));
        let err = decode(&jpeg[..jpeg.len() / 2]).unwrap_err();
        assert!(matches!(err, PixelError::Jpeg(_)), "{err}");
    }

    /// The AVX2 build of each pass against the portable one, on random pictures and sizes (on a
    /// CPU without AVX2 both sides are the portable code, and the test says so on stderr).
    #[test]
    fn avx2_and_portable_passes_agree() {
        let mut state = 0x1234_5678_9abc_def1u64;
        let mut next = move |n: usize| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state % n as u64) as usize
        };
        for _ in 0..40 {
            let (w, h) = (1 + next(400), 1 + next(300));
            let src: Vec<u8> = (0..w * h * 3).map(|_| next(256) as u8).collect();
            let (dw, dh) = (1 + next(200), 1 + next(200));
            let taps = Taps::bilinear(w, dw);
            assert_eq!(
                filter_rows(&src, w, 0..h, &taps),
                filter_rows_portable(&src, w, 0..h, &taps),
                "rows {w}×{h} → {dw}"
            );
            let taps = Taps::bilinear(h, dh);
            assert_eq!(
                filter_columns(&src, w, 0, &taps),
                filter_columns_portable(&src, w, 0, &taps),
                "columns {w}×{h} → {dh}"
            );
        }
        #[cfg(target_arch = "x86_64")]
        eprintln!("avx2: {}", std::arch::is_x86_feature_detected!("avx2"));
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
