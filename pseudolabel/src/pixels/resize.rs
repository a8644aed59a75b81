//! Pillow's bilinear resize, reimplemented byte for byte ([`resize_bilinear`]).

use image::RgbImage;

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

/// The bicubic filter, Pillow's `BICUBIC` (a = −0.5): support 2 source pixels at scale 1.
fn bicubic(x: f64) -> f64 {
    const A: f64 = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * A
    } else {
        0.0
    }
}

/// A resampling filter of Pillow's.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Filter {
    /// `Image.BILINEAR`: what every frame is resized to the model input with.
    Bilinear,
    /// `Image.BICUBIC`: a small video's chroma planes are enlarged with it
    /// ([`crate::pixels::Yuv420`]).
    Bicubic,
}

impl Filter {
    fn kernel(self) -> (fn(f64) -> f64, f64) {
        match self {
            Filter::Bilinear => (triangle, 1.0),
            Filter::Bicubic => (bicubic, 2.0),
        }
    }
}

/// For one axis, the first source index, the tap count and the fixed-point weights of each
/// output index; taps are `ksize` apart in `weights`.
struct Taps {
    first: Vec<usize>,
    count: Vec<usize>,
    weights: Vec<i32>,
    ksize: usize,
}

impl Taps {
    /// Pillow's bilinear coefficients for resampling `in_size` samples to `out_size`.
    #[cfg(test)]
    fn bilinear(in_size: usize, out_size: usize) -> Taps {
        Taps::new(in_size, out_size, Filter::Bilinear)
    }

    /// Pillow's coefficients for resampling `in_size` samples to `out_size` with `filter`
    /// (whole-image box).
    fn new(in_size: usize, out_size: usize, filter: Filter) -> Taps {
        let (kernel, kernel_support) = filter.kernel();
        let scale = in_size as f64 / out_size as f64;
        // Shrinking widens the filter to cover every source pixel (antialiasing); enlarging keeps
        // it at its own support.
        let filter_scale = scale.max(1.0);
        let support = kernel_support * filter_scale;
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
                // Pillow multiplies by the reciprocal (`ss`); dividing can differ in the last bit.
                *w = kernel(((x + lo) as f64 - center + 0.5) * (1.0 / filter_scale));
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
/// use anyd_pseudolabel::resize_bilinear;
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
    let out = resample::<3>(src.as_raw(), (sw, sh), (dw, dh), Filter::Bilinear);
    RgbImage::from_raw(width, height, out).expect("3·w·h bytes")
}

/// Resizes one 8-bit plane (`width`×`height` bytes, rows packed) to `out_width`×`out_height`
/// exactly as Pillow's `Image.fromarray(plane, "L").resize((w, h), Image.BILINEAR)` does: the
/// same filter, weights, rounding and pass order as [`resize_bilinear`], on one channel. Video
/// frames' Y, U and V planes are resized with it ([`crate::pixels::Yuv420`]).
///
/// ```
/// use anyd_pseudolabel::resize_plane;
/// // The ramp of `resize_bilinear`'s example, one channel.
/// assert_eq!(resize_plane(&[0, 10, 20, 30], (4, 1), (2, 1)), [7, 23]);
/// ```
///
/// # Panics
/// If `plane` is not `width·height` bytes, or the target is empty while the source is not.
pub fn resize_plane(plane: &[u8], size: (usize, usize), target: (usize, usize)) -> Vec<u8> {
    resize_plane_with(plane, size, target, Filter::Bilinear)
}

/// [`resize_plane`] with another of Pillow's filters (`Image.resize((w, h), filter)`).
pub(crate) fn resize_plane_with(
    plane: &[u8],
    (width, height): (usize, usize),
    (out_width, out_height): (usize, usize),
    filter: Filter,
) -> Vec<u8> {
    assert_eq!(
        plane.len(),
        width * height,
        "resize_plane: a {width}×{height} plane"
    );
    assert!(
        (out_width > 0 && out_height > 0) || width * height == 0,
        "resize_plane: target {out_width}×{out_height} is empty"
    );
    if width * height == 0 || out_width * out_height == 0 {
        return vec![0; out_width * out_height];
    }
    resample::<1>(plane, (width, height), (out_width, out_height), filter)
}

/// Pillow's two passes over `C`-channel pixels (rows packed), in Pillow's order.
fn resample<const C: usize>(
    src: &[u8],
    (sw, sh): (usize, usize),
    (dw, dh): (usize, usize),
    filter: Filter,
) -> Vec<u8> {
    let plan = Plan::cached((sw, sh), (dw, dh), C, filter);
    match (&plan.horizontal, &plan.vertical) {
        (None, None) => src.to_vec(),
        (Some(h), None) => filter_rows::<C>(src, sw, 0..sh, h),
        (None, Some(v)) => filter_columns(src, sw * C, 0, v),
        (Some(h), Some(v)) if dh < sh && (sh - dh) as i64 > 2 * (sw as i64 - dw as i64) => {
            filter_rows::<C>(&filter_columns(src, sw * C, 0, v), sw, 0..dh, h)
        }
        (Some(h), Some(v)) => {
            // Only the source rows the vertical pass reads are filtered horizontally.
            let (first, last) = (v.first[0], v.first[dh - 1] + v.count[dh - 1]);
            filter_columns(&filter_rows::<C>(src, sw, first..last, h), dw * C, first, v)
        }
    }
}

/// Both passes' weights for one source size, one target size, a channel count and a filter. A run resizes
/// thousands of frames of a few sizes, and the weights cost about as much as a pass
/// (`Taps::bilinear`'s floating point), so each thread keeps the last few plans it made (a video
/// frame's Y plane and its two chroma planes need two).
struct Plan {
    source: (usize, usize),
    target: (usize, usize),
    channels: usize,
    filter: Filter,
    horizontal: Option<RowWindows>,
    vertical: Option<Taps>,
}

/// Plans kept per thread, most recently used last.
const PLANS_KEPT: usize = 4;

thread_local! {
    static PLANS: std::cell::RefCell<Vec<std::rc::Rc<Plan>>> =
        const { std::cell::RefCell::new(Vec::new()) };
}

impl Plan {
    fn new(
        (sw, sh): (usize, usize),
        (dw, dh): (usize, usize),
        channels: usize,
        filter: Filter,
    ) -> Plan {
        Plan {
            source: (sw, sh),
            target: (dw, dh),
            channels,
            filter,
            horizontal: (sw != dw)
                .then(|| RowWindows::new(&Taps::new(sw, dw, filter), sw, channels, has_avx2())),
            vertical: (sh != dh).then(|| Taps::new(sh, dh, filter)),
        }
    }

    /// This thread's plan for the sizes, made when none of its last few is for them.
    fn cached(
        source: (usize, usize),
        target: (usize, usize),
        channels: usize,
        filter: Filter,
    ) -> std::rc::Rc<Plan> {
        PLANS.with(|plans| {
            let mut plans = plans.borrow_mut();
            let found = plans.iter().position(|p| {
                (p.source, p.target, p.channels, p.filter) == (source, target, channels, filter)
            });
            let plan = match found {
                Some(i) => plans.remove(i),
                None => std::rc::Rc::new(Plan::new(source, target, channels, filter)),
            };
            if plans.len() >= PLANS_KEPT {
                plans.remove(0);
            }
            plans.push(plan.clone());
            plan
        })
    }
}

/// Whether this CPU runs the AVX2 builds of the passes.
fn has_avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2")
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// Runs `$call` (an `#[inline(always)]` function of plain integer code) compiled for AVX2 when the
/// CPU has it, else as built (baseline x86-64 has no 32-bit SIMD multiply). The code is the same
/// either way, and integer arithmetic gives the same bytes whatever instructions compute it
/// (`pixels::resize::tests::avx2_and_portable_passes_agree` compares the two).
macro_rules! with_avx2 {
    ($call:expr) => {{
        #[cfg(target_arch = "x86_64")]
        {
            #[target_feature(enable = "avx2")]
            unsafe fn avx2<T>(f: impl FnOnce() -> T) -> T {
                f()
            }
            if has_avx2() {
                // SAFETY: a `target_feature` function may be called once the CPU is known to
                // have the feature, which the line above checks.
                return unsafe { avx2(|| $call) };
            }
        }
        $call
    }};
}

/// The horizontal pass's windows for one source width and output width: each output pixel's
/// first source byte and its weights, every window the same length (`taps`).
///
/// Windows near the right edge are moved left and padded with zero weights: integer sums do not
/// depend on the order or on added zeros, so the result is Pillow's, and the inner loop has a
/// fixed length. For the AVX2 kernels the length is rounded up (when the source is that wide):
/// for RGB ([`rows_avx2`]) to a multiple of 4, each group of 4 weights also kept spread out as
/// that kernel multiplies them (`lanes`); for one channel ([`plane_rows_avx2`]) to a multiple of
/// 16, each weight also kept split in two 16-bit halves (`halves`).
struct RowWindows {
    taps: usize,
    start: Vec<usize>,
    weights: Vec<i32>,
    /// Per output pixel and group of 4 taps: `[w0 w0 w0 0 w1 w1 w1 0 w2 w2 w2 0 w3 w3 w3 0]`,
    /// one weight per byte of the 4 pixels' R, G, B (empty unless 3 channels, `taps` is a
    /// multiple of 4 and the kernel can run).
    lanes: Vec<i32>,
    /// Per output pixel and group of 16 taps: the 16 weights' high parts `w >> 11`, then their
    /// low parts `w & 0x7ff` (`w = high·2^11 + low`, each a 16-bit integer; empty unless one
    /// channel, `taps` is a multiple of 16 and the kernel can run).
    halves: Vec<i16>,
}

/// Where [`RowWindows::halves`] splits a weight: the high part of a weight (bilinear and bicubic
/// ones are at most 2^22 in magnitude) is at most 2^11, so a byte times either part, and the sum of two such products, fit the
/// 16-bit multiply-add (`_mm256_madd_epi16`) with room.
const HALF_BITS: u32 = 11;

impl RowWindows {
    fn new(h: &Taps, width: usize, channels: usize, simd: bool) -> RowWindows {
        let out_width = h.first.len();
        let widest = h.count.iter().copied().max().unwrap_or(0).min(width);
        let group = match channels {
            3 => 4,
            1 => 16,
            _ => 0,
        };
        let simd = simd && group > 0 && widest.next_multiple_of(group) <= width;
        let taps = if simd {
            widest.next_multiple_of(group)
        } else {
            widest
        };
        let mut start = Vec::with_capacity(out_width);
        let mut weights = vec![0i32; out_width * taps];
        for (x, padded) in weights.chunks_exact_mut(taps.max(1)).enumerate() {
            let s = h.first[x].min(width - taps);
            let shift = h.first[x] - s;
            padded[shift..shift + h.count[x]].copy_from_slice(h.weights(x));
            start.push(s * channels);
        }
        let lanes = if simd && channels == 3 {
            weights
                .iter()
                .flat_map(|&w| [w, w, w, 0])
                .collect::<Vec<i32>>()
        } else {
            Vec::new()
        };
        let halves = if simd && channels == 1 {
            let part = |w: i32, high: bool| {
                let p = if high {
                    w >> HALF_BITS
                } else {
                    w & ((1 << HALF_BITS) - 1)
                };
                i16::try_from(p).expect("a weight is at most 2^22 in magnitude")
            };
            weights
                .chunks_exact(16)
                .flat_map(|g| {
                    let high = g.iter().map(move |&w| part(w, true));
                    let low = g.iter().map(move |&w| part(w, false));
                    high.chain(low).collect::<Vec<i16>>()
                })
                .collect()
        } else {
            Vec::new()
        };
        RowWindows {
            taps,
            start,
            weights,
            lanes,
            halves,
        }
    }
}

/// The horizontal pass over `rows` of a `C`-channel image `width` pixels wide: an explicit AVX2
/// kernel when the windows were made for it, else plain integer code the compiler schedules
/// itself (compiled for AVX2 too where the CPU has it, [`with_avx2`]).
fn filter_rows<const C: usize>(
    src: &[u8],
    width: usize,
    rows: std::ops::Range<usize>,
    h: &RowWindows,
) -> Vec<u8> {
    #[cfg(target_arch = "x86_64")]
    if has_avx2() && (!h.lanes.is_empty() || !h.halves.is_empty()) {
        let mut out = vec![0u8; rows.len() * h.start.len() * C];
        if C == 3 && !h.lanes.is_empty() {
            // SAFETY: the CPU has AVX2 (checked above).
            unsafe { rows_avx2(src, width, rows, h, &mut out) };
            return out;
        }
        if C == 1 && !h.halves.is_empty() {
            // SAFETY: the CPU has AVX2 (checked above).
            unsafe { plane_rows_avx2(src, width, rows, h, &mut out) };
            return out;
        }
    }
    with_avx2!(filter_rows_portable::<C>(src, width, rows, h))
}

/// [`filter_rows`] of one channel with AVX2 instructions, 16 taps at a time: 16 source bytes are
/// widened to 16-bit lanes and multiplied by the high and the low parts of their weights
/// (`RowWindows::halves`) with `_mm256_madd_epi16`, which also adds neighbouring products into
/// 32-bit lanes; the output's sum is `high·2^11 + low` over the lanes. That is Pillow's integer
/// sum exactly (integer addition in any order, no overflow: each product is below 2^19), so the
/// same bytes as the portable pass (`pixels::resize::tests::avx2_and_portable_passes_agree`),
/// with a quarter of the instructions of 32-bit multiplies.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn plane_rows_avx2(
    src: &[u8],
    width: usize,
    rows: std::ops::Range<usize>,
    h: &RowWindows,
    out: &mut [u8],
) {
    use std::arch::x86_64::*;
    let groups = h.taps / 16;
    let out_width = h.start.len();
    assert_eq!(
        h.halves.len(),
        out_width * groups * 32,
        "weights of every window"
    );
    assert!(
        h.start.iter().all(|&s| s + 16 * groups <= width),
        "windows inside the row"
    );
    assert!(rows.end * width <= src.len(), "rows inside the image");
    let half = 1i32 << (PRECISION_BITS - 1);
    for (y, out_row) in rows.zip(out.chunks_exact_mut(out_width)) {
        let row = &src[y * width..(y + 1) * width];
        for (x, px) in out_row.iter_mut().enumerate() {
            let mut high = _mm256_setzero_si256();
            let mut low = _mm256_setzero_si256();
            for g in 0..groups {
                let at = h.start[x] + 16 * g;
                let w = (x * groups + g) * 32;
                // SAFETY: `at + 16 <= row.len()` and `w + 32 <= halves.len()` (asserted above).
                let (bytes, wh, wl) = unsafe {
                    let p = h.halves.as_ptr().add(w);
                    (
                        _mm_loadu_si128(row.as_ptr().add(at).cast()),
                        _mm256_loadu_si256(p.cast()),
                        _mm256_loadu_si256(p.add(16).cast()),
                    )
                };
                let wide = _mm256_cvtepu8_epi16(bytes);
                high = _mm256_add_epi32(high, _mm256_madd_epi16(wide, wh));
                low = _mm256_add_epi32(low, _mm256_madd_epi16(wide, wl));
            }
            let sum = _mm256_add_epi32(_mm256_slli_epi32::<{ HALF_BITS as i32 }>(high), low);
            let sum = _mm_add_epi32(
                _mm256_castsi256_si128(sum),
                _mm256_extracti128_si256::<1>(sum),
            );
            let sum = _mm_add_epi32(sum, _mm_shuffle_epi32::<0b01_00_11_10>(sum));
            let sum = _mm_add_epi32(sum, _mm_shuffle_epi32::<0b10_11_00_01>(sum));
            *px = to_u8(_mm_cvtsi128_si32(sum).wrapping_add(half));
        }
    }
}

/// [`filter_rows`] with AVX2 instructions, 4 taps at a time: the 12 bytes of 4 source pixels are
/// spread to 32-bit lanes (one pixel's R, G, B and a zero per 128 bits), multiplied by their
/// weights (`RowWindows::lanes`) and added up; the two halves of the sum are the output pixel's
/// R, G, B. The same integer sums as Pillow's (32-bit, no overflow: 255 × 2^22 × taps stays
/// below 2^31 for the up-to-2^22 bilinear weights, which sum to 2^22), so the same bytes;
/// `pixels::resize::tests::avx2_and_portable_passes_agree` compares it with the portable pass.
/// 16-bit weights (Pillow-SIMD's trick) would be faster and would not give Pillow's bytes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn rows_avx2(
    src: &[u8],
    width: usize,
    rows: std::ops::Range<usize>,
    h: &RowWindows,
    out: &mut [u8],
) {
    // The group count as a constant for the common sizes (up to a 3.5× shrink), so the loop
    // over groups unrolls.
    match h.taps / 4 {
        1 => rows_kernel::<1>(src, width, rows, h, out),
        2 => rows_kernel::<2>(src, width, rows, h, out),
        _ => rows_kernel::<0>(src, width, rows, h, out),
    }
}

/// [`rows_avx2`] with `G` groups of 4 taps (0: as many as `h` has).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn rows_kernel<const G: usize>(
    src: &[u8],
    width: usize,
    rows: std::ops::Range<usize>,
    h: &RowWindows,
    out: &mut [u8],
) {
    use std::arch::x86_64::*;
    let groups = if G > 0 { G } else { h.taps / 4 };
    let out_width = h.start.len();
    assert_eq!(
        h.lanes.len(),
        out_width * groups * 16,
        "weights of every window"
    );
    assert!(
        h.start.iter().all(|&s| s + 12 * groups <= width * 3),
        "windows inside the row"
    );
    // Bytes R G B of pixels 0..4 to 16 bytes with a zero after each pixel.
    let spread = _mm_setr_epi8(0, 1, 2, -1, 3, 4, 5, -1, 6, 7, 8, -1, 9, 10, 11, -1);
    let half = _mm_set1_epi32(1 << (PRECISION_BITS - 1));
    for (y, out_row) in rows.zip(out.chunks_exact_mut(out_width * 3)) {
        let row = &src[y * width * 3..(y + 1) * width * 3];
        // A group's load takes 16 bytes for its 12: the 4 after a row's last window are the
        // next row's, except in the image's last row, whose windows are copied out first.
        let room = src.len() - (y + 1) * width * 3 >= 4;
        for (x, px) in out_row.chunks_exact_mut(3).enumerate() {
            let mut acc = _mm256_setzero_si256();
            for g in 0..groups {
                let at = h.start[x] + 12 * g;
                let bytes = if room {
                    // SAFETY: `at + 12 <= row.len()` (asserted above for every window) and at
                    // least 4 bytes of `src` follow the row, so the 16 bytes are in `src`.
                    unsafe { _mm_loadu_si128(row.as_ptr().add(at).cast()) }
                } else {
                    let mut b = [0u8; 16];
                    b[..12].copy_from_slice(&row[at..at + 12]);
                    // SAFETY: reads the 16 bytes of `b`.
                    unsafe { _mm_loadu_si128(b.as_ptr().cast()) }
                };
                let b = _mm_shuffle_epi8(bytes, spread);
                let taps01 = _mm256_cvtepu8_epi32(b);
                let taps23 = _mm256_cvtepu8_epi32(_mm_unpackhi_epi64(b, b));
                let w = (x * groups + g) * 16;
                // SAFETY: `w + 16 <= lanes.len()` (asserted above).
                let (w01, w23) = unsafe {
                    let p = h.lanes.as_ptr().add(w);
                    (
                        _mm256_loadu_si256(p.cast()),
                        _mm256_loadu_si256(p.add(8).cast()),
                    )
                };
                acc = _mm256_add_epi32(acc, _mm256_mullo_epi32(taps01, w01));
                acc = _mm256_add_epi32(acc, _mm256_mullo_epi32(taps23, w23));
            }
            let sum = _mm_add_epi32(
                _mm_add_epi32(
                    _mm256_castsi256_si128(acc),
                    _mm256_extracti128_si256::<1>(acc),
                ),
                half,
            );
            // `to_u8`: shift, then saturate to 0..=255 through 16 bits.
            let v = _mm_srai_epi32::<{ PRECISION_BITS as i32 }>(sum);
            let v = _mm_packus_epi16(_mm_packs_epi32(v, v), _mm_setzero_si128());
            let rgb = (_mm_cvtsi128_si32(v) as u32).to_le_bytes();
            px.copy_from_slice(&rgb[..3]);
        }
    }
}

#[inline(always)]
fn filter_rows_portable<const C: usize>(
    src: &[u8],
    width: usize,
    rows: std::ops::Range<usize>,
    h: &RowWindows,
) -> Vec<u8> {
    let out_width = h.start.len();
    let taps = h.taps;
    let mut out = vec![0u8; rows.len() * out_width * C];
    let pass = RowPass {
        src,
        width,
        out_width,
        start: &h.start,
        weights: &h.weights,
    };
    // The tap count as a literal for the common sizes (up to a 3.5× shrink): `run` is inlined
    // into each arm, so its inner loop is unrolled with no bounds checks; 2.3× faster on
    // 160×96 → 80×48 than one loop for every count.
    macro_rules! fixed {
        ($($n:literal)*) => {
            match taps {
                $($n => pass.run::<C>($n, rows, &mut out),)*
                _ => pass.run::<C>(taps, rows, &mut out),
            }
        };
    }
    fixed!(1 2 3 4 5 6 7 8);
    out
}

/// The horizontal pass's inputs: each output pixel's first source byte and its taps' weights.
struct RowPass<'a> {
    src: &'a [u8],
    width: usize,
    out_width: usize,
    start: &'a [usize],
    weights: &'a [i32],
}

impl RowPass<'_> {
    /// Filters `rows` of `C`-channel pixels into `out`, `taps` weights per output pixel.
    #[inline(always)]
    fn run<const C: usize>(&self, taps: usize, rows: std::ops::Range<usize>, out: &mut [u8]) {
        let half = 1i32 << (PRECISION_BITS - 1);
        let stride = self.width * C;
        for (y, out_row) in rows.zip(out.chunks_exact_mut(self.out_width * C)) {
            let in_row = &self.src[y * stride..(y + 1) * stride];
            for ((px, &s), w) in out_row
                .chunks_exact_mut(C)
                .zip(self.start)
                .zip(self.weights.chunks_exact(taps.max(1)))
            {
                let window = &in_row[s..s + C * taps];
                let mut sums = [half; C];
                for k in 0..taps {
                    for (c, sum) in sums.iter_mut().enumerate() {
                        *sum += window[C * k + c] as i32 * w[k];
                    }
                }
                for (p, &sum) in px.iter_mut().zip(&sums) {
                    *p = to_u8(sum);
                }
            }
        }
    }
}

/// The vertical pass over an image whose rows are `stride` bytes and whose first row is source
/// row `first_row` (the horizontal pass may have kept only the rows this pass reads).
fn filter_columns(src: &[u8], stride: usize, first_row: usize, v: &Taps) -> Vec<u8> {
    with_avx2!(filter_columns_portable(src, stride, first_row, v))
}

#[inline(always)]
fn filter_columns_portable(src: &[u8], stride: usize, first_row: usize, v: &Taps) -> Vec<u8> {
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
        for case in 0..80 {
            let (w, h) = (1 + next(400), 1 + next(300));
            let (dw, dh) = (1 + next(200), 1 + next(200));
            // RGB and one channel (a video plane); some planes shrink a lot, as a 1080p frame's
            // luma to the model's 80 columns does (many taps).
            let (w, dw) = if case % 4 == 3 {
                (1000 + next(1000), 1 + next(100))
            } else {
                (w, dw)
            };
            let channels = if case % 2 == 0 { 3 } else { 1 };
            let src: Vec<u8> = (0..w * h * channels).map(|_| next(256) as u8).collect();
            let taps = Taps::bilinear(w, dw);
            let (plain, simd) = (
                RowWindows::new(&taps, w, channels, false),
                RowWindows::new(&taps, w, channels, true),
            );
            // Some passes over a band of rows, as when only the rows a vertical pass reads are
            // filtered (the RGB kernel reads 4 bytes past a window: here into the next row, or
            // at the image's end, not).
            let rows = if next(2) == 0 { 0..h } else { next(h)..h };
            let (want, compiled, kernel) = if channels == 3 {
                (
                    filter_rows_portable::<3>(&src, w, rows.clone(), &plain),
                    filter_rows::<3>(&src, w, rows.clone(), &plain),
                    filter_rows::<3>(&src, w, rows, &simd),
                )
            } else {
                (
                    filter_rows_portable::<1>(&src, w, rows.clone(), &plain),
                    filter_rows::<1>(&src, w, rows.clone(), &plain),
                    filter_rows::<1>(&src, w, rows, &simd),
                )
            };
            assert_eq!(
                compiled, want,
                "rows {w}×{h}×{channels} → {dw}, compiled for AVX2"
            );
            assert_eq!(
                kernel, want,
                "rows {w}×{h}×{channels} → {dw}, the AVX2 kernel ({} taps)",
                simd.taps
            );
            let taps = Taps::bilinear(h, dh);
            assert_eq!(
                filter_columns(&src, w * channels, 0, &taps),
                filter_columns_portable(&src, w * channels, 0, &taps),
                "columns {w}×{h}×{channels} → {dh}"
            );
        }
        #[cfg(target_arch = "x86_64")]
        eprintln!("avx2: {}", std::arch::is_x86_feature_detected!("avx2"));
    }
}
