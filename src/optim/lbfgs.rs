//! L-BFGS step rule (two-loop recursion, Nocedal & Wright Alg. 7.4) with a strong-Wolfe line
//! search (Alg. 3.5/3.6). Only the step lives here; the loop is [`super::minimize`].

use super::{Objective, State, StepOutcome};
use crate::error::Result;
use crate::linalg;
use std::collections::VecDeque;

/// L-BFGS options.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LbfgsOptions {
    /// Number of (s, y) pairs kept (default 100, PyTorch's `history_size`).
    pub history: usize,
    /// Armijo constant c1 (default 1e-4).
    pub c1: f64,
    /// Curvature constant c2 (default 0.9).
    pub c2: f64,
    /// Maximum objective evaluations per line search (default 25, as PyTorch's max_eval/max_iter).
    pub max_line_evals: usize,
}

impl Default for LbfgsOptions {
    fn default() -> Self {
        LbfgsOptions {
            history: 100,
            c1: 1e-4,
            c2: 0.9,
            max_line_evals: 25,
        }
    }
}

/// φ(α) = (f, φ'(α), ∇f) along the search direction.
type LineFn<'a> = dyn FnMut(&mut State, f64) -> Result<(f64, f64, Vec<f64>)> + 'a;

pub(crate) struct Lbfgs {
    opts: LbfgsOptions,
    s: VecDeque<Vec<f64>>,
    y: VecDeque<Vec<f64>>,
    first: bool,
}

impl Lbfgs {
    pub(crate) fn new(opts: LbfgsOptions) -> Self {
        Lbfgs {
            opts,
            s: VecDeque::new(),
            y: VecDeque::new(),
            first: true,
        }
    }

    /// d = −H g by the two-loop recursion.
    fn direction(&self, g: &[f64]) -> Vec<f64> {
        let k = self.s.len();
        let mut q: Vec<f64> = g.to_vec();
        let mut alpha = vec![0.0; k];
        let rho: Vec<f64> = (0..k)
            .map(|i| 1.0 / linalg::dot(&self.y[i], &self.s[i]))
            .collect();
        for i in (0..k).rev() {
            alpha[i] = rho[i] * linalg::dot(&self.s[i], &q);
            linalg::axpy(-alpha[i], &self.y[i], &mut q);
        }
        if k > 0 {
            let gamma = linalg::dot(&self.s[k - 1], &self.y[k - 1]) / linalg::norm2(&self.y[k - 1]);
            q.iter_mut().for_each(|v| *v *= gamma);
        }
        for i in 0..k {
            let beta = rho[i] * linalg::dot(&self.y[i], &q);
            linalg::axpy(alpha[i] - beta, &self.s[i], &mut q);
        }
        q.iter_mut().for_each(|v| *v = -*v);
        q
    }

    pub(crate) fn step(&mut self, st: &mut State, obj: &mut dyn Objective) -> Result<StepOutcome> {
        let n = st.x.len();
        let mut d = self.direction(&st.g);
        let mut dg = linalg::dot(&d, &st.g);
        if dg >= 0.0 || dg.is_nan() {
            // Not a descent direction (bad curvature pairs): restart from steepest descent.
            self.s.clear();
            self.y.clear();
            d = st.g.iter().map(|v| -v).collect();
            dg = -linalg::norm2(&st.g);
            self.first = true;
        }
        let a0 = if self.first {
            // PyTorch's first step: min(1, 1/‖g‖₁).
            (1.0 / st.g.iter().map(|v| v.abs()).sum::<f64>().max(1e-300)).min(1.0)
        } else {
            1.0
        };
        self.first = false;
        let ls = strong_wolfe(st, obj, &d, dg, a0, &self.opts)?;
        let Some((alpha, f_new, g_new)) = ls else {
            return Ok(StepOutcome::Failed);
        };
        let s: Vec<f64> = d.iter().map(|v| alpha * v).collect();
        let y: Vec<f64> = g_new.iter().zip(&st.g).map(|(a, b)| a - b).collect();
        let sy = linalg::dot(&s, &y);
        if sy > 1e-10 * linalg::norm(&s) * linalg::norm(&y) {
            if self.s.len() == self.opts.history {
                self.s.pop_front();
                self.y.pop_front();
            }
            self.s.push_back(s.clone());
            self.y.push_back(y);
        }
        for i in 0..n {
            st.x[i] += s[i];
        }
        st.f = f_new;
        st.g = g_new;
        Ok(StepOutcome::Moved)
    }
}

/// Strong-Wolfe line search along d from st.x. Returns (α, f, g) or None when no decrease.
fn strong_wolfe(
    st: &mut State,
    obj: &mut dyn Objective,
    d: &[f64],
    dg0: f64,
    a_init: f64,
    o: &LbfgsOptions,
) -> Result<Option<(f64, f64, Vec<f64>)>> {
    let f0 = st.f;
    let x0 = st.x.clone();
    let n = x0.len();
    let mut evals = 0usize;
    let mut phi = |st: &mut State, a: f64| -> Result<(f64, f64, Vec<f64>)> {
        let x: Vec<f64> = (0..n).map(|i| x0[i] + a * d[i]).collect();
        let mut g = vec![0.0; n];
        let f = st.eval(obj, &x, &mut g)?;
        let dg = linalg::dot(&g, d);
        Ok((f, dg, g))
    };
    let (mut a_prev, mut f_prev, mut dg_prev) = (0.0, f0, dg0);
    let mut a = a_init;
    let mut best: Option<(f64, f64, Vec<f64>)> = None;
    loop {
        let (f, dg, g) = phi(st, a)?;
        evals += 1;
        if f.is_finite() && f < f0 && best.as_ref().is_none_or(|b| f < b.1) {
            best = Some((a, f, g.clone()));
        }
        if !f.is_finite() || f > f0 + o.c1 * a * dg0 || (evals > 1 && f >= f_prev) {
            return Ok(zoom(
                st,
                &mut phi,
                (a_prev, f_prev, dg_prev),
                (a, f, dg),
                f0,
                dg0,
                o,
                evals,
            )?
            .or(best));
        }
        if dg.abs() <= -o.c2 * dg0 {
            return Ok(Some((a, f, g)));
        }
        if dg >= 0.0 {
            return Ok(zoom(
                st,
                &mut phi,
                (a, f, dg),
                (a_prev, f_prev, dg_prev),
                f0,
                dg0,
                o,
                evals,
            )?
            .or(best));
        }
        if evals >= o.max_line_evals {
            return Ok(best);
        }
        a_prev = a;
        f_prev = f;
        dg_prev = dg;
        a *= 2.0;
    }
}

#[allow(clippy::too_many_arguments)]
fn zoom(
    st: &mut State,
    phi: &mut LineFn<'_>,
    mut lo: (f64, f64, f64),
    mut hi: (f64, f64, f64),
    f0: f64,
    dg0: f64,
    o: &LbfgsOptions,
    mut evals: usize,
) -> Result<Option<(f64, f64, Vec<f64>)>> {
    let mut best: Option<(f64, f64, Vec<f64>)> = None;
    while evals < o.max_line_evals {
        // Cubic interpolation between lo and hi, safeguarded to the middle of the bracket.
        let (a1, f1, g1) = lo;
        let (a2, f2, g2) = hi;
        let d1 = g1 + g2 - 3.0 * (f1 - f2) / (a1 - a2);
        let disc = d1 * d1 - g1 * g2;
        let mut a = if disc >= 0.0 && hi.1.is_finite() {
            let d2 = disc.sqrt() * (a2 - a1).signum();
            a2 - (a2 - a1) * ((g2 + d2 - d1) / (g2 - g1 + 2.0 * d2))
        } else {
            0.5 * (a1 + a2)
        };
        let (lo_b, hi_b) = (a1.min(a2), a1.max(a2));
        let w = hi_b - lo_b;
        if !a.is_finite() || a < lo_b + 0.1 * w || a > hi_b - 0.1 * w {
            a = 0.5 * (a1 + a2);
        }
        if w < 1e-16 * a1.abs().max(1.0) {
            break;
        }
        let (f, dg, g) = phi(st, a)?;
        evals += 1;
        if f.is_finite() && f < f0 && best.as_ref().is_none_or(|b| f < b.1) {
            best = Some((a, f, g.clone()));
        }
        if !f.is_finite() || f > f0 + o.c1 * a * dg0 || f >= lo.1 {
            hi = (a, f, dg);
        } else {
            if dg.abs() <= -o.c2 * dg0 {
                return Ok(Some((a, f, g)));
            }
            if dg * (hi.0 - lo.0) >= 0.0 {
                hi = lo;
            }
            lo = (a, f, dg);
        }
    }
    Ok(best)
}
