//! A small software rasteriser for geometry-error heat maps: the mesh seen from the front
//! (orthographic, +y up, camera on +z), z-buffered, Lambert-shaded, coloured per pixel by the
//! barycentric interpolation of a per-vertex value. Several panels share one colour scale.

use super::chart::{colormap, encode_png, palette};
use crate::error::{Error, Result};
use plotters::prelude::*;

/// One panel of a heat-map figure: the mesh positions (3·N) and one value per vertex.
pub struct HeatPanel<'a> {
    /// Caption under the panel.
    pub name: &'a str,
    /// Vertex positions, xyz interleaved.
    pub points: &'a [f64],
    /// One value per vertex (e.g. mean error over the frames).
    pub values: &'a [f64],
}

/// Rasterises one panel into `buf` (RGB, row stride `stride` pixels) at (`ox`, `oy`), size `s`.
fn raster_panel(
    buf: &mut [u8],
    stride: usize,
    (ox, oy, s): (usize, usize, usize),
    tris: &[[u32; 3]],
    p: &HeatPanel,
    vmax: f64,
) {
    let n = p.values.len();
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for v in p.points.chunks_exact(3) {
        for k in 0..3 {
            if v[k].is_finite() {
                lo[k] = lo[k].min(v[k]);
                hi[k] = hi[k].max(v[k]);
            }
        }
    }
    if !(hi[0] > lo[0] && hi[1] > lo[1]) {
        return;
    }
    let scale = 0.94 * s as f64 / (hi[0] - lo[0]).max(hi[1] - lo[1]);
    let (cx, cy) = (0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]));
    let proj = |i: usize| -> [f64; 3] {
        let v = &p.points[3 * i..3 * i + 3];
        [
            0.5 * s as f64 + (v[0] - cx) * scale,
            0.5 * s as f64 - (v[1] - cy) * scale,
            v[2],
        ]
    };
    let light = {
        let l = [0.3f64, 0.4, 1.0];
        let nl = (l[0] * l[0] + l[1] * l[1] + l[2] * l[2]).sqrt();
        [l[0] / nl, l[1] / nl, l[2] / nl]
    };
    let mut zbuf = vec![f64::NEG_INFINITY; s * s];
    for t in tris {
        let idx = [t[0] as usize, t[1] as usize, t[2] as usize];
        if idx.iter().any(|&i| i >= n || 3 * i + 2 >= p.points.len()) {
            continue;
        }
        let q = idx.map(proj);
        if q.iter().flatten().any(|x| !x.is_finite()) {
            continue;
        }
        // Shading from the 3D normal.
        let w = idx.map(|i| &p.points[3 * i..3 * i + 3]);
        let (e1, e2) = (
            [w[1][0] - w[0][0], w[1][1] - w[0][1], w[1][2] - w[0][2]],
            [w[2][0] - w[0][0], w[2][1] - w[0][1], w[2][2] - w[0][2]],
        );
        let nrm = [
            e1[1] * e2[2] - e1[2] * e2[1],
            e1[2] * e2[0] - e1[0] * e2[2],
            e1[0] * e2[1] - e1[1] * e2[0],
        ];
        let len = (nrm[0] * nrm[0] + nrm[1] * nrm[1] + nrm[2] * nrm[2]).sqrt();
        if len == 0.0 {
            continue;
        }
        let shade =
            0.3 + 0.7 * ((nrm[0] * light[0] + nrm[1] * light[1] + nrm[2] * light[2]) / len).abs();
        let area =
            (q[1][0] - q[0][0]) * (q[2][1] - q[0][1]) - (q[2][0] - q[0][0]) * (q[1][1] - q[0][1]);
        if area.abs() < 1e-12 {
            continue;
        }
        let xmin = q
            .iter()
            .map(|v| v[0])
            .fold(f64::INFINITY, f64::min)
            .floor()
            .max(0.0) as usize;
        let ymin = q
            .iter()
            .map(|v| v[1])
            .fold(f64::INFINITY, f64::min)
            .floor()
            .max(0.0) as usize;
        let xmax = (q
            .iter()
            .map(|v| v[0])
            .fold(f64::NEG_INFINITY, f64::max)
            .ceil() as usize)
            .min(s - 1);
        let ymax = (q
            .iter()
            .map(|v| v[1])
            .fold(f64::NEG_INFINITY, f64::max)
            .ceil() as usize)
            .min(s - 1);
        let vals = idx.map(|i| p.values[i]);
        for y in ymin..=ymax {
            for x in xmin..=xmax {
                let (px, py) = (x as f64 + 0.5, y as f64 + 0.5);
                let b0 = ((q[1][0] - px) * (q[2][1] - py) - (q[2][0] - px) * (q[1][1] - py)) / area;
                let b1 = ((q[2][0] - px) * (q[0][1] - py) - (q[0][0] - px) * (q[2][1] - py)) / area;
                let b2 = 1.0 - b0 - b1;
                if b0 < 0.0 || b1 < 0.0 || b2 < 0.0 {
                    continue;
                }
                let z = b0 * q[0][2] + b1 * q[1][2] + b2 * q[2][2];
                let zi = y * s + x;
                if z <= zbuf[zi] {
                    continue;
                }
                zbuf[zi] = z;
                let val = b0 * vals[0] + b1 * vals[1] + b2 * vals[2];
                let c = colormap(val / vmax);
                let o = 3 * ((oy + y) * stride + ox + x);
                for k in 0..3 {
                    buf[o + k] = (c[k] as f64 * shade).round().min(255.0) as u8;
                }
            }
        }
    }
}

/// Renders heat-map panels side by side with a shared colour bar (0 … `vmax`, in `unit`),
/// returning PNG bytes.
pub fn render_heatmaps(
    title: &str,
    tris: &[[u32; 3]],
    panels: &[HeatPanel],
    vmax: f64,
    unit: &str,
    panel_px: u32,
) -> Result<Vec<u8>> {
    for p in panels {
        if p.points.len() != 3 * p.values.len() {
            return Err(Error::shape(
                format!("heat map `{title}`, panel `{}`", p.name),
                format!("{} coordinates (3 per value)", 3 * p.values.len()),
                p.points.len(),
            ));
        }
    }
    let vmax = if vmax.is_finite() && vmax > 0.0 {
        vmax
    } else {
        1.0
    };
    let s = panel_px as usize;
    let (top, bottom, bar) = (44usize, 30usize, 110usize);
    let w = s * panels.len().max(1) + bar;
    let h = top + s + bottom;
    let mut buf = vec![255u8; w * h * 3];
    for (k, p) in panels.iter().enumerate() {
        raster_panel(&mut buf, w, (k * s, top, s), tris, p, vmax);
    }
    let e = |err: plotters::drawing::DrawingAreaErrorKind<_>| {
        Error::invalid(format!("drawing the heat map `{title}`: {err}"))
    };
    super::chart::init_font()?;
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w as u32, h as u32)).into_drawing_area();
        let font = ("sans-serif", 20).into_font();
        root.draw(&Text::new(title.to_string(), (10, 10), font))
            .map_err(e)?;
        for (k, p) in panels.iter().enumerate() {
            let f = ("sans-serif", 15).into_font().color(&palette(7));
            root.draw(&Text::new(
                p.name.to_string(),
                (
                    (k * s + s / 2 - 4 * p.name.len()) as i32,
                    (top + s + 6) as i32,
                ),
                f,
            ))
            .map_err(e)?;
        }
        // Colour bar.
        let (bx, by0, by1) = (
            (s * panels.len().max(1) + 16) as i32,
            (top + 10) as i32,
            (top + s - 10) as i32,
        );
        for y in by0..by1 {
            let t = (by1 - y) as f64 / (by1 - by0) as f64;
            let c = colormap(t);
            root.draw(&Rectangle::new(
                [(bx, y), (bx + 18, y + 1)],
                RGBColor(c[0], c[1], c[2]).filled(),
            ))
            .map_err(e)?;
        }
        root.draw(&Rectangle::new(
            [(bx, by0), (bx + 18, by1)],
            BLACK.stroke_width(1),
        ))
        .map_err(e)?;
        for (t, lbl) in [(0.0, 0.0), (0.5, 0.5 * vmax), (1.0, vmax)] {
            let y = by1 - ((by1 - by0) as f64 * t) as i32;
            root.draw(&Text::new(
                format!("{lbl:.3}"),
                (bx + 22, y - 6),
                ("sans-serif", 12),
            ))
            .map_err(e)?;
        }
        root.draw(&Text::new(
            unit.to_string(),
            (bx - 4, by0 - 22),
            ("sans-serif", 12),
        ))
        .map_err(e)?;
        root.present().map_err(e)?;
    }
    encode_png(&buf, w as u32, h as u32)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn colormap_ends_and_clamping() {
        assert_eq!(colormap(0.0), [68, 1, 84]);
        assert_eq!(colormap(1.0), [253, 231, 37]);
        assert_eq!(colormap(7.0), colormap(1.0));
        assert_eq!(colormap(f64::NAN), colormap(0.0));
    }

    #[test]
    fn a_square_fills_its_panel_with_the_value_colour() {
        // Two triangles covering [-1,1]², value 1 everywhere → the top colour, shaded.
        let pts = [
            -1.0, -1.0, 0.0, 1.0, -1.0, 0.0, 1.0, 1.0, 0.0, -1.0, 1.0, 0.0,
        ];
        let vals = [1.0; 4];
        let tris = [[0, 1, 2], [0, 2, 3]];
        let p = HeatPanel {
            name: "sq",
            points: &pts,
            values: &vals,
        };
        let s = 40;
        let mut buf = vec![255u8; s * s * 3];
        raster_panel(&mut buf, s, (0, 0, s), &tris, &p, 1.0);
        let centre = 3 * (20 * s + 20);
        let shade = 0.3 + 0.7 / (0.3f64 * 0.3 + 0.4 * 0.4 + 1.0).sqrt();
        assert_eq!(buf[centre], (253.0 * shade).round() as u8);
        // The corner outside the 94% fit stays white.
        assert_eq!(&buf[0..3], &[255, 255, 255]);
        // Out-of-range triangle indices are skipped, not a panic.
        let bad = [[0, 1, 99]];
        raster_panel(&mut buf, s, (0, 0, s), &bad, &p, 1.0);
    }

    #[test]
    fn mismatched_panel_is_an_error() {
        let p = HeatPanel {
            name: "x",
            points: &[0.0; 5],
            values: &[0.0; 2],
        };
        assert!(render_heatmaps("t", &[], &[p], 1.0, "cm", 32).is_err());
    }
}
