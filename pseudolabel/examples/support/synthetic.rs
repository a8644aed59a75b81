//! Deterministic model inputs for the ONNX Runtime examples (`ort_bound`, `ort_settings`): the
//! same pseudo-random pixels, speeds and regions in both, built before any clock starts.

use anyd_pseudolabel::ModelSpec;

/// `frames` frames for `spec`: pixels in [0, 1) from a xorshift generator, speeds 0..20 m/s,
/// regions cycling through the vocabulary.
pub fn inputs(spec: &ModelSpec, frames: usize) -> (Vec<f32>, Vec<f32>, Vec<i64>) {
    let per = spec.pixels_per_frame();
    let g = spec.vocabulary.len() as i64;
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let mut next = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 40) as f32 / (1u64 << 24) as f32
    };
    let pixels: Vec<f32> = (0..frames * per).map(|_| next()).collect();
    let speed: Vec<f32> = (0..frames).map(|i| (i % 20) as f32).collect();
    let region: Vec<i64> = (0..frames as i64).map(|i| i % g).collect();
    (pixels, speed, region)
}
