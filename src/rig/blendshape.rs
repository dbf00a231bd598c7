//! `BlendshapeRig`: v = n + Σ_j c_j d_j + Σ_k (Π_{i∈k} c_i) d_k (ARKit / ICT style), θ = the
//! deltas. Each delta lives on a support (a vertex subset, or every vertex), so a sparse shape
//! costs only its support, and the rig is linear in θ — derivative products are plain gathers.

use super::{
    Capabilities, Curvature, FitColumn, FitExpression, Inputs, LinearFit, MaskedFit, Outputs,
    ParamSubset, Rig, RigExt, Topology,
};
use crate::error::{Error, Result};
use crate::linalg;
use faer::Mat;
use rayon::prelude::*;

/// One internal column of the rig: a shape (one control) or a combination (corrective) shape
/// driven by the product of several controls.
#[derive(Clone, Debug, PartialEq)]
struct Column {
    /// Controls whose product activates the column (one for a plain shape).
    controls: Vec<usize>,
    /// Vertex support (sorted, unique), or None for every vertex.
    support: Option<Vec<u32>>,
    /// Offset of the column's deltas in θ.
    offset: usize,
}

/// A plain shape, as given to [`BlendshapeRig::new`].
#[derive(Clone, Debug)]
pub struct Shape {
    /// Control name.
    pub name: String,
    /// Vertex support (sorted, unique) or None for a dense shape.
    pub support: Option<Vec<u32>>,
    /// Deltas, xyz per support vertex (3·|support|, or 3·V when dense).
    pub deltas: Vec<f64>,
}

impl Shape {
    /// A dense shape from a full delta vector; vertices whose delta is below `threshold`
    /// (max-abs) are dropped from the support when `threshold` is Some.
    pub fn from_dense(name: impl Into<String>, deltas: &[f64], threshold: Option<f64>) -> Shape {
        let name = name.into();
        match threshold {
            None => Shape {
                name,
                support: None,
                deltas: deltas.to_vec(),
            },
            Some(t) => {
                let mut support = Vec::new();
                let mut d = Vec::new();
                for (v, xyz) in deltas.chunks_exact(3).enumerate() {
                    if xyz.iter().any(|x| x.abs() > t) {
                        support.push(v as u32);
                        d.extend_from_slice(xyz);
                    }
                }
                Shape {
                    name,
                    support: Some(support),
                    deltas: d,
                }
            }
        }
    }
}

/// A combination (corrective) shape c_i c_j … d_ij….
#[derive(Clone, Debug)]
pub struct Combination {
    /// Indices of the controls whose product drives the shape (at least two, distinct).
    pub controls: Vec<usize>,
    /// Vertex support or None for dense.
    pub support: Option<Vec<u32>>,
    /// Deltas on the support.
    pub deltas: Vec<f64>,
}

/// A blendshape rig. See the module docs.
#[derive(Clone, Debug)]
pub struct BlendshapeRig {
    inputs: Inputs,
    neutral: Vec<f64>,
    columns: Vec<Column>,
    topology: Option<Topology>,
}

impl BlendshapeRig {
    /// A rig from a neutral (3·V) and its shapes; controls are bounded to [0, 1].
    pub fn new(neutral: Vec<f64>, shapes: Vec<Shape>) -> Result<Self> {
        if neutral.len() % 3 != 0 {
            return Err(Error::shape(
                "neutral",
                "a multiple of 3 coordinates",
                neutral.len(),
            ));
        }
        let nv = neutral.len() / 3;
        let mut names = Vec::with_capacity(shapes.len());
        let mut columns = Vec::with_capacity(shapes.len());
        let mut theta = Vec::new();
        for (j, s) in shapes.into_iter().enumerate() {
            if names.contains(&s.name) {
                return Err(Error::invalid(format!(
                    "duplicate control name `{}`",
                    s.name
                )));
            }
            check_support(&s.name, s.support.as_deref(), s.deltas.len(), nv)?;
            columns.push(Column {
                controls: vec![j],
                support: s.support,
                offset: theta.len(),
            });
            theta.extend_from_slice(&s.deltas);
            names.push(s.name);
        }
        let n = names.len();
        Ok(BlendshapeRig {
            inputs: Inputs::new(names, vec![(0.0, 1.0); n], theta),
            neutral,
            columns,
            topology: None,
        })
    }

    /// Adds a combination (corrective) shape; its deltas are appended to θ.
    pub fn add_combination(&mut self, combo: Combination) -> Result<()> {
        let n = self.inputs.names.len();
        let mut ctrl = combo.controls.clone();
        ctrl.sort_unstable();
        ctrl.dedup();
        if ctrl.len() < 2 || ctrl.len() != combo.controls.len() || ctrl.iter().any(|&i| i >= n) {
            return Err(Error::invalid(format!(
                "a combination needs at least two distinct controls below {n}, got {:?}",
                combo.controls
            )));
        }
        let label = ctrl
            .iter()
            .map(|&i| self.inputs.names[i].as_str())
            .collect::<Vec<_>>()
            .join("*");
        check_support(
            &label,
            combo.support.as_deref(),
            combo.deltas.len(),
            self.n_vertices(),
        )?;
        self.columns.push(Column {
            controls: ctrl,
            support: combo.support,
            offset: self.inputs.theta.len(),
        });
        self.inputs.theta.extend_from_slice(&combo.deltas);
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
        if let Some((i, _)) = bounds
            .iter()
            .enumerate()
            .find(|(_, b)| b.0.partial_cmp(&b.1).is_none_or(|o| o.is_gt()))
        {
            return Err(Error::invalid(format!(
                "bounds of `{}`: lower must not exceed upper",
                self.inputs.names[i]
            )));
        }
        self.inputs.bounds = bounds;
        Ok(())
    }
    /// Attaches mesh topology.
    pub fn set_topology(&mut self, t: Option<Topology>) {
        self.topology = t;
    }
    /// Number of vertices V.
    pub fn n_vertices(&self) -> usize {
        self.neutral.len() / 3
    }
    /// The neutral n (3·V).
    pub fn neutral(&self) -> &[f64] {
        &self.neutral
    }
    /// Replaces the neutral (same vertex count).
    pub fn set_neutral(&mut self, neutral: Vec<f64>) -> Result<()> {
        if neutral.len() != self.neutral.len() {
            return Err(Error::shape("neutral", self.neutral.len(), neutral.len()));
        }
        self.neutral = neutral;
        Ok(())
    }
    /// Number of combination shapes.
    pub fn n_combinations(&self) -> usize {
        self.columns.len() - self.inputs.names.len()
    }
    /// Controls of combination `k`.
    pub fn combination_controls(&self, k: usize) -> &[usize] {
        &self.columns[self.inputs.names.len() + k].controls
    }
    /// Number of internal columns (shapes + combinations).
    pub fn n_columns(&self) -> usize {
        self.columns.len()
    }
    /// Controls of internal column `k`.
    pub fn column_controls(&self, k: usize) -> &[usize] {
        &self.columns[k].controls
    }
    /// Vertex support of internal column `k` (None = every vertex).
    pub fn column_support(&self, k: usize) -> Option<&[u32]> {
        self.columns[k].support.as_deref()
    }
    /// θ range of internal column `k`.
    pub fn column_range(&self, k: usize) -> std::ops::Range<usize> {
        let c = &self.columns[k];
        c.offset..c.offset + 3 * self.support_len(c)
    }
    /// Dense delta (3·V) of internal column `k` under parameters `theta`.
    pub fn column_dense(&self, k: usize, theta: &[f64]) -> Vec<f64> {
        let mut out = vec![0.0; self.neutral.len()];
        self.add_column(k, 1.0, theta, &mut out);
        out
    }

    fn support_len(&self, c: &Column) -> usize {
        c.support.as_ref().map_or(self.n_vertices(), |s| s.len())
    }
    /// Activation of column k at c: the product of its controls.
    fn activation(&self, k: usize, c: &[f64]) -> f64 {
        self.columns[k].controls.iter().map(|&i| c[i]).product()
    }
    /// ∂activation_k/∂c_j.
    fn dactivation(&self, k: usize, j: usize, c: &[f64]) -> f64 {
        let ctrl = &self.columns[k].controls;
        if !ctrl.contains(&j) {
            return 0.0;
        }
        ctrl.iter().filter(|&&i| i != j).map(|&i| c[i]).product()
    }
    /// ∂²activation_k/∂c_a∂c_b (a ≠ b).
    fn d2activation(&self, k: usize, a: usize, b: usize, c: &[f64]) -> f64 {
        let ctrl = &self.columns[k].controls;
        if a == b || !ctrl.contains(&a) || !ctrl.contains(&b) {
            return 0.0;
        }
        ctrl.iter()
            .filter(|&&i| i != a && i != b)
            .map(|&i| c[i])
            .product()
    }
    /// out += alpha · d_k.
    fn add_column(&self, k: usize, alpha: f64, theta: &[f64], out: &mut [f64]) {
        if alpha == 0.0 {
            return;
        }
        let col = &self.columns[k];
        let r = self.column_range(k);
        let d = &theta[r];
        match &col.support {
            None => linalg::axpy(alpha, d, out),
            Some(s) => {
                for (t, &v) in s.iter().enumerate() {
                    let v = v as usize;
                    out[3 * v] += alpha * d[3 * t];
                    out[3 * v + 1] += alpha * d[3 * t + 1];
                    out[3 * v + 2] += alpha * d[3 * t + 2];
                }
            }
        }
    }
    /// d_kᵀ r.
    fn dot_column(&self, k: usize, theta: &[f64], r: &[f64]) -> f64 {
        let col = &self.columns[k];
        let d = &theta[self.column_range(k)];
        match &col.support {
            None => linalg::dot(d, r),
            Some(s) => {
                let mut acc = 0.0;
                for (t, &v) in s.iter().enumerate() {
                    let v = v as usize;
                    acc += d[3 * t] * r[3 * v]
                        + d[3 * t + 1] * r[3 * v + 1]
                        + d[3 * t + 2] * r[3 * v + 2];
                }
                acc
            }
        }
    }
    /// (∂R/∂c)ᵀ r, only for the controls in `mask` when given: a column none of whose
    /// controls is in the mask costs nothing.
    fn vjp_c_impl(&self, c: &[f64], theta: &[f64], r: &[f64], mask: Option<&[bool]>) -> Vec<f64> {
        let mut g = vec![0.0; self.inputs.names.len()];
        for k in 0..self.columns.len() {
            let ctrl = &self.columns[k].controls;
            let mut dk = None;
            for &i in ctrl {
                if mask.is_some_and(|m| !m[i]) {
                    continue;
                }
                let a = self.dactivation(k, i, c);
                if a != 0.0 {
                    let d = *dk.get_or_insert_with(|| self.dot_column(k, theta, r));
                    g[i] += a * d;
                }
            }
        }
        g
    }
    /// Writes Σ_t alpha_t · x_t restricted to column k's support into `out` (the column's θ
    /// block); one or two terms.
    fn gather_support(&self, k: usize, terms: &[(f64, &[f64])], out: &mut [f64]) {
        let at = |i: usize| -> f64 {
            match terms {
                [(a, x)] => a * x[i],
                [(a, x), (b, y)] => a * x[i] + b * y[i],
                _ => terms.iter().map(|(a, x)| a * x[i]).sum(),
            }
        };
        match &self.columns[k].support {
            None => {
                for (i, o) in out.iter_mut().enumerate() {
                    *o = at(i);
                }
            }
            Some(s) => {
                for (t, &v) in s.iter().enumerate() {
                    let v = 3 * v as usize;
                    out[3 * t] = at(v);
                    out[3 * t + 1] = at(v + 1);
                    out[3 * t + 2] = at(v + 2);
                }
            }
        }
    }
    /// Per-column weights → Σ_k Σ_t w_t[k] (x_t on support_k) packed into θ layout (or a
    /// subset), for one or two (weights, vector) terms. With a subset only its entries are
    /// written: the cost is the subset's size, never θ's.
    fn column_weighted_gather(
        &self,
        terms: &[(&[f64], &[f64])],
        subset: Option<&ParamSubset>,
    ) -> Vec<f64> {
        let live = |k: usize| terms.iter().any(|(w, _)| w[k] != 0.0);
        let col_terms =
            |k: usize| -> Vec<(f64, &[f64])> { terms.iter().map(|(w, x)| (w[k], *x)).collect() };
        let Some(s) = subset else {
            let mut full = vec![0.0; self.inputs.theta.len()];
            for k in (0..self.columns.len()).filter(|&k| live(k)) {
                let range = self.column_range(k);
                self.gather_support(k, &col_terms(k), &mut full[range]);
            }
            return full;
        };
        let mut out = vec![0.0; s.len()];
        let mut tmp = Vec::new();
        for k in (0..self.columns.len()).filter(|&k| live(k)) {
            let range = self.column_range(k);
            let parts: Vec<(std::ops::Range<usize>, usize)> = s.overlaps(range.clone()).collect();
            match parts.as_slice() {
                [] => {}
                [(part, off)] if *part == range => {
                    self.gather_support(k, &col_terms(k), &mut out[*off..*off + range.len()]);
                }
                _ => {
                    tmp.resize(range.len(), 0.0);
                    self.gather_support(k, &col_terms(k), &mut tmp);
                    for (part, off) in parts {
                        let src = &tmp[part.start - range.start..part.end - range.start];
                        out[off..off + part.len()].copy_from_slice(src);
                    }
                }
            }
        }
        out
    }
    /// out[e] += a·x[i(e)] + b·y[i(e)] over the column-local θ entries `entries` of column k
    /// (entry e is coordinate e mod 3 of support vertex e / 3).
    #[allow(clippy::too_many_arguments)]
    fn accumulate_entries(
        &self,
        k: usize,
        (a, x): (f64, &[f64]),
        (b, y): (f64, &[f64]),
        entries: std::ops::Range<usize>,
        out: &mut [f64],
    ) {
        match &self.columns[k].support {
            None => {
                for e in entries {
                    out[e] += a * x[e] + b * y[e];
                }
            }
            Some(s) => {
                for e in entries {
                    let i = 3 * s[e / 3] as usize + e % 3;
                    out[e] += a * x[i] + b * y[i];
                }
            }
        }
    }
    /// Column activations a_k(c) (the weights of (∂R/∂θ)ᵀλ).
    fn activations(&self, c: &[f64]) -> Vec<f64> {
        (0..self.columns.len())
            .map(|k| self.activation(k, c))
            .collect()
    }
    /// Σ_i ∂a_k/∂c_i y_i per column (the weights of the mixed product).
    fn dactivations_y(&self, c: &[f64], y: &[f64]) -> Vec<f64> {
        (0..self.columns.len())
            .map(|k| {
                self.columns[k]
                    .controls
                    .iter()
                    .map(|&i| self.dactivation(k, i, c) * y[i])
                    .sum()
            })
            .collect()
    }
}

fn check_support(name: &str, support: Option<&[u32]>, n_deltas: usize, nv: usize) -> Result<()> {
    match support {
        None => {
            if n_deltas != 3 * nv {
                return Err(Error::shape(
                    format!("deltas of shape `{name}`"),
                    3 * nv,
                    n_deltas,
                ));
            }
        }
        Some(s) => {
            if n_deltas != 3 * s.len() {
                return Err(Error::shape(
                    format!("deltas of shape `{name}`"),
                    3 * s.len(),
                    n_deltas,
                ));
            }
            if s.windows(2).any(|w| w[0] >= w[1]) {
                return Err(Error::invalid(format!(
                    "support of shape `{name}` must be sorted and unique"
                )));
            }
            if let Some(&last) = s.last() {
                if last as usize >= nv {
                    return Err(Error::invalid(format!(
                        "support of shape `{name}` indexes vertex {last}, the rig has {nv}"
                    )));
                }
            }
        }
    }
    Ok(())
}

impl Rig for BlendshapeRig {
    fn inputs(&self) -> &Inputs {
        &self.inputs
    }
    fn inputs_mut(&mut self) -> &mut Inputs {
        &mut self.inputs
    }
    fn outputs(&self) -> Outputs<'_> {
        Outputs::vertices(self.neutral.len(), self.topology.as_ref())
    }
    fn framework(&self) -> super::Framework {
        super::Framework::Blendshape
    }
    /// Affine without combination shapes; else the exact curvature of the combinations.
    fn curvature(&self) -> Curvature<'_> {
        if self.columns.len() == self.inputs.names.len() {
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
        out.copy_from_slice(&self.neutral);
        for k in 0..self.columns.len() {
            self.add_column(k, self.activation(k, c), theta, out);
        }
    }
    fn vjp_c(&self, c: &[f64], theta: &[f64], r: &[f64]) -> Vec<f64> {
        self.vjp_c_impl(c, theta, r, None)
    }
    fn jvp_c(&self, c: &[f64], theta: &[f64], dc: &[f64]) -> Vec<f64> {
        let mut out = vec![0.0; self.neutral.len()];
        for k in 0..self.columns.len() {
            let w: f64 = self.columns[k]
                .controls
                .iter()
                .filter(|&&i| dc[i] != 0.0)
                .map(|&i| self.dactivation(k, i, c) * dc[i])
                .sum();
            self.add_column(k, w, theta, &mut out);
        }
        out
    }
    fn vjp_theta(
        &self,
        c: &[f64],
        _theta: &[f64],
        lambda: &[f64],
        subset: Option<&ParamSubset>,
    ) -> Vec<f64> {
        self.column_weighted_gather(&[(&self.activations(c), lambda)], subset)
    }
    fn jvp_theta(&self, c: &[f64], _theta: &[f64], dtheta: &[f64]) -> Vec<f64> {
        let mut out = vec![0.0; self.neutral.len()];
        for k in 0..self.columns.len() {
            self.add_column(k, self.activation(k, c), dtheta, &mut out);
        }
        out
    }
    fn vjp_theta_mixed(
        &self,
        c: &[f64],
        _theta: &[f64],
        y: &[f64],
        r: &[f64],
        subset: Option<&ParamSubset>,
    ) -> Vec<f64> {
        // (∂R/∂c) y = Σ_k (Σ_i ∂a_k/∂c_i y_i) d_k, linear in the deltas.
        self.column_weighted_gather(&[(&self.dactivations_y(c, y), r)], subset)
    }
    fn control_param_blocks(&self, j: usize) -> ParamSubset {
        ParamSubset::from_blocks(
            (0..self.columns.len())
                .filter(|&k| self.columns[k].controls.contains(&j))
                .map(|k| self.column_range(k))
                .collect(),
        )
    }
}

impl super::FastProducts for BlendshapeRig {
    fn jacobian_c(&self, c: &[f64], theta: &[f64]) -> Mat<f64> {
        let n = self.inputs.names.len();
        let mut j = Mat::<f64>::zeros(self.neutral.len(), n);
        for k in 0..self.columns.len() {
            for &i in &self.columns[k].controls {
                let a = self.dactivation(k, i, c);
                self.add_column(k, a, theta, j.col_as_slice_mut(i));
            }
        }
        j
    }
    fn jacobian_c_cols(&self, c: &[f64], theta: &[f64], cols: &[usize]) -> Mat<f64> {
        let mut j = Mat::<f64>::zeros(self.neutral.len(), cols.len());
        for k in 0..self.columns.len() {
            for (a, &i) in cols.iter().enumerate() {
                if self.columns[k].controls.contains(&i) {
                    let d = self.dactivation(k, i, c);
                    self.add_column(k, d, theta, j.col_as_slice_mut(a));
                }
            }
        }
        j
    }
    fn vjp_c_masked(&self, c: &[f64], theta: &[f64], r: &[f64], mask: &[bool]) -> Vec<f64> {
        self.vjp_c_impl(c, theta, r, Some(mask))
    }
    fn gram_c(&self, c: &[f64], theta: &[f64]) -> Mat<f64> {
        linalg::gram(&super::FastProducts::jacobian_c(self, c, theta))
    }
    /// Without combination shapes: R(0) and JᵀJ once, reduced frame models ([`FixedAffine`]).
    fn fix_theta<'a>(&'a self, theta: &'a [f64]) -> Option<Box<dyn super::FixedRig + 'a>> {
        self.is_affine_in_c()
            .then(|| Box::new(super::FixedAffine::new(self, theta)) as Box<dyn super::FixedRig>)
    }
    fn vjp_theta_pair(
        &self,
        c: &[f64],
        _theta: &[f64],
        lambda: &[f64],
        y: &[f64],
        r: &[f64],
        subset: Option<&ParamSubset>,
    ) -> Vec<f64> {
        let (a, dy) = (self.activations(c), self.dactivations_y(c, y));
        self.column_weighted_gather(&[(&a, lambda), (&dy, r)], subset)
    }
    /// Per column (in parallel; each column's entries of `out` are its own): Σ_t α_t (a_k(c_t)
    /// λ_t + ∂a_k·y_t r_t) on its support, the terms in order. One pass over θ for all terms,
    /// instead of one packed vector per term summed afterwards.
    fn vjp_theta_pair_sum(
        &self,
        _theta: &[f64],
        terms: &[super::PairTerm<'_>],
        to: &ParamSubset,
        out: &mut [f64],
    ) {
        let weights: Vec<(Vec<f64>, Vec<f64>)> = terms
            .par_iter()
            .map(|t| (self.activations(t.c), self.dactivations_y(t.c, t.y)))
            .collect();
        type Part = (std::ops::Range<usize>, usize);
        // The columns `to` meets, in θ order: their entries of `out` are disjoint spans in the
        // same order, so `out` splits into one slice per column.
        let mut cols: Vec<(usize, std::ops::Range<usize>, Vec<Part>)> = (0..self.columns.len())
            .filter_map(|k| {
                let range = self.column_range(k);
                let parts: Vec<Part> = to.overlaps(range.clone()).collect();
                (!parts.is_empty()).then_some((k, range, parts))
            })
            .collect();
        cols.sort_by_key(|c| c.1.start);
        let mut jobs = Vec::with_capacity(cols.len());
        let mut rest: &mut [f64] = out;
        let mut pos = 0;
        for (k, range, parts) in &cols {
            let lo = parts[0].1;
            let last = parts.last().expect("nonempty");
            let hi = last.1 + last.0.len();
            let (_, tail) = std::mem::take(&mut rest).split_at_mut(lo - pos);
            let (span, tail) = tail.split_at_mut(hi - lo);
            rest = tail;
            pos = hi;
            jobs.push((*k, range.clone(), parts, lo, span));
        }
        jobs.into_par_iter()
            .for_each(|(k, range, parts, lo, span)| {
                let mut col = vec![0.0; range.len()];
                let mut any = false;
                for (t, (a, dy)) in terms.iter().zip(&weights) {
                    let (wa, wb) = (t.alpha * a[k], t.alpha * dy[k]);
                    if wa == 0.0 && wb == 0.0 {
                        continue;
                    }
                    for (sr, _) in t.subset.overlaps(range.clone()) {
                        let entries = sr.start - range.start..sr.end - range.start;
                        self.accumulate_entries(k, (wa, t.lambda), (wb, t.r), entries, &mut col);
                        any = true;
                    }
                }
                if any {
                    for (part, off) in parts {
                        let src = &col[part.start - range.start..part.end - range.start];
                        linalg::axpy(1.0, src, &mut span[off - lo..off - lo + part.len()]);
                    }
                }
            });
    }
    fn active_param_blocks(&self, c: &[f64]) -> ParamSubset {
        ParamSubset::from_blocks(
            (0..self.columns.len())
                .filter(|&k| self.activation(k, c) != 0.0)
                .map(|k| self.column_range(k))
                .collect(),
        )
    }
}

impl super::ResidualCurvature for BlendshapeRig {
    fn residual_hessian_c(&self, c: &[f64], theta: &[f64], r: &[f64]) -> Mat<f64> {
        let n = self.inputs.names.len();
        let mut h = Mat::<f64>::zeros(n, n);
        for k in n..self.columns.len() {
            let ctrl = &self.columns[k].controls;
            let dr = self.dot_column(k, theta, r);
            for &a in ctrl {
                for &b in ctrl {
                    h[(a, b)] += self.d2activation(k, a, b, c) * dr;
                }
            }
        }
        h
    }
}

impl super::Calibration for BlendshapeRig {
    fn set_rest(&mut self, rest: &[f64]) -> Result<()> {
        self.set_neutral(rest.to_vec())
    }
    fn widen_for_fit(&mut self, allowed: &[Option<Vec<u32>>]) -> Result<()> {
        if allowed.len() != self.inputs.names.len() {
            return Err(Error::shape(
                "allowed points per control",
                self.inputs.names.len(),
                allowed.len(),
            ));
        }
        let nv = self.n_vertices();
        let mut theta = Vec::with_capacity(self.inputs.theta.len());
        let mut columns = self.columns.clone();
        for k in 0..self.columns.len() {
            let old = &self.columns[k];
            let old_d = &self.inputs.theta[self.column_range(k)];
            let mut want: Option<Vec<bool>> = old.support.as_ref().map(|s| {
                let mut w = vec![false; nv];
                s.iter().for_each(|&v| w[v as usize] = true);
                w
            });
            for m in old.controls.iter().map(|&j| &allowed[j]) {
                match (m, want.as_mut()) {
                    (None, _) => want = None,
                    (Some(idx), Some(w)) => idx
                        .iter()
                        .filter(|&&v| (v as usize) < nv)
                        .for_each(|&v| w[v as usize] = true),
                    (Some(_), None) => {}
                }
            }
            let new_support: Option<Vec<u32>> =
                want.map(|w| (0..nv as u32).filter(|&v| w[v as usize]).collect());
            // Re-lay the deltas on the new support (new points start at 0).
            let mut d = vec![0.0; 3 * new_support.as_ref().map_or(nv, |s| s.len())];
            let pos = |v: usize| -> Option<usize> {
                match &new_support {
                    None => Some(v),
                    Some(s) => s.binary_search(&(v as u32)).ok(),
                }
            };
            match &old.support {
                None => {
                    for v in 0..nv {
                        if let Some(t) = pos(v) {
                            d[3 * t..3 * t + 3].copy_from_slice(&old_d[3 * v..3 * v + 3]);
                        }
                    }
                }
                Some(s) => {
                    for (t0, &v) in s.iter().enumerate() {
                        if let Some(t) = pos(v as usize) {
                            d[3 * t..3 * t + 3].copy_from_slice(&old_d[3 * t0..3 * t0 + 3]);
                        }
                    }
                }
            }
            columns[k].support = new_support;
            columns[k].offset = theta.len();
            theta.extend_from_slice(&d);
        }
        self.columns = columns;
        self.inputs.theta = theta;
        Ok(())
    }
    fn linear_fit(&self, fit: &MaskedFit) -> Option<Result<LinearFit>> {
        Some(self.linear_fit_impl(fit))
    }
}

impl BlendshapeRig {
    /// Eq. 33 for a blendshape rig as a [`LinearFit`]: the rig is linear in its deltas, so the
    /// unknowns are per-vertex corrections of the free columns that some expression activates.
    fn linear_fit_impl(&self, fit: &MaskedFit) -> Result<LinearFit> {
        let nv = self.n_vertices();
        let ne = fit.controls.len();
        if fit.targets.len() != ne || fit.masks.len() != ne || fit.weights.len() != ne {
            return Err(Error::invalid(
                "calibration: controls, targets, masks and weights differ in count",
            ));
        }
        for (e, t) in fit.targets.iter().enumerate() {
            if t.len() != self.neutral.len() {
                return Err(Error::shape(
                    format!("calibration target {e}"),
                    self.neutral.len(),
                    t.len(),
                ));
            }
        }
        let free_col: Vec<bool> = (0..self.columns.len())
            .map(|k| {
                let r = self.column_range(k);
                fit.free
                    .blocks()
                    .iter()
                    .any(|b| b.start <= r.start && r.end <= b.end && r.start < r.end)
            })
            .collect();
        let act: Vec<Vec<f64>> = fit.controls.iter().map(|c| self.activations(c)).collect();
        let unknown: Vec<usize> = (0..self.columns.len())
            .filter(|&k| free_col[k] && (0..ne).any(|e| act[e][k] != 0.0))
            .collect();
        let columns = unknown
            .iter()
            .map(|&k| {
                let col = &self.columns[k];
                let support: Vec<u32> = match &col.support {
                    None => (0..nv as u32).collect(),
                    Some(s) => s.clone(),
                };
                let d = &fit.theta0[self.column_range(k)];
                let norm: Vec<f64> = d
                    .chunks_exact(3)
                    .map(|x| (x[0] * x[0] + x[1] * x[1] + x[2] * x[2]).sqrt())
                    .collect();
                let mx = norm.iter().cloned().fold(0.0, f64::max);
                FitColumn {
                    support,
                    offset: col.offset,
                    magnitude: norm
                        .iter()
                        .map(|x| if mx > 0.0 { x / mx } else { 0.0 })
                        .collect(),
                }
            })
            .collect();
        let expressions = (0..ne)
            .into_par_iter()
            .map(|e| {
                let mut mask = vec![fit.masks[e].is_none(); nv];
                if let Some(idx) = &fit.masks[e] {
                    for &v in idx {
                        if (v as usize) < nv {
                            mask[v as usize] = true;
                        }
                    }
                }
                FitExpression {
                    weight: fit.weights[e],
                    activation: unknown.iter().map(|&k| act[e][k]).collect(),
                    mask,
                    residual: linalg::sub(
                        &fit.targets[e],
                        &self.eval(&fit.controls[e], fit.theta0),
                    ),
                }
            })
            .collect();
        Ok(LinearFit {
            n_vertices: nv,
            columns,
            expressions,
        })
    }
}
