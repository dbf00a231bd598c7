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

use super::{
    Capabilities, Curvature, Inputs, OutputKind, Outputs, ParamSubset, Rig, RigExt, Topology,
};
use crate::error::{Error, Result};
use faer::Mat;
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

/// [`JointAffines::slot`] of a joint at its rest DOFs.
const NOT_MOVED: u32 = u32::MAX;

/// A_k and its 9 first derivatives per joint ([`affine_set`]): `rest`'s, except on the joints
/// with a `slot` (index into `moved`; all of `rest` when `slot` is empty).
struct JointAffines<'a> {
    rest: std::borrow::Cow<'a, [(Aff, [Aff; 9])]>,
    moved: Vec<(Aff, [Aff; 9])>,
    slot: Vec<u32>,
}

impl JointAffines<'_> {
    fn get(&self, k: usize) -> &(Aff, [Aff; 9]) {
        match self.slot.get(k) {
            Some(&s) if s != NOT_MOVED => &self.moved[s as usize],
            _ => &self.rest[k],
        }
    }
    fn len(&self) -> usize {
        self.rest.len()
    }
}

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

/// A_k and its 9 first derivatives ∂A/∂q_a at once (the trigonometry formed once): equal
/// to [`affine_deriv`] with `idx` = [] and [a].
fn affine_set(q: &[f64], p: &[f64; 3]) -> (Aff, [Aff; 9]) {
    let sc = |a: f64| a.sin_cos();
    let (sx, cx) = sc(q[3]);
    let (sy, cy) = sc(q[4]);
    let (sz, cz) = sc(q[5]);
    let fac = |axis: usize, s: f64, c: f64, k: u8| -> M3 {
        let (dc, ds, one) = if k == 0 { (c, s, 1.0) } else { (-s, c, 0.0) };
        match axis {
            0 => [[one, 0.0, 0.0], [0.0, dc, -ds], [0.0, ds, dc]],
            1 => [[dc, 0.0, ds], [0.0, one, 0.0], [-ds, 0.0, dc]],
            _ => [[dc, -ds, 0.0], [ds, dc, 0.0], [0.0, 0.0, one]],
        }
    };
    let (rx, ry, rz) = (fac(0, sx, cx, 0), fac(1, sy, cy, 0), fac(2, sz, cz, 0));
    let (drx, dry, drz) = (fac(0, sx, cx, 1), fac(1, sy, cy, 1), fac(2, sz, cz, 1));
    let sdiag = [q[6].exp(), q[7].exp(), q[8].exp()];
    let rzry = m3_mul(&rz, &ry);
    let r = m3_mul(&rzry, &rx);
    let rots = [
        m3_mul(&rzry, &drx),
        m3_mul(&m3_mul(&rz, &dry), &rx),
        m3_mul(&m3_mul(&drz, &ry), &rx),
    ];
    let fill = |r: &M3, only: Option<usize>, base: bool| -> Aff {
        let mut out = [0.0; 12];
        for i in 0..3 {
            let mut mp = 0.0;
            for j in 0..3 {
                let sj = match only {
                    Some(o) if o != j => 0.0,
                    _ => sdiag[j],
                };
                let m = r[i][j] * sj;
                out[4 * i + j] = m;
                mp += m * p[j];
            }
            out[4 * i + 3] = if base { p[i] + q[i] - mp } else { -mp };
        }
        out
    };
    let a = fill(&r, None, true);
    let mut d = [[0.0; 12]; 9];
    for (t, dt) in d.iter_mut().take(3).enumerate() {
        dt[4 * t + 3] = 1.0;
    }
    for t in 0..3 {
        d[3 + t] = fill(&rots[t], None, false);
        d[6 + t] = fill(&r, Some(t), false);
    }
    (a, d)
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
    inputs: Inputs,
    tweaker: Vec<bool>,
    /// Raw controls of each PSD column (one for the raw columns, ≥ 2 for combinations).
    psd_ctrl: Vec<Vec<usize>>,
    /// Per raw control, the PSD columns whose activation depends on it.
    control_cols: Vec<Vec<usize>>,
    joint_rest: Vec<[f64; 3]>,
    q_rest: Vec<f64>,
    col_ptr: Vec<usize>,
    row_idx: Vec<u32>,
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
            inputs: Inputs::new(names, vec![(0.0, 1.0); n], values),
            tweaker,
            psd_ctrl,
            control_cols,
            joint_rest,
            q_rest: vec![0.0; m],
            col_ptr,
            row_idx,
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
        if bounds.len() != self.inputs.names.len() {
            return Err(Error::shape(
                "bounds",
                self.inputs.names.len(),
                bounds.len(),
            ));
        }
        if bounds
            .iter()
            .any(|b| b.0.partial_cmp(&b.1).is_none_or(|o| o.is_gt()))
        {
            return Err(Error::invalid("bounds: lower must not exceed upper"));
        }
        self.inputs.bounds = bounds;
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
        self.inputs.theta.len()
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
        self.inputs.change_unit("joint rig", s)?;
        for p in self.joint_rest.iter_mut().flatten() {
            *p *= s;
        }
        for (i, q) in self.q_rest.iter_mut().enumerate() {
            if i % DOFS_PER_JOINT < 3 {
                *q *= s;
            }
        }
        for (t, &r) in self.inputs.theta.iter_mut().zip(&self.row_idx) {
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
    /// The skinned mesh's topology, whatever the selected output ([`RigExt::topology`](super::RigExt::topology) gives it
    /// only for vertex output).
    pub fn skin_topology(&self) -> Option<&Topology> {
        self.topology.as_ref()
    }
    /// The combinations: raw controls of PSD columns n, n+1, … (each ≥ 2 controls).
    pub fn combinations(&self) -> Vec<Vec<usize>> {
        self.psd_ctrl[self.inputs.names.len()..].to_vec()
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
    /// (∂q/∂c)ᵀ g_q = (∂p/∂c)ᵀ J(θ)ᵀ g_q: a gradient over the DOFs taken to the controls.
    /// A combination column with ∂p_i/∂c = 0 (e.g. two of its controls at 0, or its clamp
    /// active) adds nothing, and its (Jᵀg_q)_i is skipped: at the sparse controls of a
    /// tracked frame that is most of J's nonzeros.
    fn control_grad_from_dofs(&self, c: &[f64], theta: &[f64], gq: &[f64]) -> Vec<f64> {
        let mut g = vec![0.0; self.inputs.names.len()];
        let mut d = Vec::new();
        for (i, s) in self.psd_ctrl.iter().enumerate() {
            d.clear();
            d.extend(s.iter().map(|&j| self.dpsd(i, j, c)));
            if d.iter().all(|&x| x == 0.0) {
                continue;
            }
            let gpi = self.jt_col(i, gq, theta);
            for (&j, &dj) in s.iter().zip(&d) {
                g[j] += dj * gpi;
            }
        }
        g
    }
    /// J(θ)ᵀ g (length PSD controls).
    fn jt(&self, g: &[f64], theta: &[f64]) -> Vec<f64> {
        (0..self.psd_ctrl.len())
            .map(|i| self.jt_col(i, g, theta))
            .collect()
    }
    /// (J(θ)ᵀ g)_i: PSD column i of J against g.
    fn jt_col(&self, i: usize, g: &[f64], theta: &[f64]) -> f64 {
        // Four partial sums (a fixed order, the same for any thread count): one chain of
        // dependent additions is what bounds a long sparse column's dot product.
        let r = self.column_range(i);
        let (th, idx) = (&theta[r.clone()], &self.row_idx[r]);
        let mut acc = [0.0f64; 4];
        let mut t4 = th.chunks_exact(4);
        let mut i4 = idx.chunks_exact(4);
        for (t, ix) in (&mut t4).zip(&mut i4) {
            for k in 0..4 {
                acc[k] += t[k] * g[ix[k] as usize];
            }
        }
        let mut tail = 0.0;
        for (t, ix) in t4.remainder().iter().zip(i4.remainder()) {
            tail += t * g[*ix as usize];
        }
        (acc[0] + acc[1]) + (acc[2] + acc[3]) + tail
    }
    /// ∂q/∂c (9·joints × n), column-major.
    fn dq_dc(&self, c: &[f64], theta: &[f64]) -> Vec<f64> {
        let m = self.q_rest.len();
        let mut d = vec![0.0; m * self.inputs.names.len()];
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
    /// The output's tangent for a DOF tangent `dq` at controls c: dq itself for DOF outputs,
    /// Σ_k w (Σ_a dq_ka ∂A_k/∂q_a) x̃ for the skinned mesh.
    fn output_tangent(&self, c: &[f64], theta: &[f64], dq: Vec<f64>) -> Vec<f64> {
        match (&self.output, &self.skin) {
            (JointOutput::Vertices, Some(skin)) => {
                let q = self.dofs(c, theta);
                let da: Vec<Aff> = (0..self.n_joints())
                    .map(|k| {
                        let mut d = [0.0; 12];
                        let dqk = &dq[DOFS_PER_JOINT * k..DOFS_PER_JOINT * (k + 1)];
                        if dqk.iter().any(|&s| s != 0.0) {
                            let (_, dk) = affine_set(self.q_joint(&q, k), &self.joint_rest[k]);
                            for (a, &s) in dqk.iter().enumerate() {
                                for e in 0..12 {
                                    d[e] += s * dk[a][e];
                                }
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
                self.grad_q_from_adjoint(q, &Self::skin_adjoint(skin, r))
            }
            _ => r.to_vec(),
        }
    }
    /// ∂(rᵀ out)/∂q of the skinned mesh from the adjoints G_k ([`Self::skin_adjoint`]).
    fn grad_q_from_adjoint(&self, q: &[f64], g: &[Aff]) -> Vec<f64> {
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
    /// Per-joint 9×9 blocks of Σ_m r_m ∇²_q out_m (empty for DOF output, which is linear in q).
    fn hess_q_blocks(&self, q: &[f64], r: &[f64]) -> Vec<[[f64; 9]; 9]> {
        match (&self.output, &self.skin) {
            (JointOutput::Vertices, Some(skin)) => {
                self.hess_q_blocks_from_adjoint(q, &Self::skin_adjoint(skin, r))
            }
            _ => Vec::new(),
        }
    }
    /// [`Self::hess_q_blocks`] of the skinned mesh from the adjoints G_k.
    fn hess_q_blocks_from_adjoint(&self, q: &[f64], g: &[Aff]) -> Vec<[[f64; 9]; 9]> {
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
    /// Σ_m r_m ∇²_c R_m of the skinned mesh from the adjoints G_k = Σ_i w_ik r_i x̃_iᵀ at DOFs
    /// q: what the residual enters through ([`super::ResidualCurvature`]).
    fn residual_hessian_from_adjoint(
        &self,
        c: &[f64],
        theta: &[f64],
        q: &[f64],
        g: &[Aff],
        moves: Option<&[ControlMoves]>,
    ) -> Mat<f64> {
        let gq = self.grad_q_from_adjoint(q, g);
        let blocks = self.hess_q_blocks_from_adjoint(q, g);
        self.residual_hessian_with(c, theta, &gq, &blocks, moves)
    }
    /// Packed θ-vector f(i, row) over the entries of `subset` (or all of θ).
    fn per_entry(&self, subset: Option<&ParamSubset>, f: impl Fn(usize, usize) -> f64) -> Vec<f64> {
        let full = std::slice::from_ref(&(0..self.inputs.theta.len())).to_vec();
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

/// The products of a [`JointRig`] at one θ ([`FastProducts::fix_theta`](super::FastProducts::fix_theta)): on DOF output JᵀJ, on the
/// skinned mesh the skinning's moments, both formed once.
struct FixedJoint<'a> {
    rig: &'a JointRig,
    theta: &'a [f64],
    curvature: FixedCurvature,
    /// Skinned output: which joints each control moves ([`ControlMoves`]), formed on first use.
    moves: std::sync::OnceLock<Vec<ControlMoves>>,
    /// Skinned output: A_k with its derivatives at the rest DOFs q_rest (c = 0, any θ),
    /// formed on first use; [`SkinFrame::at`] starts from them.
    rest: std::sync::OnceLock<Vec<(Aff, [Aff; 9])>>,
}

impl FixedJoint<'_> {
    fn moves(&self) -> &[ControlMoves] {
        self.moves
            .get_or_init(|| self.rig.control_moves(self.theta))
    }
    fn rest(&self) -> &[(Aff, [Aff; 9])] {
        self.rest
            .get_or_init(|| self.rig.affine_sets(&self.rig.q_rest).rest.into_owned())
    }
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
            FixedCurvature::Dofs(jtj) => super::basis_gauss_newton(
                jtj,
                &self.rig.psd_jacobian(c),
                self.rig.inputs.names.len(),
            ),
            FixedCurvature::Skinned(m) => {
                let q = self.rig.dofs(c, self.theta);
                let aff = self.rig.affine_sets_from_rest(&q, self.rest());
                let da = self.rig.control_affine_derivs(c, &aff, self.moves());
                self.rig.sparse_gauss_newton(&da, m)
            }
        }
    }
    /// Skinned output: the reduced data term [`SkinFrame`] (one pass over the target).
    fn frame_model(&self, target: &[f64]) -> Option<Box<dyn super::FrameModel + '_>> {
        let (FixedCurvature::Skinned(moments), Some(skin)) = (&self.curvature, &self.rig.skin)
        else {
            return None;
        };
        let nt = JointRig::skin_adjoint(skin, target);
        let tt = crate::linalg::norm2(target);
        Some(Box::new(SkinFrame {
            fixed: self,
            moments,
            moves: self.moves(),
            nt,
            tt,
        }))
    }
    fn prepare_frame_models(&self) {
        if matches!(self.curvature, FixedCurvature::Skinned(_)) {
            self.moves();
            self.rest();
        }
    }
}

/// What one raw control moves at a fixed θ (skinned output): the joints (ascending) and,
/// per PSD column that depends on the control, its nonzeros of J as (slot, θ_e) with slot =
/// 9·(position of the joint in `joints`) + DOF, so ∂q/∂c_j = Σ_i ∂p_i/∂c_j J_{:,i} is
/// accumulated over these joints only.
struct ControlMoves {
    joints: Vec<u32>,
    /// (PSD column, range in `slots` / `vals`).
    cols: Vec<(usize, Range<usize>)>,
    slots: Vec<u32>,
    vals: Vec<f64>,
}

/// The data term ‖R(c) − t‖² of one target on the skinned mesh, reduced to joint space
/// ([`super::FrameModel`]). With v_i = Σ_k w_ik A_k x̃_i (x̃_i = [x_i; 1], the rest vertex;
/// A_k the 3×4 affine of joint k from its own 9 DOFs, no hierarchy):
///   ‖v − t‖² = Σ_k ⟨A_k, F_k − 2 N_kᵀ⟩ + ‖t‖²,  F_k = Σ_l A_l M_lk,  N_kᵀ = Σ_i w_ik t_i x̃_iᵀ,
/// with M_kl the skinning's moments ([`skin_moments`]); the adjoint of the residual w.r.t.
/// A_k is G_k = Σ_i w_ik r_i x̃_iᵀ = F_k − N_kᵀ, so (∂R/∂c)ᵀr = Σ_k ⟨∂A_k/∂c, G_k⟩, and the
/// Gauss-Newton matrix ([`JointRig::sparse_gauss_newton`]) and the residual curvature
/// ([`JointRig::residual_hessian_from_adjoint`]) need G_k only. After the one pass over the
/// target (N), every product costs joint-space work, none reads the 3V outputs.
struct SkinFrame<'a> {
    fixed: &'a FixedJoint<'a>,
    moments: &'a SkinMoments,
    moves: &'a [ControlMoves],
    /// N_kᵀ (3×4) per joint.
    nt: Vec<Aff>,
    /// ‖t‖².
    tt: f64,
}

/// A [`SkinFrame`] at one c: the DOFs, A_k with its first derivatives, and F_k.
struct SkinAt<'a> {
    q: Vec<f64>,
    aff: JointAffines<'a>,
    f: Vec<Aff>,
}

impl SkinFrame<'_> {
    /// A_k from the rest pose's where q_k is at rest ([`JointRig::affine_sets_from_rest`]),
    /// and F_k. (F_k as the rest pose's plus the moved joints' (A_l − A_l(rest)) M_lk was
    /// slower on the seed-1 range of motion, where most joints move, and its different
    /// round-off kept the bounded tracker from a test's 1e-14 KKT tolerance.)
    fn at(&self, c: &[f64]) -> SkinAt<'_> {
        let rig = self.fixed.rig;
        let q = rig.dofs(c, self.fixed.theta);
        let aff = rig.affine_sets_from_rest(&q, self.fixed.rest());
        let a: Vec<Aff> = (0..aff.len()).map(|k| aff.get(k).0).collect();
        let f = moment_products(self.moments, &a);
        SkinAt { q, aff, f }
    }
    fn value_at(&self, a: &SkinAt) -> f64 {
        let mut v = self.tt;
        for k in 0..a.aff.len() {
            let ak = &a.aff.get(k).0;
            for e in 0..12 {
                v += ak[e] * (a.f[k][e] - 2.0 * self.nt[k][e]);
            }
        }
        v
    }
    /// ∂(rᵀR)/∂q_ka = ⟨∂A_k/∂q_ka, G_k⟩ per DOF, with the derivatives already formed.
    fn dof_adjoint(&self, a: &SkinAt, g: &[Aff]) -> Vec<f64> {
        (0..a.q.len())
            .map(|m| {
                dot12(
                    &a.aff.get(m / DOFS_PER_JOINT).1[m % DOFS_PER_JOINT],
                    &g[m / DOFS_PER_JOINT],
                )
            })
            .collect()
    }
    /// G_k = F_k − N_kᵀ per joint.
    fn adjoint(&self, a: &SkinAt) -> Vec<Aff> {
        a.f.iter()
            .zip(&self.nt)
            .map(|(f, n)| std::array::from_fn(|e| f[e] - n[e]))
            .collect()
    }
}

impl super::FrameModel for SkinFrame<'_> {
    fn model(&self, c: &[f64]) -> (f64, Vec<f64>, Mat<f64>) {
        let rig = self.fixed.rig;
        let a = self.at(c);
        let g = self.adjoint(&a);
        let da = rig.control_affine_derivs(c, &a.aff, self.moves);
        let grad = control_gradient(&da, &g);
        let gn = rig.sparse_gauss_newton(&da, self.moments);
        (self.value_at(&a), grad, gn)
    }
    fn value(&self, c: &[f64]) -> f64 {
        self.value_at(&self.at(c))
    }
    /// The gradient by the adjoint through the DOFs ([`JointRig::control_grad_from_dofs`]),
    /// without the per-control ∂A_k/∂c that the Gauss-Newton matrix needs: about half the
    /// cost of [`model`](super::FrameModel::model)'s gradient.
    fn value_grad(&self, c: &[f64]) -> (f64, Vec<f64>) {
        let a = self.at(c);
        let g = self.adjoint(&a);
        let gq = self.dof_adjoint(&a, &g);
        let rig = self.fixed.rig;
        (
            self.value_at(&a),
            rig.control_grad_from_dofs(c, self.fixed.theta, &gq),
        )
    }
    /// The Gauss-Newton matrix sums over the joint pairs of every control's joints: ≈ 8× the
    /// cost of the value and gradient (perf, tracking the MetaHuman-scale rig).
    fn costly_curvature(&self) -> bool {
        true
    }
    /// The value sums ‖v‖², −2vᵀt and ‖t‖², each about ‖t‖² near a fit: 64 ε of their sum.
    fn value_roundoff(&self) -> f64 {
        64.0 * f64::EPSILON * 4.0 * self.tt
    }
    fn residual_hessian(&self, c: &[f64]) -> Option<Mat<f64>> {
        let a = self.at(c);
        let g = self.adjoint(&a);
        let rig = self.fixed.rig;
        let gq = self.dof_adjoint(&a, &g);
        let blocks = rig.hess_q_blocks_from_adjoint(&a.q, &g);
        Some(rig.residual_hessian_with(c, self.fixed.theta, &gq, &blocks, Some(self.moves)))
    }
}

/// F_k = Σ_l A_l M_lk (3×4 per joint) from the skinning's moments: row r of F_k is
/// Σ_l M_kl (row r of A_l). Pairs in a fixed order (sequential), so the sums do not depend on
/// the thread count.
fn moment_products(moments: &SkinMoments, a: &[Aff]) -> Vec<Aff> {
    let mut f = vec![[0.0; 12]; a.len()];
    for (l, al) in a.iter().enumerate() {
        for &(k, p, transposed) in &moments.adj[l] {
            add_moment_product(&moments.pairs[p].2, transposed, al, &mut f[k]);
        }
    }
    f
}

/// out[r, i] += Σ_e m̂_ie b[r, e] for the rows r of a 3×4 b, m̂ = m or mᵀ (`transposed`).
#[inline]
fn add_moment_product(m: &[f64; 16], transposed: bool, b: &Aff, out: &mut Aff) {
    for r in 0..3 {
        let br = &b[4 * r..4 * r + 4];
        for i in 0..4 {
            let mut v = 0.0;
            for e in 0..4 {
                let mie = if transposed {
                    m[4 * e + i]
                } else {
                    m[4 * i + e]
                };
                v += mie * br[e];
            }
            out[4 * r + i] += v;
        }
    }
}

/// (∂R/∂c)ᵀr = Σ_k ⟨∂A_k/∂c_j, G_k⟩ per control from the adjoints G_k.
fn control_gradient(da: &[Vec<(u32, Aff)>], g: &[Aff]) -> Vec<f64> {
    da.iter()
        .map(|d| d.iter().map(|(k, dk)| dot12(dk, &g[*k as usize])).sum())
        .collect()
}

/// The skinning's second moments M_kl = Σ_v w_vk w_vl x̃_v x̃_vᵀ (4×4, x̃ = [x; 1]) of every
/// pair of joints k ≤ l that share a vertex, sorted by (k, l): with them the Gauss-Newton
/// matrix of the skinned mesh needs no pass over the vertices ([`JointRig::sparse_gauss_newton`]).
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
    /// A_k and ∂A_k/∂q_k per joint ([`affine_set`]).
    fn affine_sets(&self, q: &[f64]) -> JointAffines<'static> {
        JointAffines {
            rest: std::borrow::Cow::Owned(
                (0..self.n_joints())
                    .map(|k| affine_set(self.q_joint(q, k), &self.joint_rest[k]))
                    .collect(),
            ),
            moved: Vec::new(),
            slot: Vec::new(),
        }
    }
    /// [`affine_sets`](Self::affine_sets) at q from those at the rest DOFs (`rest`): formed
    /// anew only on the joints whose DOFs differ from q_rest (at sparse controls, those near
    /// the active controls' regions).
    fn affine_sets_from_rest<'r>(
        &self,
        q: &[f64],
        rest: &'r [(Aff, [Aff; 9])],
    ) -> JointAffines<'r> {
        let mut slot = vec![NOT_MOVED; self.n_joints()];
        let mut moved = Vec::new();
        for (k, sk) in slot.iter_mut().enumerate() {
            let qk = self.q_joint(q, k);
            if qk != self.q_joint(&self.q_rest, k) {
                *sk = moved.len() as u32;
                moved.push(affine_set(qk, &self.joint_rest[k]));
            }
        }
        JointAffines {
            rest: std::borrow::Cow::Borrowed(rest),
            moved,
            slot,
        }
    }
    /// Per raw control, what it moves at θ ([`ControlMoves`]).
    fn control_moves(&self, theta: &[f64]) -> Vec<ControlMoves> {
        let nj = self.n_joints();
        (0..self.inputs.names.len())
            .into_par_iter()
            .map(|j| {
                let mut pos = vec![u32::MAX; nj];
                let mut joints = Vec::new();
                for &i in &self.control_cols[j] {
                    for e in self.column_range(i) {
                        let k = self.row_idx[e] as usize / DOFS_PER_JOINT;
                        if pos[k] == u32::MAX {
                            pos[k] = 0;
                            joints.push(k as u32);
                        }
                    }
                }
                joints.sort_unstable();
                for (t, &k) in joints.iter().enumerate() {
                    pos[k as usize] = t as u32;
                }
                let (mut cols, mut slots, mut vals) = (Vec::new(), Vec::new(), Vec::new());
                for &i in &self.control_cols[j] {
                    let s0 = slots.len();
                    for e in self.column_range(i) {
                        let row = self.row_idx[e] as usize;
                        let k = row / DOFS_PER_JOINT;
                        slots.push(DOFS_PER_JOINT as u32 * pos[k] + (row % DOFS_PER_JOINT) as u32);
                        vals.push(theta[e]);
                    }
                    cols.push((i, s0..slots.len()));
                }
                ControlMoves {
                    joints,
                    cols,
                    slots,
                    vals,
                }
            })
            .collect()
    }
    /// ∂A_k/∂c_j = Σ_a (∂A_k/∂q_ka) ∂q_ka/∂c_j per control j, as (joint k, ∂A_k/∂c_j) over
    /// the joints it moves at c (ascending): those of its PSD columns with ∂p_i/∂c_j ≠ 0, so a
    /// combination whose other controls are at 0 adds no joints.
    fn control_affine_derivs(
        &self,
        c: &[f64],
        aff: &JointAffines,
        moves: &[ControlMoves],
    ) -> Vec<Vec<(u32, Aff)>> {
        moves
            .par_iter()
            .enumerate()
            .map(|(j, mv)| {
                let dq = self.control_dq(c, j, mv);
                mv.joints
                    .iter()
                    .enumerate()
                    .filter_map(|(t, &k)| {
                        let dqk = &dq[DOFS_PER_JOINT * t..DOFS_PER_JOINT * (t + 1)];
                        if dqk.iter().all(|&s| s == 0.0) {
                            return None;
                        }
                        let dk = &aff.get(k as usize).1;
                        let mut o = [0.0; 12];
                        for (a, &s) in dqk.iter().enumerate() {
                            if s != 0.0 {
                                for e in 0..12 {
                                    o[e] += s * dk[a][e];
                                }
                            }
                        }
                        Some((k, o))
                    })
                    .collect()
            })
            .collect()
    }
    /// The Gauss-Newton matrix (∂R/∂c)ᵀ(∂R/∂c) of the skinned mesh without a pass over the
    /// vertices: vertex i moves by ∂v_i/∂c_j = Σ_k w_ik (∂A_k/∂c_j) x̃_i, so
    /// (∂R/∂c)ᵀ(∂R/∂c)_jj' = Σ_kl ⟨∂A_k/∂c_j M_kl, ∂A_l/∂c_j'⟩ with the skinning's moments
    /// M_kl ([`skin_moments`]). Each control moves only the joints near its region
    /// ([`ControlMoves`]), so row j costs (joints moved by j)·(their moment pairs) + the other
    /// controls' moved joints — never 4J·n². Rows are independent and summed in a fixed order,
    /// so the result does not depend on the thread count; exactly symmetric. `da`: per control,
    /// its (joint, ∂A_k/∂c_j) ([`JointRig::control_affine_derivs`]).
    fn sparse_gauss_newton(&self, da: &[Vec<(u32, Aff)>], moments: &SkinMoments) -> Mat<f64> {
        let n = da.len();
        let nj = self.n_joints();
        // Per joint, the controls that move it (ascending) and the joint's place in their list.
        let mut users: Vec<Vec<u32>> = vec![Vec::new(); nj];
        // ∂A_k/∂c_jj in the same order, contiguous per joint.
        let mut by_joint: Vec<Vec<Aff>> = vec![Vec::new(); nj];
        for (jj, d) in da.iter().enumerate() {
            for &(k, ref dk) in d {
                users[k as usize].push(jj as u32);
                by_joint[k as usize].push(*dk);
            }
        }
        let rows: Vec<Vec<f64>> = (0..n)
            .into_par_iter()
            .map_init(
                || (vec![[0.0; 12]; nj], vec![false; nj], Vec::new()),
                |(e_buf, hit, touched), j| {
                    // E_k = Σ_l ∂A_l/∂c_j M_lk on the joints next to those j moves.
                    for (l, dl) in &da[j] {
                        for &(k, p, transposed) in &moments.adj[*l as usize] {
                            if !hit[k] {
                                hit[k] = true;
                                touched.push(k);
                            }
                            add_moment_product(&moments.pairs[p].2, transposed, dl, &mut e_buf[k]);
                        }
                    }
                    // Row j (from column j on): ⟨∂A_k/∂c_jj, E_k⟩ over the touched joints k.
                    let mut row = vec![0.0; n - j];
                    for &k in touched.iter() {
                        let list = &users[k];
                        let from = list.partition_point(|&jj| (jj as usize) < j);
                        for (&jj, dk) in list[from..].iter().zip(&by_joint[k][from..]) {
                            row[jj as usize - j] += dot12(dk, &e_buf[k]);
                        }
                    }
                    for &k in touched.iter() {
                        hit[k] = false;
                        e_buf[k] = [0.0; 12];
                    }
                    touched.clear();
                    row
                },
            )
            .collect();
        let mut g = Mat::<f64>::zeros(n, n);
        for (j, row) in rows.iter().enumerate() {
            for (t, &v) in row.iter().enumerate() {
                g[(j, j + t)] = v;
                g[(j + t, j)] = v;
            }
        }
        g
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
    fn inputs(&self) -> &Inputs {
        &self.inputs
    }
    fn inputs_mut(&mut self) -> &mut Inputs {
        &mut self.inputs
    }
    fn outputs(&self) -> Outputs<'_> {
        match self.output {
            JointOutput::Dofs => Outputs {
                len: self.q_rest.len(),
                kind: OutputKind::Generic,
                points: self.n_joints().max(1),
                topology: None,
            },
            JointOutput::Vertices => Outputs {
                len: 3 * self.n_vertices(),
                kind: OutputKind::Vertices,
                points: self.n_vertices().max(1),
                topology: self.topology.as_ref(),
            },
        }
    }
    fn framework(&self) -> super::Framework {
        super::Framework::Joint
    }
    /// Affine with DOF output and no combination (product) PSD columns; else exact.
    fn curvature(&self) -> Curvature<'_> {
        if self.output == JointOutput::Dofs && self.psd_ctrl.len() == self.inputs.names.len() {
            Curvature::Affine
        } else {
            Curvature::Exact(self)
        }
    }
    fn capabilities(&self) -> Capabilities<'_> {
        Capabilities::all(self)
    }
    fn calibration_mut(&mut self) -> Option<&mut dyn super::Calibration> {
        Some(self)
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
    fn vjp_c(&self, c: &[f64], theta: &[f64], r: &[f64]) -> Vec<f64> {
        let q = self.dofs(c, theta);
        let gq = self.grad_q(&q, r);
        self.control_grad_from_dofs(c, theta, &gq)
    }
    /// Forward through the DOFs: dq = J(θ)(∂p/∂c)dc, then the skinning's tangent (no ∂R/∂c).
    fn jvp_c(&self, c: &[f64], theta: &[f64], dc: &[f64]) -> Vec<f64> {
        let mut dq = vec![0.0; self.q_rest.len()];
        self.add_jx(&self.dpsd_y(c, dc), theta, &mut dq);
        self.output_tangent(c, theta, dq)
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
        self.output_tangent(c, theta, dq)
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
    /// The nonzeros of J that move a translation DOF (`tx`, `ty`, `tz`); rotations (radians)
    /// and log-scales carry no length.
    fn length_params(&self) -> ParamSubset {
        ParamSubset::from_blocks(
            (0..self.row_idx.len())
                .filter(|&e| (self.row_idx[e] as usize) % DOFS_PER_JOINT < 3)
                .map(|e| e..e + 1)
                .collect(),
        )
    }
    fn control_param_blocks(&self, j: usize) -> ParamSubset {
        ParamSubset::from_blocks(
            self.control_cols[j]
                .iter()
                .map(|&i| self.column_range(i))
                .collect(),
        )
    }
}

impl super::FastProducts for JointRig {
    fn jacobian_c(&self, c: &[f64], theta: &[f64]) -> Mat<f64> {
        let n = self.inputs.names.len();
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
    fn gram_c(&self, c: &[f64], theta: &[f64]) -> Mat<f64> {
        match self.output {
            JointOutput::Dofs => super::basis_gauss_newton(
                &self.jtj(theta),
                &self.psd_jacobian(c),
                self.inputs.names.len(),
            ),
            JointOutput::Vertices => match &self.skin {
                Some(skin) => {
                    let moves = self.control_moves(theta);
                    let q = self.dofs(c, theta);
                    let da = self.control_affine_derivs(c, &self.affine_sets(&q), &moves);
                    self.sparse_gauss_newton(&da, &skin_moments(skin, self.n_joints()))
                }
                None => crate::linalg::gram(&super::FastProducts::jacobian_c(self, c, theta)),
            },
        }
    }
    /// DOF output: q = q_rest + J·p(c), so ∂q/∂c = J·∂p/∂c and the Gauss-Newton matrix is
    /// (∂p/∂c)ᵀ(JᵀJ)(∂p/∂c) with the 814×814 JᵀJ formed once per θ. Skinned output: the
    /// Gauss-Newton matrix through the skinning's moments ([`skin_moments`]), never the dense
    /// 3V × n ∂R/∂c, and a reduced frame model per target ([`SkinFrame`]).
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
            moves: std::sync::OnceLock::new(),
            rest: std::sync::OnceLock::new(),
        }))
    }
    fn active_param_blocks(&self, c: &[f64]) -> ParamSubset {
        ParamSubset::from_blocks(
            (0..self.psd_ctrl.len())
                .filter(|&i| self.psd_value(i, c) != 0.0)
                .map(|i| self.column_range(i))
                .collect(),
        )
    }
}

impl super::ResidualCurvature for JointRig {
    fn residual_hessian_c(&self, c: &[f64], theta: &[f64], r: &[f64]) -> Mat<f64> {
        let q = self.dofs(c, theta);
        match (&self.output, &self.skin) {
            (JointOutput::Vertices, Some(skin)) => {
                self.residual_hessian_from_adjoint(c, theta, &q, &Self::skin_adjoint(skin, r), None)
            }
            _ => self.residual_hessian_with(c, theta, r, &[], None),
        }
    }
}

impl JointRig {
    /// Σ_m r_m ∇²_c R_m from ∂(rᵀR)/∂q (`gq`) and the per-joint 9×9 blocks of Σ_m r_m ∇²_q R_m
    /// (`blocks`, empty for DOF output): Σ_i (Jᵀgq)_i ∇²_c p_i + (∂q/∂c)ᵀ H_q (∂q/∂c).
    fn residual_hessian_with(
        &self,
        c: &[f64],
        theta: &[f64],
        gq: &[f64],
        blocks: &[[[f64; 9]; 9]],
        moves: Option<&[ControlMoves]>,
    ) -> Mat<f64> {
        let n = self.inputs.names.len();
        let gp = self.jt(gq, theta);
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
        if !blocks.is_empty() {
            let lists = match moves {
                Some(m) => self.joint_dq_lists(c, m),
                None => self.joint_dq_lists(c, &self.control_moves(theta)),
            };
            h += &joint_curvature(n, blocks, &lists);
        }
        h
    }
    /// Per joint k, the controls j that move it (ascending) with ∂q_k/∂c_j (9 DOFs).
    fn joint_dq_lists(&self, c: &[f64], moves: &[ControlMoves]) -> Vec<Vec<(usize, [f64; 9])>> {
        let per_control: Vec<Vec<f64>> = moves
            .par_iter()
            .enumerate()
            .map(|(j, mv)| self.control_dq(c, j, mv))
            .collect();
        let mut lists = vec![Vec::new(); self.n_joints()];
        for (j, (mv, dq)) in moves.iter().zip(&per_control).enumerate() {
            for (t, &k) in mv.joints.iter().enumerate() {
                let d: [f64; 9] = std::array::from_fn(|a| dq[DOFS_PER_JOINT * t + a]);
                if d.iter().any(|x| *x != 0.0) {
                    lists[k as usize].push((j, d));
                }
            }
        }
        lists
    }
    /// ∂q/∂c_j over the joints control j moves (9 per joint, in `mv.joints` order).
    fn control_dq(&self, c: &[f64], j: usize, mv: &ControlMoves) -> Vec<f64> {
        let mut dq = vec![0.0; DOFS_PER_JOINT * mv.joints.len()];
        for (i, range) in &mv.cols {
            let d = self.dpsd(*i, j, c);
            if d == 0.0 {
                continue;
            }
            for t in range.clone() {
                dq[mv.slots[t] as usize] += d * mv.vals[t];
            }
        }
        dq
    }
}

/// Σ_k Dq_kᵀ H_k Dq_k (n×n) from the per-joint 9×9 blocks H_k (zero in the translation rows
/// and columns: A is linear in them) and the per-joint lists of ∂q_k/∂c_j. Joints in fixed
/// chunks, each chunk's sum in joint order, the chunks summed in order: the result does not
/// depend on the thread count.
fn joint_curvature(
    n: usize,
    blocks: &[[[f64; 9]; 9]],
    lists: &[Vec<(usize, [f64; 9])>],
) -> Mat<f64> {
    const CHUNK: usize = 64;
    let parts: Vec<Mat<f64>> = (0..blocks.len().div_ceil(CHUNK))
        .into_par_iter()
        .map(|ch| {
            let mut h = Mat::<f64>::zeros(n, n);
            for k in ch * CHUNK..((ch + 1) * CHUNK).min(blocks.len()) {
                let (hk, nz) = (&blocks[k], &lists[k]);
                // T = H_k · Dq_k on the rotation and scale DOFs.
                let t: Vec<[f64; 6]> = nz
                    .iter()
                    .map(|(_, d)| {
                        std::array::from_fn(|a| (3..9).map(|b| hk[a + 3][b] * d[b]).sum())
                    })
                    .collect();
                for (ja, da) in nz {
                    for (y, (jb, _)) in nz.iter().enumerate() {
                        h[(*ja, *jb)] += (0..6).map(|a| da[a + 3] * t[y][a]).sum::<f64>();
                    }
                }
            }
            h
        })
        .collect();
    let mut h = Mat::<f64>::zeros(n, n);
    for p in &parts {
        h += p;
    }
    h
}

impl super::Calibration for JointRig {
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
        let q0 = self.dofs(&vec![0.0; self.inputs.names.len()], &self.inputs.theta);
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
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::linalg;
    use crate::synth::joint::{synth_joint_rig, SynthJointOptions};
    use rand::{Rng, SeedableRng};

    fn rel(a: &[f64], b: &[f64]) -> f64 {
        let d: f64 = a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum();
        let s: f64 = b.iter().map(|y| y * y).sum();
        (d / s.max(1e-300)).sqrt()
    }

    /// A small skinned joint rig with nonzero rest DOFs (rotations and log-scales too, so every
    /// derivative of A_k is exercised), controls inside (0, 1) and a noisy target.
    fn skinned_case() -> (JointRig, Vec<f64>, Vec<f64>) {
        let mut rig = synth_joint_rig(SynthJointOptions::small(3)).unwrap();
        rig.set_output(JointOutput::Vertices).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let q_rest: Vec<f64> = (0..rig.rest_dofs().len())
            .map(|_| rng.gen_range(-0.05..0.05))
            .collect();
        rig.set_rest_dofs(q_rest).unwrap();
        let c: Vec<f64> = (0..rig.n_controls())
            .map(|_| rng.gen_range(0.2..0.8))
            .collect();
        let v = rig.eval(&c, rig.params());
        let scale = linalg::norm_inf(&v);
        let target: Vec<f64> = v
            .iter()
            .map(|x| x + 0.01 * scale * rng.gen_range(-1.0..1.0))
            .collect();
        (rig, c, target)
    }

    #[test]
    fn affine_set_equals_affine_deriv() {
        let q = [0.1, -0.2, 0.3, 0.15, -0.25, 0.35, 0.05, -0.1, 0.2];
        let p = [0.3, -0.4, 1.2];
        let (a, d) = affine_set(&q, &p);
        assert_eq!(a, affine_deriv(&q, &p, &[]));
        for (i, di) in d.iter().enumerate() {
            assert_eq!(*di, affine_deriv(&q, &p, &[i]), "DOF {i}");
        }
    }

    /// The reduced frame model of the skinned mesh ([`SkinFrame`]) against the plain
    /// products on R(c): value, (∂R/∂c)ᵀr, the Gauss-Newton matrix (against the dense
    /// Jacobian's Gram matrix) and the residual curvature, relative error ≤ 1e-8; its
    /// gradient against central differences of its value. At every control active (every
    /// joint moved), and at sparse controls, as a tracked frame has them: many joints at
    /// their rest DOFs (the model takes their affines from the rest pose's) and most
    /// combinations without a derivative (skipped in the gradient and the Gauss-Newton
    /// matrix).
    #[test]
    fn skinned_frame_model_matches_plain_products() {
        let (rig, c, target) = skinned_case();
        frame_model_matches_plain_products(&rig, &c, &target, true);
        let sparse: Vec<f64> = c
            .iter()
            .enumerate()
            .map(|(j, &x)| if j % 5 == 0 { x } else { 0.0 })
            .collect();
        let q = rig.dofs(&sparse, rig.params());
        let at_rest = (0..rig.n_joints())
            .filter(|&k| rig.q_joint(&q, k) == rig.q_joint(rig.rest_dofs(), k))
            .count();
        assert!(
            at_rest > 0 && at_rest < rig.n_joints(),
            "{at_rest} of {} joints at rest",
            rig.n_joints()
        );
        // No central differences there: a control at 0 sits on the kink of its combinations'
        // clamp.
        frame_model_matches_plain_products(&rig, &sparse, &target, false);
    }

    fn frame_model_matches_plain_products(rig: &JointRig, c: &[f64], target: &[f64], fd: bool) {
        let c = c.to_vec();
        let theta = rig.params().to_vec();
        let r = linalg::sub(&rig.eval(&c, &theta), target);
        let fixed = rig.fix_theta(&theta).unwrap();
        let fm = fixed.frame_model(target).expect("skinned frame model");
        let (val, grad, gn) = fm.model(&c);
        let want = linalg::norm2(&r);
        assert!(
            (val - want).abs() <= 1e-8 * want,
            "value {val} vs {want} (round-off bound {})",
            fm.value_roundoff()
        );
        assert!((fm.value(&c) - val).abs() <= 1e-12 * want);
        let (v2, g2) = fm.value_grad(&c);
        assert!((v2 - val).abs() <= 1e-12 * want);
        let e = rel(&g2, &grad);
        assert!(
            e <= 1e-12,
            "value_grad's adjoint gradient against model's: rel err {e:.2e}"
        );
        let e = rel(&grad, &rig.vjp_c(&c, &theta, &r));
        assert!(e <= 1e-8, "gradient rel err {e:.2e}");
        let jac = super::super::FastProducts::jacobian_c(rig, &c, &theta);
        let g_ref = linalg::to_row_major(&linalg::gram(&jac));
        let e = rel(&linalg::to_row_major(&gn), &g_ref);
        assert!(e <= 1e-8, "Gauss-Newton rel err {e:.2e}");
        let e = rel(&linalg::to_row_major(&fixed.gauss_newton(&c)), &g_ref);
        assert!(e <= 1e-8, "fixed Gauss-Newton rel err {e:.2e}");
        let e = rel(&linalg::to_row_major(&rig.gram_c(&c, &theta)), &g_ref);
        assert!(e <= 1e-8, "gram_c rel err {e:.2e}");
        let rh = fm.residual_hessian(&c).expect("residual curvature");
        let e = rel(
            &linalg::to_row_major(&rh),
            &linalg::to_row_major(&rig.residual_hessian_c(&c, &theta, &r)),
        );
        assert!(e <= 1e-8, "residual curvature rel err {e:.2e}");
        if !fd {
            return;
        }
        // Gradient of ‖r‖² = 2 (∂R/∂c)ᵀr against central differences of the reduced value
        // (a step large enough that its round-off stays below the differences' truncation).
        let h = 1e-4;
        let fd: Vec<f64> = (0..c.len())
            .map(|j| {
                let mut cp = c.clone();
                let mut cm = c.clone();
                cp[j] += h;
                cm[j] -= h;
                (fm.value(&cp) - fm.value(&cm)) / (2.0 * h)
            })
            .collect();
        let an: Vec<f64> = grad.iter().map(|g| 2.0 * g).collect();
        let e = rel(&an, &fd);
        assert!(e <= 1e-6, "gradient vs finite differences rel err {e:.2e}");
    }

    /// The reduced model is the same for any thread count.
    #[test]
    fn skinned_frame_model_thread_independent() {
        let (rig, c, target) = skinned_case();
        let theta = rig.params().to_vec();
        let run = |threads: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| {
                    let fixed = rig.fix_theta(&theta).unwrap();
                    let fm = fixed.frame_model(&target).unwrap();
                    let (v, g, h) = fm.model(&c);
                    let rh = fm.residual_hessian(&c).unwrap();
                    (v, g, linalg::to_row_major(&h), linalg::to_row_major(&rh))
                })
        };
        assert_eq!(run(1), run(3));
    }
}
