//! Video frames → the model input at the model's size, in one pass: the decoder's planar YUV
//! 4:2:0 planes are each resized to the model input with Pillow's bilinear ([`resize_plane`]),
//! then converted to RGB there, so only `H·W` pixels (3,840 for 80×48) are converted, whatever
//! the video's size. (A frame less than [`CHROMA_ENLARGED_BELOW`] times the model input has its
//! chroma enlarged to the luma's size first: [`Yuv420::to_rgb`].)
//!
//! The conversion, the one the training code's video reader does too
//! (`anyd_train.video_frames`, checked byte for byte in `tests/pixels.rs`):
//!
//! ```text
//! y = (Y − y0)·cy + 2^15,  u = U − 128,  v = V − 128        (Y, U, V: the resized planes' bytes)
//! R = clip((y + crv·v) >> 16)
//! G = clip((y − cgu·u − cgv·v) >> 16)
//! B = clip((y + cbu·u) >> 16)                                 (clip to 0..=255, >> rounds down)
//! ```
//!
//! Limited ("TV") range: `y0 = 16`, `cy = 76309` (255/219 · 2^16), and the chroma coefficients
//! are ffmpeg's own (`ff_yuv2rgb_coeffs`: the matrix's entries · 255/224 · 2^16); full ("PC",
//! `yuvj`) range: `y0 = 0`, `cy = 2^16`, chroma coefficients · 224/255. The matrix is the
//! video's (ffprobe's `color_space`, as ffmpeg's own conversion picks it: BT.709, FCC, SMPTE
//! 240M, BT.2020, else BT.601).
//!
//! Resizing before converting differs from converting each source pixel and resizing the RGB
//! (which anyd did before, [`PREPROCESSING_VERSION`](super::PREPROCESSING_VERSION) 2) only by
//! rounding and clipping: ±1–2 levels on most values.

use super::resize::{resize_plane, resize_plane_with, Filter};

/// A frame whose luma is less than this many times the model input's width or height has its
/// chroma planes enlarged to the luma's size (Pillow's bicubic) before they are resized like the
/// luma: see [`Yuv420::to_rgb`].
pub const CHROMA_ENLARGED_BELOW: usize = 4;

/// A YUV → RGB matrix.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum YuvMatrix {
    /// ITU-R BT.601 (SMPTE 170M, BT.470BG), and every video that names no other.
    #[default]
    Bt601,
    /// ITU-R BT.709: HD video.
    Bt709,
    /// FCC 73.682.
    Fcc,
    /// SMPTE 240M.
    Smpte240m,
    /// ITU-R BT.2020 (non-constant and constant luminance alike, as ffmpeg's conversion).
    Bt2020,
}

impl YuvMatrix {
    /// The matrix of a video whose ffprobe `color_space` is `name`, as ffmpeg's own conversion
    /// (`sws_getCoefficients` of the frame's colour space) chooses it.
    ///
    /// ```
    /// use anyd_pseudolabel::YuvMatrix;
    /// assert_eq!(YuvMatrix::from_ffprobe("bt709"), YuvMatrix::Bt709);
    /// assert_eq!(YuvMatrix::from_ffprobe("unknown"), YuvMatrix::Bt601);
    /// ```
    pub fn from_ffprobe(name: &str) -> YuvMatrix {
        match name.trim() {
            "bt709" => YuvMatrix::Bt709,
            "fcc" => YuvMatrix::Fcc,
            "smpte240m" => YuvMatrix::Smpte240m,
            "bt2020nc" | "bt2020c" => YuvMatrix::Bt2020,
            _ => YuvMatrix::Bt601,
        }
    }

    /// The name [`YuvMatrix::from_ffprobe`] reads it from (`bt601` for the default).
    pub fn name(self) -> &'static str {
        match self {
            YuvMatrix::Bt601 => "bt601",
            YuvMatrix::Bt709 => "bt709",
            YuvMatrix::Fcc => "fcc",
            YuvMatrix::Smpte240m => "smpte240m",
            YuvMatrix::Bt2020 => "bt2020nc",
        }
    }

    /// `[crv, cbu, cgu, cgv]`, 16 fractional bits, for limited or full range chroma.
    fn chroma(self, full_range: bool) -> [i32; 4] {
        // Limited range: ffmpeg's ff_yuv2rgb_coeffs; full range: those · 224/255, rounded.
        match (self, full_range) {
            (YuvMatrix::Bt601, false) => [104597, 132201, 25675, 53279],
            (YuvMatrix::Bt709, false) => [117489, 138438, 13975, 34925],
            (YuvMatrix::Fcc, false) => [104448, 132798, 24759, 53109],
            (YuvMatrix::Smpte240m, false) => [117579, 136230, 16907, 35559],
            (YuvMatrix::Bt2020, false) => [110013, 140363, 12277, 42626],
            (YuvMatrix::Bt601, true) => [91881, 116130, 22554, 46802],
            (YuvMatrix::Bt709, true) => [103206, 121608, 12276, 30679],
            (YuvMatrix::Fcc, true) => [91750, 116654, 21749, 46653],
            (YuvMatrix::Smpte240m, true) => [103285, 119669, 14852, 31236],
            (YuvMatrix::Bt2020, true) => [96639, 123299, 10785, 37444],
        }
    }
}

/// One decoded 8-bit YUV 4:2:0 frame: a `width`×`height` Y plane and two chroma planes of
/// `⌈width/2⌉`×`⌈height/2⌉`, rows packed (what ffmpeg writes for `-pix_fmt yuv420p`).
#[derive(Debug, Clone, Copy)]
pub struct Yuv420<'a> {
    pub width: usize,
    pub height: usize,
    pub y: &'a [u8],
    pub u: &'a [u8],
    pub v: &'a [u8],
    /// Full ("PC", JPEG) range rather than limited ("TV") range.
    pub full_range: bool,
    pub matrix: YuvMatrix,
}

impl<'a> Yuv420<'a> {
    /// The size of a chroma plane of a `width`×`height` frame.
    pub fn chroma_size(width: usize, height: usize) -> (usize, usize) {
        (width.div_ceil(2), height.div_ceil(2))
    }

    /// The frame in `bytes`, its three planes one after the other (a Y4M or rawvideo frame).
    /// `None` unless `bytes` holds exactly those planes.
    pub fn from_planes(
        bytes: &'a [u8],
        (width, height): (usize, usize),
        full_range: bool,
        matrix: YuvMatrix,
    ) -> Option<Yuv420<'a>> {
        let (cw, ch) = Yuv420::chroma_size(width, height);
        if bytes.len() != width * height + 2 * cw * ch {
            return None;
        }
        let (y, chroma) = bytes.split_at(width * height);
        let (u, v) = chroma.split_at(cw * ch);
        Some(Yuv420 {
            width,
            height,
            y,
            u,
            v,
            full_range,
            matrix,
        })
    }

    /// The frame as RGB8 at `(height, width)`, interleaved: each plane resized with
    /// [`resize_plane`], then converted (the module's formula).
    ///
    /// A small frame's chroma planes, when the luma is less than [`CHROMA_ENLARGED_BELOW`] times
    /// the output on either axis, are first enlarged to the luma's size with Pillow's bicubic
    /// (`Image.resize((w, h), Image.BICUBIC)`), then resized like the luma. Resized straight to
    /// an output about their own size they would not be filtered at all, and their hard colour
    /// edges (the benchmark's rendered 160×96 clips) would differ from the interpolated chroma
    /// that decoders and JPEG give the training frames (by up to 49 levels on the sample videos,
    /// against 8 this way); on larger frames the resize itself smooths the chroma, and enlarging
    /// would only cost time.
    pub fn to_rgb(&self, (height, width): (usize, usize)) -> Vec<u8> {
        let mut rgb = vec![0u8; 3 * height * width];
        self.convert((height, width), |i, px| {
            rgb[3 * i..3 * i + 3].copy_from_slice(&px)
        });
        rgb
    }

    /// The model input: [`Yuv420::to_rgb`] as CHW floats in [0, 1] (`value / 255`), as
    /// [`model_input`](crate::model_input) makes from an RGB picture.
    ///
    /// ```
    /// use anyd_pseudolabel::{Yuv420, YuvMatrix};
    /// // A 4×2 mid-grey frame (limited range: Y 126 is (126 − 16)·255/219 = 128): one grey pixel.
    /// let planes = [vec![126u8; 8], vec![128u8; 4]].concat();
    /// let frame = Yuv420::from_planes(&planes, (4, 2), false, YuvMatrix::Bt601).unwrap();
    /// assert_eq!(frame.to_rgb((1, 1)), [128, 128, 128]);
    /// assert_eq!(frame.model_input((1, 1)), [128.0 / 255.0; 3]);
    /// ```
    pub fn model_input(&self, (height, width): (usize, usize)) -> Vec<f32> {
        let plane = height * width;
        let mut out = vec![0f32; 3 * plane];
        self.convert((height, width), |i, [r, g, b]| {
            out[i] = r as f32 / 255.0;
            out[plane + i] = g as f32 / 255.0;
            out[2 * plane + i] = b as f32 / 255.0;
        });
        out
    }

    /// Resizes the planes to `(height, width)` and hands each output pixel's RGB to `put`.
    fn convert(&self, (height, width): (usize, usize), mut put: impl FnMut(usize, [u8; 3])) {
        let chroma = Yuv420::chroma_size(self.width, self.height);
        assert_eq!(self.y.len(), self.width * self.height, "the Y plane");
        assert_eq!(self.u.len(), chroma.0 * chroma.1, "the U plane");
        assert_eq!(self.v.len(), chroma.0 * chroma.1, "the V plane");
        let target = (width, height);
        let luma = (self.width, self.height);
        let y = resize_plane(self.y, luma, target);
        let small =
            luma.0 < CHROMA_ENLARGED_BELOW * width || luma.1 < CHROMA_ENLARGED_BELOW * height;
        let chroma_plane = |plane: &[u8]| {
            if small {
                let enlarged = resize_plane_with(plane, chroma, luma, Filter::Bicubic);
                resize_plane(&enlarged, luma, target)
            } else {
                resize_plane(plane, chroma, target)
            }
        };
        let (u, v) = (chroma_plane(self.u), chroma_plane(self.v));
        let [crv, cbu, cgu, cgv] = self.matrix.chroma(self.full_range);
        let (y0, cy) = if self.full_range {
            (0, 1 << 16)
        } else {
            (16, 76309)
        };
        let clip = |x: i32| (x >> 16).clamp(0, 255) as u8;
        for (i, ((&y, &u), &v)) in y.iter().zip(&u).zip(&v).enumerate() {
            let l = (y as i32 - y0) * cy + (1 << 15);
            let (u, v) = (u as i32 - 128, v as i32 - 128);
            put(
                i,
                [
                    clip(l + crv * v),
                    clip(l - cgu * u - cgv * v),
                    clip(l + cbu * u),
                ],
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The table is the matrices' own numbers: each entry within one unit of
    /// `2^16 · entry · (255/224 for limited-range chroma)`.
    #[test]
    fn coefficients_are_the_matrices() {
        for (m, kr, kb) in [
            (YuvMatrix::Bt601, 0.299, 0.114),
            (YuvMatrix::Bt709, 0.2126, 0.0722),
            (YuvMatrix::Fcc, 0.30, 0.11),
            (YuvMatrix::Smpte240m, 0.212, 0.087),
            (YuvMatrix::Bt2020, 0.2627, 0.0593),
        ] {
            let kg = 1.0 - kr - kb;
            let exact = [
                2.0 * (1.0 - kr),
                2.0 * (1.0 - kb),
                2.0 * kb * (1.0 - kb) / kg,
                2.0 * kr * (1.0 - kr) / kg,
            ];
            for full in [false, true] {
                let scale = if full { 1.0 } else { 255.0 / 224.0 };
                for (got, want) in m.chroma(full).iter().zip(exact) {
                    let want = want * scale * 65536.0;
                    assert!(
                        (*got as f64 - want).abs() <= 1.0,
                        "{m:?} {full}: {got} vs {want}"
                    );
                }
            }
            assert_eq!(YuvMatrix::from_ffprobe(m.name()), m);
        }
        assert!((76309.0 - 255.0 / 219.0 * 65536.0f64).abs() < 0.5);
    }

    /// Black, white and the primaries come out as they should, at both ranges.
    #[test]
    fn extremes_and_primaries() {
        let one = |y: u8, u: u8, v: u8, full: bool| {
            let planes = [y, u, v];
            Yuv420::from_planes(&planes, (1, 1), full, YuvMatrix::Bt601)
                .unwrap()
                .to_rgb((1, 1))
        };
        assert_eq!(one(16, 128, 128, false), [0, 0, 0]);
        assert_eq!(one(235, 128, 128, false), [255, 255, 255]);
        assert_eq!(one(0, 128, 128, true), [0, 0, 0]);
        assert_eq!(one(255, 128, 128, true), [255, 255, 255]);
        // BT.601 red, limited range: Y 81.48 rounded to 81, U 90, V 240.
        assert_eq!(one(81, 90, 240, false), [254, 0, 0]);
        // Out of gamut clips rather than wraps.
        assert_eq!(one(235, 255, 255, false), [255, 102, 255]);
        assert_eq!(one(16, 0, 0, false), [0, 154, 0]);
    }

    #[test]
    fn odd_sizes_have_rounded_up_chroma() {
        assert_eq!(Yuv420::chroma_size(5, 3), (3, 2));
        let planes = vec![100u8; 5 * 3 + 2 * 3 * 2];
        let f = Yuv420::from_planes(&planes, (5, 3), false, YuvMatrix::Bt709).unwrap();
        assert_eq!(f.to_rgb((2, 2)).len(), 12);
        assert!(Yuv420::from_planes(&planes[1..], (5, 3), false, YuvMatrix::Bt709).is_none());
    }
}
