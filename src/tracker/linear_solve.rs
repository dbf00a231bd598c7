//! The linear-solve tracker of Section 3.1: c = Â⁺(v − R(0)) for a rig affine in c, by the
//! inverse, least squares, the pseudo-inverse, or Levenberg-Marquardt on the normal equations.

use super::{
    check_target, stationarity_vjp, Differentiability, PreparedTracker, TrackRequest, TrackResult,
    Tracker,
};
use crate::error::{Error, Result};
use crate::linalg;
use crate::optim::qp::VarState;
use crate::rig::{ParamSubset, Rig, RigExt};
use faer::Mat;

/// How Âc = v is solved.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LinearSolve {
    /// Â⁻¹ (square, invertible Â).
    Inverse,
    /// (ÂᵀÂ)⁻¹Âᵀ (full column rank).
    LeastSquares,
    /// Â⁺, the minimum-norm solution (any rank).
    PseudoInverse,
    /// (ÂᵀÂ + μI)⁻¹Âᵀ.
    LevenbergMarquardt {
        /// Damping μ.
        mu: f64,
    },
}

/// The linear-solve tracker. Ignores control bounds (it is the unconstrained inverse).
#[derive(Clone, Debug)]
pub struct LinearSolveTracker {
    /// The solve.
    pub method: LinearSolve,
}

impl LinearSolveTracker {
    /// A tracker solving with `method`.
    pub fn new(method: LinearSolve) -> Self {
        LinearSolveTracker { method }
    }
}

struct Prepared<'a> {
    rig: &'a dyn Rig,
    theta: &'a [f64],
    rest: Vec<f64>,
    /// c = S (v − rest).
    solve: Mat<f64>,
    /// ∂R/∂c = Â.
    a: Mat<f64>,
    /// LM damping μ (0 for the other solves).
    mu: f64,
    /// Tracker Hessian (×N/2) for the exact derivative: ÂᵀÂ + μI, formed on first use (the
    /// inverse and the pseudo-inverse do not need ÂᵀÂ to track).
    hess: std::sync::OnceLock<Mat<f64>>,
}

/// ÂᵀÂ + μI.
fn damped_gram(a: &Mat<f64>, mu: f64) -> Mat<f64> {
    let mut g = linalg::gram(a);
    for i in 0..g.nrows() {
        g[(i, i)] += mu;
    }
    g
}

impl Tracker for LinearSolveTracker {
    fn name(&self) -> String {
        format!("linear-solve ({:?})", self.method)
    }
    fn differentiability(&self) -> Differentiability {
        Differentiability::Exact
    }
    fn prepare<'a>(
        &'a self,
        rig: &'a dyn Rig,
        theta: &'a [f64],
    ) -> Result<Box<dyn PreparedTracker + 'a>> {
        if !rig.is_affine_in_c() {
            return Err(Error::invalid(format!(
                "the linear-solve tracker needs a rig affine in its controls; this {} rig is not",
                rig.framework()
            )));
        }
        let n = rig.n_controls();
        let zero = vec![0.0; n];
        let a = rig.jacobian_c(&zero, theta);
        let m = a.nrows();
        let hess = std::sync::OnceLock::new();
        let (solve, mu) = match self.method {
            LinearSolve::Inverse => {
                if m != n {
                    return Err(Error::invalid(format!(
                        "the inverse needs a square rig, this one is {m}×{n}"
                    )));
                }
                let inv = linalg::lu_solve_mat(&a, &Mat::identity(n, n)).ok_or_else(|| {
                    Error::numerical(
                        "the tracking rig Â is singular",
                        "use least squares, the pseudo-inverse or LM",
                    )
                })?;
                (inv, 0.0)
            }
            LinearSolve::LeastSquares => {
                if m < n {
                    return Err(Error::invalid(format!(
                        "least squares needs M ≥ n, this rig is {m}×{n}"
                    )));
                }
                let gram = hess.get_or_init(|| damped_gram(&a, 0.0));
                let s = linalg::lu_solve_mat(gram, &a.transpose().to_owned()).ok_or_else(|| {
                    Error::numerical("ÂᵀÂ is singular", "use the pseudo-inverse or LM")
                })?;
                (s, 0.0)
            }
            LinearSolve::PseudoInverse => (linalg::pinv(&a, 1e-12), 0.0),
            LinearSolve::LevenbergMarquardt { mu } => {
                let g = hess.get_or_init(|| damped_gram(&a, mu));
                (
                    linalg::sym_solve_mat(g, &a.transpose().to_owned(), 1e-14),
                    mu,
                )
            }
        };
        Ok(Box::new(Prepared {
            rig,
            theta,
            rest: rig.eval(&zero, theta),
            solve,
            a,
            mu,
            hess,
        }))
    }
}

impl PreparedTracker for Prepared<'_> {
    fn rig(&self) -> &dyn Rig {
        self.rig
    }
    fn theta(&self) -> &[f64] {
        self.theta
    }
    fn track(&self, req: &TrackRequest) -> Result<TrackResult> {
        check_target(self.rig, req.target)?;
        super::no_prior("linear-solve", req)?;
        if req.free.is_some() {
            return Err(Error::invalid(
                "the linear-solve tracker has no decimated variant",
            ));
        }
        let d = linalg::sub(req.target, &self.rest);
        let c = linalg::matvec(&self.solve, &d);
        let (res, _) = super::residual(self.rig, &c, self.theta, req.target);
        Ok(TrackResult {
            state: vec![VarState::Free; c.len()],
            controls: c,
            converged: true,
            iterations: 1,
            objective: res,
            residual: res,
            kkt: f64::NAN,
        })
    }
    fn tracker_vjp(
        &self,
        req: &TrackRequest,
        result: &TrackResult,
        w: &[f64],
        subset: Option<&ParamSubset>,
    ) -> Option<Result<Vec<f64>>> {
        let c = &result.controls;
        let r = linalg::sub(&self.rig.eval(c, self.theta), req.target);
        Some(Ok(stationarity_vjp(
            self.rig,
            self.theta,
            c,
            r,
            self.hess.get_or_init(|| damped_gram(&self.a, self.mu)),
            &result.moving(),
            w,
            subset,
            None,
        )))
    }
}
