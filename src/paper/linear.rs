//! The linear examples of supplement Section 3, end to end, on the library's own parts: a
//! [`LinearRig`] Â (θ_T = its 9 entries), the linear-solve tracker (Section 3.1), the perturbed
//! trackers T1/T2 (Eq. 23, 28), the implicit gradient (Eq. 12/36b), Broyden estimates (Eq. 3)
//! and the outer optimiser loop. Data: Eq. 18-22.
//!
//! Stopping rule (the same for every run, as the paper's "many thousands of steps" suggest
//! plain gradient descent): lr = [`LR`] from Â₀ = I, stop when max |∇| ≤ [`GRAD_TOL`] (of the
//! gradient the method *uses*) or after [`MAX_STEPS`] steps; divergence when ‖θ‖∞ > 1e3. Each
//! run also reports the first step at which its residual measure falls below the paper's
//! tolerance [`PAPER_RESIDUAL_TOL`], so its iteration counts compare with the supplement's.
//! L-BFGS is not used here: from Â₀ = I its first line searches of the γ1-only problem run
//! into the Â → ∞ valley of Section 3.3 and never come back, which gradient descent avoids.

use crate::error::Result;
use crate::implicit::broyden::{self, DirectionStream, Directions, Estimator};
use crate::implicit::{implicit_gradient, Dvhat, ImplicitOptions};
use crate::linalg;
use crate::optim::{self, Method, NoObserver, OptResult, SgdOptions, StopReason, StopRule};
use crate::rig::{LinearRig, Rig, RigExt};
use crate::tracker::linear_solve::{LinearSolve, LinearSolveTracker};
use crate::tracker::perturbed::{PerturbKind, Perturbation, PerturbedTracker};
use crate::tracker::{TrackRequest, Tracker};
use faer::Mat;
use rayon::prelude::*;
use serde::Serialize;
use std::sync::Arc;

/// C of Eq. 20 (3×4, row-major).
pub const C: [f64; 12] = [
    1.0, 2.0, 3.0, 1.0, 2.0, -1.0, 1.0, 1.0, 3.0, -1.0, -2.0, 1.0,
];
/// V of Eq. 20.
pub const V: [f64; 12] = [
    -1.0,
    -2.0,
    -3.0,
    -1.0,
    4.0,
    -2.0,
    2.0,
    2.0,
    -2.0,
    2.0 / 3.0,
    4.0 / 3.0,
    -2.0 / 3.0,
];
/// A of Eq. 21.
pub const A: [f64; 9] = [-1.0, 0.0, 0.0, 0.0, 2.0, 0.0, 0.0, 0.0, -2.0 / 3.0];
/// V̂ of Eq. 22.
pub const V_HAT: [f64; 12] = [
    -0.990, -2.00, -2.97, -1.00, 3.97, -1.98, 1.98, 2.01, -1.98, 0.667, 1.33, -0.667,
];
const IDENTITY: [f64; 9] = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];

/// Column k of a 3×4 row-major matrix.
fn col(m: &[f64], k: usize) -> Vec<f64> {
    (0..3).map(|i| m[i * 4 + k]).collect()
}

/// The residual level near which the supplement's runs of Tables 3-6 end (≈ 4e-8), far above
/// our tight rule's ≈ 4e-18. Every run reports, beside its
/// step count at [`GRAD_TOL`], the first step at which its residual measure falls below this
/// value; those are the counts to compare with the supplement's.
pub const PAPER_RESIDUAL_TOL: f64 = 4e-8;
/// Learning rate of every gradient descent of Section 3.
pub const LR: f64 = 0.02;
/// The tight stopping rule: max |∇| of the gradient the method uses.
pub const GRAD_TOL: f64 = 1e-9;
/// Step budget of every run: well above the slowest converging run (Table 4 without ∂v̂/∂θ,
/// about 30,000 steps), so that no converging run is cut short.
pub const MAX_STEPS: usize = 100_000;

/// Weights of the loss terms of Eq. 10.
#[derive(Clone, Copy, Debug)]
pub struct Gammas {
    /// γ1: control error.
    pub g1: f64,
    /// γ2: geometry error through the animation rig A.
    pub g2: f64,
    /// γ3: geometry error through the tracking rig Â.
    pub g3: f64,
}

/// The γ1-only weights.
const GAMMA1: Gammas = Gammas {
    g1: 1.0,
    g2: 0.0,
    g3: 0.0,
};

/// The γ1-only and γ2-only rows of Tables 1-2.
const SINGLE_TERMS: [(&str, Gammas); 2] = [
    ("gamma1", GAMMA1),
    (
        "gamma2",
        Gammas {
            g1: 0.0,
            g2: 1.0,
            g3: 0.0,
        },
    ),
];

/// What a fit watches besides its own stopping rule.
pub struct Watch<'a> {
    /// The run's residual measure at θ, compared with [`PAPER_RESIDUAL_TOL`].
    pub measure: &'a (dyn Fn(&[f64]) -> f64 + Sync),
    /// Keep a [`TracePoint`] every this many steps, and the last step (0: no trace).
    pub trace_every: usize,
    /// In the trace, compare the gradient used with the exact one (trackers with an exact
    /// derivative only).
    pub compare_exact: bool,
    /// Record L_Δ(s) of every finite-difference sub-iteration (Section 3.6, Figure 4): a
    /// Broyden fit's own updates; a fit with the exact ∂v̂/∂θ probes one random direction per
    /// pair and step without using the estimate.
    pub l_delta: bool,
}

impl<'a> Watch<'a> {
    /// Watches `measure` only.
    pub fn measure(measure: &'a (dyn Fn(&[f64]) -> f64 + Sync)) -> Self {
        Watch {
            measure,
            trace_every: 0,
            compare_exact: false,
            l_delta: false,
        }
    }
}

/// One recorded step of a fit.
#[derive(Clone, Debug, Serialize)]
pub struct TracePoint {
    /// Step (0 = the start).
    pub step: usize,
    /// The run's residual measure.
    pub residual: f64,
    /// Â (row-major).
    pub theta: Vec<f64>,
    /// The tracked controls of every pair.
    pub controls: Vec<Vec<f64>>,
    /// cos∠(gradient used, exact gradient) (when compared).
    pub cos_to_exact: Option<f64>,
    /// ‖gradient used‖ / ‖exact gradient‖ (when compared).
    pub norm_ratio_to_exact: Option<f64>,
}

/// The outcome of one fit.
#[derive(Clone, Debug)]
pub struct Fit {
    /// Final Â (row-major).
    pub theta: Vec<f64>,
    /// Steps taken.
    pub iters: usize,
    /// First step at which the residual measure was below [`PAPER_RESIDUAL_TOL`].
    pub iters_paper_tol: Option<usize>,
    /// Why it stopped.
    pub reason: StopReason,
    /// Mean over evaluations of Σ_k ‖∂v̂_k/∂θ‖²_F (the estimate used).
    pub mean_dvhat_norm: f64,
    /// Mean over evaluations of Σ_k ‖estimate − exact‖²_F (Eq. 27).
    pub mean_l_vhat_prime: f64,
    /// L_Δ(s) of every finite-difference sub-iteration (when the watch asks for it).
    pub l_delta: Vec<Vec<f64>>,
    /// The recorded steps (see [`Watch`]).
    pub trace: Vec<TracePoint>,
}

/// A fitting problem of Section 3.
pub struct Problem<'a> {
    /// The tracker (inverse, T1, T2…).
    pub tracker: &'a dyn Tracker,
    /// The (c_k, v_k) pairs.
    pub pairs: Vec<(Vec<f64>, Vec<f64>)>,
    /// θ_R (the animation rig A) for the γ2 term.
    pub theta_r: Vec<f64>,
    /// Loss weights.
    pub gammas: Gammas,
    /// The rig structure Â(θ) (its own θ is not used).
    pub rig: LinearRig,
    /// Size of the (square) rig.
    pub dim: usize,
}

/// A square linear rig structure of size `dim`.
pub fn square_rig(dim: usize) -> LinearRig {
    LinearRig::new(dim, dim, &vec![0.0; dim * dim])
}

impl Problem<'_> {
    fn rig(&self) -> &LinearRig {
        &self.rig
    }

    /// The loss terms (L_γ1, L_γ2, L_γ3) of Eq. 10 at θ.
    pub fn terms(&self, theta: &[f64]) -> Result<[f64; 3]> {
        let rig = self.rig();
        let prep = self.tracker.prepare(rig, theta)?;
        let mut t = [0.0; 3];
        for (c, v) in &self.pairs {
            let ct = prep.track(&TrackRequest::new(v))?.controls;
            t[0] += linalg::norm2(&linalg::sub(&ct, c));
            t[1] += linalg::norm2(&linalg::sub(&rig.eval(&ct, &self.theta_r), v));
            t[2] += linalg::norm2(&linalg::sub(&rig.eval(&ct, theta), v));
        }
        Ok(t)
    }

    /// The tracked controls T(v_k; θ) of every pair.
    pub fn controls(&self, theta: &[f64]) -> Result<Vec<Vec<f64>>> {
        let prep = self.tracker.prepare(self.rig(), theta)?;
        self.pairs
            .iter()
            .map(|(_, v)| Ok(prep.track(&TrackRequest::new(v))?.controls))
            .collect()
    }

    /// The loss of Eq. 10 and its gradient (Eq. 13-15) at θ, with ∂T/∂θ from Eq. 12: without
    /// its ∂v̂/∂θ term (`exact = false`, the exact-inverse assumption) or with the tracker's
    /// exact ∂v̂/∂θ (`exact = true`).
    pub fn gradient(&self, theta: &[f64], exact: bool) -> Result<(f64, Vec<f64>)> {
        let mode = if exact { Dvhat::Exact } else { Dvhat::None };
        let mut g = vec![0.0; theta.len()];
        let loss = self.loss_grad(theta, &mode, &[], &mut g)?;
        Ok((loss, g))
    }

    /// Exact ∂v̂_k/∂θ (dim × dim²) for the diagnostics of Tables 5-6 (tiny problem only).
    fn exact_dvhat(&self, theta: &[f64]) -> Result<Vec<Mat<f64>>> {
        let rig = self.rig();
        let prep = self.tracker.prepare(rig, theta)?;
        let (m, p) = (self.dim, theta.len());
        let mut out = Vec::new();
        for (_, v) in &self.pairs {
            let req = TrackRequest::new(v);
            let res = prep.track(&req)?;
            let mut d = Mat::<f64>::zeros(m, p);
            for i in 0..m {
                let e: Vec<f64> = (0..m).map(|j| if i == j { 1.0 } else { 0.0 }).collect();
                let row = prep
                    .dvhat_vjp(&req, &res, &e, None)
                    .ok_or_else(|| crate::Error::invalid("tracker without exact ∂v̂/∂θ"))??;
                for j in 0..p {
                    d[(i, j)] = row[j];
                }
            }
            out.push(d);
        }
        Ok(out)
    }

    /// Loss and gradient at θ with ∂v̂/∂θ from `dvhat` (with Broyden: pair k's estimate
    /// `est[k]`).
    fn loss_grad(
        &self,
        theta: &[f64],
        dvhat: &Dvhat,
        est: &[Estimator],
        grad: &mut [f64],
    ) -> Result<f64> {
        let rig = self.rig();
        let prep = self.tracker.prepare(rig, theta)?;
        let g = self.gammas;
        grad.iter_mut().for_each(|x| *x = 0.0);
        let mut loss = 0.0;
        for (k, (c, v)) in self.pairs.iter().enumerate() {
            let req = TrackRequest::new(v);
            let res = prep.track(&req)?;
            let ct = &res.controls;
            let e1 = linalg::sub(ct, c);
            let e2 = linalg::sub(&rig.eval(ct, &self.theta_r), v);
            let e3 = linalg::sub(&rig.eval(ct, theta), v);
            loss +=
                g.g1 * linalg::norm2(&e1) + g.g2 * linalg::norm2(&e2) + g.g3 * linalg::norm2(&e3);
            // ∂ℓ/∂c (Eq. 13-15 before the chain rule through T).
            let mut dl_dc: Vec<f64> = e1.iter().map(|x| 2.0 * g.g1 * x).collect();
            if g.g2 != 0.0 {
                linalg::axpy(2.0 * g.g2, &rig.vjp_c(ct, &self.theta_r, &e2), &mut dl_dc);
            }
            if g.g3 != 0.0 {
                linalg::axpy(2.0 * g.g3, &rig.vjp_c(ct, theta, &e3), &mut dl_dc);
                // γ3's explicit dependence on θ through Â (Eq. 15, second part).
                linalg::axpy(2.0 * g.g3, &rig.vjp_theta(ct, theta, &e3, None), grad);
            }
            let gk = implicit_gradient(
                prep.as_ref(),
                &req,
                &res,
                &dl_dc,
                None,
                dvhat,
                est.get(k).map(|e| &e.b),
                None,
                &ImplicitOptions::default(),
            )?;
            linalg::axpy(1.0, &gk, grad);
        }
        Ok(loss)
    }

    /// v̂_k(θ) for every pair.
    fn vhats(&self, theta: &[f64]) -> Result<Vec<Vec<f64>>> {
        let rig = self.rig();
        let prep = self.tracker.prepare(rig, theta)?;
        self.pairs
            .iter()
            .map(|(_, v)| Ok(rig.eval(&prep.track(&TrackRequest::new(v))?.controls, theta)))
            .collect()
    }

    /// v̂_k(θ + s·d) for every direction d, step s of `steps` and pair k (indexed
    /// [direction][step][pair]), directions in parallel (one tracker preparation serves every
    /// pair), collected in order.
    fn vhats_along(
        &self,
        theta: &[f64],
        directions: &[Vec<f64>],
        steps: &[f64],
    ) -> Result<Vec<Vec<Vec<Vec<f64>>>>> {
        directions
            .par_iter()
            .map(|dir| {
                steps
                    .iter()
                    .map(|&s| {
                        let th: Vec<f64> = theta.iter().zip(dir).map(|(t, d)| t + s * d).collect();
                        self.vhats(&th)
                    })
                    .collect::<Result<Vec<_>>>()
            })
            .collect()
    }

    /// Fits θ_T from θ0 with `method` and `stop`, ∂v̂/∂θ from `mode`, recording what `watch`
    /// asks for.
    pub fn fit(
        &self,
        theta0: &[f64],
        mode: &Dvhat,
        method: &Method,
        stop: &StopRule,
        seed: u64,
        watch: &Watch,
    ) -> Result<Fit> {
        let mut obj = FitObjective::new(self, mode, watch, seed, theta0.len());
        let r = optim::minimize(&mut obj, theta0, method, stop, &mut NoObserver)?;
        obj.finish(r)
    }
}

/// The loss of Eq. 10 during one [`Problem::fit`], with its ∂v̂/∂θ source and what the fit
/// watches: Broyden estimates (one per pair), the diagnostics of Tables 5-6, the trace.
struct FitObjective<'f, 'a> {
    prob: &'f Problem<'a>,
    mode: &'f Dvhat,
    watch: &'f Watch<'f>,
    /// The step grid of every finite difference.
    steps: Vec<f64>,
    /// Per pair, with [`Dvhat::Broyden`].
    est: Vec<Estimator>,
    dirs: DirectionStream,
    /// Evaluations with the exact ∂v̂/∂θ at hand, and the sums of Σ_k ‖estimate‖²_F and
    /// Σ_k ‖estimate − exact‖²_F over them.
    diag_count: usize,
    norm_sum: f64,
    err_sum: f64,
    l_delta: Vec<Vec<f64>>,
    /// Gradient descent evaluates every iterate exactly once, in order: evaluation k is step
    /// k (0 = the start).
    step: usize,
    below: Option<usize>,
    trace: Vec<TracePoint>,
    /// The last step off the trace grid (step, residual, θ, gradient used).
    last: Option<(usize, f64, Vec<f64>, Vec<f64>)>,
}

/// v̂_k(θ + s·d_i) of pair k, step s of `steps` and direction i, from `all` (indexed as
/// [`Problem::vhats_along`]).
fn lookup(steps: &[f64], all: &[Vec<Vec<Vec<f64>>>], i: usize, k: usize, s: f64) -> Vec<f64> {
    let j = steps.iter().position(|x| *x == s).unwrap_or(0);
    all[i][j][k].clone()
}

impl<'f, 'a> FitObjective<'f, 'a> {
    fn new(
        prob: &'f Problem<'a>,
        mode: &'f Dvhat,
        watch: &'f Watch<'f>,
        seed: u64,
        p: usize,
    ) -> Self {
        let steps = broyden::default_steps();
        FitObjective {
            prob,
            mode,
            watch,
            est: vec![Estimator::new(steps.clone(), false, p); prob.pairs.len()],
            steps,
            dirs: DirectionStream::new(seed),
            diag_count: 0,
            norm_sum: 0.0,
            err_sum: 0.0,
            l_delta: Vec::new(),
            step: 0,
            below: None,
            trace: Vec::new(),
            last: None,
        }
    }

    /// Section 3.6's probe of the exact runs: L_Δ(s) along one random direction per pair.
    fn probe_l_delta(&mut self, theta: &[f64]) -> Result<()> {
        let d = self.dirs.next_unit(theta.len());
        let v0 = self.prob.vhats(theta)?;
        let all = self.prob.vhats_along(theta, &[d], &self.steps)?;
        let steps = &self.steps;
        for (k, v0k) in v0.iter().enumerate() {
            let (_, ld, _) =
                broyden::finite_differences(v0k, steps, |s| Ok(lookup(steps, &all, 0, k, s)))?;
            self.l_delta.push(ld);
        }
        Ok(())
    }

    /// One Broyden update of every pair's estimate (Eq. 3) along the directions of `d`.
    fn update_estimates(&mut self, theta: &[f64], d: &Directions) -> Result<()> {
        let p = theta.len();
        let v0 = self.prob.vhats(theta)?;
        // Steepest descent: the predictor is the gradient with the current estimates.
        let (prob, mode, est) = (self.prob, self.mode, &self.est);
        let directions = d.pick(&mut self.dirs, p, || {
            let mut g0 = vec![0.0; p];
            prob.loss_grad(theta, mode, est, &mut g0)?;
            Ok(g0)
        })?;
        // v̂ at θ + s·d for every direction and step in parallel; the updates then run in
        // order.
        let all = self.prob.vhats_along(theta, &directions, &self.steps)?;
        let steps = &self.steps;
        let mut lds = Vec::with_capacity(v0.len());
        for (k, (est, v0k)) in self.est.iter_mut().zip(&v0).enumerate() {
            lds.push(est.update(&directions, v0k, |i, s| Ok(lookup(steps, &all, i, k, s)))?);
        }
        if self.watch.l_delta {
            for i in 0..directions.len() {
                self.l_delta.extend(lds.iter().map(|l| l[i].clone()));
            }
        }
        Ok(())
    }

    /// Adds Σ_k ‖∂v̂_k/∂θ used‖²_F and Σ_k ‖used − exact‖²_F (Eq. 27) to the diagnostics of
    /// Tables 5-6.
    fn record_dvhat(&mut self, exact: &[Mat<f64>], p: usize) {
        let (norm, err) = match self.mode {
            Dvhat::Broyden(_) => {
                let (mut nrm, mut err) = (0.0, 0.0);
                for (e, ex) in self.est.iter().zip(exact) {
                    let b = e.b.dense(self.prob.dim, p);
                    nrm += linalg::frob2(&b);
                    err += linalg::frob2(&(&b - ex));
                }
                (nrm, err)
            }
            Dvhat::Exact => (exact.iter().map(linalg::frob2).sum(), 0.0),
            Dvhat::None => (0.0, exact.iter().map(linalg::frob2).sum()),
        };
        self.diag_count += 1;
        self.norm_sum += norm;
        self.err_sum += err;
    }

    /// The trace point of step k at θ, where the method used `grad`.
    fn point(&self, k: usize, residual: f64, theta: &[f64], grad: &[f64]) -> Result<TracePoint> {
        let (cos, ratio) = if self.watch.compare_exact {
            let (_, ge) = self.prob.gradient(theta, true)?;
            let (nu, ne) = (linalg::norm(grad), linalg::norm(&ge));
            let c = linalg::dot(grad, &ge) / (nu * ne).max(1e-300);
            (Some(c), Some(nu / ne.max(1e-300)))
        } else {
            (None, None)
        };
        Ok(TracePoint {
            step: k,
            residual,
            theta: theta.to_vec(),
            controls: self.prob.controls(theta)?,
            cos_to_exact: cos,
            norm_ratio_to_exact: ratio,
        })
    }

    /// What the watch asks for at this step: the residual against the paper's tolerance and
    /// the trace.
    fn watch_step(&mut self, theta: &[f64], grad: &[f64]) -> Result<()> {
        let k = self.step;
        self.step += 1;
        let residual = (self.watch.measure)(theta);
        if self.below.is_none() && residual < PAPER_RESIDUAL_TOL {
            self.below = Some(k);
        }
        if self.watch.trace_every > 0 {
            if k % self.watch.trace_every == 0 {
                let pt = self.point(k, residual, theta, grad)?;
                self.trace.push(pt);
            } else {
                // Only the last step off the grid is kept: copy, trace after the run.
                self.last = Some((k, residual, theta.to_vec(), grad.to_vec()));
            }
        }
        Ok(())
    }

    /// The fit's outcome from the optimiser's.
    fn finish(mut self, r: OptResult) -> Result<Fit> {
        if let Some((k, residual, theta, grad)) = self.last.take() {
            if self.trace.last().is_none_or(|t| t.step < k) {
                let pt = self.point(k, residual, &theta, &grad)?;
                self.trace.push(pt);
            }
        }
        let cnt = self.diag_count.max(1) as f64;
        Ok(Fit {
            // Divergence keeps the last iterate: it is what shows the blow-up.
            theta: if r.reason == StopReason::Diverged {
                r.last_x
            } else {
                r.best_x
            },
            iters: r.iterations,
            iters_paper_tol: self.below,
            reason: r.reason,
            mean_dvhat_norm: self.norm_sum / cnt,
            mean_l_vhat_prime: self.err_sum / cnt,
            l_delta: self.l_delta,
            trace: self.trace,
        })
    }
}

impl optim::Objective for FitObjective<'_, '_> {
    /// Eq. 10 and its gradient (Eq. 13-15 through Eq. 12) with the fit's ∂v̂/∂θ.
    fn value_grad(&mut self, theta: &[f64], grad: &mut [f64]) -> Result<f64> {
        let exact = match self.mode {
            Dvhat::None => None,
            _ => self.prob.exact_dvhat(theta).ok(),
        };
        match self.mode {
            Dvhat::None => {}
            Dvhat::Exact => {
                if self.watch.l_delta {
                    self.probe_l_delta(theta)?;
                }
            }
            Dvhat::Broyden(d) => self.update_estimates(theta, d)?,
        }
        let loss = self.prob.loss_grad(theta, self.mode, &self.est, grad)?;
        if let Some(ex) = exact {
            self.record_dvhat(&ex, theta.len());
        }
        self.watch_step(theta, grad)?;
        Ok(loss)
    }
}

fn frob2_diff(a: &[f64], b: &[f64]) -> f64 {
    linalg::norm2(&linalg::sub(a, b))
}

/// ‖ÂC − V‖²_F over the given columns.
fn l_d(theta: &[f64], c: &[f64], v: &[f64], cols: usize) -> f64 {
    let a = linalg::from_row_major(3, 3, theta);
    (0..cols)
        .map(|k| frob2_diff(&linalg::matvec(&a, &col(c, k)), &col(v, k)))
        .sum()
}

/// The direct method: Â = V C⁺ (least squares over the given columns).
pub fn direct_fit(v: &[f64], c: &[f64], cols: usize) -> Vec<f64> {
    let cm = Mat::from_fn(3, cols, |i, k| c[i * 4 + k]);
    let vm = Mat::from_fn(3, cols, |i, k| v[i * 4 + k]);
    linalg::to_row_major(&(&vm * &linalg::pinv(&cm, 1e-12)))
}

fn pairs(c: &[f64], v: &[f64], cols: usize) -> Vec<(Vec<f64>, Vec<f64>)> {
    (0..cols).map(|k| (col(c, k), col(v, k))).collect()
}

/// Table 1 row.
#[derive(Clone, Debug, Serialize)]
pub struct Row1 {
    /// ‖ÂC − V‖²_F.
    #[serde(rename = "L_D")]
    pub l_d: f64,
    /// L_γ1 + L_γ2 + L_γ3 at the final Â.
    #[serde(rename = "L_gammas")]
    pub l_gammas: f64,
    /// ‖Â − A‖²_F.
    #[serde(rename = "A_err")]
    pub a_err: f64,
    /// Steps taken to the tight rule (0 for the direct method).
    pub iters: usize,
    /// First step with ‖Â − A‖²_F < [`PAPER_RESIDUAL_TOL`] (0 for the direct method).
    pub iters_paper_tol: Option<usize>,
}

/// Table 2 row.
#[derive(Clone, Debug, Serialize)]
pub struct Row2 {
    /// ‖ÂC − V̂‖²_F.
    #[serde(rename = "L_D")]
    pub l_d: f64,
    /// L_γ1.
    #[serde(rename = "L_gamma1")]
    pub l_gamma1: f64,
    /// L_γ2.
    #[serde(rename = "L_gamma2")]
    pub l_gamma2: f64,
    /// ‖Â − Â₄‖²_F.
    #[serde(rename = "A_minus_A4")]
    pub a_minus_a4: f64,
    /// ‖Â − A‖²_F.
    #[serde(rename = "A_err")]
    pub a_err: f64,
    /// Steps taken to the tight rule.
    pub iters: usize,
    /// First step with ‖Â − Â₄‖²_F (γ1) or ‖Â − A‖²_F (γ2) < [`PAPER_RESIDUAL_TOL`].
    pub iters_paper_tol: Option<usize>,
}

/// Tables 3/4 row.
#[derive(Clone, Debug, Serialize)]
pub struct Row34 {
    /// ‖V − ÂC + ÂC̃‖²_F (Table 3) or ‖V − ÂC + Â²C̃‖²_F (Table 4).
    pub residual: f64,
    /// Steps taken to the tight rule.
    pub iters: usize,
    /// First step with the residual < [`PAPER_RESIDUAL_TOL`].
    pub iters_paper_tol: Option<usize>,
    /// Why the run stopped.
    pub stop: StopReason,
}

/// Tables 5/6 row.
#[derive(Clone, Debug, Serialize)]
pub struct Row56 {
    /// Steps taken to the tight rule.
    pub iters: usize,
    /// First step with the residual < [`PAPER_RESIDUAL_TOL`].
    pub iters_paper_tol: Option<usize>,
    /// μ(Σ_k ‖∂v̂_k/∂θ‖²_F).
    pub mean_dvhat_norm: f64,
    /// μ(L_v̂').
    #[serde(rename = "mean_L_vhat_prime")]
    pub mean_l_vhat_prime: f64,
    /// Residual of Table 3/4 at the end.
    pub residual: f64,
    /// Why the run stopped.
    pub stop: StopReason,
}

/// An iteration count ratio at both stopping rules.
#[derive(Clone, Debug, Serialize)]
pub struct Ratio {
    /// At [`PAPER_RESIDUAL_TOL`] (None when a run never got there).
    pub paper_tol: Option<f64>,
    /// At the tight rule.
    pub tight: f64,
}

/// The gradient-descent iteration θ ← θ − lr·g(θ) linearised at a fixed point θ*.
#[derive(Clone, Debug, Serialize)]
pub struct IterationSpectrum {
    /// Eigenvalues [re, im] of J = ∂g/∂θ at θ* (central differences), by real part.
    pub jacobian_eigenvalues: Vec<[f64; 2]>,
    /// Spectral radius of the iteration matrix I − lr·J (< 1: θ* attracts the iteration).
    pub spectral_radius: f64,
}

/// Why Table 4's γ1-only run is slow, not stuck: the iteration at the optimum and the path.
#[derive(Clone, Debug, Serialize)]
pub struct Table4Analysis {
    /// θ* (row-major): where the run with ∂v̂/∂θ ends (residual ≈ 0).
    pub optimum: Vec<f64>,
    /// θ* where the γ1-only run ends.
    pub optimum_without_dvhat: Vec<f64>,
    /// ‖θ*_with − θ*_without‖²_F: both runs reach the same Â.
    pub optimum_distance2: f64,
    /// The learning rate.
    pub lr: f64,
    /// The γ1-only iteration (gradient without ∂v̂/∂θ) at θ*.
    pub without_dvhat: IterationSpectrum,
    /// The iteration with the exact ∂v̂/∂θ (the true gradient) at θ*.
    pub with_dvhat: IterationSpectrum,
    /// Largest ‖Â‖_F along the γ1-only run and along the run with ∂v̂/∂θ.
    pub max_theta_norm: [f64; 2],
    /// Largest residual along the two runs.
    pub max_residual: [f64; 2],
    /// Step after which the γ1-only run's ‖Â‖_F stays below twice its final value, and the
    /// same for the run with ∂v̂/∂θ: the length of the detour through large ‖Â‖.
    pub detour_steps: [usize; 2],
    /// Median over the γ1-only run's recorded steps of cos∠(gradient used, exact gradient).
    pub median_cos_to_exact: f64,
    /// Median of ‖gradient used‖ / ‖exact gradient‖ over the same steps.
    pub median_norm_ratio_to_exact: f64,
}

/// Everything `facecal paper linear` reports.
#[derive(Clone, Debug, Serialize)]
pub struct LinearReport {
    /// Table 1.
    pub table1: Table<Row1>,
    /// Table 2.
    pub table2: Table<Row2>,
    /// Table 3 (T1).
    pub table3: Table<Row34>,
    /// Table 4 (T2).
    pub table4: Table<Row34>,
    /// Table 5 (T1, Broyden).
    pub table5: Table<Row56>,
    /// Table 6 (T2, Broyden).
    pub table6: Table<Row56>,
    /// Iteration ratios to compare with the supplement's: without / with ∂v̂/∂θ (Tables 3, 4)
    /// and steepest descent / autodiff (Tables 5, 6).
    pub ratios: Table<Ratio>,
    /// Table 4's γ1-only run examined.
    pub table4_analysis: Table4Analysis,
    /// Section 3.3.
    pub singularity: serde_json::Value,
    /// Figure 4.
    pub fd_sweep: serde_json::Value,
    /// The stopping rules used.
    pub stopping_rules: serde_json::Value,
}

/// One recorded descent of Section 3.3 (Figures 1-3).
#[derive(Clone, Debug)]
pub struct SingularityTrace {
    /// The run's key (`scalar_start_one`, `start_identity`, `start_eq19`).
    pub key: String,
    /// Size of the square rig (1 or 2).
    pub dim: usize,
    /// The controls c_k of the pairs (the columns of C) the descent should reach.
    pub controls: Vec<Vec<f64>>,
    /// The rig Â that explains the pairs (row-major).
    pub truth: Vec<f64>,
    /// The recorded steps.
    pub trace: Vec<TracePoint>,
}

/// The recorded paths of the runs the figures show.
#[derive(Clone, Debug, Default)]
pub struct Traces {
    /// Figures 1-3: Section 3.3's runs (scalar from Â₀ = 1, Eq. 18 from Â₀ = I, from Eq. 19).
    pub singularity: Vec<SingularityTrace>,
    /// Table 4's two runs (γ1 only, with ∂v̂/∂θ).
    pub table4: Vec<(String, Vec<TracePoint>)>,
    /// Figure 4: L_Δ(s) of every finite-difference sub-iteration of the autodiff runs, T1, T2.
    pub l_delta: [Vec<Vec<f64>>; 2],
}

/// `facecal paper linear`'s numbers and the traces of its figures.
#[derive(Clone, Debug)]
pub struct LinearRun {
    /// The tables (printed, or `--json`).
    pub report: LinearReport,
    /// The figures' data (`--report`).
    pub traces: Traces,
}

/// Gradient descent and the stopping rule of every run of Section 3.
pub fn gd_stop() -> (Method, StopRule) {
    (
        Method::Sgd(SgdOptions {
            lr: LR,
            ..Default::default()
        }),
        StopRule {
            max_iters: MAX_STEPS,
            grad_tol: GRAD_TOL,
            max_x_norm: 1e3,
            ..Default::default()
        },
    )
}

fn inverse() -> LinearSolveTracker {
    LinearSolveTracker::new(LinearSolve::Inverse)
}

/// c̃ as a lookup by target: C̃ = A⁻¹(V̂ − V), columns matched to the columns of V.
fn ctilde_lookup() -> Perturbation {
    let a_inv = [-1.0, 0.0, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0, -1.5];
    let table: Vec<(Vec<f64>, Vec<f64>)> = (0..3)
        .map(|k| {
            let dv = linalg::sub(&col(&V_HAT, k), &col(&V, k));
            (
                col(&V, k),
                linalg::matvec(&linalg::from_row_major(3, 3, &a_inv), &dv),
            )
        })
        .collect();
    Arc::new(move |v: &[f64]| {
        table
            .iter()
            .find(|(t, _)| t.as_slice() == v)
            .map(|(_, c)| c.clone())
    })
}

fn ctilde_matrix() -> Vec<Vec<f64>> {
    let f = ctilde_lookup();
    (0..3).map(|k| f(&col(&V, k)).unwrap_or_default()).collect()
}

/// Residual of Table 3 (power 1) or Table 4 (power 2): ‖V − ÂC + Â^p C̃‖²_F, three columns
/// (what γ1 drives to zero with T1, Eq. 23, or T2, Eq. 28).
pub fn perturbed_residual(theta: &[f64], power: u32) -> f64 {
    let a = linalg::from_row_major(3, 3, theta);
    let ct = ctilde_matrix();
    (0..3)
        .map(|k| {
            let mut t = linalg::matvec(&a, &ct[k]);
            if power == 2 {
                t = linalg::matvec(&a, &t);
            }
            let ac = linalg::matvec(&a, &col(&C, k));
            let r: Vec<f64> = (0..3).map(|i| col(&V, k)[i] - ac[i] + t[i]).collect();
            linalg::norm2(&r)
        })
        .sum()
}

fn perturbed(kind: PerturbKind) -> PerturbedTracker<LinearSolveTracker> {
    PerturbedTracker {
        base: inverse(),
        kind,
        ctilde: ctilde_lookup(),
    }
}

/// A table: row name → row.
pub type Table<R> = std::collections::BTreeMap<String, R>;

/// The γ1-only problem of Tables 3-6: the first three columns of C and V, θ_R = A.
fn gamma1_problem(tracker: &dyn Tracker) -> Problem<'_> {
    Problem {
        tracker,
        pairs: pairs(&C, &V, 3),
        theta_r: A.to_vec(),
        gammas: GAMMA1,
        rig: square_rig(3),
        dim: 3,
    }
}

/// Median of each column of L_Δ samples ([`median`]).
fn median_columns(samples: &[Vec<f64>]) -> Vec<f64> {
    let k = samples.first().map_or(0, |s| s.len());
    (0..k)
        .map(|j| median(samples.iter().map(|s| s[j]).collect()))
        .collect()
}

/// The upper median of the finite values (NaN when there are none).
fn median(mut v: Vec<f64>) -> f64 {
    v.retain(|x| x.is_finite());
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        f64::NAN
    } else {
        v[v.len() / 2]
    }
}

/// Section 3.3's runs: γ1 descent on the scalar (c, v) = (1, −1) from Â₀ = 1 (Figure 1), on
/// Eq. 18 from Â₀ = I (Figure 2, both blow up) and from Eq. 19 (Figure 3, converges).
struct SingularityCase {
    key: &'static str,
    dim: usize,
    pairs: Vec<(Vec<f64>, Vec<f64>)>,
    start: Vec<f64>,
    truth: Vec<f64>,
}

fn singularity_cases() -> Vec<SingularityCase> {
    // Eq. 18: Â = −I, C = [[1, 1], [2, 1]], V = ÂC; columns are the pairs.
    let c18 = [[1.0, 2.0], [1.0, 1.0]];
    let p18: Vec<(Vec<f64>, Vec<f64>)> = c18
        .iter()
        .map(|c| (c.to_vec(), c.iter().map(|x| -x).collect()))
        .collect();
    let truth = vec![-1.0, 0.0, 0.0, -1.0];
    vec![
        SingularityCase {
            key: "scalar_start_one",
            dim: 1,
            pairs: vec![(vec![1.0], vec![-1.0])],
            start: vec![1.0],
            truth: vec![-1.0],
        },
        SingularityCase {
            key: "start_identity",
            dim: 2,
            pairs: p18.clone(),
            start: vec![1.0, 0.0, 0.0, 1.0],
            truth: truth.clone(),
        },
        SingularityCase {
            key: "start_eq19",
            dim: 2,
            pairs: p18,
            start: vec![1.0, 1.0, 0.0, 1.0],
            truth,
        },
    ]
}

impl SingularityCase {
    fn problem<'a>(&self, tr: &'a dyn Tracker) -> Problem<'a> {
        Problem {
            tracker: tr,
            pairs: self.pairs.clone(),
            theta_r: self.truth.clone(),
            gammas: GAMMA1,
            rig: square_rig(self.dim),
            dim: self.dim,
        }
    }

    fn fit(&self) -> Result<Fit> {
        let tr = inverse();
        let (m, stop) = gd_stop();
        let truth = self.truth.clone();
        let measure = move |th: &[f64]| frob2_diff(th, &truth);
        let watch = Watch {
            trace_every: 50,
            ..Watch::measure(&measure)
        };
        self.problem(&tr)
            .fit(&self.start, &Dvhat::None, &m, &stop, 0, &watch)
    }

    fn row(&self, f: &Fit) -> Result<serde_json::Value> {
        let tr = inverse();
        let prob = self.problem(&tr);
        // The blow-up of Section 3.3 is slow under gradient descent (the gradient decays like
        // 1/‖Â‖²): detect it as "no convergence while ‖Â‖ grows more than tenfold and the
        // tracked controls shrink towards 0".
        let growth = linalg::norm_inf(&f.theta) / linalg::norm_inf(&self.start).max(1e-300);
        let c_norm = prob
            .controls(&f.theta)?
            .iter()
            .map(|c| linalg::norm_inf(c))
            .fold(0.0f64, f64::max);
        let diverged = matches!(f.reason, StopReason::Diverged | StopReason::NotFinite)
            || (!f.reason.converged() && growth > 10.0);
        Ok(serde_json::json!({
            "diverged": diverged,
            "stop": f.reason,
            "iters": f.iters,
            "iters_paper_tol": f.iters_paper_tol,
            "A_err": frob2_diff(&f.theta, &self.truth),
            "theta_growth": growth,
            "max_abs_tracked_control": c_norm,
            "A_final": f.theta,
            "L_gamma1": prob.terms(&f.theta).map(|t| t[0]).unwrap_or(f64::NAN),
        }))
    }
}

/// One independent run of `paper linear`.
enum Job {
    /// Table 1 (unperturbed V) or 2 (V̂), one single-term row.
    Direct { table: u8, key: &'static str },
    /// Tables 3-6: T1 or T2, one source of ∂v̂/∂θ.
    Perturbed { kind: PerturbKind, mode: Dvhat },
    /// Section 3.3.
    Singularity(usize),
}

impl Job {
    fn name(&self) -> String {
        match self {
            Job::Direct { table, key } => format!("table {table} {key}"),
            Job::Perturbed { kind, mode } => format!("{kind:?} {}", mode_key(mode)),
            Job::Singularity(i) => format!("Section 3.3 {}", singularity_cases()[*i].key),
        }
    }

    fn run(&self) -> Result<Fit> {
        let (m, stop) = gd_stop();
        match self {
            Job::Direct { table, key } => {
                let g = SINGLE_TERMS
                    .iter()
                    .find(|(k, _)| k == key)
                    .map_or(GAMMA1, |(_, g)| *g);
                let v = if *table == 1 { &V } else { &V_HAT };
                let tr = inverse();
                let prob = Problem {
                    tracker: &tr,
                    pairs: pairs(&C, v, 4),
                    theta_r: A.to_vec(),
                    gammas: g,
                    rig: square_rig(3),
                    dim: 3,
                };
                // The solution each row is known to reach: A, or Â₄ for Table 2's γ1.
                let target = if *table == 2 && *key == "gamma1" {
                    direct_fit(&V_HAT, &C, 4)
                } else {
                    A.to_vec()
                };
                let measure = move |th: &[f64]| frob2_diff(th, &target);
                prob.fit(
                    &IDENTITY,
                    &Dvhat::None,
                    &m,
                    &stop,
                    0,
                    &Watch::measure(&measure),
                )
            }
            Job::Perturbed { kind, mode } => {
                let tr = perturbed(*kind);
                let power = if *kind == PerturbKind::T1 { 1 } else { 2 };
                let measure = move |th: &[f64]| perturbed_residual(th, power);
                // Table 4's two runs are traced (the figure of residual and ‖Â‖ by step and
                // the analysis of the γ1-only run); the exact runs probe L_Δ (Figure 4).
                let table4 = *kind == PerturbKind::T2 && !matches!(mode, Dvhat::Broyden(_));
                let watch = Watch {
                    measure: &measure,
                    trace_every: if table4 { 50 } else { 0 },
                    compare_exact: table4 && matches!(mode, Dvhat::None),
                    l_delta: matches!(mode, Dvhat::Exact),
                };
                let seed = if matches!(mode, Dvhat::Broyden(_)) {
                    7
                } else {
                    0
                };
                gamma1_problem(&tr).fit(&IDENTITY, mode, &m, &stop, seed, &watch)
            }
            Job::Singularity(i) => singularity_cases()[*i].fit(),
        }
    }
}

fn mode_key(mode: &Dvhat) -> &'static str {
    match mode {
        Dvhat::None => "gamma1",
        Dvhat::Exact => "gamma1_dvhat",
        Dvhat::Broyden(Directions::Random(1)) => "random_1",
        Dvhat::Broyden(Directions::Random(10)) => "random_10",
        Dvhat::Broyden(Directions::Random(100)) => "random_100",
        Dvhat::Broyden(Directions::Random(_)) => "random",
        Dvhat::Broyden(Directions::SteepestDescent) => "steepest_descent",
    }
}

/// Every run of `paper linear`, the slowest first (they run in parallel).
fn jobs() -> Vec<Job> {
    let mut out = Vec::new();
    for d in [
        Directions::Random(100),
        Directions::Random(10),
        Directions::Random(1),
        Directions::SteepestDescent,
    ] {
        for kind in [PerturbKind::T1, PerturbKind::T2] {
            out.push(Job::Perturbed {
                kind,
                mode: Dvhat::Broyden(d.clone()),
            });
        }
    }
    for mode in [Dvhat::None, Dvhat::Exact] {
        for kind in [PerturbKind::T1, PerturbKind::T2] {
            out.push(Job::Perturbed {
                kind,
                mode: mode.clone(),
            });
        }
    }
    for table in [1, 2] {
        for (key, _) in SINGLE_TERMS {
            out.push(Job::Direct { table, key });
        }
    }
    for i in 0..singularity_cases().len() {
        out.push(Job::Singularity(i));
    }
    out
}

/// The number of independent runs of [`run_all`] (for a progress bar).
pub fn run_count() -> usize {
    jobs().len()
}

fn ratio(a: &Row34, b: &Row34) -> Ratio {
    Ratio {
        paper_tol: match (a.iters_paper_tol, b.iters_paper_tol) {
            (Some(x), Some(y)) if y > 0 => Some(x as f64 / y as f64),
            _ => None,
        },
        tight: a.iters as f64 / b.iters.max(1) as f64,
    }
}

/// Central-difference Jacobian of θ ↦ ∇ (9×9) and the spectrum of θ ← θ − lr·∇ at θ.
fn iteration_spectrum(prob: &Problem, theta: &[f64], exact: bool) -> Result<IterationSpectrum> {
    let p = theta.len();
    let h = 1e-6;
    let mut j = Mat::<f64>::zeros(p, p);
    for q in 0..p {
        let mut tp = theta.to_vec();
        let mut tm = theta.to_vec();
        tp[q] += h;
        tm[q] -= h;
        let (_, gp) = prob.gradient(&tp, exact)?;
        let (_, gm) = prob.gradient(&tm, exact)?;
        for r in 0..p {
            j[(r, q)] = (gp[r] - gm[r]) / (2.0 * h);
        }
    }
    let ev = j
        .eigenvalues()
        .map_err(|e| crate::Error::numerical(format!("eigenvalues: {e:?}"), "none"))?;
    let mut ev: Vec<[f64; 2]> = ev.iter().map(|z| [z.re, z.im]).collect();
    ev.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
    let spectral_radius = ev
        .iter()
        .map(|[re, im]| ((1.0 - LR * re).powi(2) + (LR * im).powi(2)).sqrt())
        .fold(0.0, f64::max);
    Ok(IterationSpectrum {
        jacobian_eigenvalues: ev,
        spectral_radius,
    })
}

/// The last step after which ‖Â‖_F stays below twice its final value.
fn detour_end(trace: &[TracePoint]) -> usize {
    let Some(fin) = trace.last() else { return 0 };
    let lim = 2.0 * linalg::norm(&fin.theta);
    trace
        .iter()
        .rev()
        .find(|t| linalg::norm(&t.theta) > lim)
        .map_or(0, |t| t.step)
}

fn table4_analysis(without: &Fit, with: &Fit) -> Result<Table4Analysis> {
    let tr = perturbed(PerturbKind::T2);
    let prob = gamma1_problem(&tr);
    let max_of = |t: &[TracePoint], f: &dyn Fn(&TracePoint) -> f64| {
        t.iter()
            .map(f)
            .filter(|x| x.is_finite())
            .fold(0.0, f64::max)
    };
    let norm = |t: &TracePoint| linalg::norm(&t.theta);
    let res = |t: &TracePoint| t.residual;
    Ok(Table4Analysis {
        optimum: with.theta.clone(),
        optimum_without_dvhat: without.theta.clone(),
        optimum_distance2: frob2_diff(&with.theta, &without.theta),
        lr: LR,
        without_dvhat: iteration_spectrum(&prob, &with.theta, false)?,
        with_dvhat: iteration_spectrum(&prob, &with.theta, true)?,
        max_theta_norm: [max_of(&without.trace, &norm), max_of(&with.trace, &norm)],
        max_residual: [max_of(&without.trace, &res), max_of(&with.trace, &res)],
        detour_steps: [detour_end(&without.trace), detour_end(&with.trace)],
        median_cos_to_exact: median(
            without
                .trace
                .iter()
                .filter_map(|t| t.cos_to_exact)
                .collect(),
        ),
        median_norm_ratio_to_exact: median(
            without
                .trace
                .iter()
                .filter_map(|t| t.norm_ratio_to_exact)
                .collect(),
        ),
    })
}

/// Runs every experiment of Section 3; the independent runs in parallel (each is serial and
/// seeded, results collected in order: identical for any thread count). `done` is called with
/// each run's name when it finishes.
pub fn run_all(done: &(dyn Fn(&str) + Sync)) -> Result<LinearRun> {
    let jobs = jobs();
    let fits: Vec<Fit> = jobs
        .par_iter()
        .map(|j| {
            let f = j.run();
            done(&j.name());
            f
        })
        .collect::<Result<Vec<_>>>()?;
    let runs = Runs { jobs, fits };
    let (table1, table2) = tables_1_2(&runs)?;
    let t = tables_3_6(&runs);
    let [table3, table4] = t.t34;
    let [table5, table6] = t.t56;
    let ratios = ratios(&table3, &table4, &table5, &table6);
    let without = runs.find(&|j| {
        matches!(
            j,
            Job::Perturbed {
                kind: PerturbKind::T2,
                mode: Dvhat::None
            }
        )
    });
    let with = runs.find(&|j| {
        matches!(
            j,
            Job::Perturbed {
                kind: PerturbKind::T2,
                mode: Dvhat::Exact
            }
        )
    });
    let table4_analysis = table4_analysis(without, with)?;
    let (singularity, sing_traces) = singularity(&runs)?;
    let l_delta = t.l_delta;
    let steps = broyden::default_steps();
    let report = LinearReport {
        table1,
        table2,
        table3,
        table4,
        table5,
        table6,
        ratios,
        table4_analysis,
        singularity: serde_json::Value::Object(singularity),
        fd_sweep: serde_json::json!({
            "s": steps,
            "L_delta": median_columns(&l_delta[1]),
            "L_delta_t1": median_columns(&l_delta[0]),
            "samples_t1": l_delta[0].len(),
            "samples_t2": l_delta[1].len(),
            "statistic": "median over every finite-difference sub-iteration (one random direction per pair and step, along the autodiff runs of Tables 5/6)",
        }),
        stopping_rules: serde_json::json!({
            "all_runs": format!("gradient descent lr = {LR} from A = I (Section 3.3: its own starts), stop when max|grad used| <= {GRAD_TOL:e} or after {MAX_STEPS} steps, diverged when max|theta| > 1e3"),
            "paper_tolerance": PAPER_RESIDUAL_TOL,
            "paper_tolerance_measure": {
                "table1": "|A_hat - A|_F^2",
                "table2": "gamma1: |A_hat - A_4|_F^2, gamma2: |A_hat - A|_F^2",
                "tables3_6": "the residual column",
                "singularity": "|A_hat - A|_F^2",
            },
            "iters_paper_tol": "first step at which the measure is below paper_tolerance",
        }),
    };
    let traces = Traces {
        singularity: sing_traces,
        table4: t
            .t4_fits
            .iter()
            .map(|(k, f)| (k.to_string(), f.trace.clone()))
            .collect(),
        l_delta,
    };
    Ok(LinearRun { report, traces })
}

/// Every job of `paper linear` with its fit.
struct Runs {
    jobs: Vec<Job>,
    fits: Vec<Fit>,
}

impl Runs {
    /// The fit of the first job that is `want`ed.
    fn find(&self, want: &dyn Fn(&Job) -> bool) -> &Fit {
        let i = self.jobs.iter().position(want).unwrap_or(0);
        &self.fits[i]
    }
}

/// Tables 1 and 2.
fn tables_1_2(runs: &Runs) -> Result<(Table<Row1>, Table<Row2>)> {
    // Table 1: all four columns, unperturbed V, from Â₀ = I.
    let tr = inverse();
    let all = Gammas {
        g1: 1.0,
        g2: 1.0,
        g3: 1.0,
    };
    let prob = |v: &[f64]| Problem {
        tracker: &tr,
        pairs: pairs(&C, v, 4),
        theta_r: A.to_vec(),
        gammas: all,
        rig: square_rig(3),
        dim: 3,
    };
    let p1 = prob(&V);
    let row1 = |theta: &[f64], iters, at_tol| -> Result<Row1> {
        Ok(Row1 {
            l_d: l_d(theta, &C, &V, 4),
            l_gammas: p1.terms(theta)?.iter().sum(),
            a_err: frob2_diff(theta, &A),
            iters,
            iters_paper_tol: at_tol,
        })
    };
    let mut table1 = Table::new();
    table1.insert("direct".into(), row1(&direct_fit(&V, &C, 4), 0, Some(0))?);
    // Table 2: perturbed V̂, all four columns, from Â₀ = I; Â₄ = the direct least-squares fit.
    let a4 = direct_fit(&V_HAT, &C, 4);
    let p2 = prob(&V_HAT);
    let row2 = |theta: &[f64], iters, at_tol| -> Result<Row2> {
        let t = p2.terms(theta)?;
        Ok(Row2 {
            l_d: l_d(theta, &C, &V_HAT, 4),
            l_gamma1: t[0],
            l_gamma2: t[1],
            a_minus_a4: frob2_diff(theta, &a4),
            a_err: frob2_diff(theta, &A),
            iters,
            iters_paper_tol: at_tol,
        })
    };
    let mut table2 = Table::new();
    table2.insert("direct".into(), row2(&a4, 0, Some(0))?);
    for (key, _) in SINGLE_TERMS {
        let f = runs.find(&|j| matches!(j, Job::Direct { table: 1, key: k } if *k == key));
        table1.insert(key.into(), row1(&f.theta, f.iters, f.iters_paper_tol)?);
        let f = runs.find(&|j| matches!(j, Job::Direct { table: 2, key: k } if *k == key));
        table2.insert(key.into(), row2(&f.theta, f.iters, f.iters_paper_tol)?);
    }
    Ok((table1, table2))
}

/// Tables 3-6 (T1, T2), the L_Δ samples of Figure 4 and Table 4's fits.
struct Tables36<'r> {
    t34: [Table<Row34>; 2],
    t56: [Table<Row56>; 2],
    l_delta: [Vec<Vec<f64>>; 2],
    t4_fits: Vec<(&'static str, &'r Fit)>,
}

/// Tables 3-6 from the perturbed runs.
fn tables_3_6(runs: &Runs) -> Tables36<'_> {
    let mut t34 = [Table::new(), Table::new()];
    let mut t56 = [Table::new(), Table::new()];
    let mut l_delta: [Vec<Vec<f64>>; 2] = [Vec::new(), Vec::new()];
    let mut t4_fits = Vec::new();
    for (ti, kind) in [PerturbKind::T1, PerturbKind::T2].into_iter().enumerate() {
        let power = ti as u32 + 1;
        for (j, f) in runs.jobs.iter().zip(&runs.fits) {
            let Job::Perturbed { kind: k, mode } = j else {
                continue;
            };
            if *k != kind {
                continue;
            }
            let residual = perturbed_residual(&f.theta, power);
            let key = mode_key(mode);
            if !matches!(mode, Dvhat::Broyden(_)) {
                t34[ti].insert(
                    key.into(),
                    Row34 {
                        residual,
                        iters: f.iters,
                        iters_paper_tol: f.iters_paper_tol,
                        stop: f.reason,
                    },
                );
                if kind == PerturbKind::T2 {
                    t4_fits.push((key, f));
                }
            }
            if !matches!(mode, Dvhat::None) {
                let key = if matches!(mode, Dvhat::Exact) {
                    "autodiff"
                } else {
                    key
                };
                t56[ti].insert(
                    key.into(),
                    Row56 {
                        iters: f.iters,
                        iters_paper_tol: f.iters_paper_tol,
                        mean_dvhat_norm: f.mean_dvhat_norm,
                        mean_l_vhat_prime: f.mean_l_vhat_prime,
                        residual,
                        stop: f.reason,
                    },
                );
            }
            if matches!(mode, Dvhat::Exact) {
                l_delta[ti] = f.l_delta.clone();
            }
        }
    }
    Tables36 {
        t34,
        t56,
        l_delta,
        t4_fits,
    }
}

/// The iteration ratios of Tables 3-6.
fn ratios(
    table3: &Table<Row34>,
    table4: &Table<Row34>,
    table5: &Table<Row56>,
    table6: &Table<Row56>,
) -> Table<Ratio> {
    let mut ratios = Table::new();
    for (name, t) in [("table3", table3), ("table4", table4)] {
        ratios.insert(
            format!("{name}_without_over_with_dvhat"),
            ratio(&t["gamma1"], &t["gamma1_dvhat"]),
        );
    }
    for (name, t) in [("table5", table5), ("table6", table6)] {
        let row = |k: &str| Row34 {
            residual: t[k].residual,
            iters: t[k].iters,
            iters_paper_tol: t[k].iters_paper_tol,
            stop: t[k].stop,
        };
        ratios.insert(
            format!("{name}_steepest_descent_over_autodiff"),
            ratio(&row("steepest_descent"), &row("autodiff")),
        );
    }
    ratios
}

/// Section 3.3: the rows and traces of the singularity cases.
fn singularity(
    runs: &Runs,
) -> Result<(
    serde_json::Map<String, serde_json::Value>,
    Vec<SingularityTrace>,
)> {
    let mut singularity = serde_json::Map::new();
    let mut sing_traces = Vec::new();
    for (i, case) in singularity_cases().iter().enumerate() {
        let f = runs.find(&|j| matches!(j, Job::Singularity(k) if *k == i));
        singularity.insert(case.key.into(), case.row(f)?);
        sing_traces.push(SingularityTrace {
            key: case.key.to_string(),
            dim: case.dim,
            controls: case.pairs.iter().map(|(c, _)| c.clone()).collect(),
            truth: case.truth.clone(),
            trace: f.trace.clone(),
        });
    }
    Ok((singularity, sing_traces))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn steepest_descent_smoke() {
        let tr = perturbed(PerturbKind::T1);
        let prob = gamma1_problem(&tr);
        let (m, mut stop) = gd_stop();
        stop.max_iters = 30;
        let measure = |th: &[f64]| perturbed_residual(th, 1);
        let f = prob.fit(
            &IDENTITY,
            &Dvhat::Broyden(Directions::SteepestDescent),
            &m,
            &stop,
            7,
            &Watch::measure(&measure),
        );
        assert!(f.is_ok(), "{f:?}");
    }

    #[test]
    fn trace_and_tolerance_step_follow_the_iterates() {
        // T2 with ∂v̂/∂θ, 40 steps: every 10th step and the last are traced, the first step's
        // residual is the start's, and the residual measure never reaches the tolerance.
        let tr = perturbed(PerturbKind::T2);
        let prob = gamma1_problem(&tr);
        let (m, mut stop) = gd_stop();
        stop.max_iters = 43;
        let measure = |th: &[f64]| perturbed_residual(th, 2);
        let watch = Watch {
            trace_every: 10,
            compare_exact: true,
            ..Watch::measure(&measure)
        };
        let f = prob
            .fit(&IDENTITY, &Dvhat::None, &m, &stop, 0, &watch)
            .unwrap();
        let steps: Vec<usize> = f.trace.iter().map(|t| t.step).collect();
        assert_eq!(steps, vec![0, 10, 20, 30, 40, 43]);
        assert_eq!(f.trace[0].residual, perturbed_residual(&IDENTITY, 2));
        assert_eq!(f.trace[5].theta, f.theta);
        assert_eq!(f.iters_paper_tol, None);
        // At Â = I the two gradients differ only by the c̃ terms: nearly parallel.
        assert!(f.trace[0].cos_to_exact.unwrap() > 0.99, "{:?}", f.trace[0]);
    }
}
