//! Fitting a rig to a person's neutral (same topology).
//!
//! - [`Warp::None`]: the neutral is swapped for the person's and every delta is carried over
//!   unchanged ([`RigExt::set_rest`](crate::rig::RigExt::set_rest)).
//! - [`Warp::Rbf`]: a smooth volumetric warp w(x) from the template neutral to the person's is
//!   fitted on a farthest-point subsample of neutral vertices (polyharmonic spline φ(r) = r³
//!   plus an affine part, in coordinates centred on the face and scaled by its size; solved
//!   with a dense LU from faer; a tiny ridge keeps it well posed). For a blendshape rig the
//!   neutral becomes exactly the person's, and each delta d at template vertex x becomes
//!   J(x) d, with J = ∂w/∂x the warp's Jacobian (a shape's motion is rotated / stretched the
//!   way the face around it was). Combination deltas are warped the same way.
//! - Another vertex count is an error: correspondence between topologies is not supported.

use crate::error::{Error, Result};
use crate::io::AnyRig;
use crate::linalg;
use crate::rig::RigExt;
use faer::Mat;
use rayon::prelude::*;

/// How the rig follows the new neutral.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Warp {
    /// Swap the neutral, keep the deltas.
    None,
    /// Swap the neutral, warp the deltas by the Jacobian of an RBF warp.
    Rbf,
}

/// Number of RBF centres (at most the vertex count).
pub const RBF_CENTRES: usize = 300;

/// What [`fit_neutral`] did.
#[derive(Clone, Debug, serde::Serialize)]
pub struct FitReport {
    /// The warp used.
    pub warp: Warp,
    /// Vertices of the rig.
    pub vertices: usize,
    /// RMS distance between the template's and the person's neutral vertices.
    pub neutral_change_rms: f64,
    /// RBF only: number of centres.
    pub centres: usize,
    /// RBF only: RMS distance over all vertices between the warped template neutral and the
    /// person's neutral (how much the smooth warp explains).
    pub warp_residual_rms: f64,
    /// RBF only: the largest ‖J − I‖ (Frobenius) over vertices.
    pub max_jacobian_deviation: f64,
}

/// A fitted polyharmonic (r³) + affine warp, in normalised coordinates.
pub struct RbfWarp {
    centre: [f64; 3],
    scale: f64,
    centres: Vec<[f64; 3]>,
    /// Per centre, the weight of each output coordinate.
    weights: Vec<[f64; 3]>,
    /// Constant part (normalised units).
    offset: [f64; 3],
    /// Linear part: `linear[b][a]` multiplies x̂_b in output a.
    linear: [[f64; 3]; 3],
}

fn farthest_points(x: &[f64], k: usize) -> Vec<usize> {
    let nv = x.len() / 3;
    let k = k.min(nv);
    if k == 0 {
        return Vec::new();
    }
    let mut chosen = vec![0usize];
    let mut d2: Vec<f64> = (0..nv).map(|v| dist2(x, v, 0)).collect();
    while chosen.len() < k {
        let mut best = 0;
        for v in 0..nv {
            if d2[v] > d2[best] {
                best = v;
            }
        }
        if d2[best] == 0.0 {
            break;
        }
        chosen.push(best);
        for v in 0..nv {
            d2[v] = d2[v].min(dist2(x, v, best));
        }
    }
    chosen
}

fn dist2(x: &[f64], a: usize, b: usize) -> f64 {
    (0..3).map(|d| (x[3 * a + d] - x[3 * b + d]).powi(2)).sum()
}

impl RbfWarp {
    /// Fits the warp taking `from` (3·V) onto `to` (3·V) at `n_centres` farthest-point centres.
    pub fn fit(from: &[f64], to: &[f64], n_centres: usize) -> Result<RbfWarp> {
        if from.len() != to.len() || from.len() % 3 != 0 {
            return Err(Error::shape("warp target", from.len(), to.len()));
        }
        let nv = from.len() / 3;
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for p in from.chunks_exact(3) {
            for d in 0..3 {
                lo[d] = lo[d].min(p[d]);
                hi[d] = hi[d].max(p[d]);
            }
        }
        let centre = [0, 1, 2].map(|d| 0.5 * (lo[d] + hi[d]));
        let scale = (0..3).map(|d| hi[d] - lo[d]).fold(0.0, f64::max).max(1e-12);
        let idx = farthest_points(from, n_centres);
        let nc = idx.len();
        if nc < 4 {
            return Err(Error::invalid(format!(
                "an RBF warp needs at least 4 distinct vertices; the neutral has {nv}"
            )));
        }
        let norm = |p: &[f64]| [0, 1, 2].map(|d| (p[d] - centre[d]) / scale);
        let centres: Vec<[f64; 3]> = idx.iter().map(|&v| norm(&from[3 * v..3 * v + 3])).collect();
        let n = nc + 4;
        let ridge = 1e-9;
        let a = Mat::from_fn(n, n, |i, j| {
            if i < nc && j < nc {
                let r = dist(&centres[i], &centres[j]);
                r * r * r + if i == j { ridge } else { 0.0 }
            } else if i < nc {
                poly(&centres[i], j - nc)
            } else if j < nc {
                poly(&centres[j], i - nc)
            } else {
                0.0
            }
        });
        let b = Mat::from_fn(n, 3, |i, d| {
            if i < nc {
                let v = idx[i];
                (to[3 * v + d] - from[3 * v + d]) / scale
            } else {
                0.0
            }
        });
        let sol = linalg::lu_solve_mat(&a, &b)
            .filter(|s| (0..n).all(|i| (0..3).all(|d| s[(i, d)].is_finite())))
            .ok_or_else(|| {
                Error::numerical(
                    "the RBF warp system is singular (are the neutral's vertices coplanar?)",
                    "fit without --warp",
                )
            })?;
        let weights = (0..nc).map(|i| [0, 1, 2].map(|d| sol[(i, d)])).collect();
        let offset = [0, 1, 2].map(|d| sol[(nc, d)]);
        let linear = [0, 1, 2].map(|bb| [0, 1, 2].map(|d| sol[(nc + 1 + bb, d)]));
        Ok(RbfWarp {
            centre,
            scale,
            centres,
            weights,
            offset,
            linear,
        })
    }

    /// Number of centres.
    pub fn n_centres(&self) -> usize {
        self.centres.len()
    }

    /// w(x) and its Jacobian J (row-major, `j[a][b]` = ∂w_a/∂x_b) at a point.
    pub fn eval_with_jacobian(&self, x: &[f64]) -> ([f64; 3], [[f64; 3]; 3]) {
        let xh = [0, 1, 2].map(|d| (x[d] - self.centre[d]) / self.scale);
        let mut g = self.offset;
        let mut j = [[0.0; 3]; 3];
        for a in 0..3 {
            for b in 0..3 {
                g[a] += self.linear[b][a] * xh[b];
                j[a][b] = self.linear[b][a] + if a == b { 1.0 } else { 0.0 };
            }
        }
        for (c, w) in self.centres.iter().zip(&self.weights) {
            let r = dist(&xh, c);
            let phi = r * r * r;
            for a in 0..3 {
                g[a] += w[a] * phi;
                for b in 0..3 {
                    j[a][b] += w[a] * 3.0 * r * (xh[b] - c[b]);
                }
            }
        }
        ([0, 1, 2].map(|d| x[d] + self.scale * g[d]), j)
    }
}

fn dist(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

fn poly(p: &[f64; 3], k: usize) -> f64 {
    if k == 0 {
        1.0
    } else {
        p[k - 1]
    }
}

/// Fits `rig` to the person's neutral `neutral` (3·V, same vertex order). See the module docs.
pub fn fit_neutral(rig: &mut AnyRig, neutral: &[f64], warp: Warp) -> Result<FitReport> {
    let r = rig.as_rig();
    let m = r.n_outputs();
    if r.output_kind() != crate::rig::OutputKind::Vertices {
        return Err(Error::invalid(format!(
            "a {} rig without vertex outputs has no neutral mesh to fit",
            r.framework()
        )));
    }
    if neutral.len() != m {
        return Err(Error::invalid(format!(
            "different topology: correspondence not supported yet (the person's neutral has {} vertices, the rig {})",
            neutral.len() / 3,
            m / 3
        )));
    }
    let theta = r.params().to_vec();
    let template = r.rest(&theta);
    let nv = m / 3;
    let rms = |a: &[f64], b: &[f64]| (linalg::norm2(&linalg::sub(a, b)) / nv.max(1) as f64).sqrt();
    let mut report = FitReport {
        warp,
        vertices: nv,
        neutral_change_rms: rms(&template, neutral),
        centres: 0,
        warp_residual_rms: 0.0,
        max_jacobian_deviation: 0.0,
    };
    if warp == Warp::Rbf {
        let AnyRig::Blendshape(b) = &*rig else {
            return Err(Error::invalid(format!(
                "--warp rbf supports blendshape rigs; this is a {} rig (fit without --warp)",
                rig.framework()
            )));
        };
        let w = RbfWarp::fit(&template, neutral, RBF_CENTRES)?;
        let per_vertex: Vec<([f64; 3], [[f64; 3]; 3])> = (0..nv)
            .into_par_iter()
            .map(|v| w.eval_with_jacobian(&template[3 * v..3 * v + 3]))
            .collect();
        let warped: Vec<f64> = per_vertex.iter().flat_map(|(p, _)| *p).collect();
        report.centres = w.n_centres();
        report.warp_residual_rms = rms(&warped, neutral);
        report.max_jacobian_deviation = per_vertex
            .iter()
            .map(|(_, j)| {
                (0..3)
                    .flat_map(|a| (0..3).map(move |c| (a, c)))
                    .map(|(a, c)| (j[a][c] - if a == c { 1.0 } else { 0.0 }).powi(2))
                    .sum::<f64>()
                    .sqrt()
            })
            .fold(0.0, f64::max);
        let mut new_theta = theta.clone();
        for k in 0..b.n_columns() {
            let range = b.column_range(k);
            let support: Vec<usize> = match b.column_support(k) {
                Some(s) => s.iter().map(|&v| v as usize).collect(),
                None => (0..nv).collect(),
            };
            let block = &mut new_theta[range];
            for (i, &v) in support.iter().enumerate() {
                let d = [block[3 * i], block[3 * i + 1], block[3 * i + 2]];
                let j = &per_vertex[v].1;
                for a in 0..3 {
                    block[3 * i + a] = j[a][0] * d[0] + j[a][1] * d[1] + j[a][2] * d[2];
                }
            }
        }
        rig.as_rig_mut().set_params(&new_theta);
    }
    rig.as_rig_mut().set_rest(neutral)?;
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rig::RigExt;

    #[test]
    fn rbf_reproduces_an_affine_warp() {
        let rig = crate::rig::demo::demo_rig();
        let n = rig.neutral().to_vec();
        // A rotation about z by 10° plus a stretch: the warp and its Jacobian are exact.
        let (s, c) = 10f64.to_radians().sin_cos();
        let lin = [[1.1 * c, -s, 0.0], [1.1 * s, c, 0.0], [0.0, 0.0, 0.9]];
        let to: Vec<f64> = n
            .chunks_exact(3)
            .flat_map(|p| [0, 1, 2].map(|a| (0..3).map(|b| lin[a][b] * p[b]).sum::<f64>() + 0.5))
            .collect();
        let mut any = AnyRig::Blendshape(rig.clone());
        let rep = fit_neutral(&mut any, &to, Warp::Rbf).unwrap();
        assert!(rep.warp_residual_rms < 1e-5, "{rep:?}");
        let b = any.as_blendshape().unwrap();
        assert_eq!(b.neutral(), &to[..]);
        let d0 = rig.column_dense(0, rig.params());
        let d1 = b.column_dense(0, b.params());
        for v in 0..rig.n_vertices() {
            for a in 0..3 {
                let e: f64 = (0..3).map(|k| lin[a][k] * d0[3 * v + k]).sum();
                assert!((e - d1[3 * v + a]).abs() < 1e-5, "vertex {v}");
            }
        }
        let e = fit_neutral(&mut any, &to[..30], Warp::None).unwrap_err();
        assert!(e.to_string().contains("different topology"), "{e}");
    }
}
