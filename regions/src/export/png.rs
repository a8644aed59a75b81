//! A city's regions as a PNG picture: cells filled in translucent colours, cell borders, trace
//! points coloured by region, centroids with their region number, and a legend of swatches.
//!
//! Drawn in the city's metric projection, so the picture's aspect ratio is the city's in metres.
//! Labels use a built-in 3×5 pixel digit font: no system fonts are needed.

use tiny_skia::{Color, FillRule, Paint, PathBuilder, Pixmap, Rect, Stroke, Transform};

use super::cells::cells_of;
use super::{city_position, group_points, ExportError, Rgb};
use crate::lookup::RegionIndex;
use crate::map::{LatLon, RegionMap};
use crate::project::LocalProjection;

/// Picture settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PngOptions {
    /// Pixels along the longer side of the city's extent (the legend adds a strip below).
    pub size_px: u32,
}

impl Default for PngOptions {
    fn default() -> Self {
        Self { size_px: 1024 }
    }
}

impl PngOptions {
    pub const MIN_SIZE: u32 = 64;
    pub const MAX_SIZE: u32 = 8192;
}

const MARGIN: f32 = 16.0;
/// Size of one pixel of the digit font, in image pixels.
const FONT_PX: f32 = 3.0;

/// The regions of city `code` of `map` (and the given trace points inside its extent) as PNG
/// bytes.
///
/// ```
/// use anyd_regions::{render_png, LatLon, PngOptions, RegionMap};
/// let map = RegionMap::example();
/// let traces = [LatLon { lat: 25.9, lon: -80.2 }];
/// let png = render_png(&map, "MIA", Some(&traces), PngOptions { size_px: 256 }).unwrap();
/// let image = tiny_skia::Pixmap::decode_png(&png).unwrap();
/// assert_eq!(image.height(), 256 + 32); // map + legend strip
/// ```
pub fn render_png(
    map: &RegionMap,
    code: &str,
    traces: Option<&[LatLon]>,
    options: PngOptions,
) -> Result<Vec<u8>, ExportError> {
    let city = city_position(map, code)?;
    png_of(&RegionIndex::new(map), city, traces, options)
}

/// As [`render_png`], with an index already built and the city by position.
pub fn png_of(
    index: &RegionIndex,
    city: usize,
    traces: Option<&[LatLon]>,
    options: PngOptions,
) -> Result<Vec<u8>, ExportError> {
    let size = options.size_px;
    if !(PngOptions::MIN_SIZE..=PngOptions::MAX_SIZE).contains(&size) {
        return Err(ExportError::Size {
            size,
            min: PngOptions::MIN_SIZE,
            max: PngOptions::MAX_SIZE,
        });
    }
    let cells = cells_of(index, city)?;
    let c = &index.map().cities[city];
    let e = c.extent;
    let proj = LocalProjection::new(c.origin);
    let (xw, ys) = proj.to_xy(e.south, e.west);
    let (xe, yn) = proj.to_xy(e.north, e.east);
    let (w_m, h_m) = ((xe - xw).max(1.0), (yn - ys).max(1.0));
    let inner = size as f64 - 2.0 * MARGIN as f64;
    let scale = inner / w_m.max(h_m);
    let map_w = (w_m * scale).round().max(1.0) as u32;
    let map_h = (h_m * scale).round().max(1.0) as u32;
    let legend_h = 32u32;
    let width = map_w + 2 * MARGIN as u32;
    let height = map_h + 2 * MARGIN as u32 + legend_h;
    let to_px = |x: f64, y: f64| {
        (
            MARGIN + ((x - xw) * scale) as f32,
            MARGIN + ((yn - y) * scale) as f32,
        )
    };

    let mut pixmap = Pixmap::new(width, height).ok_or(ExportError::Size {
        size,
        min: PngOptions::MIN_SIZE,
        max: PngOptions::MAX_SIZE,
    })?;
    pixmap.fill(Color::WHITE);
    let id = Transform::identity();

    // Cells, translucent.
    for cell in &cells {
        if let Some(path) = ring_path(&cell.ring_xy, &to_px) {
            pixmap.fill_path(&path, &paint(cell.colour, 80), FillRule::Winding, id, None);
        }
    }
    // Trace points, one path per region.
    if let Some(points) = traces {
        let groups = group_points(index, city, &cells, points);
        let r = (size as f32 / 700.0).max(1.0);
        for (cell, group) in cells.iter().zip(&groups) {
            let mut pb = PathBuilder::new();
            for p in group {
                let (x, y) = proj.to_xy(p.lat, p.lon);
                let (px, py) = to_px(x, y);
                pb.push_circle(px, py, r);
            }
            if let Some(path) = pb.finish() {
                pixmap.fill_path(
                    &path,
                    &paint(darker(cell.colour), 200),
                    FillRule::Winding,
                    id,
                    None,
                );
            }
        }
    }
    // Borders.
    let border = Stroke {
        width: (size as f32 / 600.0).max(1.0),
        ..Stroke::default()
    };
    for cell in &cells {
        if let Some(path) = ring_path(&cell.ring_xy, &to_px) {
            pixmap.stroke_path(&path, &paint(Rgb(0x33, 0x33, 0x33), 255), &border, id, None);
        }
    }
    // Centroids (leaf regions): coloured dot with a dark ring, then the region number.
    let dot = (size as f32 / 160.0).max(3.0);
    for cell in &cells {
        let (x, y) = proj.to_xy(cell.centroid.lat, cell.centroid.lon);
        let (px, py) = to_px(x, y);
        if let Some(circle) = PathBuilder::from_circle(px, py, dot) {
            pixmap.fill_path(
                &circle,
                &paint(cell.colour, 255),
                FillRule::Winding,
                id,
                None,
            );
            let ring = Stroke {
                width: 1.5,
                ..Stroke::default()
            };
            pixmap.stroke_path(&circle, &paint(Rgb(0, 0, 0), 255), &ring, id, None);
        }
        draw_label(
            &mut pixmap,
            &label(&c.code, &cell.id),
            px + dot + 2.0,
            py - dot,
            true,
        );
    }
    // Legend: one swatch per cell in order, with its number.
    let mut lx = MARGIN;
    let ly = height as f32 - legend_h as f32 + 4.0;
    for cell in &cells {
        let text = label(&c.code, &cell.id);
        if lx + 20.0 + text_width(&text) > width as f32 {
            break;
        }
        if let Some(rect) = Rect::from_xywh(lx, ly, 16.0, 16.0) {
            pixmap.fill_rect(rect, &paint(cell.colour, 255), id, None);
        }
        draw_label(&mut pixmap, &text, lx + 19.0, ly, false);
        lx += 19.0 + text_width(&text) + 10.0;
    }
    pixmap
        .encode_png()
        .map_err(|e| ExportError::Png(e.to_string()))
}

fn paint(c: Rgb, alpha: u8) -> Paint<'static> {
    let mut p = Paint::default();
    p.set_color_rgba8(c.0, c.1, c.2, alpha);
    p.anti_alias = true;
    p
}

fn darker(c: Rgb) -> Rgb {
    let f = |v: u8| (v as f32 * 0.75) as u8;
    Rgb(f(c.0), f(c.1), f(c.2))
}

fn ring_path(
    ring: &[(f64, f64)],
    to_px: &impl Fn(f64, f64) -> (f32, f32),
) -> Option<tiny_skia::Path> {
    let mut pb = PathBuilder::new();
    for (i, &(x, y)) in ring.iter().enumerate() {
        let (px, py) = to_px(x, y);
        if i == 0 {
            pb.move_to(px, py);
        } else {
            pb.line_to(px, py);
        }
    }
    pb.close();
    pb.finish()
}

/// The part of a region id after `<CODE>-` (`MIA-1.0` → `1.0`), which the digit font can draw.
fn label(code: &str, id: &str) -> String {
    id.strip_prefix(code)
        .and_then(|s| s.strip_prefix('-'))
        .unwrap_or(id)
        .chars()
        .filter(|ch| ch.is_ascii_digit() || *ch == '.' || *ch == '-')
        .collect()
}

/// Rows of a 3×5 glyph, 3 bits each (MSB = left column).
fn glyph(ch: char) -> [u8; 5] {
    match ch {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '.' => [0, 0, 0, 0, 2],
        '-' => [0, 0, 7, 0, 0],
        _ => [0; 5],
    }
}

fn text_width(text: &str) -> f32 {
    text.chars().count() as f32 * 4.0 * FONT_PX
}

/// Draws `text` with its top-left at (x, y); `boxed` puts a white box behind it for contrast.
fn draw_label(pixmap: &mut Pixmap, text: &str, x: f32, y: f32, boxed: bool) {
    let id = Transform::identity();
    if boxed {
        if let Some(r) = Rect::from_xywh(
            x - 2.0,
            y - 2.0,
            text_width(text) + 2.0,
            5.0 * FONT_PX + 4.0,
        ) {
            pixmap.fill_rect(r, &paint(Rgb(255, 255, 255), 220), id, None);
        }
    }
    let black = paint(Rgb(0, 0, 0), 255);
    for (k, ch) in text.chars().enumerate() {
        let gx = x + k as f32 * 4.0 * FONT_PX;
        for (row, bits) in glyph(ch).iter().enumerate() {
            for col in 0..3 {
                if bits & (4 >> col) != 0 {
                    let px = gx + col as f32 * FONT_PX;
                    let py = y + row as f32 * FONT_PX;
                    if let Some(r) = Rect::from_xywh(px, py, FONT_PX, FONT_PX) {
                        pixmap.fill_rect(r, &black, id, None);
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn labels_keep_what_the_font_draws() {
        assert_eq!(label("MIA", "MIA-1.0"), "1.0");
        assert_eq!(label("MIA", "MIA-12"), "12");
        assert_eq!(label("MIA", "other-3"), "-3");
        for ch in "0123456789.-".chars() {
            assert_ne!(glyph(ch), [0; 5], "{ch}");
        }
    }

    #[test]
    fn sizes_out_of_range_are_rejected() {
        let map = RegionMap::example();
        let err = render_png(&map, "MIA", None, PngOptions { size_px: 10 }).unwrap_err();
        assert_eq!(
            err.to_string(),
            "image size 10 px: must be between 64 and 8192"
        );
    }
}
