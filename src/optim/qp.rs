//! Exact solver of the bounded sparse quadratic problem
//!
//! min ½ xᵀQx + qᵀx + λ‖x‖₁   subject to   l ≤ x ≤ u,   Q symmetric positive semi-definite,
//!
//! by a primal active-set method on the piecewise-quadratic objective. Each variable is either
//! *fixed* at a breakpoint (a finite bound, or 0 where the L1 kink lies inside the box) or *free*
//! inside one interval between breakpoints, where λ|x| is linear. Each iteration solves the
//! free subspace exactly (Cholesky), walks to the first breakpoint met, and when none is met
//! releases the fixed variable whose one-sided derivative violates optimality most. It
//! terminates after finitely many steps with the KKT conditions met to [`QpOptions::kkt_tol`].

use crate::linalg;
use faer::{Mat, Side};

/// Options of the active-set solver.
#[derive(Clone, Debug)]
pub struct QpOptions {
    /// KKT tolerance, relative to the problem scale max(‖q‖∞, max Q_ii, λ, 1e-300) (default 1e-10).
    pub kkt_tol: f64,
    /// Iteration cap (default 20 + 10·n).
    pub max_iters: Option<usize>,
    /// Tikhonov guard added to Q's diagonal, relative to max Q_ii (default 1e-13), so that a
    /// singular Q (two identical shapes) still gives a unique, well-defined answer.
    pub ridge: f64,
}

impl Default for QpOptions {
    fn default() -> Self {
        QpOptions {
            kkt_tol: 1e-10,
            max_iters: None,
            ridge: 1e-13,
        }
    }
}

/// Where a variable ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum VarState {
    /// Strictly inside the box, away from 0.
    Free,
    /// At its lower bound.
    Lower,
    /// At its upper bound.
    Upper,
    /// Held at 0 by the L1 term.
    Zero,
}

/// The result of [`solve`].
#[derive(Clone, Debug)]
pub struct QpResult {
    /// The minimiser.
    pub x: Vec<f64>,
    /// Per-variable state.
    pub state: Vec<VarState>,
    /// Active-set iterations.
    pub iterations: usize,
    /// KKT residual (absolute) at `x`.
    pub kkt: f64,
    /// True when `kkt` ≤ tolerance.
    pub converged: bool,
}

/// The piecewise structure of one variable.
struct Var {
    bps: Vec<f64>,
    l: f64,
    u: f64,
}

impl Var {
    fn new(l: f64, u: f64, lambda: f64) -> Var {
        let mut bps = Vec::new();
        if l.is_finite() {
            bps.push(l);
        }
        if lambda > 0.0 && l < 0.0 && u > 0.0 {
            bps.push(0.0);
        }
        if u.is_finite() && u != l {
            bps.push(u);
        }
        Var { bps, l, u }
    }
    /// Linear coefficient of λ|x| on the interval right (dir=+1) or left (dir=−1) of x.
    fn lin(&self, x: f64, dir: f64, lambda: f64) -> f64 {
        if lambda == 0.0 {
            return 0.0;
        }
        if x > 0.0 || (x == 0.0 && dir > 0.0) {
            lambda
        } else {
            -lambda
        }
    }
    /// The interval (lo, hi) containing x strictly, when x is not a breakpoint.
    fn interval(&self, x: f64) -> (f64, f64) {
        let mut lo = f64::NEG_INFINITY;
        let mut hi = f64::INFINITY;
        for &b in &self.bps {
            if b < x {
                lo = b;
            } else if b > x {
                hi = hi.min(b);
            }
        }
        (lo, hi)
    }
    fn is_bp(&self, x: f64) -> bool {
        self.bps.contains(&x)
    }
    /// Nearest breakpoint to x if x is within `eps` of it.
    fn snap(&self, x: f64, eps: f64) -> f64 {
        for &b in &self.bps {
            if (x - b).abs() <= eps {
                return b;
            }
        }
        x
    }
}

/// KKT residual of x for the problem (absolute): the largest violation of a one-sided
/// optimality condition.
pub fn kkt_residual(
    q_mat: &Mat<f64>,
    q: &[f64],
    lambda: f64,
    l: &[f64],
    u: &[f64],
    x: &[f64],
) -> f64 {
    kkt_residual_from_grad(&grad(q_mat, q, x), lambda, l, u, x)
}

/// KKT residual of x given the gradient `g` of the smooth part (any smooth objective).
pub fn kkt_residual_from_grad(g: &[f64], lambda: f64, l: &[f64], u: &[f64], x: &[f64]) -> f64 {
    let n = x.len();
    let mut worst = 0.0f64;
    for i in 0..n {
        let v = Var::new(l[i], u[i], lambda);
        worst = worst.max(violation(&v, x[i], g[i], lambda).0);
    }
    worst
}

fn grad(q_mat: &Mat<f64>, q: &[f64], x: &[f64]) -> Vec<f64> {
    let mut g = linalg::matvec(q_mat, x);
    linalg::axpy(1.0, q, &mut g);
    g
}

/// (violation, direction to move) of variable value x with smooth gradient g.
fn violation(v: &Var, x: f64, g: f64, lambda: f64) -> (f64, f64) {
    if !v.is_bp(x) {
        // Inside an interval: the derivative must vanish.
        let d = g + v.lin(x, 1.0, lambda);
        return (d.abs(), -d.signum());
    }
    let mut best = (0.0, 0.0);
    if x < v.u {
        let right = g + v.lin(x, 1.0, lambda);
        if -right > best.0 {
            best = (-right, 1.0);
        }
    }
    if x > v.l {
        let left = g + v.lin(x, -1.0, lambda);
        if left > best.0 {
            best = (left, -1.0);
        }
    }
    best
}

/// Solves the bounded L1 QP from the starting point `x0` (clamped into the box).
pub fn solve(
    q_mat: &Mat<f64>,
    q: &[f64],
    lambda: f64,
    l: &[f64],
    u: &[f64],
    x0: &[f64],
    opts: &QpOptions,
) -> QpResult {
    let n = q.len();
    let p = Problem {
        q_mat,
        q,
        lambda,
        l,
        u,
        vars: (0..n).map(|i| Var::new(l[i], u[i], lambda)).collect(),
    };
    let mut dmax = 0.0f64;
    for i in 0..n {
        dmax = dmax.max(q_mat[(i, i)].abs());
    }
    let scale = linalg::norm_inf(q).max(dmax).max(lambda).max(1e-300);
    let tol = opts.kkt_tol * scale;
    let ridge = opts.ridge * dmax.max(1e-300);
    let max_iters = opts.max_iters.unwrap_or(20 + 10 * n);

    // Start: clamp, and fix every variable that sits on a breakpoint.
    let mut x: Vec<f64> = (0..n).map(|i| x0[i].clamp(l[i], u[i])).collect();
    let mut fixed: Vec<bool> = (0..n).map(|i| p.vars[i].is_bp(x[i])).collect();
    let mut iterations = 0;
    let mut converged = false;
    while iterations < max_iters {
        iterations += 1;
        let free: Vec<usize> = (0..n).filter(|&i| !fixed[i]).collect();
        if !free.is_empty() && p.subspace_step(&free, ridge, &mut x, &mut fixed) {
            continue;
        }
        if !p.release_worst(tol, &mut x, &mut fixed) {
            converged = true;
            break;
        }
    }
    let kkt = kkt_residual(q_mat, q, lambda, l, u, &x);
    let converged = converged && kkt <= tol.max(1e3 * ridge * linalg::norm_inf(&x));
    QpResult {
        state: p.states(&x),
        x,
        iterations,
        kkt,
        converged,
    }
}

/// The data of one [`solve`]: Q, q, λ, the box and each variable's breakpoints.
struct Problem<'a> {
    q_mat: &'a Mat<f64>,
    q: &'a [f64],
    lambda: f64,
    l: &'a [f64],
    u: &'a [f64],
    vars: Vec<Var>,
}

impl Problem<'_> {
    /// The minimiser z of the free subspace: Q_FF z = −(q_F + lin_F + Q_FX x_X), with `ridge`
    /// on Q_FF's diagonal (Cholesky, or a pseudo-inverse when Q_FF is not positive definite).
    fn subspace_minimiser(
        &self,
        free: &[usize],
        ridge: f64,
        x: &[f64],
        fixed: &[bool],
    ) -> Vec<f64> {
        let (q_mat, n) = (self.q_mat, self.q.len());
        let nf = free.len();
        let mut qff = Mat::<f64>::zeros(nf, nf);
        let mut rhs = vec![0.0; nf];
        for (a, &i) in free.iter().enumerate() {
            let mut r = -(self.q[i] + self.vars[i].lin(x[i], 1.0, self.lambda));
            for j in 0..n {
                if fixed[j] {
                    r -= q_mat[(i, j)] * x[j];
                }
            }
            rhs[a] = r;
            for (b, &j) in free.iter().enumerate() {
                qff[(a, b)] = q_mat[(i, j)];
            }
            qff[(a, a)] += ridge;
        }
        match qff.llt(Side::Lower) {
            Ok(llt) => {
                let mut zz = Mat::from_fn(nf, 1, |i, _| rhs[i]);
                faer::linalg::solvers::Solve::solve_in_place(&llt, zz.as_mut());
                zz.col_as_slice(0).to_vec()
            }
            Err(_) => linalg::sym_pinv_solve(&qff, &rhs, 1e-14).0,
        }
    }

    /// One subspace step: walks the free variables towards the subspace minimiser until the
    /// first breakpoint met, and fixes the variable that blocked (and any other that landed on
    /// a breakpoint with it). True when a variable blocked the walk.
    fn subspace_step(&self, free: &[usize], ridge: f64, x: &mut [f64], fixed: &mut [bool]) -> bool {
        let (vars, l, u) = (&self.vars, self.l, self.u);
        let z = self.subspace_minimiser(free, ridge, x, fixed);
        // Walk towards z until the first breakpoint.
        let mut alpha = 1.0;
        let mut block: Option<(usize, f64)> = None;
        for (a, &i) in free.iter().enumerate() {
            let d = z[a] - x[i];
            let (lo, hi) = vars[i].interval(x[i]);
            if d > 0.0 && z[a] > hi {
                let t = (hi - x[i]) / d;
                if t < alpha {
                    alpha = t;
                    block = Some((i, hi));
                }
            } else if d < 0.0 && z[a] < lo {
                let t = (lo - x[i]) / d;
                if t < alpha {
                    alpha = t;
                    block = Some((i, lo));
                }
            }
        }
        for (a, &i) in free.iter().enumerate() {
            x[i] += alpha * (z[a] - x[i]);
            let (lo, hi) = vars[i].interval(x[i]);
            x[i] = x[i].clamp(lo.max(l[i]), hi.min(u[i]));
        }
        let Some((i, b)) = block else {
            return false;
        };
        x[i] = b;
        fixed[i] = true;
        // Other variables that landed on a breakpoint at the same time.
        for &j in free {
            let s = vars[j].snap(x[j], 1e-15 * x[j].abs().max(1.0));
            if vars[j].is_bp(s) {
                x[j] = s;
                fixed[j] = true;
            }
        }
        true
    }

    /// With the subspace optimal: releases the fixed variable whose one-sided derivative
    /// violates optimality most (by more than `tol`), nudged into the interval it moves into.
    /// False when none does (the KKT conditions hold).
    fn release_worst(&self, tol: f64, x: &mut [f64], fixed: &mut [bool]) -> bool {
        let vars = &self.vars;
        let g = grad(self.q_mat, self.q, x);
        let mut worst: Option<(usize, f64, f64)> = None;
        for i in 0..x.len() {
            if !fixed[i] {
                continue;
            }
            let (viol, dir) = violation(&vars[i], x[i], g[i], self.lambda);
            if viol > tol && worst.is_none_or(|w| viol > w.1) {
                worst = Some((i, viol, dir));
            }
        }
        let Some((i, _, dir)) = worst else {
            return false;
        };
        // Nudge into the chosen interval so its sign is known; the next solve sets it.
        let (lo, hi) = if dir > 0.0 {
            (x[i], vars[i].interval(x[i] + 1e-300).1)
        } else {
            (vars[i].interval(x[i] - 1e-300).0, x[i])
        };
        let mid = if dir > 0.0 {
            if hi.is_finite() {
                x[i] + 1e-9 * (hi - x[i])
            } else {
                x[i] + 1e-9 * x[i].abs().max(1e-12)
            }
        } else if lo.is_finite() {
            x[i] - 1e-9 * (x[i] - lo)
        } else {
            x[i] - 1e-9 * x[i].abs().max(1e-12)
        };
        x[i] = mid;
        fixed[i] = false;
        true
    }

    /// Where each variable of `x` ended.
    fn states(&self, x: &[f64]) -> Vec<VarState> {
        (0..x.len())
            .map(|i| {
                if x[i] == self.l[i] {
                    VarState::Lower
                } else if x[i] == self.u[i] {
                    VarState::Upper
                } else if x[i] == 0.0 && self.vars[i].is_bp(0.0) {
                    VarState::Zero
                } else {
                    VarState::Free
                }
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn objective(qm: &Mat<f64>, q: &[f64], lambda: f64, x: &[f64]) -> f64 {
        let qx = linalg::matvec(qm, x);
        0.5 * linalg::dot(x, &qx)
            + linalg::dot(q, x)
            + lambda * x.iter().map(|v| v.abs()).sum::<f64>()
    }

    #[test]
    fn one_dimensional_cases() {
        let qm = linalg::from_row_major(1, 1, &[2.0]);
        // min x² − 2x on [0, 0.5] → 0.5 (upper bound)
        let r = solve(
            &qm,
            &[-2.0],
            0.0,
            &[0.0],
            &[0.5],
            &[0.0],
            &QpOptions::default(),
        );
        assert!(r.converged && r.x[0] == 0.5 && r.state[0] == VarState::Upper);
        // min x² − 2x + 3|x| on [−1, 1] → 0 (held by L1)
        let r = solve(
            &qm,
            &[-2.0],
            3.0,
            &[-1.0],
            &[1.0],
            &[0.7],
            &QpOptions::default(),
        );
        assert!(
            r.converged && r.x[0] == 0.0 && r.state[0] == VarState::Zero,
            "{r:?}"
        );
        // min x² + 2x + 0.5|x| on [−1, 1] → −0.75
        let r = solve(
            &qm,
            &[2.0],
            0.5,
            &[-1.0],
            &[1.0],
            &[0.0],
            &QpOptions::default(),
        );
        assert!(r.converged && (r.x[0] + 0.75).abs() < 1e-12, "{r:?}");
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
        /// The active-set answer is optimal: no random feasible point does better, KKT holds.
        #[test]
        fn beats_random_feasible_points(seed in 0u64..10_000, n in 1usize..7, lambda in 0.0f64..0.5) {
            use rand::{Rng, SeedableRng};
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let a = Mat::from_fn(n + 2, n, |_, _| rng.gen_range(-1.0..1.0));
            let qm = linalg::gram(&a);
            let q: Vec<f64> = (0..n).map(|_| rng.gen_range(-2.0..2.0)).collect();
            let l: Vec<f64> = (0..n).map(|_| rng.gen_range(-1.0..0.2)).collect();
            let u: Vec<f64> = l.iter().map(|lo| lo + rng.gen_range(0.1..1.5)).collect();
            let r = solve(&qm, &q, lambda, &l, &u, &vec![0.0; n], &QpOptions::default());
            prop_assert!(r.converged, "{:?}", r);
            let f = objective(&qm, &q, lambda, &r.x);
            for _ in 0..200 {
                let y: Vec<f64> = (0..n).map(|i| rng.gen_range(l[i]..=u[i])).collect();
                prop_assert!(objective(&qm, &q, lambda, &y) >= f - 1e-10);
            }
            // Warm start from another point reaches the same minimiser (strictly convex here).
            let x1: Vec<f64> = (0..n).map(|i| u[i]).collect();
            let r2 = solve(&qm, &q, lambda, &l, &u, &x1, &QpOptions::default());
            prop_assert!((objective(&qm, &q, lambda, &r2.x) - f).abs() < 1e-9);
        }
    }
}
