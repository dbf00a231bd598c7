//! Charts as PNG: grouped bar charts (before/after per expression, Figures 8-15),
//! small-multiple line charts (per-frame control curves, tracked vs truth), trajectories
//! colour-coded by step and heat maps (supplement Figures 1-4), drawn with `plotters` into an
//! RGB buffer with the bundled DejaVu Sans font, encoded by `image`.

use super::{Bars, Curves, Maps, Paths};
use crate::error::{Error, Result};
use plotters::prelude::*;
use plotters::style::FontTransform;

/// Viridis, by five stops.
pub(crate) fn colormap(t: f64) -> [u8; 3] {
    const S: [[f64; 3]; 5] = [
        [68.0, 1.0, 84.0],
        [59.0, 82.0, 139.0],
        [33.0, 145.0, 140.0],
        [94.0, 201.0, 98.0],
        [253.0, 231.0, 37.0],
    ];
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        0.0
    } * 4.0;
    let i = (t.floor() as usize).min(3);
    let f = t - i as f64;
    let mut c = [0u8; 3];
    for k in 0..3 {
        c[k] = (S[i][k] * (1.0 - f) + S[i + 1][k] * f).round() as u8;
    }
    c
}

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
    v.copied()
        .filter(|x| x.is_finite() && x.abs() <= AXIS_LIMIT)
        .fold(0.0, f64::max)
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
            let (lo, hi) = padded_range(panel.series.iter().flat_map(|s| s.y.iter()).copied());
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

/// Rows and columns of a grid of `n` panels: up to three side by side, four as 2×2, else
/// three per row.
pub(crate) fn grid(n: usize) -> (usize, usize) {
    let n = n.max(1);
    let cols = if n == 4 { 2 } else { n.min(3) };
    (n.div_ceil(cols), cols)
}

/// Values beyond this magnitude are left out of an axis range (drawn clipped): a range
/// spanning ±1e308 overflows to infinity, on which the chart library never finishes.
pub const AXIS_LIMIT: f64 = 1e100;

/// The range of the values within [`AXIS_LIMIT`], padded by 8% (a unit range around a single
/// value).
fn padded_range(v: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = v
        .filter(|x| x.is_finite() && x.abs() <= AXIS_LIMIT)
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
            (a.min(x), b.max(x))
        });
    if lo.is_finite() && hi > lo {
        let pad = 0.08 * (hi - lo);
        (lo - pad, hi + pad)
    } else if lo.is_finite() {
        (lo - 0.5, lo + 0.5)
    } else {
        (0.0, 1.0)
    }
}

/// The finite range of the values, unpadded ((0, 1) when there is none; a unit range
/// around a single value).
fn color_range(v: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = v
        .filter(|x| x.is_finite() && x.abs() <= AXIS_LIMIT)
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
            (a.min(x), b.max(x))
        });
    if !lo.is_finite() {
        (0.0, 1.0)
    } else if hi > lo {
        (lo, hi)
    } else {
        (lo - 0.5, lo + 0.5)
    }
}

fn rgb(c: [u8; 3]) -> RGBColor {
    RGBColor(c[0], c[1], c[2])
}

/// A vertical colour bar from `lo` (bottom) to `hi` (top) in the strip `area`, labelled with
/// both ends (as powers of ten when `log`) and `label`.
fn colorbar<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    (lo, hi): (f64, f64),
    label: &str,
    log: bool,
    e: &impl Fn(DrawingAreaErrorKind<DB::ErrorType>) -> Error,
) -> Result<()> {
    let (w, h) = area.dim_in_pixel();
    let (top, bottom) = (40i32, h as i32 - 40);
    let (x0, x1) = (10i32, 30i32.min(w as i32));
    let n = 100;
    for k in 0..n {
        let y1 = bottom - (bottom - top) * k / n;
        let y0 = bottom - (bottom - top) * (k + 1) / n;
        let c = rgb(colormap((k as f64 + 0.5) / n as f64));
        area.draw(&Rectangle::new([(x0, y0), (x1, y1)], c.filled()))
            .map_err(e)?;
    }
    let fmt = |v: f64| {
        if log {
            format!("1e{v:.0}")
        } else if v.abs() >= 100.0 || v.fract() == 0.0 {
            format!("{v:.0}")
        } else {
            format!("{v:.3}")
        }
    };
    let font = ("sans-serif", 12).into_font();
    area.draw(&Text::new(fmt(hi), (x0, top - 16), font.clone()))
        .map_err(e)?;
    area.draw(&Text::new(fmt(lo), (x0, bottom + 4), font.clone()))
        .map_err(e)?;
    area.draw(&Text::new(label.to_string(), (x0, bottom + 20), font))
        .map_err(e)?;
    Ok(())
}

/// Renders trajectories colour-coded by step (small multiples, one shared colour scale) into
/// an RGB buffer.
pub fn render_paths(spec: &Paths, w: u32, h: u32) -> Result<Vec<u8>> {
    init_font()?;
    for p in &spec.panels {
        if p.y.len() != p.x.len() || p.step.len() != p.x.len() {
            return Err(Error::shape(
                format!("trajectory chart `{}`, panel `{}`", spec.title, p.title),
                format!("{} y values and steps (one per x)", p.x.len()),
                format!("{} y values, {} steps", p.y.len(), p.step.len()),
            ));
        }
    }
    let (lo, hi) = color_range(spec.panels.iter().flat_map(|p| p.step.iter().copied()));
    let frac = |t: f64| (t - lo) / (hi - lo);
    let mut buf = vec![255u8; (w * h * 3) as usize];
    let e = draw_err(&spec.title);
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(&e)?;
        let root = root.titled(&spec.title, ("sans-serif", 20)).map_err(&e)?;
        let (main, bar) = root.split_horizontally(w.saturating_sub(90));
        let (rows, cols) = grid(spec.panels.len());
        for (area, panel) in main.split_evenly((rows, cols)).iter().zip(&spec.panels) {
            let mx = || panel.marks.iter();
            let (x0, x1) = padded_range(panel.x.iter().copied().chain(mx().map(|m| m[0])));
            let (y0, y1) = padded_range(panel.y.iter().copied().chain(mx().map(|m| m[1])));
            let mut chart = ChartBuilder::on(area)
                .caption(&panel.title, ("sans-serif", 14))
                .margin(8)
                .x_label_area_size(40)
                .y_label_area_size(60)
                .build_cartesian_2d(x0..x1, y0..y1)
                .map_err(&e)?;
            chart
                .configure_mesh()
                .x_labels(5)
                .y_labels(5)
                .x_desc(&panel.x_label)
                .y_desc(&panel.y_label)
                .light_line_style(RGBColor(238, 238, 238))
                .label_style(("sans-serif", 11))
                .draw()
                .map_err(&e)?;
            let pts: Vec<(f64, f64, f64)> = (0..panel.x.len())
                .map(|i| (panel.x[i], panel.y[i], panel.step[i]))
                .filter(|(x, y, _)| x.is_finite() && y.is_finite())
                .collect();
            chart
                .draw_series(LineSeries::new(
                    pts.iter().map(|p| (p.0, p.1)),
                    RGBColor(190, 190, 190).stroke_width(1),
                ))
                .map_err(&e)?;
            chart
                .draw_series(
                    pts.iter()
                        .map(|&(x, y, t)| Circle::new((x, y), 3, rgb(colormap(frac(t))).filled())),
                )
                .map_err(&e)?;
            chart
                .draw_series(mx().map(|m| Cross::new((m[0], m[1]), 7, BLACK.stroke_width(2))))
                .map_err(&e)?;
        }
        colorbar(&bar, (lo, hi), &spec.color_label, false, &e)?;
        root.present().map_err(&e)?;
    }
    Ok(buf)
}

/// Renders heat maps side by side (row 0 at the top, one column per entry of
/// `spec.columns`) with one shared log10 colour scale into an RGB buffer.
pub fn render_maps(spec: &Maps, w: u32, h: u32) -> Result<Vec<u8>> {
    init_font()?;
    let nc = spec.columns.len();
    for p in &spec.panels {
        if let Some(r) = p.rows.iter().find(|r| r.len() != nc) {
            return Err(Error::shape(
                format!("heat map `{}`, panel `{}`", spec.title, p.title),
                format!("{nc} values per row (one per column)"),
                r.len(),
            ));
        }
    }
    let log = |v: f64| if v > 0.0 { v.log10() } else { f64::NAN };
    let (lo, hi) = color_range(
        spec.panels
            .iter()
            .flat_map(|p| p.rows.iter().flatten().map(|v| log(*v))),
    );
    let mut buf = vec![255u8; (w * h * 3) as usize];
    let e = draw_err(&spec.title);
    {
        let full = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        full.fill(&WHITE).map_err(&e)?;
        let root = full.titled(&spec.title, ("sans-serif", 20)).map_err(&e)?;
        let (main, bar) = root.split_horizontally(w.saturating_sub(90));
        let np = spec.panels.len().max(1);
        let font = ("sans-serif", 12).into_font();
        for (area, panel) in main.split_evenly((1, np)).iter().zip(&spec.panels) {
            let nr = panel.rows.len().max(1) as f64;
            let span = if panel.span > 0.0 { panel.span } else { nr };
            let mut chart = ChartBuilder::on(area)
                .caption(&panel.title, ("sans-serif", 14))
                .margin(10)
                .x_label_area_size(56)
                .y_label_area_size(70)
                .build_cartesian_2d(0f64..nc.max(1) as f64, 0f64..nr)
                .map_err(&e)?;
            chart
                .configure_mesh()
                .disable_mesh()
                .x_labels(0)
                .y_labels(6)
                .y_label_formatter(&|y| format!("{:.0}", (nr - y) / nr * span))
                .x_desc(&spec.x_label)
                .y_desc(&spec.y_label)
                .label_style(("sans-serif", 11))
                .draw()
                .map_err(&e)?;
            chart
                .draw_series(panel.rows.iter().enumerate().flat_map(|(i, row)| {
                    let y1 = nr - i as f64;
                    row.iter().enumerate().map(move |(j, v)| {
                        let l = log(*v);
                        let c = if l.is_finite() {
                            rgb(colormap((l - lo) / (hi - lo)))
                        } else {
                            RGBColor(220, 220, 220)
                        };
                        Rectangle::new([(j as f64, y1 - 1.0), (j as f64 + 1.0, y1)], c.filled())
                    })
                }))
                .map_err(&e)?;
            for (j, name) in spec.columns.iter().enumerate() {
                let (px, py) = chart.backend_coord(&(j as f64 + 0.5, 0.0));
                let dx = 3 * name.chars().count() as i32;
                full.draw(&Text::new(name.clone(), (px - dx, py + 6), font.clone()))
                    .map_err(&e)?;
            }
        }
        colorbar(&bar, (lo, hi), &spec.value_label, true, &e)?;
        full.present().map_err(&e)?;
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
