//! Figures for anyd's reports, in the look of matplotlib's defaults: a white background, the
//! `tab10` colour cycle, DejaVu Sans, black axes with tick labels. [`png`] draws on a bitmap with
//! [plotters] and returns PNG bytes.
//!
//! The font is bundled (`fonts/DejaVuSans-subset.ttf`, Latin-1 and a few symbols such as `²`,
//! `×`, `–`, `…`, `μ`), so drawing text never depends on the machine's fonts or fontconfig.
//!
//! ```
//! use anyd_plot::plotters::prelude::*;
//! let png = anyd_plot::png(320, 200, |root| {
//!     let mut chart = ChartBuilder::on(&root)
//!         .caption("y = x²", anyd_plot::font(16.0))
//!         .margin(8)
//!         .x_label_area_size(30)
//!         .y_label_area_size(40)
//!         .build_cartesian_2d(0.0..1.0, 0.0..1.0)?;
//!     chart.configure_mesh().x_desc("x").draw()?;
//!     chart.draw_series(LineSeries::new((0..=10).map(|i| (i as f64 / 10.0, (i * i) as f64 / 100.0)), anyd_plot::TAB10[0]))?;
//!     Ok(())
//! })
//! .unwrap();
//! let image = image::load_from_memory(&png).unwrap();
//! assert_eq!((image.width(), image.height()), (320, 200));
//! ```

use std::sync::OnceLock;

pub use plotters;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::{FontStyle, RGBColor, TextStyle};

/// The bundled font's family name, as plotters is told it.
const FAMILY: &str = "sans-serif";
static FONT_BYTES: &[u8] = include_bytes!("../fonts/DejaVuSans-subset.ttf");

/// matplotlib's default colour cycle (`tab10`).
pub const TAB10: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

/// The largest figure side, pixels: a bound on memory (3 bytes a pixel) whatever asks for one.
pub const MAX_SIDE: u32 = 8192;

/// Why a figure could not be made.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("a figure of {width}×{height} pixels is outside 1–{MAX_SIDE} per side")]
    Size { width: u32, height: u32 },
    #[error("drawing the figure: {0}")]
    Draw(String),
    #[error("encoding the figure as PNG: {0}")]
    Encode(String),
}

/// The drawing result of a figure's body: plotters' errors, boxed.
pub type DrawResult = Result<(), Box<dyn std::error::Error>>;

/// The bundled font at `size` pixels, black.
pub fn font(size: f64) -> TextStyle<'static> {
    register();
    TextStyle::from((FAMILY, size).into_font()).color(&BLACK)
}

fn register() {
    static DONE: OnceLock<()> = OnceLock::new();
    DONE.get_or_init(|| {
        // The bytes are the bundled file, checked by this crate's tests: it parses.
        let _ = plotters::style::register_font(FAMILY, FontStyle::Normal, FONT_BYTES);
    });
}

/// Draws a `width` × `height` figure on a white background with `draw`, and encodes it as PNG.
pub fn png<F>(width: u32, height: u32, draw: F) -> Result<Vec<u8>, PlotError>
where
    F: FnOnce(DrawingArea<BitMapBackend<'_>, Shift>) -> DrawResult,
{
    if !(1..=MAX_SIDE).contains(&width) || !(1..=MAX_SIDE).contains(&height) {
        return Err(PlotError::Size { width, height });
    }
    register();
    let mut rgb = vec![255u8; width as usize * height as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, (width, height)).into_drawing_area();
        root.fill(&WHITE)
            .map_err(|e| PlotError::Draw(e.to_string()))?;
        draw(root.clone()).map_err(|e| PlotError::Draw(e.to_string()))?;
        root.present().map_err(|e| PlotError::Draw(e.to_string()))?;
    }
    let image = image::RgbImage::from_raw(width, height, rgb)
        .ok_or_else(|| PlotError::Encode("the pixel buffer has the wrong size".into()))?;
    let mut out = std::io::Cursor::new(Vec::new());
    image
        .write_to(&mut out, image::ImageFormat::Png)
        .map_err(|e| PlotError::Encode(e.to_string()))?;
    Ok(out.into_inner())
}

/// A number for a tick label or a legend, in as few characters as it needs: `0.5`, `12`, `1e-4`.
///
/// ```
/// assert_eq!(anyd_plot::short_number(0.5), "0.5");
/// assert_eq!(anyd_plot::short_number(1200.0), "1200");
/// assert_eq!(anyd_plot::short_number(0.0001), "1e-4");
/// assert_eq!(anyd_plot::short_number(0.123456), "0.123");
/// ```
pub fn short_number(v: f64) -> String {
    if v == 0.0 || !v.is_finite() {
        return format!("{v}");
    }
    let a = v.abs();
    if !(1e-3..1e5).contains(&a) {
        let e = a.log10().floor() as i32;
        let m = v / 10f64.powi(e);
        return if (m.round() - m).abs() < 1e-9 {
            format!("{}e{e}", m.round())
        } else {
            format!("{m:.1}e{e}")
        };
    }
    let text = format!("{v:.3}");
    let text = text.trim_end_matches('0').trim_end_matches('.');
    // Three significant digits below 1.
    if a < 1.0 {
        let digits = (-a.log10().floor()) as usize + 2;
        let t = format!("{v:.digits$}");
        return t.trim_end_matches('0').trim_end_matches('.').to_string();
    }
    text.to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Dark pixels (every channel under 100) in a rectangle of a decoded figure.
    fn dark_pixels(png: &[u8], x0: u32, y0: u32, x1: u32, y1: u32) -> usize {
        let img = image::load_from_memory(png).unwrap().to_rgb8();
        (y0..y1)
            .flat_map(|y| (x0..x1).map(move |x| (x, y)))
            .filter(|&(x, y)| img.get_pixel(x, y).0.iter().all(|&c| c < 100))
            .count()
    }

    #[test]
    fn the_bundled_font_draws_text() {
        assert!(ab_glyph_parses(), "the bundled font does not parse");
        let text = png(200, 60, |root| {
            root.draw(&Text::new("Miami 0.52 m²", (10, 20), font(20.0)))?;
            Ok(())
        })
        .unwrap();
        assert!(dark_pixels(&text, 0, 0, 200, 60) > 100, "no text was drawn");
        let blank = png(200, 60, |_| Ok(())).unwrap();
        assert_eq!(dark_pixels(&blank, 0, 0, 200, 60), 0);
    }

    fn ab_glyph_parses() -> bool {
        plotters::style::register_font("test-family", FontStyle::Normal, FONT_BYTES).is_ok()
    }

    #[test]
    fn sizes_out_of_range_are_refused() {
        assert!(matches!(
            png(0, 10, |_| Ok(())),
            Err(PlotError::Size { .. })
        ));
        assert!(matches!(
            png(10, MAX_SIDE + 1, |_| Ok(())),
            Err(PlotError::Size { .. })
        ));
    }

    #[test]
    fn short_numbers() {
        assert_eq!(short_number(0.052), "0.052");
        assert_eq!(short_number(3.0), "3");
        assert_eq!(short_number(2.5e-5), "2.5e-5");
    }
}
