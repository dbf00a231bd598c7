//! Trackers: geometry v → controls c = T(v; θ_T), behind the one [`Tracker`] trait.
//!
//! A tracker is *prepared* for one rig and one θ ([`Tracker::prepare`]), which lets it factor
//! what does not change between frames (the Gram matrix of a blendshape rig); the prepared
//! tracker then tracks any number of targets. Built-in trackers:
//! - [`linear_solve::LinearSolveTracker`]: the linear solves of Section 3.1;
//! - [`bounded::BoundedTracker`]: min mean‖R(c;θ) − v‖² + λ‖c‖₁, lo ≤ c ≤ hi, solved to a stated
//!   KKT tolerance (exact active set for rigs affine in c, projected Levenberg-Marquardt
//!   otherwise);
//! - [`lbfgs::LbfgsTracker`]: the paper's open-source tracker (Section 5.5);
//! - [`perturbed::PerturbedTracker`]: T1 (Eq. 23) and T2 (Eq. 28) around any other tracker.
//!
//! The decimated tracker T_D of Section 5.2 is a request option ([`TrackRequest::free`]: the
//! controls outside D do not exist for the solve); the filtered tracker T_H = H·T is applied by
//! the caller to the output ([`filter`]).

pub mod bounded;
pub mod external;
pub mod lbfgs;
pub mod linear_solve;
pub mod perturbed;
pub mod spec;

pub use spec::tracker_from_spec;

use crate::error::Result;
use crate::linalg;
use crate::optim::lm::CurvatureCarry;
use crate::optim::qp::VarState;
use crate::rig::{FixedRig, ParamSubset, Rig, RigExt};
use faer::Mat;
use rayon::prelude::*;

/// What a tracker must solve for one target.
#[derive(Clone, Copy, Debug)]
pub struct TrackRequest<'a> {
    /// The target geometry (length M).
    pub target: &'a [f64],
    /// A warm start (e.g. the previous frame's controls).
    pub warm: Option<&'a [f64]>,
    /// Decimation (T_D): when given, only controls with `free[i] == true` may be nonzero.
    pub free: Option<&'a [bool]>,
    /// A temporal prior: adds `weight`·‖c − controls‖² to the tracker's objective (e.g. the
    /// previous frame's controls, `facecal track --smooth`). Trackers that cannot honour it
    /// return an error ([`Tracker::supports_prior`]).
    pub prior: Option<Prior<'a>>,
    /// Solver state carried from one solve of this target to the next, when the same target
    /// is tracked again after a small change of θ (a capture at every fine-tuning step): the
    /// bounded tracker's quasi-Newton matrix ([`CurvatureCarry`]) and, for a problem whose
    /// curvature is costly (the skinned joint rig), the last solution, where a request
    /// without a warm start then starts. Trackers that keep no such state ignore it.
    pub carry: Option<&'a std::sync::Mutex<CurvatureCarry>>,
}

/// A quadratic pull of the controls towards `controls`: `weight`·‖c − controls‖².
#[derive(Clone, Copy, Debug)]
pub struct Prior<'a> {
    /// The controls pulled towards (length n).
    pub controls: &'a [f64],
    /// The weight W ≥ 0, in the units of the tracker objective (mean squared per-point error).
    pub weight: f64,
}

impl Prior<'_> {
    /// W‖c − p‖².
    pub fn value(&self, c: &[f64]) -> f64 {
        self.weight
            * c.iter()
                .zip(self.controls)
                .map(|(a, b)| (a - b) * (a - b))
                .sum::<f64>()
    }
}

impl<'a> TrackRequest<'a> {
    /// A cold request for `target`.
    pub fn new(target: &'a [f64]) -> Self {
        TrackRequest {
            target,
            warm: None,
            free: None,
            prior: None,
            carry: None,
        }
    }
}

/// Tracker output and diagnostics.
#[derive(Clone, Debug, serde::Serialize)]
pub struct TrackResult {
    /// The controls.
    pub controls: Vec<f64>,
    /// True when the tracker's own stopping rule reports convergence.
    pub converged: bool,
    /// Iterations the solve took.
    pub iterations: usize,
    /// The tracker's objective at the answer.
    pub objective: f64,
    /// Mean squared per-point geometry error mean‖R(c;θ) − v‖².
    pub residual: f64,
    /// KKT residual (optimality measure; NaN when the tracker does not define one).
    pub kkt: f64,
    /// Per control: free, at a bound, or held at zero. Empty when unknown (black boxes).
    pub state: Vec<VarState>,
}

impl TrackResult {
    /// Why this answer cannot be used for a rig of `n` controls (wrong length, non-finite
    /// controls), or None: the one check of `track` and `finetune` before they retry.
    pub fn unusable(&self, n: usize) -> Option<String> {
        if self.controls.len() != n {
            Some(format!("{} controls instead of {n}", self.controls.len()))
        } else if self.controls.iter().any(|x| !x.is_finite()) {
            Some("non-finite controls".into())
        } else {
            None
        }
    }
    /// Indices of the controls that sit at a bound or at zero (they do not move under small
    /// changes of θ, so implicit differentiation leaves them out).
    pub fn active_bounds(&self) -> Vec<usize> {
        self.state
            .iter()
            .enumerate()
            .filter(|(_, s)| **s != VarState::Free)
            .map(|(i, _)| i)
            .collect()
    }
    /// Controls that move with θ: the free ones (all, when the state is unknown).
    pub fn moving(&self) -> Vec<bool> {
        if self.state.is_empty() {
            return vec![true; self.controls.len()];
        }
        self.state.iter().map(|s| *s == VarState::Free).collect()
    }
}

/// How much of its own derivative a tracker knows.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Differentiability {
    /// The exact derivative of the output with respect to θ is available
    /// ([`PreparedTracker::dvhat_vjp`] returns Some).
    Exact,
    /// A white box without an exact derivative (e.g. a truncated iterative solve).
    Inexact,
    /// A black box: only its outputs can be observed.
    BlackBox,
}

/// A tracker factory: prepares itself for a rig and a θ.
pub trait Tracker: Send + Sync {
    /// A short name for reports.
    fn name(&self) -> String;
    /// What derivative information the tracker offers.
    fn differentiability(&self) -> Differentiability;
    /// True when the tracker honours [`TrackRequest::prior`] (default false).
    fn supports_prior(&self) -> bool {
        false
    }
    /// Prepares tracking with `rig` under parameters `theta` (factorisations happen here).
    fn prepare<'a>(
        &'a self,
        rig: &'a dyn Rig,
        theta: &'a [f64],
    ) -> Result<Box<dyn PreparedTracker + 'a>>;
    /// [`prepare`](Tracker::prepare), reusing the work of an earlier prepared tracker of the
    /// same rig ([`PreparedTracker::into_reusable`]) whose θ differs from `theta` only in
    /// `changed`: fine-tuning changes a few controls' columns per step (stage 4: one), so
    /// only their part of the factorisation needs redoing. Default: prepares afresh.
    fn prepare_reusing<'a>(
        &'a self,
        rig: &'a dyn Rig,
        theta: &'a [f64],
        reuse: Option<Reusable>,
        changed: &ParamSubset,
    ) -> Result<Box<dyn PreparedTracker + 'a>> {
        let _ = (reuse, changed);
        self.prepare(rig, theta)
    }
}

/// What a prepared tracker hands back for [`Tracker::prepare_reusing`]: owned data only (no
/// borrow of θ), opaque to the caller.
pub struct Reusable(pub Box<dyn std::any::Any + Send + Sync>);

/// A tracker bound to one rig and one θ.
pub trait PreparedTracker: Send + Sync {
    /// The rig the tracker inverts.
    fn rig(&self) -> &dyn Rig;
    /// The parameters θ_T it was prepared with.
    fn theta(&self) -> &[f64];
    /// Tracks one target.
    fn track(&self, req: &TrackRequest) -> Result<TrackResult>;
    /// The work worth keeping for [`Tracker::prepare_reusing`] (default: none).
    fn into_reusable(self: Box<Self>) -> Option<Reusable> {
        None
    }
    /// Why the tracker stopped serving requests for good (a black box given up after timeouts
    /// in a row), or None (default): callers stop instead of failing every later frame.
    fn given_up(&self) -> Option<String> {
        None
    }
    /// Tracks many independent targets (in parallel, results in order; identical for any
    /// thread count). Black boxes override this to send one batch.
    fn track_many(&self, reqs: &[TrackRequest]) -> Result<Vec<TrackResult>> {
        reqs.par_iter().map(|r| self.track(r)).collect()
    }
    /// Reads `targets` together for tracking them one by one later ([`TargetBatch`]), when
    /// the tracker has per-target work worth sharing (default None: track each request).
    /// Targets it cannot use (wrong length, not finite) are tracked, and fail, as in
    /// [`track`](Self::track).
    fn batch<'b>(&'b self, targets: &[&'b [f64]]) -> Option<Box<dyn TargetBatch + 'b>> {
        let _ = targets;
        None
    }
    /// (∂T/∂θ)ᵀw exactly, when the tracker is differentiable; `None` otherwise. Restricted to
    /// `subset` (packed) when given.
    fn tracker_vjp(
        &self,
        req: &TrackRequest,
        result: &TrackResult,
        w: &[f64],
        subset: Option<&ParamSubset>,
    ) -> Option<Result<Vec<f64>>> {
        let _ = (req, result, w, subset);
        None
    }
    /// The pieces of the exact adjoint for `w` ([`Adjoint`]), when the tracker's derivative is a
    /// stationarity adjoint (default None): a caller summing many adjoints forms their
    /// θ-products in one pass ([`RigExt::vjp_theta_pair_sum`]). Then
    /// [`tracker_vjp`](Self::tracker_vjp) equals −vjp_theta_pair(c, θ, Jy, y, r).
    fn tracker_adjoint(
        &self,
        req: &TrackRequest,
        result: &TrackResult,
        w: &[f64],
    ) -> Option<Result<Adjoint>> {
        let _ = (req, result, w);
        None
    }
    /// (∂v̂/∂θ)ᵀλ for v̂ = R(T(v; θ); θ) (Eq. 5): (∂R/∂θ)ᵀλ + (∂T/∂θ)ᵀ(∂R/∂c)ᵀλ, exactly, when
    /// the tracker is differentiable; `None` otherwise.
    fn dvhat_vjp(
        &self,
        req: &TrackRequest,
        result: &TrackResult,
        lambda: &[f64],
        subset: Option<&ParamSubset>,
    ) -> Option<Result<Vec<f64>>> {
        let (rig, theta, c) = (self.rig(), self.theta(), &result.controls);
        let jt_lambda = rig.vjp_c(c, theta, lambda);
        let t = self.tracker_vjp(req, result, &jt_lambda, subset)?;
        Some(t.map(|t| {
            let mut out = rig.vjp_theta(c, theta, lambda, subset);
            linalg::axpy(1.0, &t, &mut out);
            out
        }))
    }
}

/// Targets a prepared tracker has read together ([`PreparedTracker::batch`]): what depends on
/// the target alone — Jᵀ(v − R(0)) of an affine rig, a rig's reduced frame model
/// ([`crate::rig::FrameModel`]) — is formed for all of them in one pass over the rig's large
/// arrays instead of one pass per target. A sequence still tracks its frames in order, each
/// warm-started from the previous answer. Results depend on the batch's targets, not on the
/// thread count.
pub trait TargetBatch: Sync {
    /// Tracks target `i` of the batch with the rest of a request (warm start, prior).
    fn track(&self, i: usize, warm: Option<&[f64]>, prior: Option<Prior>) -> Result<TrackResult>;
}

/// The filtered tracker output T_H = H·T (Section 5.2): zero every control outside `keep`.
pub fn filter(controls: &[f64], keep: &[bool]) -> Vec<f64> {
    controls
        .iter()
        .zip(keep)
        .map(|(c, k)| if *k { *c } else { 0.0 })
        .collect()
}

/// Mean squared per-point error of `rig` at c against `target`, and the residual R − v.
pub fn residual(rig: &dyn Rig, c: &[f64], theta: &[f64], target: &[f64]) -> (f64, Vec<f64>) {
    let r = linalg::sub(&rig.eval(c, theta), target);
    (linalg::norm2(&r) / rig.n_points() as f64, r)
}

/// Checks a target's length against the rig.
pub fn check_target(rig: &dyn Rig, target: &[f64]) -> Result<()> {
    if target.len() != rig.n_outputs() {
        return Err(crate::Error::shape(
            "target geometry",
            format!("{} values ({} points)", rig.n_outputs(), rig.n_points()),
            target.len(),
        ));
    }
    if let Some(i) = target.iter().position(|v| !v.is_finite()) {
        return Err(crate::Error::invalid(format!(
            "target geometry value {i} (point {}) is not finite",
            i / 3
        )));
    }
    Ok(())
}

/// Checks a request's prior against the rig (length, finite values, weight ≥ 0).
pub fn check_prior(rig: &dyn Rig, prior: Option<&Prior>) -> Result<()> {
    let Some(p) = prior else { return Ok(()) };
    if p.controls.len() != rig.n_controls() {
        return Err(crate::Error::shape(
            "prior controls",
            rig.n_controls(),
            p.controls.len(),
        ));
    }
    if !(p.weight >= 0.0 && p.weight.is_finite()) || p.controls.iter().any(|v| !v.is_finite()) {
        return Err(crate::Error::invalid(format!(
            "the temporal prior must be finite with a weight ≥ 0 (weight {})",
            p.weight
        )));
    }
    Ok(())
}

/// The error of a tracker that cannot honour a prior.
pub(crate) fn no_prior(name: &str, req: &TrackRequest) -> Result<()> {
    if req.prior.is_some() {
        return Err(crate::Error::invalid(format!(
            "the {name} tracker does not support a temporal prior (--smooth); use the bounded or lbfgs tracker"
        )));
    }
    Ok(())
}

/// The θ-independent half of [`stationarity_vjp`]: y = H_FF⁻¹w_F (zero outside the moving
/// controls F), Jy and the residual r, so that (∂T/∂θ)ᵀw = −vjp_theta_pair(c, θ, Jy, y, r).
/// Empty vectors ([`is_zero`](Adjoint::is_zero)) when no control moves.
#[derive(Clone, Debug)]
pub struct Adjoint {
    /// y (length n).
    pub y: Vec<f64>,
    /// (∂R/∂c) y (length M).
    pub jy: Vec<f64>,
    /// r = R(c; θ) − v (length M).
    pub r: Vec<f64>,
}

impl Adjoint {
    /// True when no control moves: the adjoint is zero.
    pub fn is_zero(&self) -> bool {
        self.y.is_empty()
    }
}

/// [`Adjoint`] of [`stationarity_vjp`] (same arguments, without the θ-product's subset).
#[allow(clippy::too_many_arguments)]
pub fn stationarity_adjoint(
    rig: &dyn Rig,
    theta: &[f64],
    c: &[f64],
    r: Vec<f64>,
    hess: &Mat<f64>,
    moving: &[bool],
    w: &[f64],
    fixed: Option<&dyn FixedRig>,
) -> Adjoint {
    let free: Vec<usize> = (0..c.len()).filter(|&i| moving[i]).collect();
    if free.is_empty() {
        return Adjoint {
            y: Vec::new(),
            jy: Vec::new(),
            r: Vec::new(),
        };
    }
    let nf = free.len();
    let hff = Mat::from_fn(nf, nf, |a, b| hess[(free[a], free[b])]);
    let wf: Vec<f64> = free.iter().map(|&i| w[i]).collect();
    let (yf, _) = linalg::sym_pinv_solve(&hff, &wf, 1e-12);
    let mut y = vec![0.0; c.len()];
    for (a, &i) in free.iter().enumerate() {
        y[i] = yf[a];
    }
    let jy = match fixed {
        Some(f) => f.jvp_c(c, &y),
        None => rig.jvp_c(c, theta, &y),
    };
    Adjoint { y, jy, r }
}

/// The exact adjoint of a tracker defined by a stationarity condition (Eq. 8 made exact):
///
/// at the answer c of min (1/N)‖R(c;θ) − v‖² + (damping, L1, bounds), the moving controls F
/// satisfy (∂R/∂c)_Fᵀ r + (1/2)·N·(L1 and damping terms) = 0, r = R − v. The implicit function
/// theorem gives, for any w ∈ Rⁿ, (∂T/∂θ)ᵀ w = −[(∂R/∂θ)ᵀ(J y) + (∂/∂θ (J y))ᵀ r] with
/// y = H_FF⁻¹ w_F (zero outside F), J = ∂R/∂c and H the Hessian of the tracker objective
/// (times N/2): JᵀJ + Σ r_m ∇²R_m + damping.
///
/// `hess` is that Hessian (n×n); controls with `moving[i] == false` do not move.
#[allow(clippy::too_many_arguments)]
pub fn stationarity_vjp(
    rig: &dyn Rig,
    theta: &[f64],
    c: &[f64],
    r: Vec<f64>,
    hess: &Mat<f64>,
    moving: &[bool],
    w: &[f64],
    subset: Option<&ParamSubset>,
    fixed: Option<&dyn FixedRig>,
) -> Vec<f64> {
    let a = stationarity_adjoint(rig, theta, c, r, hess, moving, w, fixed);
    if a.is_zero() {
        return vec![0.0; subset.map_or(rig.n_params(), |s| s.len())];
    }
    let mut out = rig.vjp_theta_pair(c, theta, &a.jy, &a.y, &a.r, subset);
    out.iter_mut().for_each(|o| *o = -*o);
    out
}
