//! The run's figures: `histogram.png` (each city's score histogram against its threshold),
//! `kept_by_city.png` (the fraction of each city's labels kept) and `risk_coverage.png` (the ADE of
//! the kept labels against the fraction kept, when labelled frames are scored: `--calibrate` or
//! `anyd pseudolabel eval`). Drawn with [`anyd_plot`], in matplotlib's look.

use anyd_plot::plotters::prelude::*;
use anyd_plot::{font, short_number, TAB10};

use super::WriteError;
use crate::metrics::RiskRow;

/// The most panels or bars drawn: the picture's size is bounded whatever the number of distinct
/// cities a manifest names (10⁵ cities would have asked for a 20 GB picture). Past it, the last
/// panel or bar pools all the remaining cities.
pub(crate) const MAX_HISTOGRAM_PANELS: usize = 32;

/// One city's labels, as the figures show them.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct CityScores {
    pub city: String,
    /// Every label's score (the ensemble variance averaged over the waypoints, m²).
    pub scores: Vec<f32>,
    pub kept: usize,
    pub rejected: usize,
    /// The threshold the city's labels were held to, if one was (a per-city fraction has its own).
    pub threshold: Option<f32>,
}

const WIDTH: u32 = 900;
const TITLE_PX: u32 = 44;
const PANEL_PX: u32 = 190;
const BINS: usize = 48;

fn figure_error(e: anyd_plot::PlotError) -> WriteError {
    WriteError::Invalid(e.to_string())
}

/// At most [`MAX_HISTOGRAM_PANELS`] cities: the rest pooled into one, named for how many they are.
fn bounded(cities: &[CityScores]) -> Vec<CityScores> {
    if cities.len() <= MAX_HISTOGRAM_PANELS {
        return cities.to_vec();
    }
    let (shown, rest) = cities.split_at(MAX_HISTOGRAM_PANELS - 1);
    let mut out = shown.to_vec();
    let thresholds: Vec<Option<f32>> = rest.iter().map(|c| c.threshold).collect();
    out.push(CityScores {
        city: format!("{} other cities", rest.len()),
        scores: rest.iter().flat_map(|c| c.scores.iter().copied()).collect(),
        kept: rest.iter().map(|c| c.kept).sum(),
        rejected: rest.iter().map(|c| c.rejected).sum(),
        // One line only when they share it.
        threshold: thresholds
            .first()
            .copied()
            .flatten()
            .filter(|t| thresholds.iter().all(|u| *u == Some(*t))),
    });
    out
}

/// `histogram.png`: one panel per city, top to bottom in the order given, sharing a log-scaled
/// score axis; each with its kept and rejected counts and its threshold as a dashed red line.
pub(crate) fn histogram_png(cities: &[CityScores]) -> Result<Vec<u8>, WriteError> {
    let cities = bounded(cities);
    let positive = || {
        cities
            .iter()
            .flat_map(|c| c.scores.iter().copied())
            .chain(cities.iter().filter_map(|c| c.threshold))
            .filter(|s| s.is_finite() && *s > 0.0)
    };
    let lo = positive().fold(f32::MAX, f32::min) as f64;
    let hi = positive().fold(f32::MIN, f32::max) as f64;
    let (lo, hi) = if lo <= hi {
        (lo / 1.5, (hi * 1.5).max(lo * 10.0))
    } else {
        (1e-4, 1.0)
    };
    let kept: usize = cities.iter().map(|c| c.kept).sum();
    let rejected: usize = cities.iter().map(|c| c.rejected).sum();
    let height = TITLE_PX + PANEL_PX * cities.len().max(1) as u32;
    anyd_plot::png(WIDTH, height, |root| {
        let (title, body) = root.split_vertically(TITLE_PX);
        title.draw(&Text::new(
            format!(
                "Pseudo-label scores by city: {kept} kept, {rejected} rejected of {}",
                kept + rejected
            ),
            (60, 14),
            font(20.0),
        ))?;
        if cities.is_empty() {
            body.draw(&Text::new("no labels", (60, 40), font(16.0)))?;
            return Ok(());
        }
        let panels = body.split_evenly((cities.len(), 1));
        let edges: Vec<f64> = (0..=BINS)
            .map(|i| lo * (hi / lo).powf(i as f64 / BINS as f64))
            .collect();
        // The threshold's legend on the first panel, and again only where it changes.
        let mut legend_for = None;
        for (row, (city, area)) in cities.iter().zip(&panels).enumerate() {
            let mut counts = [0u32; BINS];
            for &s in city.scores.iter().filter(|s| s.is_finite()) {
                let at = ((s.max(lo as f32) as f64 / lo).ln() / (hi / lo).ln() * BINS as f64)
                    .floor()
                    .clamp(0.0, (BINS - 1) as f64) as usize;
                counts[at] += 1;
            }
            let top = counts.iter().copied().max().unwrap_or(0).max(1);
            let last = row + 1 == cities.len();
            let mut chart = ChartBuilder::on(area)
                .caption(
                    format!(
                        "{}: {} kept, {} rejected",
                        city.city, city.kept, city.rejected
                    ),
                    font(15.0),
                )
                .margin_left(10)
                .margin_right(20)
                .x_label_area_size(if last { 48 } else { 28 })
                .y_label_area_size(60)
                .build_cartesian_2d((lo..hi).log_scale(), 0u32..top + top / 8 + 1)?;
            chart
                .configure_mesh()
                .disable_x_mesh()
                .disable_y_mesh()
                .x_labels(8)
                .y_labels(4)
                .x_label_formatter(&|v| short_number(*v))
                .x_label_style(font(12.0))
                .y_label_style(font(12.0))
                .y_desc("labels")
                .x_desc(if last {
                    "score: ensemble variance, mean over the waypoints (m², log scale)"
                } else {
                    ""
                })
                .axis_desc_style(font(13.0))
                .draw()?;
            let colour = TAB10[0];
            chart.draw_series(counts.iter().enumerate().filter(|(_, n)| **n > 0).map(
                |(i, &n)| Rectangle::new([(edges[i], 0), (edges[i + 1], n)], colour.filled()),
            ))?;
            if let Some(t) = city.threshold.filter(|t| t.is_finite() && *t > 0.0) {
                let t = t as f64;
                let red = TAB10[3];
                chart
                    .draw_series(DashedLineSeries::new(
                        [(t, 0), (t, top + top / 8 + 1)],
                        6,
                        4,
                        red.stroke_width(2),
                    ))?
                    .label(format!("threshold {} m²", short_number(t)))
                    .legend(move |(x, y)| {
                        PathElement::new([(x, y), (x + 18, y)], red.stroke_width(2))
                    });
                if legend_for != Some(t) {
                    legend_for = Some(t);
                    chart
                        .configure_series_labels()
                        .position(SeriesLabelPosition::UpperRight)
                        .label_font(font(13.0))
                        .background_style(WHITE.mix(0.9))
                        .border_style(BLACK.mix(0.5))
                        .draw()?;
                }
            }
        }
        Ok(())
    })
    .map_err(figure_error)
}

/// `kept_by_city.png`: the fraction of each city's labels kept, one bar per city with its counts.
pub(crate) fn kept_by_city_png(cities: &[CityScores]) -> Result<Vec<u8>, WriteError> {
    let cities = bounded(cities);
    let n = cities.len().max(1);
    let width = (140 + 70 * n as u32).clamp(480, anyd_plot::MAX_SIDE);
    anyd_plot::png(width, 420, |root| {
        let mut chart = ChartBuilder::on(&root)
            .caption("Labels kept per city", font(20.0))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            // `a..b` segmented has a segment for each of a..=b: one per city.
            .build_cartesian_2d((0..n.max(2) - 1).into_segmented(), 0f64..1.12)?;
        let names: Vec<String> = cities.iter().map(|c| c.city.clone()).collect();
        chart
            .configure_mesh()
            .disable_x_mesh()
            .light_line_style(WHITE)
            .bold_line_style(BLACK.mix(0.1))
            .y_desc("fraction of the city's labels kept")
            .x_desc("city")
            .axis_desc_style(font(13.0))
            .x_labels(n)
            .x_label_formatter(&|v| match v {
                SegmentValue::CenterOf(i) => names.get(*i).cloned().unwrap_or_default(),
                _ => String::new(),
            })
            .y_label_formatter(&|v| format!("{:.0}%", v * 100.0))
            .x_label_style(font(12.0))
            .y_label_style(font(12.0))
            .draw()?;
        let fraction = |c: &CityScores| c.kept as f64 / (c.kept + c.rejected).max(1) as f64;
        chart.draw_series(cities.iter().enumerate().map(|(i, c)| {
            let mut bar = Rectangle::new(
                [
                    (SegmentValue::Exact(i), 0.0),
                    (SegmentValue::Exact(i + 1), fraction(c)),
                ],
                TAB10[0].filled(),
            );
            bar.set_margin(0, 0, 8, 8);
            bar
        }))?;
        chart.draw_series(cities.iter().enumerate().map(|(i, c)| {
            Text::new(
                format!("{}/{}", c.kept, c.kept + c.rejected),
                (SegmentValue::CenterOf(i), fraction(c) + 0.05),
                font(11.0).pos(anyd_plot::plotters::style::text_anchor::Pos::new(
                    anyd_plot::plotters::style::text_anchor::HPos::Center,
                    anyd_plot::plotters::style::text_anchor::VPos::Center,
                )),
            )
        }))?;
        Ok(())
    })
    .map_err(figure_error)
}

/// `risk_coverage.png`: the ADE of the labels kept at each threshold against the fraction kept,
/// with the threshold in use marked (`chosen`), and the target ADE of a calibration, if any.
pub(crate) fn risk_coverage_png(
    rows: &[RiskRow],
    chosen: Option<&RiskRow>,
    target_ade: Option<f64>,
    title: &str,
) -> Result<Vec<u8>, WriteError> {
    let mut points: Vec<(f64, f64)> = rows
        .iter()
        .filter(|r| r.coverage.is_finite() && r.ade.is_finite())
        .map(|r| (r.coverage, r.ade))
        .collect();
    points.sort_by(|a, b| a.0.total_cmp(&b.0));
    let top = points
        .iter()
        .map(|p| p.1)
        .chain(target_ade)
        .fold(0.0f64, f64::max)
        .max(1e-3)
        * 1.15;
    anyd_plot::png(720, 480, |root| {
        let mut chart = ChartBuilder::on(&root)
            .caption(title, font(20.0))
            .margin(14)
            .x_label_area_size(44)
            .y_label_area_size(64)
            .build_cartesian_2d(0f64..1.0, 0f64..top)?;
        chart
            .configure_mesh()
            .light_line_style(WHITE)
            .bold_line_style(BLACK.mix(0.1))
            .x_desc("coverage: fraction of labels kept")
            .y_desc("ADE of the kept labels (m)")
            .axis_desc_style(font(13.0))
            .x_label_formatter(&|v| format!("{:.0}%", v * 100.0))
            .y_label_formatter(&|v| short_number(*v))
            .x_label_style(font(12.0))
            .y_label_style(font(12.0))
            .draw()?;
        let blue = TAB10[0];
        chart
            .draw_series(LineSeries::new(
                points.iter().copied(),
                blue.stroke_width(2),
            ))?
            .label("kept labels")
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 18, y)], blue.stroke_width(2)));
        chart.draw_series(points.iter().map(|&p| Circle::new(p, 3, blue.filled())))?;
        if let Some(t) = target_ade {
            let grey = TAB10[7];
            chart
                .draw_series(DashedLineSeries::new(
                    [(0.0, t), (1.0, t)],
                    6,
                    4,
                    grey.stroke_width(1),
                ))?
                .label(format!("target ADE {} m", short_number(t)))
                .legend(move |(x, y)| {
                    PathElement::new([(x, y), (x + 18, y)], grey.stroke_width(1))
                });
        }
        if let Some(c) = chosen.filter(|c| c.coverage.is_finite() && c.ade.is_finite()) {
            let red = TAB10[3];
            chart
                .draw_series([Circle::new((c.coverage, c.ade), 7, red.stroke_width(3))])?
                .label(format!(
                    "{}: {:.0}% kept, ADE {} m",
                    if c.threshold.is_finite() {
                        format!("threshold {} m²", short_number(c.threshold as f64))
                    } else {
                        "the run's filter".to_string()
                    },
                    c.coverage * 100.0,
                    short_number(c.ade)
                ))
                .legend(move |(x, y)| Circle::new((x + 9, y), 5, red.stroke_width(2)));
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .label_font(font(13.0))
            .background_style(WHITE.mix(0.9))
            .border_style(BLACK.mix(0.5))
            .draw()?;
        Ok(())
    })
    .map_err(figure_error)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn city(name: &str, n: usize, threshold: Option<f32>) -> CityScores {
        let scores: Vec<f32> = (0..n).map(|i| 0.01 * 1.05f32.powi(i as i32 % 90)).collect();
        let kept = scores
            .iter()
            .filter(|s| threshold.is_none_or(|t| **s <= t))
            .count();
        CityScores {
            city: name.into(),
            kept,
            rejected: n - kept,
            scores,
            threshold,
        }
    }

    fn decoded(png: &[u8]) -> image::RgbImage {
        image::load_from_memory(png).unwrap().to_rgb8()
    }

    /// Pixels of about `colour` in a rectangle.
    fn count(
        img: &image::RgbImage,
        (x0, y0, x1, y1): (u32, u32, u32, u32),
        colour: [u8; 3],
    ) -> usize {
        (y0..y1.min(img.height()))
            .flat_map(|y| (x0..x1.min(img.width())).map(move |x| (x, y)))
            .filter(|&(x, y)| {
                let p = img.get_pixel(x, y).0;
                p.iter().zip(colour).all(|(a, b)| a.abs_diff(b) < 40)
            })
            .count()
    }

    #[test]
    fn the_histogram_has_a_panel_per_city_with_axes_bars_and_the_threshold() {
        let cities = [city("MIA", 400, Some(0.1)), city("PIT", 300, Some(0.1))];
        let img = decoded(&histogram_png(&cities).unwrap());
        assert_eq!(
            (img.width(), img.height()),
            (WIDTH, TITLE_PX + 2 * PANEL_PX)
        );
        let black = [0, 0, 0];
        // The title's text, each panel's caption and axis text.
        assert!(
            count(&img, (0, 0, WIDTH, TITLE_PX), black) > 200,
            "no title"
        );
        for p in 0..2 {
            let top = TITLE_PX + p * PANEL_PX;
            assert!(
                count(&img, (0, top, WIDTH, top + 24), black) > 100,
                "no caption on panel {p}"
            );
            assert!(
                count(&img, (0, top, 70, top + PANEL_PX), black) > 100,
                "no y axis text on panel {p}"
            );
            assert!(
                count(&img, (70, top, WIDTH, top + PANEL_PX), [31, 119, 180]) > 500,
                "no bars on panel {p}"
            );
            assert!(
                count(&img, (70, top, WIDTH, top + PANEL_PX), [214, 39, 40]) > 100,
                "no threshold on panel {p}"
            );
        }
        // The x description under the last panel only.
        let bottom = TITLE_PX + 2 * PANEL_PX;
        assert!(
            count(&img, (200, bottom - 20, 700, bottom), black) > 100,
            "no x axis description"
        );
    }

    #[test]
    fn many_cities_are_pooled_into_a_bounded_picture() {
        let cities: Vec<CityScores> = (0..100_000)
            .map(|i| city(&format!("C{i}"), 2, Some(0.3)))
            .collect();
        let img = decoded(&histogram_png(&cities).unwrap());
        assert_eq!(
            img.height(),
            TITLE_PX + PANEL_PX * MAX_HISTOGRAM_PANELS as u32
        );
        let bars = decoded(&kept_by_city_png(&cities).unwrap());
        assert!(bars.width() <= 140 + 70 * MAX_HISTOGRAM_PANELS as u32);
        assert_eq!(bounded(&cities).last().unwrap().city, "99969 other cities");
        let none = decoded(&histogram_png(&[]).unwrap());
        assert_eq!(none.height(), TITLE_PX + PANEL_PX);
    }

    #[test]
    fn kept_bars_and_the_risk_coverage_curve_are_drawn() {
        let bars = decoded(
            &kept_by_city_png(&[city("MIA", 100, Some(0.02)), city("PIT", 100, None)]).unwrap(),
        );
        assert!(count(&bars, (0, 0, bars.width(), bars.height()), [31, 119, 180]) > 2000);
        let rows: Vec<RiskRow> = (1..=10)
            .map(|i| RiskRow {
                threshold: i as f32 * 0.1,
                coverage: i as f64 / 10.0,
                kept: i * 10,
                ade: 0.1 + 0.05 * i as f64,
                fde: 0.3,
            })
            .collect();
        let img =
            decoded(&risk_coverage_png(&rows, Some(&rows[4]), Some(0.4), "Risk–coverage").unwrap());
        assert_eq!((img.width(), img.height()), (720, 480));
        assert!(
            count(&img, (64, 0, 720, 436), [214, 39, 40]) > 50,
            "the chosen threshold is not marked"
        );
        assert!(
            count(&img, (64, 0, 720, 436), [31, 119, 180]) > 300,
            "no curve"
        );
        assert!(
            count(&img, (0, 436, 720, 480), [0, 0, 0]) > 100,
            "no x axis text"
        );
    }
}
