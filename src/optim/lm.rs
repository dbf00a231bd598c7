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
//!
//! A problem whose Gauss-Newton matrix costs much more than its gradient
//! ([`GaussNewtonProblem::costly_curvature`]: the skinned joint rig's, ≈ 8× by a perf profile)
//! starts with quasi-Newton steps instead: the Gauss-Newton matrix once, BFGS updates from
//! the gradients after it, and in a sequence of solves the matrix carried from the previous
//! one ([`projected_lm`]). Where they do not converge within [`QN_MATRICES`]
//! Gauss-Newton matrices the LM loop runs from x0 as above. The LM loop gives up early on a
//! crawl ([`STALL_STEPS`]): a caller that restarts a failed solve (the trackers' sequences
//! restart from zero) does better than a budget spent at 1e-10 of the objective a step.
//! Tracking the skinned MetaHuman-scale rig's seed-1 range of motion, a frame then takes
//! ≈ 7.3 quasi-Newton steps and 0.09 Gauss-Newton matrices, and no frame reaches the LM loop
//! (`--log trace`).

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
    /// f(x) and ∇f(x) without the Gauss-Newton matrix (default: [`model`](Self::model)).
    fn value_grad(&mut self, x: &[f64]) -> Result<(f64, Vec<f64>)> {
        let (f, g, _) = self.model(x)?;
        Ok((f, g))
    }
    /// True when the Gauss-Newton matrix costs much more than
    /// [`value_grad`](Self::value_grad) (default false): the solve then starts with
    /// quasi-Newton steps that form it once and update it from the gradients.
    fn costly_curvature(&self) -> bool {
        false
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

/// Gauss-Newton `h` plus the residual curvature at x when the problem knows it (with a
/// round-off guard on the diagonal): the Newton matrix; None when the problem has no residual
/// curvature and `needs_curvature`.
fn newton_matrix(
    p: &mut dyn GaussNewtonProblem,
    x: &[f64],
    h: &Mat<f64>,
    dmax: f64,
    needs_curvature: bool,
) -> Result<Option<Mat<f64>>> {
    let mut q_mat = h.clone();
    match p.residual_curvature(x)? {
        Some(rc) => q_mat += &rc,
        None if needs_curvature => return Ok(None),
        None => {}
    }
    for i in 0..x.len() {
        q_mat[(i, i)] += 1e-14 * dmax.max(1e-300);
    }
    Ok(Some(q_mat))
}

/// The minimiser of the model ½(z − x)ᵀQ(z − x) + gᵀ(z − x) + λ‖z‖₁ over the box.
fn model_step(
    q_mat: &Mat<f64>,
    x: &[f64],
    g: &[f64],
    lambda: f64,
    l: &[f64],
    u: &[f64],
) -> Vec<f64> {
    // Model in absolute coordinates: ½zᵀQz + (g − Qx)ᵀz.
    let qx = linalg::matvec(q_mat, x);
    let q: Vec<f64> = (0..x.len()).map(|i| g[i] - qx[i]).collect();
    qp::solve(q_mat, &q, lambda, l, u, x, &QpOptions::default()).x
}

/// The test of a step accepted on the KKT residual: the objective not above `obj` beyond
/// round-off and the KKT residual below `kkt`.
fn kkt_accepts(p: &dyn GaussNewtonProblem, obj: f64, kkt: f64, obj_z: f64, kkt_z: f64) -> bool {
    let slack = 1e-12 * obj.abs().max(1e-300) + 2.0 * p.value_roundoff();
    obj_z.is_finite() && obj_z <= obj + slack && kkt_z < kkt
}

/// One undamped Newton step from x ([`newton_matrix`]), taken when it lowers the KKT residual
/// without raising the objective beyond round-off: the new point; None otherwise, and None at
/// once when the problem has no residual curvature and `needs_curvature` (the step would be
/// the Gauss-Newton step).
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
    let Some(q_mat) = newton_matrix(p, x, h, dmax, needs_curvature)? else {
        return Ok(None);
    };
    let z = model_step(&q_mat, x, g, lambda, l, u);
    let m = p.model(&z)?;
    let obj_z = m.0 + lambda * l1(&z);
    let kkt_z = qp::kkt_residual_from_grad(&m.1, lambda, l, u, &z);
    Ok(kkt_accepts(p, obj, kkt, obj_z, kkt_z).then_some((z, m.1, m.2, obj_z, kkt_z)))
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

/// Accepted steps after which the LM loop stops when it has neither halved the KKT residual
/// nor lowered the objective by [`STALL_DECREASE`] of itself.
const STALL_STEPS: usize = 10;

/// See [`STALL_STEPS`].
const STALL_DECREASE: f64 = 1e-8;

/// Quasi-Newton steps that leave more than this fraction of the KKT residual of
/// [`QN_WINDOW`] steps before form the matrix afresh from the Gauss-Newton matrix at the new
/// point.
const QN_SLOW: f64 = 0.9;

/// The steps over which [`QN_SLOW`] is judged. BFGS steps at a large residual zig-zag: the
/// objective falls on every step while the KKT residual rises on every second or third
/// (frame 223 of the skinned MetaHuman-scale seed-1 range of motion). Judged step by step,
/// such a B was thrown away every other step, before its updates had learnt the residual
/// curvature, and the solve ran out of Gauss-Newton matrices far from its tolerance
/// (1e5 × tol) into the LM loop and its exact Newton steps (0.2-0.6 s a frame: 6 of the
/// take's 420 frames, and one more that failed and was restarted, half the CPU time of
/// `track`). Over 3 steps, every frame of that take converges in the quasi-Newton phase:
/// `track --align` of the take 124 → 199-237 frames/s on an idle machine, controls within
/// 7e-9.
const QN_WINDOW: usize = 3;

/// A quasi-Newton phase forms at most this many Gauss-Newton matrices; a solve that needs
/// more goes on with the LM loop and its Newton steps.
const QN_MATRICES: usize = 3;

/// The matrix of a quasi-Newton phase carried from one solve to the next
/// ([`projected_lm`]), with the Gauss-Newton scale (max diagonal) it started from, and the
/// solution of the last solve (problems with a costly curvature only).
#[derive(Clone, Debug, Default)]
pub struct CurvatureCarry {
    matrix: Option<(Mat<f64>, f64)>,
    solution: Option<Vec<f64>>,
}

impl CurvatureCarry {
    /// Whether it holds a matrix (a solve left one for the next).
    pub fn is_set(&self) -> bool {
        self.matrix.is_some()
    }
    /// Where the last solve of a problem with a costly curvature ended: the point the carried
    /// matrix belongs to, a warm start for the next solve of the same problem.
    pub fn solution(&self) -> Option<&[f64]> {
        self.solution.as_deref()
    }
}

/// Where a quasi-Newton phase ends: x, ∇f, the Gauss-Newton matrix at x when the last matrix
/// was formed there, f + λ‖x‖₁, the KKT residual, the accepted steps and the Gauss-Newton
/// matrices formed.
struct QnEnd {
    x: Vec<f64>,
    g: Vec<f64>,
    h: Option<Mat<f64>>,
    obj: f64,
    kkt: f64,
    steps: usize,
    formed: usize,
}

/// B + yyᵀ/(yᵀs) − (Bs)(Bs)ᵀ/(sᵀBs): the BFGS update of B for the step s and gradient change
/// y, skipped unless yᵀs > 0 (the update then keeps B positive definite).
fn bfgs_update(b: &mut Mat<f64>, s: &[f64], y: &[f64]) {
    let ys = linalg::dot(y, s);
    let bs = linalg::matvec(b, s);
    let sbs = linalg::dot(s, &bs);
    if !(ys > 1e-10 * linalg::norm2(s).sqrt() * linalg::norm2(y).sqrt() && sbs > 0.0) {
        return;
    }
    let n = s.len();
    for j in 0..n {
        for i in 0..n {
            b[(i, j)] += y[i] * y[j] / ys - bs[i] * bs[j] / sbs;
        }
    }
}

/// Quasi-Newton steps for problems whose Gauss-Newton matrix costs much more than their
/// gradient ([`GaussNewtonProblem::costly_curvature`]): each step minimises the model with a
/// matrix B (the box and the L1 term exact, [`model_step`]), evaluates only the value and the
/// gradient ([`GaussNewtonProblem::value_grad`]), and is accepted on a strict decrease of
/// the objective or on the KKT test of the polish. B starts from the Gauss-Newton matrix (or
/// the matrix `carry` holds) and takes a BFGS update per accepted step ([`bfgs_update`]), so
/// it learns the residual curvature Σ r_m ∇²R_m from the gradients and stays positive
/// definite, which the exact Newton matrix is not at a large residual. B is formed afresh
/// after a rejected step or when [`QN_WINDOW`] steps leave more than [`QN_SLOW`] of the KKT
/// residual; the phase ends on a rejected step of a fresh B or after [`QN_MATRICES`] of
/// them, and leaves its last B in `carry`.
#[allow(clippy::too_many_arguments)]
fn quasi_newton_phase(
    p: &mut dyn GaussNewtonProblem,
    start: (Vec<f64>, Vec<f64>, Option<Mat<f64>>, f64, f64),
    carry: &mut CurvatureCarry,
    lambda: f64,
    l: &[f64],
    u: &[f64],
    tol: f64,
    budget: usize,
) -> Result<QnEnd> {
    let (mut x, mut g, mut h_at_x, mut obj, mut kkt) = start;
    let mut b_mat = carry.matrix.take();
    let (mut steps, mut formed) = (0, 0);
    // The KKT residuals since B was formed (or carried in), its start first.
    let mut kkt_path: Vec<f64> = vec![kkt];
    while kkt > tol && steps < budget {
        let fresh = b_mat.is_none();
        if fresh {
            kkt_path.clear();
            kkt_path.push(kkt);
            if formed >= QN_MATRICES {
                break;
            }
            let mut h = match h_at_x.take() {
                Some(h) => h,
                None => {
                    let m = p.model(&x)?;
                    g = m.1;
                    m.2
                }
            };
            h_at_x = Some(h.clone());
            let dmax = diag_max(&h);
            for i in 0..x.len() {
                h[(i, i)] += 1e-12 * dmax.max(1e-300);
            }
            b_mat = Some((h, dmax));
            formed += 1;
        }
        let b = &mut b_mat.as_mut().expect("formed above").0;
        let z = model_step(b, &x, &g, lambda, l, u);
        let (f_z, g_z) = p.value_grad(&z)?;
        let obj_z = f_z + lambda * l1(&z);
        let kkt_z = qp::kkt_residual_from_grad(&g_z, lambda, l, u, &z);
        if obj_z < obj || kkt_accepts(p, obj, kkt, obj_z, kkt_z) {
            bfgs_update(b, &linalg::sub(&z, &x), &linalg::sub(&g_z, &g));
            (x, g, obj, kkt) = (z, g_z, obj_z, kkt_z);
            h_at_x = None;
            steps += 1;
            // Slow over the last QN_WINDOW steps of this B (not over one: BFGS steps may
            // raise the KKT residual on the way while the objective falls).
            kkt_path.push(kkt);
            if kkt_path.len() > QN_WINDOW
                && kkt > QN_SLOW * kkt_path[kkt_path.len() - 1 - QN_WINDOW]
            {
                b_mat = None;
            }
        } else if fresh {
            break;
        } else {
            b_mat = None;
        }
    }
    carry.matrix = b_mat;
    Ok(QnEnd {
        x,
        g,
        h: h_at_x,
        obj,
        kkt,
        steps,
        formed,
    })
}

/// Projected LM from x0 (clamped into the box). `carry` serves a sequence of similar problems
/// (the frames of a take; a fresh `CurvatureCarry::default()` for a lone one): a problem with [`costly_curvature`](GaussNewtonProblem::costly_curvature) starts its
/// quasi-Newton steps from the matrix the previous solve left in `carry` (and its tolerance
/// from that matrix's Gauss-Newton scale), so a warm-started solve that converges on it forms
/// no Gauss-Newton matrix at all. The answer meets the same KKT test; it differs from a solve
/// without the carry only within that tolerance.
pub fn projected_lm(
    p: &mut dyn GaussNewtonProblem,
    x0: &[f64],
    lambda: f64,
    l: &[f64],
    u: &[f64],
    o: &LmOptions,
    carry: &mut CurvatureCarry,
) -> Result<LmResult> {
    let n = x0.len();
    let mut x: Vec<f64> = (0..n).map(|i| x0[i].clamp(l[i], u[i])).collect();
    let costly = p.costly_curvature();
    if !costly || carry.matrix.as_ref().is_some_and(|(q, _)| q.nrows() != n) {
        carry.matrix = None;
    }
    let (mut f, mut g, h0, mut dmax) = match &carry.matrix {
        Some((_, d)) => {
            let (f, g) = p.value_grad(&x)?;
            (f, g, None, *d)
        }
        None => {
            let (f, g, h) = p.model(&x)?;
            let d = diag_max(&h);
            (f, g, Some(h), d)
        }
    };
    let mut obj = f + lambda * l1(&x);
    let scale = linalg::norm_inf(&g).max(dmax).max(lambda).max(1e-300);
    let tol = o.kkt_tol * scale;
    let mut mu = o.mu0;
    let mut iterations = 0;
    let mut kkt = qp::kkt_residual_from_grad(&g, lambda, l, u, &x);
    let mut newton = 0;
    let mut quasi = (0, 0, f64::NAN);
    let mut h_opt = h0;
    if costly && kkt > tol {
        let start = (x.clone(), g.clone(), h_opt.clone(), obj, kkt);
        let end = quasi_newton_phase(p, start, carry, lambda, l, u, tol, o.max_iters)?;
        quasi = (end.steps, end.formed, end.kkt / tol);
        // Converged, or the LM loop from x0: where the quasi-Newton steps stop short, the LM
        // loop from their end point can crawl (seen on the skinned rig), from x0 it does not.
        if end.kkt <= tol {
            (x, g, h_opt, obj, kkt) = (end.x, end.g, end.h, end.obj, end.kkt);
            iterations += end.steps;
        }
    }
    // The Gauss-Newton matrix at x, for the LM loop and the polish (not needed once
    // converged).
    let mut h = match h_opt {
        Some(h) => h,
        None if kkt <= tol => Mat::zeros(0, 0),
        None => {
            let m = p.model(&x)?;
            g = m.1;
            m.2
        }
    };
    if h.nrows() == n {
        dmax = diag_max(&h);
    }
    // The last point that halved the KKT residual: (iteration, objective, KKT residual).
    let mut progress = (iterations, obj, kkt);
    while kkt > tol && iterations < o.max_iters {
        // A crawl: STALL_STEPS accepted steps without halving the KKT residual or lowering
        // the objective by STALL_DECREASE of itself. Seen on the skinned MetaHuman-scale rig
        // (undamped Gauss-Newton steps each lowering the objective by 1e-10 of itself for the
        // whole budget); the caller's restart does better than the budget.
        if kkt <= 0.5 * progress.2 {
            progress = (iterations, obj, kkt);
        } else if iterations >= progress.0 + STALL_STEPS
            && progress.1 - obj <= STALL_DECREASE * obj.abs()
        {
            break;
        }
        let mut accepted = false;
        for _ in 0..30 {
            let mut q_mat = h.clone();
            for i in 0..n {
                q_mat[(i, i)] += mu * h[(i, i)].max(1e-12 * dmax.max(1e-300));
            }
            let z = model_step(&q_mat, &x, &g, lambda, l, u);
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
    carry.solution = costly.then(|| x.clone());
    tracing::trace!(
        iterations,
        newton,
        polish,
        quasi_newton_steps = quasi.0,
        gauss_newton_matrices = quasi.1,
        quasi_newton_kkt_over_tol = quasi.2,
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

#[cfg(test)]
mod tests {
    use super::*;

    /// f(x) = (1/M) Σ_m (R_m(x) − t_m)², R_m(x) = sin(w_m·x) + 0.3 x_(m mod n)²: nonlinear,
    /// with a residual at the answer (the targets are not quite reachable).
    struct Toy {
        w: Vec<Vec<f64>>,
        t: Vec<f64>,
        costly: bool,
        models: usize,
    }

    impl Toy {
        fn new(shift: f64, costly: bool) -> Toy {
            let (m, n) = (9, 4);
            let w: Vec<Vec<f64>> = (0..m)
                .map(|i| {
                    (0..n)
                        .map(|j| 0.5 * (((i * n + j) as f64) * 0.77).sin())
                        .collect()
                })
                .collect();
            // Reachable from x* but for a small residual that stays at the answer.
            let xs: Vec<f64> = [0.2, -0.1, 0.3, 0.05].iter().map(|v| v + shift).collect();
            let t = (0..m)
                .map(|i: usize| {
                    let a = linalg::dot(&w[i], &xs);
                    a.sin() + 0.3 * xs[i % n].powi(2) + 0.03 * ((i as f64) * 1.3).cos()
                })
                .collect();
            Toy {
                w,
                t,
                costly,
                models: 0,
            }
        }
        fn residual_jacobian(&self, x: &[f64]) -> (Vec<f64>, Mat<f64>) {
            let (m, n) = (self.w.len(), x.len());
            let mut r = vec![0.0; m];
            let mut j = Mat::<f64>::zeros(m, n);
            for i in 0..m {
                let a = linalg::dot(&self.w[i], x);
                let k = i % n;
                r[i] = a.sin() + 0.3 * x[k] * x[k] - self.t[i];
                for c in 0..n {
                    j[(i, c)] = a.cos() * self.w[i][c];
                }
                j[(i, k)] += 0.6 * x[k];
            }
            (r, j)
        }
    }

    impl GaussNewtonProblem for Toy {
        fn model(&mut self, x: &[f64]) -> Result<(f64, Vec<f64>, Mat<f64>)> {
            self.models += 1;
            let (r, j) = self.residual_jacobian(x);
            let s = 2.0 / r.len() as f64;
            let g = (0..x.len())
                .map(|c| s * (0..r.len()).map(|i| j[(i, c)] * r[i]).sum::<f64>())
                .collect();
            let h = Mat::from_fn(x.len(), x.len(), |a, b| {
                s * (0..r.len()).map(|i| j[(i, a)] * j[(i, b)]).sum::<f64>()
            });
            Ok((linalg::norm2(&r) / r.len() as f64, g, h))
        }
        fn value(&mut self, x: &[f64]) -> Result<f64> {
            let (r, _) = self.residual_jacobian(x);
            Ok(linalg::norm2(&r) / r.len() as f64)
        }
        fn value_grad(&mut self, x: &[f64]) -> Result<(f64, Vec<f64>)> {
            let (r, j) = self.residual_jacobian(x);
            let s = 2.0 / r.len() as f64;
            let g = (0..x.len())
                .map(|c| s * (0..r.len()).map(|i| j[(i, c)] * r[i]).sum::<f64>())
                .collect();
            Ok((linalg::norm2(&r) / r.len() as f64, g))
        }
        fn costly_curvature(&self) -> bool {
            self.costly
        }
    }

    #[test]
    fn bfgs_update_meets_the_secant_condition_and_skips_negative_curvature() {
        let mut b = Mat::from_fn(3, 3, |i, j| if i == j { 2.0 + i as f64 } else { 0.3 });
        let s = [0.1, -0.2, 0.05];
        let y = [0.3, -0.1, 0.2];
        bfgs_update(&mut b, &s, &y);
        let bs = linalg::matvec(&b, &s);
        for i in 0..3 {
            assert!((bs[i] - y[i]).abs() < 1e-12, "B s = {bs:?}, y = {y:?}");
            for j in 0..3 {
                assert!((b[(i, j)] - b[(j, i)]).abs() < 1e-15);
            }
        }
        let before = b.clone();
        bfgs_update(&mut b, &s, &[-0.3, 0.1, -0.2]);
        assert_eq!(b, before, "yᵀs < 0 must leave B as it is");
    }

    /// The quasi-Newton phase ends where the LM loop does (same KKT test), on a sequence of
    /// warm-started problems with the matrix carried, and forms fewer Gauss-Newton matrices.
    #[test]
    fn quasi_newton_phase_matches_lm_and_carries_its_matrix() {
        let (l, u) = (vec![-1.0; 4], vec![1.0; 4]);
        let o = LmOptions::default();
        let mut carry = CurvatureCarry::default();
        let (mut warm_lm, mut warm_qn) = (vec![0.0; 4], vec![0.0; 4]);
        let (mut models_lm, mut models_qn) = (0, 0);
        for k in 0..6 {
            let shift = 0.01 * k as f64;
            let mut a = Toy::new(shift, false);
            let mut none = CurvatureCarry::default();
            let ra = projected_lm(&mut a, &warm_lm, 1e-3, &l, &u, &o, &mut none).unwrap();
            let mut b = Toy::new(shift, true);
            let rb = projected_lm(&mut b, &warm_qn, 1e-3, &l, &u, &o, &mut carry).unwrap();
            assert!(ra.converged && rb.converged, "{ra:?} {rb:?}");
            assert!(
                ra.objective > 1e-5,
                "the toy keeps a residual: {}",
                ra.objective
            );
            for (x, y) in ra.x.iter().zip(&rb.x) {
                assert!(
                    (x - y).abs() < 1e-6,
                    "LM {:?} vs quasi-Newton {:?}",
                    ra.x,
                    rb.x
                );
            }
            if k > 0 {
                assert_eq!(
                    b.models, 0,
                    "solve {k}: the carried matrix serves a warm start"
                );
            }
            models_lm += a.models;
            models_qn += b.models;
            (warm_lm, warm_qn) = (ra.x, rb.x);
        }
        assert!(
            models_qn < models_lm,
            "Gauss-Newton models: quasi-Newton {models_qn}, LM {models_lm}"
        );
    }

    /// A large-residual problem on which undamped Gauss-Newton converges only linearly, at
    /// rate 0.95, while the objective barely moves: residuals r = (x, R + βx²/2) with
    /// Rβ = −0.95, no residual curvature offered (no Newton step), not costly (no
    /// quasi-Newton phase).
    struct Crawl;

    impl Crawl {
        const R: f64 = 1e3;
        const BETA: f64 = -0.95 / Self::R;
        fn residuals(x: f64) -> (f64, f64, f64) {
            let r2 = Self::R + 0.5 * Self::BETA * x * x;
            (x, r2, Self::BETA * x)
        }
    }

    impl GaussNewtonProblem for Crawl {
        fn model(&mut self, x: &[f64]) -> Result<(f64, Vec<f64>, Mat<f64>)> {
            let (r1, r2, j2) = Self::residuals(x[0]);
            let h = Mat::from_fn(1, 1, |_, _| 1.0 + j2 * j2);
            Ok((0.5 * (r1 * r1 + r2 * r2), vec![r1 + r2 * j2], h))
        }
        fn value(&mut self, x: &[f64]) -> Result<f64> {
            let (r1, r2, _) = Self::residuals(x[0]);
            Ok(0.5 * (r1 * r1 + r2 * r2))
        }
    }

    /// The crawl stop: ten accepted steps that neither halve the KKT residual nor lower the
    /// objective by 1e-8 of itself end the LM loop (the caller restarts the frame) instead of
    /// spending the whole budget; the answer says it did not converge.
    #[test]
    fn a_crawling_lm_loop_stops_early() {
        let (l, u) = (vec![-10.0], vec![10.0]);
        let o = LmOptions::default();
        let r = projected_lm(&mut Crawl, &[1.0], 0.0, &l, &u, &o, &mut Default::default()).unwrap();
        assert!(!r.converged, "{r:?}");
        assert!(r.x[0].abs() < 1.0, "it made progress: {r:?}");
        // The KKT residual halves every 14 steps; the objective decrease of the ten steps
        // after the first halving is below 1e-8 of it: the loop ends at 24. Without the stop
        // it would need ≈ 400 steps to the tolerance and use the whole budget of 100.
        assert!(
            (STALL_STEPS..=30).contains(&r.iterations),
            "stopped after {} accepted steps (budget {}): {r:?}",
            r.iterations,
            o.max_iters
        );
    }
}
