//! PNG charts drawn in-process (plotters on an RGB buffer, encoded by `image`): what the
//! sweep and `bench train` show a person. Text uses a font compiled into the binary
//! (Ubuntu Light from `epaint_default_fonts`, which the viewer ships anyway), so no system
//! font library is needed.

use std::path::Path;

use anyhow::{anyhow, Context, Result};
use plotters::prelude::*;

const WIDTH: u32 = 960;
const HEIGHT: u32 = 600;
const FONT: &str = "sans-serif";

/// A named line of (x, y) points.
pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64)>,
}

/// A labelled point of a scatter chart.
pub struct Labelled {
    pub label: String,
    pub x: f64,
    pub y: f64,
}

/// One bar of a stacked bar chart: its label and its (part, value) segments.
pub struct StackedBar {
    pub label: String,
    pub parts: Vec<(String, f64)>,
}

fn register_font() -> Result<()> {
    static ONCE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    let ok = *ONCE.get_or_init(|| {
        plotters::style::register_font(FONT, FontStyle::Normal, epaint_default_fonts::UBUNTU_LIGHT)
            .is_ok()
    });
    if ok {
        Ok(())
    } else {
        Err(anyhow!("the built-in chart font did not load"))
    }
}

/// Draws into a white RGB canvas with `draw` and writes it to `path` as a PNG.
fn draw_png(
    path: &Path,
    draw: impl FnOnce(&DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>) -> Result<()>,
) -> Result<()> {
    register_font()?;
    let mut buf = vec![255u8; (WIDTH * HEIGHT * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (WIDTH, HEIGHT)).into_drawing_area();
        draw(&root)?;
        root.present()
            .map_err(|e| anyhow!("drawing {}: {e}", path.display()))?;
    }
    let img = image::RgbImage::from_raw(WIDTH, HEIGHT, buf).context("chart buffer size")?;
    img.save(path)
        .with_context(|| format!("writing {}", path.display()))
}

/// A range around `values` with a margin, never empty.
fn padded(values: impl Iterator<Item = f64>, margin: f64) -> std::ops::Range<f64> {
    padded_sides(values, margin, margin)
}

/// A range around `values` with margins below and above (shares of their span).
fn padded_sides(values: impl Iterator<Item = f64>, below: f64, above: f64) -> std::ops::Range<f64> {
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
    if !lo.is_finite() {
        return 0.0..1.0;
    }
    let span = (hi - lo).max(1e-3 * hi.abs().max(1.0));
    (lo - span * below)..(hi + span * above)
}

fn err<E: std::fmt::Display>(what: &str) -> impl Fn(E) -> anyhow::Error + '_ {
    move |e| anyhow!("{what}: {e}")
}

/// Points labelled by name, with the ones at indices `front` joined and ringed: the Pareto
/// front of a sweep (PSNR against seconds).
pub fn front_chart(
    path: &Path,
    title: &str,
    x_desc: &str,
    y_desc: &str,
    points: &[Labelled],
    front: &[usize],
) -> Result<()> {
    let e = err("front chart");
    draw_png(path, |root| {
        root.fill(&WHITE).map_err(&e)?;
        // Room on the right for the last point's label.
        let xr = padded_sides(points.iter().map(|p| p.x), 0.08, 0.3);
        let yr = padded(points.iter().map(|p| p.y), 0.12);
        let mut chart = ChartBuilder::on(root)
            .caption(title, (FONT, 22))
            .margin(16)
            .x_label_area_size(44)
            .y_label_area_size(60)
            .build_cartesian_2d(xr, yr)
            .map_err(&e)?;
        chart
            .configure_mesh()
            .x_desc(x_desc)
            .y_desc(y_desc)
            .label_style((FONT, 15))
            .draw()
            .map_err(&e)?;
        let mut on_front: Vec<&Labelled> = front.iter().filter_map(|&i| points.get(i)).collect();
        on_front.sort_by(|a, b| a.x.total_cmp(&b.x));
        let red = RGBColor(200, 40, 40);
        chart
            .draw_series(LineSeries::new(
                on_front.iter().map(|p| (p.x, p.y)),
                red.stroke_width(2),
            ))
            .map_err(&e)?
            .label("Pareto front")
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], red.stroke_width(2)));
        chart
            .draw_series(
                on_front
                    .iter()
                    .map(|p| Circle::new((p.x, p.y), 9, red.stroke_width(2))),
            )
            .map_err(&e)?;
        let blue = RGBColor(30, 80, 180);
        chart
            .draw_series(points.iter().map(|p| {
                EmptyElement::at((p.x, p.y))
                    + Circle::new((0, 0), 5, blue.filled())
                    + Text::new(
                        p.label.clone(),
                        (8, -16),
                        (FONT, 14).into_font().color(&BLACK),
                    )
            }))
            .map_err(&e)?;
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font((FONT, 15))
            .draw()
            .map_err(&e)?;
        Ok(())
    })
}

/// One line per series (with markers), and a legend.
pub fn line_chart(
    path: &Path,
    title: &str,
    x_desc: &str,
    y_desc: &str,
    series: &[Series],
) -> Result<()> {
    let e = err("line chart");
    draw_png(path, |root| {
        root.fill(&WHITE).map_err(&e)?;
        let xr = padded(
            series.iter().flat_map(|s| s.points.iter().map(|p| p.0)),
            0.03,
        );
        let yr = padded(
            series.iter().flat_map(|s| s.points.iter().map(|p| p.1)),
            0.06,
        );
        let mut chart = ChartBuilder::on(root)
            .caption(title, (FONT, 22))
            .margin(16)
            .x_label_area_size(44)
            .y_label_area_size(60)
            .build_cartesian_2d(xr, yr)
            .map_err(&e)?;
        chart
            .configure_mesh()
            .x_desc(x_desc)
            .y_desc(y_desc)
            .label_style((FONT, 15))
            .draw()
            .map_err(&e)?;
        for (i, s) in series.iter().enumerate() {
            let color = Palette99::pick(i).to_rgba();
            chart
                .draw_series(
                    LineSeries::new(s.points.iter().copied(), color.stroke_width(2)).point_size(3),
                )
                .map_err(&e)?
                .label(s.name.clone())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
                });
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font((FONT, 14))
            .draw()
            .map_err(&e)?;
        Ok(())
    })
}

/// Horizontal bars, each stacked from its parts (one colour per part name, in a legend).
pub fn stacked_bars(path: &Path, title: &str, x_desc: &str, bars: &[StackedBar]) -> Result<()> {
    let e = err("bar chart");
    let mut names: Vec<&str> = Vec::new();
    for b in bars {
        for (p, _) in &b.parts {
            if !names.contains(&p.as_str()) {
                names.push(p);
            }
        }
    }
    let longest = bars
        .iter()
        .map(|b| b.parts.iter().map(|p| p.1.max(0.0)).sum::<f64>())
        .fold(0.0, f64::max)
        .max(1e-9);
    draw_png(path, |root| {
        root.fill(&WHITE).map_err(&e)?;
        let n = bars.len().max(1) as f64;
        let label_width = bars
            .iter()
            .map(|b| b.label.chars().count())
            .max()
            .unwrap_or(8)
            .clamp(8, 40) as u32
            * 8
            + 10;
        let mut chart = ChartBuilder::on(root)
            .caption(title, (FONT, 22))
            .margin(16)
            .x_label_area_size(44)
            .y_label_area_size(label_width)
            .build_cartesian_2d(0.0..longest * 1.45, -0.5..n - 0.5)
            .map_err(&e)?;
        let label_of = |y: &f64| {
            let i = y.round();
            if (y - i).abs() < 1e-6 && i >= 0.0 {
                bars.get(i as usize)
                    .map(|b| b.label.clone())
                    .unwrap_or_default()
            } else {
                String::new()
            }
        };
        chart
            .configure_mesh()
            .x_desc(x_desc)
            .y_labels(bars.len().max(1))
            .y_label_formatter(&label_of)
            .disable_y_mesh()
            .label_style((FONT, 14))
            .draw()
            .map_err(&e)?;
        for (k, name) in names.iter().enumerate() {
            let color = Palette99::pick(k).to_rgba();
            let mut rects = Vec::new();
            for (i, b) in bars.iter().enumerate() {
                let start: f64 = b
                    .parts
                    .iter()
                    .take_while(|p| p.0 != *name)
                    .map(|p| p.1.max(0.0))
                    .sum();
                if let Some((_, v)) = b.parts.iter().find(|p| p.0 == *name) {
                    let y = i as f64;
                    rects.push(Rectangle::new(
                        [(start, y - 0.35), (start + v.max(0.0), y + 0.35)],
                        color.filled(),
                    ));
                }
            }
            chart
                .draw_series(rects)
                .map_err(&e)?
                .label(name.to_string())
                .legend(move |(x, y)| {
                    Rectangle::new([(x, y - 5), (x + 12, y + 5)], color.filled())
                });
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.9))
            .border_style(BLACK)
            .label_font((FONT, 13))
            .draw()
            .map_err(&e)?;
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn charts_decode_as_pngs_of_the_drawn_size_with_ink_on_them() {
        let dir = std::env::temp_dir().join(format!("ndvg-plots-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let pts = vec![
            Labelled {
                label: "a".into(),
                x: 10.0,
                y: 20.0,
            },
            Labelled {
                label: "b".into(),
                x: 20.0,
                y: 25.0,
            },
        ];
        front_chart(&dir.join("front.png"), "front", "s", "dB", &pts, &[0, 1]).unwrap();
        line_chart(
            &dir.join("lines.png"),
            "lines",
            "s",
            "dB",
            &[Series {
                name: "a".into(),
                points: vec![(0.0, 1.0), (1.0, 2.0)],
            }],
        )
        .unwrap();
        let bars = vec![StackedBar {
            label: "run".into(),
            parts: vec![("x".into(), 1.0), ("y".into(), 2.0)],
        }];
        stacked_bars(&dir.join("bars.png"), "bars", "ms", &bars).unwrap();
        for f in ["front.png", "lines.png", "bars.png"] {
            let img = image::open(dir.join(f)).unwrap().to_rgb8();
            assert_eq!(img.dimensions(), (WIDTH, HEIGHT));
            let dark = img
                .pixels()
                .filter(|p| p.0.iter().all(|&c| c < 100))
                .count();
            assert!(
                dark > 500,
                "{f}: only {dark} dark pixels (no axes or text drawn?)"
            );
        }
        std::fs::remove_dir_all(&dir).ok();
    }
}
