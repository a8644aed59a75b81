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
//!
//! - **Video frames** are not RGB: the decoder's YUV 4:2:0 planes are each resized to the model
//!   input with the same Pillow bilinear ([`resize_plane`], mode `L`), then converted to RGB at
//!   that size with a documented integer formula ([`Yuv420`]), which the training code's video
//!   reader (`anyd_train.video_frames`) follows byte for byte.
//!
//! The files follow the pixels' path: `decoder` (bytes → RGB8, [`decode`]), `resize`
//! ([`resize_bilinear`], [`resize_plane`]), `tensor` ([`model_input`]: RGB8 → the CHW floats the
//! models are fed; [`load_image`] does all three for an image file) and `yuv` (a video frame's
//! planes → the same floats, [`Yuv420::model_input`]).

mod decoder;
mod resize;
mod tensor;
mod yuv;

pub use decoder::{
    decode, decode_draft, decode_within, draft_scale, DecodeOptions, JpegDecoding, PixelError,
};
pub use resize::{resize_bilinear, resize_plane};
pub use tensor::{load_image, model_input};
pub use yuv::{Yuv420, YuvMatrix, CHROMA_ENLARGED_BELOW};

/// Largest image side, pixels, that `anyd pseudolabel run` and `anyd serve` decode: a header
/// claiming more is refused before anything is allocated (a 6 KB file can claim 60,000² pixels).
/// 8192² RGB is 192 MiB decoded.
pub const MAX_IMAGE_SIDE: usize = 8192;

/// Version of the frames → pixels path (decoding, resizing, video conversion): bumped whenever a
/// change gives any frame other model inputs. 0: not recorded (older binaries: PIL-exact RGB and
/// grayscale JPEGs and PNGs, ffmpeg-scaled video frames, CMYK JPEGs through the image crate);
/// 2: video frames decoded at full size and resized like images, PIL-exact CMYK JPEGs; 3: video
/// frames' YUV planes resized to the model input, then converted to RGB ([`Yuv420`]).
pub const PREPROCESSING_VERSION: u32 = 3;
