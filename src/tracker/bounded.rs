//! The bounded sparse tracker, solved to optimality:
//!
//! min_c (1/N)‖R(c; θ) − v‖² + λ‖c‖₁   subject to   lo ≤ c ≤ hi     (N = number of points).
//!
//! For rigs affine in c the objective is a quadratic in c: [`prepare`](BoundedTracker) forms
//! the dense Jacobian J and the n×n Gram matrix JᵀJ once per θ (the one affine fast path,
//! [`crate::rig::AffineModel`]), and each frame costs one Jᵀ(v − R(0)) product plus the exact
//! active-set solve ([`crate::optim::qp`]). `track_many`
//! forms those products for all its targets as one matrix product (J is read once per batch
//! instead of once per frame); [`batch`](PreparedTracker::batch) does the same for a chunk of a
//! sequence. Other rigs use projected Levenberg-Marquardt ([`crate::optim::lm`]) on the same
//! subproblem, through the rig's reduced frame models when it has them
//! ([`crate::rig::FixedRig::frame_model`]: no pass over the outputs inside the iterations). Both stop on the KKT residual
//! (`kkt_tol`, relative to the problem scale), reported in every [`TrackResult`].
//!
//! A temporal prior ([`TrackRequest::prior`]) adds W‖c − p‖²: one more quadratic term, 2W·I in
//! the QP's (or LM model's) curvature and −2W·p in its linear part; same solvers, same stopping
//! rule, and the adjoint uses the same Hessian.

use super::{
    check_target, stationarity_adjoint, stationarity_vjp, Adjoint, Differentiability,
    PreparedTracker, Reusable, TargetBatch, TrackRequest, TrackResult, Tracker,
};
use crate::error::Result;
use crate::linalg;
use crate::optim::lm::{projected_lm, CurvatureCarry, GaussNewtonProblem, LmOptions};
use crate::optim::qp::{self, QpOptions, VarState};
use crate::rig::units::Length;
use crate::rig::{AffineModel, FixedRig, FrameModel, ParamSubset, Rig, RigExt};
use faer::Mat;
use rayon::prelude::*;

/// Options of the bounded tracker.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BoundedOptions {
    /// L1 weight λ on the controls at length scale 1 (a rig in cm; default 1e-4, the paper's
    /// tracker's sparsity weight). It weighs the L1 norm against a mean squared error, so a rig
    /// of length scale s ([`crate::rig::units`]; 0.01 in metres) is tracked with λ·s².
    pub l1: f64,
    /// KKT tolerance relative to the problem scale (default 1e-10 affine, used ×10 for LM).
    pub kkt_tol: f64,
    /// Maximum LM steps for rigs not affine in c (default 100).
    pub max_iters: usize,
    /// Factor on every finite upper bound of the controls (default 1; calibration's Eq. 32
    /// tracks with 2 so that a stronger-than-template expression stays in its own controls).
    pub upper_scale: f64,
    /// Debiased L1 (a relaxed lasso): the L1 solve only chooses which controls are active;
    /// their values come from a second bounded solve without the L1 term on that support.
    pub debias: bool,
}

impl Default for BoundedOptions {
    fn default() -> Self {
        BoundedOptions {
            l1: 1e-4,
            kkt_tol: 1e-10,
            max_iters: 100,
            upper_scale: 1.0,
            debias: false,
        }
    }
}

/// The bounded sparse tracker. See the module docs.
#[derive(Clone, Debug, Default)]
pub struct BoundedTracker {
    /// Options.
    pub opts: BoundedOptions,
}

impl BoundedTracker {
    /// A bounded tracker with options.
    pub fn new(opts: BoundedOptions) -> Self {
        BoundedTracker { opts }
    }
}

struct Prepared<'a> {
    rig: &'a dyn Rig,
    theta: &'a [f64],
    opts: &'a BoundedOptions,
    /// The L1 weight on this rig: `opts.l1`·s² ([`crate::rig::units`]).
    l1: f64,
    /// For affine rigs: R(0; θ), the dense J and JᵀJ.
    affine: Option<AffineModel>,
    /// For other rigs: the rig at this θ with its precomputations ([`RigExt::fix_theta`]).
    fixed: Option<Box<dyn FixedRig + 'a>>,
}

impl Tracker for BoundedTracker {
    fn name(&self) -> String {
        "bounded".into()
    }
    fn differentiability(&self) -> Differentiability {
        Differentiability::Exact
    }
    fn supports_prior(&self) -> bool {
        true
    }
    fn prepare<'a>(
        &'a self,
        rig: &'a dyn Rig,
        theta: &'a [f64],
    ) -> Result<Box<dyn PreparedTracker + 'a>> {
        let affine = rig.is_affine_in_c().then(|| AffineModel::dense(rig, theta));
        let fixed = match affine {
            Some(_) => None,
            None => rig.fix_theta(theta),
        };
        if let Some(f) = &fixed {
            f.prepare_frame_models();
        }
        Ok(Box::new(Prepared {
            rig,
            theta,
            opts: &self.opts,
            l1: self.l1_on(rig),
            affine,
            fixed,
        }))
    }
    /// For affine rigs: only the columns of J of the controls whose parameter blocks meet
    /// `changed` (and their rows and columns of JᵀJ) are recomputed — when those are at most
    /// half of the controls; otherwise, and for other rigs, a fresh [`prepare`](Self::prepare).
    fn prepare_reusing<'a>(
        &'a self,
        rig: &'a dyn Rig,
        theta: &'a [f64],
        reuse: Option<Reusable>,
        changed: &ParamSubset,
    ) -> Result<Box<dyn PreparedTracker + 'a>> {
        let n = rig.n_controls();
        let old = reuse
            .and_then(|r| r.0.downcast::<AffineModel>().ok())
            .filter(|a| rig.is_affine_in_c() && a.has_dense_jacobian(rig.n_outputs(), n));
        let Some(mut a) = old else {
            return self.prepare(rig, theta);
        };
        let cols: Vec<usize> = (0..n)
            .filter(|&j| !rig.control_param_blocks(j).intersect(changed).is_empty())
            .collect();
        if 2 * cols.len() > n {
            return self.prepare(rig, theta);
        }
        a.update_columns(rig, theta, &cols);
        Ok(Box::new(Prepared {
            rig,
            theta,
            opts: &self.opts,
            l1: self.l1_on(rig),
            affine: Some(*a),
            fixed: None,
        }))
    }
}

impl BoundedTracker {
    /// The L1 weight on `rig`: `l1`·s², s its length scale ([`crate::rig::units`]).
    fn l1_on(&self, rig: &dyn Rig) -> f64 {
        Length {
            scale: rig.length_scale(),
        }
        .apply(self.opts.l1, 2)
    }
}

impl Prepared<'_> {
    fn box_bounds(&self, free: Option<&[bool]>) -> (Vec<f64>, Vec<f64>) {
        let b = self.rig.bounds();
        let mut l: Vec<f64> = b.iter().map(|x| x.0).collect();
        let mut u: Vec<f64> = b
            .iter()
            .map(|x| {
                if x.1.is_finite() && x.1 > 0.0 {
                    x.1 * self.opts.upper_scale
                } else {
                    x.1
                }
            })
            .collect();
        if let Some(f) = free {
            for i in 0..l.len() {
                if !f[i] {
                    l[i] = 0.0;
                    u[i] = 0.0;
                }
            }
        }
        (l, u)
    }
}

struct Lsq<'a> {
    rig: &'a dyn Rig,
    theta: &'a [f64],
    target: &'a [f64],
    inv_n: f64,
    prior: Option<super::Prior<'a>>,
    /// The rig at this θ, when it offers one: JᵀJ and Jᵀr without a dense M×n Jacobian.
    fixed: Option<&'a dyn FixedRig>,
    /// The target's data term reduced to the controls, when the fixed rig has one: then no
    /// LM step reads the M outputs (nor a Newton step when the frame model has the residual
    /// curvature, [`FrameModel::residual_hessian`]).
    frame: Option<&'a dyn FrameModel>,
}

impl Lsq<'_> {
    /// The prior's value, gradient and curvature added to the data term's (f returned).
    fn add_prior(&self, x: &[f64], f: f64, g: &mut [f64], h: Option<&mut Mat<f64>>) -> f64 {
        let Some(p) = &self.prior else {
            return f;
        };
        for i in 0..x.len() {
            g[i] += 2.0 * p.weight * (x[i] - p.controls[i]);
        }
        if let Some(h) = h {
            for i in 0..x.len() {
                h[(i, i)] += 2.0 * p.weight;
            }
        }
        f + p.value(x)
    }
    /// ‖R(c) − v‖².
    fn data(&self, c: &[f64]) -> f64 {
        if let Some(fm) = self.frame {
            return fm.value(c);
        }
        let v = match self.fixed {
            Some(f) => f.eval(c),
            None => self.rig.eval(c, self.theta),
        };
        linalg::norm2(&linalg::sub(&v, self.target))
    }
}

/// JᵀJ at c: from the rig at fixed θ when there is one, else the dense Jacobian.
fn gauss_newton(rig: &dyn Rig, c: &[f64], theta: &[f64], fixed: Option<&dyn FixedRig>) -> Mat<f64> {
    match fixed {
        Some(f) => f.gauss_newton(c),
        None => linalg::gram(&rig.jacobian_c(c, theta)),
    }
}

/// Σ r_m ∇²_c R_m at c: from the rig at fixed θ when it has a faster one, else the rig's.
fn residual_hessian(
    rig: &dyn Rig,
    c: &[f64],
    theta: &[f64],
    fixed: Option<&dyn FixedRig>,
    r: &[f64],
) -> Mat<f64> {
    fixed
        .and_then(|f| f.residual_hessian_c(c, r))
        .unwrap_or_else(|| rig.residual_hessian_c(c, theta, r))
}

impl GaussNewtonProblem for Lsq<'_> {
    fn model(&mut self, x: &[f64]) -> Result<(f64, Vec<f64>, Mat<f64>)> {
        let (rr, jr, mut h) = match (self.frame, self.fixed) {
            (Some(fm), _) => fm.model(x),
            (None, Some(f)) => {
                let (r, jr, h) = f.residual_model(x, self.target);
                (linalg::norm2(&r), jr, h)
            }
            (None, None) => {
                let r = linalg::sub(&self.rig.eval(x, self.theta), self.target);
                let jr = self.rig.vjp_c(x, self.theta, &r);
                (
                    linalg::norm2(&r),
                    jr,
                    gauss_newton(self.rig, x, self.theta, None),
                )
            }
        };
        let g: Vec<f64> = jr.iter().map(|v| 2.0 * self.inv_n * v).collect();
        let s = 2.0 * self.inv_n;
        for j in 0..h.ncols() {
            for i in 0..h.nrows() {
                h[(i, j)] *= s;
            }
        }
        let mut g = g;
        let f = self.add_prior(x, self.inv_n * rr, &mut g, Some(&mut h));
        Ok((f, g, h))
    }
    fn value_grad(&mut self, x: &[f64]) -> Result<(f64, Vec<f64>)> {
        let Some(fm) = self.frame else {
            let (f, g, _) = self.model(x)?;
            return Ok((f, g));
        };
        let (rr, jr) = fm.value_grad(x);
        let mut g: Vec<f64> = jr.iter().map(|v| 2.0 * self.inv_n * v).collect();
        let f = self.add_prior(x, self.inv_n * rr, &mut g, None);
        Ok((f, g))
    }
    fn costly_curvature(&self) -> bool {
        self.frame.is_some_and(|fm| fm.costly_curvature())
    }
    fn value(&mut self, x: &[f64]) -> Result<f64> {
        Ok(self.inv_n * self.data(x) + self.prior.map_or(0.0, |p| p.value(x)))
    }
    fn value_roundoff(&self) -> f64 {
        self.frame
            .map_or(0.0, |fm| self.inv_n * fm.value_roundoff())
    }
    fn residual_curvature(&mut self, x: &[f64]) -> Result<Option<Mat<f64>>> {
        let reduced = self.frame.and_then(|fm| fm.residual_hessian(x));
        let mut rh = match reduced {
            Some(rh) => rh,
            // Zero or unknown: the Newton step would be the Gauss-Newton step.
            None if !matches!(self.rig.curvature(), crate::rig::Curvature::Exact(_)) => {
                return Ok(None)
            }
            None => {
                let v = match self.fixed {
                    Some(f) => f.eval(x),
                    None => self.rig.eval(x, self.theta),
                };
                let r = linalg::sub(&v, self.target);
                residual_hessian(self.rig, x, self.theta, self.fixed, &r)
            }
        };
        let s = 2.0 * self.inv_n;
        for j in 0..rh.ncols() {
            for i in 0..rh.nrows() {
                rh[(i, j)] *= s;
            }
        }
        Ok(Some(rh))
    }
}

impl PreparedTracker for Prepared<'_> {
    fn track(&self, req: &TrackRequest) -> Result<TrackResult> {
        check_target(self.rig, req.target)?;
        with_carry(req, |r, c| self.solve(r, None, None, c))
    }

    /// Jᵀ(v − R(0)) for all targets in one product (affine rigs), or all reduced frame models
    /// at once (rigs that have them).
    fn batch<'b>(&'b self, targets: &[&'b [f64]]) -> Option<Box<dyn TargetBatch + 'b>> {
        let usable: Vec<bool> = targets
            .iter()
            .map(|t| check_target(self.rig, t).is_ok())
            .collect();
        let ok: Vec<&[f64]> = targets
            .iter()
            .zip(&usable)
            .filter(|(_, &u)| u)
            .map(|(t, _)| *t)
            .collect();
        let mut fresh = self.per_target(&ok)?.into_iter();
        let pre = usable
            .iter()
            .map(|&u| match u {
                true => fresh.next().unwrap_or(Pre::None),
                false => Pre::None,
            })
            .collect();
        Some(Box::new(Batch {
            prep: self,
            targets: targets.to_vec(),
            pre,
            carry: Default::default(),
        }))
    }

    fn into_reusable(self: Box<Self>) -> Option<Reusable> {
        self.affine.map(|a| Reusable(Box::new(a)))
    }

    fn track_many(&self, reqs: &[TrackRequest]) -> Result<Vec<TrackResult>> {
        for r in reqs {
            check_target(self.rig, r.target)?;
        }
        let targets: Vec<&[f64]> = reqs.iter().map(|r| r.target).collect();
        match self.per_target(&targets) {
            Some(pre) => reqs
                .par_iter()
                .zip(&pre)
                .map(|(r, p)| with_carry(r, |r, c| self.solve_pre(r, p, c)))
                .collect(),
            None => reqs
                .par_iter()
                .map(|r| with_carry(r, |r, c| self.solve(r, None, None, c)))
                .collect(),
        }
    }

    fn rig(&self) -> &dyn Rig {
        self.rig
    }
    fn theta(&self) -> &[f64] {
        self.theta
    }

    fn tracker_vjp(
        &self,
        req: &TrackRequest,
        result: &TrackResult,
        w: &[f64],
        subset: Option<&ParamSubset>,
    ) -> Option<Result<Vec<f64>>> {
        let (c, r, hess) = self.adjoint_system(req, result);
        Some(Ok(stationarity_vjp(
            self.rig,
            self.theta,
            c,
            r,
            &hess,
            &result.moving(),
            w,
            subset,
            self.fixed.as_deref(),
        )))
    }

    fn tracker_adjoint(
        &self,
        req: &TrackRequest,
        result: &TrackResult,
        w: &[f64],
    ) -> Option<Result<Adjoint>> {
        let (c, r, hess) = self.adjoint_system(req, result);
        Some(Ok(stationarity_adjoint(
            self.rig,
            self.theta,
            c,
            r,
            &hess,
            &result.moving(),
            w,
            self.fixed.as_deref(),
        )))
    }
}

/// `f` with the request's own [`TrackRequest::carry`], else a fresh one (a lone solve). A
/// request with its own carry and no warm start starts where the carry's last solve ended.
fn with_carry<T>(req: &TrackRequest, f: impl FnOnce(&TrackRequest, &mut CurvatureCarry) -> T) -> T {
    let Some(m) = req.carry else {
        return f(req, &mut CurvatureCarry::default());
    };
    let mut carry = m.lock().unwrap_or_else(|e| e.into_inner());
    let start = match req.warm {
        Some(_) => None,
        None => carry.solution().map(<[f64]>::to_vec),
    };
    let req = TrackRequest {
        warm: req.warm.or(start.as_deref()),
        ..*req
    };
    f(&req, &mut carry)
}

/// What a [`Batch`] formed for one target.
enum Pre<'a> {
    /// Jᵀ(v − R(0)) (affine rigs).
    Linear(Vec<f64>),
    /// The reduced data term.
    Frame(Box<dyn FrameModel + 'a>),
    /// Nothing (the target is tracked, and fails, as a plain request).
    None,
}

/// The bounded tracker's [`TargetBatch`].
struct Batch<'a> {
    prep: &'a Prepared<'a>,
    targets: Vec<&'a [f64]>,
    pre: Vec<Pre<'a>>,
    /// The LM's Newton matrix from one target to the next: the batch's targets are one
    /// chunk of a take, tracked in order ([`projected_lm`]).
    carry: std::sync::Mutex<CurvatureCarry>,
}

impl TargetBatch for Batch<'_> {
    fn track(
        &self,
        i: usize,
        warm: Option<&[f64]>,
        prior: Option<super::Prior>,
    ) -> Result<TrackResult> {
        let req = TrackRequest {
            target: self.targets[i],
            warm,
            free: None,
            prior,
            carry: None,
        };
        let mut carry = self.carry.lock().unwrap_or_else(|e| e.into_inner());
        match &self.pre[i] {
            Pre::None => {
                check_target(self.prep.rig, req.target)?;
                self.prep.solve(&req, None, None, &mut carry)
            }
            p => self.prep.solve_pre(&req, p, &mut carry),
        }
    }
}

impl<'a> Prepared<'a> {
    /// What depends on the (checked) targets alone, formed for all of them in one pass:
    /// Jᵀ(v − R(0)) for affine rigs, the reduced frame models for rigs that have them (None
    /// otherwise).
    fn per_target(&'a self, targets: &[&[f64]]) -> Option<Vec<Pre<'a>>> {
        match (&self.affine, &self.fixed) {
            (Some(a), _) => Some(
                a.linear_terms(self.rig, self.theta, targets)
                    .into_iter()
                    .map(Pre::Linear)
                    .collect(),
            ),
            (None, Some(f)) => Some(
                f.frame_models(targets)?
                    .into_iter()
                    .map(Pre::Frame)
                    .collect(),
            ),
            (None, None) => None,
        }
    }
    /// [`solve`](Self::solve) with a target's [`Pre`].
    fn solve_pre(
        &self,
        req: &TrackRequest,
        pre: &Pre,
        carry: &mut CurvatureCarry,
    ) -> Result<TrackResult> {
        match pre {
            Pre::Linear(h) => self.solve(req, Some(h.clone()), None, carry),
            Pre::Frame(f) => self.solve(req, None, Some(f.as_ref()), carry),
            Pre::None => self.solve(req, None, None, carry),
        }
    }
}

impl Prepared<'_> {
    /// Solves one checked request; `h` = Jᵀ(v − R(0)) for affine rigs (formed here when
    /// None), `frame` the target's reduced data term for other rigs (formed here when None and
    /// the rig has one).
    fn solve(
        &self,
        req: &TrackRequest,
        h: Option<Vec<f64>>,
        frame: Option<&dyn FrameModel>,
        carry: &mut CurvatureCarry,
    ) -> Result<TrackResult> {
        super::check_prior(self.rig, req.prior.as_ref())?;
        let h = match (&self.affine, h) {
            (Some(a), None) => Some(
                a.linear_terms(self.rig, self.theta, &[req.target])
                    .remove(0),
            ),
            (_, h) => h,
        };
        if !self.opts.debias || self.l1 == 0.0 {
            return self.solve_with(req, h, frame, self.l1, carry);
        }
        let sparse = self.solve_with(req, h.clone(), frame, self.l1, carry)?;
        let support: Vec<bool> = sparse.controls.iter().map(|&x| x != 0.0).collect();
        let on_support = TrackRequest {
            warm: Some(&sparse.controls),
            free: Some(&support),
            ..*req
        };
        let mut d = self.solve_with(&on_support, h, frame, 0.0, carry)?;
        for (s, &on) in d.state.iter_mut().zip(&support) {
            if !on {
                *s = VarState::Zero;
            }
        }
        d.objective += self.l1 * d.controls.iter().map(|v| v.abs()).sum::<f64>();
        d.iterations += sparse.iterations;
        d.converged &= sparse.converged;
        Ok(d)
    }

    /// [`solve`](Self::solve) with the L1 weight `lambda`; `h` is formed (affine rigs).
    fn solve_with(
        &self,
        req: &TrackRequest,
        h: Option<Vec<f64>>,
        frame: Option<&dyn FrameModel>,
        lambda: f64,
        carry: &mut CurvatureCarry,
    ) -> Result<TrackResult> {
        let n = self.rig.n_controls();
        let inv_n = 1.0 / self.rig.n_points() as f64;
        let (l, u) = self.box_bounds(req.free);
        let zero = vec![0.0; n];
        let x0 = req.warm.unwrap_or(&zero);
        let state_of = |x: &[f64]| -> Vec<VarState> {
            (0..n)
                .map(|i| {
                    if x[i] == l[i] {
                        VarState::Lower
                    } else if x[i] == u[i] {
                        VarState::Upper
                    } else if x[i] == 0.0 && lambda > 0.0 {
                        VarState::Zero
                    } else {
                        VarState::Free
                    }
                })
                .collect()
        };
        match (&self.affine, h) {
            (Some(a), Some(h)) => {
                let gram = &a.gram;
                let s = 2.0 * inv_n;
                let w = req.prior.map_or(0.0, |p| p.weight);
                let q_mat = Mat::from_fn(n, n, |i, j| {
                    s * gram[(i, j)] + if i == j { 2.0 * w } else { 0.0 }
                });
                let q: Vec<f64> = (0..n)
                    .map(|i| -s * h[i] - req.prior.map_or(0.0, |p| 2.0 * w * p.controls[i]))
                    .collect();
                let r = qp::solve(
                    &q_mat,
                    &q,
                    lambda,
                    &l,
                    &u,
                    x0,
                    &QpOptions {
                        kkt_tol: self.opts.kkt_tol,
                        ..Default::default()
                    },
                );
                // Data term from the quadratic form: (xᵀGx − 2hᵀx + ‖v − R(0)‖²)/N.
                let data = (a.frame(req.target, h).value(&r.x) * inv_n).max(0.0);
                let l1: f64 = r.x.iter().map(|v| v.abs()).sum();
                let pr = req.prior.map_or(0.0, |p| p.value(&r.x));
                Ok(TrackResult {
                    state: state_of(&r.x),
                    controls: r.x,
                    converged: r.converged,
                    iterations: r.iterations,
                    objective: data + lambda * l1 + pr,
                    residual: data,
                    kkt: r.kkt,
                })
            }
            _ => {
                let own = match frame {
                    Some(_) => None,
                    None => self.fixed.as_ref().and_then(|f| f.frame_model(req.target)),
                };
                let mut p = Lsq {
                    rig: self.rig,
                    theta: self.theta,
                    target: req.target,
                    inv_n,
                    prior: req.prior,
                    fixed: self.fixed.as_deref(),
                    frame: frame.or(own.as_deref()),
                };
                let o = LmOptions {
                    kkt_tol: self.opts.kkt_tol * 10.0,
                    max_iters: self.opts.max_iters,
                    ..Default::default()
                };
                let r = projected_lm(&mut p, x0, lambda, &l, &u, &o, carry)?;
                let data = r.objective
                    - lambda * r.x.iter().map(|v| v.abs()).sum::<f64>()
                    - req.prior.map_or(0.0, |p| p.value(&r.x));
                Ok(TrackResult {
                    state: state_of(&r.x),
                    controls: r.x,
                    converged: r.converged,
                    iterations: r.iterations,
                    objective: r.objective,
                    residual: data.max(0.0),
                    kkt: r.kkt,
                })
            }
        }
    }

    /// The controls, residual and Hessian of the exact adjoint ([`stationarity_vjp`]).
    fn adjoint_system<'r>(
        &self,
        req: &TrackRequest,
        result: &'r TrackResult,
    ) -> (&'r [f64], Vec<f64>, Mat<f64>) {
        let c = &result.controls;
        let fixed = self.fixed.as_deref();
        let v = match fixed {
            Some(f) => f.eval(c),
            None => self.rig.eval(c, self.theta),
        };
        let r = linalg::sub(&v, req.target);
        let mut hess = match &self.affine {
            Some(a) => a.gram.clone(),
            None => {
                let mut h = gauss_newton(self.rig, c, self.theta, fixed);
                h += &residual_hessian(self.rig, c, self.theta, fixed, &r);
                h
            }
        };
        // The prior's curvature 2W·I, times N/2 like the data term's JᵀJ (p does not
        // depend on θ, so the mixed term is unchanged).
        if let Some(p) = &req.prior {
            let nw = p.weight * self.rig.n_points() as f64;
            for i in 0..hess.nrows() {
                hess[(i, i)] += nw;
            }
        }
        // Guard the same way the QP does, so a singular JᵀJ has a defined answer.
        let dmax = (0..hess.nrows())
            .map(|i| hess[(i, i)])
            .fold(0.0f64, f64::max);
        for i in 0..hess.nrows() {
            hess[(i, i)] += 1e-13 * dmax;
        }
        (c, r, hess)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rig::demo::demo_rig;

    /// Debiasing keeps the L1's support and removes its shrinkage: on a noise-free sparse
    /// target of the demo rig, the plain L1 answer is biased low, the debiased one exact.
    #[test]
    fn debiasing_removes_the_l1_shrinkage_and_keeps_the_support() {
        let rig = demo_rig();
        let n = rig.n_controls();
        let theta = rig.params().to_vec();
        let c: Vec<f64> = (0..n).map(|j| if j % 7 == 3 { 0.6 } else { 0.0 }).collect();
        let target = rig.eval(&c, &theta);
        let track = |debias: bool| {
            let t = BoundedTracker::new(BoundedOptions {
                l1: 1e-5,
                debias,
                ..Default::default()
            });
            let r = t
                .prepare(&rig, &theta)
                .unwrap()
                .track(&TrackRequest::new(&target))
                .unwrap();
            r
        };
        let (plain, debiased) = (track(false), track(true));
        let err = |r: &TrackResult| {
            r.controls
                .iter()
                .zip(&c)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max)
        };
        assert!(
            err(&plain) > 1e-3,
            "the L1 must shrink here: {}",
            err(&plain)
        );
        assert!(err(&debiased) < 1e-6, "debiased error {}", err(&debiased));
        for (j, (p, d)) in plain.controls.iter().zip(&debiased.controls).enumerate() {
            assert_eq!(*p == 0.0, *d == 0.0, "control {j}: support changed");
            if *d == 0.0 {
                assert_eq!(debiased.state[j], VarState::Zero);
            }
        }
    }

    /// Reusing a preparation after changing one control's columns tracks like a fresh one.
    #[test]
    fn prepare_reusing_matches_a_fresh_preparation() {
        let rig = demo_rig();
        let n = rig.n_controls();
        let theta0 = rig.params().to_vec();
        let targets: Vec<Vec<f64>> = (0..4)
            .map(|k| {
                let c: Vec<f64> = (0..n)
                    .map(|j| if (j + k) % 5 == 0 { 0.6 } else { 0.0 })
                    .collect();
                rig.eval(&c, &theta0)
            })
            .collect();
        let reqs: Vec<TrackRequest> = targets.iter().map(|t| TrackRequest::new(t)).collect();
        let tracker = BoundedTracker::default();
        let j = 5;
        let changed = rig.control_param_blocks(j);
        let mut theta1 = theta0.clone();
        let idx: Vec<usize> = changed.blocks().iter().flat_map(|b| b.clone()).collect();
        for (t, &i) in idx.iter().enumerate() {
            theta1[i] *= 1.0 + 0.3 * ((t as f64) * 0.7).sin();
        }
        let reuse = tracker.prepare(&rig, &theta0).unwrap().into_reusable();
        assert!(reuse.is_some());
        let reused = tracker
            .prepare_reusing(&rig, &theta1, reuse, &changed)
            .unwrap();
        let fresh = tracker.prepare(&rig, &theta1).unwrap();
        let a = reused.track_many(&reqs).unwrap();
        let b = fresh.track_many(&reqs).unwrap();
        for (x, y) in a.iter().zip(&b) {
            for (u, v) in x.controls.iter().zip(&y.controls) {
                assert!((u - v).abs() < 1e-9, "{u} vs {v}");
            }
        }
        // The change of θ mattered (the test would pass trivially otherwise).
        let old = tracker
            .prepare(&rig, &theta0)
            .unwrap()
            .track_many(&reqs)
            .unwrap();
        let diff: f64 = old
            .iter()
            .zip(&b)
            .flat_map(|(x, y)| {
                x.controls
                    .iter()
                    .zip(&y.controls)
                    .map(|(u, v)| (u - v).abs())
            })
            .fold(0.0, f64::max);
        assert!(diff > 1e-4, "θ change had no effect ({diff})");
    }
}
