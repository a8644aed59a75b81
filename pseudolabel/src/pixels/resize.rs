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
    let plan = Plan::cached((sw, sh), (dw, dh));
    let src = src.as_raw();
    let out = match (&plan.horizontal, &plan.vertical) {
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

/// Both passes' weights for one source size and one target size. A run resizes thousands of
/// frames of a few sizes, and the weights cost about as much as a pass (`Taps::bilinear`'s
/// floating point), so each thread keeps the last plan it made.
struct Plan {
    source: (usize, usize),
    target: (usize, usize),
    horizontal: Option<RowWindows>,
    vertical: Option<Taps>,
}

thread_local! {
    static LAST_PLAN: std::cell::RefCell<Option<std::rc::Rc<Plan>>> =
        const { std::cell::RefCell::new(None) };
}

impl Plan {
    fn new((sw, sh): (usize, usize), (dw, dh): (usize, usize)) -> Plan {
        Plan {
            source: (sw, sh),
            target: (dw, dh),
            horizontal: (sw != dw)
                .then(|| RowWindows::new(&Taps::bilinear(sw, dw), sw, has_avx2())),
            vertical: (sh != dh).then(|| Taps::bilinear(sh, dh)),
        }
    }

    /// This thread's plan for the sizes, made when they differ from the last call's.
    fn cached(source: (usize, usize), target: (usize, usize)) -> std::rc::Rc<Plan> {
        LAST_PLAN.with(|last| {
            let mut last = last.borrow_mut();
            match &*last {
                Some(plan) if plan.source == source && plan.target == target => plan.clone(),
                _ => {
                    let plan = std::rc::Rc::new(Plan::new(source, target));
                    *last = Some(plan.clone());
                    plan
                }
            }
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
/// fixed length. For the AVX2 kernel ([`rows_avx2`]) the length is rounded up to a multiple of 4
/// (when the source is that wide), and each group of 4 weights is also kept spread out as that
/// kernel multiplies them (`lanes`).
struct RowWindows {
    taps: usize,
    start: Vec<usize>,
    weights: Vec<i32>,
    /// Per output pixel and group of 4 taps: `[w0 w0 w0 0 w1 w1 w1 0 w2 w2 w2 0 w3 w3 w3 0]`,
    /// one weight per byte of the 4 pixels' R, G, B (empty unless `taps` is a multiple of 4
    /// and the kernel can run).
    lanes: Vec<i32>,
}

impl RowWindows {
    fn new(h: &Taps, width: usize, simd: bool) -> RowWindows {
        let out_width = h.first.len();
        let widest = h.count.iter().copied().max().unwrap_or(0).min(width);
        let simd = simd && widest.next_multiple_of(4) <= width;
        let taps = if simd {
            widest.next_multiple_of(4)
        } else {
            widest
        };
        let mut start = Vec::with_capacity(out_width);
        let mut weights = vec![0i32; out_width * taps];
        for (x, padded) in weights.chunks_exact_mut(taps.max(1)).enumerate() {
            let s = h.first[x].min(width - taps);
            let shift = h.first[x] - s;
            padded[shift..shift + h.count[x]].copy_from_slice(h.weights(x));
            start.push(s * 3);
        }
        let lanes = if simd {
            weights
                .iter()
                .flat_map(|&w| [w, w, w, 0])
                .collect::<Vec<i32>>()
        } else {
            Vec::new()
        };
        RowWindows {
            taps,
            start,
            weights,
            lanes,
        }
    }
}

/// The horizontal pass over `rows` of an RGB8 image `width` pixels wide: the explicit AVX2 kernel
/// when the windows were made for it, else plain integer code the compiler schedules itself
/// (compiled for AVX2 too where the CPU has it, [`with_avx2`]).
fn filter_rows(src: &[u8], width: usize, rows: std::ops::Range<usize>, h: &RowWindows) -> Vec<u8> {
    #[cfg(target_arch = "x86_64")]
    if !h.lanes.is_empty() && has_avx2() {
        let mut out = vec![0u8; rows.len() * h.start.len() * 3];
        // SAFETY: the CPU has AVX2 (checked on the line above).
        unsafe { rows_avx2(src, width, rows, h, &mut out) };
        return out;
    }
    with_avx2!(filter_rows_portable(src, width, rows, h))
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
fn filter_rows_portable(
    src: &[u8],
    width: usize,
    rows: std::ops::Range<usize>,
    h: &RowWindows,
) -> Vec<u8> {
    let out_width = h.start.len();
    let taps = h.taps;
    let mut out = vec![0u8; rows.len() * out_width * 3];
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
                $($n => pass.run($n, rows, &mut out),)*
                _ => pass.run(taps, rows, &mut out),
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
    /// Filters `rows` into `out`, `taps` weights per output pixel.
    #[inline(always)]
    fn run(&self, taps: usize, rows: std::ops::Range<usize>, out: &mut [u8]) {
        let half = 1i32 << (PRECISION_BITS - 1);
        for (y, out_row) in rows.zip(out.chunks_exact_mut(self.out_width * 3)) {
            let in_row = &self.src[y * self.width * 3..(y + 1) * self.width * 3];
            for ((px, &s), w) in out_row
                .chunks_exact_mut(3)
                .zip(self.start)
                .zip(self.weights.chunks_exact(taps.max(1)))
            {
                let window = &in_row[s..s + 3 * taps];
                let (mut r, mut g, mut b) = (half, half, half);
                for k in 0..taps {
                    r += window[3 * k] as i32 * w[k];
                    g += window[3 * k + 1] as i32 * w[k];
                    b += window[3 * k + 2] as i32 * w[k];
                }
                px[0] = to_u8(r);
                px[1] = to_u8(g);
                px[2] = to_u8(b);
            }
        }
    }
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
        for _ in 0..40 {
            let (w, h) = (1 + next(400), 1 + next(300));
            let src: Vec<u8> = (0..w * h * 3).map(|_| next(256) as u8).collect();
            let (dw, dh) = (1 + next(200), 1 + next(200));
            let taps = Taps::bilinear(w, dw);
            let (plain, simd) = (
                RowWindows::new(&taps, w, false),
                RowWindows::new(&taps, w, true),
            );
            // Some passes over a band of rows, as when only the rows a vertical pass reads are
            // filtered (the kernel reads 4 bytes past a window: here into the next row, or
            // at the image's end, not).
            let rows = if next(2) == 0 { 0..h } else { next(h)..h };
            let want = filter_rows_portable(&src, w, rows.clone(), &plain);
            assert_eq!(
                filter_rows(&src, w, rows.clone(), &plain),
                want,
                "rows {w}×{h} → {dw}, compiled for AVX2"
            );
            assert_eq!(
                filter_rows(&src, w, rows, &simd),
                want,
                "rows {w}×{h} → {dw}, the AVX2 kernel ({} taps)",
                simd.taps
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
}
