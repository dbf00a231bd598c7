//! Implicit differentiation through a tracker: ∂ℓ/∂c at the tracked controls → ∂ℓ/∂θ_T.
//!
//! Differentiating v̂ = R(T(v; θ); θ) gives (Eq. 7/8, 36b)
//!
//!   (∂R/∂c) ∂T/∂θ = −∂R/∂θ + ∂v̂/∂θ,
//!
//! solved with the pseudo-inverse of the normal equations. In adjoint form, never forming an
//! M×P matrix:
//!
//!   λ = J_c (J_cᵀJ_c + μI)⁺ ∂ℓ/∂c,     ∂ℓ/∂θ = −(∂R/∂θ)ᵀλ + (∂v̂/∂θ)ᵀλ,
//!
//! where J_c keeps only the controls that move: not at a bound or held at zero by the L1 term,
//! and, for the filtered tracker T_H, inside H (Section 5.2: "using the normal equations on
//! ∂R/∂c·H"). The source of (∂v̂/∂θ)ᵀλ is a [`Dvhat`]: none (the exact-inverse assumption),
//! exact (differentiable trackers), or a Broyden estimate ([`broyden`], Eq. 1-4).

pub mod broyden;

use crate::error::{Error, Result};
use crate::linalg;
use crate::rig::{ParamSubset, Rig};
use crate::tracker::{PreparedTracker, TrackRequest, TrackResult};

/// Where (∂v̂/∂θ)ᵀλ comes from.
#[derive(Clone, Copy)]
pub enum Dvhat<'a> {
    /// ∂v̂/∂θ = 0: assume the tracker inverts the rig exactly (v̂ = v).
    None,
    /// The tracker's own exact derivative (trackers with [`crate::tracker::Differentiability::Exact`]).
    Exact,
    /// A low-rank estimate (Broyden, Eq. 3), in the coordinates of the same parameter subset.
    Estimate(&'a broyden::LowRank),
}

/// Options of [`implicit_gradient`].
#[derive(Clone, Debug)]
pub struct ImplicitOptions {
    /// Levenberg-Marquardt regularisation μ of the normal equations (default 0).
    pub mu: f64,
    /// Relative eigenvalue cutoff of the pseudo-inverse (default 1e-12).
    pub rcond: f64,
}

impl Default for ImplicitOptions {
    fn default() -> Self {
        ImplicitOptions {
            mu: 0.0,
            rcond: 1e-12,
        }
    }
}

/// The adjoint vector λ = J_F (J_FᵀJ_F + μI)⁺ g_F of Eq. 36b (length M); F = moving controls.
/// Only the columns of J in F are formed.
pub fn adjoint(
    rig: &dyn Rig,
    c: &[f64],
    theta: &[f64],
    g: &[f64],
    moving: &[bool],
    opts: &ImplicitOptions,
) -> Vec<f64> {
    let free: Vec<usize> = (0..g.len()).filter(|&i| moving[i]).collect();
    let nf = free.len();
    if nf == 0 {
        return vec![0.0; rig.n_outputs()];
    }
    let jf = rig.jacobian_c_cols(c, theta, &free);
    let mut gram = linalg::gram(&jf);
    for a in 0..nf {
        gram[(a, a)] += opts.mu;
    }
    let gf: Vec<f64> = free.iter().map(|&i| g[i]).collect();
    let (y, _) = linalg::sym_pinv_solve(&gram, &gf, opts.rcond);
    linalg::matvec(&jf, &y)
}

/// ∂ℓ/∂θ (Eq. 36b, adjoint form) for the tracked `result` of `req`, given ∂ℓ/∂c = `dl_dc`.
///
/// `keep` is the filter H of T_H (None = the full tracker): outside it the output is zeroed, so
/// ∂ℓ/∂c is masked and those controls leave the normal equations. With [`Dvhat::Exact`] the
/// result is the exact derivative (∂T_H/∂θ)ᵀ∂ℓ/∂c from the tracker's own adjoint — the limit
/// of Eq. 36b with the true ∂v̂/∂θ. Restricted to `subset` (packed) when given.
pub fn implicit_gradient(
    tracker: &dyn PreparedTracker,
    req: &TrackRequest,
    result: &TrackResult,
    dl_dc: &[f64],
    keep: Option<&[bool]>,
    dvhat: Dvhat<'_>,
    subset: Option<&ParamSubset>,
    opts: &ImplicitOptions,
) -> Result<Vec<f64>> {
    if subset.is_some_and(|s| s.is_empty()) {
        // Nothing asked for (e.g. a stage-4 expression that does not activate the trained
        // control): skip the adjoint solve and its M-sized products.
        return Ok(Vec::new());
    }
    let (rig, theta, c) = (tracker.rig(), tracker.theta(), &result.controls);
    let (g, moving) = filtered(result, dl_dc, keep);
    if let Dvhat::Exact = dvhat {
        return tracker.tracker_vjp(req, result, &g, subset).unwrap_or_else(|| {
            Err(Error::invalid(
                "this tracker has no exact derivative: use the exact-inverse assumption or a Broyden estimate",
            ))
        });
    }
    let lambda = adjoint(rig, c, theta, &g, &moving, opts);
    let mut grad = rig.vjp_theta(c, theta, &lambda, subset);
    grad.iter_mut().for_each(|v| *v = -*v);
    if let Dvhat::Estimate(b) = dvhat {
        if b.rank() > 0 && b.w[0].len() != grad.len() {
            return Err(Error::shape(
                "Broyden estimate of ∂v̂/∂θ (parameters)",
                grad.len(),
                b.w[0].len(),
            ));
        }
        let corr = b.vjp_len(&lambda, grad.len());
        linalg::axpy(1.0, &corr, &mut grad);
    }
    Ok(grad)
}

/// ∂ℓ/∂c and the moving controls under the filter H (`keep`): outside it both are off.
fn filtered(result: &TrackResult, dl_dc: &[f64], keep: Option<&[bool]>) -> (Vec<f64>, Vec<bool>) {
    let mut moving = result.moving();
    let mut g = dl_dc.to_vec();
    if let Some(k) = keep {
        for i in 0..g.len() {
            if !k[i] {
                g[i] = 0.0;
                moving[i] = false;
            }
        }
    }
    (g, moving)
}

/// The exact branch of [`implicit_gradient`] before its θ-product: the tracker's
/// [`Adjoint`](crate::tracker::Adjoint) for the filtered ∂ℓ/∂c, so that
/// (∂T_H/∂θ)ᵀ∂ℓ/∂c = −vjp_theta_pair(c, θ, Jy, y, r). Callers that sum many expressions form
/// all the θ-products together ([`crate::rig::Rig::vjp_theta_pair_sum`]). None when the
/// tracker's derivative is not a stationarity adjoint.
pub fn implicit_adjoint(
    tracker: &dyn PreparedTracker,
    req: &TrackRequest,
    result: &TrackResult,
    dl_dc: &[f64],
    keep: Option<&[bool]>,
) -> Option<Result<crate::tracker::Adjoint>> {
    let (g, _) = filtered(result, dl_dc, keep);
    tracker.tracker_adjoint(req, result, &g)
}

/// Eq. 36b with an explicit (∂v̂/∂θ)ᵀλ: −(∂R/∂θ)ᵀλ + (∂v̂/∂θ)ᵀλ, using the tracker's exact
/// [`PreparedTracker::dvhat_vjp`]. Algebraically equal to the exact branch of
/// [`implicit_gradient`] when J_FᵀJ_F is invertible; kept to test exactly that identity.
pub fn eq36b_with_exact_dvhat(
    tracker: &dyn PreparedTracker,
    req: &TrackRequest,
    result: &TrackResult,
    dl_dc: &[f64],
    subset: Option<&ParamSubset>,
    opts: &ImplicitOptions,
) -> Result<Vec<f64>> {
    let (rig, theta, c) = (tracker.rig(), tracker.theta(), &result.controls);
    let lambda = adjoint(rig, c, theta, dl_dc, &result.moving(), opts);
    let mut grad = rig.vjp_theta(c, theta, &lambda, subset);
    grad.iter_mut().for_each(|v| *v = -*v);
    let dv = tracker
        .dvhat_vjp(req, result, &lambda, subset)
        .ok_or_else(|| Error::invalid("this tracker has no exact ∂v̂/∂θ"))??;
    linalg::axpy(1.0, &dv, &mut grad);
    Ok(grad)
}

#[cfg(test)]
mod tests;
