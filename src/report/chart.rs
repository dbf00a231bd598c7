//! Charts as PNG: grouped bar charts (before/after per expression, Figures 8-15) and
//! small-multiple line charts (per-frame control curves, tracked vs truth), drawn with
//! `plotters` into an RGB buffer with the bundled DejaVu Sans font, encoded by `image`.

use super::{Bars, Curves};
use crate::error::{Error, Result};
use plotters::prelude::*;
use plotters::style::FontTransform;

/// The bundled font (DejaVu Sans, free license in assets/fonts/DejaVuSans-LICENSE.txt), so
/// charts have text on machines without any system font.
static FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");

/// Registers the bundled font once per process.
pub(crate) fn init_font() -> Result<()> {
    static DONE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    let ok = *DONE.get_or_init(|| {
        plotters::style::register_font("sans-serif", FontStyle::Normal, FONT).is_ok()
    });
    if ok {
        Ok(())
    } else {
        Err(Error::invalid("the bundled chart font could not be loaded"))
    }
}

/// A colour-blind-safe palette (Okabe-Ito), cycled.
pub(crate) fn palette(k: usize) -> RGBColor {
    const P: [(u8, u8, u8); 8] = [
        (0, 114, 178),
        (230, 159, 0),
        (0, 158, 115),
        (204, 121, 167),
        (86, 180, 233),
        (213, 94, 0),
        (240, 228, 66),
        (0, 0, 0),
    ];
    let (r, g, b) = P[k % P.len()];
    RGBColor(r, g, b)
}

fn draw_err<E: std::fmt::Display>(what: &str) -> impl Fn(E) -> Error + '_ {
    move |e| Error::invalid(format!("drawing the chart `{what}`: {e}"))
}

/// Finite maximum of the values (0 when there is none).
fn finite_max<'a>(v: impl Iterator<Item = &'a f64>) -> f64 {
    v.copied().filter(|x| x.is_finite()).fold(0.0, f64::max)
}

/// Renders a grouped bar chart into an RGB buffer of `w`×`h` pixels.
pub fn render_bars(spec: &Bars, w: u32, h: u32) -> Result<Vec<u8>> {
    init_font()?;
    let n = spec.categories.len();
    for s in &spec.series {
        if s.values.len() != n {
            return Err(Error::shape(
                format!("bar chart `{}`, series `{}`", spec.title, s.name),
                format!("{n} values (one per category)"),
                s.values.len(),
            ));
        }
    }
    let ymax = finite_max(spec.series.iter().flat_map(|s| &s.values));
    let ymax = if ymax > 0.0 { ymax * 1.12 } else { 1.0 };
    let longest = spec.categories.iter().map(|c| c.len()).max().unwrap_or(0);
    let label_area = (longest as u32 * 7 + 14).clamp(30, 170);
    let mut buf = vec![255u8; (w * h * 3) as usize];
    let e = draw_err(&spec.title);
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(&e)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(&spec.title, ("sans-serif", 20))
            .margin(12)
            .x_label_area_size(label_area)
            .y_label_area_size(70)
            .build_cartesian_2d(0f64..n.max(1) as f64, 0f64..ymax)
            .map_err(&e)?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(0)
            .y_desc(&spec.y_label)
            .light_line_style(RGBColor(238, 238, 238))
            .label_style(("sans-serif", 13))
            .draw()
            .map_err(&e)?;
        let ns = spec.series.len().max(1) as f64;
        for (k, s) in spec.series.iter().enumerate() {
            let color = palette(k);
            let width = 0.8 / ns;
            chart
                .draw_series(s.values.iter().enumerate().map(|(i, v)| {
                    let x0 = i as f64 + 0.1 + k as f64 * width;
                    let v = if v.is_finite() { v.min(ymax) } else { 0.0 };
                    Rectangle::new([(x0, 0.0), (x0 + width, v)], color.filled())
                }))
                .map_err(&e)?
                .label(&s.name)
                .legend(move |(x, y)| {
                    Rectangle::new([(x, y - 5), (x + 12, y + 5)], color.filled())
                });
        }
        if !spec.series.is_empty() {
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperRight)
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .label_font(("sans-serif", 13))
                .draw()
                .map_err(&e)?;
        }
        let font = ("sans-serif", 12)
            .into_font()
            .transform(FontTransform::Rotate90);
        for (i, name) in spec.categories.iter().enumerate() {
            let (px, py) = chart.backend_coord(&(i as f64 + 0.5, 0.0));
            root.draw(&Text::new(name.clone(), (px + 6, py + 6), font.clone()))
                .map_err(&e)?;
        }
        root.present().map_err(&e)?;
    }
    Ok(buf)
}

/// Renders small multiples of line charts (a grid of panels) into an RGB buffer.
pub fn render_curves(spec: &Curves, w: u32, h: u32) -> Result<Vec<u8>> {
    init_font()?;
    let np = spec.panels.len().max(1);
    let cols = if np <= 2 { np } else { 3.min(np) };
    let rows = np.div_ceil(cols);
    let mut buf = vec![255u8; (w * h * 3) as usize];
    let e = draw_err(&spec.title);
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(&e)?;
        let root = root.titled(&spec.title, ("sans-serif", 20)).map_err(&e)?;
        let areas = root.split_evenly((rows, cols));
        for (pi, (area, panel)) in areas.iter().zip(&spec.panels).enumerate() {
            let len = panel.series.iter().map(|s| s.y.len()).max().unwrap_or(0);
            let vals = || {
                panel
                    .series
                    .iter()
                    .flat_map(|s| s.y.iter())
                    .copied()
                    .filter(|x| x.is_finite())
            };
            let lo = vals().fold(f64::INFINITY, f64::min);
            let hi = vals().fold(f64::NEG_INFINITY, f64::max);
            let (lo, hi) = if lo.is_finite() && hi > lo {
                let pad = 0.08 * (hi - lo);
                (lo - pad, hi + pad)
            } else if lo.is_finite() {
                (lo - 0.5, lo + 0.5)
            } else {
                (0.0, 1.0)
            };
            let mut chart = ChartBuilder::on(area)
                .caption(&panel.title, ("sans-serif", 14))
                .margin(6)
                .x_label_area_size(28)
                .y_label_area_size(44)
                .build_cartesian_2d(0f64..(len.max(2) - 1) as f64, lo..hi)
                .map_err(&e)?;
            chart
                .configure_mesh()
                .x_labels(5)
                .y_labels(5)
                .x_label_formatter(&|x| format!("{x:.0}"))
                .light_line_style(RGBColor(238, 238, 238))
                .x_desc(if pi + cols >= np {
                    spec.x_label.as_str()
                } else {
                    ""
                })
                .label_style(("sans-serif", 11))
                .draw()
                .map_err(&e)?;
            for s in &panel.series {
                let color = palette(s.color);
                let pts: Vec<(f64, f64)> =
                    s.y.iter()
                        .enumerate()
                        .filter(|(_, y)| y.is_finite())
                        .map(|(i, y)| (i as f64, *y))
                        .collect();
                let style = color.stroke_width(2);
                let drawn = if s.dashed {
                    chart.draw_series(DashedLineSeries::new(pts, 6, 4, style))
                } else {
                    chart.draw_series(LineSeries::new(pts, style))
                }
                .map_err(&e)?;
                if pi == 0 {
                    let dashed = s.dashed;
                    drawn.label(&s.name).legend(move |(x, y)| {
                        if dashed {
                            PathElement::new(vec![(x, y), (x + 6, y)], color.stroke_width(2))
                        } else {
                            PathElement::new(vec![(x, y), (x + 16, y)], color.stroke_width(2))
                        }
                    });
                }
            }
            if pi == 0 && !panel.series.is_empty() {
                chart
                    .configure_series_labels()
                    .position(SeriesLabelPosition::UpperRight)
                    .background_style(WHITE.mix(0.85))
                    .border_style(BLACK)
                    .label_font(("sans-serif", 11))
                    .draw()
                    .map_err(&e)?;
            }
        }
        root.present().map_err(&e)?;
    }
    Ok(buf)
}

/// Encodes an RGB buffer as PNG bytes.
pub fn encode_png(buf: &[u8], w: u32, h: u32) -> Result<Vec<u8>> {
    use image::ImageEncoder;
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new(&mut out)
        .write_image(buf, w, h, image::ExtendedColorType::Rgb8)
        .map_err(|e| Error::invalid(format!("PNG encoding: {e}")))?;
    Ok(out)
}
