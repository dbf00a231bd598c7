//! Projected Levenberg-Marquardt for  min f(x) + λ‖x‖₁,  l ≤ x ≤ u,  f a sum of squares.
//!
//! A solver of the bounded tracker's subproblem, as the QP is: not a descent loop of
//! [`super::minimize`] (whose step rules are for smooth unconstrained objectives), but a
//! sequence of exact bounded-L1 QPs ending on the KKT residual of this problem. Its step
//! control is fixed: damping ×1/3 on an accepted step (down to `MU_FLOOR`), ×4 and a retry
//! on a rejected one (30 tries a step), a Newton step when Gauss-Newton is slow (`SLOW`), and
//! at most 8 polishing Newton steps; the caller sets the tolerance, the step budget and the
//! initial damping ([`LmOptions`]).
//!
//! Each step minimises the damped Gauss-Newton model of f plus the exact L1 and bound terms
//! with the active-set QP ([`super::qp::solve`]), accepts it when the true objective decreases,
//! and adapts the damping. Stops when the KKT residual of the true problem meets the tolerance.
//! When the objective decrease is no longer resolvable in f64 before that (the LM loop finds
//! no strictly decreasing step), a few undamped Newton steps (Gauss-Newton plus the residual
//! curvature when the problem knows it, [`GaussNewtonProblem::residual_curvature`]) are tried
//! that are accepted on a decrease of the KKT residual instead (with the objective not above
//! its value by more than round-off): near a solution the KKT residual still resolves progress
//! that the objective, quadratic in the distance, no longer can.
//!
//! The same Newton step is tried inside the loop once Gauss-Newton is undamped (damping at
//! most the default initial one, `NEWTON_MU`) and slow (a step leaving more than a tenth of
//! the KKT residual, `SLOW`), when the problem knows its residual curvature: at a nonzero
//! residual Gauss-Newton converges only linearly. On the skinned MetaHuman-scale joint rig a
//! warm-started frame's Gauss-Newton steps each leave ≈ 0.4 of the KKT residual; with the
//! switch a frame ends in ≈ 3 steps and 2 Newton steps (≈ 20 steps when the switch waited
//! for the damping to reach `MU_FLOOR`). `--log trace` prints each solve's counts.

use super::qp::{self, QpOptions};
use crate::error::Result;
use crate::linalg;
use faer::Mat;

/// A least-squares problem seen through its Gauss-Newton model.
pub trait GaussNewtonProblem {
    /// f(x), ∇f(x) and the Gauss-Newton curvature (2/N)·JᵀJ at x.
    fn model(&mut self, x: &[f64]) -> Result<(f64, Vec<f64>, Mat<f64>)>;
    /// f(x) alone.
    fn value(&mut self, x: &[f64]) -> Result<f64>;
    /// An absolute bound of the round-off of f (default 0: f is a sum of squares, exact to
    /// its last digits). A reduced form that cancels large terms states its own.
    fn value_roundoff(&self) -> f64 {
        0.0
    }
    /// The curvature f has beyond Gauss-Newton at x ((2/N)·Σ r_m ∇²R_m for a sum of squares),
    /// when the problem knows it (default None). The polish then takes Newton steps, which
    /// converge quadratically where Gauss-Newton's converge only linearly (residual ≠ 0).
    fn residual_curvature(&mut self, x: &[f64]) -> Result<Option<Mat<f64>>> {
        let _ = x;
        Ok(None)
    }
}

/// Options of [`projected_lm`].
#[derive(Clone, Debug)]
pub struct LmOptions {
    /// KKT tolerance relative to the problem scale (default 1e-9).
    pub kkt_tol: f64,
    /// Maximum accepted steps (default 100).
    pub max_iters: usize,
    /// Initial damping relative to max diag of the curvature (default 1e-6).
    pub mu0: f64,
}

impl Default for LmOptions {
    fn default() -> Self {
        LmOptions {
            kkt_tol: 1e-9,
            max_iters: 100,
            mu0: 1e-6,
        }
    }
}

/// Outcome of [`projected_lm`].
#[derive(Clone, Debug)]
pub struct LmResult {
    /// The answer.
    pub x: Vec<f64>,
    /// f(x) + λ‖x‖₁.
    pub objective: f64,
    /// Accepted steps.
    pub iterations: usize,
    /// KKT residual (absolute).
    pub kkt: f64,
    /// True when the KKT tolerance was met.
    pub converged: bool,
    /// ∇f at the answer.
    pub grad: Vec<f64>,
}

fn diag_max(h: &Mat<f64>) -> f64 {
    (0..h.nrows()).map(|i| h[(i, i)]).fold(0.0f64, f64::max)
}

/// A point of the iteration: x, ∇f, the Gauss-Newton curvature, f + λ‖x‖₁ and the KKT
/// residual.
type Point = (Vec<f64>, Vec<f64>, Mat<f64>, f64, f64);

/// One undamped Newton step from x (Gauss-Newton `h` plus the residual curvature when the
/// problem knows it), taken when it lowers the KKT residual without raising the objective
/// beyond round-off: the new point; None otherwise, and None at once when the problem has no
/// residual curvature and `needs_curvature` (the step would be the Gauss-Newton step).
#[allow(clippy::too_many_arguments)]
fn newton_step(
    p: &mut dyn GaussNewtonProblem,
    x: &[f64],
    g: &[f64],
    h: &Mat<f64>,
    dmax: f64,
    lambda: f64,
    l: &[f64],
    u: &[f64],
    obj: f64,
    kkt: f64,
    needs_curvature: bool,
) -> Result<Option<Point>> {
    let n = x.len();
    let mut q_mat = h.clone();
    match p.residual_curvature(x)? {
        Some(rc) => q_mat += &rc,
        None if needs_curvature => return Ok(None),
        None => {}
    }
    for i in 0..n {
        q_mat[(i, i)] += 1e-14 * dmax.max(1e-300);
    }
    let qx = linalg::matvec(&q_mat, x);
    let q: Vec<f64> = (0..n).map(|i| g[i] - qx[i]).collect();
    let z = qp::solve(&q_mat, &q, lambda, l, u, x, &QpOptions::default()).x;
    let m = p.model(&z)?;
    let obj_z = m.0 + lambda * l1(&z);
    let kkt_z = qp::kkt_residual_from_grad(&m.1, lambda, l, u, &z);
    let slack = 1e-12 * obj.abs().max(1e-300) + 2.0 * p.value_roundoff();
    Ok((obj_z.is_finite() && obj_z <= obj + slack && kkt_z < kkt)
        .then_some((z, m.1, m.2, obj_z, kkt_z)))
}

fn l1(x: &[f64]) -> f64 {
    x.iter().map(|v| v.abs()).sum()
}

/// The smallest damping: steps are then plain Gauss-Newton steps.
const MU_FLOOR: f64 = 1e-15;

/// An undamped Gauss-Newton step that leaves more than this fraction of the KKT residual is
/// slow (linear convergence at a nonzero residual): the next step tries Newton.
const SLOW: f64 = 0.1;

/// Damping at or below which a step counts as undamped Gauss-Newton for the Newton switch
/// ([`SLOW`]): the default initial damping, so a warm-started solve whose first steps are
/// accepted switches at once instead of after the ≈ 19 accepted steps that take the damping
/// from 1e-6 down to [`MU_FLOOR`].
const NEWTON_MU: f64 = 1e-6;

/// Projected LM from x0 (clamped into the box).
pub fn projected_lm(
    p: &mut dyn GaussNewtonProblem,
    x0: &[f64],
    lambda: f64,
    l: &[f64],
    u: &[f64],
    o: &LmOptions,
) -> Result<LmResult> {
    let n = x0.len();
    let mut x: Vec<f64> = (0..n).map(|i| x0[i].clamp(l[i], u[i])).collect();
    let (mut f, mut g, mut h) = p.model(&x)?;
    let mut obj = f + lambda * l1(&x);
    let mut dmax = (0..n).map(|i| h[(i, i)]).fold(0.0f64, f64::max);
    let scale = linalg::norm_inf(&g).max(dmax).max(lambda).max(1e-300);
    let tol = o.kkt_tol * scale;
    let mut mu = o.mu0;
    let mut iterations = 0;
    let mut kkt = qp::kkt_residual_from_grad(&g, lambda, l, u, &x);
    let qp_opts = QpOptions::default();
    let mut newton = 0;
    while kkt > tol && iterations < o.max_iters {
        let mut accepted = false;
        for _ in 0..30 {
            let mut q_mat = h.clone();
            for i in 0..n {
                q_mat[(i, i)] += mu * h[(i, i)].max(1e-12 * dmax.max(1e-300));
            }
            // Model in absolute coordinates: ½zᵀQz + (g − Qx)ᵀz.
            let qx = linalg::matvec(&q_mat, &x);
            let q: Vec<f64> = (0..n).map(|i| g[i] - qx[i]).collect();
            let z = qp::solve(&q_mat, &q, lambda, l, u, &x, &qp_opts).x;
            let f_new = p.value(&z)?;
            let obj_new = f_new + lambda * l1(&z);
            if obj_new.is_finite() && obj_new < obj {
                x = z;
                accepted = true;
                mu = (mu / 3.0).max(MU_FLOOR);
                break;
            }
            mu *= 4.0;
            if linalg::norm_inf(&linalg::sub(&z, &x)) <= 1e-15 * linalg::norm_inf(&x).max(1.0) {
                break;
            }
        }
        if !accepted {
            break;
        }
        iterations += 1;
        let m = p.model(&x)?;
        f = m.0;
        g = m.1;
        h = m.2;
        dmax = (0..n).map(|i| h[(i, i)]).fold(0.0f64, f64::max);
        obj = f + lambda * l1(&x);
        let kkt_before = kkt;
        kkt = qp::kkt_residual_from_grad(&g, lambda, l, u, &x);
        // Undamped Gauss-Newton converging only linearly (a nonzero residual): a Newton step
        // with the residual curvature converges quadratically from here.
        if kkt > tol && mu <= NEWTON_MU && kkt > SLOW * kkt_before {
            if let Some(step) = newton_step(p, &x, &g, &h, dmax, lambda, l, u, obj, kkt, true)? {
                (x, g, h, obj, kkt) = step;
                dmax = diag_max(&h);
                newton += 1;
            }
        }
    }
    // Polish: undamped Newton steps accepted on a KKT decrease (see the module docs).
    let mut polish = 0;
    while kkt > tol && polish < 8 {
        polish += 1;
        let Some(step) = newton_step(p, &x, &g, &h, dmax, lambda, l, u, obj, kkt, false)? else {
            break;
        };
        (x, g, h, obj, kkt) = step;
        dmax = diag_max(&h);
    }
    let _ = f;
    tracing::trace!(
        iterations,
        newton,
        polish,
        kkt_over_tol = kkt / tol,
        "projected LM"
    );
    Ok(LmResult {
        x,
        objective: obj,
        iterations,
        kkt,
        converged: kkt <= tol,
        grad: g,
    })
}
