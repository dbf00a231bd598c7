//! A synthetic FLAME-structured model and semantic map (Section 6.3): the real FLAME model is
//! licensed and never downloaded.

use crate::rig::pca::FlameModel;
use faer::Mat;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A synthetic FLAME-structured model (the real FLAME model is licensed and never
/// downloaded): a generated head mesh of `n_vertices` (FLAME: 5,023), smooth random identity
/// (`n_shape`) and expression (`n_expr`, on the front of the face) directions, a 5-joint
/// kintree (0 global, 1 neck, 2 jaw, 3/4 eyes), jaw skinning weights on the lower face.
pub fn synth_flame(seed: u64, n_vertices: usize, n_shape: usize, n_expr: usize) -> FlameModel {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let nv = n_vertices.max(4);
    let (v, faces) = head_mesh(nv);
    let nd = n_shape + n_expr;
    let shapedirs = shape_dirs(&mut rng, &v, n_shape, n_expr);
    let nj = 5;
    let j_regressor = joint_regressor(&v);
    let weights = skin_weights(&v);
    FlameModel {
        v_template: v,
        shapedirs,
        n_dirs: nd,
        n_shape,
        posedirs: vec![0.0; 3 * nv * 9 * (nj - 1)],
        n_pose: 9 * (nj - 1),
        j_regressor,
        weights,
        parents: vec![None, Some(0), Some(1), Some(1), Some(1)],
        faces,
    }
}

/// A head of `nv` vertices on a latitude-longitude grid of 100 columns (narrower sides, a chin
/// and a nose bump on the front, +z) and its triangles.
fn head_mesh(nv: usize) -> (Vec<f64>, Vec<[u32; 3]>) {
    let cols = 100.min(nv);
    let rows = nv.div_ceil(cols).max(2);
    let mut v = Vec::with_capacity(3 * nv);
    for i in 0..nv {
        let (r, c) = (i / cols, i % cols);
        let pol = std::f64::consts::PI * (r as f64 + 0.5) / rows as f64;
        let az = 2.0 * std::f64::consts::PI * c as f64 / cols as f64;
        let (x, y, z) = (pol.sin() * az.sin(), pol.cos(), pol.sin() * az.cos());
        // A head: narrower sides, a chin and a nose bump on the front (+z).
        let nose = 0.15 * (-(x * x / 0.01 + (y - 0.0).powi(2) / 0.04)).exp() * z.max(0.0);
        v.extend_from_slice(&[0.075 * x, 0.11 * y, 0.09 * z * (1.0 + nose)]);
    }
    let mut faces = Vec::new();
    for r in 0..rows - 1 {
        for c in 0..cols {
            let c1 = (c + 1) % cols;
            let q = [
                r * cols + c,
                r * cols + c1,
                (r + 1) * cols + c1,
                (r + 1) * cols + c,
            ];
            if q.iter().all(|&i| i < nv) {
                faces.push([q[0] as u32, q[2] as u32, q[1] as u32]);
                faces.push([q[0] as u32, q[3] as u32, q[2] as u32]);
            }
        }
    }
    (v, faces)
}

/// `n_shape` identity and `n_expr` expression directions ((3V)×D, D = n_shape + n_expr, row
/// major), each the sum of three Gaussian bumps of random centre, direction and width
/// (expression bumps on the front of the face).
fn shape_dirs(rng: &mut ChaCha8Rng, v: &[f64], n_shape: usize, n_expr: usize) -> Vec<f64> {
    let nv = v.len() / 3;
    let nd = n_shape + n_expr;
    let mut shapedirs = vec![0.0; 3 * nv * nd];
    for d in 0..nd {
        let expr = d >= n_shape;
        let amp = if expr {
            0.004
        } else {
            0.006 / (1.0 + 0.05 * d as f64)
        };
        for _ in 0..3 {
            // A bump centre on the mesh (expression: front half), a direction, a width.
            let centre = loop {
                let i = rng.gen_range(0..nv);
                if !expr || v[3 * i + 2] > 0.02 {
                    break i;
                }
            };
            let cpos = [v[3 * centre], v[3 * centre + 1], v[3 * centre + 2]];
            let dir = [
                rng.gen_range(-1.0..1.0),
                rng.gen_range(-1.0..1.0),
                rng.gen_range(-1.0..1.0),
            ];
            let sigma2: f64 = rng.gen_range(0.0004..0.0016);
            for i in 0..nv {
                let d2 = (0..3)
                    .map(|a| (v[3 * i + a] - cpos[a]).powi(2))
                    .sum::<f64>();
                let g = amp * (-d2 / sigma2).exp();
                if g > 1e-12 {
                    for a in 0..3 {
                        shapedirs[(3 * i + a) * nd + d] += g * dir[a];
                    }
                }
            }
        }
    }
    shapedirs
}

/// The joint regressor (5×V): each joint the mean of the 8 vertices nearest its place (global,
/// neck, jaw, eyes).
fn joint_regressor(v: &[f64]) -> Vec<f64> {
    let (nv, nj) = (v.len() / 3, 5);
    let targets = [
        [0.0, -0.1, -0.01],
        [0.0, -0.08, 0.0],
        [0.0, -0.05, 0.06],
        [0.03, 0.03, 0.08],
        [-0.03, 0.03, 0.08],
    ];
    let mut j_regressor = vec![0.0; nj * nv];
    for (j, t) in targets.iter().enumerate() {
        let mut d: Vec<(f64, usize)> = (0..nv)
            .map(|i| {
                (
                    (0..3).map(|a| (v[3 * i + a] - t[a]).powi(2)).sum::<f64>(),
                    i,
                )
            })
            .collect();
        d.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        let k = 8.min(nv);
        for &(_, i) in &d[..k] {
            j_regressor[j * nv + i] = 1.0 / k as f64;
        }
    }
    j_regressor
}

/// Skinning weights (V×5): the jaw on the lower front face, the eyes around them, a little of
/// the global joint under the chin, the neck the rest.
fn skin_weights(v: &[f64]) -> Vec<f64> {
    let (nv, nj) = (v.len() / 3, 5);
    let sig = |x: f64| 1.0 / (1.0 + (-x).exp());
    let mut weights = vec![0.0; nv * nj];
    for i in 0..nv {
        let (x, y, z) = (v[3 * i], v[3 * i + 1], v[3 * i + 2]);
        let jaw = sig((-0.02 - y) / 0.008) * sig(z / 0.015);
        let eye = |ex: f64| {
            let d2 = (x - ex).powi(2) + (y - 0.03).powi(2) + (z - 0.08).powi(2);
            if d2 < 0.015f64.powi(2) {
                1.0 - jaw
            } else {
                0.0
            }
        };
        let (el, er) = (eye(0.03), eye(-0.03));
        let global = if y < -0.1 { 0.3 * (1.0 - jaw) } else { 0.0 };
        weights[i * nj] = global;
        weights[i * nj + 1] = 1.0 - jaw - el - er - global;
        weights[i * nj + 2] = jaw;
        weights[i * nj + 3] = el;
        weights[i * nj + 4] = er;
    }
    weights
}

/// A random-but-deterministic sparse semantic map B ((K+3) × n) for the given semantic
/// control names (Section 6.3's linearised map): each control drives 3–8 expression
/// coefficients; `jawOpen`/`jawOpenExtreme` open the jaw (rotation about x), `jawLeft`/
/// `jawRight` turn it (about y), `jawForward` tilts it slightly, `mouth*` controls add a small
/// jaw opening.
pub fn synth_semantic_map(names: &[String], n_expr: usize, seed: u64) -> Mat<f64> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = names.len();
    let mut b = Mat::<f64>::zeros(n_expr + 3, n);
    for (j, name) in names.iter().enumerate() {
        if n_expr > 0 {
            let cnt = rng.gen_range(3..=8).min(n_expr);
            for _ in 0..cnt {
                let k = rng.gen_range(0..n_expr);
                b[(k, j)] = rng.gen_range(-1.5..1.5);
            }
        }
        let jaw: [f64; 3] = match name.as_str() {
            "jawOpen" => [0.25, 0.0, 0.0],
            "jawOpenExtreme" => [0.45, 0.0, 0.0],
            "jawLeft" => [0.0, 0.12, 0.02],
            "jawRight" => [0.0, -0.12, -0.02],
            "jawForward" => [-0.04, 0.0, 0.0],
            s if s.starts_with("mouth") => [rng.gen_range(0.0..0.03), 0.0, 0.0],
            _ => [0.0; 3],
        };
        for a in 0..3 {
            b[(n_expr + a, j)] = jaw[a];
        }
    }
    b
}
