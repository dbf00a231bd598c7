//! The affine fast path: a rig affine in c at one θ, R(c) = R(0) + Jc, reduced to the
//! controls. [`AffineModel`] holds R(0) and JᵀJ (and J itself when a caller wants it dense),
//! forms h = Jᵀ(v − R(0)) for targets and the reduced data term of one target
//! ([`AffineFrame`]): ‖R(c) − v‖² = cᵀGc − 2hᵀc + ‖v − R(0)‖², (∂R/∂c)ᵀr = Gc − h, at O(n²)
//! per evaluation. The bounded tracker's exact QP and [`FixedAffine`] (the
//! [`FixedRig`] of affine rigs) both use it.

use super::{FixedRig, FrameModel, Rig, RigExt};
use crate::linalg;
use faer::Mat;
use rayon::prelude::*;

/// Rows per block of the products of [`AffineModel::linear_terms`] with a dense J.
const ROWS: usize = 16384;

/// A rig affine in c at one θ: R(0; θ), JᵀJ, and J when formed dense. Owns its arrays (no
/// borrow of the rig), so a tracker can keep it across θ updates
/// ([`update_columns`](Self::update_columns)).
pub struct AffineModel {
    /// R(0; θ).
    pub rest: Vec<f64>,
    /// JᵀJ (n×n).
    pub gram: Mat<f64>,
    /// J = ∂R/∂c (M×n), when formed dense ([`dense`](Self::dense)).
    pub jac: Option<Mat<f64>>,
}

impl AffineModel {
    /// R(0) and JᵀJ from the rig's own products ([`RigExt::gram_c`]); J is not kept, and
    /// h = Jᵀ(v − R(0)) is one (sparse) product (∂R/∂c)ᵀ(v − R(0)) per target.
    pub fn from_products(rig: &dyn Rig, theta: &[f64]) -> Self {
        let zero = vec![0.0; rig.n_controls()];
        AffineModel {
            rest: rig.eval(&zero, theta),
            gram: rig.gram_c(&zero, theta),
            jac: None,
        }
    }
    /// R(0), the dense J and JᵀJ: then h for many targets is one matrix product (J read once
    /// per batch) and columns of J can be refreshed.
    pub fn dense(rig: &dyn Rig, theta: &[f64]) -> Self {
        let zero = vec![0.0; rig.n_controls()];
        let jac = rig.jacobian_c(&zero, theta);
        AffineModel {
            rest: rig.eval(&zero, theta),
            gram: linalg::gram(&jac),
            jac: Some(jac),
        }
    }
    /// True when J is dense with `m` rows and `n` columns.
    pub fn has_dense_jacobian(&self, m: usize, n: usize) -> bool {
        self.jac
            .as_ref()
            .is_some_and(|j| j.nrows() == m && j.ncols() == n)
    }
    /// Refreshes R(0), the columns `cols` of the dense J and their rows and columns of JᵀJ at
    /// θ (the other columns kept: their controls' parameters did not change); without a
    /// dense J only R(0).
    pub fn update_columns(&mut self, rig: &dyn Rig, theta: &[f64], cols: &[usize]) {
        let n = rig.n_controls();
        let zero = vec![0.0; n];
        self.rest = rig.eval(&zero, theta);
        let Some(jac) = self.jac.as_mut() else {
            return;
        };
        if cols.is_empty() {
            return;
        }
        let jc = rig.jacobian_c_cols(&zero, theta, cols);
        for (t, &j) in cols.iter().enumerate() {
            jac.col_as_slice_mut(j).copy_from_slice(jc.col_as_slice(t));
        }
        let gc = jac.transpose() * &jc;
        for (t, &j) in cols.iter().enumerate() {
            for i in 0..n {
                self.gram[(i, j)] = gc[(i, t)];
                self.gram[(j, i)] = gc[(i, t)];
            }
        }
    }
    /// h = Jᵀ(v − R(0)) for every target. With a dense J: one matrix product for all targets,
    /// split into fixed blocks of [`ROWS`] rows (in parallel) summed in order, so J is read
    /// once for the whole batch and the result does not depend on the thread count. Else the
    /// rig's (∂R/∂c)ᵀ product at c = 0, target by target.
    pub fn linear_terms(&self, rig: &dyn Rig, theta: &[f64], targets: &[&[f64]]) -> Vec<Vec<f64>> {
        let Some(jac) = &self.jac else {
            let zero = vec![0.0; rig.n_controls()];
            return targets
                .iter()
                .map(|t| rig.vjp_c(&zero, theta, &linalg::sub(t, &self.rest)))
                .collect();
        };
        let (m, k) = (self.rest.len(), targets.len());
        let starts: Vec<usize> = (0..m).step_by(ROWS).collect();
        let parts: Vec<Mat<f64>> = starts
            .par_iter()
            .map(|&r0| {
                let rows = ROWS.min(m - r0);
                let d = Mat::from_fn(rows, k, |i, t| targets[t][r0 + i] - self.rest[r0 + i]);
                jac.subrows(r0, rows).transpose() * &d
            })
            .collect();
        let mut h = Mat::<f64>::zeros(jac.ncols(), k);
        for p in &parts {
            h += p;
        }
        (0..k).map(|t| h.col_as_slice(t).to_vec()).collect()
    }
    /// The reduced data term of `target`, given its h = Jᵀ(target − R(0))
    /// ([`linear_terms`](Self::linear_terms)).
    pub fn frame(&self, target: &[f64], h: Vec<f64>) -> AffineFrame<'_> {
        AffineFrame {
            gram: &self.gram,
            h,
            dd: linalg::norm2(&linalg::sub(target, &self.rest)),
        }
    }
}

/// The reduced data term of one target v on an [`AffineModel`]:
/// ‖R(c) − v‖² = cᵀGc − 2hᵀc + ‖v − R(0)‖².
pub struct AffineFrame<'a> {
    gram: &'a Mat<f64>,
    h: Vec<f64>,
    dd: f64,
}

impl AffineFrame<'_> {
    /// ‖R(c) − v‖² given Gc.
    fn value_with(&self, c: &[f64], gc: &[f64]) -> f64 {
        linalg::dot(c, gc) - 2.0 * linalg::dot(&self.h, c) + self.dd
    }
}

impl FrameModel for AffineFrame<'_> {
    fn model(&self, c: &[f64]) -> (f64, Vec<f64>, Mat<f64>) {
        let (v, g) = self.value_grad(c);
        (v, g, self.gram.clone())
    }
    fn value(&self, c: &[f64]) -> f64 {
        self.value_with(c, &linalg::matvec(self.gram, c))
    }
    fn value_grad(&self, c: &[f64]) -> (f64, Vec<f64>) {
        let gc = linalg::matvec(self.gram, c);
        let v = self.value_with(c, &gc);
        (v, linalg::sub(&gc, &self.h))
    }
    fn value_roundoff(&self) -> f64 {
        64.0 * f64::EPSILON * self.dd
    }
}

/// A rig affine in c at one θ ([`FastProducts::fix_theta`](super::FastProducts::fix_theta) of
/// affine rigs): an [`AffineModel`] from the rig's products (R(0) and JᵀJ formed once, the
/// rig's own sparse products otherwise), and its reduced frame models.
pub struct FixedAffine<'a> {
    rig: &'a dyn Rig,
    theta: &'a [f64],
    model: AffineModel,
}

impl<'a> FixedAffine<'a> {
    /// `rig` (affine in c) at θ.
    pub fn new(rig: &'a dyn Rig, theta: &'a [f64]) -> Self {
        FixedAffine {
            rig,
            theta,
            model: AffineModel::from_products(rig, theta),
        }
    }
}

impl FixedRig for FixedAffine<'_> {
    fn eval(&self, c: &[f64]) -> Vec<f64> {
        self.rig.eval(c, self.theta)
    }
    fn vjp_c(&self, c: &[f64], r: &[f64]) -> Vec<f64> {
        self.rig.vjp_c(c, self.theta, r)
    }
    fn jvp_c(&self, c: &[f64], dc: &[f64]) -> Vec<f64> {
        self.rig.jvp_c(c, self.theta, dc)
    }
    fn gauss_newton(&self, _c: &[f64]) -> Mat<f64> {
        self.model.gram.clone()
    }
    fn frame_model(&self, target: &[f64]) -> Option<Box<dyn FrameModel + '_>> {
        let h = self
            .model
            .linear_terms(self.rig, self.theta, &[target])
            .remove(0);
        Some(Box::new(self.model.frame(target, h)))
    }
}
