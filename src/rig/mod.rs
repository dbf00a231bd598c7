//! Rigs R(c; θ): the one [`Rig`] trait every rig framework implements, and its frameworks.
//!
//! A rig maps n controls c (named, bounded) and P internal parameters θ (blendshape deltas,
//! joint-matrix nonzeros, PCA bases…) to M outputs v (vertex coordinates or joint DOFs, flat).
//! Code above this module never asks which framework a rig is: it only uses this trait.
//!
//! Derivatives are offered as products, never as M×P matrices:
//! - (∂R/∂c)ᵀr and (∂R/∂c)δc ([`Rig::vjp_c`], [`Rig::jvp_c`]), and ∂R/∂c as a dense M×n
//!   matrix ([`RigExt::jacobian_c`]) — n is small (≤ a few hundred);
//! - (∂R/∂θ)ᵀλ ([`Rig::vjp_theta`]), optionally restricted to a [`ParamSubset`];
//! - (∂R/∂θ)δθ ([`Rig::jvp_theta`]);
//! - the second-order products the exact tracker derivative needs
//!   ([`Rig::vjp_theta_mixed`], and the residual curvature of [`Rig::curvature`]).
//!
//! [`Rig`] holds what every rig must provide; what a rig may offer beyond it (faster
//! products, calibration support, downcasting) is in [`Capabilities`], and [`RigExt`] builds
//! the conveniences on top for every rig, using a capability when the rig offers it.
//!
//! [`check`] holds the finite-difference gradient checker every framework is tested with.

pub mod affine;
pub mod blendshape;
pub mod check;
pub mod demo;
pub mod diagnose;
pub mod joint;
pub mod landmarks;
pub mod linear;
pub mod pca;
pub mod units;

pub use affine::{AffineFrame, AffineModel, FixedAffine};
pub use blendshape::{BlendshapeRig, Combination, Shape};
pub use joint::{JointControl, JointMatrix, JointOutput, JointRig};
pub use landmarks::{Camera, Landmark, LandmarkBasis, LandmarkRig, LandmarkSet, Pose};
pub use linear::LinearRig;
pub use pca::{PcaArrays, PcaParams, PcaRig};

use crate::linalg;
use faer::Mat;
use rayon::prelude::*;
use std::ops::Range;

/// A set of parameter blocks (contiguous ranges of θ), sorted and disjoint.
///
/// Used for per-expression parameter subsets (Section 5.1) and for frozen columns
/// (stage 4 of Section 5.2). Restricted products pack the entries of the blocks in order.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct ParamSubset {
    blocks: Vec<Range<usize>>,
    len: usize,
}

impl ParamSubset {
    /// The subset made of `blocks` (any order, may overlap or be empty; normalised here).
    pub fn from_blocks(mut blocks: Vec<Range<usize>>) -> Self {
        blocks.retain(|b| b.start < b.end);
        blocks.sort_by_key(|b| b.start);
        let mut merged: Vec<Range<usize>> = Vec::with_capacity(blocks.len());
        for b in blocks {
            match merged.last_mut() {
                Some(last) if b.start <= last.end => last.end = last.end.max(b.end),
                _ => merged.push(b),
            }
        }
        let len = merged.iter().map(|b| b.len()).sum();
        ParamSubset {
            blocks: merged,
            len,
        }
    }
    /// Every parameter of a rig with `n_params` parameters.
    pub fn full(n_params: usize) -> Self {
        Self::from_blocks(std::iter::once(0..n_params).collect())
    }
    /// The blocks, sorted and disjoint.
    pub fn blocks(&self) -> &[Range<usize>] {
        &self.blocks
    }
    /// Number of parameters in the subset.
    pub fn len(&self) -> usize {
        self.len
    }
    /// True when the subset holds no parameter.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
    /// Union of two subsets.
    pub fn union(&self, other: &ParamSubset) -> ParamSubset {
        let mut b = self.blocks.clone();
        b.extend(other.blocks.iter().cloned());
        Self::from_blocks(b)
    }
    /// Parameters in both subsets.
    pub fn intersect(&self, other: &ParamSubset) -> ParamSubset {
        self.minus(&self.minus(other))
    }
    /// Parameters of `self` that are not in `other`.
    pub fn minus(&self, other: &ParamSubset) -> ParamSubset {
        let mut out = Vec::new();
        for b in &self.blocks {
            let mut start = b.start;
            for o in &other.blocks {
                if o.end <= start || o.start >= b.end {
                    continue;
                }
                if o.start > start {
                    out.push(start..o.start);
                }
                start = start.max(o.end);
            }
            if start < b.end {
                out.push(start..b.end);
            }
        }
        Self::from_blocks(out)
    }
    /// Copies the subset's entries of the full vector `full` into a packed vector.
    pub fn gather(&self, full: &[f64]) -> Vec<f64> {
        let mut out = Vec::with_capacity(self.len);
        for b in &self.blocks {
            out.extend_from_slice(&full[b.clone()]);
        }
        out
    }
    /// Adds `alpha ·` the packed vector `packed` into the subset's entries of `full`.
    pub fn scatter_add(&self, packed: &[f64], alpha: f64, full: &mut [f64]) {
        let mut k = 0;
        for b in &self.blocks {
            for (f, p) in full[b.clone()].iter_mut().zip(&packed[k..k + b.len()]) {
                *f += alpha * p;
            }
            k += b.len();
        }
    }
    /// `out += alpha · packed`, where `packed` holds the entries of `self` and `out` those of
    /// `to` (entries of `self` outside `to` are dropped). Costs the number of blocks and the
    /// overlap, never |to| or the full θ: the way per-expression gradients are summed.
    pub fn add_packed_into(&self, packed: &[f64], alpha: f64, to: &ParamSubset, out: &mut [f64]) {
        let mut k = 0usize;
        for b in &self.blocks {
            for (r, off) in to.overlaps(b.clone()) {
                let src = &packed[k + r.start - b.start..k + r.end - b.start];
                linalg::axpy(alpha, src, &mut out[off..off + r.len()]);
            }
            k += b.len();
        }
    }
    /// The parts of the θ range `range` inside the subset: (θ sub-range, offset of its first
    /// entry in the packed coordinates), in order.
    pub fn overlaps(
        &self,
        range: Range<usize>,
    ) -> impl Iterator<Item = (Range<usize>, usize)> + '_ {
        let mut off = 0usize;
        self.blocks.iter().filter_map(move |b| {
            let here = off;
            off += b.len();
            let (s, e) = (b.start.max(range.start), b.end.min(range.end));
            (s < e).then(|| (s..e, here + s - b.start))
        })
    }
    /// Writes the packed vector into the subset's entries of `full`.
    pub fn scatter(&self, packed: &[f64], full: &mut [f64]) {
        let mut k = 0;
        for b in &self.blocks {
            full[b.clone()].copy_from_slice(&packed[k..k + b.len()]);
            k += b.len();
        }
    }
}

/// What is wrong with a rig's control names, if anything: each must be non-empty, unique and
/// free of control characters (a newline or tab in a name would break the one-line-per-frame
/// CSV tables, the printouts and every tool that reads them).
pub fn control_name_problem(names: &[String]) -> Option<String> {
    let mut seen = std::collections::HashSet::new();
    for (j, n) in names.iter().enumerate() {
        if n.trim().is_empty() {
            return Some(format!(
                "control {j} has an empty name; expected a name such as `jawOpen`"
            ));
        }
        if let Some(c) = n.chars().find(|c| c.is_control()) {
            return Some(format!(
                "control {j} is named {n:?}, which holds the control character {c:?}; expected a name of printable characters"
            ));
        }
        if !seen.insert(n.as_str()) {
            return Some(format!(
                "control `{n}` is named twice (control {j}); control names must be unique"
            ));
        }
    }
    None
}

/// A rig's inputs besides c's values: the n control names and bounds, and the P parameters θ
/// (the rig's own, [`RigExt::params`]). Every framework holds one, so names, bounds and θ are
/// kept in one place.
#[derive(Clone, Debug, PartialEq)]
pub struct Inputs {
    pub(in crate::rig) names: Vec<String>,
    pub(in crate::rig) bounds: Vec<(f64, f64)>,
    pub(in crate::rig) theta: Vec<f64>,
    /// The length scale s set from a known unit ([`units`]); None: inferred from the geometry.
    pub(in crate::rig) length_scale: Option<f64>,
}

impl Inputs {
    /// n controls named `names` with `bounds` (one pair per name), and parameters θ.
    pub(in crate::rig) fn new(
        names: Vec<String>,
        bounds: Vec<(f64, f64)>,
        theta: Vec<f64>,
    ) -> Self {
        debug_assert_eq!(names.len(), bounds.len(), "one bound per control");
        Inputs {
            names,
            bounds,
            theta,
            length_scale: None,
        }
    }
    /// Control names, in order.
    pub fn names(&self) -> &[String] {
        &self.names
    }
    /// Lower and upper bound of each control.
    pub fn bounds(&self) -> &[(f64, f64)] {
        &self.bounds
    }
    /// Number of controls n.
    pub fn n_controls(&self) -> usize {
        self.names.len()
    }
    /// The parameters θ.
    pub fn params(&self) -> &[f64] {
        &self.theta
    }
    /// Number of parameters P.
    pub fn n_params(&self) -> usize {
        self.theta.len()
    }
    /// Replaces θ (same length P).
    pub fn set_params(&mut self, theta: &[f64]) {
        self.theta.copy_from_slice(theta);
    }
    /// Index of a control by name.
    pub fn index(&self, name: &str) -> Option<usize> {
        self.names.iter().position(|n| n == name)
    }
    /// The length scale set from the rig's unit ([`units`]), if any.
    pub fn length_scale(&self) -> Option<f64> {
        self.length_scale
    }
    /// Sets the length scale from a known unit ([`units::scale_of_unit`]; a rig file's recorded
    /// unit or `--units`); None: inferred from the geometry ([`units::infer_length_scale`]).
    pub fn set_length_scale(&mut self, s: Option<f64>) {
        self.length_scale = s;
    }
    /// The common part of a change of length unit by `s` (every framework's `scale_units`):
    /// `s` must be a finite factor > 0 (the error names `what`), and a length scale set
    /// from the old unit follows it.
    pub fn change_unit(&mut self, what: &str, s: f64) -> crate::error::Result<()> {
        if !(s.is_finite() && s > 0.0) {
            return Err(crate::error::Error::invalid(format!(
                "{what} unit scale {s}: expected a finite factor > 0"
            )));
        }
        self.length_scale = self.length_scale.map(|l| l * s);
        Ok(())
    }
}

/// One term of [`RigExt::vjp_theta_pair_sum`]: α · (vjp_theta_pair(c, θ, λ, y, r) on `subset`).
#[derive(Clone, Copy, Debug)]
pub struct PairTerm<'a> {
    /// Controls.
    pub c: &'a [f64],
    /// λ (length M) of (∂R/∂θ)ᵀλ.
    pub lambda: &'a [f64],
    /// y (length n) and r (length M) of ∂/∂θ[rᵀ(∂R/∂c)y].
    pub y: &'a [f64],
    /// See `y`.
    pub r: &'a [f64],
    /// The parameters the term is restricted to.
    pub subset: &'a ParamSubset,
    /// Its weight.
    pub alpha: f64,
}

/// A rig at one fixed θ ([`RigExt::fix_theta`]): the products a tracker's inner loop needs, each
/// equal to the rig's own at that θ (checked by [`check::check_rig`]).
pub trait FixedRig: Send + Sync {
    /// R(c; θ).
    fn eval(&self, c: &[f64]) -> Vec<f64>;
    /// (∂R/∂c)ᵀ r.
    fn vjp_c(&self, c: &[f64], r: &[f64]) -> Vec<f64>;
    /// (∂R/∂c) δc.
    fn jvp_c(&self, c: &[f64], dc: &[f64]) -> Vec<f64>;
    /// Σ_m r_m ∇²_c R_m when the fixed form has a faster one than
    /// [`RigExt::residual_hessian_c`] (default None).
    fn residual_hessian_c(&self, c: &[f64], r: &[f64]) -> Option<Mat<f64>> {
        let _ = (c, r);
        None
    }
    /// The Gauss-Newton matrix (∂R/∂c)ᵀ(∂R/∂c) at c (n×n), without forming ∂R/∂c.
    fn gauss_newton(&self, c: &[f64]) -> Mat<f64>;
    /// r = R(c) − target, (∂R/∂c)ᵀr and the Gauss-Newton matrix at c in one pass (what one
    /// Levenberg-Marquardt model needs). Default: the three methods.
    fn residual_model(&self, c: &[f64], target: &[f64]) -> (Vec<f64>, Vec<f64>, Mat<f64>) {
        let r = linalg::sub(&self.eval(c), target);
        let g = self.vjp_c(c, &r);
        (r, g, self.gauss_newton(c))
    }
    /// The data term of one target reduced to the controls, when the rig has such a form
    /// (default None): after one pass over the target, ‖R(c) − target‖², (∂R/∂c)ᵀr and the
    /// Gauss-Newton matrix cost O(n²) each, not O(M·n) ([`FrameModel`]). The target must have
    /// the rig's M outputs (callers check it: [`crate::tracker::check_target`]).
    fn frame_model(&self, target: &[f64]) -> Option<Box<dyn FrameModel + '_>> {
        let _ = target;
        None
    }
    /// [`frame_model`](Self::frame_model) for several targets, sharing the pass over the
    /// rig's arrays when the rig can (one matrix product for all). Default: one by one.
    fn frame_models(&self, targets: &[&[f64]]) -> Option<Vec<Box<dyn FrameModel + '_>>> {
        targets.iter().map(|t| self.frame_model(t)).collect()
    }
    /// Forms now the per-θ part of [`frame_model`](Self::frame_model) that would otherwise be
    /// formed on its first call (default: nothing). A tracker calls it once before tracking
    /// frames in parallel, so the work runs with all threads instead of behind a lock.
    fn prepare_frame_models(&self) {}
}

/// The least-squares data term ‖R(c) − v‖² of one target v at fixed θ, in a form whose cost
/// does not depend on the number of outputs M ([`FixedRig::frame_model`]). Equal to the plain
/// products up to round-off (checked by [`check::check_rig`]).
pub trait FrameModel: Send + Sync {
    /// ‖r‖², (∂R/∂c)ᵀr and (∂R/∂c)ᵀ(∂R/∂c) at c (r = R(c) − v).
    fn model(&self, c: &[f64]) -> (f64, Vec<f64>, Mat<f64>);
    /// ‖r‖² at c.
    fn value(&self, c: &[f64]) -> f64;
    /// ‖r‖² and (∂R/∂c)ᵀr at c (default: [`model`](Self::model) without its matrix).
    fn value_grad(&self, c: &[f64]) -> (f64, Vec<f64>) {
        let (v, g, _) = self.model(c);
        (v, g)
    }
    /// An estimate of the absolute round-off of [`value`](Self::value): a reduced form sums
    /// large terms that cancel, so its value is less exact than a sum of squared residuals.
    fn value_roundoff(&self) -> f64;
    /// Σ_m r_m ∇²_c R_m at c (the residual curvature of a Newton step), when the reduced form
    /// has it without a pass over the outputs (default None: the caller forms it from R(c)).
    fn residual_hessian(&self, c: &[f64]) -> Option<Mat<f64>> {
        let _ = c;
        None
    }
    /// True when the Gauss-Newton matrix costs much more than
    /// [`value_grad`](Self::value_grad) (default false): the LM tracker then forms it once
    /// and takes quasi-Newton steps ([`crate::optim::lm`]).
    fn costly_curvature(&self) -> bool {
        false
    }
}

/// Φᵀ G Φ (n×n) for a k×k G and a sparse Φ = ∂φ/∂c given as (activation, control, value)
/// triplets: the Gauss-Newton matrix of a rig R = R(0) + A·φ(c) with G = AᵀA. Costs
/// nnz(Φ)·(k + n), never M.
pub fn basis_gauss_newton(g: &Mat<f64>, phi: &[(usize, usize, f64)], n: usize) -> Mat<f64> {
    let k = g.nrows();
    // GΦ (k×n), column by column.
    let mut gp = Mat::<f64>::zeros(k, n);
    for &(i, j, v) in phi {
        linalg::axpy(v, g.col_as_slice(i), gp.col_as_slice_mut(j));
    }
    let mut h = Mat::<f64>::zeros(n, n);
    for &(i, j, v) in phi {
        for b in 0..n {
            h[(j, b)] += v * gp[(i, b)];
        }
    }
    // Exactly symmetric.
    for a in 0..n {
        for b in 0..a {
            let s = 0.5 * (h[(a, b)] + h[(b, a)]);
            h[(a, b)] = s;
            h[(b, a)] = s;
        }
    }
    h
}

/// Mesh topology carried by a rig for export (faces as polygons, optional UVs).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Topology {
    /// Polygons as vertex indices (triangles, quads, n-gons).
    pub faces: Vec<Vec<u32>>,
    /// Texture coordinates (u, v).
    pub uvs: Vec<[f32; 2]>,
    /// Per face, the UV index of each corner (same shape as `faces`), if UVs exist.
    pub face_uvs: Vec<Vec<u32>>,
}

impl Topology {
    /// Number of faces.
    pub fn n_faces(&self) -> usize {
        self.faces.len()
    }
    /// The mesh graph: for each of `n_vertices` vertices, its neighbours along polygon edges
    /// (sorted, unique; indices ≥ `n_vertices` are ignored).
    pub fn neighbours(&self, n_vertices: usize) -> Vec<Vec<u32>> {
        let mut nb: Vec<Vec<u32>> = vec![Vec::new(); n_vertices];
        for f in &self.faces {
            for k in 0..f.len() {
                let (a, b) = (f[k], f[(k + 1) % f.len()]);
                if a != b && (a as usize) < n_vertices && (b as usize) < n_vertices {
                    nb[a as usize].push(b);
                    nb[b as usize].push(a);
                }
            }
        }
        for l in nb.iter_mut() {
            l.sort_unstable();
            l.dedup();
        }
        nb
    }
    /// Triangulation of the polygons (fan), for rendering and glTF export.
    pub fn triangles(&self) -> Vec<[u32; 3]> {
        let mut t = Vec::new();
        for f in &self.faces {
            for k in 1..f.len().saturating_sub(1) {
                t.push([f[0], f[k], f[k + 1]]);
            }
        }
        t
    }
}

/// The masked least-squares problem of Simon-Says calibration (Eq. 33):
///
/// min_θ Σ_k w_k ‖M_k ⊙ (R(c_k; θ) − v_k)‖² + ρ ‖θ_F − θ0_F‖²,
///
/// over the free parameters F (everything else stays at θ0).
pub struct MaskedFit<'a> {
    /// Controls of each expression (c_k or c_k⁺).
    pub controls: &'a [Vec<f64>],
    /// Target geometry of each expression (aligned captures), length M each.
    pub targets: &'a [Vec<f64>],
    /// Per expression, the points (vertices) whose error counts (None = all).
    pub masks: &'a [Option<Vec<u32>>],
    /// Per expression, its weight w_k.
    pub weights: &'a [f64],
    /// Starting (and prior) parameters θ0.
    pub theta0: &'a [f64],
    /// The parameters that may change.
    pub free: &'a ParamSubset,
    /// Regulariser weight ρ per parameter.
    pub reg: f64,
}

/// Eq. 33 for a rig linear in θ, laid out per vertex: R(c_k; θ0 + Δ) = R(c_k; θ0) +
/// Σ_u a_ku Δ_u, where each unknown column u holds one correction 3-vector Δ_uv per vertex v of
/// its support, at θ entries `offset + 3·slot .. + 3`. The fit is then
/// min_Δ Σ_k w_k Σ_(v ∈ M_k) ‖Σ_u a_ku Δ_uv − r_kv‖², r_k = target_k − R(c_k; θ0): the three
/// coordinates are independent problems with the same matrix, and without a prior the problem
/// separates per vertex.
#[derive(Clone, Debug)]
pub struct LinearFit {
    /// Vertices V.
    pub n_vertices: usize,
    /// The unknown columns.
    pub columns: Vec<FitColumn>,
    /// One entry per expression.
    pub expressions: Vec<FitExpression>,
}

/// One unknown column of a [`LinearFit`].
#[derive(Clone, Debug)]
pub struct FitColumn {
    /// Its vertex support (sorted); `slot` = position in it.
    pub support: Vec<u32>,
    /// θ offset of its first entry.
    pub offset: usize,
    /// The template's displacement |θ0| per support vertex relative to the column's largest
    /// (in [0, 1]): where the template moves the skin.
    pub magnitude: Vec<f64>,
}

/// One expression of a [`LinearFit`].
#[derive(Clone, Debug)]
pub struct FitExpression {
    /// Weight w_k (0: the expression does not count).
    pub weight: f64,
    /// Activation a_ku of each unknown column.
    pub activation: Vec<f64>,
    /// Per vertex: inside the expression's mask.
    pub mask: Vec<bool>,
    /// r_k = target_k − R(c_k; θ0) (3·V).
    pub residual: Vec<f64>,
}

/// What the outputs of a rig are.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OutputKind {
    /// xyz of each vertex, flattened: M = 3·V.
    Vertices,
    /// Generic outputs (joint DOFs, linear examples), one "point" per `point_dim` outputs.
    Generic,
}

/// A rig framework (Section 5): what a rig is, for its defaults and its name in files.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Framework {
    /// [`LinearRig`]: R = rest + J c.
    Linear,
    /// [`BlendshapeRig`] (ARKit / ICT style).
    Blendshape,
    /// [`JointRig`] (MetaHuman style).
    Joint,
    /// [`PcaRig`] (semantic FLAME).
    Pca,
}

impl Framework {
    /// Its name in reports and rig files ("linear", "blendshape", "joint", "pca").
    pub fn name(self) -> &'static str {
        match self {
            Framework::Linear => "linear",
            Framework::Blendshape => "blendshape",
            Framework::Joint => "joint",
            Framework::Pca => "pca",
        }
    }
}

impl std::fmt::Display for Framework {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl PartialEq<&str> for Framework {
    fn eq(&self, other: &&str) -> bool {
        self.name() == *other
    }
}

/// What a rig's outputs are ([`Rig::outputs`]).
#[derive(Clone, Copy, Debug)]
pub struct Outputs<'a> {
    /// Number of outputs M.
    pub len: usize,
    /// What the outputs are.
    pub kind: OutputKind,
    /// Number of "points" the outputs are grouped in (vertices); used for *mean* per-point
    /// errors.
    pub points: usize,
    /// Mesh topology, when the outputs are the vertices of a mesh.
    pub topology: Option<&'a Topology>,
}

impl<'a> Outputs<'a> {
    /// `len` outputs that are the xyz of `len / 3` vertices, with the mesh's topology if any.
    pub fn vertices(len: usize, topology: Option<&'a Topology>) -> Self {
        Outputs {
            len,
            kind: OutputKind::Vertices,
            points: (len / 3).max(1),
            topology,
        }
    }
}

/// The residual curvature Σ_m r_m ∇²_c R_m a rig offers ([`Rig::curvature`]): the
/// second-order part of a tracker's Hessian. A rig that is not affine in c says which it
/// has: the exact term, or none (and why).
#[derive(Clone, Copy)]
pub enum Curvature<'a> {
    /// R is affine in c (∂R/∂c does not depend on c): the term is zero.
    Affine,
    /// R is not affine in c; the exact term.
    Exact(&'a dyn ResidualCurvature),
    /// R is not affine in c and offers no second-order product (the reason): callers use the
    /// Gauss-Newton matrix alone, as if the term were zero.
    Unavailable(&'static str),
}

/// The exact residual curvature of a rig that is not affine in c ([`Curvature::Exact`]).
pub trait ResidualCurvature: Send + Sync {
    /// Σ_m r_m ∇²_c R_m at (c, θ) (n×n).
    fn residual_hessian_c(&self, c: &[f64], theta: &[f64], r: &[f64]) -> Mat<f64>;
}

/// What a rig offers beyond the core products of [`Rig`] ([`Rig::capabilities`]). Each
/// `None` means the derived default of [`RigExt`] serves.
#[derive(Clone, Copy, Default)]
pub struct Capabilities<'a> {
    /// Faster (or exact, rig-specific) forms of the derived products.
    pub fast: Option<&'a dyn FastProducts>,
    /// The read side of calibration support (the linear form of Eq. 33); the write side is
    /// [`Rig::calibration_mut`].
    pub calibration: Option<&'a dyn Calibration>,
    /// The concrete rig, for code that must recover the framework's type (writing a rig behind
    /// `&dyn Rig` to a `.rig` file for an external tracker). `None`: not recoverable.
    pub any: Option<&'a dyn std::any::Any>,
}

impl<'a> Capabilities<'a> {
    /// Every capability, all offered by `rig` itself (the blendshape, joint and PCA rigs).
    pub fn all<R: FastProducts + Calibration + 'static>(rig: &'a R) -> Self {
        Capabilities {
            fast: Some(rig),
            calibration: Some(rig),
            any: Some(rig),
        }
    }
}

/// Products a rig can form faster than their defaults (each default is what [`RigExt`] uses
/// for a rig without this capability). Reached through [`RigExt`], which calls these when the
/// rig offers them ([`Capabilities::fast`]); every one is checked by [`check::check_rig`].
pub trait FastProducts: Rig {
    /// ∂R/∂c at (c, θ): dense M×n. Default: n products [`Rig::jvp_c`] with unit vectors.
    fn jacobian_c(&self, c: &[f64], theta: &[f64]) -> Mat<f64> {
        jacobian_c_by_jvp(self, c, theta)
    }
    /// The columns `cols` of ∂R/∂c (M×|cols|): cheaper than the whole Jacobian when only a few
    /// controls move (decimated and filtered trackers). Default: through
    /// [`RigExt::jacobian_c`].
    fn jacobian_c_cols(&self, c: &[f64], theta: &[f64], cols: &[usize]) -> Mat<f64> {
        jacobian_c_cols_by_jacobian(self, c, theta, cols)
    }
    /// (∂R/∂c)ᵀ r for the controls with `mask[j] == true` only (0 elsewhere): what a caller
    /// needs when only a few controls count (the γ2 term of fine-tuning). Default:
    /// [`Rig::vjp_c`], masked.
    fn vjp_c_masked(&self, c: &[f64], theta: &[f64], r: &[f64], mask: &[bool]) -> Vec<f64> {
        vjp_c_masked_by_vjp(self, c, theta, r, mask)
    }
    /// (∂R/∂c)ᵀ(∂R/∂c) (n×n). Default: through [`RigExt::jacobian_c`].
    fn gram_c(&self, c: &[f64], theta: &[f64]) -> Mat<f64> {
        linalg::gram(&RigExt::jacobian_c(self, c, theta))
    }
    /// This rig at one fixed θ, with what it can precompute for that θ, for the inner loops of
    /// trackers (many evaluations per frame): a joint rig's JᵀJ over its PSD layer, a PCA
    /// rig's S_expr·B, weighted Gram matrices and frame models, a blendshape rig's R(0) and
    /// JᵀJ ([`FixedAffine`], without combination shapes). Default: None (the plain products
    /// serve).
    fn fix_theta<'a>(&'a self, theta: &'a [f64]) -> Option<Box<dyn FixedRig + 'a>> {
        let _ = theta;
        None
    }
    /// (∂R/∂θ)ᵀλ + ∂/∂θ[rᵀ(∂R/∂c)y] in one pass: the two θ-products of a tracker's exact
    /// adjoint ([`crate::tracker::stationarity_vjp`]). Default: [`Rig::vjp_theta`] and
    /// [`Rig::vjp_theta_mixed`], summed.
    fn vjp_theta_pair(
        &self,
        c: &[f64],
        theta: &[f64],
        lambda: &[f64],
        y: &[f64],
        r: &[f64],
        subset: Option<&ParamSubset>,
    ) -> Vec<f64> {
        vjp_theta_pair_by_parts(self, c, theta, lambda, y, r, subset)
    }
    /// Σ_t α_t · [`RigExt::vjp_theta_pair`](c_t, θ, λ_t, y_t, r_t) on subset_t, added into
    /// `out` (packed on `to`; entries of a subset_t outside `to` are dropped): the sum of many
    /// tracker adjoints, e.g. fine-tuning's mean over expressions (Eq. 35/36b). Default: the
    /// terms' products in parallel, summed in order. A rig may form all terms in one pass over
    /// θ instead (blendshape rigs: per column, every expression at once, columns in parallel);
    /// the result must not depend on the thread count.
    fn vjp_theta_pair_sum(
        &self,
        theta: &[f64],
        terms: &[PairTerm<'_>],
        to: &ParamSubset,
        out: &mut [f64],
    ) {
        vjp_theta_pair_sum_by_terms(self, theta, terms, to, out)
    }
    /// The parameter blocks of the internal columns that are active (nonzero activation) at c:
    /// the per-expression parameter subset of Section 5.1. Default: the union of
    /// [`Rig::control_param_blocks`] over the nonzero controls.
    fn active_param_blocks(&self, c: &[f64]) -> ParamSubset {
        active_param_blocks_by_controls(self, c)
    }
}

/// Calibration support ([`Rig::calibration_mut`], [`Capabilities::calibration`]): what
/// Simon-Says calibration (Eq. 32/33) may do to a rig beyond replacing θ.
pub trait Calibration {
    /// Replaces the rest output R(0; θ) (a blendshape rig's neutral) — what Simon-Says
    /// calibration does with the performer's neutral capture.
    fn set_rest(&mut self, rest: &[f64]) -> crate::Result<()>;
    /// Lets the rig extend its parameterisation so that the fit of Eq. 33 can move, for each
    /// control j, the points `allowed[j]` (None = every point; a blendshape rig widens the
    /// support of its sparse shapes; new entries start at 0). Default: nothing to do.
    fn widen_for_fit(&mut self, allowed: &[Option<Vec<u32>>]) -> crate::Result<()> {
        let _ = allowed;
        Ok(())
    }
    /// The masked fit of Eq. 33 as a linear least-squares problem in per-vertex corrections
    /// of θ ([`LinearFit`]), when the rig is linear in θ with one 3-vector of θ per vertex and
    /// column (blendshape deltas); `None` means "use the generic iterative path".
    fn linear_fit(&self, fit: &MaskedFit) -> Option<crate::Result<LinearFit>> {
        let _ = fit;
        None
    }
}

/// The rig interface: R(c; θ) and its derivative products, what every rig must provide.
///
/// Conventions: `c` has length [`n_controls`](RigExt::n_controls), `theta` length
/// [`n_params`](RigExt::n_params), outputs length [`n_outputs`](RigExt::n_outputs). `theta` is
/// passed explicitly so that one rig structure serves both the animation rig θ_R and the
/// tracking rig θ_T; [`params`](RigExt::params) are the rig's own θ.
///
/// What a rig may offer beyond this is in [`Rig::capabilities`] ([`FastProducts`], the read
/// side of [`Calibration`], downcasting) and [`Rig::calibration_mut`]; the conveniences built
/// on top (n_controls, eval, jacobian_c, …) are [`RigExt`]'s, for every rig.
pub trait Rig: Send + Sync {
    /// Control names and bounds, and the rig's own parameters θ.
    fn inputs(&self) -> &Inputs;
    /// The same, to replace θ ([`RigExt::set_params`]).
    fn inputs_mut(&mut self) -> &mut Inputs;
    /// What the outputs are: M, their kind, the points they are grouped in, the topology.
    fn outputs(&self) -> Outputs<'_>;
    /// The rig's framework: its presets ([`crate::finetune::FinetuneOptions::for_framework`],
    /// [`crate::calibrate::CalibrateOptions::for_framework`]) and its name in reports and files.
    fn framework(&self) -> Framework;
    /// R(c; θ) written into `out` (length M).
    fn eval_into(&self, c: &[f64], theta: &[f64], out: &mut [f64]);
    /// (∂R/∂c)ᵀ r (length n).
    fn vjp_c(&self, c: &[f64], theta: &[f64], r: &[f64]) -> Vec<f64>;
    /// (∂R/∂c) δc (length M).
    fn jvp_c(&self, c: &[f64], theta: &[f64], dc: &[f64]) -> Vec<f64>;
    /// (∂R/∂θ)ᵀ λ at (c, θ). With `subset`, only the subset's entries, packed in block order;
    /// without, all P entries.
    fn vjp_theta(
        &self,
        c: &[f64],
        theta: &[f64],
        lambda: &[f64],
        subset: Option<&ParamSubset>,
    ) -> Vec<f64>;
    /// (∂R/∂θ) δθ at (c, θ) (length M).
    fn jvp_theta(&self, c: &[f64], theta: &[f64], dtheta: &[f64]) -> Vec<f64>;
    /// Mixed second-order product (∂/∂θ [ (∂R/∂c) y ])ᵀ r: the derivative with respect to θ of
    /// rᵀ (∂R/∂c) y, at (c, θ), y and r held fixed. Needed for the exact derivative of a tracker
    /// that does not reach zero residual.
    fn vjp_theta_mixed(
        &self,
        c: &[f64],
        theta: &[f64],
        y: &[f64],
        r: &[f64],
        subset: Option<&ParamSubset>,
    ) -> Vec<f64>;
    /// The parameter blocks of the internal columns (shapes, PSD controls) whose activation
    /// depends on control `j`: freezing these freezes everything control j can move. The
    /// contract the per-expression subsets (Section 5.1) and
    /// [`Tracker::prepare_reusing`](crate::tracker::Tracker::prepare_reusing) rely on: the
    /// column ∂R/∂c_j depends on θ only through these blocks.
    fn control_param_blocks(&self, j: usize) -> ParamSubset;
    /// Whether R is affine in c and, if not, its residual curvature Σ_m r_m ∇²_c R_m or why
    /// it has none ([`Curvature`]).
    fn curvature(&self) -> Curvature<'_>;
    /// The entries of θ that are lengths (scale with the rig's [`units`]): blendshape deltas,
    /// PCA expression bases, joint translations; not angles, log-scales or semantic maps.
    /// Fine-tuning's learning rate and γε act on θ per entry through it. Default: all of θ.
    fn length_params(&self) -> ParamSubset {
        ParamSubset::full(self.inputs().n_params())
    }
    /// What the rig offers beyond these products ([`Capabilities`]). Default: nothing.
    fn capabilities(&self) -> Capabilities<'_> {
        Capabilities::default()
    }
    /// Calibration support, for changing the rig ([`Calibration`]); `None`: the rig's rest
    /// output is not a free quantity and its parameterisation is fixed. Default: None.
    fn calibration_mut(&mut self) -> Option<&mut dyn Calibration> {
        None
    }
}

/// The conveniences every [`Rig`] has, built from its core products and its
/// [`capabilities`](Rig::capabilities): a capability the rig offers is used, else the
/// default of [`FastProducts`] / [`Calibration`] serves.
pub trait RigExt: Rig {
    /// Control names, in order.
    fn control_names(&self) -> &[String] {
        self.inputs().names()
    }
    /// Number of controls n.
    fn n_controls(&self) -> usize {
        self.inputs().n_controls()
    }
    /// Lower and upper bound of each control.
    fn bounds(&self) -> &[(f64, f64)] {
        self.inputs().bounds()
    }
    /// Index of a control by name.
    fn control_index(&self, name: &str) -> Option<usize> {
        self.inputs().index(name)
    }
    /// Number of parameters P.
    fn n_params(&self) -> usize {
        self.inputs().n_params()
    }
    /// The rig's own parameters θ.
    fn params(&self) -> &[f64] {
        self.inputs().params()
    }
    /// Replaces the rig's own parameters.
    fn set_params(&mut self, theta: &[f64]) {
        self.inputs_mut().set_params(theta)
    }
    /// Number of outputs M.
    fn n_outputs(&self) -> usize {
        self.outputs().len
    }
    /// Number of "points" the outputs are grouped in (vertices); used for *mean* per-point
    /// errors.
    fn n_points(&self) -> usize {
        self.outputs().points
    }
    /// What the outputs are.
    fn output_kind(&self) -> OutputKind {
        self.outputs().kind
    }
    /// Mesh topology, when the outputs are the vertices of a mesh.
    fn topology(&self) -> Option<&Topology> {
        self.outputs().topology
    }
    /// True when R is affine in c (so ∂R/∂c does not depend on c): [`Curvature::Affine`].
    fn is_affine_in_c(&self) -> bool {
        matches!(self.curvature(), Curvature::Affine)
    }
    /// Σ_m r_m ∇²_c R_m (n×n): the residual-curvature part of the tracker's Hessian. Zero for
    /// rigs affine in c and for rigs without it ([`Curvature::Unavailable`]).
    fn residual_hessian_c(&self, c: &[f64], theta: &[f64], r: &[f64]) -> Mat<f64> {
        match self.curvature() {
            Curvature::Exact(h) => h.residual_hessian_c(c, theta, r),
            Curvature::Affine | Curvature::Unavailable(_) => {
                Mat::zeros(self.n_controls(), self.n_controls())
            }
        }
    }
    /// R(c; θ).
    fn eval(&self, c: &[f64], theta: &[f64]) -> Vec<f64> {
        let mut out = vec![0.0; self.n_outputs()];
        self.eval_into(c, theta, &mut out);
        out
    }
    /// The rest output R(0; θ) (the neutral face).
    fn rest(&self, theta: &[f64]) -> Vec<f64> {
        self.eval(&vec![0.0; self.n_controls()], theta)
    }
    /// The rig's length scale s ([`units`]): the one set from its unit, else inferred from its
    /// geometry. Every length-dependent default is scaled by it.
    fn length_scale(&self) -> f64 {
        self.inputs()
            .length_scale()
            .unwrap_or_else(|| units::infer_length_scale(self))
    }
    /// [`FastProducts::jacobian_c`].
    fn jacobian_c(&self, c: &[f64], theta: &[f64]) -> Mat<f64> {
        match self.capabilities().fast {
            Some(f) => f.jacobian_c(c, theta),
            None => jacobian_c_by_jvp(self, c, theta),
        }
    }
    /// [`FastProducts::jacobian_c_cols`].
    fn jacobian_c_cols(&self, c: &[f64], theta: &[f64], cols: &[usize]) -> Mat<f64> {
        match self.capabilities().fast {
            Some(f) => f.jacobian_c_cols(c, theta, cols),
            None => jacobian_c_cols_by_jacobian(self, c, theta, cols),
        }
    }
    /// [`FastProducts::vjp_c_masked`].
    fn vjp_c_masked(&self, c: &[f64], theta: &[f64], r: &[f64], mask: &[bool]) -> Vec<f64> {
        match self.capabilities().fast {
            Some(f) => f.vjp_c_masked(c, theta, r, mask),
            None => vjp_c_masked_by_vjp(self, c, theta, r, mask),
        }
    }
    /// [`FastProducts::gram_c`].
    fn gram_c(&self, c: &[f64], theta: &[f64]) -> Mat<f64> {
        match self.capabilities().fast {
            Some(f) => f.gram_c(c, theta),
            None => linalg::gram(&self.jacobian_c(c, theta)),
        }
    }
    /// [`FastProducts::fix_theta`].
    fn fix_theta<'a>(&'a self, theta: &'a [f64]) -> Option<Box<dyn FixedRig + 'a>> {
        self.capabilities().fast.and_then(|f| f.fix_theta(theta))
    }
    /// [`FastProducts::vjp_theta_pair`].
    fn vjp_theta_pair(
        &self,
        c: &[f64],
        theta: &[f64],
        lambda: &[f64],
        y: &[f64],
        r: &[f64],
        subset: Option<&ParamSubset>,
    ) -> Vec<f64> {
        match self.capabilities().fast {
            Some(f) => f.vjp_theta_pair(c, theta, lambda, y, r, subset),
            None => vjp_theta_pair_by_parts(self, c, theta, lambda, y, r, subset),
        }
    }
    /// [`FastProducts::vjp_theta_pair_sum`] (Eq. 35/36b).
    fn vjp_theta_pair_sum(
        &self,
        theta: &[f64],
        terms: &[PairTerm<'_>],
        to: &ParamSubset,
        out: &mut [f64],
    ) {
        match self.capabilities().fast {
            Some(f) => f.vjp_theta_pair_sum(theta, terms, to, out),
            None => vjp_theta_pair_sum_by_terms(self, theta, terms, to, out),
        }
    }
    /// [`FastProducts::active_param_blocks`] (Section 5.1).
    fn active_param_blocks(&self, c: &[f64]) -> ParamSubset {
        match self.capabilities().fast {
            Some(f) => f.active_param_blocks(c),
            None => active_param_blocks_by_controls(self, c),
        }
    }
    /// [`Calibration::set_rest`]; a rig without calibration support returns an error naming
    /// the framework.
    fn set_rest(&mut self, rest: &[f64]) -> crate::Result<()> {
        let framework = self.framework();
        match self.calibration_mut() {
            Some(cal) => cal.set_rest(rest),
            None => Err(crate::Error::invalid(format!(
                "a {framework} rig cannot replace its rest output"
            ))),
        }
    }
    /// [`Calibration::widen_for_fit`] (Eq. 33); nothing to do without calibration support.
    fn widen_for_fit(&mut self, allowed: &[Option<Vec<u32>>]) -> crate::Result<()> {
        match self.calibration_mut() {
            Some(cal) => cal.widen_for_fit(allowed),
            None => Ok(()),
        }
    }
    /// [`Calibration::linear_fit`] (Eq. 33); `None` without calibration support.
    fn linear_fit(&self, fit: &MaskedFit) -> Option<crate::Result<LinearFit>> {
        self.capabilities()
            .calibration
            .and_then(|cal| cal.linear_fit(fit))
    }
    /// [`Capabilities::any`].
    fn as_any(&self) -> Option<&dyn std::any::Any> {
        self.capabilities().any
    }
}

impl<R: Rig + ?Sized> RigExt for R {}

/// ∂R/∂c from n products (∂R/∂c)e_j.
fn jacobian_c_by_jvp<R: Rig + ?Sized>(rig: &R, c: &[f64], theta: &[f64]) -> Mat<f64> {
    let n = rig.n_controls();
    let cols: Vec<Vec<f64>> = (0..n)
        .map(|j| {
            let mut e = vec![0.0; n];
            e[j] = 1.0;
            rig.jvp_c(c, theta, &e)
        })
        .collect();
    Mat::from_fn(rig.n_outputs(), n, |i, j| cols[j][i])
}

/// The columns `cols` of [`RigExt::jacobian_c`].
fn jacobian_c_cols_by_jacobian<R: Rig + ?Sized>(
    rig: &R,
    c: &[f64],
    theta: &[f64],
    cols: &[usize],
) -> Mat<f64> {
    let j = rig.jacobian_c(c, theta);
    Mat::from_fn(j.nrows(), cols.len(), |i, a| j[(i, cols[a])])
}

/// [`Rig::vjp_c`], zero outside `mask`.
fn vjp_c_masked_by_vjp<R: Rig + ?Sized>(
    rig: &R,
    c: &[f64],
    theta: &[f64],
    r: &[f64],
    mask: &[bool],
) -> Vec<f64> {
    let mut g = rig.vjp_c(c, theta, r);
    for (v, k) in g.iter_mut().zip(mask) {
        if !k {
            *v = 0.0;
        }
    }
    g
}

/// [`Rig::vjp_theta`] + [`Rig::vjp_theta_mixed`].
fn vjp_theta_pair_by_parts<R: Rig + ?Sized>(
    rig: &R,
    c: &[f64],
    theta: &[f64],
    lambda: &[f64],
    y: &[f64],
    r: &[f64],
    subset: Option<&ParamSubset>,
) -> Vec<f64> {
    let mut out = rig.vjp_theta(c, theta, lambda, subset);
    let mixed = rig.vjp_theta_mixed(c, theta, y, r, subset);
    for (o, m) in out.iter_mut().zip(&mixed) {
        *o += m;
    }
    out
}

/// The terms' [`RigExt::vjp_theta_pair`] in parallel, summed in order.
fn vjp_theta_pair_sum_by_terms<R: Rig + ?Sized>(
    rig: &R,
    theta: &[f64],
    terms: &[PairTerm<'_>],
    to: &ParamSubset,
    out: &mut [f64],
) {
    let parts: Vec<Vec<f64>> = terms
        .par_iter()
        .map(|t| rig.vjp_theta_pair(t.c, theta, t.lambda, t.y, t.r, Some(t.subset)))
        .collect();
    for (t, g) in terms.iter().zip(&parts) {
        t.subset.add_packed_into(g, t.alpha, to, out);
    }
}

/// The union of [`Rig::control_param_blocks`] over the nonzero controls of `c`.
fn active_param_blocks_by_controls<R: Rig + ?Sized>(rig: &R, c: &[f64]) -> ParamSubset {
    let blocks = (0..c.len())
        .filter(|&j| c[j] != 0.0)
        .flat_map(|j| rig.control_param_blocks(j).blocks().to_vec())
        .collect();
    ParamSubset::from_blocks(blocks)
}

/// (∂R/∂c)ᵀr through the columns of [`RigExt::jacobian_c`], for a rig whose
/// [`FastProducts::jacobian_c`] is its own (not built from `vjp_c`).
pub(in crate::rig) fn vjp_c_by_jacobian<R: Rig + ?Sized>(
    rig: &R,
    c: &[f64],
    theta: &[f64],
    r: &[f64],
) -> Vec<f64> {
    let j = rig.jacobian_c(c, theta);
    (0..j.ncols())
        .map(|k| linalg::dot(j.col_as_slice(k), r))
        .collect()
}

/// (∂R/∂c)δc through the columns of [`RigExt::jacobian_c_cols`] where δc is nonzero, for a
/// rig whose [`FastProducts::jacobian_c`] is its own (not built from `jvp_c`).
pub(in crate::rig) fn jvp_c_by_columns<R: Rig + ?Sized>(
    rig: &R,
    c: &[f64],
    theta: &[f64],
    dc: &[f64],
) -> Vec<f64> {
    let cols: Vec<usize> = (0..dc.len()).filter(|&i| dc[i] != 0.0).collect();
    if cols.is_empty() {
        return vec![0.0; rig.n_outputs()];
    }
    let y: Vec<f64> = cols.iter().map(|&i| dc[i]).collect();
    linalg::matvec(&rig.jacobian_c_cols(c, theta, &cols), &y)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A rig with the core products only (a linear rig's) and no capabilities: every default
    /// of [`RigExt`] serves.
    struct CoreOnly(LinearRig);

    impl Rig for CoreOnly {
        fn inputs(&self) -> &Inputs {
            self.0.inputs()
        }
        fn inputs_mut(&mut self) -> &mut Inputs {
            self.0.inputs_mut()
        }
        fn outputs(&self) -> Outputs<'_> {
            self.0.outputs()
        }
        fn framework(&self) -> Framework {
            Framework::Linear
        }
        fn eval_into(&self, c: &[f64], theta: &[f64], out: &mut [f64]) {
            self.0.eval_into(c, theta, out)
        }
        fn vjp_c(&self, c: &[f64], theta: &[f64], r: &[f64]) -> Vec<f64> {
            self.0.vjp_c(c, theta, r)
        }
        fn jvp_c(&self, c: &[f64], theta: &[f64], dc: &[f64]) -> Vec<f64> {
            self.0.jvp_c(c, theta, dc)
        }
        fn vjp_theta(
            &self,
            c: &[f64],
            theta: &[f64],
            lambda: &[f64],
            subset: Option<&ParamSubset>,
        ) -> Vec<f64> {
            self.0.vjp_theta(c, theta, lambda, subset)
        }
        fn jvp_theta(&self, c: &[f64], theta: &[f64], dtheta: &[f64]) -> Vec<f64> {
            self.0.jvp_theta(c, theta, dtheta)
        }
        fn vjp_theta_mixed(
            &self,
            c: &[f64],
            theta: &[f64],
            y: &[f64],
            r: &[f64],
            subset: Option<&ParamSubset>,
        ) -> Vec<f64> {
            self.0.vjp_theta_mixed(c, theta, y, r, subset)
        }
        fn control_param_blocks(&self, j: usize) -> ParamSubset {
            self.0.control_param_blocks(j)
        }
        fn curvature(&self) -> Curvature<'_> {
            Curvature::Unavailable("a test rig")
        }
    }

    #[test]
    fn a_rig_without_capabilities_gets_the_defaults_and_they_check() {
        let a: Vec<f64> = (0..15).map(|i| ((i * 7 % 5) as f64 - 2.0) * 0.3).collect();
        let rig = CoreOnly(LinearRig::new(5, 3, &a));
        let theta = rig.params().to_vec();
        let c = [0.4, 0.0, -0.7];
        let rep = check::check_rig(&rig, &c, &theta, 1e-6, 4, 3);
        assert!(rep.max() < 1e-6, "{rep:?}");
        // The defaults agree with the linear rig's own products.
        assert_eq!(
            rig.jacobian_c(&c, &theta),
            RigExt::jacobian_c(&rig.0, &c, &theta)
        );
        assert_eq!(
            rig.active_param_blocks(&c),
            RigExt::active_param_blocks(&rig.0, &c)
        );
        assert!(rig.fix_theta(&theta).is_none() && rig.as_any().is_none());
        assert!(!rig.is_affine_in_c());
        assert_eq!(
            rig.residual_hessian_c(&c, &theta, &[1.0; 5]),
            Mat::<f64>::zeros(3, 3)
        );
        let mut rig = rig;
        assert!(rig.set_rest(&[0.0; 5]).is_err());
        assert!(rig
            .linear_fit(&MaskedFit {
                controls: &[],
                targets: &[],
                masks: &[],
                weights: &[],
                theta0: &theta,
                free: &ParamSubset::full(theta.len()),
                reg: 0.0,
            })
            .is_none());
    }

    #[test]
    fn add_packed_into_matches_scatter_then_gather() {
        let to = ParamSubset::from_blocks(vec![2..6, 9..14, 20..22]);
        let from = ParamSubset::from_blocks(vec![3..5, 10..13, 21..22]);
        let packed: Vec<f64> = (0..from.len()).map(|i| i as f64 + 1.0).collect();
        let mut full = vec![0.0; 30];
        from.scatter(&packed, &mut full);
        let mut out = vec![0.0; to.len()];
        from.add_packed_into(&packed, 1.0, &to, &mut out);
        assert_eq!(out, to.gather(&full));
        // Twice, scaled: the sum lands on the same entries.
        from.add_packed_into(&packed, 0.5, &to, &mut out);
        let want: Vec<f64> = to.gather(&full).iter().map(|x| 1.5 * x).collect();
        assert_eq!(out, want);
    }
}
