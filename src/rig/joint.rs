//! `JointRig`: a MetaHuman-style joint rig (Section 5.1).
//!
//! Raw controls c (n, each primary or "tweaker") → pose-space-deformation (PSD) controls
//! p = [c; combination activations] → joint DOFs q = q_rest + J·p with J sparse (CSC) →
//! outputs: either the DOFs themselves ([`JointOutput::Dofs`], as the paper's implementation
//! does) or skinned vertices ([`JointOutput::Vertices`], linear blend skinning of a rest mesh).
//!
//! Conventions (documented once, used everywhere):
//! - a combination activation is the product of its raw controls clamped to [0, 1]; where the
//!   clamp is active its derivative is taken as 0 (raw PSD columns are the controls themselves,
//!   unclamped — the controls carry their own bounds);
//! - 9 DOFs per joint, in the order `[tx, ty, tz, rx, ry, rz, sx, sy, sz]`: translation,
//!   small Euler angles in radians with R = Rz(rz)·Ry(ry)·Rx(rx), and **log-scales**
//!   (S = diag(exp(sx), exp(sy), exp(sz)), so 0 is the rest scale);
//! - joint k at rest position p_k moves a point x to p_k + t_k + R_k S_k (x − p_k), i.e. the
//!   3×4 affine A_k = [R_k S_k | p_k + t_k − R_k S_k p_k]; a skinned vertex is Σ w A_k x̃;
//! - θ = the nonzeros of J in column order (CSC), so PSD column i owns the contiguous θ block
//!   `col_ptr[i]..col_ptr[i+1]` — the per-expression subsets of Section 5.1 are unions of them.
//!
//! Every derivative is analytic: the rig is linear in θ, multilinear in c through the PSD
//! layer, and (for skinned output) smooth in q through A_k(q_k), whose first and second
//! derivatives are formed in closed form ([`affine_deriv`]).

use super::{OutputKind, ParamSubset, Rig, Topology};
use crate::error::{Error, Result};
use faer::Mat;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use std::ops::Range;

/// Number of DOFs per joint: translation xyz, Euler rotation xyz, log-scale xyz.
pub const DOFS_PER_JOINT: usize = 9;

/// What a [`JointRig`] outputs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum JointOutput {
    /// The joint DOFs q (M = 9·joints), as in Section 5.1's implementation.
    Dofs,
    /// Linear-blend-skinned vertices of the rest mesh (M = 3·V).
    Vertices,
}

type M3 = [[f64; 3]; 3];
/// A 3×4 affine transform, row-major: entry (r, c) at `4r + c`.
type Aff = [f64; 12];

fn m3_mul(a: &M3, b: &M3) -> M3 {
    let mut o = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            o[i][j] = a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j];
        }
    }
    o
}

/// k-th derivative (k ≤ 2) of the elementary rotation about `axis` by angle `a`.
fn rot_factor(axis: usize, a: f64, k: u8) -> M3 {
    let (s, c) = a.sin_cos();
    // Derivatives of (cos, sin) and of the constant 1.
    let (dc, ds, one) = match k {
        0 => (c, s, 1.0),
        1 => (-s, c, 0.0),
        2 => (-c, -s, 0.0),
        _ => (s, -c, 0.0),
    };
    match axis {
        0 => [[one, 0.0, 0.0], [0.0, dc, -ds], [0.0, ds, dc]],
        1 => [[dc, 0.0, ds], [0.0, one, 0.0], [-ds, 0.0, dc]],
        _ => [[dc, -ds, 0.0], [ds, dc, 0.0], [0.0, 0.0, one]],
    }
}

/// Derivative of the 3×4 affine A(q) of one joint (rest position `p`) with respect to the
/// DOFs listed in `idx` (0, 1 or 2 of them, repeats allowed): A itself, ∂A/∂q_a, ∂²A/∂q_a∂q_b.
pub fn affine_deriv(q: &[f64], p: &[f64; 3], idx: &[usize]) -> [f64; 12] {
    let mut out = [0.0; 12];
    if idx.iter().any(|&a| a < 3) {
        if idx.len() == 1 {
            out[4 * idx[0] + 3] = 1.0;
        }
        return out;
    }
    let mut counts = [0u8; 6];
    for &a in idx {
        counts[a - 3] += 1;
    }
    // Scale part: derivative of diag(exp(s)) — zero if two different scales are involved.
    let scale_axes: Vec<usize> = (0..3).filter(|&i| counts[3 + i] > 0).collect();
    if scale_axes.len() > 1 {
        return out;
    }
    let mut sdiag = [q[6].exp(), q[7].exp(), q[8].exp()];
    if let Some(&i) = scale_axes.first() {
        for (k, d) in sdiag.iter_mut().enumerate() {
            if k != i {
                *d = 0.0;
            }
        }
    }
    let rz = rot_factor(2, q[5], counts[2]);
    let ry = rot_factor(1, q[4], counts[1]);
    let rx = rot_factor(0, q[3], counts[0]);
    let r = m3_mul(&m3_mul(&rz, &ry), &rx);
    for i in 0..3 {
        let mut mp = 0.0;
        for j in 0..3 {
            let m = r[i][j] * sdiag[j];
            out[4 * i + j] = m;
            mp += m * p[j];
        }
        out[4 * i + 3] = if idx.is_empty() {
            p[i] + q[i] - mp
        } else {
            -mp
        };
    }
    out
}

fn dot12(a: &Aff, b: &Aff) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Linear-blend-skinning data: a rest mesh and per-vertex (joint, weight) influences.
#[derive(Clone, Debug)]
struct Skin {
    rest: Vec<f64>,
    influences: Vec<Vec<(u32, f64)>>,
    /// Inverse lists: per joint, (vertex, weight), vertices ascending.
    by_joint: Vec<Vec<(u32, f64)>>,
}

/// A joint rig. See the module docs.
#[derive(Clone, Debug)]
pub struct JointRig {
    names: Vec<String>,
    tweaker: Vec<bool>,
    bounds: Vec<(f64, f64)>,
    /// Raw controls of each PSD column (one for the raw columns, ≥ 2 for combinations).
    psd_ctrl: Vec<Vec<usize>>,
    /// Per raw control, the PSD columns whose activation depends on it.
    control_cols: Vec<Vec<usize>>,
    joint_rest: Vec<[f64; 3]>,
    q_rest: Vec<f64>,
    col_ptr: Vec<usize>,
    row_idx: Vec<u32>,
    theta: Vec<f64>,
    output: JointOutput,
    skin: Option<Skin>,
    topology: Option<Topology>,
}

/// A raw control of a [`JointRig`].
#[derive(Clone, Debug, PartialEq)]
pub struct JointControl {
    /// Name (unique).
    pub name: String,
    /// True for a "tweaker" control, false for a primary one (Section 5.1: 97 + 77).
    pub tweaker: bool,
}

/// The sparse joint matrix J (9·joints × PSD controls) in compressed-column form.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct JointMatrix {
    /// Column pointers (PSD controls + 1), starting at 0, non-decreasing.
    pub col_ptr: Vec<usize>,
    /// Row (DOF) index of each nonzero, strictly increasing within a column.
    pub row_idx: Vec<u32>,
    /// Values of the nonzeros (these are θ).
    pub values: Vec<f64>,
}

impl JointRig {
    /// A joint rig (Section 5.1) from its raw controls, its combinations (each a set of ≥ 2
    /// distinct raw-control indices; PSD column n + k), the rest positions of the joints and
    /// the joint matrix J (9·joints rows, n + combinations columns). Rest DOFs are zero;
    /// controls are bounded to [0, 1]; the output is [`JointOutput::Dofs`].
    pub fn new(
        controls: Vec<JointControl>,
        combinations: Vec<Vec<usize>>,
        joint_rest: Vec<[f64; 3]>,
        matrix: JointMatrix,
    ) -> Result<Self> {
        let n = controls.len();
        let mut names: Vec<String> = Vec::with_capacity(n);
        for c in &controls {
            if names.contains(&c.name) {
                return Err(Error::invalid(format!(
                    "duplicate control name `{}`",
                    c.name
                )));
            }
            names.push(c.name.clone());
        }
        let tweaker = controls.iter().map(|c| c.tweaker).collect();
        let mut psd_ctrl: Vec<Vec<usize>> = (0..n).map(|j| vec![j]).collect();
        for (k, combo) in combinations.into_iter().enumerate() {
            let mut s = combo.clone();
            s.sort_unstable();
            s.dedup();
            if s.len() < 2 || s.len() != combo.len() || s.iter().any(|&i| i >= n) {
                return Err(Error::invalid(format!(
                    "combination {k}: needs at least two distinct controls below {n}, got {combo:?}"
                )));
            }
            psd_ctrl.push(s);
        }
        let n_psd = psd_ctrl.len();
        let nj = joint_rest.len();
        let m = DOFS_PER_JOINT * nj;
        let JointMatrix {
            col_ptr,
            row_idx,
            values,
        } = matrix;
        if col_ptr.len() != n_psd + 1 {
            return Err(Error::shape(
                "joint matrix col_ptr",
                format!("{} entries (PSD controls + 1)", n_psd + 1),
                col_ptr.len(),
            ));
        }
        if col_ptr[0] != 0 || col_ptr.windows(2).any(|w| w[0] > w[1]) {
            return Err(Error::invalid(
                "joint matrix col_ptr must start at 0 and be non-decreasing",
            ));
        }
        let nnz = col_ptr[n_psd];
        if row_idx.len() != nnz {
            return Err(Error::shape("joint matrix row_idx", nnz, row_idx.len()));
        }
        if values.len() != nnz {
            return Err(Error::shape("joint matrix values", nnz, values.len()));
        }
        for i in 0..n_psd {
            let rows = &row_idx[col_ptr[i]..col_ptr[i + 1]];
            if rows.windows(2).any(|w| w[0] >= w[1]) {
                return Err(Error::invalid(format!(
                    "joint matrix column {i}: row indices must be strictly increasing"
                )));
            }
            if let Some(&r) = rows.last() {
                if r as usize >= m {
                    return Err(Error::invalid(format!(
                        "joint matrix column {i}: row {r} out of range (9·{nj} = {m} DOFs)"
                    )));
                }
            }
        }
        if values.iter().any(|v| !v.is_finite()) {
            return Err(Error::invalid("joint matrix values must be finite"));
        }
        let mut control_cols = vec![Vec::new(); n];
        for (i, s) in psd_ctrl.iter().enumerate() {
            for &j in s {
                control_cols[j].push(i);
            }
        }
        Ok(JointRig {
            names,
            tweaker,
            bounds: vec![(0.0, 1.0); n],
            psd_ctrl,
            control_cols,
            joint_rest,
            q_rest: vec![0.0; m],
            col_ptr,
            row_idx,
            theta: values,
            output: JointOutput::Dofs,
            skin: None,
            topology: None,
        })
    }

    /// Attaches a rest mesh (3·V coordinates) skinned by at most 4 (joint, weight) influences
    /// per vertex, and optional topology. Does not change the output ([`Self::set_output`]).
    pub fn set_skin(
        &mut self,
        rest: Vec<f64>,
        influences: Vec<Vec<(u32, f64)>>,
        topology: Option<Topology>,
    ) -> Result<()> {
        if rest.len() % 3 != 0 {
            return Err(Error::shape(
                "skin rest vertices",
                "a multiple of 3 coordinates",
                rest.len(),
            ));
        }
        let nv = rest.len() / 3;
        if influences.len() != nv {
            return Err(Error::shape("skin influences", nv, influences.len()));
        }
        let nj = self.n_joints();
        let mut by_joint = vec![Vec::new(); nj];
        for (v, inf) in influences.iter().enumerate() {
            if inf.len() > 4 {
                return Err(Error::invalid(format!(
                    "skin: vertex {v} has {} influences, at most 4 are allowed",
                    inf.len()
                )));
            }
            for &(k, w) in inf {
                if k as usize >= nj || !w.is_finite() {
                    return Err(Error::invalid(format!(
                        "skin: vertex {v} has influence ({k}, {w}); the rig has {nj} joints"
                    )));
                }
                by_joint[k as usize].push((v as u32, w));
            }
        }
        self.skin = Some(Skin {
            rest,
            influences,
            by_joint,
        });
        self.topology = topology;
        Ok(())
    }
    /// Selects the output; [`JointOutput::Vertices`] needs a skin ([`Self::set_skin`]).
    pub fn set_output(&mut self, output: JointOutput) -> Result<()> {
        if output == JointOutput::Vertices && self.skin.is_none() {
            return Err(Error::invalid(
                "joint rig: vertex output needs a skinned mesh (set_skin)",
            ));
        }
        self.output = output;
        Ok(())
    }
    /// The selected output.
    pub fn output(&self) -> JointOutput {
        self.output
    }
    /// Sets the rest DOFs q_rest (9·joints).
    pub fn set_rest_dofs(&mut self, q_rest: Vec<f64>) -> Result<()> {
        if q_rest.len() != self.q_rest.len() {
            return Err(Error::shape("rest DOFs", self.q_rest.len(), q_rest.len()));
        }
        self.q_rest = q_rest;
        Ok(())
    }
    /// Sets the control bounds.
    pub fn set_bounds(&mut self, bounds: Vec<(f64, f64)>) -> Result<()> {
        if bounds.len() != self.names.len() {
            return Err(Error::shape("bounds", self.names.len(), bounds.len()));
        }
        if bounds
            .iter()
            .any(|b| b.0.partial_cmp(&b.1).is_none_or(|o| o.is_gt()))
        {
            return Err(Error::invalid("bounds: lower must not exceed upper"));
        }
        self.bounds = bounds;
        Ok(())
    }
    /// True when raw control `j` is a tweaker (Section 5.1).
    pub fn is_tweaker(&self, j: usize) -> bool {
        self.tweaker[j]
    }
    /// Number of primary (non-tweaker) controls.
    pub fn n_primary(&self) -> usize {
        self.tweaker.iter().filter(|t| !**t).count()
    }
    /// Number of tweaker controls.
    pub fn n_tweakers(&self) -> usize {
        self.tweaker.iter().filter(|t| **t).count()
    }
    /// Number of PSD controls (raw controls + combinations).
    pub fn n_psd(&self) -> usize {
        self.psd_ctrl.len()
    }
    /// Raw controls whose product drives PSD column `i`.
    pub fn psd_controls(&self, i: usize) -> &[usize] {
        &self.psd_ctrl[i]
    }
    /// Number of joints.
    pub fn n_joints(&self) -> usize {
        self.joint_rest.len()
    }
    /// Rest positions of the joints.
    pub fn joint_rest(&self) -> &[[f64; 3]] {
        &self.joint_rest
    }
    /// Number of nonzeros of J (= P).
    pub fn nnz(&self) -> usize {
        self.theta.len()
    }
    /// Column pointers of J (CSC).
    pub fn col_ptr(&self) -> &[usize] {
        &self.col_ptr
    }
    /// Row indices of J's nonzeros (CSC).
    pub fn row_idx(&self) -> &[u32] {
        &self.row_idx
    }
    /// θ range of PSD column `i`.
    pub fn column_range(&self, i: usize) -> Range<usize> {
        self.col_ptr[i]..self.col_ptr[i + 1]
    }
    /// Number of skinned vertices (0 without a skin).
    pub fn n_vertices(&self) -> usize {
        self.skin.as_ref().map_or(0, |s| s.rest.len() / 3)
    }
    /// The rest mesh (3·V), if skinned.
    pub fn rest_vertices(&self) -> Option<&[f64]> {
        self.skin.as_ref().map(|s| s.rest.as_slice())
    }
    /// Per-vertex skinning influences, if skinned.
    pub fn influences(&self) -> Option<&[Vec<(u32, f64)>]> {
        self.skin.as_ref().map(|s| s.influences.as_slice())
    }
    /// Scales the rig's geometry by `s` (a change of length unit): joint positions, the skin's
    /// rest mesh, and the translation DOFs (rest and the rows tx, ty, tz of J); rotations and
    /// log-scales are unitless. Afterwards R(c; θ) = s·R_before(c; θ_before) for vertex output.
    pub fn scale_units(&mut self, s: f64) -> Result<()> {
        if !(s.is_finite() && s > 0.0) {
            return Err(Error::invalid(format!(
                "joint rig unit scale {s}: expected a finite factor > 0"
            )));
        }
        for p in self.joint_rest.iter_mut().flatten() {
            *p *= s;
        }
        for (i, q) in self.q_rest.iter_mut().enumerate() {
            if i % DOFS_PER_JOINT < 3 {
                *q *= s;
            }
        }
        for (t, &r) in self.theta.iter_mut().zip(&self.row_idx) {
            if r as usize % DOFS_PER_JOINT < 3 {
                *t *= s;
            }
        }
        if let Some(skin) = self.skin.as_mut() {
            skin.rest.iter_mut().for_each(|x| *x *= s);
        }
        Ok(())
    }
    /// The rest DOFs q_rest (9·joints).
    pub fn rest_dofs(&self) -> &[f64] {
        &self.q_rest
    }
    /// The skinned mesh's topology, whatever the selected output ([`Rig::topology`] gives it
    /// only for vertex output).
    pub fn skin_topology(&self) -> Option<&Topology> {
        self.topology.as_ref()
    }
    /// The combinations: raw controls of PSD columns n, n+1, … (each ≥ 2 controls).
    pub fn combinations(&self) -> Vec<Vec<usize>> {
        self.psd_ctrl[self.names.len()..].to_vec()
    }

    /// PSD activations p(c) (Section 5.1): raw controls, then clamped products.
    pub fn psd(&self, c: &[f64]) -> Vec<f64> {
        (0..self.psd_ctrl.len())
            .map(|i| self.psd_value(i, c))
            .collect()
    }
    fn psd_value(&self, i: usize, c: &[f64]) -> f64 {
        let s = &self.psd_ctrl[i];
        if s.len() == 1 {
            c[s[0]]
        } else {
            s.iter().map(|&j| c[j]).product::<f64>().clamp(0.0, 1.0)
        }
    }
    /// False where the clamp of a combination is active (derivatives 0 there).
    fn psd_live(&self, i: usize, c: &[f64]) -> bool {
        let s = &self.psd_ctrl[i];
        if s.len() == 1 {
            return true;
        }
        let p: f64 = s.iter().map(|&j| c[j]).product();
        (0.0..=1.0).contains(&p)
    }
    /// ∂p_i/∂c_j.
    fn dpsd(&self, i: usize, j: usize, c: &[f64]) -> f64 {
        let s = &self.psd_ctrl[i];
        if !s.contains(&j) || !self.psd_live(i, c) {
            return 0.0;
        }
        s.iter().filter(|&&k| k != j).map(|&k| c[k]).product()
    }
    /// ∂²p_i/∂c_a∂c_b.
    fn d2psd(&self, i: usize, a: usize, b: usize, c: &[f64]) -> f64 {
        let s = &self.psd_ctrl[i];
        if a == b || !s.contains(&a) || !s.contains(&b) || !self.psd_live(i, c) {
            return 0.0;
        }
        s.iter()
            .filter(|&&k| k != a && k != b)
            .map(|&k| c[k])
            .product()
    }
    /// Joint DOFs q = q_rest + J·p(c) (Section 5.1).
    pub fn dofs(&self, c: &[f64], theta: &[f64]) -> Vec<f64> {
        let p = self.psd(c);
        let mut q = self.q_rest.clone();
        self.add_jx(&p, theta, &mut q);
        q
    }
    /// out += J(θ)·x.
    fn add_jx(&self, x: &[f64], theta: &[f64], out: &mut [f64]) {
        for (i, &xi) in x.iter().enumerate() {
            if xi == 0.0 {
                continue;
            }
            for e in self.column_range(i) {
                out[self.row_idx[e] as usize] += xi * theta[e];
            }
        }
    }
    /// J(θ)ᵀ g (length PSD controls).
    fn jt(&self, g: &[f64], theta: &[f64]) -> Vec<f64> {
        (0..self.psd_ctrl.len())
            .map(|i| {
                self.column_range(i)
                    .map(|e| theta[e] * g[self.row_idx[e] as usize])
                    .sum()
            })
            .collect()
    }
    /// ∂q/∂c (9·joints × n), column-major.
    fn dq_dc(&self, c: &[f64], theta: &[f64]) -> Vec<f64> {
        let m = self.q_rest.len();
        let mut d = vec![0.0; m * self.names.len()];
        for i in 0..self.psd_ctrl.len() {
            for &j in &self.psd_ctrl[i] {
                let a = self.dpsd(i, j, c);
                if a == 0.0 {
                    continue;
                }
                let col = &mut d[j * m..(j + 1) * m];
                for e in self.column_range(i) {
                    col[self.row_idx[e] as usize] += a * theta[e];
                }
            }
        }
        d
    }
    /// (∂p/∂c) y.
    fn dpsd_y(&self, c: &[f64], y: &[f64]) -> Vec<f64> {
        (0..self.psd_ctrl.len())
            .map(|i| {
                self.psd_ctrl[i]
                    .iter()
                    .map(|&j| self.dpsd(i, j, c) * y[j])
                    .sum()
            })
            .collect()
    }
    fn q_joint<'a>(&self, q: &'a [f64], k: usize) -> &'a [f64] {
        &q[DOFS_PER_JOINT * k..DOFS_PER_JOINT * (k + 1)]
    }
    /// Per joint: A_k and ∂A_k/∂q_k (9 of them).
    fn joint_affines(&self, q: &[f64], first: bool) -> Vec<(Aff, [Aff; 9])> {
        (0..self.n_joints())
            .map(|k| {
                let qk = self.q_joint(q, k);
                let p = &self.joint_rest[k];
                let a = affine_deriv(qk, p, &[]);
                let mut d = [[0.0; 12]; 9];
                if first {
                    for (i, di) in d.iter_mut().enumerate() {
                        *di = affine_deriv(qk, p, &[i]);
                    }
                }
                (a, d)
            })
            .collect()
    }
    /// Skinned vertices from per-joint affines (Σ_k w A_k x̃).
    fn skin_apply(skin: &Skin, aff: &[Aff], out: &mut [f64]) {
        out.par_chunks_mut(3 * 1024)
            .enumerate()
            .for_each(|(chunk, o)| {
                for (t, ov) in o.chunks_exact_mut(3).enumerate() {
                    let v = chunk * 1024 + t;
                    let x = &skin.rest[3 * v..3 * v + 3];
                    let mut acc = [0.0; 3];
                    for &(k, w) in &skin.influences[v] {
                        let a = &aff[k as usize];
                        for r in 0..3 {
                            acc[r] += w
                                * (a[4 * r] * x[0]
                                    + a[4 * r + 1] * x[1]
                                    + a[4 * r + 2] * x[2]
                                    + a[4 * r + 3]);
                        }
                    }
                    ov.copy_from_slice(&acc);
                }
            });
    }
    /// G_k = Σ_v w_vk r_v x̃_vᵀ per joint (3×4 row-major): the adjoint of skinning w.r.t. A_k.
    fn skin_adjoint(skin: &Skin, r: &[f64]) -> Vec<Aff> {
        skin.by_joint
            .par_iter()
            .map(|list| {
                let mut g = [0.0; 12];
                for &(v, w) in list {
                    let v = v as usize;
                    let x = [
                        skin.rest[3 * v],
                        skin.rest[3 * v + 1],
                        skin.rest[3 * v + 2],
                        1.0,
                    ];
                    for row in 0..3 {
                        let wr = w * r[3 * v + row];
                        for col in 0..4 {
                            g[4 * row + col] += wr * x[col];
                        }
                    }
                }
                g
            })
            .collect()
    }
    /// ∂(rᵀ out)/∂q (9·joints) for the selected output at DOFs q.
    fn grad_q(&self, q: &[f64], r: &[f64]) -> Vec<f64> {
        match (&self.output, &self.skin) {
            (JointOutput::Vertices, Some(skin)) => {
                let g = Self::skin_adjoint(skin, r);
                let mut out = vec![0.0; q.len()];
                for k in 0..self.n_joints() {
                    let qk = self.q_joint(q, k);
                    for a in 0..DOFS_PER_JOINT {
                        out[DOFS_PER_JOINT * k + a] =
                            dot12(&affine_deriv(qk, &self.joint_rest[k], &[a]), &g[k]);
                    }
                }
                out
            }
            _ => r.to_vec(),
        }
    }
    /// Per-joint 9×9 blocks of Σ_m r_m ∇²_q out_m (empty for DOF output, which is linear in q).
    fn hess_q_blocks(&self, q: &[f64], r: &[f64]) -> Vec<[[f64; 9]; 9]> {
        match (&self.output, &self.skin) {
            (JointOutput::Vertices, Some(skin)) => {
                let g = Self::skin_adjoint(skin, r);
                (0..self.n_joints())
                    .into_par_iter()
                    .map(|k| {
                        let qk = self.q_joint(q, k);
                        let p = &self.joint_rest[k];
                        let mut h = [[0.0; 9]; 9];
                        for a in 3..9 {
                            for b in a..9 {
                                let v = dot12(&affine_deriv(qk, p, &[a, b]), &g[k]);
                                h[a][b] = v;
                                h[b][a] = v;
                            }
                        }
                        h
                    })
                    .collect()
            }
            _ => Vec::new(),
        }
    }
    /// Packed θ-vector f(i, row) over the entries of `subset` (or all of θ).
    fn per_entry(&self, subset: Option<&ParamSubset>, f: impl Fn(usize, usize) -> f64) -> Vec<f64> {
        let full = std::slice::from_ref(&(0..self.theta.len())).to_vec();
        let blocks: &[Range<usize>] = match subset {
            Some(s) => s.blocks(),
            None => &full,
        };
        let mut out = Vec::with_capacity(blocks.iter().map(|b| b.len()).sum());
        for b in blocks {
            if b.is_empty() {
                continue;
            }
            let mut i = self.col_ptr.partition_point(|&x| x <= b.start) - 1;
            for e in b.clone() {
                while self.col_ptr[i + 1] <= e {
                    i += 1;
                }
                out.push(f(i, self.row_idx[e] as usize));
            }
        }
        out
    }
}

/// The products of a [`JointRig`] at one θ ([`Rig::fix_theta`]): on DOF output JᵀJ, on the
/// skinned mesh the skinning's moments, both formed once.
struct FixedJoint<'a> {
    rig: &'a JointRig,
    theta: &'a [f64],
    curvature: FixedCurvature,
}

enum FixedCurvature {
    /// DOF output: JᵀJ (PSD × PSD).
    Dofs(Mat<f64>),
    /// Skinned output: [`skin_moments`].
    Skinned(SkinMoments),
}

impl super::FixedRig for FixedJoint<'_> {
    fn eval(&self, c: &[f64]) -> Vec<f64> {
        self.rig.eval(c, self.theta)
    }
    fn vjp_c(&self, c: &[f64], r: &[f64]) -> Vec<f64> {
        self.rig.vjp_c(c, self.theta, r)
    }
    fn jvp_c(&self, c: &[f64], dc: &[f64]) -> Vec<f64> {
        self.rig.jvp_c(c, self.theta, dc)
    }
    fn gauss_newton(&self, c: &[f64]) -> Mat<f64> {
        match &self.curvature {
            FixedCurvature::Dofs(jtj) => {
                super::basis_gauss_newton(jtj, &self.rig.psd_jacobian(c), self.rig.names.len())
            }
            FixedCurvature::Skinned(m) => self.rig.skinned_gauss_newton(c, self.theta, m),
        }
    }
}

/// The skinning's second moments M_kl = Σ_v w_vk w_vl x̃_v x̃_vᵀ (4×4, x̃ = [x; 1]) of every
/// pair of joints k ≤ l that share a vertex, sorted by (k, l): with them the Gauss-Newton
/// matrix of the skinned mesh needs no pass over the vertices ([`JointRig::skinned_gauss_newton`]).
/// They depend on the rest mesh and the weights only, not on θ or c.
fn skin_moments(skin: &Skin, n_joints: usize) -> SkinMoments {
    let mut map: std::collections::BTreeMap<(u32, u32), [f64; 16]> = Default::default();
    for (v, inf) in skin.influences.iter().enumerate() {
        let x = [
            skin.rest[3 * v],
            skin.rest[3 * v + 1],
            skin.rest[3 * v + 2],
            1.0,
        ];
        for &(k, wk) in inf {
            for &(l, wl) in inf {
                if k > l {
                    continue;
                }
                let m = map.entry((k, l)).or_insert([0.0; 16]);
                let w = wk * wl;
                for i in 0..4 {
                    for j in 0..4 {
                        m[4 * i + j] += w * x[i] * x[j];
                    }
                }
            }
        }
    }
    let pairs: Vec<(u32, u32, [f64; 16])> = map.into_iter().map(|((k, l), m)| (k, l, m)).collect();
    // Per joint l, the moments that multiply its block: (k, pair, transposed) for the rows
    // of k (M_kl as stored when k ≤ l, M_lkᵀ otherwise).
    let mut adj: Vec<Vec<(usize, usize, bool)>> = vec![Vec::new(); n_joints];
    for (p, &(k, l, _)) in pairs.iter().enumerate() {
        adj[l as usize].push((k as usize, p, false));
        if k != l {
            adj[k as usize].push((l as usize, p, true));
        }
    }
    SkinMoments { pairs, adj }
}

/// [`skin_moments`]: the pairs (k ≤ l, M_kl) and, per joint, where its block enters.
struct SkinMoments {
    pairs: Vec<(u32, u32, [f64; 16])>,
    adj: Vec<Vec<(usize, usize, bool)>>,
}

impl JointRig {
    /// The Gauss-Newton matrix (∂R/∂c)ᵀ(∂R/∂c) of the skinned mesh without forming the
    /// 3V × n ∂R/∂c. Row r of vertex v moves by ∂v_r/∂c_j = Σ_k w_vk x̃_vᵀ B_kj[r] with
    /// B_kj[r] = Σ_a D_ka[r] ∂q_ka/∂c_j (D_ka = ∂A_k/∂q_ka, 3×4), so
    /// (∂R/∂c)ᵀ(∂R/∂c) = Σ_r B_rᵀ M B_r with M the 4J × 4J block-sparse matrix of the
    /// skinning's moments M_kl ([`skin_moments`]): O(pairs·n + J·n²) instead of O(V·n²).
    /// Columns are independent and the products have fixed shapes, so the result does not
    /// depend on the thread count.
    fn skinned_gauss_newton(&self, c: &[f64], theta: &[f64], moments: &SkinMoments) -> Mat<f64> {
        let n = self.names.len();
        let mq = self.q_rest.len();
        let nj = self.n_joints();
        let q = self.dofs(c, theta);
        let aff = self.joint_affines(&q, true);
        let dq = self.dq_dc(c, theta);
        // Per control, the joints it moves.
        let moved: Vec<Vec<usize>> = (0..n)
            .map(|j| {
                (0..nj)
                    .filter(|&k| {
                        dq[j * mq + DOFS_PER_JOINT * k..j * mq + DOFS_PER_JOINT * (k + 1)]
                            .iter()
                            .any(|x| *x != 0.0)
                    })
                    .collect()
            })
            .collect();
        let mut g = Mat::<f64>::zeros(n, n);
        for r in 0..3 {
            // Columns of B_r and M·B_r (4J each), one control per task.
            let cols: Vec<(Vec<f64>, Vec<f64>)> = (0..n)
                .into_par_iter()
                .map(|j| {
                    let mut b = vec![0.0; 4 * nj];
                    let dqj = &dq[j * mq..(j + 1) * mq];
                    for &k in &moved[j] {
                        let d = &dqj[DOFS_PER_JOINT * k..DOFS_PER_JOINT * (k + 1)];
                        for (a, &s) in d.iter().enumerate() {
                            if s != 0.0 {
                                for i in 0..4 {
                                    b[4 * k + i] += s * aff[k].1[a][4 * r + i];
                                }
                            }
                        }
                    }
                    // M·b over the moved joints' blocks only (M_kl for k ≤ l, M_lkᵀ else).
                    let mut mb = vec![0.0; 4 * nj];
                    for &l in &moved[j] {
                        let bl = &b[4 * l..4 * l + 4];
                        for &(k, p, transposed) in &moments.adj[l] {
                            let m = &moments.pairs[p].2;
                            for i in 0..4 {
                                let mut v = 0.0;
                                for e in 0..4 {
                                    let mie = if transposed {
                                        m[4 * e + i]
                                    } else {
                                        m[4 * i + e]
                                    };
                                    v += mie * bl[e];
                                }
                                mb[4 * k + i] += v;
                            }
                        }
                    }
                    (b, mb)
                })
                .collect();
            let bm = Mat::from_fn(4 * nj, n, |i, j| cols[j].0[i]);
            let mbm = Mat::from_fn(4 * nj, n, |i, j| cols[j].1[i]);
            g += bm.transpose() * &mbm;
        }
        // Exactly symmetric.
        Mat::from_fn(n, n, |i, j| 0.5 * (g[(i, j)] + g[(j, i)]))
    }
    /// JᵀJ (PSD × PSD) from the sparse columns, row by row of the result (in parallel, each
    /// row summed in a fixed order).
    fn jtj(&self, theta: &[f64]) -> Mat<f64> {
        let k = self.psd_ctrl.len();
        // The rows of J: (column, value) per DOF.
        let mut rows: Vec<Vec<(u32, f64)>> = vec![Vec::new(); self.q_rest.len()];
        for i in 0..k {
            for e in self.column_range(i) {
                rows[self.row_idx[e] as usize].push((i as u32, theta[e]));
            }
        }
        let g_rows: Vec<Vec<f64>> = (0..k)
            .into_par_iter()
            .map(|i| {
                let mut out = vec![0.0; k];
                for e in self.column_range(i) {
                    let v = theta[e];
                    for &(j, w) in &rows[self.row_idx[e] as usize] {
                        out[j as usize] += v * w;
                    }
                }
                out
            })
            .collect();
        Mat::from_fn(k, k, |i, j| g_rows[i][j])
    }
    /// ∂p/∂c as (PSD column, control, value) triplets.
    fn psd_jacobian(&self, c: &[f64]) -> Vec<(usize, usize, f64)> {
        let mut out = Vec::new();
        for i in 0..self.psd_ctrl.len() {
            for &j in &self.psd_ctrl[i] {
                let d = self.dpsd(i, j, c);
                if d != 0.0 {
                    out.push((i, j, d));
                }
            }
        }
        out
    }
}

impl Rig for JointRig {
    fn control_names(&self) -> &[String] {
        &self.names
    }
    fn bounds(&self) -> &[(f64, f64)] {
        &self.bounds
    }
    fn n_outputs(&self) -> usize {
        match self.output {
            JointOutput::Dofs => self.q_rest.len(),
            JointOutput::Vertices => 3 * self.n_vertices(),
        }
    }
    fn n_points(&self) -> usize {
        match self.output {
            JointOutput::Dofs => self.n_joints().max(1),
            JointOutput::Vertices => self.n_vertices().max(1),
        }
    }
    fn output_kind(&self) -> OutputKind {
        match self.output {
            JointOutput::Dofs => OutputKind::Generic,
            JointOutput::Vertices => OutputKind::Vertices,
        }
    }
    fn n_params(&self) -> usize {
        self.theta.len()
    }
    fn params(&self) -> &[f64] {
        &self.theta
    }
    fn set_params(&mut self, theta: &[f64]) {
        self.theta.copy_from_slice(theta);
    }
    fn framework(&self) -> &'static str {
        "joint"
    }
    fn as_any(&self) -> Option<&dyn std::any::Any> {
        Some(self)
    }
    /// DOF output: q_rest = `rest` (J·p(0) = 0). Vertex output: the skin's rest mesh is
    /// solved per vertex from Σ_k w_k A_k(q_rest) x̃ = rest (exact; the joints stay).
    fn set_rest(&mut self, rest: &[f64]) -> Result<()> {
        if rest.len() != self.n_outputs() {
            return Err(Error::shape(
                "joint rig rest output",
                self.n_outputs(),
                rest.len(),
            ));
        }
        if let Some(k) = rest.iter().position(|x| !x.is_finite()) {
            return Err(Error::invalid(format!(
                "joint rig rest output: entry {k} is not finite"
            )));
        }
        let q0 = self.dofs(&vec![0.0; self.names.len()], &self.theta);
        match (self.output, self.skin.as_mut()) {
            (JointOutput::Vertices, Some(skin)) => {
                let aff: Vec<Aff> = (0..self.joint_rest.len())
                    .map(|k| affine_deriv(&q0[9 * k..9 * k + 9], &self.joint_rest[k], &[]))
                    .collect();
                for (v, target) in rest.chunks_exact(3).enumerate() {
                    let mut m = [[0.0; 3]; 3];
                    let mut b = [target[0], target[1], target[2]];
                    for &(k, w) in &skin.influences[v] {
                        let a = &aff[k as usize];
                        for r in 0..3 {
                            for c in 0..3 {
                                m[r][c] += w * a[4 * r + c];
                            }
                            b[r] -= w * a[4 * r + 3];
                        }
                    }
                    let x = crate::linalg::solve3(&m, b).ok_or_else(|| {
                        Error::invalid(format!(
                            "joint rig: vertex {v}'s skinning transform at rest is singular (weights {:?}); cannot set its rest position",
                            skin.influences[v]
                        ))
                    })?;
                    skin.rest[3 * v..3 * v + 3].copy_from_slice(&x);
                }
                Ok(())
            }
            _ => {
                // q(0) = q_rest + J·p(0) and p(0) = 0 (raw controls 0, products 0).
                self.q_rest = rest.to_vec();
                Ok(())
            }
        }
    }
    fn is_affine_in_c(&self) -> bool {
        self.output == JointOutput::Dofs && self.psd_ctrl.len() == self.names.len()
    }
    fn eval_into(&self, c: &[f64], theta: &[f64], out: &mut [f64]) {
        let q = self.dofs(c, theta);
        match (&self.output, &self.skin) {
            (JointOutput::Vertices, Some(skin)) => {
                let aff: Vec<Aff> = self
                    .joint_affines(&q, false)
                    .into_iter()
                    .map(|a| a.0)
                    .collect();
                Self::skin_apply(skin, &aff, out);
            }
            _ => out.copy_from_slice(&q),
        }
    }
    fn jacobian_c(&self, c: &[f64], theta: &[f64]) -> Mat<f64> {
        let n = self.names.len();
        let mq = self.q_rest.len();
        let dq = self.dq_dc(c, theta);
        match (&self.output, &self.skin) {
            (JointOutput::Vertices, Some(skin)) => {
                let q = self.dofs(c, theta);
                let aff = self.joint_affines(&q, true);
                let nj = self.n_joints();
                let m = 3 * self.n_vertices();
                let mut buf = vec![0.0; m * n];
                buf.par_chunks_mut(m.max(1))
                    .enumerate()
                    .for_each(|(j, col)| {
                        // dA_k/dc_j for every joint.
                        let dqj = &dq[j * mq..(j + 1) * mq];
                        let mut da = vec![[0.0; 12]; nj];
                        for k in 0..nj {
                            for a in 0..DOFS_PER_JOINT {
                                let s = dqj[DOFS_PER_JOINT * k + a];
                                if s != 0.0 {
                                    for e in 0..12 {
                                        da[k][e] += s * aff[k].1[a][e];
                                    }
                                }
                            }
                        }
                        for (v, ov) in col.chunks_exact_mut(3).enumerate() {
                            let x = &skin.rest[3 * v..3 * v + 3];
                            for &(k, w) in &skin.influences[v] {
                                let a = &da[k as usize];
                                for r in 0..3 {
                                    ov[r] += w
                                        * (a[4 * r] * x[0]
                                            + a[4 * r + 1] * x[1]
                                            + a[4 * r + 2] * x[2]
                                            + a[4 * r + 3]);
                                }
                            }
                        }
                    });
                Mat::from_fn(m, n, |i, j| buf[j * m + i])
            }
            _ => Mat::from_fn(mq, n, |i, j| dq[j * mq + i]),
        }
    }
    fn vjp_c(&self, c: &[f64], theta: &[f64], r: &[f64]) -> Vec<f64> {
        let q = self.dofs(c, theta);
        let gq = self.grad_q(&q, r);
        let gp = self.jt(&gq, theta);
        let mut g = vec![0.0; self.names.len()];
        for (i, &gpi) in gp.iter().enumerate() {
            for &j in &self.psd_ctrl[i] {
                g[j] += self.dpsd(i, j, c) * gpi;
            }
        }
        g
    }
    fn gram_c(&self, c: &[f64], theta: &[f64]) -> Mat<f64> {
        match self.output {
            JointOutput::Dofs => {
                super::basis_gauss_newton(&self.jtj(theta), &self.psd_jacobian(c), self.names.len())
            }
            JointOutput::Vertices => match &self.skin {
                Some(skin) => {
                    self.skinned_gauss_newton(c, theta, &skin_moments(skin, self.n_joints()))
                }
                None => crate::linalg::gram(&self.jacobian_c(c, theta)),
            },
        }
    }
    /// DOF output: q = q_rest + J·p(c), so ∂q/∂c = J·∂p/∂c and the Gauss-Newton matrix is
    /// (∂p/∂c)ᵀ(JᵀJ)(∂p/∂c) with the 814×814 JᵀJ formed once per θ. Skinned output: the
    /// Gauss-Newton matrix through the skinning's moments ([`skin_moments`]), never the dense
    /// 3V × n ∂R/∂c.
    fn fix_theta<'a>(&'a self, theta: &'a [f64]) -> Option<Box<dyn super::FixedRig + 'a>> {
        let curvature = match (&self.output, &self.skin) {
            (JointOutput::Dofs, _) => FixedCurvature::Dofs(self.jtj(theta)),
            (JointOutput::Vertices, Some(skin)) => {
                FixedCurvature::Skinned(skin_moments(skin, self.n_joints()))
            }
            (JointOutput::Vertices, None) => return None,
        };
        Some(Box::new(FixedJoint {
            rig: self,
            theta,
            curvature,
        }))
    }
    fn vjp_theta(
        &self,
        c: &[f64],
        theta: &[f64],
        lambda: &[f64],
        subset: Option<&ParamSubset>,
    ) -> Vec<f64> {
        let p = self.psd(c);
        let q = self.dofs(c, theta);
        let gq = self.grad_q(&q, lambda);
        self.per_entry(subset, |i, row| p[i] * gq[row])
    }
    fn jvp_theta(&self, c: &[f64], theta: &[f64], dtheta: &[f64]) -> Vec<f64> {
        let p = self.psd(c);
        let mut dq = vec![0.0; self.q_rest.len()];
        self.add_jx(&p, dtheta, &mut dq);
        match (&self.output, &self.skin) {
            (JointOutput::Vertices, Some(skin)) => {
                let q = self.dofs(c, theta);
                let aff = self.joint_affines(&q, true);
                let da: Vec<Aff> = (0..self.n_joints())
                    .map(|k| {
                        let mut d = [0.0; 12];
                        for a in 0..DOFS_PER_JOINT {
                            let s = dq[DOFS_PER_JOINT * k + a];
                            for e in 0..12 {
                                d[e] += s * aff[k].1[a][e];
                            }
                        }
                        d
                    })
                    .collect();
                let mut out = vec![0.0; 3 * self.n_vertices()];
                Self::skin_apply(skin, &da, &mut out);
                out
            }
            _ => dq,
        }
    }
    fn vjp_theta_mixed(
        &self,
        c: &[f64],
        theta: &[f64],
        y: &[f64],
        r: &[f64],
        subset: Option<&ParamSubset>,
    ) -> Vec<f64> {
        // f(θ) = rᵀ (∂out/∂q)(q(θ)) J(θ) u with u = (∂p/∂c) y: the J in J·u gives gq·u_i, the
        // q(θ) = q_rest + J p gives (H_q(r) J u)·p_i.
        let u = self.dpsd_y(c, y);
        let q = self.dofs(c, theta);
        let gq = self.grad_q(&q, r);
        let blocks = self.hess_q_blocks(&q, r);
        let mut hw = vec![0.0; q.len()];
        if !blocks.is_empty() {
            let mut w = vec![0.0; q.len()];
            self.add_jx(&u, theta, &mut w);
            for (k, h) in blocks.iter().enumerate() {
                for a in 0..9 {
                    hw[9 * k + a] = (0..9).map(|b| h[a][b] * w[9 * k + b]).sum();
                }
            }
        }
        let p = self.psd(c);
        self.per_entry(subset, |i, row| gq[row] * u[i] + hw[row] * p[i])
    }
    fn residual_hessian_c(&self, c: &[f64], theta: &[f64], r: &[f64]) -> Mat<f64> {
        let n = self.names.len();
        let q = self.dofs(c, theta);
        let gq = self.grad_q(&q, r);
        let gp = self.jt(&gq, theta);
        let mut h = Mat::<f64>::zeros(n, n);
        // Σ_i (Jᵀ gq)_i ∇²_c p_i.
        for i in n..self.psd_ctrl.len() {
            if gp[i] == 0.0 {
                continue;
            }
            let s = &self.psd_ctrl[i];
            for &a in s {
                for &b in s {
                    h[(a, b)] += self.d2psd(i, a, b, c) * gp[i];
                }
            }
        }
        // (∂q/∂c)ᵀ H_q (∂q/∂c), joint by joint (skinned output only).
        let blocks = self.hess_q_blocks(&q, r);
        if !blocks.is_empty() {
            let mq = q.len();
            let dq = self.dq_dc(c, theta);
            for (k, hk) in blocks.iter().enumerate() {
                let nz: Vec<usize> = (0..n)
                    .filter(|&j| (0..9).any(|a| dq[j * mq + 9 * k + a] != 0.0))
                    .collect();
                if nz.is_empty() {
                    continue;
                }
                // T = H_k · Dq_k on the nonzero columns.
                let t: Vec<[f64; 9]> = nz
                    .iter()
                    .map(|&j| {
                        let d = &dq[j * mq + 9 * k..j * mq + 9 * k + 9];
                        let mut o = [0.0; 9];
                        for a in 0..9 {
                            o[a] = (0..9).map(|b| hk[a][b] * d[b]).sum();
                        }
                        o
                    })
                    .collect();
                for &ja in &nz {
                    let da = &dq[ja * mq + 9 * k..ja * mq + 9 * k + 9];
                    for (y, &jb) in nz.iter().enumerate() {
                        h[(ja, jb)] += (0..9).map(|a| da[a] * t[y][a]).sum::<f64>();
                    }
                }
            }
        }
        h
    }
    fn control_param_blocks(&self, j: usize) -> ParamSubset {
        ParamSubset::from_blocks(
            self.control_cols[j]
                .iter()
                .map(|&i| self.column_range(i))
                .collect(),
        )
    }
    fn active_param_blocks(&self, c: &[f64]) -> ParamSubset {
        ParamSubset::from_blocks(
            (0..self.psd_ctrl.len())
                .filter(|&i| self.psd_value(i, c) != 0.0)
                .map(|i| self.column_range(i))
                .collect(),
        )
    }
    fn topology(&self) -> Option<&Topology> {
        match self.output {
            JointOutput::Vertices => self.topology.as_ref(),
            JointOutput::Dofs => None,
        }
    }
}

/// The 174 raw controls of the MetaHuman-scale synthetic rig (Section 5.1): the first 97
/// ([`METAHUMAN_N_PRIMARY`]) are primary controls with MetaHuman-like semantic names (the
/// built-in `metahuman-semantic` expression set refers to them by name), the last 77 are
/// tweakers `tweak_<region>_<k>L/R` (plus one centre `tweak_chin_0`). Names ending in `L`/`R`
/// (also `UL`/`UR`/`DL`/`DR`) are mirror pairs, as are `…Left`/`…Right`.
#[rustfmt::skip]
pub const METAHUMAN_CONTROLS: [&str; 174] = [
    "browDownL", "browDownR", "browLateralL", "browLateralR",
    "browRaiseInL", "browRaiseInR", "browRaiseOuterL", "browRaiseOuterR",
    "eyeBlinkL", "eyeBlinkR", "eyeWidenL", "eyeWidenR",
    "eyeSquintInnerL", "eyeSquintInnerR", "eyeCheekRaiseL", "eyeCheekRaiseR",
    "eyeLookUpL", "eyeLookUpR", "eyeLookDownL", "eyeLookDownR",
    "eyeLookLeftL", "eyeLookLeftR", "eyeLookRightL", "eyeLookRightR",
    "eyeRelaxL", "eyeRelaxR", "eyeUpperLidUpL", "eyeUpperLidUpR",
    "eyeLowerLidUpL", "eyeLowerLidUpR", "eyeLowerLidDownL", "eyeLowerLidDownR",
    "noseWrinkleL", "noseWrinkleR", "noseWrinkleUpperL", "noseWrinkleUpperR",
    "noseNostrilDepressL", "noseNostrilDepressR", "noseNostrilDilateL", "noseNostrilDilateR",
    "noseNostrilCompressL", "noseNostrilCompressR", "noseNasolabialDeepenL", "noseNasolabialDeepenR",
    "cheekPuffL", "cheekPuffR", "cheekSuckL", "cheekSuckR",
    "cheekRaiseL", "cheekRaiseR", "mouthUpperLipRaiseL", "mouthUpperLipRaiseR",
    "mouthLowerLipDepressL", "mouthLowerLipDepressR", "mouthCornerPullL", "mouthCornerPullR",
    "mouthStretchL", "mouthStretchR", "mouthCornerDepressL", "mouthCornerDepressR",
    "mouthLipsPressL", "mouthLipsPressR", "mouthUpperLipBiteL", "mouthUpperLipBiteR",
    "mouthLowerLipBiteL", "mouthLowerLipBiteR", "mouthSharpCornerPullL", "mouthSharpCornerPullR",
    "mouthDimpleL", "mouthDimpleR", "mouthCornerNarrowL", "mouthCornerNarrowR",
    "mouthCornerWideL", "mouthCornerWideR", "mouthLipsPurseUL", "mouthLipsPurseUR",
    "mouthLipsPurseDL", "mouthLipsPurseDR", "mouthFunnelUL", "mouthFunnelUR",
    "mouthFunnelDL", "mouthFunnelDR", "mouthLipsTogetherUL", "mouthLipsTogetherUR",
    "mouthLipsTogetherDL", "mouthLipsTogetherDR", "mouthTowardsUL", "mouthTowardsUR",
    "mouthTowardsDL", "mouthTowardsDR", "jawOpen", "jawOpenExtreme",
    "jawLeft", "jawRight", "jawForward",
    "mouthLeft", "mouthRight", "tweak_brow_0L", "tweak_brow_0R",
    "tweak_brow_1L", "tweak_brow_1R", "tweak_brow_2L", "tweak_brow_2R",
    "tweak_brow_3L", "tweak_brow_3R", "tweak_brow_4L", "tweak_brow_4R",
    "tweak_eye_0L", "tweak_eye_0R", "tweak_eye_1L", "tweak_eye_1R",
    "tweak_eye_2L", "tweak_eye_2R", "tweak_eye_3L", "tweak_eye_3R",
    "tweak_eye_4L", "tweak_eye_4R", "tweak_eye_5L", "tweak_eye_5R",
    "tweak_eye_6L", "tweak_eye_6R", "tweak_eye_7L", "tweak_eye_7R",
    "tweak_nose_0L", "tweak_nose_0R", "tweak_nose_1L", "tweak_nose_1R",
    "tweak_nose_2L", "tweak_nose_2R", "tweak_nose_3L", "tweak_nose_3R",
    "tweak_cheek_0L", "tweak_cheek_0R", "tweak_cheek_1L", "tweak_cheek_1R",
    "tweak_cheek_2L", "tweak_cheek_2R", "tweak_cheek_3L", "tweak_cheek_3R",
    "tweak_cheek_4L", "tweak_cheek_4R", "tweak_cheek_5L", "tweak_cheek_5R",
    "tweak_lips_0L", "tweak_lips_0R", "tweak_lips_1L", "tweak_lips_1R",
    "tweak_lips_2L", "tweak_lips_2R", "tweak_lips_3L", "tweak_lips_3R",
    "tweak_lips_4L", "tweak_lips_4R", "tweak_lips_5L", "tweak_lips_5R",
    "tweak_lips_6L", "tweak_lips_6R", "tweak_lips_7L", "tweak_lips_7R",
    "tweak_lips_8L", "tweak_lips_8R", "tweak_lips_9L", "tweak_lips_9R",
    "tweak_lips_10L", "tweak_lips_10R", "tweak_lips_11L", "tweak_lips_11R",
    "tweak_jaw_0L", "tweak_jaw_0R", "tweak_jaw_1L", "tweak_jaw_1R",
    "tweak_jaw_2L", "tweak_jaw_2R", "tweak_chin_0",
];

/// Number of primary controls at the start of [`METAHUMAN_CONTROLS`] (Section 5.1: 97).
pub const METAHUMAN_N_PRIMARY: usize = 97;

/// Options of [`synth_joint_rig`].
#[derive(Clone, Debug)]
pub struct SynthJointOptions {
    /// Seed of the deterministic generator (ChaCha8).
    pub seed: u64,
    /// Raw controls (names decide region and side, see [`METAHUMAN_CONTROLS`]).
    pub controls: Vec<JointControl>,
    /// Approximate number of joints (exact for 870).
    pub n_joints: usize,
    /// Number of combination PSD controls.
    pub n_combinations: usize,
    /// Target number of nonzeros of J.
    pub target_nnz: usize,
    /// Attach a skinned face-like mesh.
    pub with_mesh: bool,
    /// Number of mesh vertices when `with_mesh`.
    pub n_vertices: usize,
}

impl SynthJointOptions {
    /// A small rig for tests: 21 controls (19 primary, 2 tweakers), ~40 joints, 10
    /// combinations, ~1,200 nonzeros, a 150-vertex mesh.
    pub fn small(seed: u64) -> Self {
        let prim = [
            "browDownL",
            "browDownR",
            "browRaiseInL",
            "browRaiseInR",
            "eyeBlinkL",
            "eyeBlinkR",
            "eyeWidenL",
            "eyeWidenR",
            "cheekPuffL",
            "cheekPuffR",
            "mouthCornerPullL",
            "mouthCornerPullR",
            "mouthStretchL",
            "mouthStretchR",
            "mouthFunnelUL",
            "mouthFunnelUR",
            "jawOpen",
            "jawLeft",
            "jawRight",
        ];
        let mut controls: Vec<JointControl> = prim
            .iter()
            .map(|n| JointControl {
                name: n.to_string(),
                tweaker: false,
            })
            .collect();
        for n in ["tweak_lips_0L", "tweak_lips_0R"] {
            controls.push(JointControl {
                name: n.into(),
                tweaker: true,
            });
        }
        SynthJointOptions {
            seed,
            controls,
            n_joints: 40,
            n_combinations: 10,
            target_nnz: 1200,
            with_mesh: true,
            n_vertices: 150,
        }
    }
    /// The MetaHuman-scale rig of Section 5.1: 174 controls (97 primary + 77 tweakers) →
    /// 814 PSD controls (640 combinations) → 870 joints × 9 = 7,830 DOFs, ≈745,284 nonzeros;
    /// set `with_mesh` for a skinned face of ICT size (26,719 vertices).
    pub fn metahuman_scale() -> Self {
        SynthJointOptions {
            seed: 2026,
            controls: METAHUMAN_CONTROLS
                .iter()
                .enumerate()
                .map(|(i, n)| JointControl {
                    name: n.to_string(),
                    tweaker: i >= METAHUMAN_N_PRIMARY,
                })
                .collect(),
            n_joints: 870,
            n_combinations: 640,
            target_nnz: 745_284,
            with_mesh: false,
            n_vertices: 26_719,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Side {
    L,
    R,
    C,
}

/// (centre x, centre y, spread x, spread y, joint pairs, centre joints) per face region, in
/// the order brow, eye, nose, cheek, lips, jaw, misc — 409 pairs + 52 centre = 870 joints.
const REGIONS: [(f64, f64, f64, f64, usize, usize); 7] = [
    (0.30, 0.45, 0.20, 0.06, 55, 10),
    (0.30, 0.25, 0.15, 0.07, 80, 0),
    (0.07, 0.02, 0.07, 0.15, 20, 14),
    (0.42, -0.05, 0.15, 0.15, 90, 0),
    (0.12, -0.38, 0.14, 0.07, 96, 8),
    (0.30, -0.70, 0.30, 0.15, 60, 16),
    (0.20, -0.90, 0.20, 0.10, 8, 4),
];
const LIPS: usize = 4;
/// Sign of each DOF under the mirror x → −x (tx, ry, rz flip).
const MIRROR_SIGN: [f64; 9] = [-1.0, 1.0, 1.0, 1.0, -1.0, -1.0, 1.0, 1.0, 1.0];
/// DOFs of a centre joint that a symmetric column may move.
const SYMMETRIC_DOFS: [usize; 6] = [1, 2, 3, 6, 7, 8];
/// Typical magnitude of each DOF (translation, radians, log-scale).
const DOF_AMP: [f64; 9] = [0.01, 0.01, 0.01, 0.08, 0.08, 0.08, 0.03, 0.03, 0.03];

/// Depth of the synthetic face surface at (x, y).
fn face_z(x: f64, y: f64) -> f64 {
    0.55 * (1.0 - (x / 0.85).powi(2) - (y / 1.15).powi(2))
        .max(0.0)
        .sqrt()
        + 0.12 * (-(x * x / 0.004 + y * y / 0.03)).exp()
}

fn region_of(name: &str) -> usize {
    let base = name.strip_prefix("tweak_").unwrap_or(name);
    for (prefix, r) in [
        ("brow", 0),
        ("eye", 1),
        ("nose", 2),
        ("cheek", 3),
        ("mouth", 4),
        ("lips", 4),
        ("jaw", 5),
        ("chin", 5),
    ] {
        if base.starts_with(prefix) {
            return r;
        }
    }
    6
}

/// Side and mirror partner name of a control.
fn side_of(name: &str) -> (Side, Option<String>, bool) {
    if name.contains("Left") {
        return (Side::L, Some(name.replace("Left", "Right")), true);
    }
    if name.contains("Right") {
        return (Side::R, Some(name.replace("Right", "Left")), true);
    }
    if let Some(stem) = name.strip_suffix('L') {
        return (Side::L, Some(format!("{stem}R")), false);
    }
    if let Some(stem) = name.strip_suffix('R') {
        return (Side::R, Some(format!("{stem}L")), false);
    }
    (Side::C, None, false)
}

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum ColKind {
    /// Left side and centre joints; mirrored for the right partner.
    Left,
    /// Every joint; mirrored for the partner (jawLeft/jawRight).
    Full,
    /// Mirror-symmetric by construction.
    Symmetric,
}

struct Layout {
    pos: Vec<[f64; 3]>,
    side: Vec<Side>,
    mirror: Vec<usize>,
}

fn make_joints(n_joints: usize, rng: &mut ChaCha8Rng) -> Layout {
    let scale = n_joints as f64 / 870.0;
    let mut pos = Vec::new();
    let mut side = Vec::new();
    let mut mirror = Vec::new();
    for (r, &(cx, cy, sx, sy, pairs, centre)) in REGIONS.iter().enumerate() {
        let pairs = ((pairs as f64 * scale).round() as usize).max(1);
        let centre = (centre as f64 * scale).round() as usize;
        for _ in 0..pairs {
            let (x, y) = if r == LIPS {
                let phi: f64 = rng.gen_range(-1.5..1.5);
                let rad: f64 = rng.gen_range(0.7..1.1);
                (
                    0.25 * rad * phi.cos() + 0.01,
                    -0.38 + 0.09 * rad * phi.sin(),
                )
            } else {
                (
                    (cx + sx * rng.gen_range(-1.0..1.0)).max(0.02),
                    cy + sy * rng.gen_range(-1.0..1.0),
                )
            };
            let z = face_z(x, y) - 0.02;
            let k = pos.len();
            pos.push([x, y, z]);
            pos.push([-x, y, z]);
            side.push(Side::L);
            side.push(Side::R);
            mirror.push(k + 1);
            mirror.push(k);
        }
        for _ in 0..centre {
            let y = cy + sy * rng.gen_range(-1.0..1.0);
            let k = pos.len();
            pos.push([0.0, y, face_z(0.0, y) - 0.03]);
            side.push(Side::C);
            mirror.push(k);
        }
    }
    Layout { pos, side, mirror }
}

/// One canonical column: (joint, dof, value) entries.
fn gen_column(
    rng: &mut ChaCha8Rng,
    lay: &Layout,
    kind: ColKind,
    anchor: [f64; 2],
    budget: usize,
) -> Vec<(usize, usize, f64)> {
    let mut cand: Vec<(f64, usize)> = (0..lay.pos.len())
        .filter(|&k| kind == ColKind::Full || lay.side[k] != Side::R)
        .map(|k| {
            let d = (lay.pos[k][0] - anchor[0]).powi(2) + (lay.pos[k][1] - anchor[1]).powi(2);
            (d, k)
        })
        .collect();
    cand.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    let mut out = Vec::new();
    let mut left = budget;
    for (d2, k) in cand {
        if left == 0 {
            break;
        }
        let falloff = 0.3 + 0.7 * (-d2 / 0.05).exp();
        let val = |a: usize, rng: &mut ChaCha8Rng| {
            let v: f64 = rng.gen_range(-1.0..1.0);
            DOF_AMP[a] * falloff * if v.abs() < 0.05 { 0.05 } else { v }
        };
        match (kind, lay.side[k]) {
            (ColKind::Symmetric, Side::C) => {
                for &a in SYMMETRIC_DOFS.iter().take(left) {
                    out.push((k, a, val(a, rng)));
                    left -= 1;
                }
            }
            (ColKind::Symmetric, _) => {
                let take = (left / 2).min(9);
                if take == 0 {
                    break;
                }
                for a in 0..take {
                    let v = val(a, rng);
                    out.push((k, a, v));
                    out.push((lay.mirror[k], a, v * MIRROR_SIGN[a]));
                    left -= 2;
                }
            }
            _ => {
                for a in 0..left.min(9) {
                    out.push((k, a, val(a, rng)));
                }
                left -= left.min(9);
            }
        }
    }
    out
}

fn mirror_column(lay: &Layout, col: &[(usize, usize, f64)]) -> Vec<(usize, usize, f64)> {
    col.iter()
        .map(|&(k, a, v)| (lay.mirror[k], a, v * MIRROR_SIGN[a]))
        .collect()
}

/// A synthetic joint rig of plausible structure (Section 5.1): joints local to face regions
/// (brows, eyes, nose, cheeks, a lips ring, jaw), each PSD column moving the joints nearest to
/// its control's region, mirror-symmetric left/right (joint positions and column values),
/// deterministic from the seed. See [`SynthJointOptions::small`] and
/// [`SynthJointOptions::metahuman_scale`]. The rig outputs DOFs; with a mesh, switch with
/// [`JointRig::set_output`].
pub fn synth_joint_rig(opts: SynthJointOptions) -> Result<JointRig> {
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    let lay = make_joints(opts.n_joints, &mut rng);
    let n = opts.controls.len();
    let names: Vec<&str> = opts.controls.iter().map(|c| c.name.as_str()).collect();
    // Per control: side, partner index, full span, anchor.
    let info: Vec<(Side, Option<usize>, bool)> = names
        .iter()
        .map(|nm| {
            let (s, partner, full) = side_of(nm);
            let p = partner.and_then(|p| names.iter().position(|x| *x == p));
            match p {
                Some(p) => (s, Some(p), full),
                None => (Side::C, None, full),
            }
        })
        .collect();
    let mut anchors = vec![[0.0, 0.0]; n];
    for j in 0..n {
        let (s, partner, full) = info[j];
        if s == Side::R {
            continue;
        }
        let (cx, cy, sx, sy, _, _) = REGIONS[region_of(names[j])];
        let y = cy + 0.5 * sy * rng.gen_range(-1.0..1.0);
        let x = if s == Side::C || full {
            0.0
        } else {
            (cx + 0.5 * sx * rng.gen_range(-1.0..1.0)).max(0.03)
        };
        anchors[j] = [x, y];
        if let Some(p) = partner {
            anchors[p] = [-x, y];
        }
    }
    // Combinations: canonical (left or centre) sets, each added with its mirror.
    let primary: Vec<usize> = (0..n).filter(|&j| !opts.controls[j].tweaker).collect();
    let mirror_ctrl = |j: usize| info[j].1.unwrap_or(j);
    let mut pool: Vec<Vec<usize>> = Vec::new();
    for (x, &a) in primary.iter().enumerate() {
        for &b in &primary[x + 1..] {
            let (ra, rb) = (region_of(names[a]), region_of(names[b]));
            let (sa, sb) = (info[a].0, info[b].0);
            let near = ra == rb || (ra.min(rb) == 4 && ra.max(rb) == 5);
            if !near || sa == Side::R || sb == Side::R {
                if near
                    && ((sa == Side::L && mirror_ctrl(a) == b)
                        || (sb == Side::L && mirror_ctrl(b) == a))
                {
                    pool.push(vec![a, b]);
                }
                continue;
            }
            pool.push(vec![a, b]);
        }
    }
    // Same-region triples of left primaries, and tweaker × primary pairs.
    let lefts: Vec<usize> = primary
        .iter()
        .copied()
        .filter(|&j| info[j].0 == Side::L)
        .collect();
    for (x, &a) in lefts.iter().enumerate() {
        for (y, &b) in lefts.iter().enumerate().skip(x + 1) {
            for &c in &lefts[y + 1..] {
                let r = region_of(names[a]);
                if region_of(names[b]) == r && region_of(names[c]) == r && rng.gen_bool(0.1) {
                    pool.push(vec![a, b, c]);
                }
            }
        }
    }
    for j in 0..n {
        if opts.controls[j].tweaker && info[j].0 != Side::R {
            for &a in &primary {
                if region_of(names[a]) == region_of(names[j]) && info[a].0 == info[j].0 {
                    pool.push(vec![a, j]);
                }
            }
        }
    }
    // Deterministic shuffle.
    for i in (1..pool.len()).rev() {
        let k = rng.gen_range(0..=i);
        pool.swap(i, k);
    }
    let mut combos: Vec<Vec<usize>> = Vec::new();
    let mut combo_pair: Vec<Option<usize>> = Vec::new(); // index of the mirror combo (if added second)
    for set in pool {
        if combos.len() >= opts.n_combinations {
            break;
        }
        let mut s = set.clone();
        s.sort_unstable();
        let mut m: Vec<usize> = s.iter().map(|&j| mirror_ctrl(j)).collect();
        m.sort_unstable();
        if combos.contains(&s) || combos.contains(&m) {
            continue;
        }
        if m == s {
            combos.push(s);
            combo_pair.push(None);
        } else if combos.len() + 2 <= opts.n_combinations {
            combos.push(s);
            combo_pair.push(None);
            let first = combos.len() - 1;
            combos.push(m);
            combo_pair.push(Some(first));
        }
    }
    // Budgets: weight 1.6 primary, 0.5 tweaker, 1.0 combination, × a shared random factor.
    let n_psd = n + combos.len();
    let mut weight = vec![0.0; n_psd];
    for j in 0..n {
        if info[j].0 == Side::R {
            continue;
        }
        let f = rng.gen_range(0.6..1.4) * if opts.controls[j].tweaker { 0.5 } else { 1.6 };
        weight[j] = f;
        if let Some(p) = info[j].1 {
            weight[p] = f;
        }
    }
    for k in 0..combos.len() {
        weight[n + k] = match combo_pair[k] {
            Some(first) => weight[n + first],
            None => rng.gen_range(0.6..1.4),
        };
    }
    let unit = opts.target_nnz as f64 / weight.iter().sum::<f64>().max(1e-300);
    // Columns.
    let mut cols: Vec<Vec<(usize, usize, f64)>> = vec![Vec::new(); n_psd];
    let col_kind = |set: &[usize]| -> (ColKind, bool) {
        // (kind, is the right-side mirror that copies its partner)
        let mut m: Vec<usize> = set.iter().map(|&j| mirror_ctrl(j)).collect();
        m.sort_unstable();
        if m == set {
            (ColKind::Symmetric, false)
        } else if set.iter().any(|&j| info[j].2) {
            (ColKind::Full, false)
        } else {
            (ColKind::Left, false)
        }
    };
    for j in 0..n {
        if info[j].0 == Side::R {
            continue;
        }
        let (kind, _) = col_kind(&[j]);
        let budget = (weight[j] * unit).round() as usize;
        let col = gen_column(&mut rng, &lay, kind, anchors[j], budget);
        if let Some(p) = info[j].1 {
            cols[p] = mirror_column(&lay, &col);
        }
        cols[j] = col;
    }
    for k in 0..combos.len() {
        if combo_pair[k].is_some() {
            continue;
        }
        let set = &combos[k];
        let (kind, _) = col_kind(set);
        let mut anchor = [0.0, 0.0];
        for &j in set {
            anchor[0] += anchors[j][0] / set.len() as f64;
            anchor[1] += anchors[j][1] / set.len() as f64;
        }
        if kind == ColKind::Symmetric {
            anchor[0] = anchor[0].abs();
        }
        let budget = (weight[n + k] * unit).round() as usize;
        let col = gen_column(&mut rng, &lay, kind, anchor, budget);
        if let Some(m) = (0..combos.len()).find(|&x| combo_pair[x] == Some(k)) {
            cols[n + m] = mirror_column(&lay, &col);
        }
        cols[n + k] = col;
    }
    let mut matrix = JointMatrix {
        col_ptr: vec![0],
        ..Default::default()
    };
    for col in &mut cols {
        let mut rows: Vec<(u32, f64)> = col
            .iter()
            .map(|&(k, a, v)| ((DOFS_PER_JOINT * k + a) as u32, v))
            .collect();
        rows.sort_by_key(|r| r.0);
        rows.dedup_by_key(|r| r.0);
        for (r, v) in rows {
            matrix.row_idx.push(r);
            matrix.values.push(v);
        }
        matrix.col_ptr.push(matrix.row_idx.len());
    }
    let mut rig = JointRig::new(opts.controls.clone(), combos, lay.pos.clone(), matrix)?;
    if opts.with_mesh {
        let (rest, faces) = face_mesh(opts.n_vertices);
        let influences = skin_weights(&rest, &lay.pos);
        rig.set_skin(
            rest,
            influences,
            Some(Topology {
                faces,
                ..Default::default()
            }),
        )?;
    }
    Ok(rig)
}

/// A face-like open surface of exactly `nv` vertices (a grid on the depth field `face_z`),
/// quads where all four corners exist.
fn face_mesh(nv: usize) -> (Vec<f64>, Vec<Vec<u32>>) {
    let cols = ((nv as f64 * 1.5 / 1.7).sqrt().round() as usize).max(2);
    let rows = nv.div_ceil(cols).max(2);
    let mut rest = Vec::with_capacity(3 * nv);
    for v in 0..nv {
        let (r, c) = (v / cols, v % cols);
        let x = -0.75 + 1.5 * c as f64 / (cols - 1) as f64;
        let y = 0.65 - 1.7 * r as f64 / (rows - 1) as f64;
        rest.extend_from_slice(&[x, y, face_z(x, y)]);
    }
    let mut faces = Vec::new();
    for r in 0..rows - 1 {
        for c in 0..cols - 1 {
            let q = [
                r * cols + c,
                r * cols + c + 1,
                (r + 1) * cols + c + 1,
                (r + 1) * cols + c,
            ];
            if q.iter().all(|&i| i < nv) {
                faces.push(q.iter().map(|&i| i as u32).collect());
            }
        }
    }
    (rest, faces)
}

/// Four nearest joints per vertex, weights ∝ 1/(d² + ε), normalised.
fn skin_weights(rest: &[f64], joints: &[[f64; 3]]) -> Vec<Vec<(u32, f64)>> {
    rest.par_chunks(3)
        .map(|x| {
            let mut best: Vec<(f64, usize)> = Vec::with_capacity(5);
            for (k, p) in joints.iter().enumerate() {
                let d = (x[0] - p[0]).powi(2) + (x[1] - p[1]).powi(2) + (x[2] - p[2]).powi(2);
                if best.len() < 4 || d < best[best.len() - 1].0 {
                    let at = best.partition_point(|b| b.0 <= d);
                    best.insert(at, (d, k));
                    best.truncate(4);
                }
            }
            let w: Vec<f64> = best.iter().map(|b| 1.0 / (b.0 + 1e-3)).collect();
            let s: f64 = w.iter().sum();
            best.iter()
                .zip(&w)
                .map(|(b, wi)| (b.1 as u32, wi / s))
                .collect()
        })
        .collect()
}
