//! What a camera sees of a rig: a landmark set (one rig vertex, or a barycentric point of a
//! triangle, per landmark), optionally seen through a pinhole camera with OpenCV's lens
//! distortion, as a rig of its own ([`LandmarkRig`]).
//!
//! A landmark tracker is then any tracker on a [`LandmarkRig`]: its outputs are the landmark
//! points (3D, in rig units) or their pixels (2D), and every product of [`Rig`] passes through
//! the landmark selection S and the projection π to the wrapped rig, so fine-tuning
//! differentiates through the landmark tracker as through any other (Eq. 36b) and changes the
//! wrapped rig's θ.
//!
//! 2D outputs are the pixels times `unit` = z̄ / f (the landmarks' mean depth at rest over the
//! focal length): one output unit is then about one rig length unit at the face, so the
//! tracker's length-scaled defaults (L1 weight, smoothing, noise) keep their meaning.
//! [`LandmarkRig::target_from_pixels`] converts detected pixels to those outputs.

use super::{
    Capabilities, Curvature, FastProducts, FixedRig, Framework, Inputs, OutputKind, Outputs,
    PairTerm, ParamSubset, ResidualCurvature, Rig, RigExt,
};
use crate::error::{Error, Result};
use crate::linalg;
use faer::Mat;
use std::sync::Arc;

/// One landmark: a weighted sum of up to three rig vertices (weights summing to 1).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Landmark {
    /// Vertex indices.
    pub vertices: [u32; 3],
    /// Their weights.
    pub weights: [f64; 3],
}

impl Landmark {
    /// The landmark at vertex `v`.
    pub fn vertex(v: u32) -> Self {
        Landmark {
            vertices: [v, v, v],
            weights: [1.0, 0.0, 0.0],
        }
    }
}

/// A landmark set: K points on a rig's mesh.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LandmarkSet {
    /// Its name (e.g. `ict68`).
    pub name: String,
    /// The landmarks, in the order of the landmark frames' columns.
    pub points: Vec<Landmark>,
    /// Landmarks on parts no control moves (the head's rigid frame): what `--align` aligns
    /// 3D landmark frames on. Empty: every landmark.
    #[serde(default)]
    pub rigid: Vec<usize>,
}

impl LandmarkSet {
    /// One landmark per vertex of `vertices`.
    pub fn from_vertices(name: &str, vertices: &[u32]) -> Self {
        LandmarkSet {
            name: name.to_string(),
            points: vertices.iter().map(|&v| Landmark::vertex(v)).collect(),
            rigid: Vec::new(),
        }
    }
    /// Number of landmarks K.
    pub fn len(&self) -> usize {
        self.points.len()
    }
    /// True when the set holds no landmark.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
    /// Checks the set against a rig of `n_points` vertices: at least one landmark, vertex
    /// indices in range, finite weights summing to 1, rigid indices in range. `what` names
    /// the set's source in the error.
    pub fn check(&self, n_points: usize, what: &str) -> Result<()> {
        if self.points.is_empty() {
            return Err(Error::invalid(format!(
                "{what}: holds no landmark; expected at least one"
            )));
        }
        for (k, l) in self.points.iter().enumerate() {
            if let Some(v) = l.vertices.iter().find(|&&v| v as usize >= n_points) {
                return Err(Error::invalid(format!(
                    "{what}: landmark {k} uses vertex {v}, but the rig has {n_points} vertices (0..{})",
                    n_points.saturating_sub(1)
                )));
            }
            let s: f64 = l.weights.iter().sum();
            if l.weights.iter().any(|w| !w.is_finite()) || (s - 1.0).abs() > 1e-6 {
                return Err(Error::invalid(format!(
                    "{what}: landmark {k} has weights {:?} (sum {s}); expected finite weights summing to 1",
                    l.weights
                )));
            }
        }
        if let Some(r) = self.rigid.iter().find(|&&r| r >= self.points.len()) {
            return Err(Error::invalid(format!(
                "{what}: rigid landmark {r} is not one of the {} landmarks",
                self.points.len()
            )));
        }
        Ok(())
    }
    /// The landmarks' points (3K) of a mesh's vertex coordinates (3V).
    pub fn gather(&self, mesh: &[f64]) -> Vec<f64> {
        let mut out = vec![0.0; 3 * self.points.len()];
        for (k, l) in self.points.iter().enumerate() {
            for (v, w) in l.vertices.iter().zip(l.weights) {
                if w != 0.0 {
                    for d in 0..3 {
                        out[3 * k + d] += w * mesh[3 * *v as usize + d];
                    }
                }
            }
        }
        out
    }
    /// Sᵀ: adds the landmark vectors `r3` (3K) into the mesh-sized `out` (3V).
    pub fn scatter_add(&self, r3: &[f64], out: &mut [f64]) {
        for (k, l) in self.points.iter().enumerate() {
            for (v, w) in l.vertices.iter().zip(l.weights) {
                if w != 0.0 {
                    for d in 0..3 {
                        out[3 * *v as usize + d] += w * r3[3 * k + d];
                    }
                }
            }
        }
    }
    /// The landmark rows (3K × n) of a mesh Jacobian (3V × n).
    pub fn gather_rows(&self, j: &Mat<f64>) -> Mat<f64> {
        let mut out = Mat::<f64>::zeros(3 * self.points.len(), j.ncols());
        for (k, l) in self.points.iter().enumerate() {
            for (v, w) in l.vertices.iter().zip(l.weights) {
                if w != 0.0 {
                    for d in 0..3 {
                        for c in 0..j.ncols() {
                            out[(3 * k + d, c)] += w * j[(3 * *v as usize + d, c)];
                        }
                    }
                }
            }
        }
        out
    }
    /// K landmarks spread over the points that move the most (farthest-point sampling,
    /// deterministic): a set for a rig that ships none (the demo and synthetic rigs).
    pub fn spread(rig: &dyn Rig, theta: &[f64], k: usize) -> Self {
        let np = rig.n_points();
        let jac = rig.jacobian_c(&vec![0.0; rig.n_controls()], theta);
        let motion: Vec<f64> = (0..np)
            .map(|p| {
                (0..jac.ncols())
                    .map(|c| (0..3).map(|d| jac[(3 * p + d, c)].powi(2)).sum::<f64>())
                    .sum::<f64>()
            })
            .collect();
        let rest = rig.rest(theta);
        let top = motion.iter().cloned().fold(0.0, f64::max);
        let moving: Vec<usize> = (0..np).filter(|&p| motion[p] > 1e-4 * top).collect();
        let pts: Vec<usize> = if moving.is_empty() {
            (0..np).collect()
        } else {
            moving
        };
        let dist2 = |a: usize, b: usize| {
            (0..3)
                .map(|d| (rest[3 * a + d] - rest[3 * b + d]).powi(2))
                .sum::<f64>()
        };
        // Start at the point that moves the most.
        let first = *pts
            .iter()
            .max_by(|a, b| motion[**a].total_cmp(&motion[**b]))
            .unwrap_or(&0);
        let mut chosen = vec![first];
        let mut near: Vec<f64> = pts.iter().map(|&p| dist2(p, first)).collect();
        while chosen.len() < k.min(pts.len()) {
            let (i, _) = near
                .iter()
                .enumerate()
                .max_by(|a, b| a.1.total_cmp(b.1))
                .expect("points left");
            let p = pts[i];
            chosen.push(p);
            for (t, &q) in pts.iter().enumerate() {
                near[t] = near[t].min(dist2(q, p));
            }
        }
        let verts: Vec<u32> = chosen.iter().map(|&p| p as u32).collect();
        LandmarkSet::from_vertices(&format!("spread{k}"), &verts)
    }
}

/// A pinhole camera in OpenCV's convention: x_cam = R·x + t, (a, b) = (x_cam/z_cam,
/// y_cam/z_cam), distorted by (k1, k2, p1, p2, k3), pixel = K·(a_d, b_d, 1).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Camera {
    /// The intrinsics K (3×3, rows): [[fx, s, cx], [0, fy, cy], [0, 0, 1]].
    #[serde(rename = "K")]
    pub k: [[f64; 3]; 3],
    /// The rotation R (rows), world (rig) → camera.
    #[serde(rename = "R")]
    pub r: [[f64; 3]; 3],
    /// The translation t.
    pub t: [f64; 3],
    /// Distortion (k1, k2, p1, p2, k3); zeros: none.
    #[serde(default)]
    pub dist: [f64; 5],
}

/// A projected point: the pixel, ∂pixel/∂x (2×3, rows) and the two Hessians ∂²pixel_a/∂x².
struct Projected {
    uv: [f64; 2],
    jac: [[f64; 3]; 2],
    hess: [[[f64; 3]; 3]; 2],
}

/// The largest distortion coefficient a camera may have ([`Camera::check`]).
pub const MAX_DISTORTION: f64 = 1e3;

impl Camera {
    /// Checks the camera: finite, K of OpenCV's form with fx, fy ≠ 0 (invertible), R a
    /// rotation (orthonormal, det +1, to 1e-6). `what` names the source in the error.
    pub fn check(&self, what: &str) -> Result<()> {
        let all = self
            .k
            .iter()
            .chain(&self.r)
            .flatten()
            .chain(&self.t)
            .chain(&self.dist);
        if all.clone().any(|x| !x.is_finite()) {
            return Err(Error::invalid(format!(
                "{what}: a camera entry is not a finite number"
            )));
        }
        // OpenCV's calibrations give |k| of order 1 (fisheye-like lenses a few tens); far
        // beyond, the projection overflows and every residual is NaN.
        if let Some(d) = self.dist.iter().find(|d| d.abs() > MAX_DISTORTION) {
            return Err(Error::invalid(format!(
                "{what}: a distortion coefficient is {}; expected OpenCV's (k1, k2, p1, p2, k3), each at most {MAX_DISTORTION} in size",
                crate::error::shown(*d)
            )));
        }
        let k = &self.k;
        if k[1][0] != 0.0 || k[2] != [0.0, 0.0, 1.0] {
            return Err(Error::invalid(format!(
                "{what}: K = {k:?}; expected OpenCV's form [[fx, s, cx], [0, fy, cy], [0, 0, 1]]"
            )));
        }
        if k[0][0].abs() < 1e-12 || k[1][1].abs() < 1e-12 {
            return Err(Error::invalid(format!(
                "{what}: K is not invertible (fx = {}, fy = {}); expected nonzero focal lengths in pixels",
                k[0][0], k[1][1]
            )));
        }
        let r = &self.r;
        for i in 0..3 {
            for j in 0..3 {
                let d: f64 = (0..3).map(|m| r[i][m] * r[j][m]).sum();
                let want = if i == j { 1.0 } else { 0.0 };
                if (d - want).abs() > 1e-6 {
                    return Err(Error::invalid(format!(
                        "{what}: R = {r:?} is not a rotation (row {i}·row {j} = {d}); expected an orthonormal matrix"
                    )));
                }
            }
        }
        let det = r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1])
            - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
            + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0]);
        if det < 0.0 {
            return Err(Error::invalid(format!(
                "{what}: R has determinant {det:.3}; expected a rotation (+1), not a reflection"
            )));
        }
        Ok(())
    }
    /// A camera at `distance` in front of `center` along +z, looking back along −z with y
    /// up in the world (image y down), focal `focal` px, principal point (cx, cy).
    pub fn frontal(center: [f64; 3], distance: f64, focal: f64, size: [f64; 2]) -> Self {
        let r = [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]];
        let eye = [center[0], center[1], center[2] + distance];
        let t = [-eye[0], eye[1], eye[2]];
        Camera {
            k: [
                [focal, 0.0, 0.5 * size[0]],
                [0.0, focal, 0.5 * size[1]],
                [0.0, 0.0, 1.0],
            ],
            r,
            t,
            dist: [0.0; 5],
        }
    }
    /// x_cam = R·x + t.
    pub fn to_camera(&self, x: [f64; 3]) -> [f64; 3] {
        let mut y = self.t;
        for (i, yi) in y.iter_mut().enumerate() {
            *yi += (0..3).map(|j| self.r[i][j] * x[j]).sum::<f64>();
        }
        y
    }
    /// The focal length √|fx·fy| in pixels.
    pub fn focal(&self) -> f64 {
        (self.k[0][0] * self.k[1][1]).abs().sqrt()
    }
    /// The pixel of a world point.
    pub fn project(&self, x: [f64; 3]) -> [f64; 2] {
        self.project_full(x).uv
    }
    /// The pixel of a world point, with its first and second derivatives.
    fn project_full(&self, x: [f64; 3]) -> Projected {
        let xc = self.to_camera(x);
        let z = xc[2];
        let (a, b) = (xc[0] / z, xc[1] / z);
        // ∂(a, b)/∂x_cam and their Hessians.
        let da = [1.0 / z, 0.0, -a / z];
        let db = [0.0, 1.0 / z, -b / z];
        let z2 = z * z;
        let ha = [
            [0.0, 0.0, -1.0 / z2],
            [0.0, 0.0, 0.0],
            [-1.0 / z2, 0.0, 2.0 * a / z2],
        ];
        let hb = [
            [0.0, 0.0, 0.0],
            [0.0, 0.0, -1.0 / z2],
            [0.0, -1.0 / z2, 2.0 * b / z2],
        ];
        // Distortion (a, b) → (xd, yd), its Jacobian D and Hessians.
        let [k1, k2, p1, p2, k3] = self.dist;
        let r2 = a * a + b * b;
        let rad = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        let rad1 = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2);
        let rad2 = 2.0 * k2 + 6.0 * k3 * r2;
        let xd = a * rad + 2.0 * p1 * a * b + p2 * (r2 + 2.0 * a * a);
        let yd = b * rad + p1 * (r2 + 2.0 * b * b) + 2.0 * p2 * a * b;
        let dx = [
            rad + 2.0 * a * a * rad1 + 2.0 * p1 * b + 6.0 * p2 * a,
            2.0 * a * b * rad1 + 2.0 * p1 * a + 2.0 * p2 * b,
        ];
        let dy = [
            2.0 * a * b * rad1 + 2.0 * p1 * a + 2.0 * p2 * b,
            rad + 2.0 * b * b * rad1 + 6.0 * p1 * b + 2.0 * p2 * a,
        ];
        let hx = [
            [
                6.0 * a * rad1 + 4.0 * a.powi(3) * rad2 + 6.0 * p2,
                2.0 * b * rad1 + 4.0 * a * a * b * rad2 + 2.0 * p1,
            ],
            [
                2.0 * b * rad1 + 4.0 * a * a * b * rad2 + 2.0 * p1,
                2.0 * a * rad1 + 4.0 * a * b * b * rad2 + 2.0 * p2,
            ],
        ];
        let hy = [
            [
                2.0 * b * rad1 + 4.0 * a * a * b * rad2 + 2.0 * p1,
                2.0 * a * rad1 + 4.0 * a * b * b * rad2 + 2.0 * p2,
            ],
            [
                2.0 * a * rad1 + 4.0 * a * b * b * rad2 + 2.0 * p2,
                6.0 * b * rad1 + 4.0 * b.powi(3) * rad2 + 6.0 * p1,
            ],
        ];
        let k = &self.k;
        let uv = [
            k[0][0] * xd + k[0][1] * yd + k[0][2],
            k[1][1] * yd + k[1][2],
        ];
        // pixel_a = Σ_q Kq[a][q]·d_q(a, b), d = (xd, yd).
        let kq = [[k[0][0], k[0][1]], [0.0, k[1][1]]];
        let dq = [dx, dy];
        let hq = [hx, hy];
        let dab = [da, db];
        let hab = [ha, hb];
        let mut jac_c = [[0.0; 3]; 2];
        let mut hess_c = [[[0.0; 3]; 3]; 2];
        for o in 0..2 {
            // ∂pixel_o/∂(a, b) and its Hessian.
            let g: [f64; 2] = [0, 1].map(|s| (0..2).map(|q| kq[o][q] * dq[q][s]).sum());
            let h: [[f64; 2]; 2] =
                [0, 1].map(|s| [0, 1].map(|u| (0..2).map(|q| kq[o][q] * hq[q][s][u]).sum()));
            for i in 0..3 {
                jac_c[o][i] = g[0] * dab[0][i] + g[1] * dab[1][i];
                for j in 0..3 {
                    let mut v = g[0] * hab[0][i][j] + g[1] * hab[1][i][j];
                    for s in 0..2 {
                        for u in 0..2 {
                            v += dab[s][i] * h[s][u] * dab[u][j];
                        }
                    }
                    hess_c[o][i][j] = v;
                }
            }
        }
        // Back to world coordinates: ∂x_cam/∂x = R.
        let r = &self.r;
        let mut jac = [[0.0; 3]; 2];
        let mut hess = [[[0.0; 3]; 3]; 2];
        for o in 0..2 {
            for i in 0..3 {
                jac[o][i] = (0..3).map(|m| jac_c[o][m] * r[m][i]).sum();
                for j in 0..3 {
                    let mut v = 0.0;
                    for m in 0..3 {
                        for n in 0..3 {
                            v += r[m][i] * hess_c[o][m][n] * r[n][j];
                        }
                    }
                    hess[o][i][j] = v;
                }
            }
        }
        Projected { uv, jac, hess }
    }
}

/// A rig seen as landmarks ([`LandmarkSet`]), in 3D or through a [`Camera`] in 2D: the
/// wrapped rig's controls and θ, the landmarks' outputs. Every derivative product is the
/// wrapped rig's, through the selection and the projection.
pub struct LandmarkRig<'a> {
    inner: &'a dyn Rig,
    set: LandmarkSet,
    camera: Option<Camera>,
    /// 2D: output units per pixel (z̄ / f); 1 in 3D.
    unit: f64,
    /// The wrapped rig's inputs (θ included), shared by posed copies (copied on write).
    inputs: Arc<Inputs>,
    /// The landmark rows of an affine rig at one θ, shared by the posed copies of a view
    /// ([`LandmarkRig::posed`]).
    basis: Option<Arc<LandmarkBasis>>,
    /// Output directions this view does not see ([`LandmarkRig::without`]): orthonormal
    /// columns U (outputs × r); its outputs are Q·out, Q = I − UUᵀ.
    removed: Option<Arc<Mat<f64>>>,
}

/// The landmark rows of an affine rig at one θ: R(0) and ∂R/∂c (3K and 3K × n), so that a
/// view's products cost O(K·n). Remembers a fingerprint of its θ (the slice's address and
/// length and a hash of 64 of its entries) and serves only that θ: a posed copy
/// ([`LandmarkRig::posed`]) used with any other θ forms its own basis.
pub struct LandmarkBasis {
    rest: Vec<f64>,
    jac: Mat<f64>,
    fingerprint: (usize, usize, u64),
}

/// A cheap fingerprint of θ: the slice's address and length and a hash of 64 evenly spaced
/// entries (a full comparison would read all of θ, 2M entries on ICT, once per frame).
fn theta_fingerprint(theta: &[f64]) -> (usize, usize, u64) {
    use std::hash::{Hash, Hasher};
    let mut h = std::collections::hash_map::DefaultHasher::new();
    let step = (theta.len() / 64).max(1);
    for x in theta.iter().step_by(step) {
        x.to_bits().hash(&mut h);
    }
    (theta.as_ptr() as usize, theta.len(), h.finish())
}

/// A rigid head pose: x ↦ R·x + t, in the rig's frame.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Pose {
    /// The rotation (rows).
    pub r: [[f64; 3]; 3],
    /// The translation.
    pub t: [f64; 3],
}

impl Pose {
    /// No motion.
    pub const IDENTITY: Pose = Pose {
        r: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        t: [0.0; 3],
    };
    fn apply(&self, x: [f64; 3]) -> [f64; 3] {
        [0, 1, 2].map(|i| self.t[i] + (0..3).map(|j| self.r[i][j] * x[j]).sum::<f64>())
    }
    /// exp([ω]×)·R, t + δt (Rodrigues).
    pub fn updated(&self, w: [f64; 3], dt: [f64; 3]) -> Pose {
        let th = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt();
        let k = if th > 1e-12 {
            w.map(|x| x / th)
        } else {
            [0.0; 3]
        };
        let (s, c) = (th.sin(), th.cos());
        let kx = [[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]];
        let mut e = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                let kk: f64 = (0..3).map(|m| kx[i][m] * kx[m][j]).sum();
                e[i][j] = if i == j { 1.0 } else { 0.0 } + s * kx[i][j] + (1.0 - c) * kk;
            }
        }
        let r = [0, 1, 2].map(|i| [0, 1, 2].map(|j| (0..3).map(|m| e[i][m] * self.r[m][j]).sum()));
        Pose {
            r,
            t: [0, 1, 2].map(|i| self.t[i] + dt[i]),
        }
    }
}

impl<'a> LandmarkRig<'a> {
    /// `inner` seen as the landmarks `set` (checked against it), through `camera` when
    /// given (checked; every landmark of the rest pose at θ must be in front of it).
    pub fn new(
        inner: &'a dyn Rig,
        theta: &[f64],
        set: LandmarkSet,
        camera: Option<Camera>,
    ) -> Result<Self> {
        if inner.output_kind() != OutputKind::Vertices {
            return Err(Error::invalid(
                "landmarks need a rig whose outputs are mesh vertices",
            ));
        }
        set.check(inner.n_points(), &format!("landmark set `{}`", set.name))?;
        let mut unit = 1.0;
        if let Some(cam) = &camera {
            cam.check("camera")?;
            let pts = set.gather(&inner.rest(theta));
            let mut zsum = 0.0;
            for k in 0..set.len() {
                let z = cam.to_camera([pts[3 * k], pts[3 * k + 1], pts[3 * k + 2]])[2];
                if z.is_nan() || z <= 0.0 {
                    return Err(Error::invalid(format!(
                        "camera: landmark {k} of the rig's rest pose is behind the camera (depth {z:.4}); expected the face in front of it (x_cam = R·x + t with z_cam > 0)"
                    )));
                }
                zsum += z;
            }
            unit = zsum / set.len() as f64 / cam.focal();
        }
        // The wrapped rig's length scale, fixed: the outputs are in its length unit (2D: at
        // the face), and a scale inferred from landmarks alone would differ from the mesh's.
        let mut inputs = inner.inputs().clone();
        inputs.set_length_scale(Some(inner.length_scale()));
        Ok(LandmarkRig {
            inner,
            set,
            camera,
            unit,
            inputs: Arc::new(inputs),
            basis: None,
            removed: None,
        })
    }
    /// The landmark rows at θ of an affine wrapped rig (None for other rigs), to share
    /// between posed copies ([`posed`](Self::posed)).
    pub fn basis(&self, theta: &[f64]) -> Option<Arc<LandmarkBasis>> {
        if !self.inner.is_affine_in_c() {
            return None;
        }
        let zero = vec![0.0; self.inner.n_controls()];
        Some(Arc::new(LandmarkBasis {
            rest: self.set.gather(&self.inner.eval(&zero, theta)),
            jac: self.set.gather_rows(&self.inner.jacobian_c(&zero, theta)),
            fingerprint: theta_fingerprint(theta),
        }))
    }
    /// This view of the head moved by `pose` (2D: the camera composed with the pose; 3D: not
    /// needed, frames are aligned instead), with the same output unit, sharing `basis`.
    pub fn posed(&self, pose: &Pose, basis: Option<&Arc<LandmarkBasis>>) -> LandmarkRig<'a> {
        let camera = self.camera.as_ref().map(|c| {
            let r = [0, 1, 2]
                .map(|i| [0, 1, 2].map(|j| (0..3).map(|m| c.r[i][m] * pose.r[m][j]).sum()));
            let t = [0, 1, 2].map(|i| c.t[i] + (0..3).map(|m| c.r[i][m] * pose.t[m]).sum::<f64>());
            Camera { r, t, ..c.clone() }
        });
        LandmarkRig {
            inner: self.inner,
            set: self.set.clone(),
            camera,
            unit: self.unit,
            inputs: self.inputs.clone(),
            basis: basis.cloned(),
            removed: None,
        }
    }
    /// This view with the output directions spanned by the columns of `dirs` (outputs × r)
    /// taken out: its outputs are Q·out with Q = I − UUᵀ, U an orthonormal basis of `dirs`
    /// (a constant linear map, so every product stays exact). With `dirs` the head pose's
    /// derivatives ([`pose_directions`](Self::pose_directions)), a tracker on this view
    /// solves the controls with the pose re-fitted to first order (variable projection), so
    /// pose and expression are not traded against each other one round at a time.
    pub fn without(&self, dirs: &Mat<f64>) -> LandmarkRig<'a> {
        assert_eq!(dirs.nrows(), self.n_outputs(), "one row per output");
        let u = dirs.qr().compute_thin_Q();
        LandmarkRig {
            removed: Some(Arc::new(u)),
            basis: self.basis.clone(),
            inputs: self.inputs.clone(),
            set: self.set.clone(),
            camera: self.camera.clone(),
            ..*self
        }
    }
    /// Q·x for an output-space vector x (x itself when nothing is removed).
    pub fn remove(&self, mut x: Vec<f64>) -> Vec<f64> {
        if let Some(u) = &self.removed {
            let uw = linalg::matvec(u, &linalg::matvec_t(u, &x));
            x.iter_mut().zip(uw).for_each(|(a, b)| *a -= b);
        }
        x
    }
    /// Q·x for a borrowed x: x itself, uncopied, when nothing is removed (every landmark
    /// view but a pose-blind one), so the products' hot paths do not copy their cotangents.
    fn removed<'b>(&self, x: &'b [f64]) -> std::borrow::Cow<'b, [f64]> {
        match self.removed {
            None => std::borrow::Cow::Borrowed(x),
            Some(_) => std::borrow::Cow::Owned(self.remove(x.to_vec())),
        }
    }
    /// Q·J for an output-space matrix J (outputs × n).
    fn remove_rows(&self, j: Mat<f64>) -> Mat<f64> {
        match &self.removed {
            None => j,
            Some(u) => {
                let w = u.transpose() * &j;
                j - u.as_ref() * w
            }
        }
    }
    /// The derivatives of the 2D outputs (2K × 6) with respect to the head pose at `pose`
    /// ([`Pose`]: a rotation ω and a shift δt of the head in the rig's frame, x ↦
    /// exp([ω]×)·R·x + t + δt) with the controls `c` at θ. None in 3D.
    pub fn pose_directions(
        &self,
        c: &[f64],
        theta: &[f64],
        basis: Option<&LandmarkBasis>,
        pose: &Pose,
    ) -> Option<Mat<f64>> {
        let cam = self.camera.as_ref()?;
        let pts = self.points_of(c, theta, basis);
        let rows = self.pose_rows(cam, &pts, pose);
        Some(Mat::from_fn(rows.len(), 6, |i, j| rows[i].1[j]))
    }
    /// The landmark points (3K) at c, through the shared `basis` when there is one.
    fn points_of(&self, c: &[f64], theta: &[f64], basis: Option<&LandmarkBasis>) -> Vec<f64> {
        match basis {
            Some(b) => {
                let mut p = b.rest.clone();
                linalg::matvec_add(&b.jac, c, &mut p);
                p
            }
            None => self.points(c, theta),
        }
    }
    /// Per 2D output of the landmark points `pts` moved by `pose`: its value and its
    /// derivatives with respect to the pose's (ω, δt).
    fn pose_rows(&self, cam: &Camera, pts: &[f64], pose: &Pose) -> Vec<(f64, [f64; 6])> {
        let mut out = Vec::with_capacity(2 * self.set.len());
        for i in 0..self.set.len() {
            let x = [pts[3 * i], pts[3 * i + 1], pts[3 * i + 2]];
            let moved = pose.apply(x);
            let rx = [0, 1, 2].map(|d| moved[d] - pose.t[d]);
            let pr = cam.project_full(moved);
            for o in 0..2 {
                let j3 = pr.jac[o].map(|v| v * self.unit);
                // dX' = ω × (R x) + δt.
                let row = [
                    j3[1] * -rx[2] + j3[2] * rx[1],
                    j3[0] * rx[2] - j3[2] * rx[0],
                    -j3[0] * rx[1] + j3[1] * rx[0],
                    j3[0],
                    j3[1],
                    j3[2],
                ];
                out.push((pr.uv[o] * self.unit, row));
            }
        }
        out
    }
    /// The head pose that best explains 2D `target` (this rig's outputs) with the controls
    /// `c` at θ: Levenberg-Marquardt on the six pose parameters from `init`, over every
    /// landmark. The pose moves the head in the rig's frame before this view's camera.
    pub fn solve_pose(
        &self,
        c: &[f64],
        theta: &[f64],
        basis: Option<&LandmarkBasis>,
        target: &[f64],
        init: &Pose,
    ) -> Pose {
        self.solve_pose_counted(c, theta, basis, target, init).0
    }
    /// [`solve_pose`](Self::solve_pose) and the number of steps it took (0: `init` was
    /// already the best to a relative 1e-10 of the squared error).
    pub fn solve_pose_counted(
        &self,
        c: &[f64],
        theta: &[f64],
        basis: Option<&LandmarkBasis>,
        target: &[f64],
        init: &Pose,
    ) -> (Pose, usize) {
        let Some(cam) = &self.camera else {
            return (*init, 0);
        };
        let pts = self.points_of(c, theta, basis);
        let k = self.set.len();
        let x = |i: usize| [pts[3 * i], pts[3 * i + 1], pts[3 * i + 2]];
        let cost = |p: &Pose| -> f64 {
            (0..k)
                .map(|i| {
                    let uv = cam.project(p.apply(x(i)));
                    (0..2)
                        .map(|o| (uv[o] * self.unit - target[2 * i + o]).powi(2))
                        .sum::<f64>()
                })
                .sum()
        };
        let mut pose = *init;
        let mut f = cost(&pose);
        let mut mu = 1e-3;
        let mut steps = 0;
        for _ in 0..30 {
            let mut a = [[0.0; 6]; 6];
            let mut g = [0.0; 6];
            for (m, (uv, row)) in self.pose_rows(cam, &pts, &pose).into_iter().enumerate() {
                let r = uv - target[m];
                for p in 0..6 {
                    g[p] += row[p] * r;
                    for q in 0..6 {
                        a[p][q] += row[p] * row[q];
                    }
                }
            }
            let mut improved = false;
            for _ in 0..8 {
                let m = Mat::from_fn(6, 6, |p, q| {
                    a[p][q] + if p == q { mu * (a[p][p] + 1e-12) } else { 0.0 }
                });
                let rhs: Vec<f64> = g.iter().map(|v| -v).collect();
                let Some(step) = linalg::lu_solve(&m, &rhs) else {
                    break;
                };
                let cand = pose.updated([step[0], step[1], step[2]], [step[3], step[4], step[5]]);
                let fc = cost(&cand);
                if fc < f {
                    let rel = (f - fc) / f.max(1e-300);
                    pose = cand;
                    f = fc;
                    mu = (mu * 0.3).max(1e-9);
                    improved = rel > 1e-10;
                    steps += improved as usize;
                    break;
                }
                mu *= 10.0;
            }
            if !improved {
                break;
            }
        }
        (pose, steps)
    }
    /// The landmark set.
    pub fn set(&self) -> &LandmarkSet {
        &self.set
    }
    /// The camera (2D), or None (3D).
    pub fn camera(&self) -> Option<&Camera> {
        self.camera.as_ref()
    }
    /// The wrapped rig.
    pub fn inner(&self) -> &dyn Rig {
        self.inner
    }
    /// Output units per pixel (2D; 1 in 3D).
    pub fn unit(&self) -> f64 {
        self.unit
    }
    /// Values per landmark in the outputs: 2 or 3.
    pub fn dim(&self) -> usize {
        if self.camera.is_some() {
            2
        } else {
            3
        }
    }
    /// Detected landmarks (2D: pixels, K·2; 3D: points, K·3) as this rig's outputs.
    pub fn target_from_pixels(&self, frame: &[f64]) -> Vec<f64> {
        frame.iter().map(|x| x * self.unit).collect()
    }
    /// This rig's outputs as detected landmarks (2D: pixels).
    pub fn pixels_of(&self, out: &[f64]) -> Vec<f64> {
        out.iter().map(|x| x / self.unit).collect()
    }
    /// What this rig sees of a mesh of the wrapped rig (3V): its outputs for that geometry.
    pub fn observe(&self, mesh: &[f64]) -> Vec<f64> {
        let pts = self.set.gather(mesh);
        match &self.camera {
            None => pts,
            Some(cam) => (0..self.set.len())
                .flat_map(|k| {
                    let uv = cam.project([pts[3 * k], pts[3 * k + 1], pts[3 * k + 2]]);
                    [uv[0] * self.unit, uv[1] * self.unit]
                })
                .collect(),
        }
    }
    /// The projection's derivatives at the landmark points `pts` (3K), scaled to the outputs.
    fn projections(&self, cam: &Camera, pts: &[f64]) -> Vec<Projected> {
        (0..self.set.len())
            .map(|k| {
                let mut p = cam.project_full([pts[3 * k], pts[3 * k + 1], pts[3 * k + 2]]);
                for o in 0..2 {
                    p.uv[o] *= self.unit;
                    for i in 0..3 {
                        p.jac[o][i] *= self.unit;
                        for j in 0..3 {
                            p.hess[o][i][j] *= self.unit;
                        }
                    }
                }
                p
            })
            .collect()
    }
    /// The landmark points (3K) at (c, θ).
    fn points(&self, c: &[f64], theta: &[f64]) -> Vec<f64> {
        self.set.gather(&self.inner.eval(c, theta))
    }
    /// (∂out/∂pts)ᵀ r: an output-space vector (2K or 3K) to the landmark points (3K).
    fn pull_back(&self, proj: Option<&[Projected]>, r: &[f64]) -> Vec<f64> {
        match proj {
            None => r.to_vec(),
            Some(p) => p
                .iter()
                .enumerate()
                .flat_map(|(k, p)| {
                    [0, 1, 2].map(|i| p.jac[0][i] * r[2 * k] + p.jac[1][i] * r[2 * k + 1])
                })
                .collect(),
        }
    }
    /// (∂out/∂pts) d: landmark-point directions (3K) to outputs.
    fn push_forward(proj: Option<&[Projected]>, d: Vec<f64>) -> Vec<f64> {
        match proj {
            None => d,
            Some(p) => p
                .iter()
                .enumerate()
                .flat_map(|(k, p)| {
                    [0, 1].map(|o| (0..3).map(|i| p.jac[o][i] * d[3 * k + i]).sum::<f64>())
                })
                .collect(),
        }
    }
    /// Sᵀ of landmark vectors: a mesh-sized vector for the wrapped rig.
    fn to_mesh(&self, r3: &[f64]) -> Vec<f64> {
        let mut full = vec![0.0; self.inner.n_outputs()];
        self.set.scatter_add(r3, &mut full);
        full
    }
    /// q_k = Σ_a r_{k,a} ∇²π_a(X_k) w_k for landmark directions w (3K): the part of
    /// ∂/∂x[rᵀ(∂π/∂x)w] that comes from the projection's curvature.
    fn curvature_times(proj: &[Projected], r: &[f64], w: &[f64]) -> Vec<f64> {
        proj.iter()
            .enumerate()
            .flat_map(|(k, p)| {
                [0, 1, 2].map(|i| {
                    (0..2)
                        .map(|o| {
                            r[2 * k + o]
                                * (0..3).map(|j| p.hess[o][i][j] * w[3 * k + j]).sum::<f64>()
                        })
                        .sum::<f64>()
                })
            })
            .collect()
    }
    /// The projections at (c, θ) (None in 3D).
    fn proj_at(&self, c: &[f64], theta: &[f64]) -> Option<Vec<Projected>> {
        self.camera
            .as_ref()
            .map(|cam| self.projections(cam, &self.points(c, theta)))
    }
    /// An output cotangent `r` at (c, θ) as the wrapped rig's: Sᵀπᵀr (Sᵀr in 3D).
    fn cotangent_to_mesh(&self, c: &[f64], theta: &[f64], r: &[f64]) -> Vec<f64> {
        let proj = self.proj_at(c, theta);
        self.to_mesh(&self.pull_back(proj.as_deref(), &self.removed(r)))
    }
    /// A tangent `d` of the wrapped rig's outputs at (c, θ) as one of the landmarks: π S d.
    fn tangent_from_mesh(&self, c: &[f64], theta: &[f64], d: &[f64]) -> Vec<f64> {
        let proj = self.proj_at(c, theta);
        self.remove(Self::push_forward(proj.as_deref(), self.set.gather(d)))
    }
    /// The inner products' arguments of a pair term: λ' = Sᵀ(πᵀλ + q) and r' = Sᵀπᵀr.
    fn pair_to_mesh(
        &self,
        c: &[f64],
        theta: &[f64],
        lambda: &[f64],
        y: &[f64],
        r: &[f64],
    ) -> (Vec<f64>, Vec<f64>) {
        let (lambda, r) = (&self.removed(lambda), &self.removed(r));
        let proj = self.proj_at(c, theta);
        let mut l3 = self.pull_back(proj.as_deref(), lambda);
        if let Some(p) = &proj {
            let w = self.set.gather(&self.inner.jvp_c(c, theta, y));
            let q = Self::curvature_times(p, r, &w);
            linalg::axpy(1.0, &q, &mut l3);
        }
        let r3 = self.pull_back(proj.as_deref(), r);
        (self.to_mesh(&l3), self.to_mesh(&r3))
    }
}

impl Rig for LandmarkRig<'_> {
    fn inputs(&self) -> &Inputs {
        &self.inputs
    }
    fn inputs_mut(&mut self) -> &mut Inputs {
        Arc::make_mut(&mut self.inputs)
    }
    fn outputs(&self) -> Outputs<'_> {
        match self.camera {
            None => Outputs::vertices(3 * self.set.len(), None),
            Some(_) => Outputs {
                len: 2 * self.set.len(),
                kind: OutputKind::Generic,
                points: self.set.len(),
                topology: None,
            },
        }
    }
    fn framework(&self) -> Framework {
        self.inner.framework()
    }
    fn eval_into(&self, c: &[f64], theta: &[f64], out: &mut [f64]) {
        out.copy_from_slice(&self.remove(self.observe(&self.inner.eval(c, theta))));
    }
    fn vjp_c(&self, c: &[f64], theta: &[f64], r: &[f64]) -> Vec<f64> {
        self.inner
            .vjp_c(c, theta, &self.cotangent_to_mesh(c, theta, r))
    }
    fn jvp_c(&self, c: &[f64], theta: &[f64], dc: &[f64]) -> Vec<f64> {
        self.tangent_from_mesh(c, theta, &self.inner.jvp_c(c, theta, dc))
    }
    fn vjp_theta(
        &self,
        c: &[f64],
        theta: &[f64],
        lambda: &[f64],
        subset: Option<&ParamSubset>,
    ) -> Vec<f64> {
        let l = self.cotangent_to_mesh(c, theta, lambda);
        self.inner.vjp_theta(c, theta, &l, subset)
    }
    fn jvp_theta(&self, c: &[f64], theta: &[f64], dtheta: &[f64]) -> Vec<f64> {
        self.tangent_from_mesh(c, theta, &self.inner.jvp_theta(c, theta, dtheta))
    }
    /// ∂/∂θ[rᵀ(∂out/∂c)y] = the wrapped rig's mixed product with r' = Sᵀπᵀr, plus (with a
    /// camera) its (∂R/∂θ)ᵀ of the projection's curvature term Sᵀq: the pair product of
    /// [`pair_to_mesh`](Self::pair_to_mesh) with λ = 0.
    fn vjp_theta_mixed(
        &self,
        c: &[f64],
        theta: &[f64],
        y: &[f64],
        r: &[f64],
        subset: Option<&ParamSubset>,
    ) -> Vec<f64> {
        if self.camera.is_none() {
            return self.inner.vjp_theta_mixed(
                c,
                theta,
                y,
                &self.to_mesh(&self.removed(r)),
                subset,
            );
        }
        let (l, rr) = self.pair_to_mesh(c, theta, &vec![0.0; r.len()], y, r);
        self.inner.vjp_theta_pair(c, theta, &l, y, &rr, subset)
    }
    fn control_param_blocks(&self, j: usize) -> ParamSubset {
        self.inner.control_param_blocks(j)
    }
    fn curvature(&self) -> Curvature<'_> {
        match (self.camera.is_some(), self.inner.curvature()) {
            (false, Curvature::Affine) => Curvature::Affine,
            (_, Curvature::Unavailable(why)) => Curvature::Unavailable(why),
            _ => Curvature::Exact(self),
        }
    }
    fn length_params(&self) -> ParamSubset {
        self.inner.length_params()
    }
    fn capabilities(&self) -> Capabilities<'_> {
        Capabilities {
            fast: Some(self),
            calibration: None,
            any: None,
        }
    }
}

impl ResidualCurvature for LandmarkRig<'_> {
    /// Σ_m r_m ∇²_c out_m = Σ_k J_kᵀ(Σ_a r_{k,a}∇²π_a)J_k + the wrapped rig's curvature of
    /// r' = Sᵀπᵀr (J_k: the landmark's rows of ∂R/∂c).
    fn residual_hessian_c(&self, c: &[f64], theta: &[f64], r: &[f64]) -> Mat<f64> {
        let r = &self.removed(r);
        let proj = self.proj_at(c, theta);
        let r3 = self.pull_back(proj.as_deref(), r);
        let mut h = self.inner.residual_hessian_c(c, theta, &self.to_mesh(&r3));
        if let Some(p) = &proj {
            let jl = self.set.gather_rows(&self.inner.jacobian_c(c, theta));
            add_projection_curvature(&mut h, p, &jl, r);
        }
        h
    }
}

/// Adds Σ_k J_kᵀ W_k J_k, W_k = Σ_a r_{k,a} ∇²π_a, to `h` (J: the 3K×n landmark Jacobian).
fn add_projection_curvature(h: &mut Mat<f64>, proj: &[Projected], jl: &Mat<f64>, r: &[f64]) {
    let n = jl.ncols();
    for (k, p) in proj.iter().enumerate() {
        let mut w = [[0.0; 3]; 3];
        for (i, wi) in w.iter_mut().enumerate() {
            for (j, wij) in wi.iter_mut().enumerate() {
                *wij = r[2 * k] * p.hess[0][i][j] + r[2 * k + 1] * p.hess[1][i][j];
            }
        }
        // W J_k (3×n), then J_kᵀ (W J_k).
        let mut wj = [vec![0.0; n], vec![0.0; n], vec![0.0; n]];
        for (i, row) in wj.iter_mut().enumerate() {
            for (col, x) in row.iter_mut().enumerate() {
                *x = (0..3).map(|j| w[i][j] * jl[(3 * k + j, col)]).sum();
            }
        }
        for a in 0..n {
            for b in 0..n {
                h[(a, b)] += (0..3).map(|i| jl[(3 * k + i, a)] * wj[i][b]).sum::<f64>();
            }
        }
    }
}

impl FastProducts for LandmarkRig<'_> {
    fn jacobian_c(&self, c: &[f64], theta: &[f64]) -> Mat<f64> {
        let jl = self.set.gather_rows(&self.inner.jacobian_c(c, theta));
        self.remove_rows(match self.proj_at(c, theta) {
            None => jl,
            Some(p) => project_rows(&p, &jl),
        })
    }
    fn fix_theta<'b>(&'b self, theta: &'b [f64]) -> Option<Box<dyn FixedRig + 'b>> {
        let basis = match &self.basis {
            Some(b) if b.fingerprint == theta_fingerprint(theta) => b.clone(),
            _ => self.basis(theta)?,
        };
        Some(Box::new(FixedLandmarks { basis, rig: self }))
    }
    fn vjp_theta_pair(
        &self,
        c: &[f64],
        theta: &[f64],
        lambda: &[f64],
        y: &[f64],
        r: &[f64],
        subset: Option<&ParamSubset>,
    ) -> Vec<f64> {
        let (l, rr) = self.pair_to_mesh(c, theta, lambda, y, r);
        self.inner.vjp_theta_pair(c, theta, &l, y, &rr, subset)
    }
    fn vjp_theta_pair_sum(
        &self,
        theta: &[f64],
        terms: &[PairTerm<'_>],
        to: &ParamSubset,
        out: &mut [f64],
    ) {
        use rayon::prelude::*;
        let mesh: Vec<(Vec<f64>, Vec<f64>)> = terms
            .par_iter()
            .map(|t| self.pair_to_mesh(t.c, theta, t.lambda, t.y, t.r))
            .collect();
        let inner: Vec<PairTerm> = terms
            .iter()
            .zip(&mesh)
            .map(|(t, (l, r))| PairTerm { lambda: l, r, ..*t })
            .collect();
        self.inner.vjp_theta_pair_sum(theta, &inner, to, out)
    }
    fn active_param_blocks(&self, c: &[f64]) -> ParamSubset {
        self.inner.active_param_blocks(c)
    }
}

/// ∂π/∂x times the landmark rows: (2K × n) from (3K × n).
fn project_rows(proj: &[Projected], jl: &Mat<f64>) -> Mat<f64> {
    Mat::from_fn(2 * proj.len(), jl.ncols(), |row, col| {
        let (k, o) = (row / 2, row % 2);
        (0..3)
            .map(|i| proj[k].jac[o][i] * jl[(3 * k + i, col)])
            .sum()
    })
}

/// A [`LandmarkRig`] of an affine rig at one θ: the landmark rows of R(0) and ∂R/∂c, so
/// every product costs O(K·n), never a pass over the mesh.
struct FixedLandmarks<'a> {
    rig: &'a LandmarkRig<'a>,
    basis: Arc<LandmarkBasis>,
}

impl FixedLandmarks<'_> {
    fn points(&self, c: &[f64]) -> Vec<f64> {
        let mut p = self.basis.rest.clone();
        linalg::matvec_add(&self.basis.jac, c, &mut p);
        p
    }
    fn proj(&self, c: &[f64]) -> Option<Vec<Projected>> {
        self.rig
            .camera
            .as_ref()
            .map(|cam| self.rig.projections(cam, &self.points(c)))
    }
}

impl FixedRig for FixedLandmarks<'_> {
    fn eval(&self, c: &[f64]) -> Vec<f64> {
        let pts = self.points(c);
        self.rig.remove(match &self.proj(c) {
            None => pts,
            Some(p) => p.iter().flat_map(|p| p.uv).collect(),
        })
    }
    fn vjp_c(&self, c: &[f64], r: &[f64]) -> Vec<f64> {
        let r = self.rig.removed(r);
        let r3 = self.rig.pull_back(self.proj(c).as_deref(), &r);
        linalg::matvec_t(&self.basis.jac, &r3)
    }
    fn jvp_c(&self, c: &[f64], dc: &[f64]) -> Vec<f64> {
        self.rig.remove(LandmarkRig::push_forward(
            self.proj(c).as_deref(),
            linalg::matvec(&self.basis.jac, dc),
        ))
    }
    fn residual_hessian_c(&self, c: &[f64], r: &[f64]) -> Option<Mat<f64>> {
        let r = &self.rig.removed(r);
        let n = self.basis.jac.ncols();
        let mut h = Mat::<f64>::zeros(n, n);
        if let Some(p) = self.proj(c) {
            add_projection_curvature(&mut h, &p, &self.basis.jac, r);
        }
        Some(h)
    }
    fn gauss_newton(&self, c: &[f64]) -> Mat<f64> {
        linalg::gram(&self.rig.remove_rows(match self.proj(c) {
            None => self.basis.jac.clone(),
            Some(p) => project_rows(&p, &self.basis.jac),
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rig::check::check_rig;

    fn camera() -> Camera {
        let mut cam = Camera::frontal([0.0, 0.0, 0.0], 40.0, 1200.0, [1280.0, 720.0]);
        // A slight turn and real lens distortion.
        let (s, co) = (0.2f64.sin(), 0.2f64.cos());
        let turn = [[co, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, co]];
        let r0 = cam.r;
        for i in 0..3 {
            for j in 0..3 {
                cam.r[i][j] = (0..3).map(|m| r0[i][m] * turn[m][j]).sum();
            }
        }
        cam.dist = [0.08, -0.2, 0.001, -0.002, 0.05];
        cam
    }

    #[test]
    fn projection_derivatives_match_finite_differences() {
        let cam = camera();
        let x = [1.3, -2.1, 3.0];
        let p = cam.project_full(x);
        let h = 1e-5;
        for i in 0..3 {
            let (mut a, mut b) = (x, x);
            a[i] += h;
            b[i] -= h;
            let (pa, pb) = (cam.project_full(a), cam.project_full(b));
            for o in 0..2 {
                let fd = (pa.uv[o] - pb.uv[o]) / (2.0 * h);
                assert!(
                    (fd - p.jac[o][i]).abs() < 1e-5 * (1.0 + fd.abs()),
                    "jac {o} {i}"
                );
                for j in 0..3 {
                    let fd = (pa.jac[o][j] - pb.jac[o][j]) / (2.0 * h);
                    let an = p.hess[o][i][j];
                    assert!(
                        (fd - an).abs() < 1e-5 * (1.0 + fd.abs()),
                        "hess {o} {i} {j}: {fd} vs {an}"
                    );
                }
            }
        }
    }

    #[test]
    fn every_product_of_a_landmark_rig_checks_in_3d_and_2d() {
        let rig = crate::rig::demo::demo_rig();
        let theta = rig.params().to_vec();
        let set = LandmarkSet::spread(&rig, &theta, 20);
        let n = rig.n_controls();
        let c: Vec<f64> = (0..n)
            .map(|j| 0.1 + 0.3 * ((j * 7 % 5) as f64) / 5.0)
            .collect();
        for cam in [None, Some(camera())] {
            let lr = LandmarkRig::new(&rig, &theta, set.clone(), cam).unwrap();
            let rep = check_rig(&lr, &c, &theta, 1e-6, 3, 5);
            assert!(rep.max() < 1e-5, "{rep:?}");
        }
    }

    #[test]
    fn a_landmark_rig_of_a_joint_rig_checks() {
        let mut rig =
            crate::synth::joint::synth_joint_rig(crate::synth::joint::SynthJointOptions::small(3))
                .unwrap();
        rig.set_output(crate::rig::JointOutput::Vertices).unwrap();
        let theta = rig.params().to_vec();
        let set = LandmarkSet::spread(&rig, &theta, 12);
        let n = rig.n_controls();
        let c: Vec<f64> = (0..n).map(|j| 0.2 + 0.1 * (j % 4) as f64).collect();
        let rest = rig.rest(&theta);
        let center =
            [0, 1, 2].map(|d| rest.iter().skip(d).step_by(3).sum::<f64>() / rig.n_points() as f64);
        let cam = Camera::frontal(center, 30.0, 900.0, [640.0, 480.0]);
        let lr = LandmarkRig::new(&rig, &theta, set, Some(cam)).unwrap();
        let rep = check_rig(&lr, &c, &theta, 1e-6, 2, 7);
        assert!(rep.max() < 1e-5, "{rep:?}");
    }

    #[test]
    fn a_head_pose_is_recovered_from_pixels_and_a_posed_view_checks() {
        let rig = crate::rig::demo::demo_rig();
        let theta = rig.params().to_vec();
        let (set, cam) = crate::synth::view::default_view(&rig, &theta, None);
        let lr = LandmarkRig::new(&rig, &theta, set, Some(cam)).unwrap();
        let basis = lr.basis(&theta);
        let truth = Pose::IDENTITY.updated([0.05, -0.12, 0.03], [0.4, -0.3, 0.8]);
        let n = rig.n_controls();
        let c: Vec<f64> = (0..n).map(|j| if j % 4 == 0 { 0.5 } else { 0.0 }).collect();
        let posed = lr.posed(&truth, basis.as_ref());
        let target = posed.eval(&c, &theta);
        let got = lr.solve_pose(&c, &theta, basis.as_deref(), &target, &Pose::IDENTITY);
        for i in 0..3 {
            assert!((got.t[i] - truth.t[i]).abs() < 1e-6, "{got:?} vs {truth:?}");
            for j in 0..3 {
                assert!((got.r[i][j] - truth.r[i][j]).abs() < 1e-8);
            }
        }
        // The posed view's fixed form (the shared basis) agrees with its plain products.
        let rep = check_rig(&posed, &c, &theta, 1e-6, 2, 9);
        assert!(rep.max() < 1e-5, "{rep:?}");
        // So does the posed view without the pose's directions, whose outputs are blind to
        // a small change of the pose.
        let dirs = lr
            .pose_directions(&c, &theta, basis.as_deref(), &truth)
            .unwrap();
        let blind = posed.without(&dirs);
        let rep = check_rig(&blind, &c, &theta, 1e-6, 2, 9);
        assert!(rep.max() < 1e-5, "{rep:?}");
        let nudged = lr.posed(
            &truth.updated([1e-6, 0.0, -1e-6], [0.0, 1e-6, 0.0]),
            basis.as_ref(),
        );
        let moved = linalg::sub(&nudged.eval(&c, &theta), &target);
        let seen = linalg::sub(
            &blind.remove(nudged.eval(&c, &theta)),
            &blind.eval(&c, &theta),
        );
        assert!(linalg::norm(&moved) > 1e-6, "the nudge moves the landmarks");
        assert!(
            linalg::norm(&seen) < 1e-4 * linalg::norm(&moved),
            "{} vs {}",
            linalg::norm(&seen),
            linalg::norm(&moved)
        );
    }

    #[test]
    fn bad_cameras_and_sets_are_refused_with_the_culprit() {
        let rig = crate::rig::demo::demo_rig();
        let theta = rig.params().to_vec();
        let set = LandmarkSet::from_vertices("t", &[0, 1, 2]);
        let mut cam = camera();
        cam.k[1][1] = 0.0;
        let e = LandmarkRig::new(&rig, &theta, set.clone(), Some(cam))
            .err()
            .unwrap();
        assert!(e.to_string().contains("not invertible"), "{e}");
        // A distortion far beyond any lens's (the projection would overflow to NaN).
        let mut cam = camera();
        cam.dist = [1e300, 0.0, 0.0, 0.0, 0.0];
        let e = LandmarkRig::new(&rig, &theta, set.clone(), Some(cam))
            .err()
            .unwrap();
        assert!(
            e.to_string().contains("distortion coefficient is 1e300"),
            "{e}"
        );
        // Behind: the camera looks away from the face.
        let mut cam = camera();
        cam.t[2] = -cam.t[2] - 100.0;
        let e = LandmarkRig::new(&rig, &theta, set.clone(), Some(cam))
            .err()
            .unwrap();
        assert!(e.to_string().contains("behind the camera"), "{e}");
        let bad = LandmarkSet::from_vertices("t", &[0, rig.n_points() as u32]);
        let e = LandmarkRig::new(&rig, &theta, bad, None).err().unwrap();
        assert!(e.to_string().contains("landmark 1 uses vertex"), "{e}");
    }
}
