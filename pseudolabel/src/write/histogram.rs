//! `histogram.png`: the score histogram of each city.

use super::WriteError;

/// The most panels drawn: the picture's size is bounded whatever the number of distinct cities a
/// manifest names (each panel is 640×80 pixels; 10⁵ cities would have asked for 20 GB).
pub(crate) const MAX_HISTOGRAM_PANELS: usize = 32;

/// Draws one histogram panel of scores per city (log-spaced bins shared by all panels; the red line
/// is the threshold), top to bottom in the order given, and returns the PNG bytes. Past
/// [`MAX_HISTOGRAM_PANELS`] cities, the last panel pools the scores of all the rest.
pub(crate) fn histogram_png(
    cities: &[(String, Vec<f32>)],
    threshold: Option<f32>,
) -> Result<Vec<u8>, WriteError> {
    use tiny_skia::{Color, Paint, Pixmap, Rect, Transform};
    let pooled;
    let cities = if cities.len() > MAX_HISTOGRAM_PANELS {
        let (shown, rest) = cities.split_at(MAX_HISTOGRAM_PANELS - 1);
        let others = rest.iter().flat_map(|(_, v)| v.iter().copied()).collect();
        let mut panels = shown.to_vec();
        panels.push((format!("{} other cities", rest.len()), others));
        pooled = panels;
        &pooled[..]
    } else {
        cities
    };
    const W: u32 = 640;
    const PANEL: u32 = 80;
    const BINS: usize = 64;
    let n = cities.len().max(1) as u32;
    let mut pix = Pixmap::new(W, PANEL * n)
        .ok_or_else(|| WriteError::Invalid("histogram has no size".into()))?;
    pix.fill(Color::WHITE);
    let all: Vec<f32> = cities
        .iter()
        .flat_map(|(_, v)| v.iter().copied())
        .filter(|v| *v > 0.0 && v.is_finite())
        .collect();
    let (lo, hi) = all
        .iter()
        .fold((f32::MAX, f32::MIN), |(a, b), &v| (a.min(v), b.max(v)));
    if all.is_empty() || lo >= hi {
        return pix
            .encode_png()
            .map_err(|e| WriteError::Invalid(format!("encoding histogram: {e}")));
    }
    let (llo, lhi) = ((lo as f64).ln(), (hi as f64).ln() + 1e-9);
    let bin = |v: f32| -> usize {
        ((((v.max(lo) as f64).ln() - llo) / (lhi - llo)) * BINS as f64)
            .floor()
            .clamp(0.0, (BINS - 1) as f64) as usize
    };
    let palette = [
        (31, 119, 180),
        (255, 127, 14),
        (44, 160, 44),
        (214, 39, 40),
        (148, 103, 189),
        (140, 86, 75),
        (227, 119, 194),
        (127, 127, 127),
        (188, 189, 34),
        (23, 190, 207),
    ];
    for (row, (_, scores)) in cities.iter().enumerate() {
        let mut counts = [0u32; BINS];
        for &s in scores.iter().filter(|s| s.is_finite()) {
            counts[bin(s)] += 1;
        }
        let max = *counts.iter().max().unwrap_or(&1) as f32;
        let (r, g, b) = palette[row % palette.len()];
        let mut paint = Paint::default();
        paint.set_color_rgba8(r, g, b, 255);
        let top = (row as u32 * PANEL) as f32;
        let bw = W as f32 / BINS as f32;
        for (i, &c) in counts.iter().enumerate() {
            if c == 0 {
                continue;
            }
            let h = (PANEL as f32 - 6.0) * c as f32 / max.max(1.0);
            if let Some(rect) = Rect::from_xywh(
                i as f32 * bw + 1.0,
                top + PANEL as f32 - 2.0 - h,
                bw - 2.0,
                h,
            ) {
                pix.fill_rect(rect, &paint, Transform::identity(), None);
            }
        }
        let mut line = Paint::default();
        line.set_color_rgba8(200, 200, 200, 255);
        if let Some(rect) = Rect::from_xywh(0.0, top + PANEL as f32 - 1.0, W as f32, 1.0) {
            pix.fill_rect(rect, &line, Transform::identity(), None);
        }
    }
    if let Some(t) = threshold.filter(|t| *t > 0.0 && t.is_finite()) {
        let x =
            (((t as f64).ln() - llo) / (lhi - llo) * W as f64).clamp(0.0, W as f64 - 2.0) as f32;
        let mut red = Paint::default();
        red.set_color_rgba8(220, 0, 0, 255);
        if let Some(rect) = Rect::from_xywh(x, 0.0, 2.0, (PANEL * n) as f32) {
            pix.fill_rect(rect, &red, Transform::identity(), None);
        }
    }
    pix.encode_png()
        .map_err(|e| WriteError::Invalid(format!("encoding histogram: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn many_cities_are_pooled_into_a_bounded_picture() {
        let cities: Vec<(String, Vec<f32>)> = (0..100_000)
            .map(|i| (format!("C{i}"), vec![0.01 + (i % 97) as f32 * 0.01]))
            .collect();
        let png = histogram_png(&cities, Some(0.3)).unwrap();
        let img = image::load_from_memory(&png).unwrap();
        assert_eq!(
            (img.width(), img.height()),
            (640, 80 * MAX_HISTOGRAM_PANELS as u32)
        );
        let few = histogram_png(&cities[..3], None).unwrap();
        assert_eq!(image::load_from_memory(&few).unwrap().height(), 240);
    }
}
