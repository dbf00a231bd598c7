//! The embedded demo rig: a procedural face-like blendshape rig built in code (no data
//! files), the default rig of `facecal demo` and `facecal rig demo`.
//!
//! Geometry: a smooth front-face surface on an 81 × 101 grid of quads (8,181 vertices,
//! 8,000 quads, UVs), in centimetres: 14 cm wide, 16 cm tall (y from −9 to 7, eyes at
//! y = 2.5, nose tip near y = −0.8, mouth at y = −4.2, chin at y = −7), facing +z.
//! The character's left (`_L`) is +x.
//!
//! Shapes: 41 ARKit-named blendshapes, each a smooth, compactly supported deformation (a sum
//! of `(1 − d²)³` falloffs times displacement vectors, or a masked jaw rotation), stored
//! sparse. `_L`/`_R` pairs are exact mirror images (x → −x). Shapes overlap the way a real
//! rig's do — mouthSmile and cheekSquint both lift the cheek, jawOpen and mouthLowerDown
//! both lower the lower lip, mouthPucker and mouthFunnel both push the lips forward and
//! inward, eyeSquint and cheekSquint both raise the lower lid — yet the shapes are linearly
//! independent. Deterministic: no randomness at all.

use super::{BlendshapeRig, Shape, Topology};

/// Grid size of the demo face (columns along x, rows along y).
pub const GRID: (usize, usize) = (81, 101);
const X0: f64 = -7.0;
const X1: f64 = 7.0;
const Y0: f64 = -9.0;
const Y1: f64 = 7.0;

/// The control names of the demo rig, in rig order.
pub const CONTROLS: &[&str] = &[
    "browDown_L",
    "browDown_R",
    "browInnerUp_L",
    "browInnerUp_R",
    "browOuterUp_L",
    "browOuterUp_R",
    "eyeBlink_L",
    "eyeBlink_R",
    "eyeWide_L",
    "eyeWide_R",
    "eyeSquint_L",
    "eyeSquint_R",
    "cheekPuff_L",
    "cheekPuff_R",
    "cheekSquint_L",
    "cheekSquint_R",
    "noseSneer_L",
    "noseSneer_R",
    "mouthSmile_L",
    "mouthSmile_R",
    "mouthFrown_L",
    "mouthFrown_R",
    "mouthStretch_L",
    "mouthStretch_R",
    "mouthPress_L",
    "mouthPress_R",
    "mouthUpperUp_L",
    "mouthUpperUp_R",
    "mouthLowerDown_L",
    "mouthLowerDown_R",
    "mouthDimple_L",
    "mouthDimple_R",
    "mouthPucker",
    "mouthFunnel",
    "mouthRollLower",
    "mouthRollUpper",
    "mouthClose",
    "jawOpen",
    "jawForward",
    "jawLeft",
    "jawRight",
];

/// Compact smooth falloff: (1 − d²)³ inside the ellipse of centre c and radii r, 0 outside.
fn blob(x: f64, y: f64, c: (f64, f64), r: (f64, f64)) -> f64 {
    let d2 = ((x - c.0) / r.0).powi(2) + ((y - c.1) / r.1).powi(2);
    if d2 >= 1.0 {
        0.0
    } else {
        (1.0 - d2).powi(3)
    }
}

fn gauss(x: f64, y: f64, c: (f64, f64), s: (f64, f64)) -> f64 {
    (-0.5 * (((x - c.0) / s.0).powi(2) + ((y - c.1) / s.1).powi(2))).exp()
}

/// C¹ step: 0 for t ≤ 0, 1 for t ≥ 1.
fn smoothstep(t: f64) -> f64 {
    let t = t.clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// Depth of the face surface at (x, y).
fn surface_z(x: f64, y: f64) -> f64 {
    let mut z = 6.0 * (1.0 - 0.55 * (x / 7.5).powi(2) - 0.35 * ((y + 1.0) / 9.0).powi(2));
    // Nose: a ridge from the bridge to the tip, and the tip itself.
    let ridge = (-0.5 * (x / 0.7).powi(2)).exp()
        * smoothstep((3.0 - y) / 3.2)
        * smoothstep((y + 1.6) / 0.8);
    z += 1.6 * ridge + 0.6 * gauss(x, y, (0.0, -0.8), (0.6, 0.5));
    z += 0.35 * gauss(x.abs(), y, (0.9, -0.7), (0.4, 0.35));
    // Eye sockets and brow ridges.
    z -= 0.9 * gauss(x.abs(), y, (3.2, 2.5), (1.2, 0.8));
    z += 0.4 * gauss(x.abs(), y, (3.0, 3.9), (1.8, 0.45));
    // Cheeks, lips, lip line, chin.
    z += 0.5 * gauss(x.abs(), y, (3.5, -0.5), (1.5, 1.4));
    z += 0.55 * gauss(x, y, (0.0, -4.2), (1.9, 0.55));
    z -= 0.25 * gauss(x, y, (0.0, -4.25), (1.8, 0.09));
    z += 0.6 * gauss(x, y, (0.0, -7.0), (1.7, 1.1));
    z
}

/// One displacement term: a falloff (centre, radii; centre x > 0 is the left side) times a
/// displacement vector.
type Term = ((f64, f64), (f64, f64), [f64; 3]);

fn terms_delta(pts: &[[f64; 3]], terms: &[Term]) -> Vec<f64> {
    let mut d = vec![0.0; 3 * pts.len()];
    for (v, p) in pts.iter().enumerate() {
        for (c, r, disp) in terms {
            let w = blob(p[0], p[1], *c, *r);
            if w != 0.0 {
                for k in 0..3 {
                    d[3 * v + k] += w * disp[k];
                }
            }
        }
    }
    d
}

/// The jaw region: everything below the lip line, fading out towards the ears.
fn jaw_mask(x: f64, y: f64) -> f64 {
    smoothstep((-4.3 - y) / 0.9) * smoothstep((6.3 - x.abs()) / 1.8)
}

fn field_delta(pts: &[[f64; 3]], f: impl Fn([f64; 3]) -> [f64; 3]) -> Vec<f64> {
    let mut d = Vec::with_capacity(3 * pts.len());
    for p in pts {
        d.extend_from_slice(&f(*p));
    }
    d
}

/// Mirror image of a left-side delta: d_R(v) = M d_L(mirror(v)), M = diag(−1, 1, 1).
fn mirror(d: &[f64]) -> Vec<f64> {
    let (nx, ny) = GRID;
    let mut out = vec![0.0; d.len()];
    for j in 0..ny {
        for i in 0..nx {
            let v = j * nx + i;
            let m = j * nx + (nx - 1 - i);
            out[3 * v] = -d[3 * m];
            out[3 * v + 1] = d[3 * m + 1];
            out[3 * v + 2] = d[3 * m + 2];
        }
    }
    out
}

/// The demo face's vertices (x, y, z) and quad topology with UVs.
pub fn demo_mesh() -> (Vec<[f64; 3]>, Topology) {
    let (nx, ny) = GRID;
    let mut pts = Vec::with_capacity(nx * ny);
    let mut uvs = Vec::with_capacity(nx * ny);
    for j in 0..ny {
        let y = Y0 + (Y1 - Y0) * j as f64 / (ny - 1) as f64;
        for i in 0..nx {
            let x = X0 + (X1 - X0) * i as f64 / (nx - 1) as f64;
            pts.push([x, y, surface_z(x, y)]);
            uvs.push([i as f32 / (nx - 1) as f32, j as f32 / (ny - 1) as f32]);
        }
    }
    let mut faces = Vec::with_capacity((nx - 1) * (ny - 1));
    for j in 0..ny - 1 {
        for i in 0..nx - 1 {
            let v = (j * nx + i) as u32;
            let n = nx as u32;
            // Counter-clockwise seen from +z (the front).
            faces.push(vec![v, v + 1, v + n + 1, v + n]);
        }
    }
    let topo = Topology {
        face_uvs: faces.clone(),
        faces,
        uvs,
    };
    (pts, topo)
}

/// The demo rig (see the module docs): 8,181 vertices, 41 ARKit-named controls in [0, 1],
/// quad topology with UVs, centimetres.
pub fn demo_rig() -> BlendshapeRig {
    let (pts, topo) = demo_mesh();
    let mut shapes: Vec<Shape> = Vec::with_capacity(CONTROLS.len());
    push_paired_shapes(&pts, &mut shapes);
    push_mouth_shapes(&pts, &mut shapes);
    push_jaw_shapes(&pts, &mut shapes);
    debug_assert_eq!(
        shapes.iter().map(|s| s.name.as_str()).collect::<Vec<_>>(),
        CONTROLS
    );
    let neutral: Vec<f64> = pts.iter().flatten().copied().collect();
    // The shapes are built here with distinct names and matching sizes, so this cannot fail.
    let mut rig = match BlendshapeRig::new(neutral, shapes) {
        Ok(r) => r,
        Err(e) => unreachable!("demo rig construction: {e}"),
    };
    rig.set_topology(Some(topo));
    rig
}

/// The left/right pairs (brows, eyes, cheeks, nose, mouth corners and lips): `<name>_L` from
/// its terms, `<name>_R` its mirror.
fn push_paired_shapes(pts: &[[f64; 3]], shapes: &mut Vec<Shape>) {
    let mut pair = |name: &str, terms: &[Term]| {
        let d = terms_delta(pts, terms);
        let r = mirror(&d);
        shapes.push(Shape::from_dense(format!("{name}_L"), &d, Some(0.0)));
        shapes.push(Shape::from_dense(format!("{name}_R"), &r, Some(0.0)));
    };
    pair(
        "browDown",
        &[
            ((2.8, 3.9), (2.4, 1.0), [0.0, -0.5, -0.1]),
            ((1.3, 3.7), (1.0, 0.8), [-0.15, -0.2, 0.0]),
        ],
    );
    pair("browInnerUp", &[((1.3, 3.9), (1.2, 1.1), [0.0, 0.6, 0.05])]);
    pair("browOuterUp", &[((4.3, 3.8), (1.5, 1.1), [0.0, 0.55, 0.0])]);
    pair(
        "eyeBlink",
        &[
            ((3.2, 2.85), (1.3, 0.55), [0.0, -0.45, 0.05]),
            ((3.2, 2.1), (1.2, 0.4), [0.0, 0.1, 0.0]),
        ],
    );
    pair(
        "eyeWide",
        &[
            ((3.2, 3.0), (1.4, 0.6), [0.0, 0.2, 0.0]),
            ((3.2, 2.0), (1.2, 0.4), [0.0, -0.08, 0.0]),
        ],
    );
    pair(
        "eyeSquint",
        &[
            ((3.2, 2.0), (1.4, 0.5), [0.0, 0.2, 0.05]),
            ((4.3, 2.2), (0.8, 0.8), [-0.05, 0.05, 0.0]),
        ],
    );
    pair("cheekPuff", &[((3.0, -2.5), (2.2, 2.0), [0.3, 0.0, 0.6])]);
    pair(
        "cheekSquint",
        &[
            ((3.6, 0.6), (1.8, 1.4), [0.0, 0.35, 0.15]),
            ((3.2, 2.0), (1.2, 0.4), [0.0, 0.12, 0.0]),
        ],
    );
    pair(
        "noseSneer",
        &[
            ((1.0, -0.2), (0.9, 1.2), [0.0, 0.3, 0.1]),
            ((1.6, 1.2), (1.0, 1.0), [0.0, 0.1, 0.0]),
        ],
    );
    pair(
        "mouthSmile",
        &[
            ((2.3, -4.2), (1.4, 1.0), [0.35, 0.45, -0.1]),
            ((3.4, -0.6), (2.0, 2.0), [0.0, 0.3, 0.15]),
        ],
    );
    pair(
        "mouthFrown",
        &[((2.3, -4.3), (1.3, 1.0), [0.05, -0.4, 0.0])],
    );
    pair(
        "mouthStretch",
        &[((2.4, -4.4), (1.5, 1.3), [0.4, -0.15, -0.05])],
    );
    pair(
        "mouthPress",
        &[
            ((1.1, -4.0), (1.4, 0.4), [0.0, -0.1, -0.1]),
            ((1.1, -4.5), (1.4, 0.4), [0.0, 0.1, -0.1]),
        ],
    );
    pair(
        "mouthUpperUp",
        &[((1.1, -3.8), (1.2, 0.6), [0.0, 0.35, 0.05])],
    );
    pair(
        "mouthLowerDown",
        &[((1.1, -4.8), (1.3, 0.9), [0.0, -0.4, 0.05])],
    );
    pair(
        "mouthDimple",
        &[((2.6, -4.1), (0.8, 0.8), [0.1, 0.0, -0.25])],
    );
}

/// The centred mouth shapes (pucker, funnel, rolls, close).
fn push_mouth_shapes(pts: &[[f64; 3]], shapes: &mut Vec<Shape>) {
    let mut single = |name: &str, d: Vec<f64>| shapes.push(Shape::from_dense(name, &d, Some(0.0)));
    single(
        "mouthPucker",
        field_delta(pts, |p| {
            let w = blob(p[0], p[1], (0.0, -4.25), (2.6, 1.0));
            [-0.35 * p[0] * w, 0.0, 0.5 * w]
        }),
    );
    single(
        "mouthFunnel",
        field_delta(pts, |p| {
            let w = blob(p[0], p[1], (0.0, -4.25), (2.2, 1.1));
            [-0.15 * p[0] * w, 0.4 * (p[1] + 4.25) * w, 0.35 * w]
        }),
    );
    single(
        "mouthRollLower",
        terms_delta(pts, &[((0.0, -4.6), (2.2, 0.45), [0.0, 0.15, -0.3])]),
    );
    single(
        "mouthRollUpper",
        terms_delta(pts, &[((0.0, -3.9), (2.2, 0.45), [0.0, -0.15, -0.3])]),
    );
    single(
        "mouthClose",
        terms_delta(pts, &[((0.0, -4.7), (2.4, 0.6), [0.0, 0.3, 0.0])]),
    );
}

/// The jaw: open (a rotation about the hinge), forward, and sideways.
fn push_jaw_shapes(pts: &[[f64; 3]], shapes: &mut Vec<Shape>) {
    let mut single = |name: &str, d: Vec<f64>| shapes.push(Shape::from_dense(name, &d, Some(0.0)));
    let (angle, pivot) = (15f64.to_radians(), (-1.5, -3.0)); // jaw hinge (y, z), axis along x
    single(
        "jawOpen",
        field_delta(pts, |p| {
            let m = jaw_mask(p[0], p[1]);
            let (dy, dz) = (p[1] - pivot.0, p[2] - pivot.1);
            let (s, c) = angle.sin_cos();
            // Rotation opening the mouth: the chin moves down and back.
            let (ry, rz) = (c * dy - s * dz, s * dy + c * dz);
            [0.0, m * (ry - dy), m * (rz - dz)]
        }),
    );
    single(
        "jawForward",
        field_delta(pts, |p| [0.0, 0.0, 0.6 * jaw_mask(p[0], p[1])]),
    );
    // Sideways, with the slight drop of a real jaw (so jawLeft + jawRight is not zero).
    let left = field_delta(pts, |p| {
        let m = jaw_mask(p[0], p[1]);
        [0.6 * m, -0.08 * m, 0.05 * m * p[0] / 6.0]
    });
    let right = mirror(&left);
    single("jawLeft", left);
    single("jawRight", right);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rig::RigExt;

    #[test]
    fn demo_rig_is_a_face_with_independent_symmetric_shapes() {
        let rig = demo_rig();
        assert!(rig.n_vertices() >= 5000);
        assert_eq!(rig.control_names(), CONTROLS);
        assert!(rig.n_controls() >= 24);
        let n = rig.n_controls();
        let theta = rig.params();
        let ys: Vec<f64> = rig.neutral().chunks(3).map(|p| p[1]).collect();
        let h = ys.iter().cloned().fold(f64::MIN, f64::max)
            - ys.iter().cloned().fold(f64::MAX, f64::min);
        assert!((h - 16.0).abs() < 1e-9);
        let cols: Vec<Vec<f64>> = (0..n).map(|k| rig.column_dense(k, theta)).collect();
        for (k, c) in cols.iter().enumerate() {
            let support = rig.column_support(k).unwrap().len();
            assert!(
                support > 0 && support < rig.n_vertices(),
                "{} support {support}",
                CONTROLS[k]
            );
            assert!(c.iter().all(|x| x.is_finite()));
        }
        // Mirror pairs.
        for k in 0..n {
            if let Some(base) = CONTROLS[k].strip_suffix("_L") {
                let r = CONTROLS
                    .iter()
                    .position(|c| *c == format!("{base}_R"))
                    .unwrap();
                assert_eq!(mirror(&cols[k]), cols[r], "{base}");
            }
        }
        // Linear independence: Gram–Schmidt residuals of the normalised columns.
        let mut basis: Vec<Vec<f64>> = Vec::new();
        let mut min_res = f64::MAX;
        for c in &cols {
            let norm = crate::linalg::dot(c, c).sqrt();
            let mut r: Vec<f64> = c.iter().map(|x| x / norm).collect();
            for b in &basis {
                let d = crate::linalg::dot(&r, b);
                for (ri, bi) in r.iter_mut().zip(b) {
                    *ri -= d * bi;
                }
            }
            let rn = crate::linalg::dot(&r, &r).sqrt();
            min_res = min_res.min(rn);
            basis.push(r.iter().map(|x| x / rn).collect());
        }
        eprintln!("min Gram-Schmidt residual {min_res:.3}");
        assert!(
            min_res > 0.02,
            "nearly dependent shapes: residual {min_res}"
        );
        // Overlaps that make the rig ambiguous.
        let overlap = |a: &str, b: &str| {
            let (i, j) = (rig.control_index(a).unwrap(), rig.control_index(b).unwrap());
            let (x, y) = (&cols[i], &cols[j]);
            crate::linalg::dot(x, y) / (crate::linalg::dot(x, x) * crate::linalg::dot(y, y)).sqrt()
        };
        for (a, b) in [
            ("mouthSmile_L", "cheekSquint_L"),
            ("jawOpen", "mouthLowerDown_L"),
            ("mouthPucker", "mouthFunnel"),
        ] {
            eprintln!("{a} vs {b}: {:.3}", overlap(a, b));
            assert!(overlap(a, b) > 0.05, "{a} vs {b}: {}", overlap(a, b));
        }
    }
}
