//! A city's regions as a PNG figure, in the look of a matplotlib map: axes in kilometres east and
//! north of the city's origin (so the grid is the scale), a title with the city, its number of
//! regions and the map version, the cells in translucent colours with their borders, each
//! region's centroid and id, the trace points drawn faintly so that their density shows, and a
//! legend with each region's colour, id and point count.
//!
//! With traces, the cells are shaded by distance from the data: full colour within a buffer of
//! [`BUFFER_CELLS`] grid cells (1/[`GRID`] of the extent each) around the points, faint beyond, so a
//! small trace does not look like a big region. Drawn in the city's metric projection: the
//! figure's aspect ratio is the city's in metres.

use anyd_plot::plotters::prelude::*;
use anyd_plot::{font, short_number};

use super::cells::{cells_of, RegionCell};
use super::{city_position, first_of_region, group_points, ExportError, Rgb};
use crate::lookup::RegionIndex;
use crate::map::{LatLon, RegionMap};
use crate::project::LocalProjection;

/// Figure settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PngOptions {
    /// Pixels along the longer side of the map's plotting area (axes, title and legend are added
    /// around it: [`PngOptions::FRAME_WIDTH`], [`PngOptions::FRAME_HEIGHT`]).
    pub size_px: u32,
}

impl Default for PngOptions {
    fn default() -> Self {
        Self { size_px: 1024 }
    }
}

impl PngOptions {
    pub const MIN_SIZE: u32 = 64;
    pub const MAX_SIZE: u32 = 6144;
    /// Pixels the figure is wider than its plotting area: the y axis and the legend column.
    pub const FRAME_WIDTH: u32 = LEFT + RIGHT + LEGEND;
    /// Pixels the figure is taller than its plotting area: the title and the x axis.
    pub const FRAME_HEIGHT: u32 = TITLE + BOTTOM + TOP_GAP;
}

const LEFT: u32 = 72;
const RIGHT: u32 = 16;
const LEGEND: u32 = 250;
const TITLE: u32 = 44;
const TOP_GAP: u32 = 8;
const BOTTOM: u32 = 52;
/// The data buffer's grid: the extent in `GRID × GRID` cells.
pub const GRID: usize = 96;
/// Grid cells around a trace point that count as near the data.
pub const BUFFER_CELLS: usize = 3;
/// Cell fill opacity near the data (or everywhere, without traces), and far from it.
const NEAR_ALPHA: f64 = 80.0 / 255.0;
const FAR_ALPHA: f64 = 22.0 / 255.0;
/// Legend rows the column has room for at 22 px each.
const LEGEND_ROW: u32 = 22;

/// The regions of city `code` of `map` (and the given trace points inside its extent) as PNG
/// bytes.
///
/// ```
/// use anyd_regions::{render_png, LatLon, PngOptions, RegionMap};
/// let map = RegionMap::example();
/// let traces = [LatLon { lat: 25.9, lon: -80.2 }];
/// let png = render_png(&map, "MIA", Some(&traces), PngOptions { size_px: 256 }).unwrap();
/// let image = image::load_from_memory(&png).unwrap();
/// assert_eq!(image.width().max(image.height()) > 256, true);
/// assert!(image.width() - PngOptions::FRAME_WIDTH == 256 || image.height() - PngOptions::FRAME_HEIGHT == 256);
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

fn colour(c: Rgb) -> RGBColor {
    RGBColor(c.0, c.1, c.2)
}

fn darker(c: Rgb) -> RGBColor {
    let f = |v: u8| (v as f32 * 0.6) as u8;
    RGBColor(f(c.0), f(c.1), f(c.2))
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
    let map = index.map();
    let c = &map.cities[city];
    let e = c.extent;
    let proj = LocalProjection::new(c.origin);
    let (xw, ys) = proj.to_xy(e.south, e.west);
    let (xe, yn) = proj.to_xy(e.north, e.east);
    let (w_m, h_m) = ((xe - xw).max(1.0), (yn - ys).max(1.0));
    let scale = size as f64 / w_m.max(h_m);
    let map_w = (w_m * scale).round().max(1.0) as u32;
    let map_h = (h_m * scale).round().max(1.0) as u32;
    let (width, height) = (
        map_w + PngOptions::FRAME_WIDTH,
        map_h + PngOptions::FRAME_HEIGHT,
    );
    let km = |m: f64| m / 1000.0;
    let groups = traces.map(|t| group_points(index, city, &cells, t));
    let near = groups
        .as_ref()
        .map(|g| near_data(g, &proj, (xw, ys), (w_m, h_m)));
    // One legend row per region: a region of several centroids has several cells.
    let legend: Vec<&RegionCell> = cells
        .iter()
        .zip(first_of_region(&cells))
        .filter_map(|(c, first)| first.then_some(c))
        .collect();
    let regions = legend.len();
    let hash = map
        .content_hash
        .strip_prefix("sha256:")
        .unwrap_or(&map.content_hash);
    let hash: String = hash.chars().take(12).collect();
    let title = format!(
        "{} ({}): {regions} region{} · map {hash}",
        c.name,
        c.code,
        if regions == 1 { "" } else { "s" }
    );
    anyd_plot::png(width, height, |root| {
        let (plot_area, legend_area) = root.split_horizontally(width - LEGEND);
        let mut chart = ChartBuilder::on(&plot_area)
            .caption(&title, font(18.0))
            .margin_top(TOP_GAP)
            .margin_right(RIGHT)
            .x_label_area_size(BOTTOM)
            .y_label_area_size(LEFT)
            .build_cartesian_2d(km(xw)..km(xe), km(ys)..km(yn))?;
        chart
            .configure_mesh()
            .light_line_style(BLACK.mix(0.05))
            .bold_line_style(BLACK.mix(0.12))
            .x_desc("km east of the city origin")
            .y_desc("km north of the city origin")
            .axis_desc_style(font(13.0))
            .x_label_formatter(&|v| short_number(*v))
            .y_label_formatter(&|v| short_number(*v))
            .x_label_style(font(12.0))
            .y_label_style(font(12.0))
            .draw()?;
        let ring = |cell: &RegionCell| -> Vec<(f64, f64)> {
            cell.ring_xy.iter().map(|&(x, y)| (km(x), km(y))).collect()
        };
        // Cells: faint where there is no data near, full colour within the buffer around it.
        let far = if near.is_some() {
            FAR_ALPHA
        } else {
            NEAR_ALPHA
        };
        for cell in &cells {
            chart.draw_series([Polygon::new(
                ring(cell),
                colour(cell.colour).mix(far).filled(),
            )])?;
        }
        if let Some(near) = &near {
            let (gw, gh) = (w_m / GRID as f64, h_m / GRID as f64);
            for gy in 0..GRID {
                for gx in 0..GRID {
                    if !near[gy * GRID + gx] {
                        continue;
                    }
                    let (x0, y0) = (xw + gx as f64 * gw, ys + gy as f64 * gh);
                    let at = proj.to_latlon(x0 + gw / 2.0, y0 + gh / 2.0);
                    let Some(hit) = index.lookup_in_city(city, at.lat, at.lon) else {
                        continue;
                    };
                    let Some(cell) = cells.iter().find(|c| c.region == hit.region) else {
                        continue;
                    };
                    let tint = colour(cell.colour).mix(NEAR_ALPHA - FAR_ALPHA);
                    chart.draw_series([Rectangle::new(
                        [(km(x0), km(y0)), (km(x0 + gw), km(y0 + gh))],
                        tint.filled(),
                    )])?;
                }
            }
        }
        // Trace points, faint, so that where they pile up is darker.
        if let Some(groups) = &groups {
            let n: usize = groups.iter().map(Vec::len).sum();
            let alpha = (2000.0 / n.max(1) as f64).clamp(0.08, 0.6);
            for (cell, group) in cells.iter().zip(groups) {
                let dot = darker(cell.colour).mix(alpha).filled();
                chart.draw_series(group.iter().map(|p| {
                    let (x, y) = proj.to_xy(p.lat, p.lon);
                    Circle::new((km(x), km(y)), 1, dot)
                }))?;
            }
        }
        // Borders.
        for cell in &cells {
            let mut r = ring(cell);
            r.push(r[0]);
            chart.draw_series([PathElement::new(
                r,
                RGBColor(0x33, 0x33, 0x33).stroke_width(1),
            )])?;
        }
        // Centroids and ids.
        for cell in &cells {
            let (x, y) = proj.to_xy(cell.centroid.lat, cell.centroid.lon);
            let at = (km(x), km(y));
            chart.draw_series([Circle::new(at, 5, colour(cell.colour).filled())])?;
            chart.draw_series([Circle::new(at, 5, BLACK.stroke_width(1))])?;
            chart.draw_series([
                EmptyElement::at(at) + Text::new(cell.id.clone(), (8, -20), font(13.0))
            ])?;
        }
        // Legend column: colour, id, points.
        let rows = ((height.saturating_sub(TITLE + 40)) / LEGEND_ROW) as usize;
        legend_area.draw(&Text::new(
            "region   trace points",
            (12, TITLE as i32),
            font(13.0),
        ))?;
        for (i, cell) in legend.iter().take(rows.max(1)).enumerate() {
            let y = (TITLE + 22 + i as u32 * LEGEND_ROW) as i32;
            let more = i + 1 == rows && legend.len() > rows;
            if more {
                legend_area.draw(&Text::new(
                    format!("… {} more regions", legend.len() - i),
                    (12, y),
                    font(12.0),
                ))?;
                break;
            }
            legend_area.draw(&Rectangle::new(
                [(12, y), (28, y + 14)],
                colour(cell.colour).mix(0.8).filled(),
            ))?;
            legend_area.draw(&Rectangle::new(
                [(12, y), (28, y + 14)],
                BLACK.stroke_width(1),
            ))?;
            legend_area.draw(&Text::new(cell.id.clone(), (36, y), font(12.0)))?;
            legend_area.draw(&Text::new(thousands(cell.points), (140, y), font(12.0)))?;
        }
        if groups.is_none() {
            let y = height as i32 - BOTTOM as i32;
            legend_area.draw(&Text::new("no traces given:", (12, y), font(11.0)))?;
            legend_area.draw(&Text::new(
                "cells not shaded by data",
                (12, y + 14),
                font(11.0),
            ))?;
        }
        Ok(())
    })
    .map_err(|e| ExportError::Png(e.to_string()))
}

/// `12345` → `12,345`.
fn thousands(n: u64) -> String {
    let digits = n.to_string();
    let mut out = String::new();
    for (i, ch) in digits.chars().enumerate() {
        if i > 0 && (digits.len() - i).is_multiple_of(3) {
            out.push(',');
        }
        out.push(ch);
    }
    out
}

/// Which cells of the `GRID × GRID` grid over the extent are within [`BUFFER_CELLS`] of a trace
/// point (row-major from the south-west corner).
fn near_data(
    groups: &[Vec<LatLon>],
    proj: &LocalProjection,
    (xw, ys): (f64, f64),
    (w_m, h_m): (f64, f64),
) -> Vec<bool> {
    let mut occupied = vec![false; GRID * GRID];
    for p in groups.iter().flatten() {
        let (x, y) = proj.to_xy(p.lat, p.lon);
        let gx = ((x - xw) / w_m * GRID as f64).floor();
        let gy = ((y - ys) / h_m * GRID as f64).floor();
        if (0.0..GRID as f64).contains(&gx) && (0.0..GRID as f64).contains(&gy) {
            occupied[gy as usize * GRID + gx as usize] = true;
        }
    }
    let mut near = vec![false; GRID * GRID];
    let b = BUFFER_CELLS as isize;
    for gy in 0..GRID as isize {
        for gx in 0..GRID as isize {
            if !occupied[gy as usize * GRID + gx as usize] {
                continue;
            }
            for dy in -b..=b {
                for dx in -b..=b {
                    let (x, y) = (gx + dx, gy + dy);
                    if (0..GRID as isize).contains(&x) && (0..GRID as isize).contains(&y) {
                        near[y as usize * GRID + x as usize] = true;
                    }
                }
            }
        }
    }
    near
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_are_grouped_by_thousands() {
        assert_eq!(thousands(0), "0");
        assert_eq!(thousands(999), "999");
        assert_eq!(thousands(12_345), "12,345");
        assert_eq!(thousands(1_234_567), "1,234,567");
    }

    #[test]
    fn sizes_out_of_range_are_rejected() {
        let map = RegionMap::example();
        for size in [PngOptions::MIN_SIZE - 1, PngOptions::MAX_SIZE + 1] {
            assert!(matches!(
                render_png(&map, "MIA", None, PngOptions { size_px: size }),
                Err(ExportError::Size { .. })
            ));
        }
    }

    #[test]
    fn the_buffer_is_around_the_data_only() {
        let map = RegionMap::example();
        let c = &map.cities[0];
        let proj = LocalProjection::new(c.origin);
        let e = c.extent;
        let (xw, ys) = proj.to_xy(e.south, e.west);
        let (xe, yn) = proj.to_xy(e.north, e.east);
        // One point in the south-west corner.
        let corner = proj.to_latlon(xw + 1.0, ys + 1.0);
        let near = near_data(&[vec![corner]], &proj, (xw, ys), (xe - xw, yn - ys));
        let marked = near.iter().filter(|n| **n).count();
        assert_eq!(marked, (BUFFER_CELLS + 1) * (BUFFER_CELLS + 1));
        assert!(near[0] && !near[GRID * GRID - 1]);
    }
}
